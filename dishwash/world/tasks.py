"""Task checks from ground truth: the columns of the paper's Table I.

- F-On: the water was turned on (the lever went past its on angle).
- F-Off: it was on, and is off at the end.
- Pick: the dish was lifted clear of its support while held by both fingers and touching
  nothing else.
- Place: at the end the dish is released, at rest, upright, standing in the rack.
- Rinse: at the end all its dirt is washed off and the water poured out of it.
- All: all five.

`update_progress` is the plain algorithm over a stream of `WorldState`s; `TaskMonitor` runs it
inside a Diagram on the station's `world_state` port.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from dishwash.world.assembly import dish_pose
from dishwash.world.dishes import DishSpec, bowl_capacity
from dishwash.world.kitchens import KitchenSpec
from dishwash.world.washing import tilt
from dishwash.world.world_state import WorldState

FINGERS = ("fr3_leftfinger", "fr3_rightfinger")
LIFT_CLEARANCE = 0.03  # m above where it rested
AT_REST_SPEED = 0.02  # m/s
UPRIGHT_TILT = math.radians(25.0)
EMPTY_FRACTION = 0.1  # of the dish's capacity
COLUMNS = ("F-On", "F-Off", "Pick", "Place", "Rinse", "All")


@dataclass(frozen=True)
class TaskSpec:
    """What is checked: which dish, in which kitchen, resting at which height at the start."""

    dish: str
    spec: DishSpec
    kitchen: KitchenSpec
    rest_z: float


KITCHEN_PARTS = ("counter", "sink", "faucet", "outlet", "rack", "lever")
HAND_PARTS = ("fr3_hand", *FINGERS)
SUPPORTS = ("counter", "rack")  # what a dish is picked from and set down in
FLAT_HEIGHT = 0.02  # m: a dish lower than this is flat (a fork)
BESIDE_FLAT = 0.03  # m beyond a flat dish's half length where a finger may rest on a support


@dataclass(frozen=True)
class TaskProgress:
    water_was_on: bool = False
    picked: bool = False
    last: WorldState | None = None
    collisions: tuple = ()  # (time, robot body, kitchen part): first unintended touches


def kitchen_collisions(state: WorldState, dish: str | None = None,
                       spec: DishSpec | None = None) -> set[tuple[str, str]]:
    """The robot touching the kitchen where it is not meant to: any arm link or the hand
    on any kitchen part, except
    - the hand and fingers on the faucet lever;
    - a finger on the part the `dish` stands on while that finger touches the dish too (at
      its foot);
    - a finger on the counter or the rack beside the `dish` when it is flat (`spec`, a
      fork: `beside_flat`)."""
    stands_on = state.contacts.get(dish, set()) if dish is not None else set()
    beside = beside_flat(state, dish, spec)
    out = set()
    for body, touching in state.contacts.items():
        if not body.startswith("fr3_"):
            continue
        for part in touching & set(KITCHEN_PARTS):
            if part == "lever" and body in HAND_PARTS:
                continue
            if body in FINGERS and part in stands_on and dish in touching:
                continue
            if body in FINGERS and part in SUPPORTS and beside:
                continue
            out.add((body, part))
    return out


def beside_flat(state: WorldState, dish: str | None, spec: DishSpec | None) -> bool:
    """Whether the hand's pads (its tcp) are, seen from above, within BESIDE_FLAT of the
    flat `dish`'s length: no farther than half its length plus BESIDE_FLAT, level, from its
    origin. A flat dish is pinched from the counter with the fingertips pressed on it, from
    before the fingers close, as the demonstrator's were; set down in the rack, the
    fingertips, reaching below it, may meet the wires before it does."""
    if (spec is None or spec.height >= FLAT_HEIGHT or state.tcp is None
            or dish not in state.X_WO):
        return False
    level = state.tcp[:2] - state.X_WO[dish].translation()[:2]
    return float(np.hypot(*level)) <= spec.radius + BESIDE_FLAT


def held_by_both_fingers(state: WorldState, dish: str) -> bool:
    touching = state.contacts.get(dish, set())
    others = {b for b in touching if b not in FINGERS}
    return all(f in touching for f in FINGERS) and not others


def update_progress(progress: TaskProgress, state: WorldState, task: TaskSpec) -> TaskProgress:
    lifted = state.X_WO[task.dish].translation()[2] > task.rest_z + LIFT_CLEARANCE
    seen = {(a, b) for _, a, b in progress.collisions}
    new = tuple((round(state.time, 3), a, b)
                for a, b in sorted(kitchen_collisions(state, task.dish, task.spec))
                if (a, b) not in seen)
    return replace(
        progress,
        water_was_on=progress.water_was_on or state.water_on,
        picked=progress.picked or (lifted and held_by_both_fingers(state, task.dish)),
        last=state,
        collisions=progress.collisions + new,
    )


def in_rack(state: WorldState, task: TaskSpec) -> bool:
    k = task.kitchen
    X = state.X_WO[task.dish]
    p = X.translation()
    (rx, ry), (lx, ly) = k.rack_center, k.rack_size
    inside = abs(p[0] - rx) < lx / 2 - 0.01 and abs(p[1] - ry) < ly / 2 - 0.01
    low = k.counter_height <= p[2] <= k.counter_height + 0.06
    upright = tilt(X.rotation()) < UPRIGHT_TILT
    released = not any(state.touching(task.dish, f) for f in FINGERS)
    return (inside and low and upright and released and state.touching(task.dish, "rack")
            and state.speed[task.dish] < AT_REST_SPEED)


def rinsed(state: WorldState, task: TaskSpec) -> bool:
    empty = state.water.get(task.dish, 0.0) <= EMPTY_FRACTION * bowl_capacity(task.spec)
    return state.dirt_left.get(task.dish, 0) == 0 and empty


def success(progress: TaskProgress, task: TaskSpec) -> dict[str, bool]:
    """The Table I columns for one run, from its progress at the end."""
    last = progress.last
    if last is None:
        return dict.fromkeys(COLUMNS, False)
    result = {
        "F-On": progress.water_was_on,
        "F-Off": progress.water_was_on and not last.water_on,
        "Pick": progress.picked,
        "Place": in_rack(last, task),
        "Rinse": rinsed(last, task),
    }
    result["All"] = all(result.values())
    return result


class TaskMonitor(LeafSystem):
    """Follows the task checks through a simulation.

    .. pydrake_system::

        name: TaskMonitor
        input_ports:
        - world_state
        output_ports:
        - success
    """

    def __init__(self, task: TaskSpec, period: float = 0.02):
        super().__init__()
        self._task = task
        self._state_port = self.DeclareAbstractInputPort(
            "world_state", AbstractValue.Make(WorldState()))
        self._progress = self.DeclareAbstractState(AbstractValue.Make(TaskProgress()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareAbstractOutputPort(
            "success", lambda: AbstractValue.Make(dict.fromkeys(COLUMNS, False)), self._calc)

    def _update(self, context, state) -> None:
        old = context.get_abstract_state(self._progress).get_value()
        new = update_progress(old, self._state_port.Eval(context), self._task)
        state.get_mutable_abstract_state(self._progress).set_value(new)

    def _calc(self, context, output) -> None:
        output.set_value(success(context.get_abstract_state(self._progress).get_value(),
                                 self._task))

    def dish_at_end(self, context) -> dict:
        """The dish as the checks last saw it: where it is (m), how many dirt spots are
        left and how much water is in it (litres): what Place and Rinse were decided on."""
        last = context.get_abstract_state(self._progress).get_value().last
        if last is None or self._task.dish not in last.X_WO:
            return {}
        dish = self._task.dish
        X = last.X_WO[dish]
        return {"xyz": [round(float(v), 3) for v in X.translation()],
                "tilt_deg": round(math.degrees(tilt(X.rotation())), 1),
                "dirt_left": int(last.dirt_left.get(dish, 0)),
                "water_l": round(1e3 * float(last.water.get(dish, 0.0)), 3)}

    def kitchen_collisions(self, context) -> list:
        """[(time, robot body, kitchen part)]: when each unintended touch first happened."""
        return [list(c) for c in context.get_abstract_state(self._progress).get_value()
                .collisions]


def task_for(station, dish: str | None = None) -> TaskSpec:
    """The task on `dish` (default: the scenario's first dish) in a SimStation."""
    scenario = station.scenario
    placement = next((d for d in scenario.dishes if dish in (None, d.name)), None)
    if placement is None:
        raise ValueError(f"no dish named {dish!r} in the scenario")
    rest_z = dish_pose(station.kitchen, placement.xyz, placement.rpy_deg).translation()[2]
    return TaskSpec(placement.name, station.dishes[placement.name], station.kitchen, rest_z)

"""What the IkSolver and the RrtConnectPlanner (paper step k) both know of a step's arm
motion: the plan the one hands the other (`IkPlan`), the planning models of the step's
reconstructed meshes (`PlanningModels`, with the paddings the robot keeps), and the carried
path's checks and joins: its branch changes (`changes_branch`), joined by RRT-Connect with
the object in the hand and paced (`join_jumps`, `calmest_join`), the held object clear of the
kitchen (`carried_free`) and, once rinsed, out of the stream (`kept_out`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform

from dishwash.manipulation.grasps import SUPPORT_PRESS, Grasp
from dishwash.manipulation.ik import pose_error
from dishwash.manipulation.planning_model import build_planning_model, densify
from dishwash.manipulation.rrt import rrt_connect

logger = logging.getLogger(__name__)

MAX_TRIES = 60  # (proposal, grasp) pairs tried for one reach
MAX_JUMP = 0.5  # rad between successive IK answers of a carried path before RRT joins them
PADDING = 0.003  # m kept between the robot and the reconstructed kitchen
# m kept between the arm's links (below the wrist) and the reconstructed kitchen. At PADDING,
# cup seed 3 (stop 48) grazed the true sink's side wall with fr3_link5 while rinsing: its
# planned path kept 3.9 mm from the reconstruction (thicker than the wall there), and the PD
# arm ran 0.020 rad off that path (joint 1 0.014 rad behind), about 9 mm at the forearm.
ARM_PADDING = 0.013
# m: the fingers' padding to the reconstructed kitchen while they pinch a flat dish from the
# counter (Grasp.support): their tips aim SUPPORT_PRESS below its top, and the pads' spheres
# reach 2 mm past the fingers' boxes. The hand and the arm keep PADDING, and the fingers are
# checked at PADDING wherever the dish is in the air (`carried_free`).
FINGERS_ON_SUPPORT = -(SUPPORT_PRESS + 0.006)
# m/s and rad/s: the most the hand moves and turns on an RRT-Connect join with the object in
# it (`join_jumps`). The demonstration's times, spread over a join's added configurations,
# gave it none: bowl seed 5 (stops 23 and 25) carried its bowl up over the faucet and 0.6 m
# toward the rack within 0.5 s, and it fell from the hand into the sink.
JOIN_SPEED = 0.15
JOIN_TURN = 0.6
# RRT-Connect paths planned for each such join, the one that sweeps the hand least taken
# (`calmest_join`); the sweep counts this many m per radian the hand turns through
JOIN_TRIES = 4
SWEEP_TURN = 0.1
# m more that a join keeps the held object from the kitchen where it can (`calmest_join`):
# more than the fork's model lacks (its tines, 3.5-4.5 cm); fork seeds 3, 6 and 7's joins
# after the shake, planned again at 3 cm, kept the model 35 mm off the kitchen and the
# true fork -4 to 7 mm; at 6 cm, 65 mm and 21-35 mm (README, stop 32)
HELD_JOIN_MARGIN = 0.06


@dataclass(frozen=True, eq=False)
class IkPlan:
    """The IkSolver's answer for step `step`: configurations `q` (N x 7) in order, the grasp
    it chose (object frame of the request's first pose), and `failure` when none."""

    step: int = -1
    q: np.ndarray | None = None
    grasp: Grasp | None = None
    failure: str | None = None
    tried: int = 0
    air: tuple = ()  # for a follow: which of the configurations hold the object in the air
    wet: tuple = ()  # and which hold it in the water
    times: tuple = ()  # and the demonstration's time at each (the follow's pace)
    # for a reach: the carry it checked, (variant, q): the proposal's (tilt, scale, drop)
    # and the configurations along its dense poses, for the follow to start from
    carry: tuple = ()
    kept_turn: bool = False  # a follow's held bowl kept its turn in the water (`follow_ik`)
    # for a follow: the configurations the way to which is left to RRT-Connect (`freed`)
    joined: tuple = ()


class PlanningModels:
    """Planning models by (bodies, touching, opening): built once per step (a memo)."""

    def __init__(self, X_WBase: RigidTransform):
        self._X_WBase = X_WBase
        self._memo: dict = {}

    def get(self, bodies: tuple, touching: tuple = (), opening: float = 0.08,
            grasp: Grasp | None = None):
        """The model; with a `grasp` that pinches from the support, its fingers padded by
        FINGERS_ON_SUPPORT."""
        fingers = FINGERS_ON_SUPPORT if grasp is not None and grasp.support else None
        key = (tuple((b.name, b.parent, tuple(np.round(b.X_PB.GetAsMatrix4(), 6).ravel()),
                      b.held_only) for b in bodies), tuple(touching), round(opening, 4), fingers)
        if key not in self._memo:
            if len(self._memo) > 32:
                self._memo.clear()
            self._memo[key] = build_planning_model(
                X_WBase=self._X_WBase, bodies=bodies, opening=opening, touching=touching,
                padding=PADDING, finger_padding=fingers, arm_padding=ARM_PADDING)
        return self._memo[key]


def last_grasp(request) -> Grasp | None:
    """The grasp a move after letting go backs out of (its fingertips may rest on the rack)."""
    return request.grasps[0] if request.grasps else None


def without_held(bodies: tuple) -> tuple:
    return tuple(b for b in bodies if b.parent != "hand")


def changes_branch(q_a, q_b) -> bool:
    """From q_a to q_b some joint moves more than MAX_JUMP: a branch change of the arm, which
    `join_jumps` joins by RRT-Connect."""
    return bool(np.max(np.abs(np.asarray(q_b) - np.asarray(q_a))) > MAX_JUMP)


def branch_changes(q) -> int:
    """How many steps of configurations `q` jump (`changes_branch`)."""
    return sum(changes_branch(a, b) for a, b in zip(q[:-1], q[1:], strict=True))


def added_between(wet, times, k: int, n: int) -> tuple[list, list]:
    """The water flags and times of `n` configurations added between configurations k - 1
    and k (`fill_in`, `join_jumps`): in the water where both ends are, at times evenly
    between theirs."""
    return [wet[k - 1] and wet[k]] * n, list(np.linspace(times[k - 1], times[k], n + 2)[1:-1])


def join_jumps(request, plan: IkPlan, models: PlanningModels, rng) -> IkPlan | None:
    """The follow's configurations with every jump over MAX_JUMP, and every step to a
    `joined` configuration (the planner's way from the water, `freed`), replaced by an
    RRT-Connect path planned with the object in the hand (in the air, where these are),
    paced no faster than JOIN_SPEED and JOIN_TURN (`join_times`): the times after a join
    are later by what it adds."""
    held = models.get(request.bodies, request.touching, plan.grasp.width)
    # once the rinsed object is out of the stream, the joins keep it out
    stream = stream_model(request, request.bodies, plan.grasp.width, models)
    wet = plan.wet or (False,) * len(plan.q)
    out = first_out_of_stream(stream, plan.q, plan.air, wet)
    times = plan.times or (0.0,) * len(plan.q)  # a plan without them gets none (below)
    q, air, q_wet = [np.asarray(plan.q[0])], [plan.air[0] if plan.air else True], [wet[0]]
    q_times = [times[0]]
    joined = []
    late = 0.0  # s the joins so far have added to the demonstration's time
    for k in range(1, len(plan.q)):
        a, b = np.asarray(plan.q[k - 1]), np.asarray(plan.q[k])
        if changes_branch(a, b) or (plan.joined and plan.joined[k]):
            model = join_model(held, stream, out, k)
            link = calmest_join(model, a, b, rng)
            if link is None:
                return None
            added_wet, _ = added_between(wet, times, k, len(link) - 2)
            paced = join_times(model, link, times[k - 1] + late, times[k] + late)
            late = paced[-1] - times[k]
            q += list(link[1:-1])
            air += [True] * (len(link) - 2)
            q_wet += added_wet
            q_times += list(paced[1:-1])
            joined.append(f"{k} ({len(link) - 2} added)")
        q.append(b)
        air.append(plan.air[k] if k < len(plan.air) else True)
        q_wet.append(wet[k])
        q_times.append(times[k] + late)
    if joined:  # a join leaves the demonstrated path: where, when a run is traced
        logger.info("follow: RRT-Connect joins the branch changes before configurations %s "
                    "of %d", ", ".join(joined), len(plan.q))
    return replace(plan, q=np.asarray(q), air=tuple(air), wet=tuple(q_wet),
                   times=tuple(q_times) if plan.times else (), joined=())


def sweep(model, path, step: float = 0.05) -> float:
    """How far the hand strays along a joint path: the tcp's travel (m) plus SWEEP_TURN m
    per radian its orientation turns through, along the path sampled `step` rad apart."""
    X = [model.X_WG(q) for q in densify(path, step)]
    steps = list(zip(X[:-1], X[1:], strict=True))
    travel = sum(np.linalg.norm(b.translation() - a.translation()) for a, b in steps)
    turn = sum(AngleAxis(a.rotation().InvertAndCompose(b.rotation()).matrix()).angle()
               for a, b in steps)
    return float(travel + SWEEP_TURN * turn)


def calmest_join(model, q_a, q_b, rng, tries: int = JOIN_TRIES,
                 held_margin: float = HELD_JOIN_MARGIN) -> np.ndarray | None:
    """Of `tries` RRT-Connect paths from q_a to q_b (one, where the straight edge is free),
    the one that sweeps the hand least (`sweep`), planned with the held object's padding to
    the kitchen raised by `held_margin`; where no path keeps that, planned at the model's own
    padding; None if none is found. The held object's model is what the cameras saw of it,
    and a thin part may be missing: the fork's lacks most of its tines (14.5 cm of its 19 at
    320 x 240), and its joins after the shake, clear of the sink's rim by 35 mm in that
    model, took the real tines into it (fork seeds 3, 6 and 7, stops 31 and 32). Where the
    straight edge is blocked, RRT-Connect's ways round it differ, and the first need not be
    the calmest (fork seed 4, stop 31: the calmest of four still swept 5.4). Where it is free
    it is taken, however far it swings the hand: fork seeds 1 and 10's joins near the rack
    (stops 30 and 31), which carried the fork up to 2.0 m and 1.5 m tilted 172 and 130
    degrees, were straight edges (README, stop 31)."""
    segment = 0.1  # rad between the waypoints rrt_connect returns (its default)
    straight = densify(np.vstack([q_a, q_b]), segment)  # a free edge, as rrt_connect gives it
    for held in dict.fromkeys((held_margin, 0.0)):
        best, best_sweep = None, np.inf
        for _ in range(tries):
            link = rrt_connect(model, q_a, q_b, rng=rng, max_segment=segment,
                               held_margin=held)
            if link is None:
                break
            if link.shape == straight.shape and np.allclose(link, straight):
                return link  # the straight edge is free: nothing is calmer
            if (s := sweep(model, link)) < best_sweep:
                best, best_sweep = link, s
        if best is not None:
            logger.info("follow: the calmest of %d joins, the held object padded %.0f mm "
                        "more, sweeps %.2f", tries, 1e3 * held, best_sweep)
            return best
        logger.info("follow: no join keeps the held object %.0f mm further from the kitchen",
                    1e3 * held)
    return None


def join_times(model, link, t_a: float, t_b: float, step: float = 0.05) -> np.ndarray:
    """Times at the configurations of `link` (a join, from t_a): the demonstration's t_b -
    t_a, or longer where the hand would move faster than JOIN_SPEED or turn faster than
    JOIN_TURN (its tcp measured along the joint segments, `step` rad apart), shared out by
    how far each segment takes it."""
    need = []
    for q_a, q_b in zip(link[:-1], link[1:], strict=True):
        X = [model.X_WG(q) for q in densify(np.array([q_a, q_b]), step)]
        steps = [pose_error(X_b, X_a) for X_a, X_b in zip(X[:-1], X[1:], strict=True)]
        moved, turned = np.sum(steps, axis=0)
        need.append(max(moved / JOIN_SPEED, turned / JOIN_TURN))
    need = np.asarray(need)
    needed = float(need.sum())
    total = max(needed, t_b - t_a)
    share = need / needed if needed > 0 else np.full(len(need), 1.0 / len(need))
    return t_a + total * np.concatenate([[0.0], np.cumsum(share)])


def join_model(held, stream, out: int | None, k: int):
    """The model RRT-Connect joins configurations k - 1 and k in: with the stream, once the
    rinsed object is out of it (from configuration `out`, `first_out_of_stream`), so that the
    join keeps it out; with the object in the hand (`held`) before."""
    return stream if out is not None and k - 1 >= out else held


def carried_free(request, plan: IkPlan, models: PlanningModels, over_jumps: bool = True) -> bool:
    """The held object clears the kitchen wherever it is in the air (at the start and the
    end it stands on something, as meant). With `over_jumps` False the steps over MAX_JUMP
    are not checked: before `join_jumps` replaces them by RRT-Connect paths planned with
    the object in the hand, their straight segments are not the way the arm goes."""
    held = models.get(request.bodies, request.touching, plan.grasp.width)
    return held_path_free(held, plan.q, plan.air, over_jumps, plan.joined)


def stream_model(request, bodies: tuple, width: float, models: PlanningModels):
    """The planning model of `bodies` (a held object among them) with the request's running
    stream; None where the request has none."""
    if request.stream is None:
        return None
    return models.get((*bodies, request.stream), (), max(width, 0.0))


def first_out_of_stream(stream, q, air, wet) -> int | None:
    """The first of configurations `q` after the last in the water (`wet`) whose held
    object, in the air, is out of the stream in planning model `stream`; None where there is
    no stream, no configuration in the water, or none out of the stream after it."""
    if stream is None or not any(wet):
        return None
    last = max(k for k, w in enumerate(wet) if w)
    return next((k for k in range(last + 1, len(q)) if air[k] and stream.config_free(q[k])),
                None)


def kept_out(stream, q, air, wet, over_jumps: bool = True, joined=()) -> bool:
    """Once out of the stream after its rinse (`first_out_of_stream`), the held object stays out
    of it, and clear of the kitchen, wherever it is in the air (`held_path_free` in the model
    `stream`): bowl seed 4 was emptied, then carried under the running water again on the
    way to the rack, and set down holding 0.19 l."""
    out = first_out_of_stream(stream, q, air, wet)
    if out is None:
        return True
    return held_path_free(stream, np.asarray(q)[out:], tuple(air)[out:], over_jumps,
                          tuple(joined)[out:])


def held_path_free(held, q, air, over_jumps: bool = True, joined=()) -> bool:
    """`carried_free` in the planning model `held` (the object in the hand): the runs of
    configurations `q` in the `air`, each checked along its straight segments; with
    `over_jumps` False, not over the jumps nor the steps to `joined` configurations (their
    way is RRT-Connect's)."""
    q = np.asarray(q)
    cut = [k for k in range(1, len(q)) if not air[k] or not air[k - 1]
           or (not over_jumps and (changes_branch(q[k - 1], q[k]) or (joined and joined[k])))]
    runs = np.split(np.arange(len(q)), cut)
    return all(held.path_free(q[run]) for run in runs if len(run) and air[run[0]])

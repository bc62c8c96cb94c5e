"""The choreography of a synthetic demonstration: what the hand, the dishes and the lever do
at every instant.

A `Script` is a list of timed segments. Each segment moves from where the last one ended,
with minimum-jerk timing; a held dish moves rigidly with the hand, a pushed lever turns with
the fingertip. While the script is written it also records the primitive labels (make /
maintain / break contact with each object) that ground truth keeps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis, Quaternion
from pydrake.math import RigidTransform, RotationMatrix

from dishwash.world.demo_scene import CONTACT_DISTANCE
from dishwash.world.dishes import DIRT_BAND, base_radius, fork_half_width, inner_wall
from dishwash.world.hand import FINGERS, OPEN, POINT, Grip, pinch
from dishwash.world.kitchens import (
    RACK_WIRE_SIZE,
    RACK_WIRE_TOP,
    lever_push_point,
    rack_wire_xs,
)
from dishwash.world.washing import WASH_TIME

TASKS = {"wash_bowl": "bowl", "wash_cup": "cup", "wash_fork": "fork"}
TIP = "index_tip"
RINSE_DROP = 0.17  # m from the outlet down to a fork's dirt spot under the stream
# A sweep is lower and tips the wall up less: 17 cm under the outlet, tipped up to 0.5, the
# FR3's hand holding a cup met the spout at 29 of 61 poses of the sweep (offline IK in the
# lab scene of seed 1), at 22 cm and 0.25 at none; the stream still washes every spot.
RACK_BALANCE = 0.005  # m: a dish rests on wires at least this far either side of its centre
SWEEP_DROP = 0.22  # m from the outlet down to the wall's point under the stream
SWEEP_MIN_UP = 0.25  # the wall under the stream is tipped up to face up at least this much
SWEEP_SPEED = 0.025  # m/s along the inner wall: a dirt spot is in the splash for about 2 s
SWEEP_TURNS = 1.1  # the sweep goes on a little past where it began
RAMP = 0.1  # fraction of a sweep spent speeding up, and slowing down at the end


def min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10 - 15 * s + 6 * s * s)


def steady(s: float, ramp: float = RAMP) -> float:
    """Progress at fraction s of a motion at a steady pace, sped up over the first `ramp`
    and slowed down over the last (constant acceleration): 0 at 0, 1 at 1."""
    s = min(max(s, 0.0), 1.0)
    v = 1.0 / (1.0 - ramp)  # the steady pace
    if s < ramp:
        return v * s * s / (2 * ramp)
    if s > 1 - ramp:
        return 1.0 - v * (1 - s) ** 2 / (2 * ramp)
    return v * (s - ramp / 2)


def interpolate(a: RigidTransform, b: RigidTransform, s: float) -> RigidTransform:
    """Straight line in position, slerp in rotation, at fraction s."""
    qa, qb = a.rotation().ToQuaternion(), b.rotation().ToQuaternion()
    if np.dot(qa.wxyz(), qb.wxyz()) < 0:
        qb = Quaternion(-qb.wxyz())
    q = qa.slerp(s, qb)
    return RigidTransform(RotationMatrix(q), (1 - s) * a.translation() + s * b.translation())


def frame(x, z, p) -> RigidTransform:
    """The pose with axes x and (z made orthogonal to x) at p."""
    x = np.asarray(x, float) / np.linalg.norm(x)
    z = np.asarray(z, float) - np.dot(z, x) * x
    z /= np.linalg.norm(z)
    return RigidTransform(RotationMatrix(np.column_stack([x, np.cross(z, x), z])), p)


@dataclass
class State:
    """What one instant shows."""

    X_WH: RigidTransform | None
    grip: Grip
    dishes: dict[str, RigidTransform | None]
    lever: float


@dataclass
class Segment:
    name: str
    start: float
    duration: float
    at: Callable[[float], State]  # fraction of the segment in [0, 1] -> state


@dataclass
class Script:
    segments: list[Segment] = field(default_factory=list)
    primitives: list[dict] = field(default_factory=list)
    empty_until: float = 0.0

    @property
    def duration(self) -> float:
        last = self.segments[-1]
        return last.start + last.duration

    def state(self, t: float) -> State:
        for seg in self.segments:
            if t < seg.start + seg.duration or seg is self.segments[-1]:
                return seg.at((t - seg.start) / seg.duration if seg.duration > 0 else 1.0)
        raise ValueError("empty script")


class ScriptWriter:
    """Appends segments; `state` is where the script has got to."""

    def __init__(self, scene, rng: np.random.Generator, start: State, empty_s: float):
        self.scene, self.rng = scene, rng
        self.context = scene.CreateDefaultContext()
        self.script = Script()
        hidden = State(None, OPEN, dict.fromkeys(start.dishes), start.lever)
        self._add("empty scene", empty_s, lambda s: hidden)
        self.script.empty_until = self.t
        self.state = start
        self.held: tuple[str, RigidTransform] | None = None  # (dish, X_HO)

    @property
    def t(self) -> float:
        return self.script.duration if self.script.segments else 0.0

    def _add(self, name: str, duration: float, at: Callable[[float], State]) -> None:
        duration *= float(self.rng.uniform(0.9, 1.1))  # a person is never exactly on time
        self.script.segments.append(Segment(name, self.t, duration, at))

    @staticmethod
    def _with_held(X_WH: RigidTransform, state: State, held) -> State:
        """`state` with the hand at X_WH and the dish it holds (`held`, captured when the
        segment was written) moved along."""
        if held is None:
            return replace(state, X_WH=X_WH)
        name, X_HO = held
        return replace(state, X_WH=X_WH, dishes={**state.dishes, name: X_WH.multiply(X_HO)})

    def hold(self, name: str, duration: float) -> None:
        s0 = self.state
        self._add(name, duration, lambda s: s0)

    def move_hand(self, name: str, X_target: RigidTransform, grip: Grip,
                  duration: float) -> None:
        s0, held = self.state, self.held

        def at(s):
            m = min_jerk(s)
            X = interpolate(s0.X_WH, X_target, m)
            return self._with_held(X, replace(s0, grip=Grip.blend(s0.grip, grip, m)), held)

        self._add(name, duration, at)
        self.state = at(1.0)

    def move_dish(self, name: str, X_WO_target: RigidTransform, duration: float) -> None:
        """Moves the held dish to X_WO_target (the hand follows)."""
        X_HO = self.held[1]
        self.move_hand(name, X_WO_target.multiply(X_HO.inverse()), self.state.grip, duration)

    def sweep_dish(self, name: str, X_WO_at: Callable[[float], RigidTransform],
                   duration: float) -> None:
        """Moves the held dish along the path X_WO_at(u), u from 0 to 1, at a steady pace
        (`steady`); the hand follows. The dish should be at X_WO_at(0) already."""
        s0, held = self.state, self.held
        X_OH = held[1].inverse()

        def at(s):
            return self._with_held(X_WO_at(steady(s)).multiply(X_OH), s0, held)

        self._add(name, duration, at)
        self.state = at(1.0)

    def rotate_about(self, name: str, point, axis, angle: float, duration: float) -> None:
        """Turns the hand (and what it holds) about a world axis through `point`."""
        s0, held = self.state, self.held
        axis = np.asarray(axis, float) / np.linalg.norm(axis)
        point = np.asarray(point, float)

        def at(s):
            R = RotationMatrix(AngleAxis(angle * min_jerk(s), axis))
            T = RigidTransform(point).multiply(RigidTransform(R)).multiply(
                RigidTransform(-point))
            return self._with_held(T.multiply(s0.X_WH), s0, held)

        self._add(name, duration, at)
        self.state = at(1.0)

    def set_grip_at(self, name: str, X_WP: RigidTransform, grip: Grip, duration: float,
                    frame_name: str = "pinch") -> None:
        """Changes the grip while the pinch frame P stays at X_WP (the hand shifts)."""
        s0, held = self.state, self.held
        kin = self.scene.hand_kinematics

        def at(s):
            g = Grip.blend(s0.grip, grip, min_jerk(s))
            return self._with_held(X_WP.multiply(kin.X_HP(g).inverse()), replace(s0, grip=g),
                                   held)

        self._add(name, duration, at)
        self.state = at(1.0)

    def push_lever(self, name: str, target: float, X_WH_at, duration: float) -> None:
        """Turns the lever to `target`, the fingertip riding on the handle; X_WH_at(angle)
        is the hand's pose that touches the handle at that angle."""
        s0 = self.state

        def at(s):
            angle = s0.lever + (target - s0.lever) * min_jerk(s)
            return replace(s0, X_WH=X_WH_at(angle), lever=angle)

        self._add(name, duration, at)
        self.state = at(1.0)

    def when(self, test: Callable[[State], bool], steps: int = 200) -> float:
        """The first time in the last segment at which `test` holds (its end if never)."""
        seg = self.script.segments[-1]
        for i in range(steps + 1):
            if test(seg.at(i / steps)):
                return seg.start + seg.duration * i / steps
        return seg.start + seg.duration

    def label(self, kind: str, obj: str, start: float, end: float) -> None:
        self.script.primitives.append({"type": kind, "object": obj, "start": round(start, 6),
                                       "end": round(end, 6)})

    # --- the steps of the task ------------------------------------------------------------

    def jitter(self, scale: float) -> np.ndarray:
        return self.rng.normal(0, scale, 3)

    def lever_hand(self, turn_on: bool) -> Callable[[float], RigidTransform]:
        """X_WH(angle) for a pointing finger on the handle's push point."""
        k = self.scene.kitchen
        p_L, n_L = lever_push_point(k, turn_on)
        X_HT = self.scene.hand_kinematics.X_HF(POINT, TIP)
        r = FINGERS["index"][2]
        # From the left of the faucet, the finger pointing right (across the spout), so the
        # curled fingers and the palm stay clear of the faucet.
        tilt = -0.25 if k.faucet_type == "side_lever" else 0.0
        R_WH = frame((0.0, -1.0, tilt), (0.0, 0.0, 1.0), np.zeros(3)).rotation()

        def X_WH_at(angle: float) -> RigidTransform:
            X_WL = self.scene.X_WLever(self.context, angle)
            tip = X_WL.multiply(p_L + r * n_L)
            return RigidTransform(R_WH, tip - R_WH.multiply(X_HT.translation()))

        return X_WH_at

    def switch_lever(self, turn_on: bool, neutral: RigidTransform) -> None:
        k = self.scene.kitchen
        X_at = self.lever_hand(turn_on)
        target = (k.lever_on + 0.05) if turn_on else k.lever_off
        start = self.t
        contact = X_at(self.state.lever)
        _, n_L = lever_push_point(k, turn_on)
        n_W = self.scene.X_WLever(self.context, self.state.lever).rotation().multiply(n_L)
        # The fingertip slides in along the finger, just off the handle's surface.
        x_H = contact.rotation().col(0)
        before = RigidTransform(contact.rotation(),
                                contact.translation() - 0.05 * x_H + 0.01 * n_W)
        # Come round in front of and above the handle, clear of the spout.
        via = RigidTransform(contact.rotation(),
                             contact.translation() + [-0.10, 0.15, 0.08] + self.jitter(0.01))
        self.move_hand("reach for the lever", via, POINT, 0.9)
        self.move_hand("finger to the lever", before, POINT, 0.6)
        self.move_hand("touch the lever", contact, POINT, 0.4)
        touched = self.t
        self.push_lever("turn the water " + ("on" if turn_on else "off"), target, X_at, 0.8)
        pushed = self.t
        after = X_at(target)
        n_W = self.scene.X_WLever(self.context, target).rotation().multiply(n_L)
        away = RigidTransform(after.rotation(), after.translation() + 0.05 * n_W + [0, 0, 0.02])
        self.move_hand("let go of the lever", away, POINT, 0.4)
        self.move_hand("away from the faucet", RigidTransform(
            after.rotation(), after.translation() + [-0.10, 0.15, 0.08]), POINT, 0.6)
        self.move_hand("back", neutral, OPEN, 0.8)
        self.label("make_contact", "lever", start, touched)
        self.label("maintain_contact", "lever", touched, pushed)
        self.label("break_contact", "lever", pushed, self.t)


def facing_up(X_WO: RigidTransform, n_O, min_up: float = 0.5) -> RigidTransform:
    """X_WO turned about a horizontal axis just enough that the surface with normal n_O
    faces up by at least `min_up` (so the stream can reach a spot on a steep wall)."""
    n_W = X_WO.rotation().multiply(np.asarray(n_O, float))
    if n_W[2] >= min_up:
        return X_WO
    axis = np.cross(n_W, [0.0, 0.0, 1.0])
    angle = math.asin(min_up) - math.asin(float(np.clip(n_W[2], -1, 1)))
    R = RotationMatrix(AngleAxis(angle, axis / np.linalg.norm(axis)))
    return RigidTransform(R.multiply(X_WO.rotation()), X_WO.translation())


def dish_under_stream(kitchen, X_WO: RigidTransform, point_O, drop: float) -> RigidTransform:
    """X_WO translated so that its point `point_O` lies on the stream, `drop` below the
    outlet."""
    out = kitchen.outlet_position
    p = X_WO.rotation().multiply(np.asarray(point_O))
    return RigidTransform(X_WO.rotation(), [out[0] - p[0], out[1] - p[1], out[2] - drop - p[2]])


def rinse_sweep(kitchen, spec, X_WO: RigidTransform, phi0: float = 0.0,
                min_up: float = SWEEP_MIN_UP,
                drop: float = SWEEP_DROP) -> tuple[Callable[[float], RigidTransform], float]:
    """A rinse that washes a bowl's or cup's inner wall wherever its dirt is: the dish at
    X_WO's yaw, moved so that the stream runs once round the wall (`SWEEP_TURNS` turns from
    angle `phi0` about the dish's axis), on the middle of the band dirt lies in, the wall
    there turned to face up (`facing_up`). Returns the dish's pose at progress u in [0, 1]
    and the duration that keeps the stream moving along the wall at `SWEEP_SPEED` (the
    stream's splash washes about a band's width; a spot passes through it in about 2 s)."""
    s_mid = sum(DIRT_BAND) / 2

    def at(u: float) -> RigidTransform:
        p, n = inner_wall(spec, phi0 + 2 * math.pi * SWEEP_TURNS * u, s_mid)
        return dish_under_stream(kitchen, facing_up(X_WO, n, min_up), p, drop)

    p, _ = inner_wall(spec, 0.0, s_mid)
    length = 2 * math.pi * math.hypot(p[0], p[1]) * SWEEP_TURNS
    return at, length / SWEEP_SPEED / (1 - RAMP)


def _along_wires(R_WO: RotationMatrix) -> bool:
    """Whether the dish's x axis (a fork's length) is within 45 degrees of the rack's wires,
    which run along y."""
    return abs(R_WO.col(0)[1]) > math.cos(math.pi / 4)


def rack_turn(spec, R_WO: RotationMatrix) -> RotationMatrix:
    """How a dish is turned to go into the rack: as it was on the counter, except a fork
    lying along the wires, which is turned to lie across them, its tines toward the wall.
    Along the wires a fork is narrower than their gap: on one it rolls off onto its side,
    and between two it lies on the tray, below the wires' tops."""
    if spec.kind != "fork" or not _along_wires(R_WO):
        return R_WO
    x = R_WO.col(0)
    return RotationMatrix.MakeZRotation(-math.atan2(x[1], x[0])).multiply(R_WO)


def rack_rest(k, spec, R_WO: RotationMatrix, jitter: np.ndarray) -> np.ndarray:
    """Where a dish turned to `R_WO` is set down in the rack, its frame O at its base: on
    the wires at the rack's centre moved by `jitter` (x, y), or, where it would balance on
    one wire there (and tip off it), at the nearest place where it rests on two."""
    rx, ry = k.rack_center
    x, y = rx + jitter[0], ry + jitter[1]
    xs, half_wire = rack_wire_xs(k), RACK_WIRE_SIZE[0] / 2
    if spec.kind == "fork":  # its extent across the wires
        half = fork_half_width(spec) if _along_wires(R_WO) else spec.radius
    else:
        half = base_radius(spec)

    def on_two_wires(x: float) -> bool:
        under = xs[np.abs(xs - x) < half + half_wire]
        return bool(np.any(under < x - RACK_BALANCE) and np.any(under > x + RACK_BALANCE))

    if not on_two_wires(x):
        spacing = xs[1] - xs[0]
        rests = [x + d for d in np.arange(-spacing, spacing, 0.001) if on_two_wires(x + d)]
        if not rests:
            raise ValueError(f"the rack has no place where a {spec.kind} {2 * half * 100:.1f} cm "
                             "across rests on two wires")
        x = min(rests, key=lambda c: abs(c - x))
    return np.array([x, y, k.counter_height + (RACK_WIRE_TOP + 0.0005)])


def wash_and_put_away(w: ScriptWriter, dish: str, spec, X_WO0: RigidTransform,
                      X_WP: RigidTransform, gap: float, neutral: RigidTransform,
                      dirt_O: np.ndarray, normals_O: np.ndarray, pour_axis) -> None:
    """Pick the dish by its pinch frame, rinse each dirt spot, pour, put it in the rack."""
    scene, k = w.scene, w.scene.kitchen
    kin = scene.hand_kinematics
    g_open = pinch(kin.pinch_for_gap(0.05))
    g_hold = pinch(kin.pinch_for_gap(gap))
    approach = RigidTransform(X_WP.rotation(), X_WP.translation()
                              + 0.07 * X_WP.rotation().col(2) + [0, 0, 0.03])
    start = w.t
    w.move_hand(f"reach for the {dish}", approach.multiply(kin.X_HP(g_open).inverse()),
                g_open, 1.5)
    w.move_hand(f"fingers around the {dish}", X_WP.multiply(kin.X_HP(g_open).inverse()),
                g_open, 0.6)
    w.set_grip_at(f"grasp the {dish}", X_WP, g_hold, 0.5)
    # Touching: both fingertips within the contact distance of the surfaces they close on.
    touch_gap = gap + 2 * CONTACT_DISTANCE
    grasped = w.when(lambda s: kin.tip_gap(s.grip) <= touch_gap)
    w.held = (dish, w.state.X_WH.inverse().multiply(X_WO0))
    lifted = RigidTransform(X_WO0.rotation(), X_WO0.translation() + [0, 0, 0.12])
    w.move_dish(f"lift the {dish}", lifted, 0.8)
    if spec.kind == "fork":  # Rinse: the tines are small; each dirt spot under the stream.
        order = np.argsort(np.arctan2(dirt_O[:, 1], dirt_O[:, 0])) if len(dirt_O) else []
        for n, i in enumerate(order):
            X = dish_under_stream(k, facing_up(X_WO0, normals_O[i]), dirt_O[i], RINSE_DROP)
            w.move_dish(f"rinse spot {n}", X, 1.2 if n == 0 else 0.5)
            w.hold(f"rinse spot {n} under the water", WASH_TIME * 1.25)
    else:  # Rinse the whole inside, not only this dish's spots: the same sweep washes any.
        sweep, seconds = rinse_sweep(k, spec, X_WO0)
        w.move_dish(f"the {dish} under the water", sweep(0.0), 1.2)
        w.sweep_dish(f"rinse the {dish} round", sweep, seconds)
    # Away from the stream and up to where a fork's rinse ended (5 cm above its spots; from
    # the sweep's depth the flipped bowl met the sink's edge), then flip the wrist to pour.
    here = w.state.dishes[dish]
    rise = 0.05 + (0.0 if spec.kind == "fork" else SWEEP_DROP - RINSE_DROP)
    out_of_stream = RigidTransform(here.rotation(), here.translation() + [-0.12, 0, rise])
    w.move_dish(f"take the {dish} out of the water", out_of_stream, 0.7)
    grip_point = w.state.X_WH.multiply(kin.X_HP(w.state.grip)).translation()
    axis = pour_axis(w.state.dishes[dish], grip_point)
    flip = math.radians(150 if spec.kind in ("bowl", "cup") else 100)  # a fork is shaken dry
    w.rotate_about("pour the water out", grip_point, axis, flip, 1.1)
    w.hold("let it drain", 0.6)
    w.rotate_about("turn it back", grip_point, axis, -flip, 1.0)
    # Into the rack, upright.
    yaw_R = rack_turn(spec, X_WO0.rotation())
    rack = RigidTransform(yaw_R, rack_rest(k, spec, yaw_R, w.jitter(0.01)))
    above = RigidTransform(yaw_R, rack.translation() + [0, 0, 0.15])
    w.move_dish(f"carry the {dish} to the rack", above, 1.6)
    w.move_dish(f"set the {dish} down", rack, 0.8)
    X_WP_now = w.state.X_WH.multiply(kin.X_HP(w.state.grip))
    w.held = None
    w.set_grip_at(f"let go of the {dish}", X_WP_now, g_open, 0.5)
    released = w.when(lambda s: kin.tip_gap(s.grip) > touch_gap)
    up = RigidTransform(w.state.X_WH.rotation(), w.state.X_WH.translation() + [0, 0, 0.12])
    w.move_hand("hand up", up, g_open, 0.6)
    w.move_hand("back", neutral, OPEN, 1.0)
    w.label("make_contact", dish, start, grasped)
    w.label("maintain_contact", dish, grasped, released)
    w.label("break_contact", dish, released, w.t)


def pour_axis_down(axis) -> Callable:
    """The pour axis: `axis`, signed so that turning by a positive angle takes the far side
    of the dish (its centre, seen from the grip) down first."""

    def f(X_WO: RigidTransform, grip_point) -> np.ndarray:
        a = np.asarray(axis(X_WO), float)
        d = X_WO.translation() - np.asarray(grip_point)
        return a if np.cross(a, d)[2] < 0 else -a

    return f


def _frame_yz(y, z, p) -> RigidTransform:
    y = np.asarray(y, float)
    z = np.asarray(z, float)
    return RigidTransform(RotationMatrix(np.column_stack([np.cross(y, z), y, z])), p)


def grasp_frame(spec, X_WO: RigidTransform, toward_xy) -> tuple[RigidTransform, float, Callable]:
    """Where the thumb and index pinch the dish (frame P: y from the index tip to the thumb
    tip, z toward the palm: the fingers reach the pinch from +z, so they pass over the rim or
    around the handle), the gap between the tips, and the pour axis."""
    R = X_WO.rotation().matrix()
    z_W = np.array([0.0, 0.0, 1.0])
    if spec.kind == "bowl":
        c = X_WO.translation()
        u = np.asarray(toward_xy, float) - c[:2]
        u = np.array([*u / np.linalg.norm(u), 0.0])
        # A horizontal pinch 2.2 cm under the rim, across the flared wall (the curled
        # fingers clear the rim).
        r_base = base_radius(spec)
        slope = math.atan2(spec.radius - r_base, spec.height)
        depth = 0.022
        r = spec.radius - spec.wall / 2 - depth * math.tan(slope)
        p = c + r * u + (spec.height - depth) * z_W
        gap = max(spec.wall, 0.006) / math.cos(slope)
        return _frame_yz(u, z_W, p), gap, pour_axis_down(lambda X: np.cross(z_W, u))
    if spec.kind == "cup":  # across the handle's upright bar, the hand outside the handle
        p = X_WO.multiply([spec.radius + 0.026, 0.0, 0.525 * spec.height])
        return _frame_yz(R[:, 1], R[:, 0], p), 0.012, pour_axis_down(
            lambda X: X.rotation().col(1))
    if spec.kind == "fork":  # across the flat handle, fingertips resting on the counter
        p = X_WO.multiply([-0.35 * spec.radius, 0.0, 0.0]) + [0, 0, FINGERS["index"][2]]
        return _frame_yz(R[:, 1], z_W, p), 0.016, pour_axis_down(
            lambda X: X.rotation().col(0))
    raise ValueError(f"no grasp for a {spec.kind}")


def build_script(scene, task: str, rng: np.random.Generator, empty_s: float = 1.0) -> Script:
    """The whole demonstration of `task` in `scene` (a DemoScene with one dish)."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid: {', '.join(TASKS)}")
    (dish, spec), = scene.dishes.items()
    if spec.kind != TASKS[task]:
        raise ValueError(f"task {task} needs a {TASKS[task]}, the scene has a {spec.kind}")
    k = scene.kitchen
    X_WO0 = scene.initial_dish_pose(dish)
    H = k.counter_height
    sx, sy = k.sink_center
    neutral = frame((1.0, 0, -0.3), (0.3, 0, 1.0),
                    np.array([sx - 0.32, sy - 0.12, H + 0.30]) + rng.normal(0, 0.015, 3))
    start = frame((1.0, 0, -0.3), (0.3, 0, 1.0), [sx - 0.55, sy - 0.3, H + 0.35])
    lever0 = scene.initial_lever_angle()
    w = ScriptWriter(scene, rng, State(start, OPEN, {dish: X_WO0}, lever0), empty_s)
    w.move_hand("enter", neutral, OPEN, 1.0)
    w.switch_lever(True, neutral)
    toward = np.array([X_WO0.translation()[0] - 1.0, X_WO0.translation()[1] - 0.35])
    toward += rng.normal(0, 0.1, 2)
    X_WP, gap, pour_axis = grasp_frame(spec, X_WO0, toward)
    dirt, normals = scene.dirt_points(dish)
    wash_and_put_away(w, dish, spec, X_WO0, X_WP, gap, neutral, dirt, normals, pour_axis)
    w.switch_lever(False, neutral)
    w.move_hand("leave", start, OPEN, 1.0)
    w.hold("still", 0.5)
    return w.script

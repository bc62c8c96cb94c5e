"""Alternative desired object poses (paper step j).

The demonstrated object trajectory may not suit the robot: a pose the human's wrist reached
can be out of the arm's reach, or the grasp on a bowl's rim can face away from the robot.
`propose` offers alternatives that keep every contact relation of the demonstration:

- about a symmetry axis (a bowl about its z axis), a full turn in steps: the object looks
  the same, so its trajectory and its contacts with the water, the rack and the counter do
  not change; the grasp moves round the rim;
- small angles about the other axes, on the poses in the air only (those that touch the
  environment at the start or the end stay as they are, so the dish still stands on its
  base), as long as the pose still touches what it touched (the water: the stream still
  falls on the same spot of the dish, within 2 cm);
- less of the demonstration's turn where the object touches nothing, counted from the
  orientation the last contact left it in (on the counter at the start, in the water after
  the rinse): the human's wrist flips a bowl 150 degrees to pour, and 90 empties it too;
  the fork's shake turns it 126 degrees about its handle, and a pinch from above then puts
  the wrist into the counter. The poses in the water and on a support stay as shown;
- lower under the stream, while the object is in the water: the water still falls on the
  same spot (a hand holding a bowl's rim 17 cm under the outlet, where the human's did,
  meets the spout); on the way in and out the drop ramps in near the stream only, so the
  dish is not lowered into the counter it crosses;
- last, and only where none of the above can be carried, another way from the water to
  where the object is set down: of the poses after the rinse that touch nothing, the first
  (the demonstration's way out of the stream) is kept and the rest are dropped, up to the
  descent onto the support (those within DESCENT_RADIUS of where it is set down). Between
  the two the object is lifted OVER m above the higher of them, carried across and let
  down again, as it was held there (`freed`); or, last of all, the motion planner joins
  them with the object in the hand. The contacts stay as shown; the demonstration's way
  between them does not (the fork's shake and its way to the rack under the spout's tip:
  a pinch from above meets the counter in the one and the spout in the other, at every
  grasp; RRT-Connect's way swung the fork up over the faucet, tines down, and on two seeds
  of three it slipped in the pinch).

The first proposal is always the demonstration itself; the rest follow in order of how
little they change it (a grip elsewhere on a symmetric rim counts as almost no change).
Where the object is rinsed, those that keep the stream exactly where it fell on the dish
(the grips round the rim, the drops: the stream falls straight down; and the smaller
turns, which leave the poses in the water as they are) come before those that move it
across the dish within the 2 cm the check allows (the tilts): held tilted 10 degrees, four
of six cups were put away with dirt left (lab seeds 5, 6, 9, 10 at stop 21), both held
6 cm lower were rinsed (seeds 2 and 8).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.framework import LeafSystem

from dishwash.manipulation.messages import StepMemo, step_key

TURN_STEPS = 12  # about a symmetry axis: every 30 degrees
TILTS = np.radians([-10.0, 10.0])  # about the other axes, on the poses in the air
SCALES = (0.75, 0.6)  # less of the demonstration's turn where the object touches nothing
DROPS = (0.06, 0.12, 0.18)  # m lower under the stream (the water still falls on the same spot)
TURN_WEIGHT = 0.05  # of a turn about the symmetry axis in `Proposal.change`, per rad
# m from the stream's axis (horizontally) within which all of a drop applies, and beyond
# which none does: the dish goes lower over the sink only, not while it crosses the counter
DROP_NEAR, DROP_FAR = 0.12, 0.22
DESCENT_RADIUS = 0.10  # m: the poses this near (horizontally) where the object is set down
FREE_WEIGHT = 4.0  # in `Proposal.change`: more than any other change
OVER = (0.2, 0.3)  # m the object is lifted over the kitchen on the way it is `freed`


@dataclass(frozen=True)
class KeyPose:
    """One timed pose of the object trajectory and what the object touches there."""

    time: float
    X_WO: RigidTransform
    touching: tuple = ()  # e.g. ("environment",), ("water",)
    # the way here from the pose before is the motion planner's, not the demonstration's
    joined: bool = False


@dataclass(frozen=True)
class Proposal:
    """An object trajectory (`poses`: where the object itself is to be) and `turn`, the
    angle about its symmetry axis at which the hand is to hold it: for a bowl the same
    trajectory, held elsewhere on its rim."""

    poses: tuple  # of KeyPose
    turn: float = 0.0  # rad about the symmetry axis
    tilt: tuple = (0.0, 0.0)  # rad about the object's x and y axes, in the air
    scale: float = 1.0  # of the turn where it touches nothing, from where a contact left it
    drop: float = 0.0  # m lower while the object is in the water
    free: bool = False  # another way from the water to the support (`freed`)
    over: float = 0.0  # m lifted over the kitchen on that way; 0: the motion planner's way

    @property
    def change(self) -> float:
        """How far the proposal departs from the demonstration. A turn about the symmetry
        axis changes nothing the task sees, only where the hand holds the rim, so it
        weighs little: every grip round the rim comes before a tilt."""
        return (TURN_WEIGHT * abs(np.arctan2(np.sin(self.turn), np.cos(self.turn)))
                + sum(map(abs, self.tilt)) + 2.0 * (1.0 - self.scale) + 3.0 * self.drop
                + self.free * (FREE_WEIGHT + (self.over or 1.0)))

    @property
    def moves_stream(self) -> bool:
        """Whether, in the water, the proposal moves where the stream falls on the dish (a
        tilt does; a drop, a grip round the rim or less of the turn out of the water does
        not)."""
        return any(self.tilt) and any("water" in k.touching for k in self.poses)

    @property
    def variant(self) -> tuple:
        """What the proposal changes besides the grip round the symmetry axis (which a
        chosen grasp already holds): its tilt, the share of the turn, the drop and the way
        from the water (`freed`: lifted `over` the kitchen, or the planner's)."""
        return (tuple(np.round(self.tilt, 9)), self.scale, self.drop, self.free, self.over)

    def grip(self) -> RigidTransform:
        """X_OO': the frame the grasp is given in, turned about the symmetry axis."""
        return RigidTransform(RotationMatrix.MakeZRotation(self.turn))


def tilted(X_WO: RigidTransform, tilt: tuple, centre_O: np.ndarray) -> RigidTransform:
    """X_WO tilted about its own x and y axes through `centre_O` (the dish's middle stays
    where it was)."""
    if not any(tilt):
        return X_WO
    R_tilt = RotationMatrix(RollPitchYaw(tilt[0], tilt[1], 0.0))
    c_W = X_WO.multiply(centre_O)
    R = X_WO.rotation().multiply(R_tilt)
    return RigidTransform(R, c_W - R.multiply(centre_O))


def scaled(X_WO: RigidTransform, R_start: RotationMatrix, scale: float,
           centre_O: np.ndarray) -> RigidTransform:
    """X_WO with only `scale` of its rotation away from R_start, about its centre: a pour
    that tips the dish 150 degrees becomes one of 90 (a dish empties past 75)."""
    if scale == 1.0:
        return X_WO
    delta = X_WO.rotation().multiply(R_start.inverse()).ToAngleAxis()
    R = RotationMatrix(type(delta)(scale * delta.angle(), delta.axis())).multiply(R_start)
    c_W = X_WO.multiply(centre_O)
    return RigidTransform(R, c_W - R.multiply(centre_O))


def keeps_contacts(original: KeyPose, proposed: RigidTransform, stream_xy,
                   tolerance: float = 0.02) -> bool:
    """A pose in the water keeps the stream on the same spot of the dish: the point of the
    dish that the stream's axis crossed (at the dish's height) stays within `tolerance` of
    the axis."""
    if "water" not in original.touching or stream_xy is None:
        return True
    X = original.X_WO
    s_W = np.array([stream_xy[0], stream_xy[1], X.translation()[2]])
    s_new = proposed.multiply(X.inverse().multiply(s_W))
    return bool(np.hypot(s_new[0] - stream_xy[0], s_new[1] - stream_xy[1]) <= tolerance)


def propose(poses: list[KeyPose], symmetry: str, centre_O=(0.0, 0.0, 0.03),
            stream_xy=None, tilt: bool = True) -> list[Proposal]:
    """The demonstration first, then its alternatives in the order the module docstring
    gives; no tilts when `tilt` is False (a lever turns on its hinge only). `stream_xy` is
    where the water stream falls (its axis), for the contact check."""
    centre_O = np.asarray(centre_O, float)
    turns = [0.0]
    if symmetry == "z":
        steps = 2 * np.pi * np.arange(1, TURN_STEPS) / TURN_STEPS
        turns += sorted(steps, key=lambda a: abs(np.arctan2(np.sin(a), np.cos(a))))
    variants = [((0.0, 0.0), 1.0, 0.0)]
    if tilt:
        variants += [((a, 0.0), 1.0, 0.0) for a in TILTS] + [((0.0, a), 1.0, 0.0)
                                                              for a in TILTS]
        variants += [((0.0, 0.0), f, 0.0) for f in SCALES]
    wet = [k.time for k in poses if "water" in k.touching]
    if tilt and wet:
        variants += [((0.0, 0.0), 1.0, h) for h in DROPS]
    # the drop ramps in from where the object leaves its support to where the water meets
    # it, and out again to where it is set down (the way in, under the spout, is as tight)
    on_support = [k.time for k in poses if "environment" in k.touching]
    lift = max([t for t in on_support if wet and t < wet[0]], default=None)
    down = min([t for t in on_support if wet and t > wet[-1]], default=None)
    out = []
    for angles, factor, drop in variants:
        new = []
        R_left = poses[0].X_WO.rotation() if poses else RotationMatrix()
        for k in poses:
            X = k.X_WO
            if k.touching:  # the turn in the air is counted from where a contact left it
                R_left = X.rotation()
            if "environment" not in k.touching:  # in the air
                if not k.touching:  # touching nothing: less of the turn
                    X = scaled(X, R_left, factor, centre_O)
                X = tilted(X, angles, centre_O)
                if drop:
                    X = RigidTransform(X.rotation(), X.translation() - [
                        0.0, 0.0, drop * _drop_fraction(k.time, wet, lift, down)
                        * _near_stream(X.translation(), stream_xy, "water" in k.touching)])
            if not keeps_contacts(k, X, stream_xy):
                break
            new.append(KeyPose(k.time, X, k.touching))
        else:
            out += [Proposal(tuple(new), float(turn), angles, factor, drop) for turn in turns]
    for over in (*OVER, 0.0):
        if (way := freed(poses, over)) is not None:
            out += [Proposal(tuple(way), float(turn), free=True, over=over) for turn in turns]
    return sorted(out, key=lambda p: (p.free, p.moves_stream, p.change))


def freed(poses: list[KeyPose], over: float = 0.0) -> list[KeyPose] | None:
    """The poses with those after the last in the water that touch nothing dropped, but
    for the first (out of the stream as the demonstration left it: the planner's way, from
    there, keeps out of it), up to the descent onto the support the object is set down on
    next (the poses within DESCENT_RADIUS of it, horizontally). With `over`, two poses take
    their place: the way out and the descent's first pose raised `over` m above the higher
    of the two, at a third and two thirds of the time between them; without, the first of
    the descent is `joined` (the motion planner's way). None where there is no water, no
    support after it, or nothing in between to drop."""
    wet = [i for i, k in enumerate(poses) if "water" in k.touching]
    if not wet:
        return None
    last = wet[-1]
    down = next((i for i in range(last + 1, len(poses))
                 if "environment" in poses[i].touching), None)
    if down is None:
        return None
    p_down = poses[down].X_WO.translation()[:2]
    first = down
    while first - 1 > last and not poses[first - 1].touching and np.hypot(
            *(poses[first - 1].X_WO.translation()[:2] - p_down)) <= DESCENT_RADIUS:
        first -= 1
    if first <= last + 2:
        return None
    a, b = poses[last + 1], poses[first]
    if over:
        z = max(a.X_WO.translation()[2], b.X_WO.translation()[2]) + over
        across = [KeyPose(a.time + (b.time - a.time) * f, RigidTransform(
            k.X_WO.rotation(), [*k.X_WO.translation()[:2], z])) for f, k in ((1 / 3, a),
                                                                              (2 / 3, b))]
        return [*poses[:last + 2], *across, *poses[first:]]
    return [*poses[:last + 2], KeyPose(b.time, b.X_WO, b.touching, joined=True),
            *poses[first + 1:]]


def _drop_fraction(t: float, wet: list, lift: float | None, down: float | None) -> float:
    """How much of a drop applies at time t: all of it while in the water, ramping from 0
    at `lift` (None: from the start) and back to 0 at `down` (None: to the end)."""
    if wet[0] <= t <= wet[-1]:
        return 1.0
    if t < wet[0]:
        return 1.0 if lift is None else float(np.clip((t - lift) / (wet[0] - lift), 0, 1))
    return 1.0 if down is None else float(np.clip((down - t) / (down - wet[-1]), 0, 1))


def _near_stream(p_W: np.ndarray, stream_xy, wet: bool) -> float:
    """How much of a drop applies by where the object is: all of it in the water or within
    DROP_NEAR of the stream's axis, none beyond DROP_FAR (or all, where the stream is not
    known)."""
    if wet or stream_xy is None:
        return 1.0
    d = float(np.hypot(p_W[0] - stream_xy[0], p_W[1] - stream_xy[1]))
    return float(np.clip((DROP_FAR - d) / (DROP_FAR - DROP_NEAR), 0.0, 1.0))


class PoseProposer(LeafSystem):
    """Alternative object trajectories for the executor's current request.

    .. pydrake_system::

        name: PoseProposer
        input_ports:
        - request
        output_ports:
        - proposals

    `request` is the PolicyExecutor's `PlanRequest` (its key poses, the object's symmetry,
    whether it may be tilted, where the perceived water stream falls); `proposals` is (step,
    [Proposal]), the demonstrated trajectory first. Poses are object poses in the world
    frame.
    """

    def __init__(self):
        super().__init__()
        self._memo = StepMemo()
        self._request = self.DeclareAbstractInputPort("request", AbstractValue.Make(object()))
        self.DeclareAbstractOutputPort("proposals", lambda: AbstractValue.Make((-1, [])),
                                       self._calc, prerequisites_of_calc={
                                           self._request.ticket()})

    def _calc(self, context, output) -> None:
        r = self._request.Eval(context)
        # Turns about the symmetry axis choose where the hand holds the object: a follow
        # carries it in the grip the reach chose (and the IK turns it about the axis).
        symmetry = r.symmetry if r.kind != "follow" else "none"
        output.set_value(self._memo.get(step_key(r), lambda: (r.step, propose(
            list(r.poses), symmetry, stream_xy=r.stream_xy, tilt=r.tilt) if r.poses else [])))

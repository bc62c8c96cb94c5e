"""The IkSolver and the RrtConnectPlanner systems (paper step k), over the algorithms of
`planning` and the reconstructed-mesh models of `planning_model`.

IkSolver: for the executor's step, joint configurations for the hand's tcp. A reach tries
the proposals in turn and, in each, the grasp candidates best first; a grasp is taken only
if it also carries the object along the whole maintained contact that follows (checked on a
few of its key poses, then along all of it as the follow solves it), so the robot does not
pick up a bowl it then cannot rinse. A follow
solves IK along the object's key poses in the hand and joins the arm's branch changes by
RRT-Connect with the object in the hand; a proposal whose carry collides gives way to the
next, and of those whose carry is clear the one with the fewest branch changes is joined
first (the next if its join fails). RrtConnectPlanner links the step's start
configuration to the IK solutions by RRT-Connect where they are not already joined, and
checks every segment at fine resolution. Either reports a motion planning failure when no
proposal works. A push that reached its contact clear and could not push from the arm's
configuration there is tried again, once every pair was, from other configurations at
the same contact.
"""

from __future__ import annotations

import itertools
import logging
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem

from dishwash.learning.waypoints import interpolate
from dishwash.manipulation.grasps import SUPPORT_PRESS, Grasp
from dishwash.manipulation.messages import MeshBody, StepMemo, step_key
from dishwash.manipulation.planning import pose_error, rrt_connect, solve_ik_path
from dishwash.manipulation.planning_model import build_planning_model, densify
from dishwash.manipulation.retiming import JointPath

logger = logging.getLogger(__name__)

FEASIBILITY_POSES = 6  # key poses of the maintained contact checked while choosing a grasp
MAX_TRIES = 60  # (proposal, grasp) pairs tried for one reach
GRASPS_PER_PROPOSAL = 4  # the best grasps tried with each proposal
# random starts for each push that reached its contact clear and could not push, after every
# pair was tried (`_other_configuration`)
PUSH_RESTARTS = 6
MAX_JUMP = 0.5  # rad between successive IK answers of a carried path before RRT joins them
FILL_DEPTH = 3  # halvings of a carried step whose joint segment collides (_fill_in)
# m a retreat may start inside the reconstructed kitchen, and back out along its approach
# (`_backs_out`): the fingers let go where the dish stands, on the support's reconstruction
BACK_OUT_DEPTH = 0.005
PADDING = 0.003  # m kept between the robot and the reconstructed kitchen
# m kept between the arm's links (below the wrist) and the reconstructed kitchen. At PADDING,
# cup seed 3 (stop 48) grazed the true sink's side wall with fr3_link5 while rinsing: its
# planned path kept 3.9 mm from the reconstruction (thicker than the wall there), and the PD
# arm ran 0.020 rad off that path (joint 1 0.014 rad behind), about 9 mm at the forearm.
ARM_PADDING = 0.013
# m/s the hand backs out along its approach after letting go (the demonstrator's hand took
# 1.6-1.9 s to leave the dishes). Time-optimal (8 cm in 1.3 s), with a finger still on the
# cup's handle, the measured hand left the planned line by 18 mm sideways within 0.6 s and
# dragged the cup it had let go over (cup seed 5, stop 22); at this speed the same drag
# began and the cup fell back upright.
RETREAT_SPEED = 0.04
# m: the fingers' padding to the reconstructed kitchen while they pinch a flat dish from the
# counter (Grasp.support): their tips aim SUPPORT_PRESS below its top, and the pads' spheres
# reach 2 mm past the fingers' boxes. The hand and the arm keep PADDING, and the fingers are
# checked at PADDING wherever the dish is in the air (`_carried_free`).
FINGERS_ON_SUPPORT = -(SUPPORT_PRESS + 0.006)
KINEMATIC_RETRIES = 4  # more random seeds for a single pose whose first answer collides
# rad a held bowl may turn about its axis, in the water, from the turn it entered with: the
# demonstration's sweep runs 1.1 times round its wall (396 degrees), so a turn kept within
# this leaves the stream going round all of it (`_follow_ik`)
WET_TURN = np.radians(15.0)
# rad the hand may tilt from a carried pose in the air (not in the water, not on a support)
# where the pose itself is reachable only in collision: a held dish's orientation is learned
# only to some degrees (README, "held objects": the fork's median error 10 degrees, the
# bowl's and the cup's p95 8.6 and 8.4), and passing under the spout a few degrees clear the
# hand of it (`_follow_ik`)
AIR_TILT = 0.15
# m/s and rad/s: the most the hand moves and turns on an RRT-Connect join with the object in
# it (`_join_jumps`). The demonstration's times, spread over a join's added configurations,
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
# m more that a move with nothing in the hand (to a step's first configuration, and home)
# keeps the robot from the kitchen where it can (`transit`). The FR3's joint PD lags its
# command on such a move, where it goes as fast as its limits let it: bowl seed 2 (stop 42),
# on its way home from the lever, 0.019 rad behind on joint 1, put a finger on the faucet
# the command passed 7.6 mm from. TRANSIT_ITERATIONS: RRT-Connect's iterations at it,
# before the move is planned at the planner's own margin.
TRANSIT_MARGIN = 0.02
TRANSIT_ITERATIONS = 1000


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
    kept_turn: bool = False  # a follow's held bowl kept its turn in the water (`_follow_ik`)
    # for a follow: the configurations the way to which is left to RRT-Connect (`freed`)
    joined: tuple = ()


class _Models:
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


def _solve_path(models: _Models, model, poses: list, q_seed, rng, **kw):
    """IK along `poses` on the robot alone first (fast, and it converges where the
    distance constraints to a hundred convex parts often do not), kept if every answer is
    clear of the kitchen in `model` (for one pose, from a few more random seeds too);
    otherwise IK with the distance constraints."""
    kinematic = models.get((), (), model.opening)
    # The arm has one joint to spare: from other starts the same tcp pose is reached with
    # the elbow elsewhere, which may be clear where the first answer was not.
    seeds = [q_seed, *rng.uniform(kinematic.lower, kinematic.upper,
                                  size=(KINEMATIC_RETRIES if len(poses) == 1 else 0, 7))]
    for seed in seeds:
        r = solve_ik_path(kinematic, poses, seed, rng=rng, **kw)
        if not r.success:
            break  # the tcp pose itself is out of reach: other seeds found none either
        if all(model.config_free(q) for q in r.q):
            return r
    return solve_ik_path(model, poses, q_seed, rng=rng, **kw)


def _reachable(models: _Models, model, X_WG, seeds, rng, free_axis=None, air=False):
    """Is the tcp pose reachable clear of the kitchen (turned about `free_axis` if given),
    from any of the seeds (then random starts)? In the `air`, tilted up to AIR_TILT if
    need be (as `_follow_ik`)."""
    r = None
    for seed in seeds:
        r = _solve_path(models, model, [X_WG], seed, rng, starts=2, min_distance=0.0,
                        free_axis=free_axis)
        if r.success:
            return r
    for seed in seeds if air else ():
        if (t := _tilted(models, model, X_WG, seed, rng, max_jump=None)) is not None:
            return t
    return r


def _tilts(X_WG: RigidTransform) -> list[RigidTransform]:
    """X_WG tilted about horizontal axes through the tcp (eight round), by half AIR_TILT,
    then by AIR_TILT."""
    return [RigidTransform(RotationMatrix(AngleAxis(angle, [np.cos(phi), np.sin(phi), 0.0]))
                           .multiply(X_WG.rotation()), X_WG.translation())
            for angle in (AIR_TILT / 2, AIR_TILT) for phi in np.arange(8) * np.pi / 4]


def _tilted(models: _Models, model, X_WG, q_seed, rng, max_jump: float | None = MAX_JUMP):
    """An answer clear of the kitchen in `model` for X_WG tilted (`_tilts`, the least tilt
    first), from q_seed and within `max_jump` of it if given; None if no tilt has one. IK on
    the robot alone: in the distance-constrained IK, a start in collision seldom finds the
    tilt that clears it."""
    kinematic = models.get((), (), model.opening)
    for X in _tilts(X_WG):
        r = solve_ik_path(kinematic, [X], q_seed, rng=rng, starts=1, min_distance=0.0)
        if r.success and model.config_free(r.q[0]) and (
                max_jump is None or np.max(np.abs(r.q[0] - q_seed)) <= max_jump):
            return r
    return None


def _free_axis(request, grasp: Grasp) -> tuple | None:
    """For a held object symmetric about its z axis (a bowl): that axis in the tcp frame,
    (point, direction), about which the carry may turn it (the same bowl, the hand elsewhere
    round it: under a spout the hand can swing aside). None otherwise."""
    if request.symmetry != "z" or grasp.push:
        return None
    X_GO = grasp.X_OG.inverse()  # a grip round the axis turns about it: the same line
    return X_GO.translation(), X_GO.rotation().col(2)


def _last_grasp(request) -> Grasp | None:
    """The grasp a move after letting go backs out of (its fingertips may rest on the rack)."""
    return request.grasps[0] if request.grasps else None


def _without_held(bodies: tuple) -> tuple:
    return tuple(b for b in bodies if b.parent != "hand")


def _in_hand(request, X_OG: RigidTransform) -> MeshBody:
    """The reach's object as the follow carries it: in the hand, held at X_OG (the grasp
    in the object's frame)."""
    body = next(b for b in request.bodies if b.name in request.touching)
    return MeshBody(body.name, body.parts, X_OG.inverse(), "hand")


def _subsample(items: list, n: int) -> list:
    if len(items) <= n:
        return list(items)
    return [items[int(round(i))] for i in np.linspace(0, len(items) - 1, n)]


def plan_ik(request, proposals: list, models: _Models, rng: np.random.Generator) -> IkPlan:
    """The IkSolver's algorithm for one PlanRequest."""
    step = request.step
    if request.kind == "hold":
        return IkPlan(step, np.asarray([request.q_start]))
    if request.kind == "move":
        model = models.get(_without_held(request.bodies), request.touching,
                           request.opening, _last_grasp(request))
        if request.retreat <= 0:
            return IkPlan(step, np.asarray([request.q_start]))
        X = model.X_WG(request.q_start)
        goals = [RigidTransform(X.rotation(), X.translation()
                                - request.retreat * X.rotation().col(2))]
        r = _solve_path(models, model, goals, request.q_start, rng, min_distance=0.0)
        if not r.success:
            return IkPlan(step, failure=f"motion planning: IK for the retreat ({r.reason})")
        return IkPlan(step, np.asarray(r.q))
    if request.kind == "reach":
        return _plan_reach(request, proposals, models, rng)
    if request.kind == "follow":
        return _plan_follow(request, proposals, models, rng)
    return IkPlan(step, failure=f"other: unknown request kind {request.kind!r}")


def _plan_reach(request, proposals, models, rng) -> IkPlan:
    tried, reasons, pushes = 0, [], []
    regular = [p for p in proposals if not p.free]
    per_proposal = max(GRASPS_PER_PROPOSAL, MAX_TRIES // max(1, len(regular)))
    # the freed proposals last, past the others' MAX_TRIES: only where none of them carries
    pairs = [(p, g) for p in regular for g in request.grasps[:per_proposal]][:MAX_TRIES] + [
        (p, g) for p in proposals if p.free for g in request.grasps[:GRASPS_PER_PROPOSAL]]
    for proposal, grasp in pairs:
        tried += 1
        if plan := _try_pair(request, proposal, grasp, models, rng, tried, reasons):
            return plan
        if grasp.push and reasons[-1].startswith("carrying"):
            pushes.append((proposal, grasp))
    # then the pushes that reached the lever clear and could not push it, each from other
    # configurations of the arm at the same contact (`_other_configuration`)
    for (proposal, grasp), _ in itertools.product(pushes, range(PUSH_RESTARTS)):
        if (q := _other_configuration(request, proposal, grasp, models, rng)) is not None:
            tried += 1
            if plan := _try_pair(request, proposal, grasp, models, rng, tried, reasons, q):
                return plan
    return IkPlan(request.step, failure="motion planning: no proposal lets the arm "
                  f"{request.label} ({tried} tried: {_counted(reasons, 3) or 'no proposal'})",
                  tried=tried)


def _carry_bodies(request) -> tuple:
    """The reach's bodies as its carry meets them: the object touched is in the hand (or,
    pushed, goes with the finger), not where it stood."""
    return tuple(b for b in _without_held(request.bodies) if b.name not in request.touching)


def _other_configuration(request, proposal, grasp, models, rng) -> np.ndarray | None:
    """Another configuration of the arm at a push's contact: IK on the robot alone from a
    random start, None unless it is clear of the kitchen. From the step's start, the
    approach's IK finds the same one each time, and from there the arm's branch may leave
    the lever's turn no way that is clear, while another branch at the same contact has
    one: fork and cup seed 3 (stop 39) were refused all 52 pairs so, 8 of them clear at
    the contact; the 17th, planned again with other random draws, was taken once in three."""
    X_WG = proposal.poses[0].X_WO.multiply(proposal.grip().multiply(grasp.X_OG))
    kinematic = models.get((), (), grasp.opening)
    r = solve_ik_path(kinematic, [X_WG], rng.uniform(kinematic.lower, kinematic.upper),
                      rng=rng, starts=1, min_distance=0.0)
    model = models.get(request.bodies, request.touching, grasp.opening, grasp)
    if not r.success or not model.config_free(r.q[0]):
        return None
    return np.asarray(r.q[0])


def _try_pair(request, proposal, grasp, models, rng, tried: int, reasons: list,
              q_seed=None) -> IkPlan | None:
    """The reach by one (proposal, grasp) pair, its approach solved from `q_seed` (the
    step's start if None); None, with why appended to `reasons`, if the pair is refused."""
    X_ref = request.poses[0].X_WO
    X_WO = proposal.poses[0].X_WO
    reach_model = models.get(request.bodies, request.touching, grasp.opening, grasp)
    X_OG = proposal.grip().multiply(grasp.X_OG)
    X_WG = X_WO.multiply(X_OG)
    # The grasp first (the hardest pose, near the support), then back out along
    # the approach, each seeded from the last: the path in is that, reversed.
    r = _solve_path(models, reach_model, grasp.approach(X_WG)[::-1],
                    request.q_start if q_seed is None else q_seed,
                    rng, starts=6)
    if not r.success:
        reasons.append(f"{r.reason} at approach pose {r.failed_index}")
        return None
    r = replace(r, q=np.asarray(r.q)[::-1])
    strict = models.get(request.bodies, (), grasp.opening)
    # the coarse convex parts cap a bowl's opening, so only before it
    if not all(strict.config_free(q) for q in r.q[:grasp.clear_poses]):
        reasons.append("the approach meets the object")
        return None
    if not reach_model.path_free(r.q):  # as the path planner will check it
        reasons.append("the approach collides between its poses")
        return None
    follow = _sliding([k.X_WO.multiply(X_OG) for k in proposal.poses[1:]], X_WG,
                      grasp.push)
    if follow:
        # carried, the object is in the hand, not where it stood
        carry_bodies = _carry_bodies(request)
        carry = models.get(carry_bodies, (), max(grasp.width, 0.0), grasp)
        axis = _free_axis(request, grasp)
        keys = _subsample(list(zip(follow, proposal.poses[1:], strict=True)),
                          FEASIBILITY_POSES)
        bad = next(((k, f) for k, (X, key) in enumerate(keys)
                    if not (f := _reachable(models, carry, X, (r.q[-1], request.q_start),
                                            rng, axis, air=not key.touching)).success),
                   None)
        if bad is not None:
            reasons.append(f"carrying: key pose {bad[0]}: {bad[1].reason}")
            return None
        # then the whole way, as the follow will solve it: from the grasp, each
        # pose seeded from the last (a few separate poses can each be reachable
        # while no one arm motion passes through them all)
        dense, air, wet, times, joined = _dense(proposal.poses, X_OG)
        dense, dry = _sliding(dense, X_WG, grasp.push), _dry(air, wet)
        q_carry, why, reached = _follow_ik(models, carry, dense, r.q[-1], rng,
                                           free_axis=axis, wet=wet, X_OG=X_OG,
                                           air=dry, held=not grasp.push)
        if why and axis is not None and any(wet):  # as the follow falls back
            q_carry, why, reached = _follow_ik(models, carry, dense, r.q[-1], rng,
                                               free_axis=axis, air=dry,
                                               held=not grasp.push)
        if why:
            reasons.append(f"carrying: {why}")
            return None
        if grasp.push and _branch_changes(np.vstack([r.q[-1], q_carry])):
            # RRT-Connect would join it with the finger off the lever (fork seed 6,
            # stop 30: the water never came on)
            reasons.append("carrying: the push changes the arm's branch")
            return None
        # filled in as the follow fills it in, and checked along its segments as the
        # follow checks it
        q_in, air_in, wet_in, _, joined_in = _fill_in(
            models, carry, reached, air, wet, times, q_carry, rng, joined=joined)
        if grasp.push:
            # (bowl seeds 5 and 7, stop 39: every configuration clear, the step between two
            # passed a finger 2 mm from the faucet, and the follow refused the push)
            pushing = models.get(request.bodies, request.touching, max(grasp.width, 0.0))
            if not _held_free(pushing, q_in, air_in, over_jumps=False, joined=joined_in):
                reasons.append("carrying: the push collides between its configurations")
                return None
        # With the object in the hand, the carry must clear the kitchen too (fork seed 1,
        # stop 18: the arm passed, the fork's model did not; the follow refused it after
        # the pinch).
        else:
            in_hand = (*carry_bodies, _in_hand(request, X_OG))
            held = models.get(in_hand, (), max(grasp.width, 0.0))
            if not _held_free(held, q_in, air_in, over_jumps=False, joined=joined_in):
                reasons.append("carrying: with the object in the hand, the carry "
                               "collides")
                return None
            stream = _stream_model(request, in_hand, grasp.width, models)
            if not _kept_out(stream, q_in, air_in, wet_in, over_jumps=False,
                             joined=joined_in):
                reasons.append("carrying: rinsed, the object passes under the stream "
                               "again")
                return None
            # the way the planner is left must exist, with the object in the hand,
            # planned as the follow's join will plan it
            out = _out_of_stream(stream, q_in, air_in, wet_in)
            if any(rrt_connect(_join_model(held, stream, out, k), q_in[k - 1], q_in[k],
                               rng=rng) is None
                   for k in range(1, len(q_in)) if joined_in[k]):
                reasons.append("carrying: no way with the object in the hand from "
                               "the water to where it is set down")
                return None
    else:
        q_carry = None
    # the grasp in the request's frame (the start pose is never tilted)
    X_OG = X_ref.inverse().multiply(X_WO).multiply(X_OG)
    logger.info("reach: proposal %s, turn %.0f deg, taken at pair %d (before it: %s)",
                proposal.variant, np.degrees(proposal.turn), tried,
                _counted(reasons) or "none")
    return IkPlan(request.step, np.asarray(r.q), replace(grasp, X_OG=X_OG), tried=tried,
                  carry=(proposal.variant, q_carry) if q_carry is not None else ())


def _counted(reasons: list, most: int | None = None) -> str:
    """The reasons pairs were refused, counted ("21× carrying: in collision; …")."""
    counts = Counter(r.split(" at ")[0] if r.startswith("carrying") else r for r in reasons)
    return "; ".join(f"{n}× {r}" for r, n in counts.most_common(most))


def _sliding(tcp_poses: list, X_start: RigidTransform, push: bool) -> list:
    """A push slides on the surface: the tcp follows the point it pushes and keeps its
    start orientation (turned with a lever that tips 35 degrees, the hand would swing into
    the faucet's spout). A grasp holds: the poses as they are."""
    if not push:
        return tcp_poses
    return [RigidTransform(X_start.rotation(), X.translation()) for X in tcp_poses]


def _dense(key_poses, X_OG: RigidTransform, step: float = 0.03, turn: float = 0.15):
    """The tcp poses along the object's key poses, with poses interpolated between them so
    that no two follow each other more than `step` m or `turn` rad apart (IK seeded from
    the last answer then stays on one branch), which of them are in the air, which in the
    water, the demonstration's time at each, and which are `joined` (the way to them is
    the motion planner's: nothing is interpolated on it)."""
    out, air, wet, times, joined = [], [], [], [], []
    for k, (a, b) in enumerate(zip(key_poses[:-1], key_poses[1:], strict=True)):
        d = np.linalg.norm(b.X_WO.translation() - a.X_WO.translation())
        angle = a.X_WO.rotation().InvertAndCompose(b.X_WO.rotation()).ToAngleAxis().angle()
        n = 1 if b.joined else max(1, int(np.ceil(max(d / step, angle / turn))))
        for i in range(n):
            joined.append(a.joined and i == 0)
            out.append(interpolate(a.X_WO, b.X_WO, i / n).multiply(X_OG))
            air.append("environment" not in a.touching or (i > 0 and "environment" not in
                                                           b.touching))
            wet.append("water" in a.touching and (i == 0 or "water" in b.touching))
            times.append(a.time + (b.time - a.time) * i / n)
        if k == len(key_poses) - 2:
            out.append(b.X_WO.multiply(X_OG))
            air.append("environment" not in b.touching)
            wet.append("water" in b.touching)
            times.append(b.time)
            joined.append(b.joined)
    if len(key_poses) == 1:
        out = [key_poses[0].X_WO.multiply(X_OG)]
        air, wet = ["environment" not in key_poses[0].touching], ["water" in
                                                                  key_poses[0].touching]
        times, joined = [key_poses[0].time], [False]
    return out, air, wet, times, joined


def _dry(air: list, wet: list) -> list:
    """Which of `_dense`'s poses are in the air and out of the water."""
    return [a and not w for a, w in zip(air, wet, strict=True)]


def _swing(a: np.ndarray) -> RotationMatrix:
    """The least rotation that takes the world's z axis to the direction `a`."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    c = np.cross([0.0, 0.0, 1.0], a)
    s = float(np.linalg.norm(c))
    if s < 1e-9:
        return RotationMatrix() if a[2] > 0 else RotationMatrix.MakeXRotation(np.pi)
    return RotationMatrix(AngleAxis(float(np.arctan2(s, a[2])), c / s))


def upright_turn(R_WO: RotationMatrix) -> float:
    """psi with R_WO = _swing(R_WO's z axis) Rz(psi): how far the object is turned about its
    own axis, measured as if it were tipped back upright the shortest way."""
    M = _swing(R_WO.col(2)).inverse().multiply(R_WO).matrix()
    return float(np.arctan2(M[1, 0], M[0, 0]))


def in_water_turn(X_WO: RigidTransform, psi: float) -> RigidTransform:
    """X_WO with its turn about its own axis set to `psi` (`upright_turn`), its axis and
    origin kept: the demonstration tips the dish about horizontal axes only, so that the
    stream runs round its wall as the tip goes round."""
    return RigidTransform(_swing(X_WO.rotation().col(2)).multiply(
        RotationMatrix.MakeZRotation(psi)), X_WO.translation())


def _follow_ik(models: _Models, model, poses: list, q_start, rng, seeds=None,
               free_axis=None, wet=None, X_OG: RigidTransform | None = None,
               air=None, held: bool = False) -> tuple:
    """IK along the dense tcp poses, each seeded from the last answer; where that fails or
    jumps, from `seeds[i]` if given (the reach's answer for the same pose), then a
    multi-start at that pose (the arm changes branch there, and the path planner joins the
    two by RRT-Connect with the object in the hand). With `free_axis`, each pose may turn
    about it (`solve_ik`), the turn chosen near the last answer; except in the water
    (`wet[i]`, the grasp being `X_OG` in the object frame): there the dish keeps, within
    WET_TURN, the turn about its axis it entered the water with (`in_water_turn`). Turned
    freely, the bowl turns under the hand as the arm keeps still, and the stream stays on
    part of its wall (the bowl is symmetric, its dirt is not). Where a pose in the air
    (`air[i]`: on no support and not in the water) has no answer at all, the hand may tilt
    up to AIR_TILT from it (`_tilted`, on the last answer's branch). For an object `held`
    in the hand, each branch change in the air is then moved back to where the arm is
    clearest (`_raised_joins`; not for a push: the finger stays on the lever). Returns (q,
    reason, the tcp poses reached)."""
    out, reached, previous = [], [], np.asarray(q_start)
    psi = None

    def off_branch(r) -> bool:
        return not r.success or _jumps(previous, r.q[0])

    for i, X in enumerate(poses):
        turn = None
        if free_axis is not None and wet is not None and wet[i]:
            X_GO = X_OG.inverse()
            if psi is None:  # entering the water: as the arm holds the dish now
                psi = upright_turn(model.X_WG(previous).multiply(X_GO).rotation())
            X, turn = in_water_turn(X.multiply(X_GO), psi).multiply(X_OG), WET_TURN
        else:
            psi = None
        kw = dict(min_distance=0.0, free_axis=free_axis, turn_tolerance=turn)
        r = _solve_path(models, model, [X], previous, rng, starts=1, **kw)
        if seeds is not None and off_branch(r):
            r = _solve_path(models, model, [X], seeds[i], rng, starts=1, **kw)
        if off_branch(r):
            r = _solve_path(models, model, [X], previous, rng, starts=4, **kw)
        tilted = False
        if not r.success and air is not None and air[i]:
            if (t := _tilted(models, model, X, previous, rng)) is not None:
                r, tilted = t, True
        if not r.success:
            return None, f"{r.reason.split(': ', 1)[-1]} at key pose {i}", []
        out.append(np.asarray(r.q[0]))
        reached.append(X if free_axis is None and not tilted else model.X_WG(out[-1]))
        previous = out[-1]
    if held and air is not None:
        out, reached = _raised_joins(models, model, poses, out, reached, air, rng, free_axis)
    return np.asarray(out), "", reached


def _raised_joins(models: _Models, model, poses: list, q: list, reached: list, air, rng,
                  free_axis=None) -> tuple[list, list]:
    """Each branch change of a carried path, moved back to where the arm is farthest from
    the kitchen: the later branch solved back along the poses in the air before it (each
    seeded from the one after, clear of the kitchen, no jump), and the change put at the
    pose where the nearer of its two configurations to the kitchen is farthest from it.
    Solved forward, the arm changes branch where the seeded answer gives out, which for the
    fork was as it came down onto the rack: RRT-Connect's join there swung it tilted 127
    degrees past the rack's far rail and into it (fork seed 7, stop 30). Returns (q,
    reached)."""
    q, reached = list(q), list(reached)
    j = len(q) - 1
    while j >= 1:
        if not (air[j] and _jumps(q[j - 1], q[j])):
            j -= 1
            continue
        later = {j: q[j]}
        i = j - 1
        while i >= 1 and air[i] and air[i - 1]:
            r = _solve_path(models, model, [poses[i]], later[i + 1], rng, starts=1,
                            min_distance=0.0, free_axis=free_axis)
            if not r.success or _jumps(later[i + 1], r.q[0]) or not model.config_free(r.q[0]):
                break
            later[i] = np.asarray(r.q[0])
            i -= 1
        k = max(later, key=lambda i: min(model.clearance(q[i - 1]), model.clearance(later[i])))
        for i in range(k, j):
            q[i] = later[i]
            reached[i] = poses[i] if free_axis is None else model.X_WG(later[i])
        j = k - 1
    return q, reached


def _plan_follow(request, proposals, models, rng) -> IkPlan:
    grasp = request.grasps[0]
    model = models.get(_without_held(request.bodies), request.touching, grasp.width, grasp)
    reasons = []
    checked, q_checked = request.carry or (None, None)
    # the one the reach checked first, from the configurations it found
    proposals = sorted(proposals[:MAX_TRIES], key=lambda p: p.variant != checked)
    # the freed ones (`freed`) only where no other is clear, unless the reach checked one
    freed_ = [p for p in proposals if p.free and p.variant != checked]
    proposals = [p for p in proposals if not p.free or p.variant == checked]
    axis = _free_axis(request, grasp)
    # A bowl keeps its turn in the water where some proposal lets it (`_follow_ik`); where
    # none does, it turns freely: the stream may then miss part of its wall, but it is rinsed.
    in_water = axis is not None and any("water" in k.touching for p in proposals
                                        for k in p.poses)
    tried = 0
    passes = [(True, proposals), (False, proposals)] if in_water else [(False, proposals)]
    for keep_turn, batch in passes + ([(False, freed_)] if freed_ else []):
        if in_water and not keep_turn and batch is proposals:
            logger.info("follow: no proposal lets the bowl keep its turn in the water (%d "
                        "tried; first: %s); its turn is free", len(reasons), reasons[0])
        # (branch changes, proposal, plan) of the carries that are clear, joined fewest
        # branch changes first, in proposal order among equals: each is an RRT-Connect
        # detour off the demonstrated path (bowl seed 8: eleven, 547 configurations added
        # to 129, where the pour's scaled turn had none)
        clear = []
        for proposal in batch:
            tried += 1
            X_OG = proposal.grip().multiply(grasp.X_OG)
            poses, air, wet, times, joined = _dense(proposal.poses, X_OG)
            poses = _sliding(poses, poses[0], grasp.push)
            seeds = q_checked if (proposal.variant == checked and q_checked is not None
                                  and len(q_checked) == len(poses)) else None
            q, why, reached = _follow_ik(models, model, poses, request.q_start, rng, seeds,
                                         axis, wet if keep_turn else None, X_OG,
                                         _dry(air, wet), held=not grasp.push)
            if q is None and seeds is not None and not (in_water and keep_turn):
                # The reach found this carry whole; solved again from other random starts it
                # can fail (cup seed 9, stop 23: at dense pose 80 of 108, where the replay of
                # the same request passes). The reach's own configurations, from where the arm
                # is, keep its promise; the checks below still apply.
                logger.info("follow: %s; the reach's configurations taken instead", why)
                q = np.vstack([np.asarray(request.q_start)[None], seeds[1:]])
                reached = [model.X_WG(qi) for qi in q]
            if q is not None:
                # between the poses reached (turned about the free axis as the IK chose)
                q, q_air, q_wet, q_times, q_joined = _fill_in(models, model, reached, air, wet,
                                                              times, q, rng, joined=joined)
                plan = IkPlan(request.step, q, grasp, tried=tried, air=q_air, wet=q_wet,
                              times=q_times, kept_turn=keep_turn and any(wet),
                              joined=q_joined if any(q_joined) else ())
                if not _carried_free(request, plan, models, over_jumps=False):
                    # the object itself meets the kitchen on this proposal (cup seed 1:
                    # lowered under the stream, it crossed the sink's rim 1 mm off); the
                    # next may not
                    why = "the held object collides while it is carried"
                elif not _kept_out(_stream_model(request, request.bodies, grasp.width, models),
                                   plan.q, plan.air, plan.wet, over_jumps=False,
                                   joined=plan.joined):
                    why = "rinsed, the held object passes under the stream again"
                else:
                    clear.append((_branch_changes(plan.q), proposal, plan))
                    if clear[-1][0] == 0 or proposal.free:
                        # nothing to join: no other can do better; or a freed one, tried
                        # only where every other failed (in the reach, or here)
                        break
                    continue
            reasons.append(why)
        for changes, proposal, plan in sorted(clear, key=lambda c: c[0]):  # stable
            if (joined := _join_jumps(request, plan, models, rng)) is not None:
                logger.info("follow: proposal %s taken (%d tried, %d clear, %d branch "
                            "changes), turn in the water %s", proposal.variant, tried,
                            len(clear), changes, "kept" if plan.kept_turn else "free")
                return replace(joined, tried=tried)
            # bowl seed 1 (stop 14): RRT-Connect found no way, bowl in hand, over one of
            # the branch changes; joined after the choice, it failed the whole step
            reasons.append("no path joins the carried path where the arm changes branch")
    return IkPlan(request.step, failure="motion planning: no proposal carries the object "
                  f"({tried} tried; first: {reasons[0] if reasons else 'none'})",
                  tried=tried)


def _jumps(q_a, q_b) -> bool:
    """From q_a to q_b some joint moves more than MAX_JUMP: a branch change of the arm, which
    `_join_jumps` joins by RRT-Connect."""
    return bool(np.max(np.abs(np.asarray(q_b) - np.asarray(q_a))) > MAX_JUMP)


def _branch_changes(q) -> int:
    """How many steps of configurations `q` jump (`_jumps`)."""
    return sum(_jumps(a, b) for a, b in zip(q[:-1], q[1:], strict=True))


def _fill_in(models: _Models, model, poses: list, air: list, wet: list, times: list,
             q: np.ndarray, rng, depth: int = FILL_DEPTH, joined=None) -> tuple:
    """The follow's configurations with the tcp pose halfway between two added wherever the
    straight joint segment between their answers collides: each answer is clear, the way
    between them need not be (the path planner's fine check refused the home bowl's carry
    there). `poses` are the tcp poses the answers reach, so the halfway pose between two of
    them is a whole pose, turned as they are. It is solved from the step's start, and each
    half is split again, `depth` times at most; a step still colliding then is left for the
    fine check to refuse. Steps that are clear are not touched, nor those to a `joined`
    configuration (RRT-Connect's, `_join_jumps`). Returns (q, air, wet, times, joined): an
    added configuration is in the air (in the water) where both ends of its step are, at
    times evenly between theirs, and not joined."""
    joined = list(joined) if joined is not None else [False] * len(q)
    out_q, out_air, out_wet, out_times = [np.asarray(q[0])], [air[0]], [wet[0]], [times[0]]
    out_joined = [joined[0]]
    for k in range(1, len(q)):
        steps = [(np.asarray(q[k]), air[k])] if joined[k] else _split(
            models, model, poses[k - 1], poses[k], np.asarray(q[k - 1]), np.asarray(q[k]),
            air[k - 1] and air[k], rng, depth)
        added_wet, added_times = _between(wet, times, k, len(steps) - 1)
        out_q += [c for c, _ in steps[:-1]] + [np.asarray(q[k])]
        out_air += [a for _, a in steps[:-1]] + [air[k]]
        out_wet += added_wet + [wet[k]]
        out_times += added_times + [times[k]]
        out_joined += [False] * (len(steps) - 1) + [joined[k]]
    return (np.asarray(out_q), tuple(out_air), tuple(out_wet), tuple(out_times),
            tuple(out_joined))


def _between(wet, times, k: int, n: int) -> tuple[list, list]:
    """The water flags and times of `n` configurations added between configurations k - 1
    and k (`_fill_in`, `_join_jumps`): in the water where both ends are, at times evenly
    between theirs."""
    return [wet[k - 1] and wet[k]] * n, list(np.linspace(times[k - 1], times[k], n + 2)[1:-1])


def _split(models: _Models, model, X_a, X_b, q_a, q_b, air: bool, rng,
           depth: int) -> list[tuple[np.ndarray, bool]]:
    """[(q, in the air)] from q_a (excluded) to q_b (included), split as `_fill_in` says."""
    if depth == 0 or model.path_free(np.array([q_a, q_b])):
        return [(q_b, air)]
    X_m = interpolate(X_a, X_b, 0.5)
    r = _solve_path(models, model, [X_m], q_a, rng, starts=1, min_distance=0.0)
    if not r.success or np.max(np.abs(r.q[0] - q_a)) > np.max(np.abs(q_b - q_a)):
        return [(q_b, air)]  # no answer between the two on this branch
    q_m = np.asarray(r.q[0])
    return (_split(models, model, X_a, X_m, q_a, q_m, air, rng, depth - 1)
            + _split(models, model, X_m, X_b, q_m, q_b, air, rng, depth - 1))


class IkSolver(LeafSystem):
    """IK for the executor's current step (see the module docstring).

    .. pydrake_system::

        name: IkSolver
        input_ports:
        - request
        - proposals
        output_ports:
        - plan

    `plan` is an `IkPlan`; the collision model is built from the request's reconstructed
    meshes (never the true kitchen).
    """

    def __init__(self, X_WBase: RigidTransform, seed: int = 0):
        super().__init__()
        self._models, self._seed = _Models(X_WBase), seed
        self._memo = StepMemo()
        self._request = self.DeclareAbstractInputPort("request", AbstractValue.Make(object()))
        self._proposals = self.DeclareAbstractInputPort("proposals",
                                                        AbstractValue.Make((-1, [])))
        # Depends on the inputs only (not on time): computed once per executor step.
        self.DeclareAbstractOutputPort(
            "plan", lambda: AbstractValue.Make(IkPlan()), self._calc,
            prerequisites_of_calc={self._request.ticket(), self._proposals.ticket()})

    @property
    def models(self) -> _Models:
        return self._models

    def _calc(self, context, output) -> None:
        request = self._request.Eval(context)
        output.set_value(self._memo.get(step_key(request), lambda: self._plan(context, request)))

    def _plan(self, context, request) -> IkPlan:
        _, proposals = self._proposals.Eval(context)
        rng = np.random.default_rng([self._seed, max(request.step, 0)])
        try:
            return plan_ik(request, proposals, self._models, rng)
        except Exception as e:  # reported as the step's failure
            logger.exception("IK failed")
            return IkPlan(request.step, failure=f"other: IK: {e}")


def plan_path(request, plan: IkPlan, models: _Models, rng: np.random.Generator) -> JointPath:
    """The RrtConnectPlanner's algorithm: a joint path for the step."""
    message = dict(step=request.step, start_time=request.start_time, opening=request.opening,
                   force=request.force, min_duration=request.min_duration,
                   carrying=request.kind == "follow" and any(b.parent == "hand"
                                                              for b in request.bodies))
    if plan.step != request.step:
        return JointPath(**message, failure="other: the IK plan is for another step")
    if plan.failure is not None:
        return JointPath(**message, failure=plan.failure)
    q = np.asarray(plan.q)
    if request.kind == "hold":
        return JointPath(**message, waypoints=q[:1])
    opening = request.opening
    if request.kind == "follow":
        opening = plan.grasp.width
    elif request.kind == "reach":  # the hand opens only as far as the grasp needs
        opening = message["opening"] = plan.grasp.opening
    model = models.get(_without_held(request.bodies) if request.kind == "follow"
                       else request.bodies, request.touching, opening,
                       plan.grasp if request.kind in ("reach", "follow") else _last_grasp(request))
    # Until the hand is above its grasp, the object it will grasp is an obstacle like any
    # other: only the moves of a reach after its first (pre-grasp) pose may touch it.
    strict = models.get(request.bodies, (), opening) if request.kind == "reach" else model
    path = [np.asarray(request.q_start)]
    first = q[0]
    checked = 0  # the path is checked at fine resolution from here
    if not strict.edge_free(request.q_start, first):
        if request.kind == "move" and _backs_out(strict, request.q_start, first):
            # bowl seed 10: let go on the rack, the opened finger was 0.6 mm inside the
            # rack's reconstruction, and no path left from there; it backs out as it came in
            path.append(first)
            checked = 1
        else:
            link = transit(strict, request.q_start, first, rng)
            if link is None:
                return JointPath(**message,
                                 failure=f"motion planning: no path to {request.label}")
            path += list(link[1:])
    else:
        path.append(first)
    last = len(path)  # up to the pre-grasp, checked against everything
    path += list(q[1:])
    if request.kind == "reach":
        last += plan.grasp.clear_poses - 1
    else:
        last = len(path)
    if not strict.path_free(np.asarray(path[checked:last])) or not model.path_free(
            np.asarray(path[max(0, last - 1):])):
        return JointPath(**message, failure=f"motion planning: the path to {request.label} "
                         "collides when checked at fine resolution")
    if request.kind == "follow" and not _carried_free(request, plan, models):
        return JointPath(**message, failure=f"motion planning: the held object collides "
                         f"while it is carried ({request.label})")
    if request.kind == "follow" and not _kept_out(
            _stream_model(request, request.bodies, plan.grasp.width, models), plan.q,
            plan.air, plan.wet):
        return JointPath(**message, failure=f"motion planning: rinsed, the held object passes "
                         f"under the stream again ({request.label})")
    if request.kind == "move" and request.q_goal is not None:
        # away from where the fingertips rested, with every padding as usual
        home = transit(models.get(request.bodies, request.touching, opening), path[-1],
                       request.q_goal, rng)
        if home is None:
            return JointPath(**message, failure="motion planning: no path home")
        path += list(home[1:])
    lead = len(path) - (len(q) - 1)  # a follow's waypoints up to its first configuration
    if request.kind == "follow" and plan.times:
        # the demonstration's pace: from the start to the first configuration, none
        message["pace"] = np.concatenate([[plan.times[0]] * lead, plan.times[1:]])
    elif request.kind == "move" and request.retreat > 0:
        # the back-out slowly (to its end, `last` - 1), the way home as fast as it goes
        out = request.retreat / RETREAT_SPEED
        message["pace"] = out * np.minimum(1.0, np.arange(len(path)) / (last - 1))
    if message["carrying"] and len(plan.air) == len(q):
        # off its support or on it: where the load offset learns the held object's weight
        message["air"] = np.array([plan.air[0]] * lead + list(plan.air[1:]), dtype=bool)
    return JointPath(**message, waypoints=np.asarray(path))


def transit(model, q_a, q_b, rng: np.random.Generator) -> np.ndarray | None:
    """An RRT-Connect path from q_a to q_b that keeps TRANSIT_MARGIN more from the kitchen
    where one is found in TRANSIT_ITERATIONS, else one at the planner's own margin; None if
    neither is found."""
    path = rrt_connect(model, q_a, q_b, rng=rng, environment_margin=TRANSIT_MARGIN,
                       max_iterations=TRANSIT_ITERATIONS)
    return path if path is not None else rrt_connect(model, q_a, q_b, rng=rng)


def _backs_out(model, q_a, q_b, step: float = 0.01) -> bool:
    """The straight joint segment from q_a, in collision in `model` by at most BACK_OUT_DEPTH
    (the hand where it let go, a fingertip just inside the support's reconstruction), to
    q_b leaves the collision and stays out of it: its samples `step` rad apart are in
    collision only in a run at its start."""
    if model.config_free(q_a) or model.clearance(q_a) < -BACK_OUT_DEPTH:
        return False
    free = [model.config_free(q) for q in densify(np.array([q_a, q_b]), step)]
    out = next((k for k, f in enumerate(free) if f), None)
    return out is not None and all(free[out:])


def _join_jumps(request, plan: IkPlan, models: _Models, rng) -> IkPlan | None:
    """The follow's configurations with every jump over MAX_JUMP, and every step to a
    `joined` configuration (the planner's way from the water, `freed`), replaced by an
    RRT-Connect path planned with the object in the hand (in the air, where these are),
    paced no faster than JOIN_SPEED and JOIN_TURN (`_join_times`): the times after a join
    are later by what it adds."""
    held = models.get(request.bodies, request.touching, plan.grasp.width)
    # once the rinsed object is out of the stream, the joins keep it out
    stream = _stream_model(request, request.bodies, plan.grasp.width, models)
    wet = plan.wet or (False,) * len(plan.q)
    out = _out_of_stream(stream, plan.q, plan.air, wet)
    times = plan.times or (0.0,) * len(plan.q)  # a plan without them gets none (below)
    q, air, q_wet = [np.asarray(plan.q[0])], [plan.air[0] if plan.air else True], [wet[0]]
    q_times = [times[0]]
    joined = []
    late = 0.0  # s the joins so far have added to the demonstration's time
    for k in range(1, len(plan.q)):
        a, b = np.asarray(plan.q[k - 1]), np.asarray(plan.q[k])
        if _jumps(a, b) or (plan.joined and plan.joined[k]):
            model = _join_model(held, stream, out, k)
            link = calmest_join(model, a, b, rng)
            if link is None:
                return None
            added_wet, _ = _between(wet, times, k, len(link) - 2)
            paced = _join_times(model, link, times[k - 1] + late, times[k] + late)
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


def _join_times(model, link, t_a: float, t_b: float, step: float = 0.05) -> np.ndarray:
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


def _join_model(held, stream, out: int | None, k: int):
    """The model RRT-Connect joins configurations k - 1 and k in: with the stream, once the
    rinsed object is out of it (from configuration `out`, `_out_of_stream`), so that the
    join keeps it out; with the object in the hand (`held`) before."""
    return stream if out is not None and k - 1 >= out else held


def _carried_free(request, plan: IkPlan, models: _Models, over_jumps: bool = True) -> bool:
    """The held object clears the kitchen wherever it is in the air (at the start and the
    end it stands on something, as meant). With `over_jumps` False the steps over MAX_JUMP
    are not checked: before `_join_jumps` replaces them by RRT-Connect paths planned with
    the object in the hand, their straight segments are not the way the arm goes."""
    held = models.get(request.bodies, request.touching, plan.grasp.width)
    return _held_free(held, plan.q, plan.air, over_jumps, plan.joined)


def _stream_model(request, bodies: tuple, width: float, models: _Models):
    """The planning model of `bodies` (a held object among them) with the request's running
    stream; None where the request has none."""
    if request.stream is None:
        return None
    return models.get((*bodies, request.stream), (), max(width, 0.0))


def _out_of_stream(stream, q, air, wet) -> int | None:
    """The first of configurations `q` after the last in the water (`wet`) whose held
    object, in the air, is out of the stream in planning model `stream`; None where there is
    no stream, no configuration in the water, or none out of the stream after it."""
    if stream is None or not any(wet):
        return None
    last = max(k for k, w in enumerate(wet) if w)
    return next((k for k in range(last + 1, len(q)) if air[k] and stream.config_free(q[k])),
                None)


def _kept_out(stream, q, air, wet, over_jumps: bool = True, joined=()) -> bool:
    """Once out of the stream after its rinse (`_out_of_stream`), the held object stays out
    of it, and clear of the kitchen, wherever it is in the air (`_held_free` in the model
    `stream`): bowl seed 4 was emptied, then carried under the running water again on the
    way to the rack, and set down holding 0.19 l."""
    out = _out_of_stream(stream, q, air, wet)
    if out is None:
        return True
    return _held_free(stream, np.asarray(q)[out:], tuple(air)[out:], over_jumps,
                      tuple(joined)[out:])


def _held_free(held, q, air, over_jumps: bool = True, joined=()) -> bool:
    """`_carried_free` in the planning model `held` (the object in the hand): the runs of
    configurations `q` in the `air`, each checked along its straight segments; with
    `over_jumps` False, not over the jumps nor the steps to `joined` configurations (their
    way is RRT-Connect's)."""
    q = np.asarray(q)
    cut = [k for k in range(1, len(q)) if not air[k] or not air[k - 1]
           or (not over_jumps and (_jumps(q[k - 1], q[k]) or (joined and joined[k])))]
    runs = np.split(np.arange(len(q)), cut)
    return all(held.path_free(q[run]) for run in runs if len(run) and air[run[0]])


class RrtConnectPlanner(LeafSystem):
    """Joint paths for the executor's step: RRT-Connect over SceneGraphCollisionChecker on
    the reconstructed meshes, with the held object attached to the hand.

    .. pydrake_system::

        name: RrtConnectPlanner
        input_ports:
        - request
        - plan
        output_ports:
        - path

    `path` is a `JointPath` for the ToppraRetimer (with `failure` set when no path exists).
    """

    def __init__(self, models: _Models, seed: int = 0):
        super().__init__()
        self._models, self._seed = models, seed
        self._memo = StepMemo()
        self._request = self.DeclareAbstractInputPort("request", AbstractValue.Make(object()))
        self._plan = self.DeclareAbstractInputPort("plan", AbstractValue.Make(IkPlan()))
        self.DeclareAbstractOutputPort(
            "path", lambda: AbstractValue.Make(JointPath()), self._calc,
            prerequisites_of_calc={self._request.ticket(), self._plan.ticket()})

    def _calc(self, context, output) -> None:
        request = self._request.Eval(context)
        output.set_value(self._memo.get(step_key(request), lambda: self._path(context, request)))

    def _path(self, context, request) -> JointPath:
        rng = np.random.default_rng([self._seed, max(request.step, 0), 1])
        try:
            return plan_path(request, self._plan.Eval(context), self._models, rng)
        except Exception as e:
            logger.exception("planning failed")
            return JointPath(step=request.step, start_time=request.start_time,
                             failure=f"other: planning: {e}")


"""The IkSolver's follow (paper step k): IK along the object's key poses in the hand, each
seeded from the last answer, turned about a held bowl's axis where it may turn, tilted in
the air where a pose has no answer, filled in where the joint segment between two answers
collides, and joined where the arm changes branch (`carried.join_jumps`). A proposal whose
carry collides gives way to the next, and of those whose carry is clear the one with the
fewest branch changes is joined first (the next if its join fails).
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform, RotationMatrix

from dishwash.learning.waypoints import interpolate
from dishwash.manipulation.carried import (
    MAX_JUMP,
    MAX_TRIES,
    IkPlan,
    PlanningModels,
    added_between,
    branch_changes,
    carried_free,
    changes_branch,
    join_jumps,
    kept_out,
    stream_model,
    without_held,
)
from dishwash.manipulation.grasps import Grasp
from dishwash.manipulation.ik import solve_ik_path

logger = logging.getLogger(__name__)

FILL_DEPTH = 3  # halvings of a carried step whose joint segment collides (fill_in)
KINEMATIC_RETRIES = 4  # more random seeds for a single pose whose first answer collides
# rad a held bowl may turn about its axis, in the water, from the turn it entered with: the
# demonstration's sweep runs 1.1 times round its wall (396 degrees), so a turn kept within
# this leaves the stream going round all of it (`follow_ik`)
WET_TURN = np.radians(15.0)
# rad the hand may tilt from a carried pose in the air (not in the water, not on a support)
# where the pose itself is reachable only in collision: a held dish's orientation is learned
# only to some degrees (README, "held objects": the fork's median error 10 degrees, the
# bowl's and the cup's p95 8.6 and 8.4), and passing under the spout a few degrees clear the
# hand of it (`follow_ik`)
AIR_TILT = 0.15


def solve_path(models: PlanningModels, model, poses: list, q_seed, rng, **kw):
    """IK along `poses` on the robot alone first (fast, and it converges where the
    distance constraints to a hundred convex parts often do not), kept if every answer is
    clear of the kitchen in `model` (for one pose, from a few more random seeds too);
    otherwise IK with the distance constraints."""
    kinematic = models.get((), (), model.opening)
    # The arm has one joint to spare: from other starts the same tcp pose is reached with
    # the elbow elsewhere, which may be clear where the first answer was not.
    seeds = [q_seed, *rng.uniform(kinematic.lower, kinematic.upper,
                                  size=(KINEMATIC_RETRIES if len(poses) == 1 else 0, 7))]
    unreached = None
    for seed in seeds:
        r = solve_ik_path(kinematic, poses, seed, rng=rng, **kw)
        if not r.success:
            unreached = r  # the tcp pose itself is out of reach: other seeds find none either
            break
        if all(model.config_free(q) for q in r.q):
            return r
    constrained = solve_ik_path(model, poses, q_seed, rng=rng, **kw)
    if unreached is not None and constrained.success:
        # Where the robot alone reached nothing, the constrained IK is most of a trial's time
        # (a py-spy profile of cup seed 1's first 17 minutes, stop 50: 43 % of the samples in
        # it, after a miss or a collision of the robot alone); how often it then reaches
        # the pose is what this counts.
        logger.info("IK: the robot alone reached no answer (%s); the distance-constrained "
                    "IK did", unreached.reason)
    return constrained


def _tilts(X_WG: RigidTransform) -> list[RigidTransform]:
    """X_WG tilted about horizontal axes through the tcp (eight round), by half AIR_TILT,
    then by AIR_TILT."""
    return [RigidTransform(RotationMatrix(AngleAxis(angle, [np.cos(phi), np.sin(phi), 0.0]))
                           .multiply(X_WG.rotation()), X_WG.translation())
            for angle in (AIR_TILT / 2, AIR_TILT) for phi in np.arange(8) * np.pi / 4]


def tilted_answer(models: PlanningModels, model, X_WG, q_seed, rng,
                  max_jump: float | None = MAX_JUMP):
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


def held_axis(request, grasp: Grasp) -> tuple | None:
    """For a held object symmetric about its z axis (a bowl): that axis in the tcp frame,
    (point, direction), about which the carry may turn it (the same bowl, the hand elsewhere
    round it: under a spout the hand can swing aside). None otherwise."""
    if request.symmetry != "z" or grasp.push:
        return None
    X_GO = grasp.X_OG.inverse()  # a grip round the axis turns about it: the same line
    return X_GO.translation(), X_GO.rotation().col(2)


def sliding_poses(tcp_poses: list, X_start: RigidTransform, push: bool) -> list:
    """A push slides on the surface: the tcp follows the point it pushes and keeps its
    start orientation (turned with a lever that tips 35 degrees, the hand would swing into
    the faucet's spout). A grasp holds: the poses as they are."""
    if not push:
        return tcp_poses
    return [RigidTransform(X_start.rotation(), X.translation()) for X in tcp_poses]


def dense_poses(key_poses, X_OG: RigidTransform, step: float = 0.03, turn: float = 0.15):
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


def dry_poses(air: list, wet: list) -> list:
    """Which of `dense_poses`'s poses are in the air and out of the water."""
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


def follow_ik(models: PlanningModels, model, poses: list, q_start, rng, seeds=None,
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
    up to AIR_TILT from it (`tilted_answer`, on the last answer's branch). For an object `held`
    in the hand, each branch change in the air is then moved back to where the arm is
    clearest (`_raised_joins`; not for a push: the finger stays on the lever). Returns (q,
    reason, the tcp poses reached)."""
    out, reached, previous = [], [], np.asarray(q_start)
    psi = None

    def off_branch(r) -> bool:
        return not r.success or changes_branch(previous, r.q[0])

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
        r = solve_path(models, model, [X], previous, rng, starts=1, **kw)
        if seeds is not None and off_branch(r):
            r = solve_path(models, model, [X], seeds[i], rng, starts=1, **kw)
        if off_branch(r):
            r = solve_path(models, model, [X], previous, rng, starts=4, **kw)
        tilted = False
        if not r.success and air is not None and air[i]:
            if (t := tilted_answer(models, model, X, previous, rng)) is not None:
                r, tilted = t, True
        if not r.success:
            return None, f"{r.reason.split(': ', 1)[-1]} at key pose {i}", []
        out.append(np.asarray(r.q[0]))
        reached.append(X if free_axis is None and not tilted else model.X_WG(out[-1]))
        previous = out[-1]
    if held and air is not None:
        out, reached = _raised_joins(models, model, poses, out, reached, air, rng, free_axis)
    return np.asarray(out), "", reached


def _raised_joins(models: PlanningModels, model, poses: list, q: list, reached: list, air, rng,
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
        if not (air[j] and changes_branch(q[j - 1], q[j])):
            j -= 1
            continue
        later = {j: q[j]}
        i = j - 1
        while i >= 1 and air[i] and air[i - 1]:
            r = solve_path(models, model, [poses[i]], later[i + 1], rng, starts=1,
                           min_distance=0.0, free_axis=free_axis)
            if (not r.success or changes_branch(later[i + 1], r.q[0])
                    or not model.config_free(r.q[0])):
                break
            later[i] = np.asarray(r.q[0])
            i -= 1
        k = max(later, key=lambda i: min(model.clearance(q[i - 1]), model.clearance(later[i])))
        for i in range(k, j):
            q[i] = later[i]
            reached[i] = poses[i] if free_axis is None else model.X_WG(later[i])
        j = k - 1
    return q, reached


def plan_follow(request, proposals, models, rng) -> IkPlan:
    grasp = request.grasps[0]
    model = models.get(without_held(request.bodies), request.touching, grasp.width, grasp)
    reasons = []
    checked, q_checked = request.carry or (None, None)
    # the one the reach checked first, from the configurations it found
    proposals = sorted(proposals[:MAX_TRIES], key=lambda p: p.variant != checked)
    # the freed ones (`freed`) only where no other is clear, unless the reach checked one
    freed_ = [p for p in proposals if p.free and p.variant != checked]
    proposals = [p for p in proposals if not p.free or p.variant == checked]
    axis = held_axis(request, grasp)
    # A bowl keeps its turn in the water where some proposal lets it (`follow_ik`); where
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
            poses, air, wet, times, joined = dense_poses(proposal.poses, X_OG)
            poses = sliding_poses(poses, poses[0], grasp.push)
            seeds = q_checked if (proposal.variant == checked and q_checked is not None
                                  and len(q_checked) == len(poses)) else None
            q, why, reached = follow_ik(models, model, poses, request.q_start, rng, seeds,
                                        axis, wet if keep_turn else None, X_OG,
                                        dry_poses(air, wet), held=not grasp.push)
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
                q, q_air, q_wet, q_times, q_joined = fill_in(models, model, reached, air, wet,
                                                             times, q, rng, joined=joined)
                plan = IkPlan(request.step, q, grasp, tried=tried, air=q_air, wet=q_wet,
                              times=q_times, kept_turn=keep_turn and any(wet),
                              joined=q_joined if any(q_joined) else ())
                if not carried_free(request, plan, models, over_jumps=False):
                    # the object itself meets the kitchen on this proposal (cup seed 1:
                    # lowered under the stream, it crossed the sink's rim 1 mm off); the
                    # next may not
                    why = "the held object collides while it is carried"
                elif not kept_out(stream_model(request, request.bodies, grasp.width, models),
                                  plan.q, plan.air, plan.wet, over_jumps=False,
                                  joined=plan.joined):
                    why = "rinsed, the held object passes under the stream again"
                else:
                    clear.append((branch_changes(plan.q), proposal, plan))
                    if clear[-1][0] == 0 or proposal.free:
                        # nothing to join: no other can do better; or a freed one, tried
                        # only where every other failed (in the reach, or here)
                        break
                    continue
            reasons.append(why)
        for changes, proposal, plan in sorted(clear, key=lambda c: c[0]):  # stable
            if (joined := join_jumps(request, plan, models, rng)) is not None:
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


def fill_in(models: PlanningModels, model, poses: list, air: list, wet: list, times: list,
            q: np.ndarray, rng, depth: int = FILL_DEPTH, joined=None) -> tuple:
    """The follow's configurations with the tcp pose halfway between two added wherever the
    straight joint segment between their answers collides: each answer is clear, the way
    between them need not be (the path planner's fine check refused the home bowl's carry
    there). `poses` are the tcp poses the answers reach, so the halfway pose between two of
    them is a whole pose, turned as they are. It is solved from the step's start, and each
    half is split again, `depth` times at most; a step still colliding then is left for the
    fine check to refuse. Steps that are clear are not touched, nor those to a `joined`
    configuration (RRT-Connect's, `join_jumps`). Returns (q, air, wet, times, joined): an
    added configuration is in the air (in the water) where both ends of its step are, at
    times evenly between theirs, and not joined."""
    joined = list(joined) if joined is not None else [False] * len(q)
    out_q, out_air, out_wet, out_times = [np.asarray(q[0])], [air[0]], [wet[0]], [times[0]]
    out_joined = [joined[0]]
    for k in range(1, len(q)):
        steps = [(np.asarray(q[k]), air[k])] if joined[k] else _split(
            models, model, poses[k - 1], poses[k], np.asarray(q[k - 1]), np.asarray(q[k]),
            air[k - 1] and air[k], rng, depth)
        added_wet, added_times = added_between(wet, times, k, len(steps) - 1)
        out_q += [c for c, _ in steps[:-1]] + [np.asarray(q[k])]
        out_air += [a for _, a in steps[:-1]] + [air[k]]
        out_wet += added_wet + [wet[k]]
        out_times += added_times + [times[k]]
        out_joined += [False] * (len(steps) - 1) + [joined[k]]
    return (np.asarray(out_q), tuple(out_air), tuple(out_wet), tuple(out_times),
            tuple(out_joined))


def _split(models: PlanningModels, model, X_a, X_b, q_a, q_b, air: bool, rng,
           depth: int) -> list[tuple[np.ndarray, bool]]:
    """[(q, in the air)] from q_a (excluded) to q_b (included), split as `fill_in` says."""
    if depth == 0 or model.path_free(np.array([q_a, q_b])):
        return [(q_b, air)]
    X_m = interpolate(X_a, X_b, 0.5)
    r = solve_path(models, model, [X_m], q_a, rng, starts=1, min_distance=0.0)
    if not r.success or np.max(np.abs(r.q[0] - q_a)) > np.max(np.abs(q_b - q_a)):
        return [(q_b, air)]  # no answer between the two on this branch
    q_m = np.asarray(r.q[0])
    return (_split(models, model, X_a, X_m, q_a, q_m, air, rng, depth - 1)
            + _split(models, model, X_m, X_b, q_m, q_b, air, rng, depth - 1))

"""The IkSolver's reach (paper step k): the proposals in turn and, in each, the grasp
candidates best first. A grasp is taken only if it also carries the object along the whole
maintained contact that follows (checked on a few of its key poses, then along all of it as
the follow solves it, `follow.follow_ik`), so the robot does not pick up a bowl it then
cannot rinse. A push that reached its contact clear and could not push from the arm's
configuration there is tried again, once every pair was, from other configurations at the
same contact.
"""

from __future__ import annotations

import itertools
import logging
from collections import Counter
from dataclasses import replace

import numpy as np
from pydrake.math import RigidTransform

from dishwash.manipulation.carried import (
    MAX_TRIES,
    IkPlan,
    PlanningModels,
    branch_changes,
    first_out_of_stream,
    held_path_free,
    join_model,
    kept_out,
    stream_model,
    without_held,
)
from dishwash.manipulation.follow import (
    dense_poses,
    dry_poses,
    fill_in,
    follow_ik,
    held_axis,
    sliding_poses,
    solve_path,
    tilted_answer,
)
from dishwash.manipulation.ik import solve_ik_path
from dishwash.manipulation.messages import MeshBody
from dishwash.manipulation.rrt import rrt_connect

logger = logging.getLogger(__name__)

FEASIBILITY_POSES = 6  # key poses of the maintained contact checked while choosing a grasp
GRASPS_PER_PROPOSAL = 4  # the best grasps tried with each proposal
# random starts for each push that reached its contact clear and could not push, after every
# pair was tried (`_other_configuration`)
PUSH_RESTARTS = 6


def _reachable(models: PlanningModels, model, X_WG, seeds, rng, free_axis=None, air=False):
    """Is the tcp pose reachable clear of the kitchen (turned about `free_axis` if given),
    from any of the seeds (then random starts)? In the `air`, tilted up to AIR_TILT if
    need be (as `follow_ik`)."""
    r = None
    for seed in seeds:
        r = solve_path(models, model, [X_WG], seed, rng, starts=2, min_distance=0.0,
                       free_axis=free_axis)
        if r.success:
            return r
    for seed in seeds if air else ():
        if (t := tilted_answer(models, model, X_WG, seed, rng, max_jump=None)) is not None:
            return t
    return r


def _in_hand(request, X_OG: RigidTransform) -> MeshBody:
    """The reach's object as the follow carries it: in the hand, held at X_OG (the grasp
    in the object's frame)."""
    body = next(b for b in request.bodies if b.name in request.touching)
    return MeshBody(body.name, body.parts, X_OG.inverse(), "hand")


def _subsample(items: list, n: int) -> list:
    if len(items) <= n:
        return list(items)
    return [items[int(round(i))] for i in np.linspace(0, len(items) - 1, n)]


def plan_reach(request, proposals, models, rng) -> IkPlan:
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
    return tuple(b for b in without_held(request.bodies) if b.name not in request.touching)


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
    r = solve_path(models, reach_model, grasp.approach(X_WG)[::-1],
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
    follow = sliding_poses([k.X_WO.multiply(X_OG) for k in proposal.poses[1:]], X_WG,
                           grasp.push)
    if follow:
        # carried, the object is in the hand, not where it stood
        carry_bodies = _carry_bodies(request)
        carry = models.get(carry_bodies, (), max(grasp.width, 0.0), grasp)
        axis = held_axis(request, grasp)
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
        dense, air, wet, times, joined = dense_poses(proposal.poses, X_OG)
        dense, dry = sliding_poses(dense, X_WG, grasp.push), dry_poses(air, wet)
        q_carry, why, reached = follow_ik(models, carry, dense, r.q[-1], rng,
                                          free_axis=axis, wet=wet, X_OG=X_OG,
                                          air=dry, held=not grasp.push)
        if why and axis is not None and any(wet):  # as the follow falls back
            q_carry, why, reached = follow_ik(models, carry, dense, r.q[-1], rng,
                                              free_axis=axis, air=dry,
                                              held=not grasp.push)
        if why:
            reasons.append(f"carrying: {why}")
            return None
        if grasp.push and branch_changes(np.vstack([r.q[-1], q_carry])):
            # RRT-Connect would join it with the finger off the lever (fork seed 6,
            # stop 30: the water never came on)
            reasons.append("carrying: the push changes the arm's branch")
            return None
        # filled in as the follow fills it in, and checked along its segments as the
        # follow checks it
        q_in, air_in, wet_in, _, joined_in = fill_in(
            models, carry, reached, air, wet, times, q_carry, rng, joined=joined)
        if grasp.push:
            # (bowl seeds 5 and 7, stop 39: every configuration clear, the step between two
            # passed a finger 2 mm from the faucet, and the follow refused the push)
            pushing = models.get(request.bodies, request.touching, max(grasp.width, 0.0))
            if not held_path_free(pushing, q_in, air_in, over_jumps=False, joined=joined_in):
                reasons.append("carrying: the push collides between its configurations")
                return None
        # With the object in the hand, the carry must clear the kitchen too (fork seed 1,
        # stop 18: the arm passed, the fork's model did not; the follow refused it after
        # the pinch).
        else:
            in_hand = (*carry_bodies, _in_hand(request, X_OG))
            held = models.get(in_hand, (), max(grasp.width, 0.0))
            if not held_path_free(held, q_in, air_in, over_jumps=False, joined=joined_in):
                reasons.append("carrying: with the object in the hand, the carry "
                               "collides")
                return None
            stream = stream_model(request, in_hand, grasp.width, models)
            if not kept_out(stream, q_in, air_in, wet_in, over_jumps=False,
                            joined=joined_in):
                reasons.append("carrying: rinsed, the object passes under the stream "
                               "again")
                return None
            # the way the planner is left must exist, with the object in the hand,
            # planned as the follow's join will plan it
            out = first_out_of_stream(stream, q_in, air_in, wet_in)
            if any(rrt_connect(join_model(held, stream, out, k), q_in[k - 1], q_in[k],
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

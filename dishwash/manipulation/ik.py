"""Inverse kinematics on a `PlanningModel` (paper step (k)).

- `solve_ik`: Drake's `InverseKinematics` for one tcp pose, seeded first from the caller's
  configuration, then from random ones; every answer verified with the collision checker.
- `solve_ik_path`: IK along a sequence of tcp poses, each seeded from the previous solution.

All functions are deterministic given their `rng`. Failures are results (`success=False` with
a reason), never exceptions; bad arguments (wrong shapes, bad tolerances) raise ValueError.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import (
    InverseKinematics,
    MinimumDistanceLowerBoundConstraint,
)
from pydrake.solvers import MathematicalProgram, SnoptSolver, Solve, SolverOptions

from dishwash.manipulation.planning_model import PLANNING_MARGIN, PlanningModel, arm_vector

logger = logging.getLogger(__name__)

#: Added to the solver's distance bound (m) for its tolerance.
_SOLVER_SLACK = 5e-4
#: Slack on the pose checks of a solver's answer.
_VERIFY_SLACK = 1e-6
#: SNOPT's major iteration limit: 100 keeps a failing start near 30 ms with obstacles; 200
#: solved 1 more of 25 random targets in twice the time.
_SNOPT_ITERATIONS = 100
#: Cost weights: tcp position (per m^2), tcp orientation (times 1 - cos angle), joints (per rad^2).
_POSITION_WEIGHT, _ORIENTATION_WEIGHT, _JOINT_WEIGHT = 1e3, 1e2, 1e-2


@dataclass(frozen=True, eq=False)
class IkResult:
    """What `solve_ik` found: `q` (7, read-only) when `success`, else None and `reason` says
    why ("beyond reach ...", "in collision", "unreachable"); `attempts`: solver runs made."""

    q: np.ndarray | None
    success: bool
    reason: str = ""
    attempts: int = 0


@dataclass(frozen=True, eq=False)
class IkPathResult:
    """What `solve_ik_path` found: `q` (N, 7, read-only) when `success`; else None, the index
    of the first pose that failed in `failed_index` and why in `reason`."""

    q: np.ndarray | None
    success: bool
    reason: str = ""
    attempts: int = 0
    failed_index: int | None = None


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def pose_error(X_WG: RigidTransform, X_WG_desired: RigidTransform) -> tuple[float, float]:
    """(position error in m, rotation angle in rad) between two poses."""
    dp = float(np.linalg.norm(X_WG.translation() - X_WG_desired.translation()))
    R = X_WG_desired.rotation().inverse().multiply(X_WG.rotation())
    return dp, float(R.ToAngleAxis().angle())


class _IkProblem:
    """One IK program for one tcp pose (see `solve_ik`), solved from several guesses."""

    def __init__(self, model: PlanningModel, X_WG: RigidTransform, q_nominal: np.ndarray,
                 position_tolerance: float, angle_tolerance: float,
                 min_distance: float | None, free_axis: tuple | None = None,
                 turn_tolerance: float | None = None):
        plant = model.plant
        self.model = model
        self._context = model.diagram.CreateDefaultContext()
        plant_context = plant.GetMyMutableContextFromRoot(self._context)
        ik = InverseKinematics(plant, plant_context, with_joint_limits=True)
        world = plant.world_frame()
        # The tcp's point p_G and direction a_G (its origin and z axis, or the free axis's
        # line) go where X_WG puts them; without a free axis the orientation is fixed too.
        p_G, a_G = free_axis if free_axis is not None else (np.zeros(3), np.array([0, 0, 1.0]))
        p_W, a_W = X_WG.multiply(p_G), X_WG.rotation().multiply(a_G)
        ik.AddPointToPointDistanceConstraint(model.tcp, p_G, world, p_W, 0.0,
                                             position_tolerance)
        if free_axis is None:
            ik.AddOrientationConstraint(world, X_WG.rotation(), model.tcp, RotationMatrix(),
                                        angle_tolerance)
        else:
            ik.AddAngleBetweenVectorsConstraint(world, a_W, model.tcp, a_G, 0.0,
                                                angle_tolerance)
            if turn_tolerance is not None:  # and turned about it by that much at most
                ik.AddOrientationConstraint(world, X_WG.rotation(), model.tcp,
                                            RotationMatrix(), turn_tolerance)
        self._q = ik.q()
        self.prog: MathematicalProgram = ik.get_mutable_prog()
        if min_distance is not None:
            # On the checker's distances, each less its pair's padding: the arm's links keep
            # the model's `arm_padding` where the hand keeps `padding` (a bound the same for
            # every pair, on the plant's own distances, would hold the arm as near as the
            # hand). `min_distance` is for the robot-environment pairs at `padding`.
            self.prog.AddConstraint(MinimumDistanceLowerBoundConstraint(
                model.checker, min_distance - model.padding, model.ik_context), self._q)
        fingers = model.full_q(np.zeros(7))[model.finger_indices]
        self.prog.AddBoundingBoxConstraint(fingers, fingers, self._q[model.finger_indices])
        # The pose costs pull the answer to the middle of the tolerances; the joint cost (much
        # lighter) chooses among the arm's redundant solutions the one nearest q_nominal
        # (with a free axis: also the turn about it).
        ik.AddPositionCost(world, p_W, model.tcp, p_G, _POSITION_WEIGHT * np.eye(3))
        if free_axis is None or turn_tolerance is not None:
            ik.AddOrientationCost(world, X_WG.rotation(), model.tcp, RotationMatrix(),
                                  _ORIENTATION_WEIGHT)
        else:
            ik.AddAngleBetweenVectorsCost(world, a_W, model.tcp, a_G, _ORIENTATION_WEIGHT)
        self.prog.AddQuadraticErrorCost(_JOINT_WEIGHT * np.eye(7), q_nominal,
                                        self._q[model.arm_indices])
        self._options = SolverOptions()
        self._options.SetOption(SnoptSolver.id(), "Major iterations limit", _SNOPT_ITERATIONS)
        self._options.SetOption(SnoptSolver.id(), "Major optimality tolerance", 1e-8)

    def solve(self, q_guess: np.ndarray) -> tuple[bool, np.ndarray | None]:
        """(solver success, the arm configuration it ended at, clipped to the limits, or None
        if not finite). An unconverged answer may still pass `_check`. Where the distance
        query throws while SNOPT evaluates the constraints (FCL's GJK between two capsules
        of the arm, cup seed 6: "The origin is outside of the polytope by 5.9e-13"), this
        guess has no answer (False, None) and the next is tried."""
        try:
            result = Solve(self.prog, self.model.full_q(q_guess), self._options)
        except RuntimeError as e:
            logger.warning("IK: the solve from one guess threw (%s); trying the next",
                           str(e).splitlines()[0][:200])
            return False, None
        q = self.model.arm_q(result.GetSolution(self._q))
        if not np.all(np.isfinite(q)):
            return False, None
        return result.is_success(), np.clip(q, self.model.lower, self.model.upper)


def pose_error_about(X_WG: RigidTransform, X_WG_desired: RigidTransform,
                     free_axis: tuple | None) -> tuple[float, float]:
    """`pose_error`, or with a free axis (p_G, a_G): how far the tcp's line through p_G
    along a_G is from where X_WG_desired puts it (m at p_G, rad between the directions)."""
    if free_axis is None:
        return pose_error(X_WG, X_WG_desired)
    p_G, a_G = free_axis
    dp = float(np.linalg.norm(X_WG.multiply(p_G) - X_WG_desired.multiply(p_G)))
    cos = np.dot(X_WG.rotation().multiply(a_G), X_WG_desired.rotation().multiply(a_G))
    return dp, float(np.arccos(np.clip(cos / np.dot(a_G, a_G), -1.0, 1.0)))


def _check(model: PlanningModel, q: np.ndarray, X_WG: RigidTransform, position_tolerance: float,
           angle_tolerance: float, min_distance: float, free_axis: tuple | None = None,
           turn_tolerance: float | None = None) -> str:
    """'' if q reaches X_WG within the tolerances (about the free axis, if any, turned by at
    most `turn_tolerance` if given), is collision-free (the checker) and clear by
    min_distance (every pair the model checks), else the reason."""
    dp, angle = pose_error_about(model.X_WG(q), X_WG, free_axis)
    if dp > position_tolerance + _VERIFY_SLACK or angle > angle_tolerance + _VERIFY_SLACK:
        return f"pose error {1e3 * dp:.1f} mm, {np.degrees(angle):.1f} deg"
    if turn_tolerance is not None:
        turned = pose_error(model.X_WG(q), X_WG)[1]
        if turned > turn_tolerance + _VERIFY_SLACK:
            return f"turned {np.degrees(turned):.1f} deg"
    if not model.config_free(q) or model.clearance(q, 2 * min_distance) < min_distance:
        return "in collision"
    return ""


def solve_ik(model: PlanningModel, X_WG: RigidTransform, q_seed, *,
             position_tolerance: float = 0.004, angle_tolerance: float = 0.04,
             min_distance: float = 0.005, starts: int = 8,
             free_axis: tuple | None = None, turn_tolerance: float | None = None,
             rng: np.random.Generator) -> IkResult:
    """An arm configuration that puts the hand's tcp frame at X_WG (world), near `q_seed`.

    Drake `InverseKinematics` on the model's plant: the tcp within `position_tolerance` (m) of
    X_WG's origin and `angle_tolerance` (rad) of its rotation, the plant's joint limits, the
    fingers fixed at the model's opening, a minimum signed distance of `min_distance` (m)
    between the robot and the environment (a held object counts as robot and is filtered
    against the hand) and between robot bodies, on the model's checker's distances less each
    pair's padding (so a pair padded more than `model.padding`, the arm's links by
    `arm_padding`, keeps that much more), and a quadratic cost on the
    distance to q_seed. The solver starts from q_seed, then from `starts - 1` random
    configurations within the limits (all drawn from `rng` up front). Every answer is verified
    (pose error, `model.config_free`); the first that passes is returned.

    Grasps: the pads are meant to touch the object being grasped. Build the model with
    `touching=(name,)` (that body is then filtered against the hand and fingers, still checked
    against the arm), or leave the object out of the model's bodies.

    The solver's distance bound (for a pair at `model.padding`) is max(min_distance,
    model.padding + PLANNING_MARGIN) plus 0.5 mm of solver slack, so its answers pass the
    checker's padded test and can be the ends of an `rrt_connect` path planned with the
    margin.

    `free_axis`, (p_G, a_G): a line in the tcp frame (a point, a unit direction) about which
    the tcp may turn: the answer puts that line where X_WG puts it, at any angle about it
    (a held bowl, symmetric about its axis, is the same bowl turned about it), the angle
    chosen near q_seed by the joint cost. With `turn_tolerance` (rad) as well, the turn is
    at most that far from X_WG's and as near it as the rest allows (an orientation cost).

    Reasons on failure: "beyond reach" (farther from the shoulder than the arm reaches; no
    solve is tried), "in collision" (the pose is reachable, but only in collision),
    "unreachable".
    """
    q_seed = arm_vector(q_seed, "solve_ik: q_seed")
    if position_tolerance <= 0 or angle_tolerance <= 0:
        raise ValueError("solve_ik: position_tolerance and angle_tolerance must be positive, "
                         f"got {position_tolerance}, {angle_tolerance}")
    if starts < 1 or min_distance < 0:
        raise ValueError(f"solve_ik: starts must be at least 1 and min_distance >= 0, got "
                         f"{starts}, {min_distance}")
    guesses = [q_seed, *rng.uniform(model.lower, model.upper, size=(starts - 1, 7))]
    start = time.perf_counter()
    distance = np.linalg.norm(X_WG.translation() - model.reach_origin)
    if free_axis is not None:  # the tcp may be anywhere on its circle round the axis
        p_G, a_G = (np.asarray(v, float) for v in free_axis)
        free_axis = (p_G, a_G / np.linalg.norm(a_G))
        distance -= np.linalg.norm(np.cross(p_G, free_axis[1]))
    if distance > model.reach + position_tolerance:
        return IkResult(None, False, f"beyond reach ({distance:.2f} m > {model.reach:.2f} m)")
    bound = max(min_distance, model.padding + PLANNING_MARGIN) + _SOLVER_SLACK
    problem = _IkProblem(model, X_WG, q_seed, position_tolerance, angle_tolerance, bound,
                         free_axis, turn_tolerance)
    attempts, reasons = 0, []
    for guess in guesses:
        attempts += 1
        _, q = problem.solve(guess)
        if q is None:
            continue
        reason = _check(model, q, X_WG, position_tolerance, angle_tolerance, min_distance,
                        free_axis, turn_tolerance)
        if not reason:
            logger.debug("IK solved in %d attempts, %.0f ms", attempts,
                         1e3 * (time.perf_counter() - start))
            return IkResult(_readonly(q), True, "", attempts)
        reasons.append(reason)
    # Nothing passed: tell "only in collision" from "out of the arm's workspace".
    free = _IkProblem(model, X_WG, q_seed, position_tolerance, angle_tolerance, None,
                      free_axis, turn_tolerance)
    reachable = False
    for guess in guesses:
        attempts += 1
        converged, q = free.solve(guess)
        if converged:
            reachable = True
            break
    reason = "in collision" if reachable or "in collision" in reasons else "unreachable"
    logger.debug("IK failed (%s) after %d attempts, %.0f ms", reason, attempts,
                 1e3 * (time.perf_counter() - start))
    return IkResult(None, False, reason, attempts)


def solve_ik_path(model: PlanningModel, X_WG_list: Sequence[RigidTransform], q_seed, *,
                  position_tolerance: float = 0.004, angle_tolerance: float = 0.04,
                  min_distance: float = 0.005, starts: int = 8, max_jump: float = 0.5,
                  free_axis: tuple | None = None, turn_tolerance: float | None = None,
                  rng: np.random.Generator) -> IkPathResult:
    """Arm configurations (N, 7) for a sequence of N tcp poses: the first pose as `solve_ik`
    (q_seed, then multi-start), every later one seeded from (and kept near) the previous
    solution only, so the path is continuous (`free_axis`, `turn_tolerance` as in
    `solve_ik`). A solution
    that moves any joint more than `max_jump` rad from the previous one is rejected. Fails
    at the first pose that has no solution (`failed_index`)."""
    q_seed = arm_vector(q_seed, "solve_ik_path: q_seed")
    poses = list(X_WG_list)
    if not poses:
        raise ValueError("solve_ik_path: no poses")
    kwargs = dict(position_tolerance=position_tolerance, angle_tolerance=angle_tolerance,
                  min_distance=min_distance, free_axis=free_axis,
                  turn_tolerance=turn_tolerance, rng=rng)
    path, attempts, previous = [], 0, q_seed
    for i, X_WG in enumerate(poses):
        result = solve_ik(model, X_WG, previous, starts=starts if i == 0 else 1, **kwargs)
        attempts += result.attempts
        if not result.success:
            return IkPathResult(None, False, f"pose {i}: {result.reason}", attempts, i)
        jump = float(np.max(np.abs(result.q - previous)))
        if i > 0 and jump > max_jump:
            return IkPathResult(None, False, f"pose {i}: a joint jumps {jump:.2f} rad "
                                f"(> {max_jump} rad)", attempts, i)
        path.append(result.q)
        previous = result.q
    return IkPathResult(_readonly(np.vstack(path)), True, "", attempts)

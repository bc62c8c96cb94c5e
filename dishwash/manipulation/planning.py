"""Inverse kinematics and joint-space path planning on a `PlanningModel` (paper step (k)).

- `solve_ik`: Drake's `InverseKinematics` for one tcp pose, seeded first from the caller's
  configuration, then from random ones; every answer verified with the collision checker.
- `solve_ik_path`: IK along a sequence of tcp poses, each seeded from the previous solution.
- `rrt_connect`: RRT-Connect (Kuffner & LaValle, ICRA 2000) in the seven arm joints, edges
  checked by the model's `SceneGraphCollisionChecker`, then `shortcut` and `densify`.

All functions are deterministic given their `rng`. Failures are results (`success=False` with
a reason, or None), never exceptions; bad arguments (wrong shapes, bad tolerances) raise
ValueError.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import (
    InverseKinematics,
    MinimumDistanceLowerBoundConstraint,
)
from pydrake.solvers import MathematicalProgram, SnoptSolver, Solve, SolverOptions

from dishwash.manipulation.planning_model import PLANNING_MARGIN, PlanningModel, densify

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


def _arm_vector(q, name: str) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (7,) or not np.all(np.isfinite(q)):
        raise ValueError(f"{name}: 7 finite joint positions expected, got {q!r}")
    return q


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
    q_seed = _arm_vector(q_seed, "solve_ik: q_seed")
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
    q_seed = _arm_vector(q_seed, "solve_ik_path: q_seed")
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


# --- RRT-Connect --------------------------------------------------------------------------

_TRAPPED, _ADVANCED, _REACHED = 0, 1, 2
#: Fine resolution (rad) at which the edges of a returned path are checked.
CHECK_STEP = 0.005


@dataclass(frozen=True)
class Relaxed:
    """Where edges are checked at the model's own padding, not with the margin: within
    `radius` rad (Euclidean, joint space) of an end that is free only at the padding (an IK
    answer close to what the hand touches). Beyond it, the margin holds: an end beside the
    faucet does not let the whole edge from it graze the faucet."""

    ends: tuple = ()  # (7,) configurations
    radius: float = 0.0

    def pieces(self, q_a: np.ndarray, q_b: np.ndarray) -> list[tuple]:
        """The edge q_a-q_b cut where it enters or leaves a ball round an end:
        [(start, end, relaxed)] in order."""
        if not self.ends:  # most edges: one piece, checked with the margin
            return [(q_a, q_b, False)]
        d = q_b - q_a
        dd = float(d @ d)
        cuts = {0.0, 1.0}
        for c in self.ends:
            e = q_a - c
            b, gap = float(d @ e), float(e @ e) - self.radius ** 2
            disc = b * b - dd * gap
            if dd > 0.0 and disc > 0.0:
                cuts.update(s for s in ((-b - np.sqrt(disc)) / dd, (-b + np.sqrt(disc)) / dd)
                            if 0.0 < s < 1.0)
        cuts = sorted(cuts)
        out = []
        for s0, s1 in zip(cuts[:-1], cuts[1:], strict=True):
            mid = q_a + 0.5 * (s0 + s1) * d
            inside = any(np.linalg.norm(mid - c) < self.radius for c in self.ends)
            out.append((q_a + s0 * d, q_a + s1 * d, inside))
        return out

    def within(self, q: np.ndarray) -> bool:
        """q inside a ball (not on its surface)?"""
        return any(np.linalg.norm(q - c) < self.radius - 1e-9 for c in self.ends)


class _Tree:
    """Configurations and parent indices, grown in place. Nodes behind an edge that failed the
    fine check are dead (never nearest again)."""

    def __init__(self, root: np.ndarray, capacity: int):
        self.nodes = np.empty((capacity, root.size))
        self.parents = np.empty(capacity, dtype=int)
        self.alive = np.ones(capacity, dtype=bool)
        self.fine = np.zeros(capacity, dtype=bool)  # the edge to the parent passed fine checks
        self.nodes[0], self.parents[0], self.size = root, -1, 1

    def nearest(self, q: np.ndarray) -> int:
        d = np.sum((self.nodes[:self.size] - q) ** 2, axis=1)
        return int(np.argmin(np.where(self.alive[:self.size], d, np.inf)))

    def add(self, q: np.ndarray, parent: int) -> int:
        if self.size == len(self.nodes):
            grow = len(self.nodes)
            self.nodes = np.vstack([self.nodes, np.empty_like(self.nodes)])
            self.parents = np.concatenate([self.parents, np.empty(grow, dtype=int)])
            self.alive = np.concatenate([self.alive, np.ones(grow, dtype=bool)])
            self.fine = np.concatenate([self.fine, np.zeros(grow, dtype=bool)])
        self.nodes[self.size], self.parents[self.size] = q, parent
        self.size += 1
        return self.size - 1

    def kill(self, i: int) -> None:
        """Node i and its descendants (children come after their parents)."""
        self.alive[i] = False
        for n in range(i + 1, self.size):
            if not self.alive[self.parents[n]]:
                self.alive[n] = False

    def branch(self, i: int) -> list[int]:
        """Node indices from i up to the root."""
        out = []
        while i >= 0:
            out.append(i)
            i = self.parents[i]
        return out


def _edge_free(model: PlanningModel, q_a: np.ndarray, q_b: np.ndarray, relaxed: Relaxed,
               check_step: float | None = None) -> bool:
    """The checker's edge check (and, with check_step, a sample every check_step rad), at the
    model's own padding within `relaxed`'s balls, else at whatever margin the caller set."""
    for a, b, inside in relaxed.pieces(np.asarray(q_a, float), np.asarray(q_b, float)):
        with model.margin(0.0) if inside else nullcontext():
            if not model.edge_free(a, b):
                return False
            if check_step is not None and not model.path_free([a, b], step=check_step):
                return False
    return True


def _branch_fine(model: PlanningModel, tree: _Tree, i: int, check_step: float,
                 relaxed: Relaxed) -> bool:
    """Checks the edges from node i to the root at fine resolution (each edge once); kills
    the nodes behind the first edge that fails."""
    for child in tree.branch(i)[:-1]:
        if tree.fine[child]:
            continue
        parent = tree.parents[child]
        if not _edge_free(model, tree.nodes[parent], tree.nodes[child], relaxed, check_step):
            tree.kill(child)
            return False
        tree.fine[child] = True
    return True


def _extend(model: PlanningModel, tree: _Tree, q_target: np.ndarray, step: float,
            relaxed: Relaxed):
    """One step of at most `step` rad from the tree's nearest node toward q_target:
    (status, index of the new node or -1)."""
    near = tree.nearest(q_target)
    q_near = tree.nodes[near]
    delta = q_target - q_near
    distance = float(np.linalg.norm(delta))
    if distance <= step:
        q_new, status = q_target, _REACHED
    else:
        q_new, status = q_near + delta * (step / distance), _ADVANCED
    if not _edge_free(model, q_near, q_new, relaxed):
        return _TRAPPED, -1
    if relaxed.ends and not relaxed.within(q_new) and not model.config_free(q_new):
        # a step from an end that stayed within its margin ends on the ball's surface, where
        # the margin holds: a node there would be a dead end nearest to much of the space
        return _TRAPPED, -1
    return status, tree.add(q_new, near)


def _connect(model: PlanningModel, tree: _Tree, q_target: np.ndarray, step: float,
             relaxed: Relaxed):
    while True:
        status, i = _extend(model, tree, q_target, step, relaxed)
        if status != _ADVANCED:
            return status, i


def rrt_connect(model: PlanningModel, q_start, q_goal, *, rng: np.random.Generator,
                max_iterations: int = 3000, step: float = 0.1, shortcut_iterations: int = 100,
                max_segment: float = 0.1, margin: float = PLANNING_MARGIN,
                check_step: float = CHECK_STEP, held_margin: float = 0.0,
                environment_margin: float = 0.0) -> np.ndarray | None:
    """A collision-free joint path (M, 7) from q_start to q_goal, or None.

    Tries the straight edge first. Otherwise RRT-Connect: a tree from each end; each
    iteration samples a configuration uniformly within the joint limits, extends one tree a
    step of at most `step` rad (Euclidean) toward it, then greedily connects the other tree to
    the new node; the trees swap roles every iteration. No goal bias: the connect step already
    pulls each tree toward the other. The path is then shortcut (`shortcut_iterations`) and
    densified so consecutive waypoints are at most `max_segment` rad apart. It starts exactly
    at q_start and ends exactly at q_goal.

    Collision checks: the trees grow and the path is shortcut on `model.edge_free` (the
    checker's samples every `EDGE_STEP` rad). Every edge of the returned path is also checked
    every `check_step` rad: the edges of a connection lazily (a failing edge's nodes are
    dropped and the search goes on), the shortcut path at the end (should an edge fail, the
    shortcutting is redone checking each shortcut so). All of it runs with the paddings raised by
    `margin` (m), which covers the dip in distance between check_step samples, so the path is
    free at the model's padding at any resolution (`path_free`); a held object's padding to
    the kitchen is raised by `held_margin` (m) more, and the robot's by `environment_margin`
    (m) more (`PlanningModel.margin`). An end that is free only without the margins (IK
    answers are clear of them) is left by edges checked at the model's padding up to `step`
    rad from it (`Relaxed`), with the margins beyond; so the tree steps from it only to
    configurations clear of the margins.

    None (logged) when q_start or q_goal is in collision, or no path was found in
    `max_iterations` iterations (an enclosed goal, or a narrow passage).
    """
    q_start = _arm_vector(q_start, "rrt_connect: q_start")
    q_goal = _arm_vector(q_goal, "rrt_connect: q_goal")
    if (min(step, max_segment, check_step) <= 0 or max_iterations < 0
            or min(margin, held_margin, environment_margin) < 0):
        raise ValueError("rrt_connect: step, max_segment and check_step must be positive, "
                         "max_iterations, margin, held_margin and environment_margin >= 0; "
                         f"got {step}, {max_segment}, {check_step}, {max_iterations}, "
                         f"{margin}, {held_margin}, {environment_margin}")
    for name, q in (("start", q_start), ("goal", q_goal)):
        if not model.config_free(q):
            logger.info("rrt_connect: the %s configuration is in collision", name)
            return None
    started = time.perf_counter()
    with model.margin(margin, held=held_margin, environment=environment_margin):
        relaxed = Relaxed(tuple(q for q in (q_start, q_goal) if not model.config_free(q)),
                          step)
        if _edge_free(model, q_start, q_goal, relaxed, check_step):
            return densify(np.vstack([q_start, q_goal]), max_segment)
        capacity = min(max_iterations, 1024) + 1
        tree_a = _Tree(q_start, capacity)
        tree_b = _Tree(q_goal, capacity)
        for iteration in range(max_iterations):
            q_rand = rng.uniform(model.lower, model.upper)
            status, i = _extend(model, tree_a, q_rand, step, relaxed)
            if status != _TRAPPED:
                status, j = _connect(model, tree_b, tree_a.nodes[i], step, relaxed)
                if (status == _REACHED and _branch_fine(model, tree_a, i, check_step, relaxed)
                        and _branch_fine(model, tree_b, j, check_step, relaxed)):
                    halves = tree_a.branch(i)[::-1], tree_b.branch(j)[1:]
                    path = np.vstack([tree_a.nodes[halves[0]], tree_b.nodes[halves[1]]])
                    if iteration % 2:  # tree_a grew from the goal
                        path = path[::-1]
                    logger.debug("rrt_connect: connected after %d iterations (%d + %d "
                                 "nodes), %.0f ms", iteration + 1, tree_a.size, tree_b.size,
                                 1e3 * (time.perf_counter() - started))
                    return densify(_shortcut_fine(model, path, rng, shortcut_iterations,
                                                  check_step, relaxed), max_segment)
            tree_a, tree_b = tree_b, tree_a
    logger.info("rrt_connect: no path in %d iterations (%d + %d nodes, %.0f ms)",
                max_iterations, tree_a.size, tree_b.size, 1e3 * (time.perf_counter() - started))
    return None


def _shortcut_fine(model: PlanningModel, path: np.ndarray, rng: np.random.Generator,
                   iterations: int, check_step: float, relaxed: Relaxed) -> np.ndarray:
    """Shortcuts taken on the checker's edge check, then every edge checked at check_step;
    if one fails (rare, with the margin), shortcutting again checking each at check_step."""
    short = shortcut(model, path, rng, iterations, relaxed=relaxed)
    if all(_edge_free(model, short[k], short[k + 1], relaxed, check_step)
           for k in range(len(short) - 1)):
        return short
    logger.debug("rrt_connect: a shortcut failed the fine check; shortcutting finely")
    return shortcut(model, path, rng, iterations, check_step=check_step, relaxed=relaxed)


def shortcut(model: PlanningModel, path, rng: np.random.Generator, iterations: int = 100, *,
             check_step: float | None = None,
             relaxed: Relaxed = Relaxed()) -> np.ndarray:
    """Random shortcutting: `iterations` times, pick two random points along the path (by arc
    length) on different segments and replace the stretch between them by the straight edge
    if it is free: `model.edge_free` and, with `check_step`, a sample every check_step rad
    (at whatever margin the caller has set; at the model's padding within `relaxed`'s
    balls). Keeps the end points exactly; returns a new (K, 7) array."""
    path = np.atleast_2d(np.array(path, dtype=float))
    end = path[-1].copy()
    for _ in range(iterations):
        if len(path) < 3:
            break
        lengths = np.linalg.norm(np.diff(path, axis=0), axis=1)
        cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
        s = np.sort(rng.uniform(0.0, cumulative[-1], size=2))
        k = np.clip(np.searchsorted(cumulative, s, side="right") - 1, 0, len(path) - 2)
        if k[0] == k[1]:
            continue
        t = (s - cumulative[k]) / np.maximum(lengths[k], 1e-12)
        q_a, q_b = path[k] + t[:, None] * (path[k + 1] - path[k])
        if _edge_free(model, q_a, q_b, relaxed, check_step):
            path = np.vstack([path[:k[0] + 1], q_a, q_b, path[k[1] + 1:]])
            keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-9])
            path = path[keep]
            path[-1] = end
    return path

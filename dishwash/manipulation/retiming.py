"""Time-optimal retiming of joint-space paths under the FR3's velocity and acceleration limits.

`retime` runs Drake's `Toppra` on a geometric path q(s) and returns q(t) as a
`PathParameterizedTrajectory` that starts at t = 0, at rest, and ends at rest. `path_through`
makes such a path through joint waypoints. `ToppraRetimer` does both inside a Diagram: a
`JointPath` in, a `TimedTrajectory` out.

A path may carry a pace: a time at each waypoint that it is followed nowhere faster than.
A maintained contact's pace is the demonstration's time (a rinse's sweep, sped up where
the rest of the carry is slow, left dirt: see `retime`); a retreat's backs the hand out at
`path_planner.RETREAT_SPEED` (4 cm/s).

Toppra's profile is bang-bang: it rides the limits it is given. It is therefore given the limits
scaled by `margin` (0.95), and the result is checked by dense sampling against the true limits
(and slowed uniformly if the check finds an excess that Toppra's grid missed). Its acceleration
jumps between grid points; `FrankaPdCommand` (command.py) smooths those jumps to the FR3's jerk
limit.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cache

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.optimization import CalcGridPointsOptions, Toppra
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import RevoluteJoint, SpatialInertia, UnitInertia
from pydrake.systems.framework import LeafSystem
from pydrake.trajectories import PathParameterizedTrajectory, PiecewisePolynomial, Trajectory

from dishwash.manipulation.messages import JointPath, StepMemo, TimedTrajectory
from dishwash.world.fr3 import (
    ACCELERATION_LIMIT,
    FR3_JOINTS,
    KQ,
    Q_READY,
    joint_limits,
    make_control_plant,
)

logger = logging.getLogger(__name__)

#: Uniform grids tried, in order, when Toppra finds no solution on its own default grid.
UNIFORM_GRIDS = (100, 200, 400)
#: How many times a piece that Toppra finds no solution for on any grid is halved (see
#: `retime`). Fork seed 9's carry (stop 32, 189 waypoints, paced over 45 s) had one spot near
#: its end without a solution, where the follow meets a join; the smoothstep over all of it
#: took 1020 s. Halved 5 times, 106 s (a smoothstep over the last 1.8 of its 23 rad); 8 times,
#: 98 s, all of it Toppra's.
SPLIT_DEPTH = 8
#: The fraction of the limits Toppra plans to.
MARGIN = 0.95
#: rad a joint may lag its command (see tracking_acceleration_limits). The PD arm rings after
#: a move (Polymetis' gains are underdamped) and its inertia changes with the configuration:
#: set for 0.02 rad, fork seed 1's first reach (stop 43) lagged up to 0.049 rad on joint 1
#: and 0.058 on joint 4, and a finger met the faucet beside the lever; set for 0.008, 0.016
#: and 0.022, and it did not.
TRACKING_ERROR = 0.008
#: How long a path that does not move is held (one 1 kHz tick), unless min_duration is longer.
HOLD_DURATION = 1e-3
_JUMP_TOLERANCE = 1e-6  # relative jump of a derivative at a break that counts
_GRID_RESOLUTION = 1e-9  # of the piece's length: grid points closer than this are one
_KINK_OFFSET = 1e-6  # of the piece's length: the grid point just before a kink
_STILL_TOLERANCE = 1e-12  # rad: a path (or piece) that moves less than this does not move
# rad: waypoints closer than this are one. Next to 0.1 rad steps, a 4 mm one (the follow's
# first IK answer beside the arm's measured start) bends the shape-preserving cubic by
# |q''| = 1300 rad/rad^2: Toppra found no solution on any grid, and the smoothstep it fell
# back to took 1822 s for bowl seed 1's 25 s carry
_MIN_STEP = 0.005
#: 1/s²: how fast the pace (demonstrated seconds per second) may change; loose, since only
#: its bound of 1 matters
PACE_ACCELERATION = 1e3


class RetimingError(ValueError):
    """Toppra found no time parameterization of the path on any grid."""


@dataclass(frozen=True)
class Retimed:
    """A retimed path. `trajectory` is q(t) over [0, duration]; `grid` names the last resort
    it took: the Toppra grid that solved it ("default", "uniform-<n>"), "split" (Toppra on its
    parts, see `retime`), "smoothstep" (a part Toppra found no solution for), or "none" for a
    path that does not move;
    `optimal_duration` is the fastest duration within the limits (duration is longer only when
    min_duration asked for it)."""

    trajectory: Trajectory
    duration: float
    grid: str
    optimal_duration: float


def path_through(waypoints: np.ndarray, pace=None) -> PiecewisePolynomial:
    """A smooth (C1) path through joint waypoints (N x dof), parameterized by cumulative
    joint-space distance (rad), with zero tangents at both ends.

    It is Drake's shape-preserving cubic (`CubicShapePreserving`): between two waypoints each
    joint moves monotonically, so the path stays in the box the two span and within the joint
    limits whenever the waypoints are (a C2 spline bulges out, by more than a radian for random
    waypoints). It still leaves the straight segments between waypoints. Two waypoints give the
    straight line between them; of three or more, those within _MIN_STEP of the last one kept
    are dropped (the ends are kept); a single waypoint (or only duplicates) gives a path of
    length zero over [0, 1], which `retime` holds still.

    `pace` (one time per waypoint, non-decreasing) is added as the path's last row, for
    `retime(..., paced=True)`; the parameterization is the joints' distance alone, and the
    pace, shape-preserving too, never decreases along it."""
    q = _waypoints(waypoints)
    rows = q if pace is None else np.column_stack([q, np.asarray(pace, dtype=float)])
    kept, s = _kept_waypoints(q)
    q, rows = q[kept], rows[kept]
    if len(q) == 1:
        return PiecewisePolynomial.FirstOrderHold([0.0, 1.0],
                                                  np.column_stack([rows[0], rows[0]]))
    if len(q) == 2:
        return PiecewisePolynomial.CubicHermite(s, rows.T, np.zeros_like(rows.T))
    return PiecewisePolynomial.CubicShapePreserving(s, rows.T, zero_end_point_derivatives=True)


def _waypoints(waypoints) -> np.ndarray:
    q = np.array(waypoints, dtype=float, ndmin=2)
    if q.ndim != 2 or len(q) == 0 or not np.all(np.isfinite(q)):
        raise ValueError(f"waypoints must be a finite N x dof array (N >= 1), got shape "
                         f"{np.shape(waypoints)}")
    return q


def _kept_waypoints(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The indices of the waypoints `path_through` keeps (each that moves, and of three or
    more, those more than _MIN_STEP from the last one kept: `_kept`), and the path's
    parameter s at each: the joints' distance along them."""
    moved = np.flatnonzero(np.concatenate([[True], np.linalg.norm(np.diff(q, axis=0), axis=1)
                                           > _STILL_TOLERANCE]))
    kept = moved[_kept(q[moved], _MIN_STEP)] if len(moved) > 2 else moved
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q[kept], axis=0), axis=1))])
    return kept, s


def waypoint_s(waypoints) -> np.ndarray:
    """The parameter s (rad) of `path_through(waypoints)` at each waypoint; one it drops (still,
    or within _MIN_STEP of the one kept before it) at that kept one's s."""
    q = _waypoints(waypoints)
    kept, s = _kept_waypoints(q)
    return s[np.searchsorted(kept, np.arange(len(q)), side="right") - 1]


def supported_intervals(air, waypoints, trajectory: Trajectory,
                        resolution: float = 0.001) -> tuple:
    """The times (of `trajectory`, retimed from `path_through(waypoints)`) over which each run
    of waypoints not in the `air` (a held object on a support) is followed, (start, end):
    from reaching the run's first waypoint to leaving its last, found on a `resolution` s
    grid; a run at the start from -inf, and one at the end to +inf (the trajectory holds
    its end)."""
    on = ~np.asarray(air, dtype=bool)
    if not on.any():
        return ()
    s_at = waypoint_s(waypoints)
    t0, t1 = trajectory.start_time(), trajectory.end_time()
    t = np.linspace(t0, t1, max(2, int(np.ceil((t1 - t0) / resolution)) + 1))
    if isinstance(trajectory, PathParameterizedTrajectory):
        s = np.maximum.accumulate(trajectory.time_scaling().vector_values(t)[0])
    else:  # a path that does not move (`retime` holds it)
        s = np.zeros_like(t)
    edges = np.diff(np.concatenate([[0], on.astype(int), [0]]))
    intervals = []
    for first, last in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1,
                           strict=True):
        reach = -np.inf if first == 0 else t[min(np.searchsorted(s, s_at[first] - 1e-9),
                                                 len(t) - 1)]
        leave = np.inf if last == len(on) - 1 else t[
            max(np.searchsorted(s, s_at[last] + 1e-9, side="right") - 1, 0)]
        intervals.append((float(reach), float(leave)))
    return tuple(intervals)


def retime(path: Trajectory, *, velocity_limits, acceleration_limits,
           min_duration: float = 0.0, margin: float = MARGIN,
           uniform_grids: tuple[int, ...] = UNIFORM_GRIDS,
           smooth_fallback: bool = True, paced: bool = False,
           split_depth: int = SPLIT_DEPTH) -> Retimed:
    """The fastest traversal of `path` (q(s), one row per joint, over any interval of s) that
    starts and ends at rest and keeps |dq/dt| <= velocity_limits and |d²q/dt²| <=
    acceleration_limits (scalars or one per joint), stretched uniformly in time to
    `min_duration` if it is faster than that.

    Toppra plans to `margin` times the limits, first on its default grid
    (`Toppra.CalcGridPoints`), then on each uniform grid of `uniform_grids` points in turn;
    either way with grid points added on both sides of each break where d²q/ds² jumps.
    A `PiecewisePolynomial` path whose tangent dq/ds jumps at a break (a first-order hold
    through waypoints) is retimed piece by piece, stopping at each such corner. Each piece's
    result is checked against the limits between grid points and slowed uniformly if it
    exceeds them.
    Each piece takes the first grid that gives a solution. A piece that none does is halved at
    its middle break and each half retimed alone, from rest to rest, up to `split_depth` times
    (`_halved`), so that one spot Toppra cannot pass slows only the part of the path around
    it. A part still without a solution follows a quintic smoothstep in time, as slow as the
    limits need (`_smoothstep`), unless `smooth_fallback` is False: then it raises
    RetimingError.

    `paced`: the path (a PiecewisePolynomial) has a pace as its last row (`path_through`),
    a time along it (the demonstration's, for a maintained contact), limited like a joint
    to a speed of 1 (times `margin`): no stretch is followed more quickly than its pace.
    The trajectory returned has the joints' rows only."""
    if paced and not isinstance(path, PiecewisePolynomial):
        raise ValueError("a paced path must be a PiecewisePolynomial (path_through)")
    dof = path.rows() - int(paced)
    v_max = _limits(velocity_limits, dof, "velocity_limits")
    a_max = _limits(acceleration_limits, dof, "acceleration_limits")
    if paced:
        v_max, a_max = np.append(v_max, 1.0), np.append(a_max, PACE_ACCELERATION)
    if path.cols() != 1:
        raise ValueError(f"path must be a column trajectory, got {path.rows()}x{path.cols()}")
    if not (np.isfinite(min_duration) and min_duration >= 0):
        raise ValueError(f"min_duration must be >= 0, got {min_duration}")
    if not 0 < margin <= 1:
        raise ValueError(f"margin must be in (0, 1], got {margin}")
    pieces = [p for p in _pieces(path) if _moves(p)]
    if not pieces:
        duration = max(min_duration, HOLD_DURATION)
        q = path.value(path.start_time())[:dof]
        return Retimed(PiecewisePolynomial.ZeroOrderHold([0.0, duration], np.hstack([q, q])),
                       duration, "none", 0.0)
    grids = ["default", *(f"uniform-{n}" for n in uniform_grids)]
    v_plan, a_plan = margin * v_max, margin * a_max
    leaves = [leaf for p in pieces for leaf in _halved(p, grids, v_plan, a_plan, split_depth)]
    unsolved = [p for p, s, _ in leaves if s is None]
    if unsolved:
        if not smooth_fallback:
            raise RetimingError(f"Toppra found no time parameterization of the path "
                                f"(s in [{path.start_time():g}, {path.end_time():g}]) on any "
                                f"grid: {', '.join(grids)}, nor of {len(unsolved)} of its "
                                f"parts halved {split_depth} times")
        logger.info("Toppra found no solution on any grid for %d of %d parts of the path; "
                    "a smoothstep in time there instead", len(unsolved), len(leaves))
        leaves = [(p, _smoothstep(p, v_plan, a_plan) if s is None else s,
                   "smoothstep" if s is None else g) for p, s, g in leaves]
    order = [*grids, "split", "smoothstep"]
    grid = max((g for _, _, g in leaves), key=order.index)
    for p, s, g in leaves:
        # the pace is met at Toppra's grid points: it is a pace, not a limit of the arm's
        excess = _limit_excess(p.Block(0, 0, dof, 1) if paced else p, s, v_max[:dof],
                               a_max[:dof])
        if excess > 1.0:  # each part alone: it starts and ends at rest
            logger.info("the %s solution for s in [%g, %g] exceeds the limits by a factor "
                        "%.4f between grid points; slowing it down", g, p.start_time(),
                        p.end_time(), excess)
            s.ScaleTime(excess)
    time_scaling = _concatenate([s for _, s, _ in leaves])
    optimal = time_scaling.end_time()
    if optimal < min_duration:
        time_scaling.ScaleTime(min_duration / optimal)
    joints = path.Block(0, 0, dof, 1) if paced else path
    trajectory = PathParameterizedTrajectory(joints, time_scaling)
    return Retimed(trajectory, time_scaling.end_time(), grid, optimal)


def _limits(value, dof: int, name: str) -> np.ndarray:
    limits = np.asarray(value, dtype=float)
    if limits.size not in (1, dof):
        raise ValueError(f"{name} must be a scalar or have {dof} entries, got {value}")
    limits = np.broadcast_to(limits.ravel(), (dof,)).copy()
    if not np.all(np.isfinite(limits) & (limits > 0)):
        raise ValueError(f"{name} must be positive and finite, got {value}")
    return limits


def _pieces(path: Trajectory) -> list[Trajectory]:
    """`path` split at the breaks where its tangent jumps (corners), where it must stop."""
    if not isinstance(path, PiecewisePolynomial):
        return [path]
    pieces, first = [], 0
    for i in _jumps(path, 1):
        pieces.append(path.slice(first, i - first))
        first = i
    pieces.append(path.slice(first, path.get_number_of_segments() - first))
    return pieces


def _jumps(path: PiecewisePolynomial, order: int) -> list[int]:
    """The indices of the interior breaks where the path's `order`-th derivative jumps."""
    derivative = path.derivative(order)
    breaks = path.get_segment_times()
    jumps = []
    for i in range(1, path.get_number_of_segments()):
        left = derivative.slice(i - 1, 1).value(breaks[i]).ravel()
        right = derivative.value(breaks[i]).ravel()
        scale = max(np.linalg.norm(left), np.linalg.norm(right))
        if np.linalg.norm(left - right) > _JUMP_TOLERANCE * scale:
            jumps.append(i)
    return jumps


def _moves(piece: Trajectory) -> bool:
    s = np.linspace(piece.start_time(), piece.end_time(), 11)
    q = np.column_stack([piece.value(si) for si in s])
    return bool(np.max(np.abs(q - q[:, :1])) > _STILL_TOLERANCE)


@cache
def _joint_chain(dof: int) -> MultibodyPlant:
    """A plant of `dof` revolute joints: Toppra wants one, though with only joint velocity and
    acceleration limits it reads nothing from it."""
    plant = MultibodyPlant(0.0)
    parent = plant.world_body()
    for i in range(dof):
        body = plant.AddRigidBody(f"link{i}", SpatialInertia(1.0, np.zeros(3),
                                                             UnitInertia(1.0, 1.0, 1.0)))
        plant.AddJoint(RevoluteJoint(f"joint{i}", parent.body_frame(), body.body_frame(),
                                     [0.0, 0.0, 1.0]))
        parent = body
    plant.Finalize()
    return plant


def _gridpoints(piece: Trajectory, grid: str) -> np.ndarray:
    """The named grid over the piece, plus both sides of each break where d²q/ds² jumps (a C1
    path's waypoints): Toppra evaluates the path at grid points only, and without them misses
    up to 60 % more acceleration there."""
    if grid == "default":
        gridpoints = Toppra.CalcGridPoints(piece, CalcGridPointsOptions())
    else:
        gridpoints = np.linspace(piece.start_time(), piece.end_time(),
                                 int(grid.removeprefix("uniform-")))
    if isinstance(piece, PiecewisePolynomial) and piece.get_number_of_segments() > 1:
        kinks = np.asarray(piece.get_segment_times())[_jumps(piece, 2)]
        before = kinks - _KINK_OFFSET * (piece.end_time() - piece.start_time())
        gridpoints = np.unique(np.concatenate([np.ravel(gridpoints), kinks, before]))
    # A break the grid already holds comes back from the kinks an ulp off: two grid points
    # that close give Toppra a zero-length step, and Drake aborts the process (a DEMAND in
    # PiecewiseTrajectory, not an exception).
    return _thinned(np.asarray(gridpoints, dtype=float),
                    _GRID_RESOLUTION * (piece.end_time() - piece.start_time()))


def _thinned(points: np.ndarray, tolerance: float) -> np.ndarray:
    """The points in order (N, or N x dof: grid points or waypoints) without each one within
    `tolerance` (Euclidean) of the last one kept (`_kept`)."""
    points = np.asarray(points, dtype=float)
    return points[_kept(points, tolerance)]


def _kept(points: np.ndarray, tolerance: float) -> list[int]:
    """The indices of the points `_thinned` keeps: in order, each more than `tolerance` from
    the last one kept; the first and the last are kept, the last in place of the one before
    it if those two are that close."""
    points = np.asarray(points, dtype=float)
    flat = points.reshape(len(points), -1)
    kept = [0]
    for i in range(1, len(points) - 1):
        if np.linalg.norm(flat[i] - flat[kept[-1]]) > tolerance:
            kept.append(i)
    if len(points) > 1:
        if len(kept) > 1 and np.linalg.norm(flat[-1] - flat[kept[-1]]) <= tolerance:
            kept[-1] = len(points) - 1
        else:
            kept.append(len(points) - 1)
    return kept


def _solve(pieces: list[Trajectory], grid: str, v_max: np.ndarray,
           a_max: np.ndarray) -> list[PiecewisePolynomial] | None:
    """s(t) for each piece, from rest to rest, on the named grid; None if Toppra fails on any
    piece."""
    plant = _joint_chain(len(v_max))
    scalings = []
    for piece in pieces:
        toppra = Toppra(piece, plant, _gridpoints(piece, grid))
        toppra.AddJointVelocityLimit(-v_max, v_max)
        toppra.AddJointAccelerationLimit(-a_max, a_max)
        s = toppra.SolvePathParameterization()
        if s is None:
            return None
        scalings.append(s)
    return scalings


def _halved(piece: Trajectory, grids: list[str], v_max: np.ndarray, a_max: np.ndarray,
            depth: int) -> list[tuple[Trajectory, PiecewisePolynomial | None, str]]:
    """(part, s(t), grid name) for the piece, on the first grid of `grids` that gives a
    solution; where none does, for its two halves (split at its middle break, each from rest
    to rest, named "split"), each the same way, `depth` times at most. A part without a
    solution has s(t) None."""
    for grid in grids:
        scalings = _solve([piece], grid, v_max, a_max)
        if scalings is not None:
            return [(piece, scalings[0], grid)]
    n = piece.get_number_of_segments() if isinstance(piece, PiecewisePolynomial) else 1
    if depth <= 0 or n < 2:
        return [(piece, None, "smoothstep")]
    logger.info("Toppra found no solution on any grid for s in [%g, %g]; retiming its halves",
                piece.start_time(), piece.end_time())
    halves = [h for h in (piece.slice(0, n // 2), piece.slice(n // 2, n - n // 2)) if _moves(h)]
    return [(part, s, "split" if s is not None else g)
            for h in halves for part, s, g in _halved(h, grids, v_max, a_max, depth - 1)]


def _smoothstep(piece: Trajectory, v_max: np.ndarray, a_max: np.ndarray,
                samples: int = 200, knots: int = 41) -> PiecewisePolynomial:
    """A rest-to-rest time scaling s(t) of the piece along the quintic smoothstep, with the
    duration the limits need: with L the piece's length in s, the smoothstep's top speed is
    1.875 L / T and its top acceleration 5.77 L / T², so |q' ṡ| <= v and
    |q'' ṡ² + q' s̈| <= a bound T from below (q' and q'' sampled along the piece). As a cubic
    Hermite through `knots` points of it (the check after `retime` slows it if needed)."""
    s0, s1 = piece.start_time(), piece.end_time()
    length = s1 - s0
    s = np.linspace(s0, s1, samples)
    d1 = np.abs(np.hstack([piece.EvalDerivative(x, 1) for x in s]))  # dof x samples
    d2 = np.abs(np.hstack([piece.EvalDerivative(x, 2) for x in s]))
    t_v = 1.875 * length * np.max(d1 / v_max[:, None])
    t_a = np.sqrt(np.max((d2 * (1.875 * length) ** 2 + d1 * 5.7735 * length) / a_max[:, None]))
    duration = max(t_v, t_a, 1e-3)
    u = np.linspace(0.0, 1.0, knots)
    value = s0 + length * (10 * u**3 - 15 * u**4 + 6 * u**5)
    rate = length * (30 * u**2 - 60 * u**3 + 30 * u**4) / duration
    return PiecewisePolynomial.CubicHermite(duration * u, value[None, :], rate[None, :])


def _concatenate(scalings: list[PiecewisePolynomial]) -> PiecewisePolynomial:
    """The pieces' s(t) one after the other, from t = 0 (breaks joined exactly: shifting and
    `ConcatenateInTime` can miss by an ulp, which it refuses)."""
    breaks, polynomials = [0.0], []
    for s in scalings:
        b = np.asarray(s.get_segment_times())
        breaks.extend(breaks[-1] + (b[1:] - b[0]))
        polynomials.extend(s.getPolynomialMatrix(i) for i in range(s.get_number_of_segments()))
    return PiecewisePolynomial(polynomials, breaks)


def _limit_excess(path: Trajectory, time_scaling: PiecewisePolynomial, v_max: np.ndarray,
                  a_max: np.ndarray) -> float:
    """By how much q(s(t)) exceeds the limits at its worst, as the factor to slow it by
    (<= 1 when within them), from samples at and between the breaks of s(t) and on both sides
    of the path's own breaks (where d²q/ds² of a C1 path jumps)."""
    breaks = np.asarray(time_scaling.get_segment_times())
    fractions = np.array([0.0, 1 / 3, 2 / 3, 1 - 1e-9])
    t = (breaks[:-1, None] + np.diff(breaks)[:, None] * fractions).ravel()
    s = np.clip(time_scaling.vector_values(t)[0], path.start_time(), path.end_time())
    if isinstance(path, PiecewisePolynomial) and path.get_number_of_segments() > 1:
        s_breaks = np.asarray(path.get_segment_times()[1:-1])
        eps = 1e-9 * (path.end_time() - path.start_time())
        t = np.concatenate([t, np.repeat(np.interp(s_breaks, s, t), 2)])
        s = np.concatenate([s, np.column_stack([s_breaks - eps, s_breaks + eps]).ravel()])
    s_dot = time_scaling.derivative(1).vector_values(t)[0]
    s_ddot = time_scaling.derivative(2).vector_values(t)[0]
    dq = path.MakeDerivative(1).vector_values(s)
    ddq = path.MakeDerivative(2).vector_values(s)
    v = np.abs(dq * s_dot) / v_max[:, None]
    a = np.abs(ddq * s_dot**2 + dq * s_ddot) / a_max[:, None]
    return float(max(v.max(), np.sqrt(a.max())))


class ToppraRetimer(LeafSystem):
    """Retimes each planned `JointPath` into a `TimedTrajectory` (joint positions, rad, from the
    path's start time) under joint velocity and acceleration limits (default: the FR3's).

    .. pydrake_system::

        name: ToppraRetimer
        input_ports:
        - path
        output_ports:
        - trajectory

    The output carries the path's step, start time, hand opening and force, whether it is
    carrying, and for a carrying path with its `air` given, the sim-time intervals in which
    the held object rests on a support (`supported_intervals`). A path with its
    `failure` set comes out with `failure` set and no trajectory (one Toppra cannot retime on
    any grid follows a smoothstep in time instead: see `retime`).
    Drake's cache and a `StepMemo` compute each retiming once per path.
    """

    def __init__(self, velocity_limits=None, acceleration_limits=ACCELERATION_LIMIT, *,
                 margin: float = MARGIN):
        super().__init__()
        if velocity_limits is None:
            plant, fr3, _ = make_control_plant()
            velocity_limits = joint_limits(plant, fr3)["velocity"]
        self._v_max = _limits(velocity_limits, 7, "velocity_limits")
        self._a_max = _limits(acceleration_limits, 7, "acceleration_limits")
        self._margin = margin
        self._memo = StepMemo()
        self._path_port = self.DeclareAbstractInputPort("path", AbstractValue.Make(JointPath()))
        # Computed from the input alone, so that Drake's cache retimes once per path.
        self.DeclareAbstractOutputPort(
            "trajectory", lambda: AbstractValue.Make(TimedTrajectory()), self._calc,
            {self.input_port_ticket(self._path_port.get_index())})

    def _calc(self, context, output) -> None:
        path = self._path_port.Eval(context)
        key = (path.step, path.start_time, path.failure, path.min_duration,
               path.waypoints.tobytes(), None if path.pace is None else path.pace.tobytes(),
               path.carrying, None if path.air is None else path.air.tobytes())
        output.set_value(self._memo.get(key, lambda: retime_joint_path(
            path, velocity_limits=self._v_max, acceleration_limits=self._a_max,
            margin=self._margin)))


def tracking_acceleration_limits(error: float = TRACKING_ERROR) -> np.ndarray:
    """Per-joint accelerations (rad/s^2) at which the arm under the station's joint PD
    control (Polymetis' gains, FACTS.md; gravity compensated) lags its command by at most
    `error` rad: a PD joint lags by about M_ii q'' / Kq_i, with the mass matrix at the ready
    configuration. At libfranka's 10 rad/s^2 the shoulder lags by 0.4 rad, and a reach
    that is collision-free as planned sweeps the fingers into the dish beside it."""
    plant, fr3, _ = make_control_plant()
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, fr3, Q_READY)
    start = plant.GetJointByName(FR3_JOINTS[0], fr3).velocity_start()
    M = np.diag(plant.CalcMassMatrix(context))[start:start + 7]
    return np.minimum(ACCELERATION_LIMIT, error * KQ / M)


def retime_joint_path(path: JointPath, *, velocity_limits, acceleration_limits,
                      margin: float = MARGIN) -> TimedTrajectory:
    """`ToppraRetimer`'s algorithm: the JointPath's waypoints retimed, as a TimedTrajectory."""
    message = dict(step=path.step, start_time=path.start_time, opening=path.opening,
                   force=path.force, carrying=path.carrying)
    if path.failure is not None:
        return TimedTrajectory(**message, failure=path.failure)
    try:
        retimed = retime(path_through(path.waypoints, path.pace),
                         velocity_limits=velocity_limits,
                         acceleration_limits=acceleration_limits,
                         min_duration=path.min_duration, margin=margin,
                         paced=path.pace is not None)
    except RetimingError as e:
        logger.warning("step %d: %s", path.step, e)
        return TimedTrajectory(**message, failure=f"retiming: {e}")
    logger.debug("step %d: retimed in %.3f s (optimal %.3f s, %s grid)", path.step,
                 retimed.duration, retimed.optimal_duration, retimed.grid)
    supported = ()
    if path.carrying and path.air is not None:
        t0 = path.start_time - retimed.trajectory.start_time()  # sim time of its t = 0
        supported = tuple((t0 + a, t0 + b) for a, b in
                          supported_intervals(path.air, path.waypoints, retimed.trajectory))
    return TimedTrajectory(**message, trajectory=retimed.trajectory, supported=supported)

import subprocess
import sys

import numpy as np
import pytest
from pydrake.multibody.optimization import CalcGridPointsOptions, Toppra
from pydrake.trajectories import PathParameterizedTrajectory, PiecewisePolynomial

from dishwash.manipulation import retiming
from dishwash.manipulation.messages import JointPath, TimedTrajectory
from dishwash.manipulation.retiming import (
    HOLD_DURATION,
    MARGIN,
    Retimed,
    RetimingError,
    ToppraRetimer,
    path_through,
    retime,
    waypoint_s,
)
from dishwash.world.fr3 import ACCELERATION_LIMIT, joint_limits, make_control_plant

_plant, _fr3, _ = make_control_plant()
LIMITS = joint_limits(_plant, _fr3)
V, A = LIMITS["velocity"], ACCELERATION_LIMIT


def random_waypoints(seed: int, n: int | None = None, inner: float = 0.9) -> np.ndarray:
    """n (default 3 to 6) waypoints in the middle `inner` fraction of each joint's range."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 7)) if n is None else n
    lower, upper = LIMITS["lower"], LIMITS["upper"]
    return lower + (upper - lower) * ((1 - inner) / 2 + inner * rng.random((n, 7)))


def make_path(kind: str, waypoints: np.ndarray) -> PiecewisePolynomial:
    n = len(waypoints)
    if kind == "through":
        return path_through(waypoints)
    if kind == "spline":  # over [0, 1], zero end velocities
        zero = np.zeros(7)
        return PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
            np.linspace(0, 1, n), waypoints.T, zero, zero)
    if kind == "first_order_hold":  # corners at the waypoints, over [2, 5]
        return PiecewisePolynomial.FirstOrderHold(np.linspace(2, 5, n), waypoints.T)
    raise ValueError(kind)


def sampled(retimed: Retimed, dt: float = 2e-4):
    """Positions, velocities and accelerations of the retimed trajectory every dt."""
    trajectory = retimed.trajectory
    t = np.arange(0.0, retimed.duration, dt)
    q = np.array([trajectory.value(ti).ravel() for ti in t])
    v = np.array([trajectory.EvalDerivative(ti, 1).ravel() for ti in t])
    a = np.array([trajectory.EvalDerivative(ti, 2).ravel() for ti in t])
    return q, v, a


def assert_within_limits(retimed: Retimed, slack: float = 1.0):
    _, v, a = sampled(retimed)
    assert np.all(np.abs(v) <= slack * V * (1 + 1e-9)), np.max(np.abs(v) / V)
    assert np.all(np.abs(a) <= slack * A * (1 + 1e-9)), np.max(np.abs(a)) / A


@pytest.mark.parametrize("kind", ["through", "spline", "first_order_hold"])
@pytest.mark.parametrize("seed", range(3))
def test_retimed_paths_respect_limits_and_rest_at_the_ends(kind, seed):
    path = make_path(kind, random_waypoints(seed))
    retimed = retime(path, velocity_limits=V, acceleration_limits=A)
    trajectory = retimed.trajectory
    assert retimed.grid == "default"
    assert trajectory.start_time() == 0.0
    assert trajectory.end_time() == pytest.approx(retimed.duration, rel=1e-12)
    assert retimed.duration == pytest.approx(retimed.optimal_duration, rel=1e-12)
    assert_within_limits(retimed)
    # Toppra rides the limits it is given: margin times the true ones.
    _, v, a = sampled(retimed)
    assert max(np.max(np.abs(v) / V), np.max(np.abs(a)) / A) > 0.9 * MARGIN
    np.testing.assert_allclose(trajectory.value(0.0).ravel(),
                               path.value(path.start_time()).ravel(), atol=1e-12)
    np.testing.assert_allclose(trajectory.value(retimed.duration).ravel(),
                               path.value(path.end_time()).ravel(), atol=1e-9)
    for t in (0.0, retimed.duration):
        np.testing.assert_allclose(trajectory.EvalDerivative(t, 1).ravel(), 0.0, atol=1e-9)


def test_first_order_hold_stops_at_each_corner():
    waypoints = random_waypoints(4, n=4)
    path = make_path("first_order_hold", waypoints)
    retimed = retime(path, velocity_limits=V, acceleration_limits=A)
    # At the corners the trajectory passes through each waypoint at rest.
    trajectory = retimed.trajectory
    t = np.linspace(0, retimed.duration, 20001)
    q = np.array([trajectory.value(ti).ravel() for ti in t])
    for waypoint in waypoints[1:-1]:
        i = np.argmin(np.linalg.norm(q - waypoint, axis=1))
        assert np.linalg.norm(q[i] - waypoint) < 1e-4
        assert np.max(np.abs(trajectory.EvalDerivative(t[i], 1))) < 0.02


def test_min_duration_stretches_uniformly_to_exactly_that():
    path = path_through(random_waypoints(7))
    fastest = retime(path, velocity_limits=V, acceleration_limits=A)
    slow = retime(path, velocity_limits=V, acceleration_limits=A,
                  min_duration=2.5 * fastest.duration)
    assert slow.duration == pytest.approx(2.5 * fastest.duration, rel=1e-12)
    assert slow.trajectory.end_time() == pytest.approx(slow.duration, rel=1e-12)
    assert slow.optimal_duration == pytest.approx(fastest.duration, rel=1e-12)
    # Time scaled by 2.5: velocities / 2.5, accelerations / 2.5².
    assert_within_limits(slow, slack=MARGIN / 2.5 * 1.02)
    np.testing.assert_allclose(slow.trajectory.value(slow.duration), path.value(path.end_time()),
                               atol=1e-9)
    np.testing.assert_allclose(slow.trajectory.value(0.4 * slow.duration),
                               fastest.trajectory.value(0.4 * fastest.duration), atol=1e-9)
    shorter = retime(path, velocity_limits=V, acceleration_limits=A,
                     min_duration=0.5 * fastest.duration)
    assert shorter.duration == pytest.approx(fastest.duration, rel=1e-12)


def test_a_paced_path_is_followed_nowhere_faster_than_its_pace():
    """A demonstrated rinse (cup seeds 8 and 10, stop 20): the sweep between two waypoints took
    the demonstration 6 s, the rest of the path 0.4 s. Stretched uniformly to the whole 6.4 s,
    the retimed path crosses the sweep in less than half its time; paced, it takes the 6 s
    there (up to 6 s / MARGIN), runs the rest within the limits, and the stretch to
    min_duration still applies on top."""
    waypoints = random_waypoints(3, n=5)
    pace = [0.0, 0.1, 6.1, 6.3, 6.4]
    path = path_through(waypoints)
    uniform = retime(path, velocity_limits=V, acceleration_limits=A, min_duration=6.4)
    paced = retime(path_through(waypoints, pace), velocity_limits=V, acceleration_limits=A,
                   paced=True)
    assert paced.trajectory.rows() == 7
    assert_within_limits(paced)

    def crossing(retimed: Retimed) -> float:
        """Seconds from the second waypoint to the third (by the path's own parameter)."""
        t = np.linspace(0.0, retimed.duration, 40001)
        q = retimed.trajectory.vector_values(t).T
        near = [int(np.argmin(np.linalg.norm(q - w, axis=1))) for w in waypoints[1:3]]
        return float(t[near[1]] - t[near[0]])

    assert crossing(uniform) < 0.5 * (pace[2] - pace[1])
    assert crossing(paced) >= (pace[2] - pace[1]) * 0.99
    assert crossing(paced) <= (pace[2] - pace[1]) / MARGIN * 1.05
    np.testing.assert_allclose(paced.trajectory.value(paced.duration).ravel(), waypoints[-1],
                               atol=1e-9)
    longer = retime(path_through(waypoints, pace), velocity_limits=V, acceleration_limits=A,
                    paced=True, min_duration=2 * paced.duration)
    assert longer.duration == pytest.approx(2 * paced.duration, rel=1e-12)
    out = eval_retimer(JointPath(step=1, waypoints=waypoints, pace=pace))
    assert out.duration == pytest.approx(paced.duration, rel=1e-9)


def test_path_through_is_smooth_stays_within_the_joint_limits_and_drops_duplicates():
    waypoints = random_waypoints(11, n=6, inner=0.98)
    path = path_through(waypoints)
    s = path.get_segment_times()
    np.testing.assert_allclose(np.diff(s), np.linalg.norm(np.diff(waypoints, axis=0), axis=1))
    np.testing.assert_allclose(path.vector_values(s).T, waypoints, atol=1e-12)
    np.testing.assert_allclose(path.EvalDerivative(0.0, 1).ravel(), 0.0, atol=1e-12)
    np.testing.assert_allclose(path.EvalDerivative(s[-1], 1).ravel(), 0.0,
                               atol=1e-12)
    q = path.vector_values(np.linspace(0, s[-1], 5000)).T
    assert np.all(q >= LIMITS["lower"]) and np.all(q <= LIMITS["upper"])
    doubled = path_through(np.repeat(waypoints, 2, axis=0))
    np.testing.assert_allclose(doubled.get_segment_times(), s)
    np.testing.assert_allclose(doubled.vector_values(s), path.vector_values(s))
    # Two waypoints: the straight line.
    line = path_through(waypoints[:2])
    np.testing.assert_allclose(line.value(line.end_time() / 2).ravel(), waypoints[:2].mean(0))
    with pytest.raises(ValueError, match="waypoints"):
        path_through(np.full((3, 7), np.nan))


@pytest.mark.parametrize("waypoints", [random_waypoints(1, n=1),
                                       np.repeat(random_waypoints(1, n=1), 3, axis=0)])
def test_a_path_that_does_not_move_is_held(waypoints):
    retimed = retime(path_through(waypoints), velocity_limits=V, acceleration_limits=A)
    assert retimed.grid == "none"
    assert retimed.duration == HOLD_DURATION and retimed.optimal_duration == 0.0
    np.testing.assert_allclose(retimed.trajectory.value(0.0).ravel(), waypoints[0])
    held = retime(path_through(waypoints), velocity_limits=V, acceleration_limits=A,
                  min_duration=2.0)
    assert held.duration == 2.0
    np.testing.assert_allclose(held.trajectory.value(1.0).ravel(), waypoints[0])


def test_uniform_grid_when_toppra_fails_on_its_default_grid():
    # A real case (found by trying seeded paths): a C2 spline over [0, 1] on which Drake's
    # Toppra finds no solution on its default grid, but does on a uniform one.
    rng = np.random.default_rng(24)
    lower, upper = LIMITS["lower"], LIMITS["upper"]
    waypoints = lower + (upper - lower) * (0.15 + 0.7 * rng.random((6, 7)))
    path = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
        np.linspace(0, 1, 6), waypoints.T, np.zeros(7), np.zeros(7))
    toppra = Toppra(path, retiming._joint_chain(7),
                    Toppra.CalcGridPoints(path, CalcGridPointsOptions()))
    toppra.AddJointVelocityLimit(-MARGIN * V, MARGIN * V)
    toppra.AddJointAccelerationLimit(-MARGIN * A * np.ones(7), MARGIN * A * np.ones(7))
    assert toppra.SolvePathParameterization() is None  # the premise
    retimed = retime(path, velocity_limits=V, acceleration_limits=A)
    assert retimed.grid == "uniform-100"
    assert_within_limits(retimed)
    np.testing.assert_allclose(retimed.trajectory.value(retimed.duration).ravel(), waypoints[-1],
                               atol=1e-9)


class _NoSolution:
    """Stands in for Toppra: never finds a solution."""

    CalcGridPoints = staticmethod(Toppra.CalcGridPoints)

    def __init__(self, path, plant, gridpoints):
        pass

    def AddJointVelocityLimit(self, lower, upper):
        pass

    def AddJointAccelerationLimit(self, lower, upper):
        pass

    def SolvePathParameterization(self):
        return None


def test_a_smoothstep_in_time_when_every_grid_fails(monkeypatch):
    """Measured on the lever's way back at home: Toppra found no solution on any grid for a
    0.37 rad path at the PD arm's accelerations. The fallback is slower but within every
    limit, from rest to rest along the same path; without it, a RetimingError."""
    monkeypatch.setattr(retiming, "Toppra", _NoSolution)
    path = path_through(random_waypoints(0))
    with pytest.raises(RetimingError, match="default, uniform-100, uniform-200, uniform-400"):
        retime(path, velocity_limits=V, acceleration_limits=A, smooth_fallback=False)
    assert issubclass(RetimingError, ValueError)
    retimed = retime(path, velocity_limits=V, acceleration_limits=A)
    assert retimed.grid == "smoothstep"
    assert_within_limits(retimed)
    q, v, _ = sampled(retimed)
    np.testing.assert_allclose(v[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(retimed.trajectory.EvalDerivative(retimed.duration, 1).ravel(),
                               0.0, atol=1e-6)
    np.testing.assert_allclose(q[0], path.value(path.start_time()).ravel(), atol=1e-9)
    np.testing.assert_allclose(retimed.trajectory.value(retimed.duration).ravel(),
                               path.value(path.end_time()).ravel(), atol=1e-9)


class _FailsAt:
    """Stands in for Toppra: Drake's own, except that it finds no solution for a path whose
    span of s holds `spot`."""

    CalcGridPoints = staticmethod(Toppra.CalcGridPoints)
    spot = 0.0

    def __init__(self, path, plant, gridpoints):
        self._fails = path.start_time() <= self.spot <= path.end_time()
        self._toppra = Toppra(path, plant, gridpoints)

    def AddJointVelocityLimit(self, lower, upper):
        self._toppra.AddJointVelocityLimit(lower, upper)

    def AddJointAccelerationLimit(self, lower, upper):
        self._toppra.AddJointAccelerationLimit(lower, upper)

    def SolvePathParameterization(self):
        return None if self._fails else self._toppra.SolvePathParameterization()


def test_one_spot_without_a_solution_slows_only_the_part_around_it(monkeypatch):
    """Fork seed 9 (stop 32): Toppra found no solution on any grid at one spot near the end of
    a 1630-knot carry, and the smoothstep over the whole of it, slowed by that spot, had moved
    the fork 2 mm in 100 s. The path is halved around the spot instead: Toppra retimes each
    half it can, from rest to rest, and the smoothstep takes only the small part left."""
    waypoints = random_waypoints(3, n=40, inner=0.5)
    # a sharp bend at waypoint 34: a 6 mm step back across the 0.1 rad ones around it
    waypoints[34] = waypoints[33] - 0.006 * np.sign(waypoints[35] - waypoints[33])
    path = path_through(waypoints)
    breaks = path.get_segment_times()
    _FailsAt.spot = 0.5 * (breaks[33] + breaks[34])
    monkeypatch.setattr(retiming, "Toppra", _FailsAt)
    split = retime(path, velocity_limits=V, acceleration_limits=A)
    assert split.grid == "smoothstep"
    assert_within_limits(split)
    np.testing.assert_allclose(split.trajectory.value(0.0).ravel(), waypoints[0], atol=1e-9)
    np.testing.assert_allclose(split.trajectory.value(split.duration).ravel(), waypoints[-1],
                               atol=1e-9)
    with pytest.raises(RetimingError, match="nor of 1 of its parts halved 8 times"):
        retime(path, velocity_limits=V, acceleration_limits=A, smooth_fallback=False)
    whole = retime(path, velocity_limits=V, acceleration_limits=A, split_depth=0)
    monkeypatch.setattr(retiming, "Toppra", Toppra)
    optimal = retime(path, velocity_limits=V, acceleration_limits=A)
    assert optimal.grid == "default"
    # stopping at each halving costs little (32.9 s here, the optimum 32.8 s);
    # the smoothstep over the whole path, slowed by the bend, 79 s
    assert split.duration < 1.5 * optimal.duration < whole.duration


def test_a_kink_on_a_default_grid_point_is_one_grid_point():
    """Three evenly spaced waypoints on a line (a smoothed carry gave them): the middle
    break is on Toppra's default grid and comes back from the kinks an ulp off. Two grid
    points 3e-17 apart made Drake abort the whole process, so this runs in a subprocess."""
    code = (
        "import numpy as np\n"
        "from dishwash.manipulation import retiming as R\n"
        "d = np.array([0.0781, -0.0755, -0.0864, -0.0248, -0.0057, 0.0, 0.1599])\n"
        "p = R.path_through(0.3 + np.array([0 * d, d, 2 * d]))\n"
        "g = R._gridpoints(R._pieces(p)[0], 'default')\n"
        "assert np.diff(g).min() > 1e-9 * p.end_time(), np.diff(g).min()\n"
        "print(R.retime(p, velocity_limits=2.0, acceleration_limits=1.0).optimal_duration)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert float(done.stdout.split()[-1]) > 0


def test_a_waypoint_a_few_millimetres_from_the_start_is_dropped():
    """Bowl seed 1's carry began with an IK answer 3 mrad from the arm's start, then a
    0.07 rad step: the shape-preserving cubic bent by |q''| = 1300 there, Toppra found no
    solution on any grid, and the smoothstep fallback took 1822 s for the whole carry.
    Within _MIN_STEP the two are one: Toppra's own grid, in under a second."""
    q = np.array([[-0.6149, 0.5532, -0.6401, -2.6703, -0.6454, 4.1487, -1.5282],
                  [-0.6155, 0.5548, -0.6398, -2.6703, -0.6449, 4.1517, -1.5292],
                  [-0.6108, 0.5272, -0.649, -2.6567, -0.647, 4.0944, -1.5086]])
    path = path_through(q)
    np.testing.assert_array_equal(path.value(path.start_time()).ravel(), q[0])
    np.testing.assert_array_equal(path.value(path.end_time()).ravel(), q[-1])
    assert path.get_number_of_segments() == 1
    r = retime(path, velocity_limits=V, acceleration_limits=retiming.tracking_acceleration_limits())
    assert r.grid == "default" and r.optimal_duration < 1.0
    # far apart, every waypoint is kept
    spread = q[0] + np.outer([0, 1, 2], q[-1] - q[0]) + np.outer([0, 1, 0], [0.05] * 7)
    assert path_through(spread).get_number_of_segments() == 2


def test_close_grid_points_are_merged_keeping_both_ends():
    merge = retiming._thinned
    np.testing.assert_array_equal(merge(np.array([0, 1e-12, 0.5, 1 - 1e-12, 1.0]), 1e-9),
                                  [0, 0.5, 1.0])
    np.testing.assert_array_equal(merge(np.array([0.0, 1e-12, 1.0]), 1e-9), [0.0, 1.0])
    np.testing.assert_array_equal(merge(np.array([0.0, 0.5, 1.0]), 1e-9), [0.0, 0.5, 1.0])


def test_retime_validates_its_arguments():
    path = path_through(random_waypoints(0))
    with pytest.raises(ValueError, match="velocity_limits"):
        retime(path, velocity_limits=-V, acceleration_limits=A)
    with pytest.raises(ValueError, match="acceleration_limits"):
        retime(path, velocity_limits=V, acceleration_limits=[1.0, 2.0])
    with pytest.raises(ValueError, match="min_duration"):
        retime(path, velocity_limits=V, acceleration_limits=A, min_duration=-1.0)
    with pytest.raises(ValueError, match="waypoints"):
        JointPath(waypoints=np.zeros((3, 6)))
    with pytest.raises(ValueError, match="paced path must be a PiecewisePolynomial"):
        retime(PathParameterizedTrajectory(path, PiecewisePolynomial.FirstOrderHold(
            [0.0, 1.0], [[path.start_time(), path.end_time()]])), velocity_limits=V,
            acceleration_limits=A, paced=True)
    with pytest.raises(ValueError, match="pace must have one"):
        JointPath(waypoints=np.zeros((3, 7)), pace=[0.0, 1.0])
    with pytest.raises(ValueError, match="pace must not decrease"):
        JointPath(waypoints=np.zeros((3, 7)), pace=[0.0, 2.0, 1.0])
    with pytest.raises(ValueError, match="JointPath.air must be one bool per waypoint"):
        JointPath(waypoints=np.zeros((3, 7)), air=[True, False])
    with pytest.raises(ValueError, match="JointPath.air must be one bool per waypoint"):
        JointPath(waypoints=np.zeros((2, 7)), air=[1.0, 0.0])


def eval_retimer(path: JointPath) -> TimedTrajectory:
    retimer = ToppraRetimer()
    context = retimer.CreateDefaultContext()
    retimer.GetInputPort("path").FixValue(context, path)
    return retimer.GetOutputPort("trajectory").Eval(context)


def test_toppra_retimer_system():
    waypoints = random_waypoints(5)
    path = JointPath(step=3, start_time=1.5, waypoints=waypoints, min_duration=0.0, opening=0.03,
                     force=25.0)
    out = eval_retimer(path)
    assert (out.step, out.start_time, out.opening, out.force, out.failure) == (
        3, 1.5, 0.03, 25.0, None)
    expected = retime(path_through(waypoints), velocity_limits=V, acceleration_limits=A)
    assert out.duration == pytest.approx(expected.duration, rel=1e-9)
    np.testing.assert_allclose(out.q(1.5), waypoints[0], atol=1e-12)
    np.testing.assert_allclose(out.q(1.5 + out.duration), waypoints[-1], atol=1e-9)
    slow = eval_retimer(JointPath(step=4, waypoints=waypoints, min_duration=20.0))
    assert slow.step == 4 and slow.duration == pytest.approx(20.0, rel=1e-12)


def test_waypoint_s_is_the_path_parameter_at_each_waypoint():
    """s at every waypoint, a still one or one `path_through` drops at the one kept before
    it; the path passes through each kept waypoint at its s."""
    w = random_waypoints(2, n=4)
    waypoints = np.array([w[0], w[1], w[1], w[1] + 0.001, w[2], w[3]])
    s = waypoint_s(waypoints)
    path = path_through(waypoints)
    assert s[1] == s[2] == s[3] and s[0] == 0.0 and s[-1] == pytest.approx(path.end_time())
    for k in (0, 1, 4, 5):
        np.testing.assert_allclose(path.value(s[k]).ravel(), waypoints[k], atol=1e-12)


def test_the_retimer_times_where_a_carried_object_rests_on_a_support():
    """A carrying path set down at its second waypoint and lifted after its third: supported
    from reaching the one to leaving the other, in sim time; a run to the end is supported
    for ever after (the trajectory holds its end), and a path that carries nothing, or
    says nothing of the air, has no such times."""
    waypoints = random_waypoints(4, n=5)
    air = [True, False, False, True, False]
    out = eval_retimer(JointPath(step=2, start_time=3.0, waypoints=waypoints, carrying=True,
                                 air=air))
    (a, b), (c, d) = out.supported
    assert 3.0 < a < b < c < d == np.inf
    assert c == pytest.approx(3.0 + out.duration, abs=2e-3)  # the set-down at the end
    for t, k in ((a, 1), (b, 2), (c, 4)):
        np.testing.assert_allclose(out.q(t), waypoints[k], atol=5e-3)
    assert np.abs(out.q(a - 0.2) - waypoints[1]).max() > 5e-3
    assert np.abs(out.q(b + 0.2) - waypoints[2]).max() > 5e-3
    assert out.carrying_at(a - 0.01) and not out.carrying_at((a + b) / 2)
    assert out.carrying_at((b + c) / 2) and not out.carrying_at(c + 100.0)
    for path in (JointPath(waypoints=waypoints, air=air),
                 JointPath(waypoints=waypoints, carrying=True)):
        timed = eval_retimer(path)
        assert timed.supported == () and timed.carrying_at(a) == path.carrying


def test_toppra_retimer_passes_failures_through(monkeypatch):
    out = eval_retimer(JointPath(step=2, start_time=0.5, failure="no collision-free path"))
    assert (out.step, out.start_time, out.failure, out.trajectory) == (
        2, 0.5, "no collision-free path", None)
    monkeypatch.setattr(retiming, "Toppra", _NoSolution)  # the smoothstep instead
    out = eval_retimer(JointPath(step=6, waypoints=random_waypoints(0)))
    assert out.step == 6 and out.trajectory is not None and out.failure is None

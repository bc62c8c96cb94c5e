import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput
from pydrake.trajectories import PiecewisePolynomial

from dishwash.manipulation.command import (
    HAND_SPEED,
    LIMIT_MARGIN,
    LOAD_SPEED,
    LOAD_TIME,
    MAX_OFFSET,
    PERIOD,
    FrankaPdCommand,
    fr3_rate_limits,
    jerk_limited_step,
    limit_violations,
)
from dishwash.manipulation.messages import JointPath, TimedTrajectory
from dishwash.manipulation.retiming import (
    TRACKING_ERROR,
    ToppraRetimer,
    path_through,
    retime,
    tracking_acceleration_limits,
)
from dishwash.world.fr3 import ACCELERATION_LIMIT, JERK_LIMIT, Q_READY
from dishwash.world.station import make_sim_station

from conftest import small

LIMITS = fr3_rate_limits()


def waypoints(seed: int, n: int = 4) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return LIMITS.lower + (LIMITS.upper - LIMITS.lower) * (0.05 + 0.9 * rng.random((n, 7)))


def test_fr3_rate_limits():
    np.testing.assert_allclose(LIMITS.velocity, [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
    np.testing.assert_allclose(LIMITS.acceleration, ACCELERATION_LIMIT)
    np.testing.assert_allclose(LIMITS.jerk, JERK_LIMIT)
    np.testing.assert_allclose(LIMITS.lower[3], -3.0421)
    np.testing.assert_allclose(LIMITS.upper[5], 4.5169)


def test_limit_violations_counts_each_kind():
    n = 50
    t = np.arange(n)[:, None] * PERIOD
    q0 = np.tile(Q_READY, (n, 1))
    joint = np.eye(7)[0]
    at_rest = limit_violations(q0)
    assert at_rest == dict(position=0, velocity=0, acceleration=0, jerk=0, total=0)
    # Outside the joint limits at every sample (joint 4's upper limit is -0.1518).
    outside = q0 + np.eye(7)[3] * (0.2 - Q_READY[3])
    assert limit_violations(outside) == dict(position=n, velocity=0, acceleration=0, jerk=0,
                                             total=n)
    # Constant velocity 10 % over the limit: every difference but the first (not from rest).
    fast = q0 + joint * 1.1 * LIMITS.velocity[0] * t
    assert limit_violations(fast, from_rest=False) == dict(
        position=0, velocity=n - 1, acceleration=0, jerk=0, total=n - 1)
    # From rest, the same stream jumps in velocity at its second sample: the acceleration
    # breaks there, the jerk there and once more as the acceleration falls back to zero.
    assert limit_violations(fast) == dict(position=0, velocity=n - 1, acceleration=1, jerk=2,
                                          total=n - 1)
    # Constant acceleration 12 rad/s² (velocity stays under 0.6 rad/s).
    accelerating = q0 + joint * 6.0 * t**2
    assert limit_violations(accelerating, from_rest=False) == dict(
        position=0, velocity=0, acceleration=n - 2, jerk=0, total=n - 2)
    # One acceleration step of 6 rad/s² within a tick: a jerk of 6000 rad/s³, once.
    acceleration = np.where(np.arange(n) >= 10, 6.0, 0.0)[:, None]
    stepping = q0 + joint * np.cumsum(np.cumsum(acceleration, axis=0) * PERIOD, axis=0) * PERIOD
    assert limit_violations(stepping) == dict(position=0, velocity=0, acceleration=0, jerk=1,
                                              total=1)
    # A constant jerk right at the limit passes; 0.1 % over it breaks at every third difference.
    for scale, expected in ((1.0, 0), (1.001, n - 3)):
        jerky = q0 + joint * scale * JERK_LIMIT * t**3 / 6
        assert limit_violations(jerky[:n], from_rest=False)["jerk"] == expected
    with pytest.raises(ValueError, match="N x 7"):
        limit_violations(np.zeros((5, 6)))


def run_steps(q0, target, steps: int) -> np.ndarray:
    state = np.stack([q0, np.zeros(7), np.zeros(7)])
    desired = np.stack([target] * 3)
    q = [q0]
    for _ in range(steps):
        state = jerk_limited_step(state, desired, LIMITS)
        q.append(state[0])
    return np.array(q)


@pytest.mark.parametrize("step", [1e-3, 0.05, 0.5, 2.0])
def test_jerk_limited_step_reaches_a_target_within_the_limits_without_overshoot(step):
    q0 = Q_READY.copy()
    target = np.clip(q0 + step * np.array([1, -1, 1, 1, -1, 1, -1]), LIMITS.lower, LIMITS.upper)
    q = run_steps(q0, target, 2500)
    assert limit_violations(q)["total"] == 0
    np.testing.assert_allclose(q[-1], target, atol=1e-9)
    progress = (q - q0) / np.where(target != q0, target - q0, 1.0)
    assert progress.max() <= 1.0 + 1e-6  # no overshoot


def test_jerk_limited_step_keeps_a_target_beyond_the_limits_out():
    q0 = np.array([2.6, 0.0, 0.0, -0.3, 0.0, 1.0, 0.0])
    target = q0 + np.array([1.0, 0, 0, 1.0, 0, 0, 0])  # past joint 1's and joint 4's limits
    q = run_steps(q0, target, 1500)
    assert limit_violations(q)["total"] == 0
    np.testing.assert_allclose(q[-1], np.clip(target, LIMITS.lower, LIMITS.upper), atol=1e-9)


def command_diagram(q0):
    """ToppraRetimer -> FrankaPdCommand, with fr3.position logged at 1 kHz."""
    builder = DiagramBuilder()
    retimer = builder.AddSystem(ToppraRetimer())
    retimer.set_name("retimer")
    command = builder.AddSystem(FrankaPdCommand(q0))
    command.set_name("command")
    builder.Connect(retimer.GetOutputPort("trajectory"), command.GetInputPort("trajectory"))
    log = LogVectorOutput(command.GetOutputPort("fr3.position"), builder, PERIOD)
    builder.ExportInput(retimer.GetInputPort("path"), "path")
    diagram = builder.Build()
    return diagram, retimer, command, log


@pytest.mark.parametrize("seed", [0, 1])
def test_command_stream_tracks_a_toppra_trajectory_within_all_limits(seed, record_property):
    path = waypoints(seed)
    diagram, retimer, command, log = command_diagram(path[0])
    context = diagram.CreateDefaultContext()
    start = 0.2
    diagram.GetInputPort("path").FixValue(context, JointPath(step=1, start_time=start,
                                                             waypoints=path, opening=0.02))
    message = retimer.GetOutputPort("trajectory").Eval(retimer.GetMyContextFromRoot(context))
    Simulator(diagram, context).AdvanceTo(start + message.duration + 0.5)
    samples = log.FindLog(context)
    t, q = samples.sample_times(), samples.data().T
    np.testing.assert_allclose(np.diff(t), PERIOD, rtol=1e-9)  # one sample per tick
    assert t[-1] > start + message.duration + 0.5 - PERIOD
    assert limit_violations(q) == dict(position=0, velocity=0, acceleration=0, jerk=0, total=0)
    desired = np.array([message.q(ti) for ti in t])
    error = np.max(np.abs(q - desired))
    record_property("max_tracking_error_rad", error)
    assert error < 2e-3
    np.testing.assert_allclose(q[-1], path[-1], atol=1e-3)
    # Without the limiter: Toppra's bang-bang accelerations sampled at 1 kHz break the jerk limit.
    assert limit_violations(desired)["jerk"] > 0
    command_context = command.GetMyContextFromRoot(context)
    assert command.GetOutputPort("hand.position").Eval(command_context)[0] == 0.02
    np.testing.assert_allclose(command.GetOutputPort("fr3.velocity").Eval(command_context), 0.0,
                               atol=1e-6)


def _command_alone(q0, logged: str):
    """A FrankaPdCommand alone in a Diagram with its `logged` output logged every tick:
    (diagram, context, command, its context, the log sink)."""
    command = FrankaPdCommand(q0)
    builder = DiagramBuilder()
    builder.AddSystem(command)
    log = LogVectorOutput(command.GetOutputPort(logged), builder, PERIOD)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    return diagram, context, command, command.GetMyContextFromRoot(context), log


def test_the_hand_opening_moves_at_the_hand_speed():
    """A new opening is not stepped to (the fingers would shut at up to 1 m/s and strike a
    thin handle): the command moves to it at HAND_SPEED, and then holds it exactly."""
    q0 = waypoints(0)[0]
    diagram, context, command, command_context, log = _command_alone(q0, "hand.position")
    hold = PiecewisePolynomial(np.asarray(q0).reshape(-1, 1))
    command.GetInputPort("trajectory").FixValue(command_context, TimedTrajectory(
        step=1, trajectory=hold, opening=0.0, force=40.0))
    Simulator(diagram, context).AdvanceTo(1.0)
    t, opening = log.FindLog(context).sample_times(), log.FindLog(context).data()[0]
    assert np.max(np.abs(np.diff(opening))) <= HAND_SPEED * PERIOD + 1e-12
    assert opening[np.searchsorted(t, 0.3)] == pytest.approx(0.08 - 0.3 * HAND_SPEED, abs=2e-3)
    assert opening[-1] == 0.0


def test_failure_mid_motion_brakes_and_holds_the_position_and_hand_command():
    path = waypoints(3)
    retimed = retime(path_through(path), velocity_limits=LIMITS.velocity,
                     acceleration_limits=LIMITS.acceleration)
    diagram, context, command, command_context, log = _command_alone(path[0], "fr3.position")
    port = command.GetInputPort("trajectory")
    moving = TimedTrajectory(step=1, trajectory=retimed.trajectory, opening=0.03, force=15.0)
    port.FixValue(command_context, moving)
    simulator = Simulator(diagram, context)
    stop = 0.5 * retimed.duration  # mid-motion, at speed
    simulator.AdvanceTo(stop)
    port.FixValue(command_context, TimedTrajectory(step=2, failure="no plan"))
    simulator.AdvanceTo(stop + 1.0)
    t, q = log.FindLog(context).sample_times(), log.FindLog(context).data().T
    assert limit_violations(q)["total"] == 0
    # It stops a little past where it was, without turning back, and stays there.
    after = q[t >= stop]
    assert np.linalg.norm(after[1] - after[0]) / PERIOD > 0.5  # it was moving
    travel = np.linalg.norm(after - after[0], axis=1)
    assert travel[-1] < 1.0 and np.all(np.diff(travel) >= -1e-9)
    np.testing.assert_allclose(after[-200:], np.tile(after[-1], (200, 1)), atol=1e-12)
    assert command.GetOutputPort("hand.position").Eval(command_context)[0] == 0.03
    assert command.GetOutputPort("hand.force_limit").Eval(command_context)[0] == 15.0


def test_franka_pd_command_ports_initial_state_and_no_feedthrough():
    command = FrankaPdCommand()
    context = command.CreateDefaultContext()
    command.GetInputPort("trajectory").FixValue(context, TimedTrajectory())
    np.testing.assert_allclose(command.GetOutputPort("fr3.position").Eval(context), Q_READY)
    q = Q_READY + 0.1
    command.set_initial(context, q)
    np.testing.assert_allclose(command.GetOutputPort("fr3.position").Eval(context), q)
    np.testing.assert_allclose(command.GetOutputPort("fr3.velocity").Eval(context), 0.0)
    np.testing.assert_allclose(command.GetOutputPort("hand.position").Eval(context), [0.08])
    np.testing.assert_allclose(command.GetOutputPort("hand.force_limit").Eval(context), [40.0])
    names = [command.get_output_port(i).get_name() for i in range(command.num_output_ports())]
    assert names == ["fr3.position", "fr3.velocity", "hand.position", "hand.force_limit"]
    assert not any(command.HasDirectFeedthrough(j, i) for i in range(len(names))
                   for j in range(command.num_input_ports()))
    assert [command.get_input_port(i).get_name() for i in range(command.num_input_ports())] \
        == ["trajectory", "fr3.position_measured"]
    assert context.num_discrete_state_groups() == 3  # command, hand, load offset
    assert context.get_discrete_state(0).size() == 21
    with pytest.raises(ValueError, match="q0"):
        FrankaPdCommand(np.zeros(6))


def _lag_on_the_station(acceleration_limits) -> float:
    """The sim station's PD arm following one retimed move: the largest gap (rad) between
    the commanded and the measured joint positions."""
    builder = DiagramBuilder()
    station = builder.AddSystem(make_sim_station(scenario=small("lab", cameras=1, width=32,
                                                                height=24)))
    retimer = builder.AddSystem(ToppraRetimer(acceleration_limits=acceleration_limits))
    command = builder.AddSystem(FrankaPdCommand(Q_READY))
    builder.Connect(retimer.GetOutputPort("trajectory"), command.GetInputPort("trajectory"))
    for port in ("fr3.position", "fr3.velocity", "hand.position", "hand.force_limit"):
        builder.Connect(command.GetOutputPort(port), station.GetInputPort(port))
    commanded = LogVectorOutput(command.GetOutputPort("fr3.position"), builder, 0.01)
    measured = LogVectorOutput(station.GetOutputPort("fr3.position_measured"), builder, 0.01)
    builder.ExportInput(retimer.GetInputPort("path"), "path")
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    move = np.array([Q_READY, Q_READY + [0.8, 0.5, 0.0, -0.5, 0.0, 0.4, 0.0]])
    diagram.GetInputPort("path").FixValue(context, JointPath(step=1, start_time=0.1,
                                                             waypoints=move))
    message = retimer.GetOutputPort("trajectory").Eval(retimer.GetMyContextFromRoot(context))
    Simulator(diagram, context).AdvanceTo(0.1 + message.duration)
    q_c, q_m = commanded.FindLog(context).data(), measured.FindLog(context).data()
    return float(np.max(np.abs(q_c - q_m)))


def test_at_the_tracking_limits_the_pd_arm_keeps_up_with_its_command():
    """Polymetis' gains are soft: at libfranka's accelerations the shoulder lags its command
    by a tenth of a radian and more (the hand sweeps centimetres off the planned path); at
    `tracking_acceleration_limits` it stays within about the error they are set for."""
    assert _lag_on_the_station(tracking_acceleration_limits()) < 2 * TRACKING_ERROR
    assert _lag_on_the_station(ACCELERATION_LIMIT) > 0.1
    limits = tracking_acceleration_limits()
    assert (limits <= ACCELERATION_LIMIT).all() and limits[1] < limits[6]


class _SaggingArm(LeafSystem):
    """An arm that follows its command exactly, `sag` rad short of it (a load its gravity
    compensation does not know)."""

    def __init__(self, sag):
        super().__init__()
        self._sag = np.asarray(sag, float)
        self._command = self.DeclareVectorInputPort("fr3.position", 7)
        self.DeclareVectorOutputPort(
            "fr3.position_measured", 7,
            lambda context, out: out.SetFromVector(self._command.Eval(context) - self._sag))


def _on_a_sagging_arm(q0: np.ndarray, sag) -> tuple:
    """A FrankaPdCommand starting at q0 in a loop with a `_SaggingArm` (sag rad below the
    command): (builder, command, arm)."""
    builder = DiagramBuilder()
    command = builder.AddSystem(FrankaPdCommand(q0))
    arm = builder.AddSystem(_SaggingArm(np.broadcast_to(sag, (7,))))
    builder.Connect(command.GetOutputPort("fr3.position"), arm.GetInputPort("fr3.position"))
    builder.Connect(arm.GetOutputPort("fr3.position_measured"),
                    command.GetInputPort("fr3.position_measured"))
    return builder, command, arm


@pytest.mark.parametrize("sag, carrying, left", [(0.08, True, 0.0), (0.4, True, 0.4 - MAX_OFFSET),
                                                 (0.08, False, 0.08), ("limit", True, None)])
def test_a_load_the_arm_does_not_know_is_taken_out(sag, carrying, left):
    """Held still at Q_READY with a load: while carrying, the measured position comes to
    the desired one within a few time constants (up to `MAX_OFFSET`), the stream within
    every limit; a trajectory that carries nothing (a push) is not offset."""
    q0 = Q_READY.copy()
    if sag == "limit":  # joint 1 held 1 cm inside its upper limit, sagging 10 cm-rad below
        q0[0], sag = LIMITS.upper[0] - 0.01, np.eye(7)[0] * 0.1
    builder, command, arm = _on_a_sagging_arm(q0, sag)
    log = LogVectorOutput(arm.GetOutputPort("fr3.position_measured"), builder, PERIOD)
    commanded = LogVectorOutput(command.GetOutputPort("fr3.position"), builder, PERIOD)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    still = PiecewisePolynomial.FirstOrderHold([0.0, 1.0], np.column_stack([q0] * 2))
    command.GetInputPort("trajectory").FixValue(command.GetMyMutableContextFromRoot(context),
                                                TimedTrajectory(step=1, trajectory=still,
                                                                carrying=carrying))
    Simulator(diagram, context).AdvanceTo(8 * LOAD_TIME)
    measured = log.FindLog(context).data().T
    stream = commanded.FindLog(context).data().T
    assert limit_violations(stream)["total"] == 0
    assert np.abs(measured[0] - (q0 - sag)).max() < 1e-9  # it did sag at first
    if left is None:  # within LIMIT_MARGIN of the limit already: no offset further on
        assert LIMITS.upper[0] - q0[0] < LIMIT_MARGIN
        assert stream[:, 0].max() <= q0[0] + 1e-9
    else:
        np.testing.assert_allclose(measured[-1], q0 - left, atol=2e-3)


def test_the_load_offset_learns_nothing_while_the_held_object_rests_on_a_support():
    """Carried, then set down at t = 1 s on a support that holds the arm 0.05 rad from its
    command (as the rack held it while the trajectory pressed the cup into it, cup seed 3,
    stop 27): the offset learnt in the air decays there, and the arm pushes no harder; with
    no `supported` interval it winds up and takes the whole gap out."""
    measured = {}
    for supported in (((1.0, np.inf),), ()):
        builder, command, arm = _on_a_sagging_arm(Q_READY, 0.05)
        diagram = builder.Build()
        context = diagram.CreateDefaultContext()
        command_context = command.GetMyMutableContextFromRoot(context)
        still = PiecewisePolynomial.FirstOrderHold([0.0, 1.0], np.column_stack([Q_READY] * 2))
        command.GetInputPort("trajectory").FixValue(command_context, TimedTrajectory(
            step=1, trajectory=still, carrying=True, supported=supported))
        simulator = Simulator(diagram, context)
        simulator.AdvanceTo(1.0)
        learnt = command_context.get_discrete_state(2).get_value().copy()
        assert np.all(learnt > 0.01)  # in the air: the sag is being taken out
        simulator.AdvanceTo(1.0 + 8 * LOAD_TIME)
        measured[bool(supported)] = arm.GetOutputPort("fr3.position_measured").Eval(
            arm.GetMyContextFromRoot(context))
    np.testing.assert_allclose(measured[True], Q_READY - 0.05, atol=2e-3)
    np.testing.assert_allclose(measured[False], Q_READY, atol=2e-3)


#: Where cup seed 2's elbow swung into the faucet at stop 14: the arm at full stretch, the
#: base joint's inertia 2.3 kg m^2.
OUTSTRETCHED = np.array([-0.329, 0.995, 0.11, -1.67, 0.605, 0.874, 2.492])


def test_the_load_offset_does_not_set_an_outstretched_arm_swinging():
    """The real PD arm held still while carrying, nudged 0.02 rad on its base joint: the
    nudge dies away. With a 0.4 s integral on every joint it grew into a 0.06 rad swing of
    joints 1 and 3 (see LOAD_STABILITY)."""
    builder = DiagramBuilder()
    station = builder.AddSystem(make_sim_station(scenario=small("lab", cameras=1, width=32,
                                                                height=24)))
    command = builder.AddSystem(FrankaPdCommand(OUTSTRETCHED))
    for port in ("fr3.position", "fr3.velocity", "hand.position", "hand.force_limit"):
        builder.Connect(command.GetOutputPort(port), station.GetInputPort(port))
    builder.Connect(station.GetOutputPort("fr3.position_measured"),
                    command.GetInputPort("fr3.position_measured"))
    log = LogVectorOutput(station.GetOutputPort("fr3.position_measured"), builder, 0.01)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant = station.plant()
    plant.SetPositions(plant.GetMyMutableContextFromRoot(context),
                       plant.GetModelInstanceByName("fr3"), OUTSTRETCHED + [0.02, 0, 0, 0, 0, 0, 0])
    still = PiecewisePolynomial.FirstOrderHold([0.0, 1.0], np.column_stack([OUTSTRETCHED] * 2))
    command.GetInputPort("trajectory").FixValue(
        command.GetMyMutableContextFromRoot(context),
        TimedTrajectory(step=1, trajectory=still, carrying=True))
    Simulator(diagram, context).AdvanceTo(7.0)
    t, error = log.FindLog(context).sample_times(), log.FindLog(context).data().T - OUTSTRETCHED
    assert np.abs(error[t < 1.0]).max() >= 0.019  # it was nudged
    assert np.abs(error[t > 5.0]).max() < 0.005
    assert (command.load_times(OUTSTRETCHED)[:3] > LOAD_TIME).all()
    np.testing.assert_array_equal(command.load_times(Q_READY)[4:], LOAD_TIME)


def test_the_load_offset_holds_while_the_motion_is_fast():
    """A carried move at 0.5 rad/s (above `LOAD_SPEED`): the offset learns nothing on the
    way (the lag of a fast motion is not a load) and takes the sag out once it has stopped."""
    q1 = Q_READY + np.eye(7)[0] * 0.5
    move = PiecewisePolynomial.FirstOrderHold([0.0, 1.0], np.column_stack([Q_READY, q1]))
    assert 0.5 > LOAD_SPEED
    builder, command, arm = _on_a_sagging_arm(Q_READY, 0.05)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    command_context = command.GetMyMutableContextFromRoot(context)
    command.GetInputPort("trajectory").FixValue(
        command_context, TimedTrajectory(step=1, trajectory=move, carrying=True))
    simulator = Simulator(diagram, context)
    simulator.AdvanceTo(0.95)
    offset = command_context.get_discrete_state(2).get_value()
    np.testing.assert_allclose(offset, 0.0, atol=1e-12)  # joint 1 moved fast throughout
    simulator.AdvanceTo(1.0 + 8 * LOAD_TIME)
    measured = arm.GetOutputPort("fr3.position_measured").Eval(
        arm.GetMyContextFromRoot(context))
    np.testing.assert_allclose(measured, q1, atol=2e-3)

"""The FR3's 1 kHz joint command: a retimed trajectory made safe for libfranka's rate limits.

Toppra's time-optimal profile (retiming.py) switches its acceleration between the limits from
one grid point to the next: at 1 kHz that is a jerk far beyond the FR3's 5000 rad/s³, and
libfranka aborts such a motion ("joint_motion_generator_*_discontinuity"). `jerk_limited_step`
is a discrete-time tracker in the spirit of libfranka's `limitRate` for joint positions: it
follows the desired positions with their own finite-difference velocity and acceleration as
feed-forward, and clamps jerk, then acceleration, then velocity, then position, in that order.
Its velocity clamp looks ahead (it never lets the velocity reach a point from which the jerk
limit could not stop it at the velocity limit), so the clamps never undo each other and every
1 ms finite difference of the command stays within the limits.

`FrankaPdCommand` runs it at 1 kHz inside a Diagram; `limit_violations` checks a recorded
1 kHz stream the way the robot would. To record the stream, log `fr3.position` with a Drake
`VectorLogSink` at publish period 0.001 (`LogVectorOutput(port, builder, 0.001)`): it samples
once per command tick.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cache

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from dishwash.manipulation.messages import TimedTrajectory
from dishwash.world.fr3 import (
    ACCELERATION_LIMIT,
    FR3_JOINTS,
    JERK_LIMIT,
    KQ,
    KQD,
    Q_READY,
    joint_limits,
    make_control_plant,
)

logger = logging.getLogger(__name__)

#: The FR3's command period (s).
PERIOD = 0.001
#: Time constant (s) of the load offset's integral, and the largest offset (rad) per joint:
#: 0.4 s stays well inside the PD arm's own bandwidth (about 5 rad/s at the shoulder); 0.25
#: rad is 10 Nm at the shoulder's 40 Nm/rad, about 1.5 kg at arm's length.
LOAD_TIME = 0.4
MAX_OFFSET = 0.25
#: The integral closes a loop around the PD joint (inertia M, gains Kq, Dq): a single joint's
#: error obeys M s^3 + Dq s^2 + (Kq + Dq/T) s + Kq/T = 0, stable only for a time constant
#: T > M/Dq - Dq/Kq (Routh). At arm's length the base joint's M_11 is 2.3 kg m^2, and at
#: 0.4 s a 0.02 rad nudge grew to a 0.06 rad swing of joints 1 and 3 while a cup was carried
#: past the faucet (cup seed 2, stop 14), which the elbow then hit. The joints are coupled
#: (1 and 3 turn about nearly the same axis when joint 2 is near 0), so M is each row's sum
#: of |M_ij| at the measured configuration, and T is at least LOAD_STABILITY times the bound.
#: On the linearized 7-joint loop at 400 random configurations, with up to 0.3 kg m^2 more
#: for a held load: all stable, the slowest mode decaying at 0.22/s or faster (a factor 3 on
#: the diagonal alone left 9 of 800 unstable).
LOAD_STABILITY = 2.0
#: rad: how near a joint limit the load offset may take the command
LIMIT_MARGIN = 0.05
#: rad/s: the load offset learns only while every joint's desired speed is below this (a
#: fast motion's lag is dynamic: integrated, it swung the offset by 0.13 rad in 0.5 s)
LOAD_SPEED = 0.15
#: m/s: how fast the hand's commanded opening moves to a new one, as a gripper's move or grasp
#: command takes a speed. Stepped at once, the fingers shut at up to 1 m/s under the force
#: limit: on the fork's 4 mm handle they struck its edges, tipped it up and rode over it
#: (lab trial, README stop 18), where closing at 0.07 m/s in a scripted run lifted it.
HAND_SPEED = 0.1


@dataclass(frozen=True, eq=False)
class RateLimits:
    """Joint position (rad), velocity (rad/s), acceleration (rad/s²) and jerk (rad/s³) limits,
    one per joint (acceleration and jerk may be scalars)."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray | float = ACCELERATION_LIMIT
    jerk: np.ndarray | float = JERK_LIMIT

    def __post_init__(self):
        n = np.size(self.lower)
        for name in ("lower", "upper", "velocity", "acceleration", "jerk"):
            value = np.broadcast_to(np.asarray(getattr(self, name), dtype=float), (n,)).copy()
            value.flags.writeable = False
            object.__setattr__(self, name, value)
        if not np.all(self.lower < self.upper):
            raise ValueError(f"RateLimits: lower {self.lower} must be below upper {self.upper}")
        for name in ("velocity", "acceleration", "jerk"):
            if not np.all(getattr(self, name) > 0):
                raise ValueError(f"RateLimits.{name} must be positive, got {getattr(self, name)}")


@cache
def fr3_rate_limits() -> RateLimits:
    """The FR3's joint limits (from its model) and libfranka's acceleration and jerk limits."""
    plant, fr3, _ = make_control_plant()
    limits = joint_limits(plant, fr3)
    return RateLimits(limits["lower"], limits["upper"], limits["velocity"])


@dataclass(frozen=True)
class TrackerGains:
    """The tracker's feedback: a position loop of gain `position` (1/s) inside a velocity loop
    of gain `velocity` (1/s; 4x the position gain is critically damped). Position errors so
    large that the position loop would ask for more than `braking` (rad/s²) to stop in time are
    closed at sqrt(2 braking |e|) instead, which does not overshoot."""

    position: float = 15.0
    velocity: float = 60.0
    braking: float = 0.5 * ACCELERATION_LIMIT


def jerk_limited_step(state: np.ndarray, desired: np.ndarray, limits: RateLimits,
                      gains: TrackerGains = TrackerGains(), dt: float = PERIOD) -> np.ndarray:
    """One tick of the rate-limited tracker.

    `state` is the last command, rows [q, v, a] (3 x n), with v and a its backward finite
    differences; `desired` holds the desired positions at this tick and the two before it
    (3 x n, newest first). Returns the new command [q, v, a], such that the finite differences
    of the command stream stay within `limits` (position, velocity, acceleration, jerk)."""
    q, v, a = state
    target = np.clip(desired, limits.lower, limits.upper)
    v_d = (target[0] - target[1]) / dt
    a_d = (v_d - (target[1] - target[2]) / dt) / dt
    # The errors left if the command followed the desired acceleration exactly this tick.
    v_pred = v + a_d * dt
    e = target[0] - (q + v_pred * dt)
    e_v = v_d - v_pred
    v_fix = np.sign(e) * np.minimum(gains.position * np.abs(e),
                                    np.sqrt(2 * gains.braking * np.abs(e)))
    a_new = a_d + gains.velocity * (e_v + v_fix)
    jerk_step = limits.jerk * dt
    a_new = np.clip(a_new, a - jerk_step, a + jerk_step)
    a_new = np.clip(a_new, -limits.acceleration, limits.acceleration)
    # Velocity, looking ahead: with a > 0 the jerk limit still adds up to a²/(2 J) to v before
    # a reaches 0; keep v + a dt + a²/(2 J) <= V (and the mirror image below).
    J = limits.jerk
    a_up = J * (np.sqrt(dt**2 + 2 * np.maximum(limits.velocity - v, 0.0) / J) - dt)
    a_down = -J * (np.sqrt(dt**2 + 2 * np.maximum(limits.velocity + v, 0.0) / J) - dt)
    a_new = np.clip(a_new, a_down, a_up)
    v_new = v + a_new * dt
    q_new = q + v_new * dt
    # Position last: only acts if the tracker overshoots a target at a joint limit.
    q_clipped = np.clip(q_new, limits.lower, limits.upper)
    if np.any(q_clipped != q_new):
        logger.debug("command clipped to the joint limits by up to %.2g rad",
                     np.max(np.abs(q_clipped - q_new)))
        v_new = (q_clipped - q) / dt
        a_new = (v_new - v) / dt
    return np.stack([q_clipped, v_new, a_new])


def limit_violations(q_samples: np.ndarray, dt: float = PERIOD, limits: RateLimits | None = None,
                     *, rtol: float = 1e-6, from_rest: bool = True) -> dict[str, int]:
    """How many samples of a joint command stream (N x n, one row per tick) break each limit,
    with velocity, acceleration and jerk from backward finite differences over `dt`, as the
    robot computes them. `from_rest`: the stream starts from rest at its first sample (the
    robot's state before the first command), so a jump at the start counts too.

    Returns counts for "position", "velocity", "acceleration", "jerk" (samples with at least
    one joint beyond that limit by more than `rtol`, relative) and "total" (samples beyond any
    limit). Default limits: the FR3's (`fr3_rate_limits()`)."""
    limits = fr3_rate_limits() if limits is None else limits
    q = np.asarray(q_samples, dtype=float)
    if q.ndim != 2 or q.shape[1] != len(limits.lower):
        raise ValueError(f"q_samples must be N x {len(limits.lower)}, got shape {q.shape}")
    if from_rest:
        q = np.vstack([np.repeat(q[:1], 3, axis=0), q])
    pad = 3 if from_rest else 0
    v = np.diff(q, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt

    def beyond(x, limit, offset):
        """Per sample of the stream: any joint beyond the limit (x starts `offset` samples
        into the padded stream)."""
        bad = np.zeros(len(q), dtype=bool)
        bad[offset:] = np.any(np.abs(x) > limit * (1 + rtol), axis=1)
        return bad[pad:]

    position = np.any((q < limits.lower - rtol * np.abs(limits.lower))
                      | (q > limits.upper + rtol * np.abs(limits.upper)), axis=1)[pad:]
    bad = {
        "position": position,
        "velocity": beyond(v, limits.velocity, 1),
        "acceleration": beyond(a, limits.acceleration, 2),
        "jerk": beyond(j, limits.jerk, 3),
    }
    counts = {kind: int(np.count_nonzero(mask)) for kind, mask in bad.items()}
    counts["total"] = int(np.count_nonzero(np.any(list(bad.values()), axis=0)))
    return counts


class FrankaPdCommand(LeafSystem):
    """Turns the current `TimedTrajectory` into the FR3's 1 kHz joint command and the hand's
    command.

    .. pydrake_system::

        name: FrankaPdCommand
        input_ports:
        - trajectory
        - fr3.position_measured
        output_ports:
        - fr3.position
        - fr3.velocity
        - hand.position
        - hand.force_limit

    Every 1 ms it samples the trajectory's joint positions (rad) at the time the new command
    is output (one period ahead) and passes them through `jerk_limited_step`: `fr3.position`
    and `fr3.velocity` are the command's position and velocity, within the FR3's position,
    velocity, acceleration and jerk limits. The hand gets the trajectory's force (N) and its
    opening (m), reached at HAND_SPEED.

    Load: the PD arm's gravity compensation knows the robot, not what it holds. With
    Polymetis' soft gains a bowl of water held at arm's length sags it centimetres below its
    command, into the sink it is carried over. While a trajectory is `carrying` and
    `fr3.position_measured` is connected, the desired positions are offset by the integral
    of the gap between them and the measured ones (each joint's time constant at least
    `load_time`, longer where the arm's inertia needs it to stay stable: `load_times`; each
    joint's offset within `max_offset` rad), learnt while the motion is slow (`LOAD_SPEED`)
    and held while it is fast: the sag of a steady load goes in a few seconds. Other
    trajectories let the offset decay at the same rate (a push against the lever would wind
    it up, and the arm would lunge when the lever gave way), and so does a carrying one
    while the held object rests on a support (`TimedTrajectory.supported`: set down on the
    rack and pressed into it as the demonstration was, the arm lagged its command, and the
    offset would learn that lag as a load and press harder and harder). The offset is
    applied before the rate limits, so the stream stays within them; while a failure is
    held it is kept.

    A TimedTrajectory without a trajectory (a failure) holds the last commanded position
    (braking to rest first if it arrives mid-motion) and the last hand command. The outputs come
    from the discrete state only (no direct feedthrough). The command starts at rest at `q0`
    (default: Q_READY), or at `set_initial`'s q.
    """

    def __init__(self, q0: np.ndarray | None = None, *, limits: RateLimits | None = None,
                 gains: TrackerGains = TrackerGains(), opening: float = 0.08,
                 force: float = 40.0, load_time: float = LOAD_TIME,
                 max_offset: float = MAX_OFFSET):
        super().__init__()
        self._limits = fr3_rate_limits() if limits is None else limits
        self._gains = gains
        if load_time <= 0 or max_offset < 0:
            raise ValueError(f"FrankaPdCommand: load_time must be positive and max_offset "
                             f"at least 0, got {load_time}, {max_offset}")
        self._load_time, self._max_offset = load_time, max_offset
        self._plant, fr3, _ = make_control_plant()
        self._plant_context = self._plant.CreateDefaultContext()
        self._fr3 = fr3
        first = self._plant.GetJointByName(FR3_JOINTS[0], fr3).velocity_start()
        self._arm_velocities = slice(first, first + 7)
        self._offset_lower = self._limits.lower + LIMIT_MARGIN
        self._offset_upper = self._limits.upper - LIMIT_MARGIN
        n = len(self._limits.lower)
        q0 = np.array(Q_READY if q0 is None else q0, dtype=float)
        if q0.shape != (n,):
            raise ValueError(f"FrankaPdCommand: q0 must have {n} entries, got shape {q0.shape}")
        self._n = n
        self._trajectory_port = self.DeclareAbstractInputPort(
            "trajectory", AbstractValue.Make(TimedTrajectory()))
        self._measured = self.DeclareVectorInputPort("fr3.position_measured", n)
        # [q, v, a] of the command, and the hand command [opening, force].
        self._command = self.DeclareDiscreteState(np.concatenate([q0, np.zeros(2 * n)]))
        self._hand = self.DeclareDiscreteState([opening, force])
        self._offset = self.DeclareDiscreteState(np.zeros(n))  # the load's, in rad
        self.DeclarePeriodicDiscreteUpdateEvent(PERIOD, 0.0, self._update)
        command = {self.discrete_state_ticket(self._command)}
        hand = {self.discrete_state_ticket(self._hand)}
        self.DeclareVectorOutputPort("fr3.position", n, self._calc_position, command)
        self.DeclareVectorOutputPort("fr3.velocity", n, self._calc_velocity, command)
        self.DeclareVectorOutputPort("hand.position", 1, self._calc_opening, hand)
        self.DeclareVectorOutputPort("hand.force_limit", 1, self._calc_force, hand)

    def load_times(self, q: np.ndarray) -> np.ndarray:
        """Each joint's time constant (s) of the load offset at arm configuration q: at least
        `load_time`, and LOAD_STABILITY times the bound that keeps the loop stable."""
        self._plant.SetPositions(self._plant_context, self._fr3, q)
        arm = self._arm_velocities
        inertia = np.abs(self._plant.CalcMassMatrix(self._plant_context)[arm, arm]).sum(axis=1)
        return np.maximum(self._load_time, LOAD_STABILITY * (inertia / KQD - KQD / KQ))

    def set_initial(self, context, q: np.ndarray) -> None:
        """Starts the command at rest at q (e.g. the measured position) in this context."""
        q = np.asarray(q, dtype=float)
        context.SetDiscreteState(self._command, np.concatenate([q, np.zeros(2 * self._n)]))

    def _update(self, context, discrete_state) -> None:
        message = self._trajectory_port.Eval(context)
        state = context.get_discrete_state(self._command).get_value().reshape(3, self._n)
        offset = context.get_discrete_state(self._offset).get_value()
        if message.trajectory is None:
            # Brake (within the limits) and hold wherever the command comes to rest (the
            # load's offset kept as it is: it is in the command already).
            desired = np.stack([state[0] - offset] * 3)
        else:
            t = context.get_time() + PERIOD
            desired = np.stack([message.q(t - i * PERIOD) for i in range(3)])
            opening = context.get_discrete_state(self._hand).get_value()[0]
            gap, step = message.opening - opening, HAND_SPEED * PERIOD
            opening = message.opening if abs(gap) <= step else opening + np.sign(gap) * step
            discrete_state.set_value(self._hand, [opening, message.force])
            slow = np.max(np.abs(desired[0] - desired[1])) / PERIOD < LOAD_SPEED
            carrying = message.carrying_at(context.get_time())
            if carrying and slow and self._measured.HasValue(context):
                measured = self._measured.Eval(context)
                gap = desired[1] - measured  # where the arm should be now
                offset = np.clip(offset + PERIOD / self.load_times(measured) * gap,
                                 -self._max_offset, self._max_offset)
            elif not carrying:  # nothing held, or set on a support (or pushed: no windup)
                offset = offset * (1.0 - PERIOD / self._load_time)
            discrete_state.set_value(self._offset, offset)
        # The offset never takes a target nearer a joint limit than LIMIT_MARGIN (at the
        # limit, the tracker's position clamp would break the acceleration and jerk limits).
        target = np.clip(desired + offset, np.minimum(desired, self._offset_lower),
                         np.maximum(desired, self._offset_upper))
        new = jerk_limited_step(state, target, self._limits, self._gains)
        discrete_state.set_value(self._command, new.ravel())

    def _calc_position(self, context, output: BasicVector) -> None:
        output.SetFromVector(context.get_discrete_state(self._command).get_value()[:self._n])

    def _calc_velocity(self, context, output: BasicVector) -> None:
        n = self._n
        output.SetFromVector(context.get_discrete_state(self._command).get_value()[n:2 * n])

    def _calc_opening(self, context, output: BasicVector) -> None:
        output.SetFromVector(context.get_discrete_state(self._hand).get_value()[:1])

    def _calc_force(self, context, output: BasicVector) -> None:
        output.SetFromVector(context.get_discrete_state(self._hand).get_value()[1:])

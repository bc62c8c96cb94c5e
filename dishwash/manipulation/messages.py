"""What the execution systems pass each other on their abstract ports.

Every message is frozen: a stage's output changes only when the PolicyExecutor's latched state
changes, so Drake's cache computes each plan once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.math import RigidTransform
from pydrake.trajectories import Trajectory

from dishwash.world.fr3 import HAND_MAX_OPENING

GRASP_FORCE = 40.0  # N: the hand's force on what it holds (a request's, a path's default)


@dataclass(frozen=True)
class MeshBody:
    """A reconstructed rigid body for planning: its convex parts (OBJ files in the body's own
    frame B), where it is (X_PB, in its parent), and its parent: "world" or "hand" (the tcp
    frame of a held object)."""

    name: str
    parts: tuple = ()
    X_PB: RigidTransform = field(default_factory=RigidTransform)
    parent: str = "world"
    # a world body only a held object keeps clear of (the running stream: the arm may pass
    # through the water, a dish carried under it fills again)
    held_only: bool = False


@dataclass(frozen=True)
class TimedTrajectory:
    """A joint trajectory q(t) (7 rows) that starts at `start_time` (sim time), with the hand
    held at `opening` (m) under `force` (N) while it runs. `step` names the executor step it
    belongs to; `failure` is set (and `trajectory` is None) when no plan was found."""

    step: int = -1
    start_time: float = 0.0
    trajectory: Trajectory | None = None
    opening: float = 0.08
    force: float = 40.0
    failure: str | None = None
    carrying: bool = False  # the hand holds an object: FrankaPdCommand's load
    # sim-time intervals (start, end) in which the object held rests on a support (the
    # support, not the arm, takes its weight there): `carrying_at`
    supported: tuple = ()

    def carrying_at(self, t: float) -> bool:
        """Does the arm carry the held object's weight at sim time t (it is `carrying`, and
        the object is not resting on a support then)?"""
        return self.carrying and not any(a <= t <= b for a, b in self.supported)

    @property
    def duration(self) -> float:
        if self.trajectory is None:
            return 0.0
        return self.trajectory.end_time() - self.trajectory.start_time()

    def q(self, t: float) -> np.ndarray:
        """Position at sim time t (held at the ends)."""
        traj = self.trajectory
        s = min(max(t - self.start_time + traj.start_time(), traj.start_time()),
                traj.end_time())
        return traj.value(s).ravel()


class StepMemo:
    """A stage's last answer, by the step it answered.

    The PolicyExecutor checks every 10 ms whether its step is done; Drake counts each such
    unrestricted update as a change of its state, so the `request` it outputs (unchanged)
    is recomputed and every stage downstream would plan again each time. The stages keep
    their last answer here, keyed by what identifies the step (each Diagram has its own
    systems, so one run's answers never serve another's)."""

    def __init__(self):
        self._key = object()
        self._value = None

    def get(self, key, compute):
        if key != self._key:
            self._value = compute()
            self._key = key
        return self._value


def step_key(request) -> tuple:
    """What identifies an executor step's request."""
    return (request.step, request.kind, request.start_time, request.label)


@dataclass(frozen=True)
class PlanRequest:
    """One step for the planners. `kind`: "reach" (tcp to the grasp: targets are the
    object's key poses, the first where it is now, the rest the maintained contact's, which
    the chosen grasp must also reach), "follow" (the object along its key poses in the
    hand), "move" (the tcp `retreat` back along its approach, then to `q_goal` if given) or
    "hold" (stay; the hand changes)."""

    step: int = -1
    kind: str = "hold"
    start_time: float = 0.0
    q_start: np.ndarray = field(default_factory=lambda: np.zeros(7))
    bodies: tuple = ()  # MeshBody
    touching: tuple = ()  # bodies the hand may touch
    poses: tuple = ()  # KeyPose, object poses (reach, follow)
    symmetry: str = "none"
    grasps: tuple = ()  # Grasp candidates in the object frame
    q_goal: np.ndarray | None = None
    min_duration: float = 0.0
    opening: float = HAND_MAX_OPENING
    force: float = GRASP_FORCE
    retreat: float = 0.0  # m back along the tcp's approach axis first ("move")
    tilt: bool = True  # may the proposer tilt the object in the air (not a lever on its hinge)
    stream_xy: tuple | None = None  # where the water falls, under the perceived outlet
    # the running stream (a `held_only` MeshBody) where the held object is rinsed: once out
    # of it, the object keeps clear of it (a dish carried under it again fills again)
    stream: MeshBody | None = None
    carry: tuple = ()  # for a follow: the carry the reach checked (`IkPlan.carry`)
    label: str = ""


@dataclass(frozen=True, eq=False)
class JointPath:
    """What the planner hands the retimer: a collision-free path through `waypoints` (N x 7
    joint positions, rad) for executor step `step`, to start at sim time `start_time` and take
    at least `min_duration` (s), with the hand at `opening` (m) under `force` (N). `failure` is
    set (and the waypoints are meaningless) when no path was found."""

    step: int = -1
    start_time: float = 0.0
    waypoints: np.ndarray = field(default_factory=lambda: np.zeros((1, 7)))
    min_duration: float = 0.0
    opening: float = HAND_MAX_OPENING
    force: float = GRASP_FORCE
    failure: str | None = None
    carrying: bool = False  # the hand holds an object (its load is taken out)
    # for a carrying path, which waypoints hold the object in the air, off every support
    # (None: all of them); the retimer turns the rest into `TimedTrajectory.supported`
    air: np.ndarray | None = None
    # s at each waypoint (non-decreasing): no stretch of the path is followed faster than
    # its pace (`retime`): a maintained contact's is the demonstration's time, a retreat's
    # its back-out at RETREAT_SPEED
    pace: np.ndarray | None = None

    def __post_init__(self):
        waypoints = np.array(self.waypoints, dtype=float, ndmin=2)
        if waypoints.ndim != 2 or waypoints.shape[1] != 7 or len(waypoints) == 0:
            raise ValueError(f"JointPath.waypoints must be N x 7 (N >= 1), got shape "
                             f"{np.shape(self.waypoints)}")
        if not np.all(np.isfinite(waypoints)):
            raise ValueError("JointPath.waypoints must be finite")
        if not (np.isfinite(self.min_duration) and self.min_duration >= 0):
            raise ValueError(f"JointPath.min_duration must be >= 0, got {self.min_duration}")
        waypoints.flags.writeable = False
        object.__setattr__(self, "waypoints", waypoints)
        if self.pace is not None:
            pace = np.array(self.pace, dtype=float)
            if pace.shape != (len(waypoints),) or not np.all(np.isfinite(pace)):
                raise ValueError(f"JointPath.pace must have one finite time per waypoint "
                                 f"({len(waypoints)}), got shape {np.shape(self.pace)}")
            if np.any(np.diff(pace) < 0):
                raise ValueError("JointPath.pace must not decrease")
            pace.flags.writeable = False
            object.__setattr__(self, "pace", pace)
        if self.air is not None:
            air = np.array(self.air)
            if air.shape != (len(waypoints),) or air.dtype != bool:
                raise ValueError(f"JointPath.air must be one bool per waypoint "
                                 f"({len(waypoints)}), got {air.dtype} of shape "
                                 f"{np.shape(self.air)}")
            air.flags.writeable = False
            object.__setattr__(self, "air", air)

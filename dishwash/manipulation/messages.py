"""What the execution systems pass each other on their abstract ports.

Every message is frozen: a stage's output changes only when the PolicyExecutor's latched state
changes, so Drake's cache computes each plan once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.math import RigidTransform
from pydrake.trajectories import Trajectory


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

"""The PolicyExecutor's state (`Progress`) and the failure it ends with (`Failure`): both
are values, changed only by the executor's discrete events and read by the run and its
tests through the executor's `status` port."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

from dishwash.manipulation.grasps import Grasp
from dishwash.manipulation.messages import PlanRequest

logger = logging.getLogger(__name__)

FAILURES = ("pose_estimation", "motion_planning", "grasp", "other")


@dataclass(frozen=True)
class Failure:
    kind: str  # one of FAILURES
    step: str  # e.g. "make_contact bowl"
    message: str

    def to_json(self) -> dict:
        return {"kind": self.kind, "step": self.step, "message": self.message}


@dataclass(frozen=True)
class Progress:
    """The executor's state."""

    primitive: int = 0
    phase: str = "start"  # start, reach, close, follow, open, retreat, recover, done, failed
    step: int = 0
    request: PlanRequest = field(default_factory=PlanRequest)
    poses: dict = field(default_factory=dict)  # latched object poses
    first: dict = field(default_factory=dict)  # each object's pose when first perceived
    previous: dict = field(default_factory=dict)  # last PoseEstimates
    environment: tuple = ()  # MeshBody of the reconstructed environment
    # objects taken half a turn about their long axis from how they are seen (`SHORT`)
    flipped: tuple = ()
    # held objects carried still where they stand until lifted (`object_trajectory`'s
    # `still`), after their reach found no carry as the demonstration moved them
    still: tuple = ()
    # the last push: (object, its make contact's index, its latched pose, the hinge axis in
    # that pose's frame, the turn it was to make), checked at the next look (`_check_push`)
    pushed: tuple = ()
    # {reference: X_delta} of what each set-down is on, found here (`vision.support`), and
    # {reference: why} of those not found
    supports: dict = field(default_factory=dict)
    unsupported: dict = field(default_factory=dict)
    survey: tuple = ()  # the first frames' SceneObservations, before it is built
    grasp: Grasp | None = None
    carry: tuple = ()  # the carry the reach checked with the grasp (`IkPlan.carry`)
    held: float = 0.0  # m: the hand's opening when it closed on the object (0: not closed)
    failure: Failure | None = None  # the first
    failures: tuple = ()  # all of them
    given_up: tuple = ()  # objects whose make contact failed: their later ones are skipped
    log: tuple = ()  # (time, text)

    def logged(self, t: float, text: str) -> Progress:
        logger.info("%.2f s: %s", t, text)
        return replace(self, log=(*self.log, (round(t, 3), text)))

"""The IkSolver system (paper step k): for the executor's step, joint configurations for the
hand's tcp, on the reconstructed meshes (`carried.PlanningModels`). A reach is
`reach.plan_reach`'s, a follow `follow.plan_follow`'s, a move backs the hand out along its
approach; either reports a motion planning failure when no proposal works.
"""

from __future__ import annotations

import logging

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from dishwash.manipulation.carried import IkPlan, PlanningModels, last_grasp, without_held
from dishwash.manipulation.follow import plan_follow, solve_path
from dishwash.manipulation.messages import StepMemo, step_key
from dishwash.manipulation.reach import plan_reach

logger = logging.getLogger(__name__)


def plan_ik(request, proposals: list, models: PlanningModels, rng: np.random.Generator) -> IkPlan:
    """The IkSolver's algorithm for one PlanRequest."""
    step = request.step
    if request.kind == "hold":
        return IkPlan(step, np.asarray([request.q_start]))
    if request.kind == "move":
        model = models.get(without_held(request.bodies), request.touching,
                           request.opening, last_grasp(request))
        if request.retreat <= 0:
            return IkPlan(step, np.asarray([request.q_start]))
        X = model.X_WG(request.q_start)
        goals = [RigidTransform(X.rotation(), X.translation()
                                - request.retreat * X.rotation().col(2))]
        r = solve_path(models, model, goals, request.q_start, rng, min_distance=0.0)
        if not r.success:
            return IkPlan(step, failure=f"motion planning: IK for the retreat ({r.reason})")
        return IkPlan(step, np.asarray(r.q))
    if request.kind == "reach":
        return plan_reach(request, proposals, models, rng)
    if request.kind == "follow":
        return plan_follow(request, proposals, models, rng)
    return IkPlan(step, failure=f"other: unknown request kind {request.kind!r}")


class IkSolver(LeafSystem):
    """IK for the executor's current step (see the module docstring).

    .. pydrake_system::

        name: IkSolver
        input_ports:
        - request
        - proposals
        output_ports:
        - plan

    `plan` is an `IkPlan`; the collision model is built from the request's reconstructed
    meshes (never the true kitchen).
    """

    def __init__(self, X_WBase: RigidTransform, seed: int = 0):
        super().__init__()
        self._models, self._seed = PlanningModels(X_WBase), seed
        self._memo = StepMemo()
        self._request = self.DeclareAbstractInputPort("request", AbstractValue.Make(object()))
        self._proposals = self.DeclareAbstractInputPort("proposals",
                                                        AbstractValue.Make((-1, [])))
        # Depends on the inputs only (not on time): computed once per executor step.
        self.DeclareAbstractOutputPort(
            "plan", lambda: AbstractValue.Make(IkPlan()), self._calc,
            prerequisites_of_calc={self._request.ticket(), self._proposals.ticket()})

    @property
    def models(self) -> PlanningModels:
        return self._models

    def _calc(self, context, output) -> None:
        request = self._request.Eval(context)
        output.set_value(self._memo.get(step_key(request), lambda: self._plan(context, request)))

    def _plan(self, context, request) -> IkPlan:
        _, proposals = self._proposals.Eval(context)
        rng = np.random.default_rng([self._seed, max(request.step, 0)])
        try:
            return plan_ik(request, proposals, self._models, rng)
        except Exception as e:  # reported as the step's failure
            logger.exception("IK failed")
            return IkPlan(request.step, failure=f"other: IK: {e}")

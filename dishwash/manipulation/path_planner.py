"""The RrtConnectPlanner system (paper step k): links the step's start configuration to the
IkSolver's configurations by RRT-Connect where they are not already joined (`transit`,
which keeps further from the kitchen where it can), checks every segment at fine
resolution, with the held object attached to the hand, and paces the path for the retimer.
It reports a motion planning failure when there is no path.
"""

from __future__ import annotations

import logging

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from dishwash.manipulation.carried import (
    IkPlan,
    PlanningModels,
    carried_free,
    kept_out,
    last_grasp,
    stream_model,
    without_held,
)
from dishwash.manipulation.messages import JointPath, StepMemo, step_key
from dishwash.manipulation.planning_model import densify
from dishwash.manipulation.rrt import rrt_connect

logger = logging.getLogger(__name__)

# m a retreat may start inside the reconstructed kitchen, and back out along its approach
# (`_backs_out`): the fingers let go where the dish stands, on the support's reconstruction
BACK_OUT_DEPTH = 0.005
# m/s the hand backs out along its approach after letting go (the demonstrator's hand took
# 1.6-1.9 s to leave the dishes). Time-optimal (8 cm in 1.3 s), with a finger still on the
# cup's handle, the measured hand left the planned line by 18 mm sideways within 0.6 s and
# dragged the cup it had let go over (cup seed 5, stop 22); at this speed the same drag
# began and the cup fell back upright.
RETREAT_SPEED = 0.04
# m more that a move with nothing in the hand (to a step's first configuration, and home)
# keeps the robot from the kitchen where it can (`transit`). The FR3's joint PD lags its
# command on such a move, where it goes as fast as its limits let it: bowl seed 2 (stop 42),
# on its way home from the lever, 0.019 rad behind on joint 1, put a finger on the faucet
# the command passed 7.6 mm from. TRANSIT_ITERATIONS: RRT-Connect's iterations at it,
# before the move is planned at the planner's own margin.
TRANSIT_MARGIN = 0.02
TRANSIT_ITERATIONS = 1000


def plan_path(request, plan: IkPlan, models: PlanningModels, rng: np.random.Generator) -> JointPath:
    """The RrtConnectPlanner's algorithm: a joint path for the step."""
    message = dict(step=request.step, start_time=request.start_time, opening=request.opening,
                   force=request.force, min_duration=request.min_duration,
                   carrying=request.kind == "follow" and any(b.parent == "hand"
                                                             for b in request.bodies))
    if plan.step != request.step:
        return JointPath(**message, failure="other: the IK plan is for another step")
    if plan.failure is not None:
        return JointPath(**message, failure=plan.failure)
    q = np.asarray(plan.q)
    if request.kind == "hold":
        return JointPath(**message, waypoints=q[:1])
    opening = request.opening
    if request.kind == "follow":
        opening = plan.grasp.width
    elif request.kind == "reach":  # the hand opens only as far as the grasp needs
        opening = message["opening"] = plan.grasp.opening
    model = models.get(without_held(request.bodies) if request.kind == "follow"
                       else request.bodies, request.touching, opening,
                       plan.grasp if request.kind in ("reach", "follow") else last_grasp(request))
    # Until the hand is above its grasp, the object it will grasp is an obstacle like any
    # other: only the moves of a reach after its first (pre-grasp) pose may touch it.
    strict = models.get(request.bodies, (), opening) if request.kind == "reach" else model
    path = [np.asarray(request.q_start)]
    first = q[0]
    checked = 0  # the path is checked at fine resolution from here
    if not strict.edge_free(request.q_start, first):
        if request.kind == "move" and _backs_out(strict, request.q_start, first):
            # bowl seed 10: let go on the rack, the opened finger was 0.6 mm inside the
            # rack's reconstruction, and no path left from there; it backs out as it came in
            path.append(first)
            checked = 1
        else:
            link = transit(strict, request.q_start, first, rng)
            if link is None:
                return JointPath(**message,
                                 failure=f"motion planning: no path to {request.label}")
            path += list(link[1:])
    else:
        path.append(first)
    last = len(path)  # up to the pre-grasp, checked against everything
    path += list(q[1:])
    if request.kind == "reach":
        last += plan.grasp.clear_poses - 1
    else:
        last = len(path)
    if not strict.path_free(np.asarray(path[checked:last])) or not model.path_free(
            np.asarray(path[max(0, last - 1):])):
        return JointPath(**message, failure=f"motion planning: the path to {request.label} "
                         "collides when checked at fine resolution")
    if request.kind == "follow" and not carried_free(request, plan, models):
        return JointPath(**message, failure=f"motion planning: the held object collides "
                         f"while it is carried ({request.label})")
    if request.kind == "follow" and not kept_out(
            stream_model(request, request.bodies, plan.grasp.width, models), plan.q,
            plan.air, plan.wet):
        return JointPath(**message, failure=f"motion planning: rinsed, the held object passes "
                         f"under the stream again ({request.label})")
    if request.kind == "move" and request.q_goal is not None:
        # away from where the fingertips rested, with every padding as usual
        home = transit(models.get(request.bodies, request.touching, opening), path[-1],
                       request.q_goal, rng)
        if home is None:
            return JointPath(**message, failure="motion planning: no path home")
        path += list(home[1:])
    lead = len(path) - (len(q) - 1)  # a follow's waypoints up to its first configuration
    if request.kind == "follow" and plan.times:
        # the demonstration's pace: from the start to the first configuration, none
        message["pace"] = np.concatenate([[plan.times[0]] * lead, plan.times[1:]])
    elif request.kind == "move" and request.retreat > 0:
        # the back-out slowly (to its end, `last` - 1), the way home as fast as it goes
        out = request.retreat / RETREAT_SPEED
        message["pace"] = out * np.minimum(1.0, np.arange(len(path)) / (last - 1))
    if message["carrying"] and len(plan.air) == len(q):
        # off its support or on it: where the load offset learns the held object's weight
        message["air"] = np.array([plan.air[0]] * lead + list(plan.air[1:]), dtype=bool)
    return JointPath(**message, waypoints=np.asarray(path))


def transit(model, q_a, q_b, rng: np.random.Generator) -> np.ndarray | None:
    """An RRT-Connect path from q_a to q_b that keeps TRANSIT_MARGIN more from the kitchen
    where one is found in TRANSIT_ITERATIONS, else one at the planner's own margin; None if
    neither is found."""
    path = rrt_connect(model, q_a, q_b, rng=rng, environment_margin=TRANSIT_MARGIN,
                       max_iterations=TRANSIT_ITERATIONS)
    return path if path is not None else rrt_connect(model, q_a, q_b, rng=rng)


def _backs_out(model, q_a, q_b, step: float = 0.01) -> bool:
    """The straight joint segment from q_a, in collision in `model` by at most BACK_OUT_DEPTH
    (the hand where it let go, a fingertip just inside the support's reconstruction), to
    q_b leaves the collision and stays out of it: its samples `step` rad apart are in
    collision only in a run at its start."""
    if model.config_free(q_a) or model.clearance(q_a) < -BACK_OUT_DEPTH:
        return False
    free = [model.config_free(q) for q in densify(np.array([q_a, q_b]), step)]
    out = next((k for k, f in enumerate(free) if f), None)
    return out is not None and all(free[out:])


class RrtConnectPlanner(LeafSystem):
    """Joint paths for the executor's step: RRT-Connect over SceneGraphCollisionChecker on
    the reconstructed meshes, with the held object attached to the hand.

    .. pydrake_system::

        name: RrtConnectPlanner
        input_ports:
        - request
        - plan
        output_ports:
        - path

    `path` is a `JointPath` for the ToppraRetimer (with `failure` set when no path exists).
    """

    def __init__(self, models: PlanningModels, seed: int = 0):
        super().__init__()
        self._models, self._seed = models, seed
        self._memo = StepMemo()
        self._request = self.DeclareAbstractInputPort("request", AbstractValue.Make(object()))
        self._plan = self.DeclareAbstractInputPort("plan", AbstractValue.Make(IkPlan()))
        self.DeclareAbstractOutputPort(
            "path", lambda: AbstractValue.Make(JointPath()), self._calc,
            prerequisites_of_calc={self._request.ticket(), self._plan.ticket()})

    def _calc(self, context, output) -> None:
        request = self._request.Eval(context)
        output.set_value(self._memo.get(step_key(request), lambda: self._path(context, request)))

    def _path(self, context, request) -> JointPath:
        rng = np.random.default_rng([self._seed, max(request.step, 0), 1])
        try:
            return plan_path(request, self._plan.Eval(context), self._models, rng)
        except Exception as e:
            logger.exception("planning failed")
            return JointPath(step=request.step, start_time=request.start_time,
                             failure=f"other: planning: {e}")

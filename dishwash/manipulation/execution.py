"""The PolicyExecutor (paper step i): the state machine over the policy's primitives.

For each object the policy makes contact, maintains it and breaks it. The executor turns
that into steps, each one motion of the arm (planned by the systems downstream of it) or a
hand action:

    make contact:     perceive, latch the poses -> reach (approach, then in)  -> close
    maintain contact: follow the object trajectory with the object in the hand
    break contact:    open -> retreat (back along the approach, then home)

The object trajectory of a maintained contact is `trajectory.object_trajectory`'s: the
demonstration's, carried into this scene by the reference objects it touched there. A push
that turned the lever short is made again with the lever taken half a turn about its long
axis (`SHORT`).
The state (current primitive and step, latched poses, the reconstructed scene, the chosen
grasp, a failure) is abstract and changes only in discrete events, so everything between
this system and the FrankaPdCommand is computed once per step.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from dishwash.manipulation.environment import TSDF_VOXEL, planning_environment
from dishwash.manipulation.grasps import grasps_at, push_contacts
from dishwash.manipulation.messages import GRASP_FORCE, MeshBody, PlanRequest, TimedTrajectory
from dishwash.manipulation.perception import IN_ENVIRONMENT
from dishwash.manipulation.progress import Failure, Progress
from dishwash.manipulation.proposals import KeyPose
from dishwash.manipulation.trajectory import (
    carried,
    half_turn,
    hinge_axis,
    hinge_turn,
    holds_object,
    lift_time,
    matrix,
    object_trajectory,
    push_direction,
    set_down_boxes,
    set_down_event,
    stand_as_demonstrated,
    support_reference,
    support_top,
)
from dishwash.vision.fusion import tsdf_fuse
from dishwash.vision.models import environment_model
from dishwash.vision.support import MIN_FITNESS as SUPPORT_FIT
from dishwash.vision.support import MIN_SCORE as SUPPORT_SCORE
from dishwash.vision.support import find_support, support_template
from dishwash.world.fr3 import HAND_MAX_OPENING

logger = logging.getLogger(__name__)

SURVEY_FRAMES = 5  # camera frames fused into the environment model
CLOSE_TIME = 1.2  # s for the fingers to close (or open) and settle
RETREAT = 0.08  # m back along the approach after letting go
SETTLE = 0.3  # s after a motion's end before the next step
SETTLE_TOLERANCE = 0.01  # rad: the arm is where its motion ended
SETTLE_TIMEOUT = 3.0  # s after a motion's end
GRASPS_PER_LOCATION = 12
PUSHES_PER_LOCATION = 52  # push contacts tried per location (`grasps._varied` orders them)
# A push that turned its object less than this fraction of the turn it was to make (seen at
# the next look) pushed it as the wrong one of two poses ICP cannot tell apart: a box-shaped
# handle fits its model as well turned half a turn about its long axis, and the two turn
# the hinge opposite ways. The home kitchen's lever points forward and is lifted; posed as
# the lab's lever tipped forward (the perceived turns are kept about the lab's hinge axis,
# `perception.on_hinge`), the lab's turn on pressed it down into its stop (0.03 to -0.08
# rad, stop 46), a turn the way the push went: seen at the next look, 0.029 rad of the 0.707
# it was to make (4 %). The object is then taken half a turn about that axis from how it is
# seen, and pushed again (once). Lab pushes that turned the water on were seen to turn the
# lever 59 % (fork seed 7) and 85 % (cup seed 1) of their turn; pushed again half-turned,
# the home lever 83 % (stop 47).
SHORT = 0.25
MIN_OPENING = 0.003  # m: a hand closed further than this holds nothing
# m the hand opens wider than what it holds to let go (each finger 6 mm clear of it), not
# as wide as it came in: cup seeds 3, 4, 5 and 9 (stop 21) let go of a pinch of the wall by
# the handle at 80 mm, the outer finger pressed on the handle's bar as it opened, and
# backing out the hand lifted the cup by the handle and left it on its side.
RELEASE_SPARE = 0.012


#: m: the running water's column as the planner keeps a held dish out of it once the dish is
#: rinsed (the lab's stream is 9 mm across in radius, and the outlet is posed to about a
#: centimetre); it falls this far below the outlet, past any sink's bottom.
STREAM_RADIUS, STREAM_LENGTH = 0.02, 0.6


class PolicyExecutor(LeafSystem):
    """The state machine over a policy's primitives.

    .. pydrake_system::

        name: PolicyExecutor
        input_ports:
        - scene
        - plan
        - trajectory
        - fr3.position_measured
        - hand.state_measured
        output_ports:
        - request
        - status

    `scene` is the ScenePerception's `SceneObservation` (read only at the start of each
    primitive); `plan` the IkSolver's chosen grasp (read when a reach ends); `trajectory`
    the retimed `TimedTrajectory` of the current step. `request` is the `PlanRequest` of the
    current step; `status` the `Progress` (phase, failure, log).
    """

    def __init__(self, policy: dict, root: Path, *, q_home, period: float = 0.01,
                 work_dir: Path | None = None):
        super().__init__()
        self._policy, self._root = policy, Path(root)
        self._q_home = np.asarray(q_home, float)
        self._work = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix="dishwash-"))
        self._meshes = {o: trimesh.load(self._root / v["model"]["visual"], force="mesh")
                        for o, v in policy["objects"].items()}
        self._half = {o: half_turn(m) for o, m in self._meshes.items()
                      if not holds_object(o) and len(m.vertices) >= 3}
        self._parts = {o: tuple(str(self._root / p) for p in v["model"]["parts"])
                       for o, v in policy["objects"].items()}
        self._demo_refs = {"water": matrix(policy["objects"]["outlet"]["X_WO_model"]),
                           "outlet": matrix(policy["objects"]["outlet"]["X_WO_model"]),
                           "environment": RigidTransform()} \
            if "outlet" in policy["objects"] else {"environment": RigidTransform()}
        # what each set-down is on: the demonstration's environment round the object there
        cloud = policy.get("environment", {}).get("cloud")
        self._primitives = carried(policy["primitives"], supports=bool(cloud))
        self._supports = {}
        downs = {k: d for k, q in enumerate(self._primitives)
                 if (d := set_down_event(q)) is not None}
        env = np.asarray(o3d.io.read_point_cloud(str(self._root / cloud)).points) \
            if cloud and downs else None
        for k, down in downs.items():
            prim = self._primitives[k]
            if env is None:
                logger.warning("the policy has no environment cloud (learned before it had "
                               "one): the %s is set down where the demonstration set it down, "
                               "in the world", prim["object"])
            else:
                c = matrix(prim["parameters"]["events"][down]["X_WO"]).translation()
                self._supports[support_reference(k)] = (prim["object"], c,
                                                        support_template(env, c))
                self._demo_refs[support_reference(k)] = RigidTransform(c)
        self._scene = self.DeclareAbstractInputPort("scene", AbstractValue.Make(object()))
        self._plan = self.DeclareAbstractInputPort("plan", AbstractValue.Make(object()))
        self._traj = self.DeclareAbstractInputPort(
            "trajectory", AbstractValue.Make(TimedTrajectory()))
        self._q = self.DeclareVectorInputPort("fr3.position_measured", 7)
        self._hand = self.DeclareVectorInputPort("hand.state_measured", 2)
        self._state = self.DeclareAbstractState(AbstractValue.Make(Progress()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        ticket = {self.abstract_state_ticket(self._state)}
        self.DeclareAbstractOutputPort("request", lambda: AbstractValue.Make(PlanRequest()),
                                       self._calc_request, prerequisites_of_calc=ticket)
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(Progress()),
                                       self._calc_status, prerequisites_of_calc=ticket)

    # --- outputs ---------------------------------------------------------------------------

    def _progress(self, context) -> Progress:
        return context.get_abstract_state(self._state).get_value()

    def _calc_request(self, context, output) -> None:
        output.set_value(self._progress(context).request)

    def _calc_status(self, context, output) -> None:
        output.set_value(self._progress(context))

    # --- the state machine -----------------------------------------------------------------

    @property
    def primitives(self) -> list[dict]:
        """The policy's primitives with this scene's references (`carried`)."""
        return self._primitives

    def _primitive(self, k: int) -> dict:
        """Primitive k (the last one past the end)."""
        return self.primitives[min(k, len(self.primitives) - 1)]

    def _label(self, k: int) -> str:
        p = self._primitive(k)
        return f"{p['type']} {p['object']}"

    def _fail(self, context, p: Progress, t: float, kind: str, message: str) -> Progress:
        """Records the failure; then, if another object's primitives follow and the arm can
        get home, goes on with them (the rest of the task is still scored), else stops.
        Where a make contact failed, the object is as it was, never touched, and its own
        later primitives are skipped: they were shown from where this one would have left it
        (a lever that was never turned on, pushed to turn it off, drives the hand into the
        faucet: cup seed 3, stop 38). Once touched, it may have moved as shown: a lever
        turned on by the reach whose push then failed is turned off again (bowl seed 5,
        stop 39)."""
        failure = Failure(kind, self._label(p.primitive), message)
        primitive = self._primitive(p.primitive)
        untouched = (primitive["object"],) if primitive["type"] == "make_contact" else ()
        p = replace(p.logged(t, f"failed ({kind}): {message}"),
                    failure=p.failure or failure, failures=(*p.failures, failure),
                    given_up=tuple(dict.fromkeys((*p.given_up, *untouched))))
        following = [j for j in range(p.primitive + 1, len(self.primitives))
                     if self.primitives[j]["type"] == "make_contact"
                     and self.primitives[j]["object"] not in p.given_up]
        recovering = p.request.label.startswith("recover")
        q_now = np.asarray(self._q.Eval(context), float)
        if following and not recovering:
            p = replace(p, primitive=following[0] - 1)
            if p.phase in ("close", "follow") and p.grasp is not None and not p.grasp.push:
                if float(self._hand.Eval(context)[0]) < MIN_OPENING:
                    # Closed on nothing: the fingers may be beside the dish, and opening
                    # them would throw it. Back out closed.
                    return self._recover(p, t, q_now, opening=0.0)
                # The hand is closed on the dish: it lets go where it is first (backing out
                # with the fingers opening would carry the dish off with it).
                request = self._request(p, t, q_now, kind="hold", opening=self._release(p),
                                        force=GRASP_FORCE, min_duration=CLOSE_TIME,
                                        label="recover: let go")
                return replace(p, phase="recover", step=p.step + 1, request=request)
            return self._recover(p, t, q_now)
        return replace(p, phase="failed", request=replace(
            p.request, kind="hold", step=p.step + 1, start_time=t, label="failed",
            q_start=q_now))

    def _recover(self, p: Progress, t: float, q_now: np.ndarray,
                 opening: float | None = None) -> Progress:
        """Back along the approach, then home (the hand at `opening`, or as it opened to
        grasp); the next object's primitives follow."""
        request = self._request(p, t, q_now, kind="move", retreat=RETREAT,
                                q_goal=self._q_home, bodies=p.environment,
                                opening=self._release(p) if opening is None else opening,
                                label="recover",
                                grasps=(p.grasp,) if p.grasp is not None else ())
        return replace(p, phase="retreat", step=p.step + 1, request=request, grasp=None,
                       held=0.0)

    def _update(self, context, state) -> None:
        p = self._progress(context)
        t = context.get_time()
        new = p
        try:
            new = self._advance(context, p, t)
        except Exception as e:  # a bug must end the run with a report, not a traceback
            logger.exception("executor step failed")
            new = self._fail(context, p, t, "other", f"{type(e).__name__}: {e}")
        if new.step != p.step:  # the run's timeline: when each step starts
            new = new.logged(t, f"step {new.step}: {new.request.kind} {new.request.label}")
        if new is not p:
            state.get_mutable_abstract_state(self._state).set_value(new)

    def _step_done(self, context, p: Progress, t: float) -> bool | str:
        traj: TimedTrajectory = self._traj.Eval(context)
        if traj.step != p.request.step:
            return False
        if traj.failure is not None:
            return traj.failure
        end = traj.start_time + traj.duration
        if t < end + SETTLE:
            return False
        # The PD-controlled arm lags its command: the next step starts from where it is
        # once it has caught up (or after SETTLE_TIMEOUT, from where it got to).
        lag = np.max(np.abs(np.asarray(self._q.Eval(context)) - traj.q(end)))
        return lag <= SETTLE_TOLERANCE or t >= end + SETTLE_TIMEOUT

    def _request(self, p: Progress, t: float, q_start, **kw) -> PlanRequest:
        return PlanRequest(step=p.step + 1, start_time=t, q_start=np.asarray(q_start, float),
                           **kw)

    def _end_q(self, context) -> np.ndarray:
        traj: TimedTrajectory = self._traj.Eval(context)
        if traj.trajectory is None:
            return np.asarray(self._q.Eval(context), float)
        return traj.q(traj.start_time + traj.duration)

    def _advance(self, context, p: Progress, t: float) -> Progress:
        if p.phase in ("done", "failed"):
            return p
        if p.phase != "start":
            done = self._step_done(context, p, t)
            if isinstance(done, str):
                kind = "motion_planning" if "motion planning" in done or "IK" in done \
                    or "no path" in done else "other"
                if "grasp" in done:
                    kind = "grasp"
                if kind == "motion_planning" and (again := self._reach_still(
                        context, p, t, done)) is not None:
                    return again
                return self._fail(context, p, t, kind, done)
            if not done:
                return p
        q_end = self._end_q(context) if p.phase != "start" else \
            np.asarray(self._q.Eval(context), float)
        return self._next(context, p, t, q_end)

    def _bodies(self, p: Progress, poses: dict, held: str | None = None,
                X_GO: RigidTransform | None = None) -> tuple:
        out = list(p.environment)
        for name, X in poses.items():
            if name == held or name in IN_ENVIRONMENT:
                continue
            out.append(MeshBody(name, self._parts[name], X, "world"))
        if held is not None and holds_object(held):
            out.append(MeshBody(held, self._parts[held], X_GO, "hand"))
        return tuple(out)

    def _perceive(self, context, p: Progress, t: float) -> Progress | None:
        """Looks at the scene and latches the poses; None (and a failure) if an object the
        rest of the policy needs is missing."""
        scene = self._scene.Eval(context)
        needed = {q["object"] for q in self.primitives[p.primitive:]}
        # A fixture seen once stays where it was (the outlet is small and often hidden).
        missing = {o: why for o, why in scene.missing.items()
                   if o in needed | {"outlet"} and not (o in IN_ENVIRONMENT and o in p.poses)}
        if missing:
            return self._fail(context, p, t, "pose_estimation", "; ".join(missing.values()))
        poses = {**{o: X for o, X in p.poses.items() if o in IN_ENVIRONMENT},
                 **{o: e.X_WO.multiply(self._half[o]) if o in p.flipped else e.X_WO
                    for o, e in scene.poses.items()}}
        p = replace(p, poses=poses, previous=dict(scene.poses), first={**poses, **p.first})
        p = self._check_push(p, t)
        if not p.environment:
            # The frames of the survey, fused in a signed distance volume: each voxel
            # averages every camera's every frame, and a camera that sees through a voxel
            # clears it.
            views = [v for seen in (*p.survey, scene) for v in seen.views]
            fused = tsdf_fuse(views, scene.workspace, TSDF_VOXEL)
            # what the dishes are set down on, found as the cameras see it (flattened onto
            # the counter's plane, the rack's tray and wires are not there)
            p = self._find_supports(p, t, environment_model(fused, []).cloud.points)
            env = planning_environment(fused, views, [seen.depths for seen in (*p.survey, scene)],
                                       poses, self._meshes, self._work,
                                       set_down_boxes(self.primitives, p.supports))
            p = replace(p, survey=(), environment=(env.body,))
            p = p.logged(t, f"environment model from {env.points} points: "
                         f"{env.parts} convex parts, {env.unseen} unseen")
        return p.logged(t, "perceived " + ", ".join(
            f"{o} at {np.round(X.translation(), 3).tolist()}" for o, X in poses.items()))

    def _check_push(self, p: Progress, t: float) -> Progress:
        """After a push, the pushed object as seen now: turned less than SHORT of the turn
        it was to make, it is taken half a turn about its long axis from how it is seen
        (`half_turn`) and its primitives are made again from its make contact."""
        if not p.pushed:
            return p
        obj, k, X_start, axis, turn = p.pushed
        p = replace(p, pushed=())
        if obj not in p.poses:
            return p
        turned = hinge_turn(X_start, p.poses[obj], axis)
        p = p.logged(t, f"the push turned the {obj} {turned:+.3f} rad of the {turn:+.3f} it "
                     "was to turn")
        if turned * np.sign(turn) >= SHORT * abs(turn) or obj in p.flipped \
                or obj not in self._half:
            return p
        F = self._half[obj]
        p = replace(p, flipped=(*p.flipped, obj), primitive=k,
                    poses={**p.poses, obj: p.poses[obj].multiply(F)},
                    first={**p.first, obj: p.first[obj].multiply(F)})
        return p.logged(t, f"the {obj} is taken half a turn about its long axis from how it "
                        "is seen (the push turned it short), and pushed again")

    def _find_supports(self, p: Progress, t: float, points: np.ndarray) -> Progress:
        """What each set-down of the policy is on, found in this scene's environment points
        (`find_support`). One not there fails the reach of its object (`_reach`)."""
        found, missing = {}, {}
        for ref, (obj, c, template) in self._supports.items():
            s = find_support(template, points, c)
            if not s.ok:
                missing[ref] = (f"what the demonstration set the {obj} down on (round "
                                f"{np.round(c, 3).tolist()} there) is not in this scene's "
                                f"environment model: best match {s.score:.2f} (at least "
                                f"{SUPPORT_SCORE}), {s.fitness:.0%} of it fits (at least "
                                f"{SUPPORT_FIT:.0%})")
                p = p.logged(t, missing[ref])
                continue
            found[ref] = s.X_delta
            yaw = np.degrees(s.X_delta.rotation().ToRollPitchYaw().yaw_angle())
            p = p.logged(t, f"the {obj} is set down on what is at "
                         f"{np.round(s.X_delta.multiply(c), 3).tolist()} here (turned "
                         f"{yaw:.0f} deg; match {s.score:.2f}, {s.fitness:.0%} fits)")
        return replace(p, supports=found, unsupported=missing)

    def _next(self, context, p: Progress, t: float, q_end: np.ndarray) -> Progress:
        prims = self.primitives
        phase, k = p.phase, p.primitive
        if phase == "start" and len(p.survey) < SURVEY_FRAMES - 1:
            # Still, the robot looks at the kitchen a few times (the noise of each frame
            # is its own) before it builds the environment model.
            return replace(p, survey=(*p.survey, self._scene.Eval(context)))
        if phase == "retreat" or phase == "start":
            if phase == "retreat":
                k += 1
                p = replace(p, primitive=k)
            if k >= len(prims):
                # stay where the last motion ended (the last request's q_start is where
                # that motion began: holding it sent the arm back there)
                return replace(p.logged(t, "policy done"), phase="done",
                               request=replace(p.request, kind="hold", step=p.step + 1,
                                               start_time=t, label="done",
                                               q_start=np.asarray(q_end, float)))
            if prims[k]["type"] != "make_contact":
                return self._fail(context, p, t, "other", f"primitive {k} is a {prims[k]['type']}, "
                                  "expected make_contact")
            p = self._perceive(context, p, t)
            if p.phase == "failed":
                return p
            return self._reach(context, p, t, q_end)
        if phase == "reach" and p.request.grasps and p.request.grasps[0].push:
            plan = self._plan.Eval(context)  # a push: the hand is closed already
            return self._follow(context, replace(p, grasp=getattr(plan, "grasp", None),
                                                 carry=getattr(plan, "carry", ())), t,
                                q_end, k + 1)
        if phase == "reach":
            request = self._request(p, t, q_end, kind="hold", opening=0.0,
                                    force=GRASP_FORCE, min_duration=CLOSE_TIME,
                                    label=f"close on the {prims[k]['object']}")
            plan = self._plan.Eval(context)
            grasp = getattr(plan, "grasp", None)
            if grasp is not None:
                X_WG = p.request.poses[0].X_WO.multiply(grasp.X_OG)
                p = p.logged(t, f"grasp on the {prims[k]['object']}: {grasp.width * 1000:.0f} "
                             f"mm wide at {np.round(X_WG.translation(), 3).tolist()}, "
                             f"approach {np.round(X_WG.rotation().col(2), 2).tolist()}")
            return replace(p, phase="close", step=p.step + 1, request=request, grasp=grasp,
                           carry=getattr(plan, "carry", ()), held=0.0)
        if phase == "close":
            opening = float(self._hand.Eval(context)[0])
            obj = prims[k]["object"]
            if opening < MIN_OPENING:
                return self._fail(context, p, t, "grasp", "the hand closed on nothing at "
                                  f"the {obj} (opening {opening * 1000:.1f} mm)")
            return self._follow(context, replace(p, held=opening), t, q_end, k + 1)
        if phase == "follow" and p.grasp is not None and p.grasp.push:
            p = replace(p, primitive=k + 1 if k + 1 < len(prims) and
                        prims[k + 1]["type"] == "break_contact" else k, phase="open")
            return self._next(context, p, t, q_end)
        if phase == "follow":
            opening = float(self._hand.Eval(context)[0])
            if p.held > 0.0 and opening < MIN_OPENING:
                # the dish left the hand on the way (fork seeds 2 and 5, stop 30: it turned
                # in the pinch and fell), and the fingers closed on nothing
                return self._fail(context, p, t, "grasp", f"the {prims[k]['object']} left the "
                                  f"hand during the carry (opening {opening * 1000:.1f} mm)")
            request = self._request(p, t, q_end, kind="hold", opening=self._release(p),
                                    force=GRASP_FORCE, min_duration=CLOSE_TIME,
                                    label=f"let go of the {prims[k]['object']}")
            return replace(p, phase="open", primitive=k + 1 if k + 1 < len(prims) and
                           prims[k + 1]["type"] == "break_contact" else k, step=p.step + 1,
                           request=request)
        if phase == "recover":
            return self._recover(p, t, q_end)
        if phase == "open":
            request = self._request(p, t, q_end, kind="move", retreat=RETREAT,
                                    q_goal=self._q_home, bodies=self._bodies(p, {}),
                                    opening=self._release(p), label="retreat",
                                    grasps=(p.grasp,) if p.grasp is not None else ())
            return replace(p, phase="retreat", step=p.step + 1, request=request)
        return self._fail(context, p, t, "other", f"unknown phase {phase}")

    def _release(self, p: Progress) -> float:
        """How far the hand opens to let go: a little wider than what it closed on, at most
        as far as it opened to grasp."""
        if p.grasp is None:
            return HAND_MAX_OPENING
        if p.held > 0.0:
            return min(p.grasp.opening, p.held + RELEASE_SPARE)
        return p.grasp.opening

    def _maintain_for(self, k: int) -> dict | None:
        nxt = self.primitives[k + 1] if k + 1 < len(self.primitives) else None
        return nxt if nxt and nxt["type"] == "maintain_contact" else None

    def _reach(self, context, p: Progress, t: float, q_start) -> Progress:
        prim = self.primitives[p.primitive]
        obj = prim["object"]
        if obj not in p.poses:
            return self._fail(context, p, t, "pose_estimation", f"the {obj} was not posed")
        X_WO = p.poses[obj]
        unsupported = [p.unsupported[support_reference(j)] for j in range(len(self.primitives))
                       if self.primitives[j]["object"] == obj
                       and support_reference(j) in p.unsupported]
        if unsupported:
            return self._fail(context, p, t, "pose_estimation", unsupported[0])
        if holds_object(obj) and "environment" in prim["parameters"].get(
                "contact_set_start", []):
            X_WO = stand_as_demonstrated(X_WO, matrix(prim["parameters"]["X_WO_start"]))
            p = replace(p, poses={**p.poses, obj: X_WO})
        symmetry = self._policy["objects"][obj]["symmetry"]
        maintain = self._maintain_for(p.primitive)
        grasps = []
        support = None
        if holds_object(obj) and "environment" in prim["parameters"].get("contact_set_start", []):
            top = support_top(tuple(part for b in p.environment for part in b.parts),
                              X_WO.multiply(self._meshes[obj].vertices.T).T)
            support = None if top is None else top - X_WO.translation()[2]
        for c in prim["parameters"].get("contact_locations_O", []):
            if holds_object(obj):
                found = grasps_at(self._meshes[obj], c, X_WO, support=support)
            else:
                found = push_contacts(self._meshes[obj], c, X_WO, push_direction(maintain, c))
            grasps += found[:GRASPS_PER_LOCATION if holds_object(obj) else PUSHES_PER_LOCATION]
        if not grasps:
            return self._fail(context, p, t, "grasp", f"no antipodal, collision-free grasp on the "
                              f"{obj}'s mesh at its contact locations")
        follow = self._trajectory(p, maintain, X_WO) if maintain else []
        # One frame for the whole primitive: the latched pose (turned, for a symmetric
        # object, to the demonstration's angle about its axis).
        X_ref = follow[0].X_WO if follow else X_WO
        poses = (KeyPose(t, X_ref, ("environment",)),) + tuple(follow[1:])
        request = self._request(p, t, q_start, kind="reach", poses=poses, symmetry=symmetry,
                                grasps=tuple(grasps), bodies=self._bodies(p, p.poses),
                                touching=(obj,), opening=HAND_MAX_OPENING,
                                tilt=holds_object(obj), stream_xy=self._stream(p),
                                stream=self._stream_body(p, obj, poses),
                                label=f"reach the {obj}")
        return replace(p, phase="reach", step=p.step + 1, request=request)

    def _reach_still(self, context, p: Progress, t: float, why: str) -> Progress | None:
        """A held dish's reach that found no way to carry it as the demonstration moved it
        is made once more with the dish kept still where it stands until it is lifted: fork
        seed 4 (stop 49) was out of reach only at the carry's first key pose, the
        demonstration's fork tipped 5.7 degrees on the counter by the closing pinch. None
        where there is no such other carry (the object is not held, or not lifted, or was
        reached that way already)."""
        maintain = self._maintain_for(p.primitive)
        obj = self.primitives[p.primitive]["object"]
        if (p.phase != "reach" or not holds_object(obj) or obj in p.still or maintain is None
                or lift_time(maintain) is None):
            return None
        p = replace(p, still=(*p.still, obj)).logged(
            t, f"the reach found no carry of the {obj} as demonstrated ({why}); reached "
            f"again with it kept still where it stands until it is lifted")
        return self._reach(context, p, t, self._end_q(context))

    def _stream(self, p: Progress) -> tuple | None:
        if "outlet" not in p.poses:
            return None
        return tuple(float(x) for x in p.poses["outlet"].translation()[:2])

    def _stream_body(self, p: Progress, obj: str, poses) -> MeshBody | None:
        """The stream under the perceived outlet, where the held `obj` is rinsed."""
        if (not holds_object(obj) or "outlet" not in p.poses
                or not any("water" in k.touching for k in poses)):
            return None
        part = self._work / "stream.obj"
        if not part.is_file():
            column = trimesh.creation.cylinder(STREAM_RADIUS, STREAM_LENGTH, sections=16)
            column.apply_translation([0.0, 0.0, -STREAM_LENGTH / 2])  # hangs from the outlet
            column.export(part)
        return MeshBody("stream", (str(part),), RigidTransform(p.poses["outlet"].translation()),
                        "world", held_only=True)

    def _trajectory(self, p: Progress, maintain: dict, X_WO: RigidTransform) -> list[KeyPose]:
        """The maintained contact's key poses from the object's latched pose X_WO
        (`object_trajectory`); a pushed object's rest is where it was first perceived here
        and where it was before the demonstration's first contact with it."""
        obj = maintain["object"]
        hinged = not holds_object(obj)
        first = next(q for q in self.primitives if q["object"] == obj)
        rest = (p.first[obj], matrix(first["parameters"]["X_WO_start"])) \
            if hinged and obj in p.first else None
        return object_trajectory(maintain, X_WO, self._refs_now(p), self._demo_refs,
                                 self._policy["objects"][obj]["symmetry"], hinged=hinged,
                                 rest=rest, still=obj in p.still)

    def _refs_now(self, p: Progress) -> dict:
        refs = {"environment": RigidTransform(),
                **{ref: X.multiply(self._demo_refs[ref]) for ref, X in p.supports.items()}}
        if "outlet" in p.poses:
            refs["water"] = refs["outlet"] = p.poses["outlet"]
        return refs

    def _follow(self, context, p: Progress, t: float, q_start, k: int) -> Progress:
        prim = self.primitives[k] if k < len(self.primitives) else None
        if prim is None or prim["type"] != "maintain_contact":
            return self._fail(context, p, t, "other", f"primitive {k} should maintain the contact")
        obj = prim["object"]
        grasp = p.grasp
        if obj not in p.poses:
            return self._fail(context, p, t, "pose_estimation", f"the {obj} was not posed")
        if grasp is None:
            return self._fail(context, p, t, "grasp", f"no grasp was chosen for the {obj}")
        # The chosen grasp is in the frame the reach planned in (the planner's proposal
        # turned it about a symmetry axis already: the proposer offers a follow no turns;
        # the IK may still turn a symmetric object about its axis).
        symmetry = self._policy["objects"][obj]["symmetry"]
        poses = self._trajectory(p, prim, p.poses[obj])
        request = self._request(
            p, t, q_start, kind="follow", poses=tuple(poses), symmetry=symmetry,
            grasps=(grasp,), bodies=self._bodies(
                p, p.poses, held=obj if holds_object(obj) else None,
                X_GO=grasp.X_OG.inverse()),
            # a held dish is part of the hand in the planning model; a pushed lever is touched
            touching=() if holds_object(obj) else (obj,), opening=0.0, force=GRASP_FORCE,
            tilt=holds_object(obj), stream_xy=self._stream(p), carry=p.carry,
            stream=self._stream_body(p, obj, poses),
            min_duration=float(prim["end"]) - float(prim["start"]),
            label=f"{obj}: maintain the contact")
        pushed = p.pushed
        if not holds_object(obj) and len(poses) > 1:
            axis = hinge_axis([q.X_WO for q in poses])
            if axis is not None:
                pushed = (obj, k - 1, poses[0].X_WO, axis,
                          hinge_turn(poses[0].X_WO, poses[-1].X_WO, axis))
        return replace(p, phase="follow", primitive=k, step=p.step + 1, request=request,
                       pushed=pushed)

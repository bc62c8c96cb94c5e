"""The PolicyExecutor (paper step i): the state machine over the policy's primitives.

For each object the policy makes contact, maintains it and breaks it. The executor turns
that into steps, each one motion of the arm (planned by the systems downstream of it) or a
hand action:

    make contact:     perceive, latch the poses -> reach (approach, then in)  -> close
    maintain contact: follow the object trajectory with the object in the hand
    break contact:    open -> retreat (back along the approach, then home)

The object trajectory of a maintained contact is the demonstration's (its key poses),
carried into this scene by the reference objects it touched there: from the object's own
latched start pose (lifted from where it stands here), through the water outlet while the
water touches it (by the outlet's position only), to what it is set down on: the piece of
the demonstration's environment model under it there (the drying rack), found again in
this scene's (`vision.support`); between two references the object is blended between the
poses each gives by how far it has come from the one toward the other in the
demonstration (`_along`). A pushed lever turns about its hinge, a little further than
shown, except back to its rest: there the push ends where the lever was first perceived,
never further than shown. A push that turned it short is made again with the lever taken
half a turn about its long axis (`SHORT`).
The state (current primitive and step, latched poses, the reconstructed scene, the chosen
grasp, a failure) is abstract and changes only in discrete events, so everything between
this system and the FrankaPdCommand is computed once per step.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem

from dishwash.fileio import atomic_write
from dishwash.learning.waypoints import interpolate
from dishwash.manipulation.grasps import Grasp, grasps_at, push_contacts
from dishwash.manipulation.messages import MeshBody, TimedTrajectory
from dishwash.manipulation.perception import (
    FIXTURE_CLEARANCE,
    FIXTURES,
    IN_ENVIRONMENT,
    flatten_supports,
    unseen_near,
)
from dishwash.manipulation.proposals import KeyPose
from dishwash.vision.fusion import Workspace, tsdf_fuse, tsdf_surface
from dishwash.vision.models import PLANNING_PARTS, build_meshes, environment_model
from dishwash.vision.support import MIN_FITNESS as SUPPORT_FIT
from dishwash.vision.support import MIN_SCORE as SUPPORT_SCORE
from dishwash.vision.support import find_support, support_template
from dishwash.world.fr3 import HAND_MAX_OPENING

logger = logging.getLogger(__name__)

FAILURES = ("pose_estimation", "motion_planning", "grasp", "other")
TRIM = 0.015  # m: environment mesh faces farther than this from its cloud are not there
SURVEY_FRAMES = 5  # camera frames fused into the environment model
TSDF_VOXEL = 0.01  # m
FINE_MARGIN = 0.1  # m round the fixtures where the kitchen is decomposed finely
# m: there, its surface is the fused volume's own at this voxel and truncation. Bowl seed 7
# (stop 41): from the kitchen's Poisson surface, 32 % of the faucet's parts stood more than
# 6 mm off the true faucet, 11 % more than 15 mm, and every lever push met them beside the
# spout (52 grasps, 83 pairs tried); from this, 8 % and 1 %, the true faucet outside them by
# 5 mm on 1 % of it (5 % before), and the first pair tried pushed the lever.
FINE_VOXEL, FINE_TRUNCATION = 0.005, 0.015
# m the faucet's parts (those in that box) are grown by. Seen from the front, its 22 mm column
# comes out as a shell, cut back by the lever's keep-out: on cup seed 2 the true column and
# spout stood up to 13 mm outside the reconstruction beside the lever and 21 mm at the back.
# Planned 3 mm clear of it, the hand passed 0.2 mm from the true faucet reaching for the lever
# (and so did link 7 carrying bowl seed 5); grown by 5 mm, 2.5 mm at least on both.
FIXTURE_GROWTH = 0.005
# m round where a held dish is set down (half the box's width; below, above) where the kitchen
# is decomposed on its own (`set_down_boxes`): the whole drying rack, its rails included
SET_DOWN_MARGIN = (0.2, 0.1, 0.15)
CLOSE_TIME = 1.2  # s for the fingers to close (or open) and settle
GRASP_FORCE = 40.0  # N
RETREAT = 0.08  # m back along the approach after letting go
SETTLE = 0.3  # s after a motion's end before the next step
SETTLE_TOLERANCE = 0.01  # rad: the arm is where its motion ended
SETTLE_TIMEOUT = 3.0  # s after a motion's end
GRASPS_PER_LOCATION = 12
PUSHES_PER_LOCATION = 52  # push contacts tried per location (`grasps._varied` orders them)
PUSH_FURTHER = 1.15  # of the demonstrated turn of a pushed lever
# A push returns a hinged object to its rest when the demonstration's ends nearer the rest
# than this fraction of the way from its start (`push_turn`)
RETURNS = 0.5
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


def matrix(m) -> RigidTransform:
    return RigidTransform(np.asarray(m, float))


@dataclass(frozen=True)
class Failure:
    kind: str  # one of FAILURES
    step: str  # e.g. "make_contact bowl"
    message: str

    def to_json(self) -> dict:
        return {"kind": self.kind, "step": self.step, "message": self.message}


def _symmetric_match(X_now: RigidTransform, X_demo: RigidTransform) -> RigidTransform:
    """X_now turned about its own z axis to the angle nearest X_demo's (an object symmetric
    about z looks the same at every angle; ICP's angle about that axis means nothing)."""
    R = X_now.rotation().inverse().multiply(X_demo.rotation()).matrix()
    turn = np.arctan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])
    return X_now.multiply(RigidTransform(RotationMatrix.MakeZRotation(turn)))


def stand_as_demonstrated(X_now: RigidTransform, X_demo: RigidTransform) -> RigidTransform:
    """X_now with the demonstration's tilt: an object standing on the counter there stands
    on it here (ICP's few degrees of tilt on a noisy cloud would put a fingertip reaching
    round its base into the counter). Keeps X_now's position and its angle about the
    vertical."""
    z = X_demo.rotation().col(2)
    x = X_now.rotation().col(0) - X_now.rotation().col(0) @ z * z
    if np.linalg.norm(x) < 1e-6:
        return RigidTransform(X_demo.rotation(), X_now.translation())
    x /= np.linalg.norm(x)
    return RigidTransform(RotationMatrix(np.column_stack([x, np.cross(z, x), z])),
                          X_now.translation())


#: References the object trajectory follows by their position only. The stream falls
#: straight down wherever the spout points, and the spout's orientation is the least
#: certain thing perception gives (its ICP pose came out 86 degrees off in the lab): turned
#: with it, a bowl was to be rinsed upside down.
POSITION_ONLY = ("water", "outlet")
#: m: the running water's column as the planner keeps a held dish out of it once the dish is
#: rinsed (the lab's stream is 9 mm across in radius, and the outlet is posed to about a
#: centimetre); it falls this far below the outlet, past any sink's bottom.
STREAM_RADIUS, STREAM_LENGTH = 0.02, 0.6


def _anchors(params: dict, X_start_now: RigidTransform, X_start_demo: RigidTransform,
             references_now: dict, references_demo: dict) -> list[tuple]:
    """(time, X_delta, where the object was then in the demonstration) at the primitive's
    start and at each contact event whose reference is known in both scenes: X_now =
    X_delta X_demo there (a shift only, for POSITION_ONLY). An event whose reference is None
    (a held object lifted off where it stood) has X_delta None: the offset before it holds
    up to it (`object_trajectory`)."""
    out = [(None, X_start_now.multiply(X_start_demo.inverse()), X_start_demo.translation())]
    for e in params.get("events", []):
        ref = e.get("reference", "")
        where = matrix(e["X_WO"]).translation() if "X_WO" in e else None
        if ref is None:
            out.append((float(e["time"]), None, where))
        elif ref in references_now and ref in references_demo:
            now, demo = references_now[ref], references_demo[ref]
            out.append((float(e["time"]), RigidTransform(now.translation() - demo.translation())
                        if ref in POSITION_ONLY else now.multiply(demo.inverse()), where))
    return out


def _touching(events: list[dict], t: float, start_set: list[str]) -> tuple[str, ...]:
    """What the object touches at time t, from its contact set at the start and the events
    (at a contact's own start and end, it touches)."""
    now = set(start_set) - {"hand"}
    for e in sorted(events, key=lambda e: e["time"]):
        if e["time"] > t + 1e-6:
            break
        if e["contact"]:
            now.add(e["with"])
        elif e["time"] < t - 1e-6:
            now.discard(e["with"])
    return tuple(sorted(now))


def about_one_axis(poses: list[RigidTransform], scale: float = 1.0) -> list[RigidTransform]:
    """Poses of an object on a hinge (a lever) with their turns from the first projected
    onto one axis: the principal direction of the turns' rotation vectors. The tracking
    of a box-shaped handle wobbles ±15 degrees about the others, and a finger following it
    would swing into the faucet beside it. `scale` multiplies the turns."""
    R0 = poses[0].rotation()
    vectors = _turns(poses)
    axis = _principal(vectors)
    if axis is None:
        return list(poses)
    return [RigidTransform(R0.multiply(RotationMatrix(AngleAxis(scale * float(v @ axis), axis))),
                           X.translation()) for v, X in zip(vectors, poses, strict=True)]


def hinge_turn(X_from: RigidTransform, X_to: RigidTransform, axis: np.ndarray) -> float:
    """The turn (rad) from X_from to X_to about `axis` (in X_from's frame)."""
    return float(_turn(X_from, X_to) @ axis)


def push_turn(shown: list[RigidTransform], X_start_now: RigidTransform,
              rest: tuple | None) -> float:
    """How many times its demonstrated turn (the key poses `shown`) a push turns a hinged
    object from `X_start_now`, its latched pose. `PUSH_FURTHER` (pushed a little further
    than shown: the soft arm ends short of its command), except a push that returns the
    object to its rest, `rest` = (its pose before anything turned it in this scene, in the
    demonstration): that one ends at its rest in this scene, or sooner if that is further
    than shown. Pushed past the rest, the lever went on into its stop and the finger met
    the faucet (bowl seed 6, fork seeds 3 and 6, stop 44); the demonstration's tracked
    turn-off is up to 0.09 rad more than the turn-on, its own ends being off by that much;
    and the lever perceived on bowl seed 6 had turned 0.056 rad more than it had."""
    axis = hinge_axis(shown)
    if axis is None or rest is None:
        return PUSH_FURTHER
    X_rest_now, X_rest_demo = rest
    turned = hinge_turn(shown[0], shown[-1], axis)
    to_rest = hinge_turn(shown[0], X_rest_demo, axis)
    if abs(turned) < 1e-3 or abs(turned - to_rest) > RETURNS * abs(to_rest):
        return PUSH_FURTHER
    return min(hinge_turn(X_start_now, X_rest_now, axis) / turned, 1.0)


def half_turn(mesh: trimesh.Trimesh) -> RigidTransform:
    """X_OF: the object frame turned half a turn about the model's long axis (its vertices'
    principal direction) through their centroid."""
    v = np.asarray(mesh.vertices, float)
    c = v.mean(axis=0)
    axis = np.linalg.svd(v - c, full_matrices=False)[2][0]
    R = RotationMatrix(AngleAxis(np.pi, axis))
    return RigidTransform(R, c - R.multiply(c))


def _turn(X_from: RigidTransform, X_to: RigidTransform) -> np.ndarray:
    """The rotation vector of the turn from X_from to X_to (in X_from's frame)."""
    aa = X_from.rotation().InvertAndCompose(X_to.rotation()).ToAngleAxis()
    return aa.angle() * aa.axis()


def _turns(poses: list[RigidTransform]) -> np.ndarray:
    """The rotation vector of each pose's turn from the first (in the first's frame)."""
    return np.asarray([_turn(poses[0], X) for X in poses])


def hinge_axis(poses: list[RigidTransform]) -> np.ndarray | None:
    """The axis (in the first pose's frame) an object on a hinge turns about in `poses`:
    the principal direction of the turns' rotation vectors; None if it does not turn."""
    return _principal(_turns(poses))


def _principal(vectors: np.ndarray) -> np.ndarray | None:
    """The principal direction of rotation vectors; None if they do not turn."""
    if len(vectors) < 2 or np.linalg.norm(vectors, axis=1).max() < 1e-6:
        return None
    return np.linalg.svd(vectors, full_matrices=False)[2][0]


def _along(c0: np.ndarray, c1: np.ndarray, p: np.ndarray, in_time: float) -> float:
    """How far (0 to 1) the demonstrated position p has come from c0, where the object was at
    one anchor, toward c1, where it was at the next (`_anchors`), by inverse-distance
    weighting (power 2) of the two places: near either it moves as it did relative to that
    one (`in_time`, the fraction of the time between them, where the two are one place).
    Blended in time, a pour just after the rinse was pulled a quarter of the way to a rack a
    metre off, and the dish slid 26 cm along the counter before it was lifted (the home
    kitchen, stop 47)."""
    d0, d1 = float(np.sum((p - c0) ** 2)), float(np.sum((p - c1) ** 2))
    if d0 + d1 < 1e-12:
        return in_time
    return d0 / (d0 + d1)


def object_trajectory(primitive: dict, X_WO_now: RigidTransform, references_now: dict,
                      references_demo: dict, symmetry: str, hinged: bool = False,
                      rest: tuple | None = None) -> list[KeyPose]:
    """The maintained contact's key poses carried into this scene (see the module
    docstring); the first is the object's latched pose itself. A `hinged` object's turns
    are about one axis (`about_one_axis`), by `push_turn` of the demonstrated ones; `rest`
    is its pose before anything turned it, (in this scene, in the demonstration)."""
    params = primitive["parameters"]
    start = float(primitive["start"])
    demo = [(float(w["time"]), matrix(w["X_WO"])) for w in params.get("waypoints", [])]
    if not demo:
        demo = [(start, matrix(params["X_WO_start"])), (float(primitive["end"]),
                                                        matrix(params["X_WO_end"]))]
    if hinged:
        shown = [X for _, X in demo]
        demo = list(zip([t for t, _ in demo], about_one_axis(
            shown, push_turn(shown, X_WO_now, rest)), strict=True))
    X_demo0 = demo[0][1]
    X_now0 = _symmetric_match(X_WO_now, X_demo0) if symmetry == "z" else X_WO_now
    anchors = _anchors(params, X_now0, X_demo0, references_now, references_demo)
    anchors[0] = (start, *anchors[0][1:])
    anchors.sort(key=lambda a: a[0])
    for i in range(1, len(anchors)):  # lifted off where it stood: held there up to then
        if anchors[i][1] is None:
            anchors[i] = (anchors[i][0], anchors[i - 1][1], anchors[i][2])
    demo_times = [s for s, _ in demo]
    demo_p = np.array([Y.translation() for _, Y in demo])
    anchors = [(s, D, c if c is not None else np.array(
        [np.interp(s, demo_times, demo_p[:, i]) for i in range(3)])) for s, D, c in anchors]
    times = [a[0] for a in anchors]
    events = params.get("events", [])
    out = []
    for t, X in demo:
        k = int(np.searchsorted(times, t, side="right")) - 1
        if k >= len(anchors) - 1:
            X_now = anchors[-1][1].multiply(X)
        else:  # between the poses the two references give (a blend of the offsets
            # themselves would turn about the world's origin, swinging the object away)
            (t0, D0, c0), (t1, D1, c1) = anchors[k], anchors[k + 1]
            X_now = interpolate(D0.multiply(X), D1.multiply(X), _along(
                c0, c1, X.translation(), (t - t0) / max(t1 - t0, 1e-9)))
        out.append(KeyPose(t, X_now, _touching(events, t, params.get("contact_set_start", []))))
    out[0] = KeyPose(out[0].time, X_now0, out[0].touching)
    return out


def _part_tops(parts: tuple) -> np.ndarray:
    """(x_min, y_min, x_max, y_max, z_max) of each convex part."""
    out = []
    for part in parts:
        v = trimesh.load(part, force="mesh").vertices
        out.append([*v[:, :2].min(axis=0), *v[:, :2].max(axis=0), v[:, 2].max()])
    return np.asarray(out).reshape(-1, 5)


def support_top(parts: tuple, points_W: np.ndarray, around: float = 0.03,
                reach: float = 0.02, layer: float = 0.01) -> float | None:
    """The height (world z) of what an object lies on, as the reconstructed environment has
    it. Of the convex parts under the object's footprint (its posed points' extent, `around`
    m wider) whose tops stand at most `reach` above its lowest points (the 5th percentile:
    a flat fork's reconstructed counter stands above half its points), the median top of
    those within `layer` of the highest (the sink's walls beside a counter are lower).
    None if there are none."""
    if not parts or not len(points_W):
        return None
    tops = _part_tops(parts)
    lo, hi = points_W[:, :2].min(axis=0) - around, points_W[:, :2].max(axis=0) + around
    base = float(np.percentile(points_W[:, 2], 5))
    z = tops[(tops[:, 0] < hi[0]) & (tops[:, 2] > lo[0]) & (tops[:, 1] < hi[1])
             & (tops[:, 3] > lo[1]) & (tops[:, 4] < base + reach), 4]
    if not len(z):
        return None
    return float(np.median(z[z > z.max() - layer]))


def set_down_event(primitive: dict) -> int | None:
    """The index of the event where a held object's maintained contact sets it down: the
    last contact it makes with the environment, when it ends on it; None if it has none."""
    params = primitive["parameters"]
    if (primitive["type"] != "maintain_contact" or not holds_object(primitive["object"])
            or "environment" not in params.get("contact_set_end", [])):
        return None
    events = params.get("events", [])
    made = [i for i, e in enumerate(events) if e["with"] == "environment" and e["contact"]]
    return max(made, key=lambda i: float(events[i]["time"])) if made else None


def support_reference(k: int) -> str:
    """The reference name of what primitive k sets its object down on."""
    return f"support{k}"


def carried(primitives: list[dict], supports: bool = True) -> list[dict]:
    """The primitives with the references of a held object's contacts with the environment
    as this scene has them: where it is lifted from, none (its own latched start pose
    carries it there: it was picked up where it stands here); where it is set down, the
    support under it there (`support_reference`; without `supports`, the world, as the
    demonstration has it). The demonstration has the environment for both, which is the
    same place only in the kitchen it was recorded in."""
    out = []
    for k, prim in enumerate(primitives):
        down = set_down_event(prim)
        if prim["type"] != "maintain_contact" or not holds_object(prim["object"]):
            out.append(prim)
            continue
        params = prim["parameters"]
        on = "environment" in params.get("contact_set_start", [])
        events = []
        for i, e in sorted(enumerate(params.get("events", [])), key=lambda a: a[1]["time"]):
            if e["with"] == "environment" and i == down and supports:
                e = {**e, "reference": support_reference(k)}
            elif e["with"] == "environment" and on and not e["contact"]:
                e = {**e, "reference": None}
            if e["with"] == "environment":
                on = bool(e["contact"])
            events.append((i, e))
        events.sort(key=lambda a: a[0])
        out.append({**prim, "parameters": {**params, "events": [e for _, e in events]}})
    return out


def set_down_boxes(primitives: list[dict], supports: dict | None = None
                   ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(lower, upper) round each place where a maintained contact of a held object ends on
    the environment: its pose at the end is the demonstration's carried by the support found
    under it here (`supports`: {reference: X_delta}; none found, the world). The fingers
    setting a dish down reach into what it rests on there, as they do round its base when
    they pick it up."""
    half, below, above = SET_DOWN_MARGIN
    boxes = []
    for k, prim in enumerate(primitives):
        params = prim["parameters"]
        if (prim["type"] == "maintain_contact" and holds_object(prim["object"])
                and "environment" in params.get("contact_set_end", [])):
            X = (supports or {}).get(support_reference(k), RigidTransform())
            c = X.multiply(matrix(params["X_WO_end"]).translation())
            boxes.append((c - [half, half, below], c + [half, half, above]))
    return boxes


def holds_object(name: str) -> bool:
    """The hand holds the dishes; it pushes the faucet's lever."""
    return name != "lever"


def push_direction(maintain: dict | None, contact_O) -> np.ndarray:
    """Which way the contact location moved as the demonstration began to push (in the
    object frame at the start): from the first key pose to the next that moved it 1 cm, the
    poses turned about one axis (a pushed object is a lever on its hinge)."""
    if maintain is None:
        return np.array([0.0, 0.0, -1.0])
    params = maintain["parameters"]
    poses = about_one_axis([matrix(w["X_WO"]) for w in params.get("waypoints", [])] or [
        matrix(params["X_WO_start"]), matrix(params["X_WO_end"])])
    p = np.asarray(contact_O, float)
    start = poses[0].multiply(p)
    for X in poses[1:]:
        d = X.multiply(p) - start
        if np.linalg.norm(d) > 0.01:
            return poses[0].rotation().inverse().multiply(d / np.linalg.norm(d))
    d = poses[-1].multiply(p) - start
    return poses[0].rotation().inverse().multiply(d / max(np.linalg.norm(d), 1e-9))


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
            cloud = environment_model(flatten_supports(fused), [])
            fixtures = [X.translation() for o, X in poses.items() if o in FIXTURES]
            boxes = [(np.min(fixtures, axis=0) - FINE_MARGIN,
                      np.max(fixtures, axis=0) + FINE_MARGIN)] if fixtures else []
            # round the fixtures, the fine volume's own surface (`tsdf_surface`)
            fine = tsdf_surface(views, Workspace(*map(tuple, boxes[0])), FINE_VOXEL,
                                FINE_TRUNCATION) if boxes else None
            # The fixtures that move (the lever), as posed: the hole they leave in the
            # kitchen's surface stays open (they are bodies of their own).
            fixture_points = np.vstack([np.zeros((0, 3))] + [
                poses[o].multiply(self._meshes[o].vertices.T).T
                for o in poses if o in FIXTURES and o not in IN_ENVIRONMENT and o in self._meshes])
            files = build_meshes(cloud, self._work, PLANNING_PARTS, trim=TRIM,
                                 fine_boxes=boxes,
                                 keep_out=(fixture_points, FIXTURE_CLEARANCE),
                                 fine_grow=FIXTURE_GROWTH,
                                 support_boxes=set_down_boxes(self.primitives, p.supports),
                                 fine_surface=fine)
            # and the space round the lever that no camera saw (`unseen_near`)
            parts = [trimesh.load(f, force="mesh") for f in files.parts]
            unseen = [part for o in poses if o in FIXTURES and o not in IN_ENVIRONMENT
                      and o in self._meshes for part in unseen_near(
                          [seen.depths for seen in (*p.survey, scene)],
                          self._meshes[o].copy().apply_transform(poses[o].GetAsMatrix4()),
                          parts)]
            unseen_files = [self._work / f"unseen_part{i:02d}.obj" for i in range(len(unseen))]
            for f, part in zip(unseen_files, unseen, strict=True):
                atomic_write(f, trimesh.exchange.obj.export_obj(part))
            p = replace(p, survey=(), environment=(MeshBody("environment", tuple(
                str(f) for f in [*files.parts, *unseen_files]), RigidTransform(), "world"),))
            p = p.logged(t, f"environment model from {len(cloud.cloud)} points: "
                         f"{len(files.parts)} convex parts, {len(unseen)} unseen")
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
                                 rest=rest)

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

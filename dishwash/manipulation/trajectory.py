"""The object trajectory of a maintained contact (paper step i), carried into this scene.

It is the demonstration's (its key poses), carried into this scene by the reference objects
it touched there: from the object's own latched start pose (lifted from where it stands
here), through the water outlet while the water touches it (by the outlet's position only),
to what it is set down on: the piece of the demonstration's environment model under it
there (the drying rack), found again in this scene's (`vision.support`); between two
references the object is blended between the poses each gives by how far it has come from
the one toward the other in the demonstration (`_along`). A pushed lever turns about its
hinge, a little further than shown, except back to its rest: there the push ends where the
lever was first perceived, never further than shown (`push_turn`).

Also what the PolicyExecutor reads off the policy's primitives for that: which of them
carry a dish (`carried`), where one is set down (`set_down_event`, `support_top`,
`set_down_boxes`), and which way a push goes (`push_direction`).
"""

from __future__ import annotations

import numpy as np
import trimesh
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform, RotationMatrix

from dishwash.learning.waypoints import interpolate
from dishwash.manipulation.proposals import KeyPose

# m round where a held dish is set down (half the box's width; below, above) where the kitchen
# is decomposed on its own (`set_down_boxes`): the whole drying rack, its rails included
SET_DOWN_MARGIN = (0.2, 0.1, 0.15)
PUSH_FURTHER = 1.15  # of the demonstrated turn of a pushed lever
# A push returns a hinged object to its rest when the demonstration's ends nearer the rest
# than this fraction of the way from its start (`push_turn`)
RETURNS = 0.5


def matrix(m) -> RigidTransform:
    return RigidTransform(np.asarray(m, float))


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
                      rest: tuple | None = None, still: bool = False) -> list[KeyPose]:
    """The maintained contact's key poses carried into this scene (see the module
    docstring); the first is the object's latched pose itself. A `hinged` object's turns
    are about one axis (`about_one_axis`), by `push_turn` of the demonstrated ones; `rest`
    is its pose before anything turned it, (in this scene, in the demonstration). `still`:
    a held object is kept at its latched pose until it is lifted (`lift_time`), not moved
    as the demonstration's fingers moved it on its support before then."""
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
    lift = lift_time(primitive) if still else None
    if lift is not None:
        out = [KeyPose(k.time, X_now0, k.touching) if k.time < lift else k for k in out]
    return out


def lift_time(primitive: dict) -> float | None:
    """When a held object is lifted off where it stood (its event whose reference is
    None, `carried`); None if it is not."""
    lifts = [float(e["time"]) for e in primitive["parameters"].get("events", [])
             if "reference" in e and e["reference"] is None]
    return min(lifts) if lifts else None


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

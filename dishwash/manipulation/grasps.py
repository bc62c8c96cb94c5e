"""Two-finger grasps from the demonstrated contact locations (part of paper step k).

The human's contact location on an object (learned, in the object frame) says where to
hold it. A grasp there is found on the reconstructed mesh: a closing axis through the
location along which a line enters and leaves the surface within the hand's opening with
the surface normals facing the fingers (antipodal), and an approach direction square to it
along which the open fingers slide in without touching the mesh. The tcp frame of the Franka
Hand has y along the closing axis and z along the approach (the pads' centres are at the tcp).
Candidates are ranked by how far the approach points down in the world, how square the
surface is to the fingers, how near the grasp is to the demonstrated location, and how little
the object's weight turns it about the line between the fingers.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh
from pydrake.geometry import Box, SceneGraph
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

from dishwash.world.fr3 import FINGER_JOINTS, HAND_MAX_OPENING, HAND_URDF

MAX_WIDTH = HAND_MAX_OPENING - 0.015  # m: what the open hand closes on with room to spare
ANTIPODAL = np.cos(np.radians(35.0))  # the normals within 35 degrees of the closing axis
APPROACH = 0.06  # m: the fingers slide in from this far back
# m: a pinch's hand comes first to this far above its pre-grasp pose (straight up in the
# world), then down onto it, so the way from elsewhere passes well above the object. Cup
# seeds 3 and 7 (stop 20): the straight joint path to the pre-grasp, whose fingertips are
# 4 mm above the cup's modelled rim, set a finger on the real rim in passing; the rim held
# the hand up until it closed on nothing.
ABOVE = 0.06
FINGER_CLEARANCE = 0.003  # m between the open fingers and the mesh while they slide in
TIP = 0.02  # m from the tcp to the fingertips along the approach
TIP_HEIGHT = 0.035  # m above the object's base the fingertips should stay
# m the hand opens wider than the grasp's width to slide in: each finger 2.5 cm clear of
# its side, enough to pass a flaring bowl's rim that the reconstructed model puts 5 mm in
APPROACH_SPARE = 0.05
LOCAL_HULL = 0.03  # m round the contact: the part of an open mesh a pinch closes on
# A pinch of a flat dish (a fork, 4 mm thick) from what it lies on: the pads' lowest spheres
# are 2 mm above the fingertips, so the fingertips rest on the counter, as the demonstrator's
# did. They aim this far below the counter's reconstructed top (which stands 3-5 mm proud of
# the real one): the arm's soft joints then press them on it with a few newtons. At 6 mm
# the pads met the fork's 4 mm handle at its top edge and squeezed it out in 2 of 3 pinches
# planned in a lab trial (scripted in the station, README stop 18); at 9 mm all 3 lifted it.
SUPPORT_PRESS = 0.009
PAD_REACH = 0.013  # m from the tcp along the approach to the pads' lowest spheres
FLAT = 0.02  # m: a dish whose model stands less than this above its support is pinched so
# per m of the lever the object's weight has about the line between the fingers, held as it
# stands (a pinch's pads hold little torque about that line). Cup seed 3 at 52688ae, pinched
# across the handle's top bar, 5.7 cm beside the cup's centre: carried, the cup swung round
# the bar until it hung under it (63 degrees), then 89, met the kitchen and fell in the sink.
HANG = 10.0


@dataclass(frozen=True)
class Grasp:
    X_OG: RigidTransform  # the tcp in the object frame
    width: float  # m between the two contact points
    score: float
    push: bool = False  # a closed hand pushing with its fingers, not a pinch
    # which face of the closed fingers pushes, as the push's direction in the tcp frame:
    # +x their front (the links above the pads bend ahead, toward what is pushed), -x their
    # back (the bent links stay behind), +-y a side (the bent links stand beside the push)
    push_face: tuple = (1.0, 0.0, 0.0)
    support: bool = False  # a pinch with the fingertips resting on what the object lies on

    @property
    def opening(self) -> float:
        """How far the hand opens to slide in: the width and some room, not all the way
        (the other finger would sweep what stands beside the dish); a push keeps the hand
        closed."""
        return 0.0 if self.push else approach_opening(self.width)

    @property
    def clear_poses(self) -> int:
        """How many of `approach`'s poses, from the first, keep clear of the object (up to
        and with the pre-grasp pose); after them the fingers may touch it."""
        return 1 if self.push else 2

    def approach(self, X_WG: RigidTransform) -> list[RigidTransform]:
        """The tcp poses that bring the hand in, ending at X_WG: for a pinch, from ABOVE
        its pre-grasp pose, then down the approach axis; for a push, down the approach
        axis backed off from the surface, then onto it. The first `clear_poses` keep clear
        of the object itself."""
        if not self.push:
            pre = pre_grasp(X_WG)
            return [RigidTransform(pre.rotation(), pre.translation() + [0.0, 0.0, ABOVE]), pre,
                    pre_grasp(X_WG, APPROACH / 2), X_WG]
        off = X_WG.multiply(RigidTransform(-(PRESS + 2 * FINGER_CLEARANCE)
                                           * np.asarray(self.push_face, float)))
        return [pre_grasp(off), off, X_WG]


def approach_opening(width: float) -> float:
    return float(min(HAND_MAX_OPENING, width + APPROACH_SPARE))


class MeshQuery:
    """Ray casts and distances on one mesh (Open3D's RaycastingScene)."""

    def __init__(self, mesh: trimesh.Trimesh):
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                                  o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))

    def closest(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ans = self._scene.compute_closest_points(o3d.core.Tensor(
            np.atleast_2d(p).astype(np.float32)))
        return ans["points"].numpy()[0].astype(float), ans["primitive_normals"].numpy()[0]

    def crossings(self, origin: np.ndarray, direction: np.ndarray, length: float):
        """Where the segment origin + s * direction (0 <= s <= length) crosses the surface:
        [(s, normal)] in order."""
        out, o = [], np.asarray(origin, float)
        d = np.asarray(direction, float)
        travelled = 0.0
        for _ in range(8):
            rays = o3d.core.Tensor(np.hstack([o, d])[None].astype(np.float32))
            hit = self._scene.cast_rays(rays)
            s = float(hit["t_hit"].numpy()[0])
            if not np.isfinite(s) or travelled + s > length:
                break
            travelled += s
            out.append((travelled, hit["primitive_normals"].numpy()[0].astype(float)))
            o = o + (s + 1e-4) * d
            travelled += 1e-4
        return out

    def distance(self, points: np.ndarray) -> np.ndarray:
        return self._scene.compute_distance(o3d.core.Tensor(
            points.astype(np.float32))).numpy()


def _directions(n: int) -> np.ndarray:
    """n directions spread over the sphere (a Fibonacci lattice), deterministic."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5 ** 0.5) * k
    r = np.sqrt(1 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


@functools.cache
def _finger_boxes(opening: float) -> tuple:
    """The fingers' collision boxes at `opening` as (X_TB, size), in the tcp frame T, from
    the hand's model (its fingers bend 45 degrees: the links above the pads stand 3-5 cm
    to the side of them along the tcp's x)."""
    plant = MultibodyPlant(0.0)
    scene_graph = SceneGraph()
    plant.RegisterAsSourceForSceneGraph(scene_graph)
    Parser(plant).AddModels(str(HAND_URDF))
    plant.Finalize()
    context = plant.CreateDefaultContext()
    for name in FINGER_JOINTS:
        plant.GetJointByName(name).set_translation(context, opening / 2)
    inspector = scene_graph.model_inspector()
    X_WT = plant.GetFrameByName("tcp").CalcPoseInWorld(context)
    out = []
    for name in ("fr3_leftfinger", "fr3_rightfinger"):
        body = plant.GetBodyByName(name)
        X_TB = X_WT.InvertAndCompose(plant.EvalBodyPoseInWorld(context, body))
        for g in plant.GetCollisionGeometriesForBody(body):
            shape = inspector.GetShape(g)
            if isinstance(shape, Box):
                out.append((X_TB.multiply(inspector.GetPoseInFrame(g)),
                            np.array([shape.width(), shape.depth(), shape.height()])))
    return tuple(out)


def _box_points(X: RigidTransform, size: np.ndarray) -> np.ndarray:
    """Points through a box on a grid about 1 cm apart (and on its faces), in the frame X
    is in."""
    g = [np.linspace(-h, h, max(2, int(np.ceil(2 * h / 0.01)) + 1)) for h in size / 2]
    x, y, z = np.meshgrid(*g)
    return X.multiply(np.column_stack([x.ravel(), y.ravel(), z.ravel()]).T).T


def _finger_points(opening: float) -> np.ndarray:
    """Sample points of the open fingers' links (pads and the bent links above them), in
    the tcp frame."""
    return np.vstack([_box_points(X, size) for X, size in
                      _finger_boxes(round(float(opening), 4))])


def antipodal_pair(query: MeshQuery, point: np.ndarray, axis: np.ndarray,
                   max_width: float = MAX_WIDTH):
    """Where the fingers closing along `axis` on `point` would touch: of the surface
    crossings of the line through `point` (up to max_width either side), the outermost pair
    that brackets it and lies within max_width, when the surface is square to the axis at
    both (a reconstructed mesh need not be closed, so the normals' signs are not trusted).
    Returns (centre, width, alignment) or None."""
    hits = query.crossings(point - max_width * axis, axis, 2 * max_width)
    best = None
    for i, (s0, n0) in enumerate(hits):
        if s0 > max_width:
            break
        for s1, n1 in hits[i + 1:]:
            width = s1 - s0
            if s1 < max_width or width > max_width:
                continue
            if best is None or width > best[1]:
                best = (s0, width, n0, n1)
    if best is None or best[1] < 1e-3:
        return None
    s0, width, n0, n1 = best
    alignment = min(abs(float(n0 @ axis)), abs(float(n1 @ axis)))
    if alignment < ANTIPODAL:
        return None
    return point - max_width * axis + (s0 + width / 2) * axis, width, alignment


def grasps_at(mesh: trimesh.Trimesh, contact_O, X_WO: RigidTransform, *, axes: int = 48,
              approaches: int = 12, max_offset: float = 0.03,
              limit: int = 40, support: float | None = None) -> list[Grasp]:
    """Antipodal, collision-free grasps near `contact_O`, best first (empty when none).
    On a mesh that is not closed (a flat fork's reconstruction has no underside) a line
    enters and never leaves: the closing axes are then found on the convex hull of its
    part within LOCAL_HULL of the contact (the fingers' path is still checked on the mesh).
    `support`: the height (m, along the world's up, from the object frame's origin) of what
    the object lies on. If the object is FLAT, its closing axes are level and a grasp whose
    fingers would reach below the support, coming from above, is raised until the fingertips
    rest on it (SUPPORT_PRESS), if its contact stays within the pads (`Grasp.support`)."""
    query = MeshQuery(mesh)
    c, _ = query.closest(np.asarray(contact_O, float))
    down_O = X_WO.rotation().inverse().multiply([0.0, 0.0, -1.0])
    up = -down_O
    if support is not None and float(np.max(mesh.vertices @ up)) - support < FLAT:
        return flat_pinches(mesh, c, up, support, query)[:limit]
    centre_of_mass = mesh.centroid  # of the surface: a reconstruction need not be closed
    pairs = query
    if not mesh.is_watertight:
        near = mesh.vertices[np.linalg.norm(mesh.vertices - c, axis=1) < LOCAL_HULL]
        if len(near) >= 4:
            pairs = MeshQuery(trimesh.convex.convex_hull(near))
    out = []
    seen = []
    # The line may miss a thin part at the surface point itself: probe around it too, and
    # higher up (the fingertips keep clear of what the object stands on).
    probes = [c] + [c + 0.01 * d for d in _directions(14)] + [c + h * up for h in (0.01, 0.02)]
    lines = [(p, axis) for axis in _directions(axes) for p in probes
             if axis[np.argmax(np.abs(axis))] > 0]  # +axis and -axis cross at the same pair
    for probe, line in lines:
        pair = antipodal_pair(pairs, probe, line)
        if pair is None:
            continue
        centre, width, alignment = pair
        if np.linalg.norm(centre - c) > max_offset:
            continue
        if any(np.linalg.norm(centre - s) < 1e-3 and abs(line @ a) > 0.98 for s, a in seen):
            continue
        seen.append((centre, line))
        lever = weight_lever(centre_of_mass - centre, line, up)
        fingers = _finger_points(approach_opening(width))
        # The fingers bend to the tcp's +x: the hand turned half a turn about its approach
        # (the closing axis reversed) puts the wrist on the other side of the pads.
        for axis in (line, -line):
            u = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
            u /= np.linalg.norm(u)
            v = np.cross(axis, u)
            for k in range(approaches):
                a = (np.cos(2 * np.pi * k / approaches) * u
                     + np.sin(2 * np.pi * k / approaches) * v)
                R = RotationMatrix(np.column_stack([np.cross(axis, a), axis, a]))
                X_OG = RigidTransform(R, centre)
                path = np.vstack([X_OG.multiply((fingers - [0, 0, d]).T).T
                                  for d in np.linspace(0.0, APPROACH, 7)])
                if query.distance(path).min() < FINGER_CLEARANCE:
                    continue
                # the fingertips (2 cm past the tcp) should stay clear of what the object
                # stands on: its frame's origin is at its base
                tip = float((centre + TIP * a) @ -down_O)
                score = (float(a @ down_O) + 0.5 * alignment - 10.0 * np.linalg.norm(centre - c)
                         - 20.0 * max(0.0, TIP_HEIGHT - tip) - HANG * lever)
                out.append(Grasp(X_OG, float(width), score))
    return diverse(sorted(out, key=lambda g: -g.score))[:limit]


def weight_lever(r: np.ndarray, axis: np.ndarray, up: np.ndarray) -> float:
    """The lever (m) the weight of an object whose centre of mass is at `r` from a point of
    the closing line `axis` has about that line (`up` the world's up)."""
    return abs(float(np.asarray(axis, float) @ np.cross(r, up)))


def flat_pinches(mesh: trimesh.Trimesh, c: np.ndarray, up: np.ndarray, support: float,
                 query: MeshQuery) -> list[Grasp]:
    """Pinches of a flat object at the surface point `c` (object frame; `up` the world's up
    in it, `support` the height along it of what the object lies on), with the fingertips
    resting on the support. Depth noise hides a 4 mm fork's edges (its reconstruction is a
    lens 2 cm thick), so the closing axis is not found antipodally but from the footprint:
    level, across the narrowest extent of the model within LOCAL_HULL of `c`, as wide as the
    model is there. The approach comes straight from above, the wrist to either side; the
    tcp is lowered until the fingertips are SUPPORT_PRESS below the support, if the pads'
    lowest spheres are then no higher than the object's top there.

    Never tilted: tilted about the closing axis, the pads meet the 4 mm handle at one end
    only and hold little torque about that line. Fork seeds 2 and 5 (stop 30), pinched 12
    degrees from above, lost the fork in the carry, where every upright pinch held it.
    Scripted in the station (README, stop 31), lifted and held 14 s: upright, the fork
    turned 2 degrees in the fingers (7 mm off its centre line too); tilted 6 degrees, 8;
    tilted 12, it fell as it was lifted, at 40 N and at 70 N."""
    near = mesh.vertices[np.linalg.norm(mesh.vertices - c, axis=1) < LOCAL_HULL]
    if len(near) < 4:
        return []
    flat = near - np.outer(near @ up, up)
    centre2 = flat.mean(axis=0)
    _, _, vt = np.linalg.svd(flat - centre2, full_matrices=False)
    axis = vt[1] - (vt[1] @ up) * up  # the narrow one of the two in-plane directions
    axis /= np.linalg.norm(axis)
    along = (flat - centre2) @ axis
    lo, hi = np.percentile(along, [5, 95])
    width = float(hi - lo)
    if not 1e-3 < width <= MAX_WIDTH:
        return []
    top = float(np.percentile(near @ up, 95))
    # centre2 lies in the plane through the origin square to up (flat has no part along it)
    centre = centre2 + float(np.mean(along[(along > lo) & (along < hi)])) * axis + top * up
    fingers = _finger_points(approach_opening(width))
    out = []
    a = -up
    for sign in (1.0, -1.0):
        y = sign * axis
        R = RotationMatrix(np.column_stack([np.cross(y, a), y, a]))
        # lowered until the fingers' lowest point is SUPPORT_PRESS under the support
        X = RigidTransform(R, centre)
        lowest = float(np.min(X.multiply(fingers.T).T @ up))
        X_OG = RigidTransform(R, centre + (lowest - support + SUPPORT_PRESS) * a)
        pads = float((X_OG.translation() + PAD_REACH * a) @ up)
        if pads > top:
            continue
        path = np.vstack([X_OG.multiply((fingers - [0, 0, d]).T).T
                          for d in np.linspace(APPROACH / 6, APPROACH, 6)])
        if query.distance(path).min() < FINGER_CLEARANCE:
            continue
        out.append(Grasp(X_OG, width, 1.0, support=True))
    return out


def diverse(grasps: list[Grasp], angle: float = np.radians(25.0)) -> list[Grasp]:
    """The same grasps reordered so that the first ones approach from different directions
    (the best of each direction first): if the best approach is blocked in the scene, the
    next one tried is not its near twin."""
    picked, rest = [], []
    for g in grasps:
        R = g.X_OG.rotation()
        # a twin approaches alike with the wrist on the same side (the fingers are bent)
        if all(R.col(2) @ p.X_OG.rotation().col(2) < np.cos(angle)
               or R.col(0) @ p.X_OG.rotation().col(0) < np.cos(angle) for p in picked):
            picked.append(g)
        else:
            rest.append(g)
    return picked + rest


def pre_grasp(X_WG: RigidTransform, distance: float = APPROACH) -> RigidTransform:
    """The tcp `distance` back along its approach from X_WG."""
    return RigidTransform(X_WG.rotation(), X_WG.translation() - distance * X_WG.rotation().col(2))


PRESS = 0.004  # m a push aims past the surface, so that the finger presses on it
PAD_HALF_LENGTH = 0.015  # m along the approach either side of the tcp that the pads cover


PUSH_FACES = ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0))


def _closed_finger_points() -> np.ndarray:
    """Sample points of the closed fingers (tcp frame)."""
    return _finger_points(0.0)


@functools.cache
def _front(face: tuple) -> float:
    """How far the closed fingers reach from the tcp along `face` (tcp frame), at the
    pads' height: 1 cm to the front and back, 1.6 cm to the sides."""
    p = _closed_finger_points()
    near = p[np.abs(p[:, 2]) < PAD_HALF_LENGTH]
    return float(np.max(near @ np.asarray(face, float)))


def push_point(mesh: trimesh.Trimesh, p: np.ndarray, d: np.ndarray,
               radius: float = 0.008) -> np.ndarray:
    """Where a finger pushing along `d` through `p` first meets the surface: of the mesh's
    surface samples within `radius` of that line, the one farthest against the push (a
    reconstructed mesh may have holes a ray would pass through)."""
    samples, _ = trimesh.sample.sample_surface_even(mesh, 4000, seed=0)
    rel = np.asarray(samples) - p
    along = rel @ d
    lateral = np.linalg.norm(rel - np.outer(along, d), axis=1)
    near = lateral < radius
    if not near.any():
        return p
    k = np.flatnonzero(near)[np.argmin(along[near])]
    return p + along[k] * d


def push_contacts(mesh: trimesh.Trimesh, contact_O, X_WO: RigidTransform, push_O, *,
                  approaches: int = 16, limit: int = 52) -> list[Grasp]:
    """Fingertip contacts for an object the hand pushes rather than holds (a faucet lever
    beside its spout leaves no room to pinch it). `push_O` is the direction the contact
    location moved in the demonstration (object frame): a face of the closed fingers (their
    front, back or a side: `Grasp.push_face`) goes on the surface on the side it was pushed
    from, facing along the push, and slides in square to it without touching the mesh
    before it arrives. The push may land up to 1.8 cm to
    either side of the location, on the same face or up to 4 mm beyond its edge (the fingers
    are wider than a lever's handle, and a finger beside the handle can meet the faucet).
    Best first: at the location, approaching from above; then `_varied`: each next the
    best of those least like the ones already taken."""
    query = MeshQuery(mesh)
    d = np.asarray(push_O, float)
    d /= max(np.linalg.norm(d), 1e-12)
    n = -d  # the side the finger comes from
    down_O = X_WO.rotation().inverse().multiply([0.0, 0.0, -1.0])
    u = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    fingers = _closed_finger_points()
    out = []
    for du, dv in [(0, 0)] + [(a * s, b * s) for s in (0.006, 0.012, 0.018)
                              for a, b in ((1, 0), (-1, 0), (0, 1), (0, -1))]:
        p = np.asarray(contact_O, float) + du * u + dv * v
        c = push_point(mesh, p, d)
        if np.linalg.norm(np.cross(c - p, d)) > 1e-6 or query.distance(c[None])[0] > 0.004:
            continue  # nothing of the object there to push
        # any face of the closed fingers on the surface (see Grasp.push_face): beside a
        # faucet's column the links bent ahead of the pads can meet it
        for face, k in itertools.product(PUSH_FACES, range(approaches)):
            a = np.cos(2 * np.pi * k / approaches) * u + np.sin(2 * np.pi * k / approaches) * v
            f = np.asarray(face, float)
            if f[0]:
                x = f[0] * d
                R = RotationMatrix(np.column_stack([x, np.cross(a, x), a]))
            else:
                y = f[1] * d
                R = RotationMatrix(np.column_stack([np.cross(y, a), y, a]))
            X_OG = RigidTransform(R, c + (_front(face) - PRESS) * n)
            # sliding in backed off from the surface (the last move presses onto it)
            back = (PRESS + 2 * FINGER_CLEARANCE) * f
            path = np.vstack([X_OG.multiply((fingers - back - [0, 0, s]).T).T
                              for s in np.linspace(0.0, APPROACH, 7)])
            if query.distance(path).min() < FINGER_CLEARANCE:
                continue
            score = float(a @ down_O) - 20.0 * np.hypot(du, dv)
            out.append(((k, face, (du, dv)), Grasp(X_OG, 0.0, score, push=True,
                                                   push_face=face)))
    return _varied(out, limit)


# What taking a candidate like one already taken costs it in `_varied`, per like one: of
# the same approach direction, finger face and spot on the surface.
REPEAT_COST = (0.25, 0.15, 0.1)


def _varied(candidates: list, limit: int) -> list[Grasp]:
    """Up to `limit` of the (kinds, grasp) pairs, the best first, then each next the one
    whose score less REPEAT_COST for each kind it shares with those already taken is
    highest. Ranked by score alone, the four faces of the fingers tie, and a spot's few
    approaches nearest straight down took all of a lever's tries: cup seed 3, stop 34, had
    26 of its first 28 from one direction, at the edge of the arm's reach, while a
    tilted one came in at pair 48. Beside a faucet's column the demonstrated spot may also
    leave the fingers no room while 1 cm to one side does: the spots vary too."""
    if not candidates:
        return []
    score = np.array([g.score for _, g in candidates])
    ids = []  # each kind's values numbered: one row per kind, one column per candidate
    for column in zip(*(kinds for kinds, _ in candidates), strict=True):
        number = {v: i for i, v in enumerate(dict.fromkeys(column))}
        ids.append([number[v] for v in column])
    ids = np.array(ids)
    used = np.zeros((len(REPEAT_COST), len(candidates)))  # taken so far, by kind and value
    left = np.ones(len(candidates), bool)
    taken = []
    while left.any() and len(taken) < limit:
        worth = np.where(left, score - np.asarray(REPEAT_COST) @ np.take_along_axis(
            used, ids, axis=1), -np.inf)
        k = int(np.argmax(worth))
        left[k] = False
        used[np.arange(len(REPEAT_COST)), ids[:, k]] += 1
        taken.append(candidates[k][1])
    return taken

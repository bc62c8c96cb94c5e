"""Perception at execution time (paper steps b-e, on the station's live cameras).

The same vision functions that learned the policy look at the execution scene: the
prompted objects are segmented and their clouds split as in learning, the robot's own points
are taken out using its known geometry at the measured configuration, and each object is
posed by ICP against the policy's model of it. Each camera's depth without the objects and
the robot is the environment as this frame sees it; the PolicyExecutor fuses several frames
of it into the planner's collision model. Nothing here reads ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import open3d as o3d
import trimesh
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.common.value import AbstractValue
from pydrake.geometry import Box, Capsule, Cylinder, Sphere
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.sensors import ImageDepth16U, ImageRgba8U
from scipy.spatial import cKDTree

from dishwash.recording.format import CameraInfo
from dishwash.vision.carving import (
    FAR,
    hull_distance,
    median_depth,
    rendered_depth,
    unseen_voxels,
    voxel_parts,
)
from dishwash.vision.fusion import Cloud, Workspace, pixels_W
from dishwash.vision.object_clouds import object_clouds
from dishwash.vision.pose import PoseEstimate, estimate_pose
from dishwash.vision.segmentation import color_word
from dishwash.world.fr3 import FINGER_JOINTS, FR3_JOINTS, add_fr3_and_hand

ROBOT_MARGIN = 0.025  # m: points this close to the robot's geometry are the robot's
SMOOTH = 5  # px, as in learning
MODEL_POINTS = 3000
OBJECT_CLEARANCE = 0.035  # m of the scene around each object left out of the environment
# (an object's edge pixels that the segmenter missed would stand beside it as kitchen, just
# where the fingers go)
# The kitchen's own parts: the hand pushes the lever 1.4 cm beside the faucet's column and
# under its spout, and a hole that wide round it would be filled by the surface
# reconstruction with a guess where the fingers go.
FIXTURES = ("lever", "outlet")
# Fixtures that never move and get no planning body of their own: they stay in the
# reconstructed environment (cut out of it, the spout was in no model, and the arm hit it).
IN_ENVIRONMENT = ("outlet",)
# m of the scene round a posed fixture that moves (the lever) left out of the environment
# views and cut out of its surface: the lever is a body of its own. Wider, the column's face
# beside the lever went too: at 12 mm (bowl seed 1, stop 42) 9 % of the true column there
# stood more than 2 mm outside every part, and the finger turning the water off pressed on it
# (planned 3.8 mm clear, 1.6 mm inside the true column); at 6 mm, 3 %, and the lever's handle
# is inside no part (its hub's foot is, which the lever's model does not hold).
FIXTURE_CLEARANCE = 0.006
MASK_GROWTH = 2  # px
BEHIND = 0.02  # m behind an object's depth that a pixel beside its mask sees past it
MIN_POINTS = 30  # an object seen with fewer points is not seen
# The space round a moving fixture (the lever) that no camera saw (`unseen_near`), in m:
UNSEEN_MARGIN = 0.03  # round the fixture's bounds, the box it is looked for in
UNSEEN_VOXEL = 0.004
UNSEEN_CLEARANCE = 0.005  # left free round the fixture's hull
UNSEEN_REACH = 0.008  # taken only this near the environment's parts
UNSEEN_DEPTH_MARGIN = 0.01  # a median depth this near a voxel does not show it free
UNSEEN_SAMPLES = 20000  # points on the fixture's surface, rendered into each view
PRIOR_SLACK = 0.03  # fitness a pose near the prior may give up to a global estimate


def model_cloud(mesh_path, points: int = MODEL_POINTS, seed: int = 0) -> Cloud:
    """Points on a policy model's surface, in its frame O."""
    mesh = trimesh.load(mesh_path, force="mesh")
    p, _ = trimesh.sample.sample_surface_even(mesh, points, seed=seed)
    return Cloud(np.asarray(p, float), np.full((len(p), 3), 0.5))


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    s = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * ab), axis=1)


def _shape_distance(shape, p_G: np.ndarray) -> np.ndarray:
    """Distance from points (in the geometry's frame) to a primitive shape (<= 0 inside)."""
    if isinstance(shape, Sphere):
        return np.linalg.norm(p_G, axis=1) - shape.radius()
    if isinstance(shape, (Capsule, Cylinder)):  # a cylinder as its enclosing capsule
        h = shape.length() / 2
        return _segment_distance(p_G, np.array([0, 0, -h]), np.array([0, 0, h])) - \
            shape.radius()
    if isinstance(shape, Box):
        q = np.abs(p_G) - np.array([shape.width(), shape.depth(), shape.height()]) / 2
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    raise TypeError(f"robot geometry {type(shape).__name__} is not a primitive")


class RobotGeometry:
    """The FR3 and its hand as the robot knows them (their collision primitives), to tell
    the robot's own points in a cloud."""

    def __init__(self, X_WBase: RigidTransform):
        builder = DiagramBuilder()
        self._plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
        self._fr3, self._hand = add_fr3_and_hand(self._plant, X_WBase)
        self._plant.Finalize()
        inspector = scene_graph.model_inspector()
        # per body: its collision primitives, and a ball about them all (centre and radius in
        # the body's frame): only the points within the ball (and the margin) are tested
        # against each primitive; the pads alone have 140 spheres
        self._bodies = []
        for inst in (self._fr3, self._hand):
            for i in self._plant.GetBodyIndices(inst):
                body = self._plant.get_body(i)
                shapes = [(inspector.GetShape(g), inspector.GetPoseInFrame(g))
                          for g in self._plant.GetCollisionGeometriesForBody(body)]
                if not shapes:
                    continue
                centres = np.array([X_BG.translation() for _, X_BG in shapes])
                centre = centres.mean(axis=0)
                radius = max(np.linalg.norm(c - centre) + _bound(shape)
                             for c, (shape, _) in zip(centres, shapes, strict=True))
                self._bodies.append((body, centre, radius, shapes))
        self._diagram = builder.Build()  # keeps the plant alive
        self._context = self._plant.CreateDefaultContext()

    def near(self, points_W: np.ndarray, q_arm, opening: float,
             margin: float = ROBOT_MARGIN) -> np.ndarray:
        """Which points lie within `margin` of the robot at (q_arm, opening)."""
        plant, ctx = self._plant, self._context
        for name, value in zip(FR3_JOINTS, q_arm, strict=True):
            plant.GetJointByName(name, self._fr3).set_angle(ctx, float(value))
        for name in FINGER_JOINTS:
            plant.GetJointByName(name, self._hand).set_translation(ctx, opening / 2)
        near = np.zeros(len(points_W), bool)
        if not len(points_W):
            return near
        for body, centre, radius, shapes in self._bodies:
            p_B = plant.EvalBodyPoseInWorld(ctx, body).inverse().multiply(points_W.T).T
            close = np.flatnonzero(~near & (np.linalg.norm(p_B - centre, axis=1)
                                            < radius + margin))
            for shape, X_BG in shapes:
                if not close.size:
                    break
                p_G = X_BG.inverse().multiply(p_B[close].T).T
                inside = _shape_distance(shape, p_G) < margin
                near[close[inside]] = True
                close = close[~inside]
        return near


def _bound(shape) -> float:
    """The radius of a ball about a primitive's origin that holds it."""
    if isinstance(shape, Sphere):
        return shape.radius()
    if isinstance(shape, (Capsule, Cylinder)):
        return shape.length() / 2 + shape.radius()
    if isinstance(shape, Box):
        return float(np.linalg.norm([shape.width(), shape.depth(), shape.height()])) / 2
    raise TypeError(f"robot geometry {type(shape).__name__} is not a primitive")


@dataclass(frozen=True)
class SceneObservation:
    """What the cameras show at `time`: each object's pose (None where it is not seen,
    with the reason in `missing`), the object clouds, and the environment views."""

    time: float = 0.0
    poses: dict = field(default_factory=dict)  # name -> PoseEstimate
    clouds: dict = field(default_factory=dict)  # name -> Cloud
    missing: dict = field(default_factory=dict)  # name -> why
    # Each camera's (depth in m, K, X_WC, rgb) with the robot's and the objects' pixels at
    # depth 0: the environment as this frame sees it, for fusing many frames (`tsdf_fuse`).
    views: tuple = ()
    workspace: Workspace = field(default_factory=Workspace)
    # Each camera's (depth in m, K, X_WC) as it came (0 where there is none): what its rays
    # show free (`unseen_near`).
    depths: tuple = ()


def perceive(views: dict[str, tuple[np.ndarray, np.ndarray]], cameras: list[CameraInfo],
             segmenter, prompts: dict[str, str], models: dict[str, Cloud],
             robot_near, workspace: Workspace, previous: dict | None = None,
             priors: dict | None = None, time: float = 0.0,
             stride: int = 1, hinges: dict | None = None) -> SceneObservation:
    """One look at the scene. `views` maps each camera to (rgb, depth in m); `robot_near`
    tells the robot's points; `models` holds the policy's object model clouds (frame O);
    `previous` the last estimates to track from, `priors` orientations to start from;
    `hinges` {object: (R_WO, axis)}: an object that only turns about that axis from R_WO
    (`on_hinge`)."""
    previous, priors, hinges = previous or {}, priors or {}, hinges or {}
    keys = {o: color_word(p) or o for o, p in prompts.items()}
    masks = {}
    for cam in cameras:
        rgb = views[cam.name][0]
        many = getattr(segmenter, "segment_many", None)
        masks[cam.name] = many(rgb, prompts, camera=cam.name) if many else {
            o: segmenter.segment(rgb, p, camera=cam.name, frame=0) for o, p in prompts.items()}
    depths = {c.name: views[c.name][1] for c in cameras}
    last = {o: e.X_WO.translation() for o, e in previous.items()}
    clouds = object_clouds(depths, cameras, masks, keys, last, workspace, stride=stride,
                           anchors={"lever": "outlet"}, smooth=dict.fromkeys(prompts, SMOOTH))
    clouds = {o: Cloud(c.points[~robot_near(c.points)], c.colors[~robot_near(c.points)])
              for o, c in clouds.items()}
    poses, missing = {}, {}
    for name, model in models.items():
        cloud = clouds.get(name, Cloud())
        if len(cloud) < MIN_POINTS:
            missing[name] = f"{prompts[name]!r} not seen ({len(cloud)} points)"
            continue
        est = _pose(model, cloud, previous.get(name), priors.get(name))
        if name in hinges:
            est = on_hinge(est, model, *hinges[name])
        if not est.ok:
            missing[name] = f"{prompts[name]!r} could not be posed (fitness {est.fitness:.2f})"
            continue
        poses[name] = est
    # Each object as seen, and as posed (its model covers what the segmentation missed).
    objects = []
    for name, cloud in clouds.items():
        if name in IN_ENVIRONMENT:
            continue
        if name in poses:
            model = models[name]
            posed = Cloud(poses[name].X_WO.multiply(model.points.T).T, model.colors)
            cloud = posed if name in FIXTURES else Cloud.concatenate([cloud, posed])
        if len(cloud):
            objects.append((cloud, FIXTURE_CLEARANCE if name in FIXTURES else OBJECT_CLEARANCE))
    views_env = _environment_views(views, cameras, masks, objects, robot_near)
    depths = tuple((np.where(np.isfinite(d), d, 0.0).astype(np.float32), cam.K, cam.X_WC)
                   for cam in cameras for d in [views[cam.name][1]])
    return SceneObservation(time, poses, clouds, missing, views_env, workspace, depths)


def _environment_views(views: dict, cameras: list[CameraInfo], masks: dict, objects: list,
                       robot_near) -> tuple:
    """Each camera's depth without the pixels on the robot, in any object's segmentation
    mask but those IN_ENVIRONMENT (grown by MASK_GROWTH px: a pixel of the lever whose depth
    came out 3 cm in front of it is still the lever's, while one BEHIND the nearest depth
    in the mask round it sees past the object) or within each (object cloud, clearance)
    of `objects`."""
    trees = [(cKDTree(cloud.points), clearance) for cloud, clearance in objects]
    grow = np.ones((2 * MASK_GROWTH + 1, 2 * MASK_GROWTH + 1), np.uint8)
    out = []
    for cam in cameras:
        rgb, depth = views[cam.name]
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
        segmented = np.zeros(depth.shape, np.uint8)
        for name, mask in masks[cam.name].items():
            if name not in IN_ENVIRONMENT:
                segmented |= np.asarray(mask, bool).astype(np.uint8)
        # the ring grown round the masks, but for the pixels that see past an object's
        # edge, well behind its depth there: the faucet's column beside the lever's handle
        # (cup seed 1, stop 39: cut out with the ring, the column's face there was 1-2 cm
        # inside the model, and the finger beside the lever met it)
        inside = segmented.astype(bool)
        ring = cv2.dilate(segmented, grow).astype(bool) & ~inside
        near = cv2.erode(np.where(inside & (depth > 0), depth, FAR).astype(np.float32),
                         grow)
        depth[inside | (ring & (depth <= near + BEHIND))] = 0.0
        valid = depth > 0
        p = pixels_W(depth, cam.K, cam.X_WC, valid)
        drop = robot_near(p)
        for tree, clearance in trees:
            d, _ = tree.query(p, k=1, distance_upper_bound=clearance)
            drop |= d <= clearance
        flat = depth.ravel().copy()
        flat[np.flatnonzero(valid.ravel())[drop]] = 0.0
        out.append((flat.reshape(depth.shape), cam.K, cam.X_WC, rgb))
    return tuple(out)


def unseen_near(frames: list, fixture: trimesh.Trimesh, parts: list) -> list:
    """Convex parts of the space round a fixture that moves (`fixture`, its mesh posed in
    W) that no camera saw and no part of the environment (`parts`, convex meshes) holds.
    `frames` are the depths of a still scene (`SceneObservation.depths`), the same cameras
    in each. Each camera's ray shows free the space up to its median depth less
    UNSEEN_DEPTH_MARGIN (the noise); where its pixel is the fixture's as posed, up to the
    fixture's surface unless the depth shows something well in front of it. Of the space
    none shows free, what is outside the parts and within UNSEEN_REACH of one is taken: a
    face hidden beside faces seen. The handle of the lab's lever hides the column's face
    beside it from every camera (cup seed 1, stop 39: that face was 1-2 cm inside the
    reconstruction, and the finger pushing the lever beside the column met it)."""
    samples, _ = trimesh.sample.sample_surface_even(fixture, UNSEEN_SAMPLES, seed=0)
    free = []
    for c in range(len(frames[0])):
        _, K, X_WC = frames[0][c]
        seen = median_depth([frame[c][0] for frame in frames])
        posed = rendered_depth(samples, K, X_WC, seen.shape)
        near = np.where(seen > 0, np.minimum(posed, seen + UNSEEN_DEPTH_MARGIN), posed)
        free.append((np.where(posed > 0, near, np.maximum(seen - UNSEEN_DEPTH_MARGIN, 0.0)),
                     K, X_WC))
    lower, upper = fixture.bounds
    centres = unseen_voxels(free, lower - UNSEEN_MARGIN, upper + UNSEEN_MARGIN, UNSEEN_VOXEL)
    # clear of the fixture's hull (its model's surface has holes where it was not seen,
    # and the true handle's inside is unseen: 4 mm off at its back, cup seed 1)
    centres = centres[hull_distance(centres, fixture) > UNSEEN_CLEARANCE]
    # outside the environment's parts, and near one: a face hidden beside the ones seen
    # (space hidden far from any, as behind the handle where the finger pushes it on, is
    # left free, as the demonstration showed it)
    beyond = np.min([hull_distance(centres, part) for part in parts], axis=0) \
        if parts else np.full(len(centres), np.inf)
    centres = centres[(beyond > 0) & (beyond <= UNSEEN_REACH)]
    return voxel_parts(centres, UNSEEN_VOXEL)


def _pose(model: Cloud, cloud: Cloud, previous, prior) -> PoseEstimate:
    """The object's pose: a global estimate, or the prior orientation (how the object stood
    in the demonstration) placed on the cloud and refined, when that fits about as well
    (a box-shaped lever fits equally well turned about its long axis; the prior breaks the
    tie)."""
    best = estimate_pose(model, cloud, previous, prior=prior)
    if prior is None:
        return best
    R = prior.rotation()
    X0 = RigidTransform(R, cloud.points.mean(axis=0) - R.multiply(model.points.mean(axis=0)))
    near = estimate_pose(model, cloud, PoseEstimate(X0, 1.0, 0.0, True))
    return near if near.tracked and near.fitness >= best.fitness - PRIOR_SLACK else best


def on_hinge(est: PoseEstimate, model: Cloud, R_hinge: RotationMatrix,
             axis: np.ndarray) -> PoseEstimate:
    """The estimate with its orientation's turn from R_hinge kept only about `axis` (in
    R_hinge's frame; the twist of a swing-twist decomposition), the model's centroid where
    the estimate put it. A lever's handle is a small box seen by a few hundred noisy
    points: ICP turned it 10-18 degrees about its long axis (lab seed 6), which a handle on
    a hinge cannot do, and every push was placed into the faucet beside it."""
    X = est.X_WO
    q = (R_hinge.inverse().multiply(X.rotation())).ToQuaternion()
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    along = float(np.dot([q.x(), q.y(), q.z()], a))
    angle = 2.0 * np.arctan2(along, q.w())
    R = R_hinge.multiply(RotationMatrix(AngleAxis(angle, a)))
    c = model.points.mean(axis=0)
    p = X.multiply(c) - R.multiply(c)
    return replace(est, X_WO=RigidTransform(R, p))


def flatten_supports(cloud: Cloud, threshold: float = 0.03, bin_size: float = 0.005,
                     min_fraction: float = 0.03) -> Cloud:
    """Points on the scene's horizontal supports (the counter, the sink's floor) projected
    onto their planes. Depth noise (1.4 cm at 1.2 m) leaves bumps of twice that on a flat
    counter, and a convex decomposition would hull them into a slab that the fingers
    reaching round a dish's base run into. A support is a peak in the heights of the points
    whose normals (Open3D) point up; its plane is the least-squares fit of the level points
    within `threshold` of it, and every point within `threshold` of the plane whose normal
    is not far from level moves onto it. Deterministic: no random sampling."""
    if len(cloud) < 100:
        return cloud
    pcd = cloud.to_open3d()
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.03, max_nn=30))
    up = np.abs(np.asarray(pcd.normals)[:, 2])
    points = cloud.points.copy()
    level = up > np.cos(np.radians(20))
    z = points[level, 2]
    if not len(z):
        return cloud
    edges = np.arange(z.min(), z.max() + 2 * bin_size, bin_size)
    counts, _ = np.histogram(z, edges)
    window = int(round(threshold / bin_size))
    done = np.zeros(len(points), bool)
    for k in np.argsort(-counts):
        if counts[max(0, k - window):k + window + 1].sum() < min_fraction * len(points):
            break
        h = 0.5 * (edges[k] + edges[k + 1])
        near = level & ~done & (np.abs(points[:, 2] - h) < threshold)
        if near.sum() < min_fraction * len(points):
            continue
        centre = points[near].mean(axis=0)
        n = np.linalg.svd(points[near] - centre, full_matrices=False)[2][-1]
        if abs(n[2]) < np.cos(np.radians(10)):
            continue
        dist = (points - centre) @ n
        snap = ~done & (np.abs(dist) < threshold) & (up > np.cos(np.radians(45)))
        points[snap] -= np.outer(dist[snap], n)
        done |= snap
    return Cloud(points, cloud.colors)


class ScenePerception(LeafSystem):
    """The execution scene, perceived on demand from the station's cameras.

    .. pydrake_system::

        name: ScenePerception
        input_ports:
        - camera0.rgb_image
        - camera0.depth_image
        - ...
        - fr3.position_measured
        - hand.state_measured
        output_ports:
        - scene

    Depth images are uint16 in the cameras' depth unit (as the station and the hardware
    give them). `scene` is a `SceneObservation`; it is evaluated only when the
    PolicyExecutor looks (at its discrete events), so the cameras render only then. The
    poses are fresh estimates, started from `priors` (object poses, e.g. where each stood
    in the demonstration) where those fit as well as a global alignment.
    """

    def __init__(self, cameras: list[CameraInfo], segmenter, prompts: dict[str, str],
                 models: dict[str, Cloud], X_WBase: RigidTransform,
                 workspace: Workspace | None = None, stride: int = 1,
                 priors: dict | None = None, hinges: dict | None = None):
        super().__init__()
        self._priors, self._hinges = dict(priors or {}), dict(hinges or {})
        self._cameras, self._segmenter = cameras, segmenter
        self._prompts, self._models = dict(prompts), dict(models)
        self._workspace, self._stride = workspace or Workspace(), stride
        self._robot = RobotGeometry(X_WBase)
        self._rgb, self._depth = {}, {}
        for cam in cameras:
            self._rgb[cam.name] = self.DeclareAbstractInputPort(
                f"{cam.name}.rgb_image", AbstractValue.Make(ImageRgba8U()))
            self._depth[cam.name] = self.DeclareAbstractInputPort(
                f"{cam.name}.depth_image", AbstractValue.Make(ImageDepth16U()))
        self._q_port = self.DeclareVectorInputPort("fr3.position_measured", 7)
        self._hand_port = self.DeclareVectorInputPort("hand.state_measured", 2)
        self.DeclareAbstractOutputPort("scene", lambda: AbstractValue.Make(SceneObservation()),
                                       self._calc)

    def _calc(self, context, output) -> None:
        views = {}
        for cam in self._cameras:
            rgb = np.asarray(self._rgb[cam.name].Eval(context).data)[:, :, :3]
            raw = np.asarray(self._depth[cam.name].Eval(context).data)[:, :, 0]
            views[cam.name] = (rgb, raw.astype(np.float32) * np.float32(cam.depth_unit))
        q = self._q_port.Eval(context)
        opening = float(self._hand_port.Eval(context)[0])
        output.set_value(perceive(
            views, self._cameras, self._segmenter, self._prompts, self._models,
            lambda p: self._robot.near(p, q, opening), self._workspace,
            priors=self._priors, time=context.get_time(), stride=self._stride,
            hinges=self._hinges))

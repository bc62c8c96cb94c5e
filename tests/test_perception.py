"""Perception at execution time: the robot's own points, model clouds, and one look at a
small synthetic scene (a bowl, a lever and an outlet on a table, ray-cast into four
cameras), through `perceive` and through the `ScenePerception` system."""

import numpy as np
import open3d as o3d
import pytest
import trimesh
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import ImageDepth16U, ImageRgba8U

from dishwash.manipulation.perception import (
    FIXTURE_CLEARANCE,
    OBJECT_CLEARANCE,
    ROBOT_MARGIN,
    RobotGeometry,
    SceneObservation,
    ScenePerception,
    model_cloud,
    perceive,
)
from dishwash.recording.format import CameraInfo
from dishwash.vision.fusion import Cloud, Workspace, deproject
from dishwash.vision.segmentation import ColorSegmenter
from dishwash.world.dishes import get_dish, profile_mesh
from dishwash.world.fr3 import FINGER_JOINTS, Q_READY, add_fr3_and_hand

# --- the robot's own points ---------------------------------------------------------------

Q_SWUNG = Q_READY + np.array([1.5, 0.3, 0.0, 0.3, 0.0, -0.3, 0.5])
BASES = {"origin": RigidTransform(),
         "counter": RigidTransform(RotationMatrix.MakeZRotation(np.pi / 2), [0.5, -0.3, 0.9])}


class _RobotOracle:
    """Drake's own signed distances to the robot's collision geometry at (q, opening)."""

    def __init__(self, X_WBase: RigidTransform, q, opening: float):
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
        fr3, hand = add_fr3_and_hand(plant, X_WBase)
        plant.Finalize()
        self._diagram = builder.Build()
        context = self._diagram.CreateDefaultContext()
        plant_context = plant.GetMyMutableContextFromRoot(context)
        plant.SetPositions(plant_context, fr3, q)
        for name in FINGER_JOINTS:
            plant.GetJointByName(name, hand).set_translation(plant_context, opening / 2)
        self._query = scene_graph.get_query_output_port().Eval(
            scene_graph.GetMyContextFromRoot(context))
        inspector = self._query.inspector()
        ids = [g for g in inspector.GetAllGeometryIds() if inspector.GetProximityProperties(g)]
        self.names = [inspector.GetName(g) for g in ids]
        self.geometry_centres = np.array([self._query.GetPoseInWorld(g).translation()
                                          for g in ids])

    def distance(self, points: np.ndarray) -> np.ndarray:
        return np.array([min(d.distance for d in self._query.ComputeSignedDistanceToPoint(p, 1e3))
                         for p in points])


@pytest.fixture(scope="module")
def robot_geometry():
    return {name: RobotGeometry(X) for name, X in BASES.items()}


@pytest.mark.parametrize("base", sorted(BASES))
@pytest.mark.parametrize("q, opening", [(Q_READY, 0.08), (Q_SWUNG, 0.01)],
                         ids=["ready", "swung"])
def test_robot_near_flags_the_robots_points(robot_geometry, base, q, opening):
    oracle = _RobotOracle(BASES[base], q, opening)
    rng = np.random.default_rng(7)
    centres = oracle.geometry_centres
    # Points on the links (each collision shape's centre) and scattered round them.
    scatter = np.repeat(centres, 20, axis=0) + rng.uniform(-0.12, 0.12, (20 * len(centres), 3))
    points = np.vstack([centres, scatter])
    d = oracle.distance(points)
    near = robot_geometry[base].near(points, q, opening)
    assert near[: len(centres)].all()
    assert near[d < ROBOT_MARGIN - 1e-3].all()
    assert not near[d > ROBOT_MARGIN + 1e-3].any()
    assert (d < ROBOT_MARGIN - 1e-3).sum() > 100 and (d > ROBOT_MARGIN + 1e-3).sum() > 100


@pytest.mark.parametrize("base", sorted(BASES))
def test_points_20_cm_away_are_not_the_robots(robot_geometry, base):
    oracle = _RobotOracle(BASES[base], Q_READY, 0.08)
    side = BASES[base].rotation().col(1)  # the arm at Q_READY lies in its base's x-z plane
    points = np.vstack([oracle.geometry_centres + 0.35 * side,
                        oracle.geometry_centres - 0.35 * side])
    assert oracle.distance(points).min() > 0.2
    assert not robot_geometry[base].near(points, Q_READY, 0.08).any()
    # ... and the robot's points at Q_READY are no longer its points once it has swung away
    hand = oracle.geometry_centres[["pad_sphere" in n for n in oracle.names]]
    assert len(hand) == 140  # a 10 x 7 grid of spheres on each pad
    assert robot_geometry[base].near(hand, Q_READY, 0.08).all()
    assert not robot_geometry[base].near(hand, Q_SWUNG, 0.08).any()


def test_robot_near_with_no_points(robot_geometry):
    near = robot_geometry["origin"].near(np.zeros((0, 3)), Q_READY, 0.08)
    assert near.shape == (0,) and near.dtype == bool


# --- model clouds -------------------------------------------------------------------------


class _Surface:
    """Distances to a mesh (Open3D's raycasting scene)."""

    def __init__(self, mesh: trimesh.Trimesh):
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                                  o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))

    def distance(self, points) -> np.ndarray:
        return self._scene.compute_distance(
            o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


@pytest.fixture(scope="module")
def bowl_mesh():
    return profile_mesh(get_dish("blue_bowl"))


def test_model_cloud_lies_on_the_mesh(tmp_path, bowl_mesh):
    path = tmp_path / "bowl.obj"
    bowl_mesh.export(path)
    cloud = model_cloud(path, points=800, seed=1)
    assert 600 <= len(cloud) <= 800
    assert cloud.colors.shape == cloud.points.shape
    assert ((cloud.colors >= 0) & (cloud.colors <= 1)).all()
    assert _Surface(bowl_mesh).distance(cloud.points).max() < 1e-5
    # spread over the whole dish, in its own frame (base centre at the origin)
    np.testing.assert_allclose(cloud.points.min(axis=0), bowl_mesh.bounds[0], atol=0.01)
    np.testing.assert_allclose(cloud.points.max(axis=0), bowl_mesh.bounds[1], atol=0.01)
    np.testing.assert_array_equal(model_cloud(path, points=800, seed=1).points, cloud.points)
    assert not np.array_equal(model_cloud(path, points=800, seed=2).points[:10],
                              cloud.points[:10])


# --- one look at a synthetic scene --------------------------------------------------------

W, H, F = 160, 120, 150.0
K = np.array([[F, 0.0, W / 2 - 0.5], [0.0, F, H / 2 - 0.5], [0.0, 0.0, 1.0]])
PROMPTS = {"bowl": "a blue bowl", "lever": "the blue faucet lever",
           "outlet": "the green water outlet"}
X_WO_TRUE = {"bowl": RigidTransform(RotationMatrix.MakeZRotation(0.4), [0.35, 0.05, 0.9]),
             "lever": RigidTransform([0.6, -0.25, 0.9]),
             "outlet": RigidTransform([0.62, -0.25, 1.15])}
BLUE, GREEN, GREY = (0.10, 0.30, 0.85), (0.10, 0.80, 0.20), (0.6, 0.6, 0.6)
X_WBASE_AWAY = RigidTransform([-0.9, 0.0, 0.9])  # the robot well clear of the table


def _lever() -> trimesh.Trimesh:
    mesh = trimesh.creation.box((0.018, 0.018, 0.09))
    mesh.apply_translation([0.0, 0.0, 0.045])
    return mesh


def _look_at(eye, target) -> np.ndarray:
    """X_WC of a camera at `eye` looking at `target` (Drake's camera axes: z forward,
    x right, y down)."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    X = np.eye(4)
    X[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    X[:3, 3] = eye
    return X


class _SyntheticScene:
    """A table, the bowl, a lever standing on the table and the outlet above it, ray-cast
    into pinhole cameras: flat colours and exact depth (0 where nothing is hit)."""

    def __init__(self, bowl_mesh: trimesh.Trimesh):
        table = trimesh.creation.box((0.8, 0.8, 0.05))
        table.apply_translation([0.4, 0.0, 0.875])
        self.meshes = {"table": table}
        for name, mesh in [("bowl", bowl_mesh), ("lever", _lever()),
                           ("outlet", trimesh.creation.box((0.03, 0.03, 0.02)))]:
            self.meshes[name] = mesh.copy().apply_transform(X_WO_TRUE[name].GetAsMatrix4())
        self._colors = np.array([GREY, BLUE, BLUE, GREEN, (0.0, 0.0, 0.0)])
        self._scene = o3d.t.geometry.RaycastingScene()
        for mesh in self.meshes.values():
            self._scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                                      o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
        target = np.array([0.45, -0.1, 0.95])
        self.cameras = [
            CameraInfo(f"camera{i}", W, H, K, _look_at(
                target + [0.6 * np.cos(a), 0.6 * np.sin(a), 0.55], target))
            for i, a in enumerate(np.radians([-150.0, -60.0, 30.0, 120.0]))]
        self.views = {c.name: self._render(c.X_WC) for c in self.cameras}

    def _render(self, X_WC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v, u = np.mgrid[0:H, 0:W]
        d_C = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones((H, W))], -1)
        d_W = d_C.reshape(-1, 3) @ X_WC[:3, :3].T  # z = 1 in C: t_hit is the depth
        rays = np.hstack([np.broadcast_to(X_WC[:3, 3], d_W.shape), d_W]).astype(np.float32)
        hit = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        ids = hit["geometry_ids"].numpy().astype(np.int64)
        ids[~np.isfinite(t)] = len(self._colors) - 1
        depth = np.where(np.isfinite(t), t, 0.0).reshape(H, W).astype(np.float32)
        rgb = (self._colors[ids] * 255).astype(np.uint8).reshape(H, W, 3)
        return rgb, depth

    def distance(self, name: str, points) -> np.ndarray:
        return _Surface(self.meshes[name]).distance(points)


@pytest.fixture(scope="module")
def synthetic(bowl_mesh):
    return _SyntheticScene(bowl_mesh)


@pytest.fixture(scope="module")
def models(bowl_mesh, tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    bowl_mesh.export(root / "bowl.obj")
    _lever().export(root / "lever.obj")
    return {"bowl": model_cloud(root / "bowl.obj", points=1500),
            "lever": model_cloud(root / "lever.obj", points=500)}


def _no_robot(points: np.ndarray) -> np.ndarray:
    return np.zeros(len(points), bool)


@pytest.fixture(scope="module")
def observation(synthetic, models):
    return perceive(synthetic.views, synthetic.cameras, ColorSegmenter(), PROMPTS, models,
                    _no_robot, Workspace(), time=1.5)


def _assert_posed(observation: SceneObservation, name: str, tol: float = 0.01):
    """The object's middle where it truly is (a symmetric object's turn is its own)."""
    assert name in observation.poses, observation.missing
    est = observation.poses[name]
    assert est.ok
    middle_O = {"bowl": [0.0, 0.0, 0.03], "lever": [0.0, 0.0, 0.045]}[name]
    np.testing.assert_allclose(est.X_WO.multiply(middle_O), X_WO_TRUE[name].multiply(middle_O),
                               atol=tol)
    assert est.X_WO.rotation().col(2)[2] > np.cos(np.radians(8.0))  # still upright


def test_perceive_poses_the_objects(observation):
    assert observation.time == 1.5
    assert observation.missing == {}
    assert set(observation.poses) == {"bowl", "lever"}  # the outlet has no model
    _assert_posed(observation, "bowl")
    _assert_posed(observation, "lever")


def test_perceive_object_clouds_are_the_objects(synthetic, observation):
    """The bowl and the lever share one colour: they are told apart in 3D (the lever is the
    cluster by the outlet). The masked depth is smoothed over 5 px, which rounds the depth
    off where the rim stands over the bowl's inside: a few points are off by a centimetre
    or two, none is the table's or another object's."""
    for name in ("bowl", "lever", "outlet"):
        cloud = observation.clouds[name]
        assert len(cloud) >= 50, name
        d = synthetic.distance(name, cloud.points)
        assert np.percentile(d, 90) < 0.005 and d.max() < 0.025, name
        for other in {"bowl", "lever", "outlet"} - {name}:
            assert synthetic.distance(other, cloud.points).min() > 0.05, (name, other)


def _environment_points(observation) -> np.ndarray:
    return Cloud.concatenate(deproject(d, K, X_WC) for d, K, X_WC, _ in observation.views).points


def test_perceive_environment_is_the_rest(synthetic, observation):
    """The environment views hold the table and none of the objects: nothing within each
    one's clearance of it (less 2 mm, its pose's error), the outlet aside (the test below)."""
    points = _environment_points(observation)
    assert (np.abs(points[:, 2] - 0.9) < 0.005).sum() > 500  # the table top
    for name, clearance in (("bowl", OBJECT_CLEARANCE), ("lever", FIXTURE_CLEARANCE)):
        assert synthetic.distance(name, points).min() > clearance - 0.002, name


def test_perceive_starts_from_the_priors(synthetic, models, observation):
    """The bowl looks the same turned about its axis: the prior (how it stood in the
    demonstration) picks the turn."""
    prior = RigidTransform(RotationMatrix.MakeZRotation(-0.5), [0.0, 0.0, 0.0])
    obs = perceive(synthetic.views, synthetic.cameras, ColorSegmenter(), PROMPTS, models,
                   _no_robot, Workspace(), priors={"bowl": prior})
    _assert_posed(obs, "bowl")
    R = prior.rotation().inverse().multiply(obs.poses["bowl"].X_WO.rotation()).matrix()
    assert np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) < 5.0
    assert obs.poses["bowl"].fitness >= observation.poses["bowl"].fitness - 0.03


def test_perceive_leaves_the_robots_points_out(synthetic, models):
    """Where the robot is (here: everything beyond x = 0.5, the lever and the outlet), no
    object and no environment is seen."""
    obs = perceive(synthetic.views, synthetic.cameras, ColorSegmenter(), PROMPTS, models,
                   lambda p: p[:, 0] > 0.5, Workspace())
    assert set(obs.poses) == {"bowl"}
    _assert_posed(obs, "bowl")
    assert "not seen" in obs.missing["lever"] and PROMPTS["lever"] in obs.missing["lever"]
    assert len(obs.clouds["lever"]) == 0 and len(obs.clouds["outlet"]) == 0
    assert (_environment_points(obs)[:, 0] <= 0.5).all()


def _images(rgb: np.ndarray, depth_m: np.ndarray, unit: float):
    image = ImageRgba8U(W, H)
    image.mutable_data[:, :, :3] = rgb
    image.mutable_data[:, :, 3] = 255
    raw = ImageDepth16U(W, H)
    raw.mutable_data[:, :, 0] = np.round(depth_m / unit).astype(np.uint16)
    return image, raw


def test_scene_perception_system(synthetic, models):
    cameras = synthetic.cameras
    system = ScenePerception(cameras, ColorSegmenter(), PROMPTS, models, X_WBASE_AWAY)
    names = [f"{c.name}.{k}" for c in cameras for k in ("rgb_image", "depth_image")]
    assert [system.get_input_port(i).get_name() for i in range(system.num_input_ports())] == \
        names + ["fr3.position_measured", "hand.state_measured"]
    context = system.CreateDefaultContext()
    context.SetTime(2.0)
    for cam in cameras:
        rgb, raw = _images(*synthetic.views[cam.name], cam.depth_unit)
        system.GetInputPort(f"{cam.name}.rgb_image").FixValue(context, rgb)
        system.GetInputPort(f"{cam.name}.depth_image").FixValue(context, raw)
    system.GetInputPort("fr3.position_measured").FixValue(context, Q_READY)
    system.GetInputPort("hand.state_measured").FixValue(context, [0.08, 0.0])
    obs = system.GetOutputPort("scene").Eval(context)
    assert isinstance(obs, SceneObservation)
    assert obs.time == 2.0 and obs.missing == {}
    _assert_posed(obs, "bowl")
    _assert_posed(obs, "lever")
    assert isinstance(obs.clouds["bowl"], Cloud)


def test_perceive_environment_views_leave_out_the_objects_and_the_robot(synthetic, models):
    """Each camera's depth for the environment: the pixels on the robot (here everything
    beyond x = 0.5) and on the bowl are at 0; the table's are kept."""
    obs = perceive(synthetic.views, synthetic.cameras, ColorSegmenter(), PROMPTS, models,
                   lambda p: p[:, 0] > 0.5, Workspace())
    assert len(obs.views) == len(synthetic.cameras)
    kept = _environment_points(obs)
    assert (kept[:, 0] <= 0.5).all()
    assert synthetic.distance("bowl", kept).min() > 0.03
    assert (np.abs(kept[:, 2] - 0.9) < 0.005).sum() > 500


def test_perceive_environment_views_keep_the_outlet(synthetic, observation):
    """The outlet never moves and is no planning body of its own: it stays in the
    environment (cut out, the spout was in no model); the lever, a body, is left out."""
    kept = _environment_points(observation)
    assert (synthetic.distance("outlet", kept) < 0.003).sum() > 20
    assert synthetic.distance("lever", kept).min() > FIXTURE_CLEARANCE - 0.002


def test_environment_views_keep_what_is_seen_past_an_objects_edge():
    """Beside an object's mask, a pixel at about the object's depth is the object's (its
    edge, its depth off) and is left out; one well behind it sees past the edge (the faucet's
    column beside the lever's handle, cup seed 1, stop 39) and is kept."""
    from dishwash.manipulation.perception import _environment_views
    cam = CameraInfo("cam", 64, 48, np.array([[100.0, 0, 31.5], [0, 100, 23.5], [0, 0, 1]]),
                     np.eye(4))
    depth = np.full((48, 64), 1.0, np.float32)  # a wall
    mask = np.zeros(depth.shape, bool)
    mask[20:28, 20:28] = True
    depth[mask] = 0.8  # the object, in front of it
    depth[20:28, 18:20] = 0.81  # left of the mask: the object's edge
    # right of the mask (columns 28 and 29): the wall behind it
    views = {"cam": (np.zeros((*depth.shape, 3), np.uint8), depth)}
    ((env, *_),) = _environment_views(views, [cam], {"cam": {"lever": mask}}, [],
                                      lambda p: np.zeros(len(p), bool))
    assert (env[mask] == 0).all()
    assert (env[20:28, 18:20] == 0).all()
    assert (env[20:28, 28:30] == 1.0).all()
    assert (env[:, :16] == 1.0).all() and (env[:, 31:] == 1.0).all()


def test_a_lever_on_its_hinge_keeps_only_its_turn_about_the_hinge():
    """A box-shaped handle's estimate turned 12 degrees about its long axis (as ICP did on
    lab seed 6) and 30 about the hinge: on the hinge, only the 30 remain, and the model's
    centroid stays where the estimate put it."""
    from dishwash.manipulation.perception import on_hinge
    from dishwash.vision.pose import PoseEstimate
    model = Cloud(np.random.default_rng(0).uniform([-0.01, -0.02, 0.0], [0.01, 0.02, 0.1],
                                                   (300, 3)), np.zeros((300, 3)))
    R_hinge = RotationMatrix.MakeZRotation(0.3)
    hinge = np.array([0.0, 1.0, 0.0])
    turned = R_hinge.multiply(RotationMatrix.MakeYRotation(np.radians(30)))
    wobble = turned.multiply(RotationMatrix.MakeZRotation(np.radians(12)))
    est = PoseEstimate(RigidTransform(wobble, [0.5, 0.0, 1.1]), 0.9, 0.003, False)
    fixed = on_hinge(est, model, R_hinge, hinge)
    assert fixed.X_WO.rotation().InvertAndCompose(turned).ToAngleAxis().angle() < 1e-9
    c = model.points.mean(axis=0)
    np.testing.assert_allclose(fixed.X_WO.multiply(c), est.X_WO.multiply(c), atol=1e-12)
    assert (fixed.fitness, fixed.rmse, fixed.tracked) == (0.9, 0.003, False)


def test_the_hinge_is_the_axis_the_demonstration_turned_the_lever_about():
    from dishwash.manipulation.run import hinges_of
    R0 = RotationMatrix.MakeZRotation(0.2)
    poses = [RigidTransform(R0.multiply(RotationMatrix.MakeYRotation(a)), [0.5, 0, 1.1])
             for a in np.linspace(0, -0.6, 7)]
    waypoints = [{"time": float(k), "X_WO": X.GetAsMatrix4().tolist()}
                 for k, X in enumerate(poses)]
    policy = {"primitives": [
        {"type": "maintain_contact", "object": "bowl", "parameters": {"waypoints": waypoints}},
        {"type": "maintain_contact", "object": "lever", "parameters": {"waypoints": waypoints}}]}
    hinges = hinges_of(policy)
    assert set(hinges) == {"lever"}  # the hand holds the bowl: it is on no hinge
    R, axis = hinges["lever"]
    assert R.InvertAndCompose(R0).ToAngleAxis().angle() < 1e-9
    assert abs(abs(axis @ [0, 1, 0]) - 1) < 1e-9

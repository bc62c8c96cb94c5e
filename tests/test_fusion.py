"""Point cloud fusion: on a rendered box seen by two cameras, and on data nobody here made."""

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
from pydrake.geometry import Box, MakeRenderEngineVtk, RenderEngineVtkParams
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraConfig, RgbdSensor

from dishwash.recording.format import CameraInfo
from dishwash.vision.fusion import (
    Cloud,
    PointCloudFusion,
    Workspace,
    deproject,
    fuse,
    pixels_W,
    tsdf_fuse,
    tsdf_surface,
)
from dishwash.world.cameras import intrinsic_matrix, look_at

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "open3d-rgbd"
BOX = np.array([0.3, 0.2, 0.1])  # centred at the origin


def _two_camera_box():
    builder = DiagramBuilder()
    plant, sg = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
    from pydrake.multibody.tree import SpatialInertia

    body = plant.AddRigidBody("box", SpatialInertia.SolidBoxWithMass(1.0, *BOX))
    plant.RegisterVisualGeometry(body, RigidTransform(), Box(*BOX), "box", [0.8, 0.3, 0.2, 1])
    plant.WeldFrames(plant.world_frame(), body.body_frame())
    plant.Finalize()
    sg.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    cams, sensors = [], []
    for i, eye in enumerate([(0.9, 0.3, 0.7), (-0.6, -0.7, 0.6)]):
        config = CameraConfig()
        config.width, config.height = 160, 120
        config.focal = CameraConfig.FocalLength(x=150.0, y=150.0)
        config.renderer_name = "vtk"
        color, depth = config.MakeCameras()
        X_WC = look_at(eye, (0, 0, 0))
        sensor = builder.AddSystem(RgbdSensor(sg.world_frame_id(), X_WC, color, depth))
        builder.Connect(sg.get_query_output_port(), sensor.query_object_input_port())
        K = intrinsic_matrix(color)
        cams.append(CameraInfo(f"camera{i}", 160, 120, K, X_WC.GetAsMatrix4()))
        sensors.append(sensor)
        builder.ExportOutput(sensor.color_image_output_port(), f"camera{i}.rgb_image")
        builder.ExportOutput(sensor.depth_image_32F_output_port(), f"camera{i}.depth_image")
    return builder.Build(), cams


def _distance_to_box_surface(p):
    q = np.abs(p) - BOX / 2
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = np.minimum(np.max(q, axis=1), 0)
    return np.abs(outside + inside)


def test_two_cameras_see_the_box_faces_in_place():
    diagram, cams = _two_camera_box()
    fusion = PointCloudFusion(cams, Workspace((-1, -1, -1), (1, 1, 1)), voxel=0.004)
    builder = DiagramBuilder()
    scene = builder.AddSystem(diagram)
    fusion = builder.AddSystem(fusion)
    for c in cams:
        builder.Connect(scene.GetOutputPort(f"{c.name}.rgb_image"),
                        fusion.GetInputPort(f"{c.name}.rgb_image"))
        builder.Connect(scene.GetOutputPort(f"{c.name}.depth_image"),
                        fusion.GetInputPort(f"{c.name}.depth_image"))
    root = builder.Build()
    context = root.CreateDefaultContext()
    cloud = fusion.GetOutputPort("cloud").Eval(fusion.GetMyContextFromRoot(context))
    assert len(cloud) > 500
    assert np.percentile(_distance_to_box_surface(cloud.points), 95) < 0.001
    # faces seen from the two sides: +x, +y (camera 0), -x, -y (camera 1) and the top
    for axis, sign in [(0, 1), (1, 1), (0, -1), (1, -1), (2, 1)]:
        on_face = np.abs(cloud.points[:, axis] - sign * BOX[axis] / 2) < 0.003
        assert on_face.sum() > 30, (axis, sign)
    inner = (np.abs(cloud.points[:, 0]) < BOX[0] / 2 - 0.01) & (
        np.abs(cloud.points[:, 1]) < BOX[1] / 2 - 0.01)
    assert not (inner & (np.abs(cloud.points[:, 2] + BOX[2] / 2) < 0.003)).any()  # bottom
    r, g, b = np.median(cloud.colors, axis=0)
    assert r > g > b  # the box's orange survives (shaded by the lights)


def test_deproject_known_pixel():
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    depth = np.zeros((80, 100), np.float32)
    depth[40, 70] = 2.0
    X = np.eye(4)
    X[:3, 3] = [1, 2, 3]
    cloud = deproject(depth, K, X)
    np.testing.assert_allclose(cloud.points, [[1 + 0.4, 2.0, 5.0]])
    mask = np.zeros_like(depth, bool)
    assert len(deproject(depth, K, X, mask=mask)) == 0


def test_only_the_kept_pixels_are_deprojected_to_the_same_points():
    """`pixels_W` with `keep` gives, bit for bit, every pixel's points with `[keep]` after
    (deproject and the execution's environment views work on the kept pixels alone); a
    NaN or infinite depth outside `keep` touches nothing."""
    rng = np.random.default_rng(3)
    K = np.array([[231.7, 0, 161.2], [0, 230.9, 119.6], [0, 0, 1]])
    X = RigidTransform(RollPitchYaw(2.1, -0.3, 0.7), [0.41, -1.2, 1.63]).GetAsMatrix4()
    depth = rng.uniform(0.3, 3.0, (240, 320)).astype(np.float32)
    keep = rng.random(depth.shape) < 0.1
    everything = pixels_W(depth, K, X)
    depth[~keep & (rng.random(depth.shape) < 0.5)] = np.nan
    depth[~keep & (rng.random(depth.shape) < 0.1)] = np.inf
    kept = pixels_W(depth, K, X, keep)
    assert kept.shape == (keep.sum(), 3)
    assert kept.tobytes() == everything[keep.ravel()].tobytes()
    cloud = deproject(depth, K, X, mask=keep, stride=2)
    half = keep[::2, ::2] & np.isfinite(depth[::2, ::2])
    K2 = np.diag([0.5, 0.5, 1.0]) @ K
    assert cloud.points.tobytes() == pixels_W(np.where(half, depth[::2, ::2], 0), K2, X)[
        half.ravel()].tobytes()


def test_crop_and_voxel():
    pts = np.random.default_rng(0).uniform(-1, 1, (5000, 3))
    cloud = Cloud(pts, np.ones_like(pts))
    ws = Workspace((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
    kept = fuse([], ws)
    assert len(kept) == 0
    down = Cloud.from_open3d(cloud.to_open3d().voxel_down_sample(0.2))
    assert len(down) < len(cloud)
    assert ws.contains(np.zeros((1, 3)))[0] and not ws.contains(np.ones((1, 3)))[0]


needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"{DATA} is absent (shared test data "
                                "lives beside the checkout)")


def _icl_frames():
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    lines = (DATA / "trajectory.log").read_text().split()
    poses = []
    for i in range(5):
        block = lines[i * 19 + 3:(i + 1) * 19]
        poses.append(np.array(block, float).reshape(4, 4))
    frames = []
    for i in range(5):
        depth = cv2.imread(str(DATA / "depth" / f"{i:05d}.png"), cv2.IMREAD_UNCHANGED) / 1000.0
        rgb = cv2.cvtColor(cv2.imread(str(DATA / "color" / f"{i:05d}.jpg")), cv2.COLOR_BGR2RGB)
        frames.append((depth.astype(np.float32), K, poses[i], rgb))
    return frames


def _icp(source: Cloud, target: Cloud, threshold=0.03):
    s, t = source.to_open3d(), target.to_open3d()
    t.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
    reg = o3d.pipelines.registration
    return reg.registration_icp(s, t, threshold, np.eye(4),
                                reg.TransformationEstimationPointToPlane())


@needs_data
def test_external_frames_fuse_consistently():
    """Frames 0-1 and 3-4 of ICL-NUIM fused with the ground-truth poses: the two clouds
    overlap, and ICP between them converges to near identity."""
    frames = _icl_frames()
    a = fuse([(*f, None, 2) for f in frames[:2]], voxel=0.01)
    b = fuse([(*f, None, 2) for f in frames[3:]], voxel=0.01)
    result = _icp(a, b)
    assert result.fitness > 0.8
    T = result.transformation
    assert np.linalg.norm(T[:3, 3]) < 0.01
    assert np.degrees(np.arccos((np.trace(T[:3, :3]) - 1) / 2)) < 1.0


@needs_data
def test_external_icp_recovers_the_relative_pose():
    frames = _icl_frames()
    c0 = deproject(frames[0][0], frames[0][1], np.eye(4), stride=2)
    c4 = deproject(frames[4][0], frames[4][1], np.eye(4), stride=2)
    c0 = Cloud.from_open3d(c0.to_open3d().voxel_down_sample(0.01))
    c4 = Cloud.from_open3d(c4.to_open3d().voxel_down_sample(0.01))
    result = _icp(c4, c0, 0.05)
    truth = np.linalg.inv(frames[0][2]) @ frames[4][2]  # camera 4 in camera 0
    err = np.linalg.inv(truth) @ result.transformation
    assert np.linalg.norm(err[:3, 3]) < 0.01
    assert np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1))) < 1.0


def _rendered_views(diagram, cams):
    context = diagram.CreateDefaultContext()
    out = []
    for c in cams:
        rgb = np.asarray(diagram.GetOutputPort(f"{c.name}.rgb_image").Eval(context).data)
        depth = np.asarray(diagram.GetOutputPort(f"{c.name}.depth_image").Eval(context).data)
        out.append((np.where(np.isfinite(depth[:, :, 0]), depth[:, :, 0], 0.0), c.K, c.X_WC,
                    rgb[:, :, :3].copy()))
    return out


def test_tsdf_fusion_averages_the_noise_of_many_frames():
    """Ten frames of the two cameras, each with 6 mm of depth noise: one frame's points
    scatter round the box's faces; the signed distance volume's lie on them."""
    diagram, cams = _two_camera_box()
    clean = _rendered_views(diagram, cams)
    rng = np.random.default_rng(0)
    frames = [(np.where(d > 0, d + rng.normal(0, 0.006, d.shape), 0.0).astype(np.float32),
               K, X, rgb) for _ in range(10) for d, K, X, rgb in clean]
    workspace = Workspace((-0.3, -0.3, -0.2), (0.3, 0.3, 0.2))
    one = fuse([(d, K, X, rgb, None) for d, K, X, rgb in frames[:2]], workspace, voxel=0.0)
    fused = tsdf_fuse(frames, workspace, voxel=0.004, truncation=0.02)
    assert len(fused) > 500
    single = np.percentile(_distance_to_box_surface(one.points), 90)
    assert np.percentile(_distance_to_box_surface(fused.points), 90) < single / 2
    assert workspace.contains(fused.points).all()


def test_tsdf_fusion_leaves_masked_pixels_out():
    """Pixels at depth 0 add nothing: with the top face's pixels masked, the volume has no
    surface there."""
    diagram, cams = _two_camera_box()
    views = []
    for d, K, X, rgb in _rendered_views(diagram, cams):
        p = deproject(d, K, X)  # row-major over the pixels with depth
        top = np.zeros(d.shape, bool)
        top[d > 0] = np.abs(p.points[:, 2] - BOX[2] / 2) < 0.002
        views.append((np.where(top, 0.0, d).astype(np.float32), K, X, rgb))
    fused = tsdf_fuse(views, Workspace((-0.3, -0.3, -0.2), (0.3, 0.3, 0.2)), voxel=0.004,
                      truncation=0.012)
    assert len(fused) > 300
    centre = (np.abs(fused.points[:, 0]) < 0.1) & (np.abs(fused.points[:, 1]) < 0.05)
    assert not (centre & (np.abs(fused.points[:, 2] - BOX[2] / 2) < 0.004)).any()


def test_the_tsdf_surface_lies_on_the_faces_seen_inside_its_box():
    """Ten noisy frames (6 mm) of the two cameras: the fused volume's own mesh, in a box
    round one corner of the box, lies within 3 mm of the box's faces at nine of ten
    vertices (measured: 2.3 mm; from one frame of each camera, 4.7 mm), and has no face
    whose centre is outside it."""
    diagram, cams = _two_camera_box()
    clean = _rendered_views(diagram, cams)
    rng = np.random.default_rng(0)
    frames = [(np.where(d > 0, d + rng.normal(0, 0.006, d.shape), 0.0).astype(np.float32),
               K, X, rgb) for _ in range(10) for d, K, X, rgb in clean]
    box = Workspace((0.0, -0.05, -0.1), (0.2, 0.15, 0.1))
    mesh = tsdf_surface(frames, box, voxel=0.004, truncation=0.012)
    assert len(mesh.faces) > 200
    assert box.contains(mesh.triangles_center).all()
    assert np.percentile(_distance_to_box_surface(mesh.vertices), 90) < 0.003
    empty = tsdf_surface(frames, Workspace((1.0, 1.0, 1.0), (1.2, 1.2, 1.2)))
    assert len(empty.faces) == 0

"""Finding where a dish was set down (the rack) in another kitchen: vision/support.py."""

import numpy as np
import pytest
import trimesh
from pydrake.geometry import Box
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder

from dishwash.vision.support import find_support, height_map, support_template
from dishwash.world.kitchens import get_kitchen, kitchen_sdf


def kitchen_mesh(key: str, without: str = "") -> trimesh.Trimesh:
    """The kitchen's collision boxes (but those of the body `without`), posed in W by
    Drake, as one mesh."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    Parser(plant).AddModelsFromString(kitchen_sdf(get_kitchen(key)), "sdf")
    plant.Finalize()
    context = plant.CreateDefaultContext()
    inspector = scene_graph.model_inspector()
    boxes = []
    for index in plant.GetBodyIndices(plant.GetModelInstanceByName("kitchen")):
        body = plant.get_body(index)
        if body.name() == without:
            continue
        X_WB = plant.EvalBodyPoseInWorld(context, body)
        for g in plant.GetCollisionGeometriesForBody(body):
            shape = inspector.GetShape(g)
            if isinstance(shape, Box):
                X_WG = X_WB.multiply(inspector.GetPoseInFrame(g))
                boxes.append(trimesh.creation.box(shape.size(), transform=X_WG.GetAsMatrix4()))
    return trimesh.util.concatenate(boxes)


def _points(mesh: trimesh.Trimesh, spacing: float = 0.006) -> np.ndarray:
    """Points on the mesh over the counter as cameras above it see it: the top of each
    column `spacing` wide (not the counter under the rack's tray, nor the slab's bottom)."""
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, 0.05)
    mesh = trimesh.Trimesh(v, f)
    c = mesh.triangles_center
    mesh = mesh.submesh([np.flatnonzero((c[:, 0] > -0.1) & (c[:, 0] < 0.75)
                                        & (c[:, 2] > 0.6) & (c[:, 2] < 1.4))], append=True)
    p, _ = trimesh.sample.sample_surface_even(mesh, int(mesh.area / spacing ** 2), seed=1)
    p = np.asarray(p)
    cell = np.floor(p[:, :2] / spacing).astype(int)
    _, inverse = np.unique(cell, axis=0, return_inverse=True)
    top = np.full(inverse.max() + 1, -np.inf)
    np.maximum.at(top, inverse.ravel(), p[:, 2])
    return p[p[:, 2] >= top[inverse.ravel()] - 0.002]


def _rack_top(key: str) -> np.ndarray:
    k = get_kitchen(key)
    return np.array([*k.rack_center, k.counter_height + 0.02])


def test_height_map_keeps_the_highest_point_of_each_cell():
    points = np.array([[0.005, 0.005, 1.0], [0.006, 0.004, 2.0], [0.015, 0.005, 3.0]])
    top, seen = height_map(points, np.zeros(2), (2, 2), 0.01)
    assert top[0, 0] == 2.0 and top[1, 0] == 3.0
    assert seen.tolist() == [[True, False], [True, False]]
    assert top[0, 1] == 2.0  # the empty cells hold the median height


@pytest.fixture(scope="module")
def lab_rack() -> np.ndarray:
    return support_template(_points(kitchen_mesh("lab"), 0.01), _rack_top("lab"))


def test_the_lab_rack_is_found_in_the_home_kitchen(lab_rack):
    # The home kitchen's rack is 2 cm narrower, on the other side of the sink, on a counter
    # 4 cm lower, among another sink and faucet.
    home = _points(kitchen_mesh("home"))
    found = find_support(lab_rack, home, _rack_top("lab"))
    assert found.ok, found
    moved = found.X_delta.multiply(_rack_top("lab"))
    assert np.linalg.norm(moved[:2] - _rack_top("home")[:2]) < 0.015
    assert abs(moved[2] - _rack_top("home")[2]) < 0.01
    # the rack looks the same turned half a turn: the smaller turn wins
    assert abs(RotationMatrix(found.X_delta.rotation()).ToRollPitchYaw().yaw_angle()) < 0.05


def test_a_turned_and_shifted_rack_is_found(lab_rack):
    X = RigidTransform(RotationMatrix.MakeZRotation(np.deg2rad(20)), [0.05, -0.3, -0.03])
    lab = X.multiply(_points(kitchen_mesh("lab")).T).T
    found = find_support(lab_rack, lab, _rack_top("lab"))
    assert found.ok
    c = _rack_top("lab")
    assert np.linalg.norm(found.X_delta.multiply(c) - X.multiply(c)) < 0.01
    yaw = RotationMatrix(found.X_delta.rotation()).ToRollPitchYaw().yaw_angle()
    assert abs(abs(yaw) - np.deg2rad(20)) < np.deg2rad(3) or \
        abs(abs(yaw) - np.deg2rad(160)) < np.deg2rad(3)  # the rack is symmetric


def test_a_kitchen_without_a_rack_has_none(lab_rack):
    bare = _points(kitchen_mesh("home", without="rack"))
    found = find_support(lab_rack, bare, _rack_top("lab"))
    assert not found.ok, found


def test_too_few_points_find_nothing():
    assert not find_support(np.zeros((3, 3)), np.zeros((100, 3)), np.zeros(3)).ok


def _policy_setting_down_on_the_lab_rack(tmp_path) -> tuple[dict, object]:
    """A bowl picked on the counter and set down in the lab's rack; the environment cloud
    is the lab kitchen's."""
    import json

    import open3d as o3d
    from pydrake.math import RigidTransform as X

    box = trimesh.creation.box([0.05, 0.05, 0.05])
    box.export(tmp_path / "bowl.obj")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        _points(kitchen_mesh("lab"), 0.01)))
    o3d.io.write_point_cloud(str(tmp_path / "environment.ply"), cloud)
    model = {"sdf": "bowl.obj", "visual": "bowl.obj", "parts": ["bowl.obj"]}
    A, C = X([0.2, -0.4, 0.93]), X([*_rack_top("lab")[:2], 0.95])
    m = lambda T: T.GetAsMatrix4().tolist()  # noqa: E731
    policy = {
        "objects": {"bowl": {"prompt": "a blue bowl", "model": model, "symmetry": "z",
                             "X_WO_model": m(A)}},
        "environment": {**model, "cloud": "environment.ply"},
        "primitives": [
            {"type": "make_contact", "object": "bowl", "start": 0.0, "end": 1.0,
             "parameters": {"X_WO_start": m(A), "contact_set_start": ["environment"],
                            "contact_locations_O": [[0.025, 0, 0.0]]}},
            {"type": "maintain_contact", "object": "bowl", "start": 1.0, "end": 3.0,
             "parameters": {
                 "X_WO_start": m(A), "X_WO_end": m(C),
                 "contact_set_start": ["environment", "hand"],
                 "contact_set_end": ["environment"],
                 "events": [{"time": 1.2, "with": "environment", "contact": False,
                             "reference": "environment", "X_WO": m(A), "X_RO": m(A)},
                            {"time": 2.8, "with": "environment", "contact": True,
                             "reference": "environment", "X_WO": m(C), "X_RO": m(C)}],
                 "waypoints": [{"time": 1.0, "X_WO": m(A)}, {"time": 3.0, "X_WO": m(C)}]}}]}
    (tmp_path / "policy.json").write_text(json.dumps(policy))
    return policy, tmp_path


@pytest.mark.parametrize("kitchen", ["home", "bare"])
def test_the_executor_sets_down_on_the_rack_it_finds_or_does_not_pick_up(tmp_path, kitchen):
    """In the home kitchen the bowl's set-down is carried to the home rack; in one without a
    rack, the bowl's reach fails with a pose_estimation failure that says what is missing."""
    from dataclasses import replace

    from pydrake.math import RigidTransform as X

    from dishwash.manipulation.execution import PolicyExecutor
    from dishwash.manipulation.progress import Progress
    from dishwash.world.fr3 import Q_READY

    policy, root = _policy_setting_down_on_the_lab_rack(tmp_path)
    executor = PolicyExecutor(policy, root, q_home=Q_READY, work_dir=tmp_path / "work")
    context = executor.CreateDefaultContext()
    executor.GetInputPort("fr3.position_measured").FixValue(context, Q_READY)
    executor.GetInputPort("hand.state_measured").FixValue(context, [0.08, 0.0])
    scene = _points(kitchen_mesh("home", without="rack" if kitchen == "bare" else ""))
    p = executor._find_supports(Progress(), 0.0, scene)
    bowl_here = X([0.2, 0.5, 0.89])
    p = replace(p, poses={"bowl": bowl_here}, first={"bowl": bowl_here})
    if kitchen == "bare":
        assert not p.supports and "support1" in p.unsupported
        p = executor._reach(context, p, 0.0, Q_READY)
        assert p.failure.kind == "pose_estimation" and p.failure.step == "make_contact bowl"
        assert "set the bowl down on" in p.failure.message
        return
    assert not p.unsupported
    follow = executor._trajectory(p, executor.primitives[1], bowl_here)
    end = follow[-1].X_WO.translation()
    assert np.linalg.norm(end[:2] - _rack_top("home")[:2]) < 0.015, end
    lower = get_kitchen("lab").counter_height - get_kitchen("home").counter_height
    assert abs(end[2] - (0.95 - lower)) < 0.01, end

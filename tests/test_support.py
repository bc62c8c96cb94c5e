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
    """Points on the mesh over the counter, where the robot's cameras look."""
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, 0.05)
    mesh = trimesh.Trimesh(v, f)
    c = mesh.triangles_center
    mesh = mesh.submesh([np.flatnonzero((c[:, 0] > -0.1) & (c[:, 0] < 0.75)
                                        & (c[:, 2] > 0.6) & (c[:, 2] < 1.4))], append=True)
    p, _ = trimesh.sample.sample_surface_even(mesh, int(mesh.area / spacing ** 2), seed=1)
    return np.asarray(p)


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

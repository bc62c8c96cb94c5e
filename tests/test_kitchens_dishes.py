import numpy as np
import open3d as o3d
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

from dishwash.world.dishes import (
    DISHES,
    SEEN,
    UNSEEN,
    bowl_capacity,
    dirt_points,
    dish_sdf,
    get_dish,
    profile_mesh,
)
from dishwash.world.kitchens import KITCHENS, get_kitchen, kitchen_sdf


def test_home_differs_from_lab():
    lab, home = KITCHENS["lab"], KITCHENS["home"]
    for field in ("counter_height", "sink_size", "sink_depth", "faucet_xy", "faucet_type",
                  "rack_center", "counter_rgb", "counter_texture", "wall_texture"):
        assert getattr(lab, field) != getattr(home, field), field


def test_kitchen_model(kitchen_name):
    k = get_kitchen(kitchen_name)
    plant = MultibodyPlant(0.001)
    Parser(plant).AddModelsFromString(kitchen_sdf(k), "sdf")
    plant.Finalize()
    for body in ("counter", "sink", "faucet", "outlet", "rack", "lever"):
        plant.GetBodyByName(body)
    lever = plant.GetJointByName("lever_joint")
    lo, hi = k.lever_range
    assert lever.position_lower_limits()[0] == pytest.approx(lo)
    assert lever.position_upper_limits()[0] == pytest.approx(hi)
    assert lo < k.lever_off < k.lever_on < hi
    assert lever.default_damping() == pytest.approx(k.lever_damping)
    assert plant.num_actuators() == 1  # the lever's detent torque
    # the outlet hangs over the sink
    (sx, sy), (lx, ly) = k.sink_center, k.sink_size
    out = k.outlet_position
    assert abs(out[0] - sx) < lx / 2 and abs(out[1] - sy) < ly / 2
    assert out[2] > k.counter_height + 0.15


def test_unknown_kitchen_and_dish():
    with pytest.raises(ValueError, match="valid: home, lab"):
        get_kitchen("castle")
    with pytest.raises(ValueError, match="blue_bowl"):
        get_dish("gold_bowl")


def test_seen_and_unseen_sets():
    assert "blue_bowl" in SEEN
    assert {"pink_bowl", "red_bowl"} <= set(UNSEEN)
    assert not set(SEEN) & set(UNSEEN)
    assert {DISHES[k].kind for k in SEEN} == {"bowl", "cup", "fork"}
    assert DISHES["red_bowl"].dirt == "mustard" and DISHES["pink_bowl"].dirt == "ketchup"


@pytest.mark.parametrize("key", sorted(DISHES))
def test_dish_model(key):
    spec = DISHES[key]
    plant = MultibodyPlant(0.001)
    Parser(plant).AddModelsFromString(dish_sdf("d", spec), "sdf")
    plant.Finalize()
    body = plant.GetBodyByName("d")
    assert body.default_mass() == pytest.approx(spec.mass)
    inertia = body.default_rotational_inertia()
    assert inertia.CouldBePhysicallyValid()
    assert np.all(inertia.CalcPrincipalMomentsOfInertia() > 0)
    mesh = profile_mesh(spec)
    assert mesh.is_watertight or spec.kind != "bowl"
    # the visual stands on its base: the lowest point at z = 0
    assert mesh.bounds[0][2] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("key", [k for k, s in DISHES.items() if s.kind in ("bowl", "cup")])
def test_dirt_lies_on_the_inner_wall(key):
    spec = DISHES[key]
    points, normals = dirt_points(spec, seed=3)
    assert len(points) == spec.dirt_count
    mesh = profile_mesh(spec)
    # on the surface of the solid (within half a millimetre), facing inward and up
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices, o3d.core.float32),
                        o3d.core.Tensor(mesh.faces, o3d.core.uint32))
    distance = scene.compute_distance(o3d.core.Tensor(points, o3d.core.float32)).numpy()
    assert np.all(distance < 1e-3)
    radial = points[:, :2] / np.linalg.norm(points[:, :2], axis=1, keepdims=True)
    assert np.all(np.sum(normals[:, :2] * radial, axis=1) < 0)
    assert np.all(normals[:, 2] > 0)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    # the same seed gives the same dirt
    np.testing.assert_array_equal(points, dirt_points(spec, seed=3)[0])
    assert not np.array_equal(points, dirt_points(spec, seed=4)[0])


def test_capacity():
    bowl = DISHES["blue_bowl"]
    assert 2e-4 < bowl_capacity(bowl) < 6e-4  # a few hundred millilitres
    assert bowl_capacity(DISHES["orange_fork"]) == 0.0

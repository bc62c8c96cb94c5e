import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from dishwash.vision.fusion import Cloud
from dishwash.vision.pose import IcpPoseEstimator, PoseEstimate, add_s, estimate_pose, refine
from dishwash.world.dishes import DISHES, profile_mesh


def _model(key="blue_bowl", n=4000, seed=0):
    mesh = profile_mesh(DISHES[key])
    points, _ = __import__("trimesh").sample.sample_surface(mesh, n, seed=seed)
    return Cloud(np.asarray(points), np.full((n, 3), 0.5))


def _observe(model: Cloud, X: RigidTransform, rng, noise=0.0005, view=(-1.0, -0.3, 0.8)):
    """The part of the model a camera in direction `view` sees, posed at X, with noise."""
    p = X.multiply(model.points.T).T
    v = np.asarray(view) / np.linalg.norm(view)
    centre = p.mean(axis=0)
    keep = (p - centre) @ v > -0.01  # the near side
    p = p[keep] + rng.normal(0, noise, (keep.sum(), 3))
    return Cloud(p, np.full_like(p, 0.5))


@pytest.mark.parametrize("key", ["blue_bowl", "yellow_cup", "orange_fork"])
def test_recovers_a_known_transform(key):
    rng = np.random.default_rng(1)
    model = _model(key)
    dense = _model(key, 30000, seed=5).points  # ADD-S against the surface, not one sampling
    X = RigidTransform(RollPitchYaw(0.1, -0.2, 0.8), [0.3, -0.4, 0.95])
    view = (0.0, 0.0, 1.0) if key == "orange_fork" else (-1.0, -0.3, 0.8)  # a fork: from above
    observed = _observe(model, X, rng, view=view)
    est = estimate_pose(model, observed)
    assert not est.tracked and est.ok and est.fitness > 0.8
    assert add_s(dense, est.X_WO, X) < 0.003
    # Tracking from a nearby previous pose after a small motion.
    X2 = RigidTransform(RollPitchYaw(0.12, -0.18, 0.85), [0.32, -0.39, 0.96])
    est2 = estimate_pose(model, _observe(model, X2, rng, view=view), est)
    assert est2.tracked
    assert add_s(dense, est2.X_WO, X2) < 0.003


def test_lost_tracking_restarts_globally():
    rng = np.random.default_rng(2)
    model = _model("yellow_cup")
    far = PoseEstimate(RigidTransform([2.0, 2.0, 2.0]), 0.9, 0.001, True)
    X = RigidTransform(RollPitchYaw(0, 0, 1.0), [0.1, 0.2, 0.9])
    est = estimate_pose(model, _observe(model, X, rng), far)
    dense = _model("yellow_cup", 30000, seed=5).points
    assert not est.tracked and add_s(dense, est.X_WO, X) < 0.003


def test_icp_gives_the_same_pose_every_time():
    # On two threads Open3D's ICP sums in a varying order: the same call differed in the
    # last bits, and a planner downstream made different plans from it.
    rng = np.random.default_rng(3)
    model = _model("blue_bowl", 20000)
    X = RigidTransform(RollPitchYaw(0.05, 0.02, 0.3), [0.3, 0.1, 0.9])
    observed = _observe(model, X, rng, noise=0.002)
    start = RigidTransform([0.3, 0.1, 0.9]).GetAsMatrix4()
    first = refine(model, observed, start)[0]
    for _ in range(15):
        assert np.array_equal(refine(model, observed, start)[0], first)


def test_add_s_ignores_symmetry():
    model = _model("blue_bowl", 30000)
    X = RigidTransform([0.1, 0, 0])
    turned = RigidTransform(RollPitchYaw(0, 0, 1.3), [0.1, 0, 0])
    assert add_s(model.points, turned, X) < 0.0015  # a turned bowl is the same bowl
    assert add_s(model.points, RigidTransform([0.15, 0, 0]), X) > 0.01


def test_too_few_points():
    with pytest.raises(ValueError, match="too few observed points"):
        estimate_pose(_model(), Cloud(np.zeros((3, 3)), np.zeros((3, 3))))


def test_estimator_system_keeps_state():
    model = _model("blue_bowl")
    X = RigidTransform(RollPitchYaw(0, 0, 0.3), [0.2, -0.3, 0.9])
    system = IcpPoseEstimator({"bowl": model}, period=0.1)
    context = system.CreateDefaultContext()
    system.GetInputPort("object_clouds").FixValue(context, {"bowl": _observe(model, X,
                                                                np.random.default_rng(3))})
    from pydrake.systems.analysis import Simulator

    Simulator(system, context).AdvanceTo(0.05)  # the update at t = 0
    poses = system.get_output_port().Eval(context)
    assert add_s(_model("blue_bowl", 30000, 5).points, poses["bowl"].X_WO, X) < 0.003

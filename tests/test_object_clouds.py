import numpy as np

from dishwash.recording.format import CameraInfo
from dishwash.vision.fusion import Cloud, Workspace
from dishwash.vision.object_clouds import ObjectClouds, clusters, object_clouds, split_shared


def _blob(centre, n=200, seed=0):
    p = np.random.default_rng(seed).normal(centre, 0.01, (n, 3))
    return Cloud(p, np.ones((n, 3)))


def test_clusters_and_split_by_last_position():
    lever = _blob([0.58, 0.05, 1.2], 100, 1)
    bowl = _blob([0.2, -0.45, 0.95], 400, 2)
    both = Cloud.concatenate([lever, bowl])
    parts = clusters(both)
    assert [len(p) for p in parts] == [400, 100]  # largest first
    out = split_shared(both, ["bowl", "lever"], {"lever": np.array([0.58, 0.05, 1.2]),
                                                 "bowl": np.array([0.2, -0.45, 0.95])})
    np.testing.assert_allclose(out["lever"].points.mean(axis=0), [0.58, 0.05, 1.2], atol=0.01)
    assert len(out["bowl"]) == 400
    # the bowl moved: it is still found by nearness to where it was
    moved = Cloud.concatenate([lever, _blob([0.3, -0.3, 1.05], 400, 3)])
    out = split_shared(moved, ["bowl", "lever"], {"lever": np.array([0.58, 0.05, 1.2]),
                                                  "bowl": np.array([0.25, -0.4, 1.0])})
    np.testing.assert_allclose(out["bowl"].points.mean(axis=0), [0.3, -0.3, 1.05], atol=0.01)


def _camera():
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    X = np.eye(4)
    X[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down
    X[:3, 3] = [0, 0, 2.0]
    return CameraInfo("cam", 64, 48, K, X)


def test_masked_depth_becomes_object_clouds():
    cam = _camera()
    depth = np.full((48, 64), 1.0, np.float32)  # a floor 1 m below the camera (z = 1)
    mask_green = np.zeros((48, 64), bool)
    mask_green[10:20, 10:20] = True
    masks = {"cam": {"outlet": mask_green, "bowl": np.zeros((48, 64), bool)}}
    out = object_clouds({"cam": depth}, [cam], masks, {"outlet": "green", "bowl": "blue"}, {},
                        Workspace((-5, -5, -5), (5, 5, 5)), voxel=0.0)
    assert len(out["outlet"]) == 100 and len(out["bowl"]) == 0
    np.testing.assert_allclose(out["outlet"].points[:, 2], 1.0)
    system = ObjectClouds([cam], {"outlet": "green"}, period=0.1,
                          static={"environment": _blob([0, 0, 0])})
    context = system.CreateDefaultContext()
    from pydrake.systems.sensors import ImageDepth32F

    image = ImageDepth32F(64, 48)
    image.mutable_data[:, :, 0] = depth
    system.GetInputPort("cam.depth_image").FixValue(context, image)
    system.GetInputPort("masks").FixValue(context, masks)
    clouds = system.get_output_port().Eval(context)
    assert set(clouds) == {"environment", "outlet"} and len(clouds["outlet"]) == 100

"""The eight RGB-D cameras around the sink: D435-like intrinsics, placed per kitchen.

Camera frame C (Drake's convention): +z forward, +x right, +y down. The body frame B of each
sensor coincides with C, so a camera's extrinsic X_WC is its `X_PB` with the world as parent.
"""


import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.schema import Transform
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraConfig

from dishwash.world.kitchens import KitchenSpec

D435_FOCAL = 615.0  # px at 640 x 480 (FACTS.md)


@dataclass
class CameraRig:
    """How many cameras, at which resolution and rate. Intrinsics scale with the width."""

    count: int = 8
    width: int = 640
    height: int = 480
    fps: float = 30.0


def look_at(eye, target) -> RigidTransform:
    """X_WC of a camera at `eye` looking at `target`, image 'up' toward world +z."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, -1.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), eye)


def camera_poses(k: KitchenSpec) -> list[RigidTransform]:
    """Eight views of the sink, the counter, the faucet and the rack: five on an arc in front
    of and beside the counter (one high over the robot), one low at the side, two high on the
    wall looking down into the sink."""
    H = k.counter_height
    sx, sy = k.sink_center
    mid = np.array([sx, sy, H + 0.05])
    sink = np.array([sx, sy, H - 0.05])
    poses = []
    for az, r, h in [(218, 1.2, 0.85), (142, 1.2, 0.85), (252, 1.05, 0.6), (108, 1.05, 0.6),
                     (162, 0.95, 1.45)]:
        a = math.radians(az)
        eye = mid + np.array([r * math.cos(a), r * math.sin(a), h])
        poses.append(look_at(eye, mid))
    poses.append(look_at([sx - 0.35, sy - 0.85, H + 0.5], sink))
    wall_x = k.counter_depth - 0.15
    poses.append(look_at([wall_x, sy + 0.6, H + 0.9], sink))
    poses.append(look_at([wall_x, sy - 0.6, H + 0.9], sink))
    return poses


def camera_configs(k: KitchenSpec, rig: CameraRig) -> list[CameraConfig]:
    """CameraConfigs `camera0`... for the first `rig.count` views."""
    poses = camera_poses(k)
    if not 1 <= rig.count <= len(poses):
        raise ValueError(f"cameras.count must be 1..{len(poses)}, got {rig.count}")
    f = D435_FOCAL * rig.width / 640.0
    configs = []
    for i, X_WC in enumerate(poses[: rig.count]):
        c = CameraConfig()
        c.name = f"camera{i}"
        c.width, c.height, c.fps = rig.width, rig.height, rig.fps
        c.focal = CameraConfig.FocalLength(x=f, y=f)
        # Drake puts pixel (u, v)'s centre at (u + 0.5, v + 0.5): this centre is the usual
        # (w - 1) / 2 in the integer-pixel-centre convention of `intrinsic_matrix` below.
        c.center_x, c.center_y = rig.width / 2, rig.height / 2
        c.clipping_near, c.clipping_far = 0.05, 10.0
        c.z_near, c.z_far = 0.2, 4.0  # D435 minimum range
        c.X_PB = Transform(X_WC)
        c.rgb, c.depth, c.label = True, True, True
        c.renderer_name = "vtk"
        c.background.set(0.85, 0.88, 0.92, 1.0)
        configs.append(c)
    return configs


def intrinsic_matrix(camera) -> np.ndarray:
    """K of a Drake render camera in the usual convention (OpenCV's, and the recordings'):
    pixel (u, v) has its centre at (u, v). Drake's own intrinsics put it at (u + 0.5, v + 0.5);
    deprojecting with them unchanged shifts every point by half a pixel."""
    K = np.array(camera.core().intrinsics().intrinsic_matrix())
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K

"""Point cloud registration (paper step b): deproject each camera's depth with its
intrinsics, transform by its extrinsics into the world frame, fuse, crop to the workspace and
voxel-downsample, keeping colours.

`deproject` and `fuse` are the algorithm (`tsdf_fuse` for many frames of a still scene);
`PointCloudFusion` is the Drake system around them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import trimesh
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from dishwash.recording.format import CameraInfo


@dataclass
class Cloud:
    """Points in the world frame with RGB colours in [0, 1] (N x 3 each)."""

    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __len__(self) -> int:
        return len(self.points)

    def to_open3d(self) -> o3d.geometry.PointCloud:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        pcd.colors = o3d.utility.Vector3dVector(self.colors)
        return pcd

    @staticmethod
    def from_open3d(pcd: o3d.geometry.PointCloud) -> Cloud:
        return Cloud(np.asarray(pcd.points).copy(), np.asarray(pcd.colors).copy())

    @staticmethod
    def concatenate(clouds) -> Cloud:
        clouds = [c for c in clouds if len(c)]
        if not clouds:
            return Cloud()
        return Cloud(np.vstack([c.points for c in clouds]), np.vstack([c.colors for c in clouds]))


@dataclass(frozen=True)
class Workspace:
    """An axis-aligned box in the world frame (m)."""

    lower: tuple[float, float, float] = (-0.6, -1.0, 0.3)
    upper: tuple[float, float, float] = (0.9, 1.0, 2.0)

    def contains(self, points: np.ndarray) -> np.ndarray:
        return np.all((points >= self.lower) & (points <= self.upper), axis=1)


def pixels_W(depth_m: np.ndarray, K: np.ndarray, X_WC: np.ndarray,
             keep: np.ndarray | None = None) -> np.ndarray:
    """The world points p_W = X_WC (z K^-1 [u, v, 1]) of every pixel, row-major (H*W x 3),
    or of the pixels in `keep` only (an H x W boolean image; row-major too): the same
    points as every pixel's with `[keep.ravel()]` after, without the work on the others."""
    v, u = np.nonzero(np.ones(depth_m.shape, bool) if keep is None else keep)
    z = depth_m[v, u].astype(np.float64)
    p_C = np.column_stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z])
    X_WC = np.asarray(X_WC, float)
    return p_C @ X_WC[:3, :3].T + X_WC[:3, 3]


def deproject(depth_m: np.ndarray, K: np.ndarray, X_WC: np.ndarray, rgb: np.ndarray | None = None,
              mask: np.ndarray | None = None, stride: int = 1,
              max_depth: float = 4.0) -> Cloud:
    """Pixels with depth (and in `mask`) as world points: p_W = X_WC (z K^-1 [u, v, 1])."""
    d = depth_m[::stride, ::stride]
    keep = (d > 0) & (d < max_depth) & np.isfinite(d)
    if mask is not None:
        keep &= mask[::stride, ::stride]
    # every stride-th pixel: the intrinsics of the subsampled image
    K_d = np.diag([1.0 / stride, 1.0 / stride, 1.0]) @ np.asarray(K, float)
    p_W = pixels_W(d, K_d, X_WC, keep)
    if rgb is None:
        colors = np.full((len(p_W), 3), 0.5)
    else:
        colors = rgb[::stride, ::stride][keep][:, :3].astype(np.float64) / 255.0
    return Cloud(p_W, colors)


def fuse(views, workspace: Workspace | None = None, voxel: float = 0.005) -> Cloud:
    """Fuses (depth_m, K, X_WC, rgb, mask) views into one world cloud, cropped to the
    workspace and downsampled to one point per `voxel` (colours averaged)."""
    cloud = Cloud.concatenate(deproject(*view) for view in views)
    if workspace is not None and len(cloud):
        keep = workspace.contains(cloud.points)
        cloud = Cloud(cloud.points[keep], cloud.colors[keep])
    if voxel > 0 and len(cloud):
        cloud = Cloud.from_open3d(cloud.to_open3d().voxel_down_sample(voxel))
    return cloud


def _tsdf_volume(views, lower, upper, voxel: float, truncation: float):
    """Open3D's uniform TSDF volume of the views, a cube on the box's lower corner."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    length = float((upper - lower).max())
    volume = o3d.pipelines.integration.UniformTSDFVolume(
        length=length, resolution=int(np.ceil(length / voxel)), sdf_trunc=truncation,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8, origin=lower)
    for depth_m, K, X_WC, rgb in views:
        h, w = depth_m.shape
        intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        image = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb[:, :, :3], dtype=np.uint8)),
            o3d.geometry.Image(np.ascontiguousarray(depth_m, dtype=np.float32)),
            depth_scale=1.0, depth_trunc=4.0, convert_rgb_to_intensity=False)
        volume.integrate(image, intrinsic, np.linalg.inv(np.asarray(X_WC, float)))
    return volume


def tsdf_fuse(views, workspace: Workspace, voxel: float = 0.01,
              truncation: float = 0.03) -> Cloud:
    """Fuses many (depth_m, K, X_WC, rgb) views of a still scene into one cloud through a
    truncated signed distance volume (Open3D): each voxel averages every view's signed
    distance along its ray, so per-pixel depth noise averages out and a view that sees
    through a voxel clears what another put there. Pixels with depth 0 (missing, or masked
    out) are not integrated. The surface points (with the averaged colour) are the result.
    The volume is a cube on the workspace's lower corner (Open3D's scalable volume gives no
    surface in the build this project uses)."""
    volume = _tsdf_volume(views, workspace.lower, workspace.upper, voxel, truncation)
    cloud = Cloud.from_open3d(volume.extract_point_cloud())
    keep = workspace.contains(cloud.points)
    return Cloud(cloud.points[keep], cloud.colors[keep])


def tsdf_surface(views, box: Workspace, voxel: float = 0.005,
                 truncation: float = 0.015) -> trimesh.Trimesh:
    """The surface of the views fused as `tsdf_fuse` fuses them, inside `box`: the
    volume's own triangle mesh (marching cubes), the faces whose centres are in the box.
    Where the cameras see a part of the scene well, this is as close as its voxels: a
    Poisson surface of the fused points is as coarse as its octree over the whole scene
    (round the lab's faucet, depth 8 over the kitchen put 31 % of its vertices more than
    6 mm off the true faucet; this, at 5 mm voxels, 2 %)."""
    volume = _tsdf_volume(views, box.lower, box.upper, voxel, truncation)
    found = volume.extract_triangle_mesh()
    mesh = trimesh.Trimesh(np.asarray(found.vertices), np.asarray(found.triangles), process=True)
    inside = box.contains(mesh.triangles_center)
    if not inside.any():
        return trimesh.Trimesh()
    return mesh.submesh([np.flatnonzero(inside)], append=True)


def depth_image_to_metres(image: ImageDepth32F) -> np.ndarray:
    d = np.array(image.data[:, :, 0], dtype=np.float32)
    d[~np.isfinite(d)] = 0
    return d


class PointCloudFusion(LeafSystem):
    """Fuses the cameras' depth images into one coloured cloud in the world frame.

    .. pydrake_system::

        name: PointCloudFusion
        input_ports:
        - camera0.rgb_image
        - camera0.depth_image
        - ...
        output_ports:
        - cloud

    Depth inputs are `ImageDepth32F` in metres; `cloud` is a `Cloud` (world frame).
    """

    def __init__(self, cameras: list[CameraInfo], workspace: Workspace | None = None,
                 voxel: float = 0.005, stride: int = 1):
        super().__init__()
        self._cameras = cameras
        self._workspace, self._voxel, self._stride = workspace or Workspace(), voxel, stride
        self._rgb, self._depth = {}, {}
        for cam in cameras:
            self._rgb[cam.name] = self.DeclareAbstractInputPort(
                f"{cam.name}.rgb_image", AbstractValue.Make(ImageRgba8U()))
            self._depth[cam.name] = self.DeclareAbstractInputPort(
                f"{cam.name}.depth_image", AbstractValue.Make(ImageDepth32F()))
        self.DeclareAbstractOutputPort("cloud", lambda: AbstractValue.Make(Cloud()), self._calc)

    def _calc(self, context, output) -> None:
        views = []
        for cam in self._cameras:
            depth = depth_image_to_metres(self._depth[cam.name].Eval(context))
            rgb = np.array(self._rgb[cam.name].Eval(context).data)
            views.append((depth, cam.K, cam.X_WC, rgb, None, self._stride))
        output.set_value(fuse(views, self._workspace, self._voxel))

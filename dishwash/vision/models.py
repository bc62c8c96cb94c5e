"""Model construction (paper step d): clouds to meshes that Drake can collide with.

Statistical outlier removal and Poisson surface reconstruction (Open3D), then convex
decomposition (CoACD), written as an OBJ visual mesh, one OBJ per convex part and an SDF
whose collision geometry is those parts (`drake:declare_convex`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import coacd  # noqa: E402,I001  (after open3d, see above)
import numpy as np
import open3d as o3d  # must be imported before coacd (std::bad_cast otherwise)
import trimesh

from dishwash.fileio import atomic_write
from dishwash.vision.fusion import Cloud


def remove_outliers(cloud: Cloud, neighbours: int = 20, std_ratio: float = 2.0) -> Cloud:
    """Open3D's statistical outlier removal."""
    if len(cloud) <= neighbours:
        return cloud
    pcd, _ = cloud.to_open3d().remove_statistical_outlier(neighbours, std_ratio)
    return Cloud.from_open3d(pcd)


def poisson_mesh(cloud: Cloud, depth: int = 8, density_quantile: float = 0.02,
                 normal_radius: float = 0.02, camera_side: np.ndarray | None = None
                 ) -> trimesh.Trimesh:
    """Poisson surface reconstruction, trimmed where the reconstruction had little support
    (the lowest `density_quantile` of vertex densities) and to the cloud's bounding box."""
    if len(cloud) < 50:
        raise ValueError(f"too few points ({len(cloud)}) for a surface")
    pcd = cloud.to_open3d()
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
    if camera_side is not None:
        pcd.orient_normals_towards_camera_location(camera_side)
    else:
        pcd.orient_normals_consistent_tangent_plane(15)
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
    densities = np.asarray(densities)
    mesh.remove_vertices_by_mask(densities < np.quantile(densities, density_quantile))
    box = pcd.get_axis_aligned_bounding_box()
    box = box.scale(1.05, box.get_center())
    mesh = mesh.crop(box)
    mesh.remove_unreferenced_vertices()
    return trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=True)


def convex_parts(mesh: trimesh.Trimesh, threshold: float = 0.08, max_parts: int = 24,
                 seed: int = 0, max_faces: int = 4000) -> list[trimesh.Trimesh]:
    """CoACD's approximate convex decomposition, of the mesh decimated (Open3D quadric
    decimation) to at most `max_faces` triangles: CoACD's time grows fast with the size of
    its input, and a room-sized Poisson mesh has far more triangles than collision needs."""
    coacd.set_log_level("error")
    if len(mesh.faces) > max_faces:
        o3m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                        o3d.utility.Vector3iVector(mesh.faces))
        o3m = o3m.simplify_quadric_decimation(max_faces)
        mesh = trimesh.Trimesh(np.asarray(o3m.vertices), np.asarray(o3m.triangles))
    parts = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces), threshold=threshold,
                            max_convex_hull=max_parts, seed=seed, preprocess_mode="auto")
    return [trimesh.Trimesh(v, f, process=True) for v, f in parts]


@dataclass(frozen=True)
class ModelFiles:
    sdf: Path
    visual: Path
    parts: list[Path]


def write_model(name: str, mesh: trimesh.Trimesh, parts: list[trimesh.Trimesh], out: Path,
                mass: float = 0.3, static: bool = False) -> ModelFiles:
    """OBJ files and an SDF (model `name`, one link) in `out`; collision = the convex parts."""
    out.mkdir(parents=True, exist_ok=True)
    visual = out / f"{name}.obj"
    atomic_write(visual, trimesh.exchange.obj.export_obj(mesh, include_normals=True))
    part_paths = []
    for i, part in enumerate(parts):
        p = out / f"{name}_part{i:02d}.obj"
        atomic_write(p, trimesh.exchange.obj.export_obj(part))
        part_paths.append(p)
    collisions = "".join(
        f'<collision name="part{i}"><geometry><mesh><uri>{p.name}</uri>'
        f"<drake:declare_convex/></mesh></geometry></collision>"
        for i, p in enumerate(part_paths))
    inertia = "" if static else (
        f"<inertial><mass>{mass}</mass><inertia><ixx>1e-3</ixx><iyy>1e-3</iyy><izz>1e-3</izz>"
        "<ixy>0</ixy><ixz>0</ixz><iyz>0</iyz></inertia></inertial>")
    sdf = out / f"{name}.sdf"
    atomic_write(sdf, f"""<?xml version="1.0"?>
<sdf version="1.9" xmlns:drake="http://drake.mit.edu">
<model name="{name}"><static>{str(static).lower()}</static>
  <link name="{name}">{inertia}
    <visual name="visual"><geometry><mesh><uri>{visual.name}</uri></mesh></geometry></visual>
    {collisions}
  </link>
</model>
</sdf>
""")
    return ModelFiles(sdf, visual, part_paths)

"""Model construction (paper step d): clouds to meshes that Drake can collide with.

`ModelBuilder` (the Drake system) gathers the environment cloud from the empty-scene frames
(the prompted objects' points taken out) and each object's cloud from the same frames, where
nothing hides them, and outputs the model clouds that pose estimation and contact detection
use. `build_meshes` turns a model cloud into files: statistical outlier removal and Poisson
surface reconstruction (Open3D), convex decomposition (CoACD), an OBJ visual mesh, one OBJ
per convex part and an SDF whose collision geometry is those parts (`drake:declare_convex`).
Meshes take tens of seconds and nothing in the learning Diagram needs them, so the learning
driver builds them in a worker process while the Diagram tracks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import coacd  # noqa: E402,I001  (after open3d, see above)
import numpy as np
import open3d as o3d  # must be imported before coacd (std::bad_cast otherwise)
import trimesh
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from scipy import sparse
from scipy.spatial import cKDTree

from dishwash.fileio import atomic_write
from dishwash.vision.fusion import Cloud, Workspace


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
    # Quiet: Open3D prints its warnings on stdout, where `--json` output goes. One thread:
    # with more, the same cloud gives a different surface from run to run (measured: the
    # lab's environment came out in 155, 160 or 169 convex parts for one seed), and on
    # this machine's two cores it is no slower.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=depth, n_threads=1)
    densities = np.asarray(densities)
    mesh.remove_vertices_by_mask(densities < np.quantile(densities, density_quantile))
    box = pcd.get_axis_aligned_bounding_box()
    box = box.scale(1.05, box.get_center())
    mesh = mesh.crop(box)
    mesh.remove_unreferenced_vertices()
    return trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=True)


@dataclass(frozen=True)
class Decomposition:
    """CoACD settings. CoACD's time grows with its voxel resolution (`preprocess`), its
    sampling (`resolution`) and its tree search; the defaults below were measured on this
    project's Poisson meshes (`dishwash bench learn` reports the time)."""

    threshold: float = 0.15  # concavity allowed, as a fraction of the bounding-box diagonal
    max_parts: int = 12
    max_faces: int = 1000  # the mesh is decimated (Open3D quadric decimation) to this first
    preprocess: int = 20  # manifold-preprocessing voxel resolution
    resolution: int = 500
    mcts_iterations: int = 20
    smooth: int = 0  # Taubin smoothing passes first (depth noise leaves bumps CoACD would hull)


# An object: coarse is enough for a held dish. The kitchen: fine enough that the sink stays
# open (8 % of the basin's volume filled on the lab kitchen, against 60 % at the object
# settings) for about 10 s.
OBJECT_PARTS = Decomposition()
ENVIRONMENT_PARTS = Decomposition(threshold=0.05, max_parts=64, max_faces=4000, preprocess=50,
                                  resolution=1000)
# The kitchen the robot plans in: finer, so that the faucet's column, its lever's hub and the
# wall behind them stay apart (at the settings above one part spans all three and fills the
# room the hand needs at the lever); about 45 s, once per run.
PLANNING_PARTS = Decomposition(threshold=0.03, max_parts=128, max_faces=6000, preprocess=50,
                               resolution=1000, smooth=10)
# Round the faucet (a box of some 45 cm, decomposed on its own): about 30 s.
FIXTURE_PARTS = Decomposition(threshold=0.04, max_parts=48, max_faces=4000, preprocess=80,
                              resolution=2000, smooth=10)
# Round where a held dish is set down (a box of some 40 cm: the drying rack), decomposed on
# its own: in the whole kitchen's parts the rack's rails (5 cm over its tray) were hulled with
# the tray into slabs that rose 3 cm over the wires on part of it, and the fingers setting a
# fork down on the wires were 20 mm inside them at every grasp (fork seed 3, stop 30); on its
# own, the rack's floor stays at its wires' height (11-15 s).
SUPPORT_PARTS = Decomposition(threshold=0.08, max_parts=16, max_faces=2000, preprocess=50,
                              resolution=1000, smooth=10)


def decimate(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    if len(mesh.faces) <= max_faces:
        return mesh
    o3m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                    o3d.utility.Vector3iVector(mesh.faces))
    o3m = o3m.simplify_quadric_decimation(max_faces)
    return trimesh.Trimesh(np.asarray(o3m.vertices), np.asarray(o3m.triangles))


def umbrella(mesh: trimesh.Trimesh) -> sparse.csr_matrix:
    """The equal-weight Laplacian averaging operator: each vertex to the mean of the
    vertices it shares an edge with (one on none to itself), every row summing to 1. trimesh's own
    (`laplacian_calculation`, 5.2) counts an edge once per face it bounds when it
    normalises but once in all when it averages, so at an edge three or more faces share
    (Poisson meshes cropped and cut have hundreds) a row sums to less than 1, and each pass
    of a filter pulls those vertices toward the origin: on fork seed 6's kitchen (stop 38)
    507 of 105 848 rows summed below 1, ten Taubin passes moved vertices up to 26 cm, and
    a convex part of the faucet's reached 14 cm into the room in front of it."""
    edges = mesh.edges_unique
    n = len(mesh.vertices)
    adjacency = sparse.coo_matrix(
        (np.ones(2 * len(edges)), (edges.ravel(order="F"), edges[:, ::-1].ravel(order="F"))),
        shape=(n, n)).tocsr()
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    alone = degree == 0  # a vertex on no edge stays where it is
    return sparse.diags(1.0 / np.where(alone, 1.0, degree)) @ adjacency + sparse.diags(
        alone.astype(float))


def smoothed(mesh: trimesh.Trimesh, iterations: int) -> trimesh.Trimesh:
    """A copy of the mesh after `iterations` Taubin passes (which even out depth noise
    without shrinking the surface) over `umbrella`."""
    out = mesh.copy()
    trimesh.smoothing.filter_taubin(out, iterations=iterations,
                                    laplacian_operator=umbrella(out))
    return out


def convex_parts(mesh: trimesh.Trimesh, settings: Decomposition = OBJECT_PARTS,
                 seed: int = 0) -> list[trimesh.Trimesh]:
    """CoACD's approximate convex decomposition of the mesh, decimated first: a room-sized
    Poisson mesh has far more triangles than collision needs."""
    coacd.set_log_level("error")
    if settings.smooth:
        mesh = smoothed(mesh, settings.smooth)
    mesh = decimate(mesh, settings.max_faces)
    parts = coacd.run_coacd(
        coacd.Mesh(mesh.vertices, mesh.faces), threshold=settings.threshold,
        max_convex_hull=settings.max_parts, seed=seed, preprocess_mode="auto",
        preprocess_resolution=settings.preprocess, resolution=settings.resolution,
        mcts_iterations=settings.mcts_iterations, mcts_max_depth=2, mcts_nodes=10)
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


@dataclass(frozen=True)
class Model:
    """A model cloud in its own frame O, and where O was (X_WO) in the frames it was built
    from. Object frames are world-aligned with the origin at the bottom centre of the cloud;
    the environment's frame is the world's."""

    name: str
    cloud: Cloud
    X_WO: RigidTransform = field(default_factory=RigidTransform)
    static: bool = False

    def points_W(self) -> np.ndarray:
        return self.X_WO.multiply(self.cloud.points.T).T

    def __deepcopy__(self, memo) -> Model:
        # Immutable: Drake copies abstract values (states, outputs) often, and a copy would
        # drop the cached KD-tree.
        return self

    @cached_property
    def tree_W(self) -> cKDTree:
        """A KD-tree of the points in the world frame (for the static environment)."""
        return cKDTree(self.points_W())


def object_model(name: str, cloud_W: Cloud, voxel: float = 0.0025) -> Model:
    """The object's cloud, outliers removed, in a world-aligned frame at its bottom centre."""
    cloud = remove_outliers(Cloud.from_open3d(cloud_W.to_open3d().voxel_down_sample(voxel)))
    p = cloud.points
    origin = np.array([np.median(p[:, 0]), np.median(p[:, 1]), p[:, 2].min()])
    return Model(name, Cloud(p - origin, cloud.colors), RigidTransform(origin))


def environment_model(scene_W: Cloud, objects_W: list[Cloud], clearance: float = 0.02,
                      voxel: float = 0.01) -> Model:
    """The scene without the prompted objects' points (nor anything within `clearance` of
    them), downsampled and outliers removed, in the world frame."""
    scene = Cloud.from_open3d(scene_W.to_open3d().voxel_down_sample(voxel))
    objects = Cloud.concatenate(objects_W)
    if len(objects) and len(scene):
        d, _ = cKDTree(objects.points).query(scene.points, k=1)
        scene = Cloud(scene.points[d > clearance], scene.colors[d > clearance])
    return Model("environment", remove_outliers(scene), RigidTransform(), static=True)


def trim_unsupported(mesh: trimesh.Trimesh, cloud: Cloud, distance: float) -> trimesh.Trimesh:
    """The mesh without the faces farther than `distance` from every point of the cloud it
    was reconstructed from: Poisson closes the holes where objects were cut out of a scene
    with smooth surfaces that are not there."""
    d, _ = cKDTree(cloud.points).query(mesh.triangles_center, k=1)
    keep = d <= distance
    out = mesh.submesh([np.flatnonzero(keep)], append=True)
    out.remove_unreferenced_vertices()
    return out


def spliced(mesh: trimesh.Trimesh, surface: trimesh.Trimesh, boxes) -> trimesh.Trimesh:
    """The mesh with its faces in the (lower, upper) `boxes` (by their centres) replaced by
    `surface`'s (`tsdf_surface`); the mesh as it is where `surface` has none."""
    if not len(surface.faces):
        return mesh
    outside = np.flatnonzero(~_in_boxes(mesh.triangles_center, boxes))
    kept = mesh.submesh([outside], append=True) if len(outside) else trimesh.Trimesh()
    return trimesh.util.concatenate([kept, surface])


def _in_boxes(points: np.ndarray, boxes) -> np.ndarray:
    """Which points are inside one of the (lower, upper) boxes."""
    mask = np.zeros(len(points), bool)
    for lower, upper in boxes:
        mask |= Workspace(tuple(lower), tuple(upper)).contains(points)
    return mask


def convex_parts_near(mesh: trimesh.Trimesh, boxes, settings: Decomposition,
                      fine: Decomposition, grow: float = 0.0, supports=(),
                      support: Decomposition = SUPPORT_PARTS) -> list[trimesh.Trimesh]:
    """CoACD on the faces inside the (lower, upper) `boxes` at the `fine` settings, on
    those inside each of the `supports` boxes (and not in `boxes`) at the `support`
    settings, each box on its own, and on the rest at `settings`. CoACD scales its mesh to
    a unit box, so its voxels and its concavity allowance grow with the kitchen: decomposed
    on its own, a box round the faucet keeps 1.4 cm gaps (its column, the lever beside it)
    that the whole kitchen's would fill. The fine parts are then grown by `grow` (m; see
    `grown`); the supports' are not (the fingers reach into them)."""
    centres = mesh.triangles_center
    taken = _in_boxes(centres, boxes)
    groups = [(taken, fine, grow)]
    for box in supports:
        faces = _in_boxes(centres, [box]) & ~taken
        groups.append((faces, support, 0.0))
        taken = taken | faces
    groups.append((~taken, settings, 0.0))
    parts = []
    for faces, which, distance in groups:
        if faces.sum() >= 4:
            found = convex_parts(mesh.submesh([np.flatnonzero(faces)], append=True), which)
            parts += [grown(part, distance) for part in found]
    return parts


def grown(part: trimesh.Trimesh, distance: float) -> trimesh.Trimesh:
    """The convex part's Minkowski sum with a ball of radius `distance` (m), as the hull of
    its vertices moved that far along each of an icosphere's 42 directions: every point
    within 0.93 `distance` of the part is inside (the part itself for distance 0)."""
    if distance <= 0:
        return part
    directions = trimesh.creation.icosphere(subdivisions=1).vertices
    moved = (part.vertices[:, None, :] + distance * directions[None]).reshape(-1, 3)
    return trimesh.convex.convex_hull(moved)


def cut_out(mesh: trimesh.Trimesh, points: np.ndarray, distance: float) -> trimesh.Trimesh:
    """The mesh without the faces within `distance` of the points: where an object was
    left out of a scene, the surface reconstruction closes the hole with a guess."""
    if not len(points):
        return mesh
    d, _ = cKDTree(points).query(mesh.triangles_center, k=1, distance_upper_bound=distance)
    out = mesh.submesh([np.flatnonzero(d > distance)], append=True)
    out.remove_unreferenced_vertices()
    return out


def build_meshes(model: Model, out: Path,
                 environment_parts: Decomposition = ENVIRONMENT_PARTS,
                 trim: float = 0.0, fine_boxes=(), keep_out=None,
                 fine_grow: float = 0.0, support_boxes=(),
                 fine_surface: trimesh.Trimesh | None = None) -> ModelFiles:
    """Poisson mesh, CoACD parts and the SDF of one model, written into `out`; for the
    environment, with `trim` > 0, the faces farther than that from its cloud removed
    first, then, with a `fine_surface`, the faces in `fine_boxes` replaced by its faces
    (`tsdf_surface`), then those within `keep_out` = (points, distance) of the points
    removed; the faces in `fine_boxes` ((lower, upper) corners) are decomposed finely on
    their own, their parts grown by `fine_grow` (m), and those in each of the
    `support_boxes` on its own (`convex_parts_near`)."""
    if model.static:
        mesh = poisson_mesh(model.cloud, depth=8, normal_radius=0.03,
                            camera_side=np.array([0.0, 0.0, 3.0]))
        if trim > 0:
            mesh = trim_unsupported(mesh, model.cloud, trim)
        if fine_surface is not None:
            mesh = spliced(mesh, fine_surface, fine_boxes)
        if keep_out is not None:
            mesh = cut_out(mesh, *keep_out)
        parts = (convex_parts_near(mesh, fine_boxes, environment_parts, FIXTURE_PARTS,
                                   fine_grow, supports=support_boxes)
                 if len(fine_boxes) or len(support_boxes)
                 else convex_parts(mesh, environment_parts))
        return write_model(model.name, mesh, parts, out, static=True)
    mesh = poisson_mesh(model.cloud, depth=7, normal_radius=0.01)
    return write_model(model.name, mesh, convex_parts(mesh, OBJECT_PARTS), out)


class ModelBuilder(LeafSystem):
    """Model clouds of the environment and of each prompted object.

    .. pydrake_system::

        name: ModelBuilder
        input_ports:
        - cloud
        - object_clouds
        output_ports:
        - models

    The environment is the fused scene `cloud` of the updates up to `environment_until` (the
    empty-scene frames), without the points of the objects seen there (the lever, the
    outlet: they have models of their own); each object's model is its clouds (W)
    of the updates up to `objects_until`, from the frames where it is seen whole: at least
    `clearance` from the `hand`'s cloud (before the hand reaches it). The first update at or
    after `objects_until` builds the models. `models` is {} before that, then {name: Model} for the
    environment and every object with at least `min_points` points; `missing` names the
    others.
    """

    def __init__(self, objects: list[str], environment_until: float, objects_until: float,
                 period: float, hand: str = "hand", clearance: float = 0.05,
                 min_points: int = 20):
        super().__init__()
        self._objects, self._hand, self._clearance = list(objects), hand, clearance
        self._env_until, self._until = environment_until, max(objects_until, environment_until)
        self._min = min_points
        self._scene = self.DeclareAbstractInputPort("cloud", AbstractValue.Make(Cloud()))
        self._clouds = self.DeclareAbstractInputPort("object_clouds", AbstractValue.Make({}))
        self._state = self.DeclareAbstractState(AbstractValue.Make(
            {"scene": [], "in_scene": [], "objects": {o: [] for o in objects}, "models": {}}))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareAbstractOutputPort(
            "models", lambda: AbstractValue.Make({}),
            lambda context, out: out.set_value(self._value(context)["models"]))

    def _value(self, context) -> dict:
        return context.get_abstract_state(self._state).get_value()

    def missing(self, context) -> list[str]:
        """Objects with too few points for a model (once the models are built)."""
        models = self._value(context)["models"]
        return [o for o in self._objects if models and o not in models]

    def _whole(self, cloud: Cloud, hand: Cloud | None) -> bool:
        if len(cloud) < self._min:
            return False
        if hand is None or len(hand) == 0:
            return True
        d, _ = cKDTree(hand.points).query(cloud.points, k=1)
        return bool(d.min() > self._clearance)

    def _update(self, context, state) -> None:
        old = self._value(context)
        t = context.get_time()
        if old["models"]:
            return
        clouds = self._clouds.Eval(context)
        hand = clouds.get(self._hand)
        seen = {o: [*old["objects"][o], *([clouds[o]] if o in clouds and self._whole(
            clouds[o], hand) else [])] for o in self._objects}
        scene, in_scene = old["scene"], old["in_scene"]
        if t <= self._env_until + 1e-9:
            scene = [*scene, self._scene.Eval(context)]
            in_scene = [*in_scene, *(clouds[o] for o in self._objects if o in clouds)]
        new = {"scene": scene, "in_scene": in_scene, "objects": seen, "models": {}}
        if t >= self._until - 1e-9:
            objects = {o: Cloud.concatenate(c) for o, c in seen.items()}
            models = {o: object_model(o, c) for o, c in objects.items() if len(c) >= self._min}
            models = {o: m for o, m in models.items() if len(m.cloud) >= self._min}
            models["environment"] = environment_model(Cloud.concatenate(scene), in_scene)
            new = {"scene": [], "in_scene": [], "objects": {o: [] for o in self._objects},
                   "models": models}
        state.get_mutable_abstract_state(self._state).set_value(new)

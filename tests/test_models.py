from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from pydrake.geometry import SceneGraph
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

from dishwash.vision.fusion import Cloud, deproject
from dishwash.vision.models import (
    Decomposition,
    convex_parts,
    convex_parts_near,
    cut_out,
    grown,
    poisson_mesh,
    remove_outliers,
    smoothed,
    spliced,
    write_model,
)
from dishwash.world.dishes import DISHES, profile_mesh

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "open3d-rgbd"


def _sphere_cloud(n=3000, r=0.05, seed=0):
    pts, _ = trimesh.sample.sample_surface(trimesh.creation.icosphere(3, r), n, seed=seed)
    return Cloud(np.asarray(pts), np.ones((n, 3)))


def test_outlier_removal():
    cloud = _sphere_cloud()
    rng = np.random.default_rng(0)
    noisy = Cloud.concatenate([cloud, Cloud(rng.uniform(-0.5, 0.5, (40, 3)), np.ones((40, 3)))])
    kept = remove_outliers(noisy)
    assert len(kept) >= 0.95 * len(cloud)
    assert np.linalg.norm(kept.points, axis=1).max() < 0.06  # the strays are gone


def test_poisson_reconstructs_a_sphere():
    mesh = poisson_mesh(_sphere_cloud())
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.percentile(np.abs(r - 0.05), 95) < 0.001
    with pytest.raises(ValueError, match="too few points"):
        poisson_mesh(Cloud(np.zeros((10, 3)), np.zeros((10, 3))))


def test_poisson_gives_the_same_surface_every_time():
    """The same cloud, the same mesh: Open3D's Poisson on several threads does not."""
    pts, _ = trimesh.sample.sample_surface(profile_mesh(DISHES["blue_bowl"]), 20000, seed=1)
    cloud = Cloud(np.asarray(pts), np.ones((len(pts), 3)))
    first, second = poisson_mesh(cloud), poisson_mesh(cloud)
    np.testing.assert_array_equal(first.vertices, second.vertices)
    np.testing.assert_array_equal(first.faces, second.faces)


def test_smoothing_keeps_a_flat_surface_where_it_is_at_edges_three_faces_share():
    """A flat grid 1 m up with fins on some of its edges (three faces on one edge, as a
    cropped Poisson mesh has): a Taubin pass averages points of the plane, so every vertex
    stays in it, and a vertex on no face stays put. Over trimesh's own operator those on
    the fins sank toward the origin."""
    n = 8
    x, y = np.meshgrid(np.linspace(0.4, 0.6, n), np.linspace(0.4, 0.6, n))
    vertices = np.column_stack([x.ravel(), y.ravel(), np.ones(n * n)])
    cells = [i * n + j for i in range(n - 1) for j in range(n - 1)]
    faces = [f for c in cells for f in ([c, c + 1, c + n + 1], [c, c + n + 1, c + n])]
    fins = [[c, c + n + 1, (c + 3 * n) % (n * n)] for c in cells[::5]]  # on the diagonals
    vertices = np.vstack([vertices, [0.5, 0.5, 1.0]])  # and one on no face
    mesh = trimesh.Trimesh(vertices, faces + fins, process=False)
    _, count = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    assert (count == 3).sum() == len(fins)
    out = smoothed(mesh, 10)
    np.testing.assert_allclose(out.vertices[:, 2], 1.0, atol=1e-9)
    np.testing.assert_array_equal(out.vertices[-1], vertices[-1])
    np.testing.assert_array_equal(mesh.vertices, vertices)  # the input is left alone


@pytest.fixture(scope="module")
def bowl_parts():
    mesh = profile_mesh(DISHES["blue_bowl"])
    return mesh, convex_parts(mesh)


def test_convex_decomposition_of_a_bowl(bowl_parts):
    mesh, parts = bowl_parts
    assert 3 <= len(parts) <= 24  # a bowl is not convex: more than one part
    for p in parts:
        assert p.is_convex or p.convex_hull.volume >= p.volume * 0.99
    lo = np.min([p.bounds[0] for p in parts], axis=0)
    hi = np.max([p.bounds[1] for p in parts], axis=0)
    np.testing.assert_allclose(lo, mesh.bounds[0], atol=0.005)
    np.testing.assert_allclose(hi, mesh.bounds[1], atol=0.005)
    # the parts leave the bowl's inside empty (it can hold something)
    inside = np.array([[0, 0, 0.03]])
    assert not any(p.convex_hull.contains(inside)[0] for p in parts)


def test_written_model_loads_in_drake_as_collision_geometry(tmp_path, bowl_parts):
    mesh, parts = bowl_parts
    files = write_model("bowl", mesh, parts, tmp_path / "models")
    plant = MultibodyPlant(0.0)
    scene_graph = SceneGraph()
    plant.RegisterAsSourceForSceneGraph(scene_graph)
    Parser(plant).AddModels(str(files.sdf))
    plant.Finalize()
    body = plant.GetBodyByName("bowl")
    assert len(plant.GetCollisionGeometriesForBody(body)) == len(parts)
    assert len(plant.GetVisualGeometriesForBody(body)) == 1


needs_data = pytest.mark.skipif(not (DATA / "tum").is_dir(),
                                reason=f"{DATA / 'tum'} is absent (shared test data)")


@needs_data
def test_outliers_and_poisson_on_a_real_kinect_frame():
    depth = cv2.imread(str(DATA / "tum" / "depth.png"), cv2.IMREAD_UNCHANGED) / 5000.0
    K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
    cloud = deproject(depth.astype(np.float32), K, np.eye(4), stride=4, max_depth=2.5)
    cloud = Cloud.from_open3d(cloud.to_open3d().voxel_down_sample(0.01))
    kept = remove_outliers(cloud)
    assert 0.8 * len(cloud) < len(kept) < len(cloud)  # real noise: some strays
    mesh = poisson_mesh(kept, depth=7, normal_radius=0.05, camera_side=np.zeros(3))
    assert len(mesh.faces) > 1000
    # the surface passes through the measured points
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices, o3d.core.float32),
                        o3d.core.Tensor(mesh.faces, o3d.core.uint32))
    d = scene.compute_distance(o3d.core.Tensor(kept.points[::20], o3d.core.float32)).numpy()
    assert np.median(d) < 0.01


def _inside_any(parts, p) -> bool:
    from scipy.spatial import ConvexHull

    for part in parts:
        hull = ConvexHull(part.vertices)
        if (hull.equations[:, :3] @ p + hull.equations[:, 3] <= 0).all():
            return True
    return False


def test_a_fine_box_keeps_the_gap_the_whole_kitchen_fills():
    """A counter 1.5 m long with two posts on it 1.4 cm apart (a faucet's column and its
    lever): decomposed whole, the gap between them is in a part; with a box round the posts
    decomposed on its own, it is not."""
    counter = trimesh.creation.box((1.5, 0.6, 0.04))
    counter.apply_translation([0.0, 0.0, -0.02])
    posts = [trimesh.creation.box((0.03, 0.03, 0.2)) for _ in range(2)]
    posts[0].apply_translation([0.0, -0.022, 0.1])
    posts[1].apply_translation([0.0, 0.022, 0.1])
    scene = trimesh.util.concatenate([counter, *posts])
    coarse = Decomposition(threshold=0.1, max_parts=8, max_faces=2000, preprocess=30)
    gap = np.array([0.0, 0.0, 0.12])
    assert _inside_any(convex_parts(scene, coarse), gap)
    near = convex_parts_near(scene, [((-0.1, -0.1, 0.01), (0.1, 0.1, 0.3))], coarse,
                             Decomposition(threshold=0.04, max_parts=8, preprocess=60,
                                           resolution=1000))
    assert not _inside_any(near, gap)
    # the posts' walls are still there (the faces cut off at the box's edge leave the
    # posts open, and open surfaces come out as shells)
    assert _inside_any(near, np.array([0.0, 0.036, 0.12]))
    assert _inside_any(near, np.array([0.0, -0.036, 0.12]))
    assert _inside_any(near, np.array([0.5, 0.0, -0.02]))  # and the counter


def test_the_fine_parts_are_grown_and_the_rest_kept():
    """Grown by 5 mm, a part holds every point within 0.93 of that of it and none beyond
    5 mm; only the parts in the fine box are grown (the faucet, not the counter)."""
    box = trimesh.creation.box((0.04, 0.04, 0.2))
    part = grown(box, 0.005)
    rng = np.random.default_rng(0)
    surface, index = trimesh.sample.sample_surface(box, 500, seed=0)
    outward = surface + box.face_normals[index] * rng.uniform(0.0, 0.93 * 0.005, (500, 1))
    assert all(_inside_any([part], p) for p in outward)
    assert not any(_inside_any([part], p) for p in surface + box.face_normals[index] * 0.0051)
    assert grown(box, 0.0) is box
    counter = trimesh.creation.box((1.0, 0.6, 0.04))
    counter.apply_translation([0.0, 0.0, -0.02])
    post = trimesh.creation.box((0.03, 0.03, 0.2))
    post.apply_translation([0.0, 0.0, 0.1])
    scene = trimesh.util.concatenate([counter, post])
    coarse = Decomposition(threshold=0.1, max_parts=8, max_faces=2000, preprocess=30)
    fine = Decomposition(threshold=0.04, max_parts=8, preprocess=60, resolution=1000)
    boxes = [((-0.1, -0.1, 0.01), (0.1, 0.1, 0.3))]
    plain = convex_parts_near(scene, boxes, coarse, fine)
    thick = convex_parts_near(scene, boxes, coarse, fine, grow=0.005)
    side = np.array([0.0, 0.015 + 0.004, 0.12])  # 4 mm beside the post's wall
    assert not _inside_any(plain, side) and _inside_any(thick, side)
    assert len(plain) == len(thick)
    for a, b in zip(plain, thick, strict=True):  # outside the box: the very same parts
        if not np.all(np.abs(a.vertices.mean(axis=0)) < [0.1, 0.1, 0.3]):
            np.testing.assert_array_equal(a.vertices, b.vertices)


def test_a_fine_surface_replaces_the_faces_in_its_box_and_only_those():
    """Spliced in, the fine surface's faces stand where the mesh's in the box were; the
    mesh's faces outside the box are kept as they are; an empty surface changes nothing."""
    mesh = trimesh.creation.box((1.0, 0.6, 0.04))
    mesh = mesh.subdivide().subdivide()
    box = ((-0.1, -0.1, -0.1), (0.1, 0.1, 0.1))
    surface = trimesh.creation.icosphere(2, 0.05)
    out = spliced(mesh, surface, [box])
    centres = out.triangles_center
    inside = np.all((centres >= box[0]) & (centres <= box[1]), axis=1)
    np.testing.assert_allclose(np.sort(np.linalg.norm(centres[inside], axis=1)),
                               np.sort(np.linalg.norm(surface.triangles_center, axis=1)))
    kept = ~np.all((mesh.triangles_center >= box[0]) & (mesh.triangles_center <= box[1]),
                   axis=1)
    assert (~inside).sum() == kept.sum() and kept.sum() < len(mesh.faces)
    assert spliced(mesh, trimesh.Trimesh(), [box]) is mesh


def test_a_support_box_keeps_the_racks_floor_under_its_rails():
    """A drying rack (a tray with 5 cm rails round it) on a 1.5 m counter: decomposed with
    the whole kitchen, a part hulls the rails with the tray and fills the room over its
    floor where a dish is set down; with a box round it decomposed on its own at the support
    settings, the floor stays the floor, the rails are still there, and the parts in the
    box are not grown (cheaper settings than SUPPORT_PARTS, the same mechanism)."""
    counter = trimesh.creation.box((1.5, 0.6, 0.04))
    counter.apply_translation([0.0, 0.0, -0.02])
    tray = trimesh.creation.box((0.3, 0.3, 0.012))
    tray.apply_translation([0.4, 0.0, 0.006])
    rails = []
    for dx, dy, sx, sy in [(0.15, 0, 0.008, 0.3), (-0.15, 0, 0.008, 0.3),
                           (0, 0.15, 0.3, 0.008), (0, -0.15, 0.3, 0.008)]:
        rail = trimesh.creation.box((sx, sy, 0.05))
        rail.apply_translation([0.4 + dx, dy, 0.012 + 0.025])
        rails.append(rail)
    # in triangles of some 5 cm at most, as a Poisson mesh's (a face is in a box by its centre)
    scene = trimesh.util.concatenate([counter, tray, *rails]).subdivide_to_size(0.05)
    coarse = Decomposition(threshold=0.1, max_parts=8, max_faces=2000, preprocess=30)
    over_floor = np.array([0.42, 0.02, 0.03])  # 18 mm over the tray, inside the rails
    assert _inside_any(convex_parts(scene, coarse), over_floor)
    rack = [(np.array([0.2, -0.2, -0.1]), np.array([0.6, 0.2, 0.15]))]
    support = Decomposition(threshold=0.1, max_parts=8, preprocess=20, mcts_iterations=5)
    near = convex_parts_near(scene, [], coarse, support, grow=0.005, supports=rack,
                             support=support)
    assert not _inside_any(near, over_floor)
    assert _inside_any(near, np.array([0.4, -0.15, 0.04]))  # a rail
    assert _inside_any(near, np.array([-0.5, 0.0, -0.02]))  # the counter beyond the box
    # a face counts in the first box that holds it: in a fixture box over the rack too,
    # the same faces are the fixture's, and grown
    both = convex_parts_near(scene, rack, coarse, support, grow=0.005, supports=rack,
                             support=support)
    assert len(both) == len(near)
    grown_parts = 0
    for a, b in zip(near, both, strict=True):
        if a.vertices.shape != b.vertices.shape or not np.array_equal(a.vertices, b.vertices):
            assert b.volume > a.volume and all(_inside_any([b], v) for v in a.vertices)
            assert np.all(np.abs(a.vertices.mean(axis=0) - [0.4, 0.0, 0.025]) < 0.2)
            grown_parts += 1
    assert grown_parts >= 5  # the tray and the four rails at least


def test_cut_out_removes_the_guessed_surface_where_an_object_was():
    plane = trimesh.creation.box((0.4, 0.4, 0.001)).subdivide().subdivide().subdivide()
    lever = np.array([[0.0, 0.0, 0.0]])
    out = cut_out(plane, lever, 0.05)
    assert np.linalg.norm(out.triangles_center - lever, axis=1).min() > 0.05
    assert len(out.faces) > 0.8 * len(plane.faces)
    assert cut_out(plane, np.zeros((0, 3)), 0.05) is plane

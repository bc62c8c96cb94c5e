"""Two-finger grasps on reconstructed meshes (trimesh primitives stand in for them): every
grasp is antipodal, near the demonstrated contact, reachable along its approach without the
open fingers touching the mesh, and ranked from above first; too wide an object gets none."""

import numpy as np
import open3d as o3d
import pytest
import trimesh
from pydrake.math import RigidTransform, RotationMatrix

from dishwash.manipulation.grasps import (
    ABOVE,
    ANTIPODAL,
    APPROACH,
    FINGER_CLEARANCE,
    MAX_WIDTH,
    PRESS,
    PUSH_FACES,
    Grasp,
    MeshQuery,
    _closed_finger_points,
    _varied,
    antipodal_pair,
    diverse,
    grasps_at,
    pre_grasp,
    push_contacts,
    weight_lever,
)
from dishwash.world.dishes import DISHES, profile_mesh
from dishwash.world.fr3 import HAND_MAX_OPENING

WALL = 0.005  # m: the cup's wall


def _lever() -> trimesh.Trimesh:
    """A lever handle, 18 x 18 x 90 mm, its frame at the bottom centre."""
    mesh = trimesh.creation.box((0.018, 0.018, 0.09))
    mesh.apply_translation([0.0, 0.0, 0.045])
    return mesh


def _cup() -> trimesh.Trimesh:
    """An open cup, 10 cm across and 6 cm high, with a 5 mm wall and base (watertight)."""
    r, h = 0.05, 0.06
    profile = [(0, 0), (r, 0), (r, h), (r - WALL, h), (r - WALL, WALL), (0, WALL)]
    return trimesh.creation.revolve(np.array(profile, float), sections=32)


def _wide_box() -> trimesh.Trimesh:
    mesh = trimesh.creation.box((0.12, 0.12, 0.12))
    mesh.apply_translation([0.0, 0.0, 0.06])
    return mesh


# name -> (mesh, the demonstrated contact location in O)
OBJECTS = {
    "lever": (_lever, (0.009, 0.0, 0.07)),
    "cup": (_cup, (0.05 - WALL / 2, 0.0, 0.06)),
}
X_WO_UPRIGHT = RigidTransform(RotationMatrix.MakeZRotation(0.7), [0.45, -0.2, 0.93])


class _Scene:
    """An independent Open3D scene of a test mesh: all crossings of a line, occupancy."""

    def __init__(self, mesh: trimesh.Trimesh):
        self.mesh = mesh
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                                  o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))

    def crossings(self, origin, direction, length):
        """[(s, unit normal)] of every crossing of origin + s * direction, 0 <= s <= length."""
        rays = np.hstack([origin, direction])[None].astype(np.float32)
        ans = self._scene.list_intersections(o3d.core.Tensor(rays))
        s = ans["t_hit"].numpy().astype(float)
        ids = ans["primitive_ids"].numpy()
        keep = (s >= 0) & (s <= length)
        order = np.argsort(s[keep])
        return list(zip(s[keep][order], self.mesh.face_normals[ids[keep][order]],
                        strict=True))

    def inside(self, points):
        return self._scene.compute_occupancy(
            o3d.core.Tensor(np.asarray(points, np.float32))).numpy() > 0


def _world_approach(X_WO: RigidTransform, g: Grasp) -> np.ndarray:
    return X_WO.rotation().multiply(g.X_OG.rotation()).col(2)


@pytest.fixture(scope="module", params=sorted(OBJECTS))
def grasped(request):
    make, contact = OBJECTS[request.param]
    mesh = make()
    return mesh, np.asarray(contact), grasps_at(mesh, contact, X_WO_UPRIGHT)


def test_there_are_grasps(grasped):
    _, _, grasps = grasped
    assert len(grasps) >= 3


def test_tcp_frames_are_rotations(grasped):
    for g in grasped[2]:
        R = g.X_OG.rotation().matrix()
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-6)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)


def test_grasps_are_antipodal(grasped):
    """The line along the tcp's y axis through the tcp, as wide as the open hand, enters
    and leaves the surface `width` apart, centred on the tcp, square to the fingers."""
    mesh, _, grasps = grasped
    scene = _Scene(mesh)
    for g in grasps:
        y, p = g.X_OG.rotation().col(1), g.X_OG.translation()
        assert 1e-3 < g.width <= HAND_MAX_OPENING
        assert g.width <= MAX_WIDTH + 1e-6
        half = g.opening / 2
        hits = scene.crossings(p - half * y, y, 2 * half)
        assert len(hits) >= 2, g
        (s0, n0), (s1, n1) = hits[0], hits[-1]
        assert s1 - s0 == pytest.approx(g.width, abs=1e-3)
        assert 0.5 * (s0 + s1) == pytest.approx(half, abs=1e-3)  # the tcp is between pads
        assert abs(n0 @ y) >= ANTIPODAL - 1e-6 and abs(n1 @ y) >= ANTIPODAL - 1e-6


def test_grasps_are_near_the_contact(grasped):
    _, contact, grasps = grasped
    for g in grasps:
        assert np.linalg.norm(g.X_OG.translation() - contact) < 0.035


def _pad_points(opening: float) -> np.ndarray:
    """The inner faces of the two open fingers' pads, in the tcp frame (a denser sampling
    than the library's own)."""
    x, z = np.meshgrid(np.linspace(-0.008, 0.008, 5), np.linspace(-0.04, 0.01, 11))
    return np.vstack([np.column_stack([x.ravel(), np.full(x.size, side * (opening / 2 + 1e-3)),
                                       z.ravel()]) for side in (-1, 1)])


def test_open_fingers_slide_in_without_touching(grasped):
    mesh, _, grasps = grasped
    query, scene = MeshQuery(mesh), _Scene(mesh)
    X_OW = X_WO_UPRIGHT.inverse()
    for g in grasps:
        X_WG = X_WO_UPRIGHT.multiply(g.X_OG)
        X_WP = pre_grasp(X_WG)
        pads = _pad_points(g.opening)
        for s in np.linspace(0.0, 1.0, 13):  # from the pre-grasp to the grasp
            p_WT = (1 - s) * X_WP.translation() + s * X_WG.translation()
            X_OT = X_OW.multiply(RigidTransform(X_WG.rotation(), p_WT))
            p_O = X_OT.multiply(pads.T).T
            assert query.distance(p_O).min() > 5e-4, (g, s)
            assert not scene.inside(p_O).any(), (g, s)


def test_first_grasp_approaches_from_above(grasped):
    _, _, grasps = grasped
    assert _world_approach(X_WO_UPRIGHT, grasps[0])[2] < -0.95
    assert grasps[0].score == max(g.score for g in grasps)


def test_first_grasp_from_above_on_a_lying_lever():
    X_WO = RigidTransform(RotationMatrix.MakeXRotation(np.pi / 2), [0.4, 0.0, 0.92])
    grasps = grasps_at(_lever(), OBJECTS["lever"][1], X_WO)
    assert grasps
    assert _world_approach(X_WO, grasps[0])[2] < -0.95


def test_too_wide_box_gets_no_grasp():
    assert grasps_at(_wide_box(), (0.06, 0.0, 0.06), RigidTransform()) == []


def test_a_cylinder_as_wide_as_the_hand_closes_on_is_grasped():
    """5 cm across is within MAX_WIDTH (6.5 cm): the hand closes on the diameter through
    the contact location (antipodal_pair finds it there), and the open fingers clear it."""
    cylinder = trimesh.creation.cylinder(radius=0.025, height=0.12, sections=64)
    cylinder.apply_translation([0.0, 0.0, 0.06])
    assert antipodal_pair(MeshQuery(cylinder), np.array([0.0, 0.0, 0.06]),
                          np.array([1.0, 0.0, 0.0])) is not None
    grasps = grasps_at(cylinder, (0.025, 0.0, 0.06), RigidTransform())
    assert any(abs(g.width - 0.05) < 0.002 for g in grasps)


def test_first_grasps_approach_from_distinct_directions(grasped):
    """Distinct: another approach, or the same one with the wrist on the other side."""
    _, _, grasps = grasped
    first = [g.X_OG.rotation() for g in grasps[:3]]
    for i in range(3):
        for j in range(i):
            assert (first[i].col(2) @ first[j].col(2) < np.cos(np.radians(25.0))
                    or first[i].col(0) @ first[j].col(0) < np.cos(np.radians(25.0)))
    assert diverse(grasps) == grasps  # already in diverse order


def test_both_wrist_sides_are_offered(grasped):
    """The fingers bend toward the tcp's x: the same pinch with the closing axis reversed
    holds the wrist on the other side of the pads, a different grasp."""
    _, _, grasps = grasped
    for g in grasps[:4]:
        R = g.X_OG.rotation()
        assert any(h.X_OG.rotation().col(2) @ R.col(2) > 0.999
                   and h.X_OG.rotation().col(0) @ R.col(0) < -0.999
                   and np.allclose(h.X_OG.translation(), g.X_OG.translation()) for h in grasps)


def _grasp(approach, score: float) -> Grasp:
    z = np.asarray(approach, float) / np.linalg.norm(approach)
    y = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    y /= np.linalg.norm(y)
    R = RotationMatrix(np.column_stack([np.cross(y, z), y, z]))
    return Grasp(RigidTransform(R, np.zeros(3)), 0.01, score)


def test_diverse_puts_distinct_approaches_first():
    down = _grasp([0, 0, -1], 1.0)
    down_twin = _grasp([np.sin(0.1), 0, -np.cos(0.1)], 0.9)  # 6 degrees off
    side = _grasp([1, 0, 0], 0.8)
    side_twin = _grasp([np.cos(0.2), np.sin(0.2), 0], 0.7)  # 11 degrees off
    slant = _grasp([1, 0, -1], 0.6)  # 45 degrees from both
    ordered = diverse([down, down_twin, side, side_twin, slant])
    assert ordered == [down, side, slant, down_twin, side_twin]
    assert diverse([]) == []


@pytest.mark.parametrize("width, opening", [(0.005, 0.055), (0.018, 0.068),
                                            (MAX_WIDTH, HAND_MAX_OPENING)])
def test_opening_leaves_room_but_not_more_than_the_hand(width, opening):
    g = Grasp(RigidTransform(), width, 0.0)
    assert g.opening == pytest.approx(opening)
    assert width < g.opening <= HAND_MAX_OPENING


def test_pre_grasp_backs_off_along_the_approach():
    X_WG = RigidTransform(RotationMatrix.MakeYRotation(np.pi), [0.4, 0.1, 1.0])  # z down
    X_WP = pre_grasp(X_WG)
    np.testing.assert_allclose(X_WP.translation(), [0.4, 0.1, 1.0 + APPROACH], atol=1e-12)
    np.testing.assert_allclose(X_WP.rotation().matrix(), X_WG.rotation().matrix())
    np.testing.assert_allclose(pre_grasp(X_WG, 0.02).translation(), [0.4, 0.1, 1.02],
                               atol=1e-12)


def test_pinch_approach_comes_down_from_above_and_ends_at_the_grasp(grasped):
    """From ABOVE the pre-grasp pose (world up), to it, then down the approach axis."""
    g = grasped[2][0]
    X_WG = X_WO_UPRIGHT.multiply(g.X_OG)
    path = g.approach(X_WG)
    assert g.clear_poses == 2 and len(path) == 4
    np.testing.assert_allclose(path[0].translation(),
                               pre_grasp(X_WG).translation() + [0.0, 0.0, ABOVE], atol=1e-12)
    np.testing.assert_allclose(path[1].GetAsMatrix4(), pre_grasp(X_WG).GetAsMatrix4())
    np.testing.assert_allclose(path[-1].GetAsMatrix4(), X_WG.GetAsMatrix4())
    np.testing.assert_allclose(path[0].rotation().matrix(), X_WG.rotation().matrix())
    for X in path[1:]:  # straight down the approach axis, never turning
        np.testing.assert_allclose(X.rotation().matrix(), X_WG.rotation().matrix())
        off = X_WG.translation() - X.translation()
        np.testing.assert_allclose(off, (off @ X_WG.rotation().col(2)) *
                                   X_WG.rotation().col(2), atol=1e-12)


def test_antipodal_pair_on_the_lever():
    query = MeshQuery(_lever())
    point = np.array([0.003, 0.0, 0.05])
    centre, width, alignment = antipodal_pair(query, point, np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(centre, [0.0, 0.0, 0.05], atol=1e-4)
    assert width == pytest.approx(0.018, abs=1e-4)
    assert alignment == pytest.approx(1.0, abs=1e-4)
    diagonal = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)  # normals 45 degrees off the axis
    assert antipodal_pair(query, point, diagonal) is None
    assert antipodal_pair(query, np.array([0.0, 0.1, 0.05]), np.array([1.0, 0, 0])) is None
    # a hand that opens less than the lever is wide finds no crossing
    assert antipodal_pair(query, point, np.array([1.0, 0, 0]), max_width=0.01) is None


def test_mesh_query_on_the_lever():
    query = MeshQuery(_lever())
    p, n = query.closest(np.array([0.03, 0.0, 0.05]))
    np.testing.assert_allclose(p, [0.009, 0.0, 0.05], atol=1e-6)
    np.testing.assert_allclose(np.abs(n), [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(query.distance(np.array([[0.03, 0, 0.05], [0, 0, 0.12]])),
                               [0.021, 0.03], atol=1e-6)
    hits = query.crossings(np.array([-0.05, 0.0, 0.05]), np.array([1.0, 0.0, 0.0]), 0.1)
    np.testing.assert_allclose([s for s, _ in hits], [0.041, 0.059], atol=1e-5)
    assert query.crossings(np.array([-0.05, 0.0, 0.05]), np.array([1.0, 0, 0]), 0.03) == []


def test_pushes_vary_their_approach_face_and_spot():
    """The demonstrated spot from straight above first; then, of the first dozen, several
    approach directions, every face of the fingers and several spots on the pushed face
    (ranked by score alone, the four faces tie and the one approach nearest straight down
    took a lever's first 26 of 28 tries, cup seed 3 at stop 34), all from above and each
    facing along the push."""
    contact = np.array([0.009, 0.0, 0.08])  # on the +x face, near the top
    pushes = push_contacts(_lever(), contact, RigidTransform(), [-1.0, 0.0, 0.0])
    first = pushes[0]
    np.testing.assert_allclose(first.X_OG.rotation().col(2), [0.0, 0.0, -1.0], atol=1e-9)
    spots = [tuple(np.round(g.X_OG.translation()[1:], 4)) for g in pushes]
    assert spots[0] == tuple(contact[1:])
    dozen = pushes[:12]
    approaches = {tuple(np.round(g.X_OG.rotation().col(2), 3)) for g in dozen}
    assert len(approaches) >= 4
    assert {g.push_face for g in dozen} == set(PUSH_FACES)
    assert len(set(spots[:12])) >= 4
    assert all(g.X_OG.rotation().col(2)[2] < 0.0 for g in dozen)
    assert len(pushes) == 52
    for g in pushes:
        assert g.push and g.opening == 0.0
        np.testing.assert_allclose(g.X_OG.rotation().multiply(np.asarray(g.push_face)),
                                   [-1.0, 0.0, 0.0], atol=1e-9)


def test_varied_goes_round_the_approaches_and_faces_before_repeating_them():
    """Four faces tie at each of three approaches, each approach 0.1 worse than the last:
    by score alone the four faces of the best approach come first; `_varied` takes each
    approach once, then again, and no face twice before every face once."""
    cands = [((k, face, (0, 0)), Grasp(RigidTransform(), 0.0, 1.0 - 0.1 * k, push=True,
                                       push_face=face))
             for k in range(3) for face in PUSH_FACES]
    taken = _varied(cands, 12)
    kinds = [next(kd for kd, g in cands if g is t) for t in taken]
    assert [k for k, _, _ in kinds] == [0, 1, 2] * 4
    assert len({f for _, f, _ in kinds[:4]}) == 4
    assert len({(k, f) for k, f, _ in kinds}) == 12  # each pair once
    assert len(_varied(cands, 5)) == 5
    assert _varied([], 5) == []


def test_a_push_may_use_any_face_of_the_closed_fingers():
    """Front, back or a side: the bent links stand ahead of, behind or beside the push
    (ahead, beside a faucet's column, they meet it). Whichever face, it lands on the
    surface pressing PRESS into it, and the hand comes in backed off against the push."""
    contact = np.array([0.009, 0.0, 0.08])
    d = np.array([-1.0, 0.0, 0.0])
    pushes = push_contacts(_lever(), contact, RigidTransform(), d, limit=400)
    assert {g.push_face for g in pushes} == set(PUSH_FACES)
    fingers = _closed_finger_points()
    for face in PUSH_FACES:
        g = next(g for g in pushes if g.push_face == face)
        p = g.X_OG.multiply(fingers.T).T
        at_pads = np.abs(fingers[:, 2]) < 0.015
        # the face furthest along the push is PRESS past the lever's +x face
        assert float(np.max(p[at_pads] @ d)) == pytest.approx(float(contact @ d) + PRESS,
                                                               abs=1e-6)
        off = g.approach(g.X_OG)[1]
        np.testing.assert_allclose(off.translation() - g.X_OG.translation(),
                                   -(PRESS + 2 * FINGER_CLEARANCE) * d, atol=1e-9)


def test_an_open_mesh_is_pinched_on_its_local_hull():
    """A flat handle reconstructed without its underside (a line into it never comes out):
    closing axes come from the hull round the contact, and the pinch spans the handle."""
    handle = trimesh.creation.box((0.016, 0.12, 0.006))
    handle.apply_translation([0.0, 0.0, 0.003])
    top = handle.submesh([np.flatnonzero(handle.face_normals[:, 2] > -0.5)], append=True)
    assert not top.is_watertight
    grasps = grasps_at(top, [0.0, 0.0, 0.006], RigidTransform(), max_offset=0.02)
    assert grasps
    assert any(abs(g.X_OG.rotation().col(1)[0]) > 0.9 and g.width == pytest.approx(0.016, abs=2e-3)
               for g in grasps)


def _noisy_fork_handle(seed: int = 0) -> trimesh.Trimesh:
    """A 16 mm wide, 4 mm thick handle lying along y on a counter at z = 0, reconstructed
    as depth noise leaves it: its top surface only, jittered by a few millimetres."""
    rng = np.random.default_rng(seed)
    handle = trimesh.creation.box((0.016, 0.12, 0.004)).subdivide().subdivide()
    handle.apply_translation([0.0, 0.0, 0.002])
    top = handle.submesh([np.flatnonzero(handle.face_normals[:, 2] > -0.5)], append=True)
    top.vertices += rng.normal(0.0, 0.002, top.vertices.shape)
    return top


def test_a_flat_handle_is_pinched_from_its_support_across_its_width():
    """A fork lying on the counter (its model 2 cm thick at most above the support): the
    fingers close level across the handle, approach straight from above, and their tips aim
    SUPPORT_PRESS under the counter, the pads' lowest spheres no higher than the handle."""
    from dishwash.manipulation.grasps import PAD_REACH, SUPPORT_PRESS, _finger_points
    mesh = _noisy_fork_handle()
    X_WO = RigidTransform(RotationMatrix.MakeZRotation(0.4), [0.3, -0.4, 0.9])
    grasps = grasps_at(mesh, [0.0, 0.01, 0.004], X_WO, support=0.0)
    assert grasps and all(g.support for g in grasps)
    assert all(g.width < MAX_WIDTH for g in grasps)
    best = grasps[0]
    R = best.X_OG.rotation()
    assert abs(R.col(1)[0]) > 0.98 and abs(R.col(1)[2]) < 1e-9  # level, across the handle
    assert R.col(2)[2] < -0.99  # from above
    assert best.width == pytest.approx(0.016, abs=0.006)
    fingers = best.X_OG.multiply(_finger_points(best.opening).T).T
    assert fingers[:, 2].min() == pytest.approx(-SUPPORT_PRESS, abs=1e-9)
    assert (best.X_OG.translation() + PAD_REACH * R.col(2))[2] < 0.004
    # straight from above, the wrist to either side (a tilted pinch lets the fork turn)
    assert len(grasps) == 2
    assert all(g.X_OG.rotation().col(2)[2] < -1 + 1e-9 for g in grasps)
    assert all(abs(g.X_OG.rotation().col(1)[2]) < 1e-9 for g in grasps)
    assert grasps[0].X_OG.rotation().col(1) @ grasps[1].X_OG.rotation().col(1) < -0.999


def test_a_dish_that_stands_tall_is_grasped_as_before_with_a_support():
    """A support changes nothing for a dish whose model stands higher than FLAT above it."""
    cup = trimesh.creation.cylinder(radius=0.03, height=0.08)
    cup.apply_translation([0, 0, 0.04])
    X_WO = RigidTransform([0.3, -0.4, 0.9])
    plain = grasps_at(cup, [0.03, 0.0, 0.05], X_WO)
    supported = grasps_at(cup, [0.03, 0.0, 0.05], X_WO, support=0.0)
    assert plain and len(plain) == len(supported)
    assert not any(g.support for g in supported)
    for a, b in zip(plain, supported, strict=True):
        np.testing.assert_array_equal(a.X_OG.GetAsMatrix4(), b.X_OG.GetAsMatrix4())


def test_the_weight_lever_is_about_the_closing_line():
    up = np.array([0.0, 0.0, 1.0])
    below = np.array([0.0, 0.0, -0.03])  # hanging straight under the line: no lever
    assert weight_lever(below, [1.0, 0.0, 0.0], up) == pytest.approx(0.0)
    beside = np.array([-0.057, 0.0, -0.03])  # 5.7 cm to the side, square to the line
    assert weight_lever(beside, [0.0, 1.0, 0.0], up) == pytest.approx(0.057)
    assert weight_lever(beside, [1.0, 0.0, 0.0], up) == pytest.approx(0.0)  # along it


def test_a_cup_is_not_pinched_across_its_handle():
    """At the handle (where the demonstrator held the cup), the best pinches close along
    the cup's radius, over its centre of mass, not across the handle's bar 6 cm beside it
    (about which the cup swings down in the hand)."""
    mesh = profile_mesh(DISHES["yellow_cup"])
    grasps = grasps_at(mesh, [0.056, 0.0, 0.06], RigidTransform())
    up = np.array([0.0, 0.0, 1.0])
    levers = [weight_lever(mesh.centroid - g.X_OG.translation(), g.X_OG.rotation().col(1), up)
              for g in grasps]
    assert max(levers[:4]) < 0.01
    assert max(levers) > 0.04  # the pinches across the handle are still offered, after

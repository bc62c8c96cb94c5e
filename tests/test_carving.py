"""The space no camera saw (vision/carving.py), and the parts of it round a lever beside a
column (perception.unseen_near)."""

import numpy as np
import pytest
import trimesh

from dishwash.manipulation.perception import UNSEEN_CLEARANCE, unseen_near
from dishwash.vision.carving import (
    inside_parts,
    median_depth,
    rendered_depth,
    unseen_voxels,
    voxel_parts,
)
from dishwash.world.cameras import look_at

K = np.array([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]])
SHAPE = (120, 160)


def look_at_matrix(eye, target) -> np.ndarray:
    return look_at(eye, target).GetAsMatrix4()


def _surface(mesh: trimesh.Trimesh, n: int = 40000) -> np.ndarray:
    return trimesh.sample.sample_surface_even(mesh, n, seed=0)[0]


def test_rendered_depth_is_the_nearest_surface_and_grows():
    X_WC = look_at_matrix([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    near = trimesh.creation.box([0.001, 0.1, 0.1])
    near.apply_translation([0.8, 0.0, 0.0])
    far = trimesh.creation.box([0.001, 0.4, 0.4])
    far.apply_translation([1.0, 0.0, 0.0])
    depth = rendered_depth(np.vstack([_surface(near), _surface(far)]), K, X_WC, SHAPE)
    assert abs(depth[59, 79] - 0.8) < 0.002  # the near square hides the far one
    assert abs(depth[59, 79 + 30] - 1.0) < 0.002
    assert depth[0, 0] == 0.0  # no surface there
    grown = rendered_depth(_surface(near), K, X_WC, SHAPE, grow=2)
    plain = rendered_depth(_surface(near), K, X_WC, SHAPE)
    assert (grown > 0).sum() > (plain > 0).sum()
    assert abs(grown[grown > 0].min() - 0.8) < 0.002


def test_median_depth_leaves_out_the_frames_without_a_depth():
    a = np.array([[1.0, 0.0], [2.0, 0.0]], np.float32)
    b = np.array([[1.2, 3.0], [0.0, 0.0]], np.float32)
    c = np.array([[5.0, 0.0], [2.2, 0.0]], np.float32)
    np.testing.assert_allclose(median_depth([a, b, c]), [[1.2, 3.0], [2.1, 0.0]], atol=1e-6)


def test_the_space_behind_an_occluder_is_unseen_and_its_parts_cover_it():
    """One camera on the x axis sees a square 0.8 m away in front of a wall at 1.0 m: the
    voxels in front of the square are seen free, those behind it (and behind the wall)
    are not; a pixel that says nothing shows nothing free."""
    X_WC = look_at_matrix([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    depth = np.full(SHAPE, 1.0, np.float32)
    depth[50:70, 70:90] = 0.8  # the square, 10 cm across at 0.8 m
    depth[:, :10] = 0.0  # no depth at the image's left edge
    voxel = 0.01
    unseen = unseen_voxels([(depth, K, X_WC)], [0.6, -0.05, -0.05], [1.1, 0.05, 0.05], voxel)
    z, x, y = unseen.T  # z: along the view
    behind = (np.abs(x) < 0.03) & (np.abs(y) < 0.03) & (z > 0.81) & (z < 0.99)
    assert behind.sum() == 6 * 6 * 18  # the square's shadow, all of it
    assert not ((z < 0.79) & (np.abs(x) < 0.03) & (np.abs(y) < 0.03)).any()  # in front
    assert (z > 1.0).sum() == 10 * 10 * 10  # behind the wall
    parts = voxel_parts(unseen, voxel)
    assert inside_parts(unseen, parts).all()
    assert not inside_parts(np.array([[0.7, 0.0, 0.0]]), parts).any()
    assert sum(p.volume for p in parts) == pytest.approx(len(unseen) * voxel**3)  # no more


def test_unseen_near_a_lever_covers_the_column_its_handle_hides():
    """A handle 14 mm beside a column's face, seen by two cameras on the handle's side:
    the column's face behind the handle is in no view, and the parts of the space no
    camera saw hold it, while the handle's front (where a finger pushes) stays free."""
    column = trimesh.creation.box([0.044, 0.044, 0.3])
    column.apply_translation([0.58, 0.0, 1.05])
    handle = trimesh.creation.box([0.018, 0.018, 0.09])
    handle.apply_translation([0.58, 0.045, 1.15])
    frames = []
    for noise in range(3):
        rng = np.random.default_rng(noise)
        frame = []
        for eye in ([0.0, 1.0, 1.5], [0.2, 1.1, 1.3]):
            X_WC = look_at_matrix(eye, [0.58, 0.03, 1.12])
            depth = rendered_depth(np.vstack([_surface(column, 200000), _surface(handle)]),
                                   K, X_WC, SHAPE)
            depth = np.where(depth > 0, depth + rng.normal(0.0, 0.003, SHAPE), 0.0)
            frame.append((depth.astype(np.float32), K, X_WC))
        frames.append(tuple(frame))
    parts = unseen_near(frames, handle, [column.convex_hull])
    assert parts
    gap = np.array([[0.58 + dx, 0.028, 1.15 + dz] for dx in (-0.005, 0.0, 0.005)
                    for dz in (-0.03, 0.0, 0.03)])  # between the handle and the column
    assert inside_parts(gap, parts).all()
    front = np.array([[0.58, 0.045 + 0.009 + 0.004, 1.15 + dz] for dz in (-0.03, 0.0, 0.03)])
    assert not inside_parts(front + [0.0, UNSEEN_CLEARANCE, 0.0], parts).any()

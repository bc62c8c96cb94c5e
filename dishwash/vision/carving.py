"""The space no camera saw. A view's ray through a pixel shows the space in front of the
surface it met to be free, and says nothing of what lies behind it. Near the faucet's lever
that matters: the face of the column beside the lever's handle is hidden from every camera
by the handle, so it is in no reconstruction, and a finger planned into the gap met the
column (cup seed 1, stop 39). The voxels of a box that no view shows to be free are taken
as occupied (`unseen_voxels`), as convex parts (`voxel_parts`).
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import trimesh

FAR = 1e3  # m, beyond any depth


def _project(points_W: np.ndarray, K: np.ndarray, X_WC: np.ndarray, shape: tuple) -> tuple:
    """(u, v, z, ok): each point's pixel, its depth, and whether it is in front of the
    camera and inside the image of `shape`."""
    X = np.asarray(X_WC, float)
    p_C = (np.asarray(points_W, float) - X[:3, 3]) @ X[:3, :3]
    z = p_C[:, 2]
    ok = z > 1e-6
    u = np.full(len(z), -1)
    v = np.full(len(z), -1)
    u[ok] = np.round(K[0, 0] * p_C[ok, 0] / z[ok] + K[0, 2]).astype(int)
    v[ok] = np.round(K[1, 1] * p_C[ok, 1] / z[ok] + K[1, 2]).astype(int)
    ok &= (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
    return u, v, z, ok


def rendered_depth(points_W: np.ndarray, K: np.ndarray, X_WC: np.ndarray, shape: tuple,
                   grow: int = 0) -> np.ndarray:
    """Each pixel's depth of the nearest of `points_W` (dense samples of a surface) that
    projects into it, 0 where none does; with `grow` > 0, spread to the pixels within
    `grow` of them (the nearest depth in that window)."""
    u, v, z, ok = _project(points_W, K, X_WC, shape)
    depth = np.full(shape, FAR, np.float32)
    np.minimum.at(depth, (v[ok], u[ok]), z[ok].astype(np.float32))
    if grow > 0:
        depth = cv2.erode(depth, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8))
    return np.where(depth < FAR, depth, 0.0).astype(np.float32)


def median_depth(depths: list[np.ndarray]) -> np.ndarray:
    """The per-pixel median of a still camera's depth images over the frames with a depth
    there (0 = none), 0 where no frame has one: the noise of one frame reaching far
    behind a surface would show the space there free."""
    stack = np.stack([np.where(d > 0, d, np.nan) for d in depths]).astype(np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the pixels no frame has a depth at
        m = np.nanmedian(stack, axis=0)
    return np.where(np.isfinite(m), m, 0.0).astype(np.float32)


def unseen_voxels(free_depths: list[tuple], lower, upper, voxel: float) -> np.ndarray:
    """The centres of the voxels of the box [lower, upper] that no view shows to be free.
    Each view is (free_depth, K, X_WC): along each pixel's ray, the space up to free_depth
    is free (0: the pixel says nothing). A voxel is seen free when its centre projects
    into some view's pixel nearer than that pixel's free depth."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    axes = [np.arange(lo + voxel / 2, hi, voxel) for lo, hi in zip(lower, upper, strict=True)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    free = np.zeros(len(centres), bool)
    for depth, K, X_WC in free_depths:
        u, v, z, ok = _project(centres, K, X_WC, depth.shape)
        d = np.zeros(len(z), np.float32)
        d[ok] = depth[v[ok], u[ok]]
        free |= ok & (d > 0) & (z < d)
    return centres[~free]


def voxel_parts(centres: np.ndarray, voxel: float) -> list[trimesh.Trimesh]:
    """Boxes covering exactly the voxels (cubes of side `voxel` at `centres`, on one grid):
    from each voxel not yet covered, in order, the run of voxels along x, widened along y,
    then along z, as far as every voxel it takes is one of them and in no box yet. (Hulls
    of the voxels in a coarser grid's cells span the holes between them: a lever's handle
    among its unseen surroundings was inside them.)"""
    if not len(centres):
        return []
    lowest = centres.min(axis=0)
    ijk = np.round((centres - lowest) / voxel).astype(int)
    left = np.zeros(ijk.max(axis=0) + 1, bool)
    left[tuple(ijk.T)] = True
    n = left.shape
    boxes = []
    for i, j, k in sorted(map(tuple, ijk)):
        if not left[i, j, k]:
            continue
        i1, j1, k1 = i, j, k
        while i1 + 1 < n[0] and left[i1 + 1, j, k]:
            i1 += 1
        while j1 + 1 < n[1] and left[i:i1 + 1, j1 + 1, k].all():
            j1 += 1
        while k1 + 1 < n[2] and left[i:i1 + 1, j:j1 + 1, k1 + 1].all():
            k1 += 1
        left[i:i1 + 1, j:j1 + 1, k:k1 + 1] = False
        lower = lowest + (np.array([i, j, k]) - 0.5) * voxel
        upper = lowest + (np.array([i1, j1, k1]) + 0.5) * voxel
        box = trimesh.creation.box(upper - lower)
        box.apply_translation((lower + upper) / 2)
        boxes.append(box)
    return boxes


def hull_distance(points: np.ndarray, part: trimesh.Trimesh) -> np.ndarray:
    """Each point's distance outside the hull of `part` along the normal of its face the
    point is farthest beyond (at most the true distance; <= 0 inside)."""
    hull = part.convex_hull
    offsets = np.einsum("ij,ij->i", hull.face_normals, hull.triangles[:, 0])
    return np.max(points @ hull.face_normals.T - offsets, axis=1)


def inside_parts(points: np.ndarray, parts: list[trimesh.Trimesh]) -> np.ndarray:
    """Which of the points are inside one of the convex parts (each taken as its hull)."""
    inside = np.zeros(len(points), bool)
    for part in parts:
        inside |= hull_distance(points, part) <= 0
    return inside

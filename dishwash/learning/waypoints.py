"""Key poses of a maintained contact: the demonstrated object trajectory, simplified.

The contact changes alone say where the object must be when it touches or leaves something;
what it does in between (each dirt spot brought under the stream, the wrist flip that pours
the water out) is kept as a few timed key poses. The tracked poses are reduced by
Douglas-Peucker in SE(3): a pose is kept when the straight-line-and-slerp interpolation
between its neighbours misses it by more than the tolerance (position, plus rotation angle
times a lever arm). Holds survive as two key poses at the same place. The tracked poses are
filtered first: positions averaged over a few frames, orientations fitted over a fraction
of a second.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from scipy.spatial.transform import Rotation

from dishwash.recording.script import interpolate

POSITION_TOLERANCE = 0.02  # m
WATER_TOLERANCE = 0.005  # m, while the object is in the stream: where it meets the water
# decides what is washed, at the scale of the stream's splash (a rinse sweeps round a wall)
LEVER_ARM = 0.10  # m: an angle error of 0.1 rad counts as 1 cm
SMOOTHING = 2  # frames each side in the moving average of positions
# s each side over which the tracked orientations are fitted: frame to frame they jitter by
# 1-3 degrees, more than the 5 mm (0.05 rad at the lever arm) kept in the stream, so every
# frame became a key pose and the robot's wrist zigzagged through them
ROTATION_WINDOW = 0.3


def pose_error(a: RigidTransform, b: RigidTransform, symmetric: bool = False) -> float:
    """Position error plus the rotation angle times the lever arm; for an object symmetric
    about its z axis only the tilt of that axis counts (its angle about it is not defined)."""
    if symmetric:
        cos = float(np.dot(a.rotation().col(2), b.rotation().col(2)))
        angle = float(np.arccos(np.clip(cos, -1.0, 1.0)))
    else:
        angle = a.rotation().InvertAndCompose(b.rotation()).ToAngleAxis().angle()
    return float(np.linalg.norm(a.translation() - b.translation()) + LEVER_ARM * angle)


def _smoothed(times, poses: list[RigidTransform], symmetric: bool = False,
              window: float = ROTATION_WINDOW) -> list[RigidTransform]:
    """The tracked poses with their noise filtered: positions averaged over a few frames
    (millimetres of noise), orientations fitted over `window` s either side (degrees of
    noise) by `_rotations_fitted`."""
    p = np.array([X.translation() for X in poses])
    k = SMOOTHING
    rotations = _rotations_fitted(np.asarray(times, float), poses, symmetric, window)
    out = []
    for i, R in enumerate(rotations):
        lo, hi = max(0, i - k), min(len(poses), i + k + 1)
        out.append(RigidTransform(RotationMatrix(R), p[lo:hi].mean(axis=0)))
    return out


def _rotations_fitted(t: np.ndarray, poses: list[RigidTransform], symmetric: bool,
                      window: float) -> list[np.ndarray]:
    """Each orientation replaced by a local quadratic fit in time over the frames within
    `window` s (linear or constant where fewer frames are there): of the rotation vectors
    from it to its neighbours (a turn keeps its pace; a plain average would cut its
    corners), or for an object symmetric about its z axis, of that axis alone (the angle
    about it is not defined, and is kept)."""
    R = np.array([X.rotation().matrix() for X in poses])
    out = []
    for i in range(len(R)):
        near = np.flatnonzero(np.abs(t - t[i]) <= window + 1e-9)
        tau = t[near] - t[i]
        degree = min(2, len(near) - 1)
        if symmetric:
            fit = np.polynomial.polynomial.polyfit(tau, R[near][:, :, 2], degree)[0]
            out.append(_tilted(R[i], fit / np.linalg.norm(fit)))
        else:
            rotvecs = Rotation.from_matrix(R[i].T @ R[near]).as_rotvec()
            fit = np.polynomial.polynomial.polyfit(tau, rotvecs, degree)[0]
            out.append(R[i] @ Rotation.from_rotvec(fit).as_matrix())
    return out


def _tilted(R: np.ndarray, z: np.ndarray) -> np.ndarray:
    """R turned by the smallest rotation that takes its z axis onto the unit vector z."""
    a = R[:, 2]
    axis = np.cross(a, z)
    s, c = np.linalg.norm(axis), float(np.dot(a, z))
    if s < 1e-12:
        return R
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix() @ R


def key_poses(times, poses: list[RigidTransform], tolerance=POSITION_TOLERANCE,
              symmetric: bool = False) -> list[int]:
    """Indices of the key poses (always the first and the last). `tolerance`: one for all
    poses, or one per pose (the pose between two key poses must lie within its own)."""
    n = len(poses)
    if n <= 2:
        return list(range(n))
    t = np.asarray(times, float)
    tol = np.broadcast_to(np.asarray(tolerance, float), (n,))
    keep = {0, n - 1}
    stack = [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        span = max(t[j] - t[i], 1e-9)
        excess = [pose_error(interpolate(poses[i], poses[j], (t[k] - t[i]) / span), poses[k],
                             symmetric) - tol[k]
                  for k in range(i + 1, j)]
        k = int(np.argmax(excess)) + i + 1
        if excess[k - i - 1] > 0:
            keep.add(k)
            stack += [(i, k), (k, j)]
    return sorted(keep)


def waypoints(times, poses: list[RigidTransform], start: float, end: float,
              tolerance: float = POSITION_TOLERANCE, symmetric: bool = False,
              in_water: tuple = ()) -> list[tuple[float, RigidTransform]]:
    """The timed key poses of the tracked trajectory between `start` and `end`; within the
    spans `in_water` ((from, to) times) to `WATER_TOLERANCE`."""
    t = np.asarray(times, float)
    inside = np.flatnonzero((t >= start - 1e-9) & (t <= end + 1e-9))
    if len(inside) == 0:
        return []
    sel = [poses[i] for i in inside]
    smooth = _smoothed(t[inside], sel, symmetric)
    tol = np.full(len(inside), float(tolerance))
    for a, b in in_water:
        tol[(t[inside] >= a) & (t[inside] <= b)] = min(tolerance, WATER_TOLERANCE)
    return [(float(t[inside[k]]), smooth[k]) for k in key_poses(t[inside], smooth, tol,
                                                                   symmetric)]

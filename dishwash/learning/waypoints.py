"""Key poses of a maintained contact: the demonstrated object trajectory, simplified.

The contact changes alone say where the object must be when it touches or leaves something;
what it does in between (each dirt spot brought under the stream, the wrist flip that pours
the water out) is kept as a few timed key poses. The tracked poses are reduced by
Douglas-Peucker in SE(3): a pose is kept when the straight-line-and-slerp interpolation
between its neighbours misses it by more than the tolerance (position, plus rotation angle
times a lever arm). Holds survive as two key poses at the same place.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform

from dishwash.recording.script import interpolate

POSITION_TOLERANCE = 0.02  # m
WATER_TOLERANCE = 0.005  # m, while the object is in the stream: where it meets the water
# decides what is washed, at the scale of the stream's splash (a rinse sweeps round a wall)
LEVER_ARM = 0.10  # m: an angle error of 0.1 rad counts as 1 cm
SMOOTHING = 2  # frames each side in the moving average of positions


def pose_error(a: RigidTransform, b: RigidTransform, symmetric: bool = False) -> float:
    """Position error plus the rotation angle times the lever arm; for an object symmetric
    about its z axis only the tilt of that axis counts (its angle about it is not defined)."""
    if symmetric:
        cos = float(np.dot(a.rotation().col(2), b.rotation().col(2)))
        angle = float(np.arccos(np.clip(cos, -1.0, 1.0)))
    else:
        angle = a.rotation().InvertAndCompose(b.rotation()).ToAngleAxis().angle()
    return float(np.linalg.norm(a.translation() - b.translation()) + LEVER_ARM * angle)


def _smoothed(poses: list[RigidTransform]) -> list[RigidTransform]:
    """Positions averaged over a few frames (the tracked poses carry millimetres of noise)."""
    p = np.array([X.translation() for X in poses])
    k = SMOOTHING
    out = []
    for i, X in enumerate(poses):
        lo, hi = max(0, i - k), min(len(poses), i + k + 1)
        out.append(RigidTransform(X.rotation(), p[lo:hi].mean(axis=0)))
    return out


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
    smooth = _smoothed(sel)
    tol = np.full(len(inside), float(tolerance))
    for a, b in in_water:
        tol[(t[inside] >= a) & (t[inside] <= b)] = min(tolerance, WATER_TOLERANCE)
    return [(float(t[inside[k]]), smooth[k]) for k in key_poses(t[inside], smooth, tol,
                                                                   symmetric)]

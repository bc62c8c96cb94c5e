"""Key poses of a maintained contact (learning/waypoints.py)."""

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from dishwash.learning.waypoints import key_poses, pose_error, waypoints


def _line_then_turn():
    """1 s straight along x, a 1 s hold, then 1 s turning 90 degrees about y in place."""
    times, poses = [], []
    for k in range(31):
        t = k / 10
        if t <= 1.0:
            X = RigidTransform([0.3 * t, 0.0, 1.0])
        elif t <= 2.0:
            X = RigidTransform([0.3, 0.0, 1.0])
        else:
            X = RigidTransform(RotationMatrix.MakeYRotation(np.pi / 2 * (t - 2.0)),
                               [0.3, 0.0, 1.0])
        times.append(t)
        poses.append(X)
    return times, poses


def test_a_line_a_hold_and_a_turn_keep_their_corners_only():
    times, poses = _line_then_turn()
    keep = key_poses(times, poses)
    assert keep[0] == 0 and keep[-1] == len(poses) - 1
    kept_times = [times[k] for k in keep]
    # the corners of the motion survive; the straight stretches in between do not
    assert any(abs(t - 1.0) < 0.11 for t in kept_times)
    assert any(abs(t - 2.0) < 0.11 for t in kept_times)
    assert len(keep) < 10


def test_interpolating_the_key_poses_stays_within_the_tolerance():
    times, poses = _line_then_turn()
    out = waypoints(times, poses, 0.0, 3.0, tolerance=0.02)
    from dishwash.recording.script import interpolate
    t_key = [t for t, _ in out]
    for t, X in zip(times, poses, strict=True):
        j = min(int(np.searchsorted(t_key, t, side="right")) - 1, len(out) - 2)
        (t0, A), (t1, B) = out[j], out[j + 1]
        s = (t - t0) / (t1 - t0)
        # the tolerance, plus what the positions' 5-frame average rounds off a sharp corner
        assert pose_error(interpolate(A, B, s), X) < 0.02 + 0.015


def test_symmetric_objects_ignore_the_angle_about_their_axis():
    a = RigidTransform([0, 0, 1])
    b = RigidTransform(RotationMatrix.MakeZRotation(1.0), [0, 0, 1])
    assert pose_error(a, b) > 0.09
    assert pose_error(a, b, symmetric=True) < 1e-9


def test_waypoints_inside_the_window_only():
    times, poses = _line_then_turn()
    out = waypoints(times, poses, 0.5, 1.5)
    assert out[0][0] == 0.5 and out[-1][0] == 1.5
    assert waypoints(times, poses, 5.0, 6.0) == []

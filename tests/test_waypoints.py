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


def _worst_miss(times, poses, out, since: float = 0.0) -> float:
    """How far the key poses' interpolation passes from the trajectory from time `since`,
    at its worst (m)."""
    from dishwash.recording.script import interpolate
    t_key = [t for t, _ in out]
    worst = 0.0
    for t, X in zip(times, poses, strict=True):
        if t < since:
            continue
        j = min(int(np.searchsorted(t_key, t, side="right")) - 1, len(out) - 2)
        (t0, A), (t1, B) = out[j], out[j + 1]
        worst = max(worst, pose_error(interpolate(A, B, (t - t0) / (t1 - t0)), X))
    return worst


def test_interpolating_the_key_poses_stays_within_the_tolerance():
    times, poses = _line_then_turn()
    out = waypoints(times, poses, 0.0, 3.0, tolerance=0.02)
    # the tolerance, plus what the positions' 5-frame average rounds off a sharp corner
    assert _worst_miss(times, poses, out) < 0.02 + 0.015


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


def test_in_the_water_the_key_poses_follow_closer():
    """A rinse: the dish's centre runs round a 5 cm circle under the stream in 10 s. Kept to
    2 cm it becomes a square whose sides pass 2 cm inside the circle (the stream would miss
    the wall there); while in the water, to 5 mm."""
    times = np.arange(0, 10.01, 1 / 15)
    poses = [RigidTransform([0.05 * np.cos(0.2 * np.pi * t), 0.05 * np.sin(0.2 * np.pi * t),
                             1.0]) for t in times]
    coarse = waypoints(times, poses, 0.0, 10.0)
    fine = waypoints(times, poses, 0.0, 10.0, in_water=[(2.0, 10.0)])
    assert _worst_miss(times, poses, coarse, since=2.0) > 0.01
    assert _worst_miss(times, poses, fine, since=2.0) < 0.006
    assert len(fine) > len(coarse)
    # before the water, the coarse tolerance still
    assert sum(t < 2.0 for t, _ in fine) == sum(t < 2.0 for t, _ in coarse)


def _tilting_with_jitter(seed: int = 0, spin_noise: float = 0.0):
    """4 s of a dish whose axis precesses round a 30 degree cone at 0.25 turns a second (a
    rinse sweeping its wall), tracked at 15 fps with 2 degrees of orientation noise (and
    `spin_noise` rad about its own axis, as ICP leaves a bowl's)."""
    rng = np.random.default_rng(seed)
    times = np.arange(0, 4.0 + 1e-9, 1 / 15)
    truth, tracked = [], []
    for t in times:
        R = (RotationMatrix.MakeZRotation(0.5 * np.pi * t)
             .multiply(RotationMatrix.MakeXRotation(np.radians(30))))
        truth.append(RigidTransform(R, [0.3, 0.0, 1.0]))
        noise = RotationMatrix(_rotvec(rng.normal(0, np.radians(2.0 / 3 ** 0.5), 3)))
        spin = RotationMatrix.MakeZRotation(rng.normal(0, spin_noise))
        tracked.append(RigidTransform(R.multiply(noise).multiply(spin), [0.3, 0.0, 1.0]))
    return times, truth, tracked


def _rotvec(v):
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec(v).as_matrix()


def _angle(a: RigidTransform, b: RigidTransform, symmetric: bool) -> float:
    if symmetric:
        return float(np.arccos(np.clip(a.rotation().col(2) @ b.rotation().col(2), -1, 1)))
    return a.rotation().InvertAndCompose(b.rotation()).ToAngleAxis().angle()


def test_the_tracked_orientations_jitter_is_fitted_away_and_a_steady_turn_kept():
    """Frame to frame the tracked orientation jitters by degrees, more than the stream's 5 mm
    tolerance allows (0.05 rad at the lever arm): every frame became a key pose, and the
    robot's wrist zigzagged through them. Fitted over 0.3 s either side, the orientations
    lie nearer the truth (a steady turn is not cut short), and fewer key poses follow it."""
    from dishwash.learning.waypoints import _smoothed
    for symmetric, spin in ((False, 0.0), (True, 0.5)):
        times, truth, tracked = _tilting_with_jitter(spin_noise=spin)
        fitted = _smoothed(times, tracked, symmetric)
        raw = np.median([_angle(a, b, symmetric) for a, b in zip(tracked, truth, strict=True)])
        err = [_angle(a, b, symmetric) for a, b in zip(fitted, truth, strict=True)]
        assert np.median(err) < 0.65 * raw, (symmetric, np.degrees([np.median(err), raw]))
        assert max(err) < np.radians(2.0)
        if symmetric:  # the angle about the axis is the tracker's, untouched
            for a, b in zip(fitted, tracked, strict=True):
                x = a.rotation().col(0)
                assert abs(x @ b.rotation().col(2)) < np.sin(np.radians(3))
        water = [(0.0, 4.0)]
        jittery = waypoints(times, tracked, 0.0, 4.0, symmetric=symmetric, in_water=water)
        assert len(jittery) < len(times)
        # the same call without the fit: what the policy had before
        from dishwash.learning import waypoints as module
        unfitted = module.key_poses(times, tracked, module.WATER_TOLERANCE, symmetric)
        assert len(jittery) < 0.6 * len(unfitted), (len(jittery), len(unfitted))

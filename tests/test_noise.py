import numpy as np
import pytest

from dishwash.recording.format import CameraInfo
from dishwash.recording.noise import PROFILES, calibrated, get_profile, noisy_depth, noisy_rgb

REAL = PROFILES["realistic"]
CLEAN = PROFILES["clean"]


def test_depth_noise_grows_with_depth_squared():
    rng = np.random.default_rng(0)
    rgb = np.full((200, 200, 3), 128, np.uint8)
    sigmas = []
    for z in (1.0, 2.0):
        depth = np.full((200, 200), int(z * 1000), np.uint16)
        out = noisy_depth(depth, rgb, rng, REAL).astype(float) / 1000
        sigmas.append(out[out > 0].std())
    assert sigmas[1] == pytest.approx(0.04, rel=0.1)  # 2 % at 2 m (FACTS.md)
    assert sigmas[1] / sigmas[0] == pytest.approx(4.0, rel=0.15)


def test_holes_at_edges_dark_surfaces_and_close_range():
    rng = np.random.default_rng(1)
    depth = np.full((100, 100), 1500, np.uint16)
    depth[:, 50:] = 800  # a depth edge at column 50
    depth[:10, :10] = 150  # closer than the D435's minimum range
    rgb = np.full((100, 100, 3), 150, np.uint8)
    rgb[80:, 80:] = 5  # dark
    out = noisy_depth(depth, rgb, rng, REAL)
    assert (out[:, 49:51] == 0).mean() > 0.5
    assert (out[:10, :10] == 0).all()
    assert (out[80:, 80:] == 0).mean() > 0.15
    assert (out[20:70, 10:40] == 0).mean() < 0.02
    # clean keeps everything but what is out of range
    clean = noisy_depth(depth, rgb, rng, CLEAN)
    np.testing.assert_array_equal(clean[20:, :], depth[20:, :])


def test_rgb_noise_is_small():
    rng = np.random.default_rng(2)
    rgb = np.full((50, 50, 3), 100, np.uint8)
    out = noisy_rgb(rgb, rng, REAL)
    assert 1.5 < out.astype(float).std() < 4
    assert noisy_rgb(rgb, rng, CLEAN) is rgb


def test_calibration_error_is_small_but_there():
    rng = np.random.default_rng(3)
    cam = CameraInfo("c", 640, 480, np.array([[615.0, 0, 319.5], [0, 615, 239.5], [0, 0, 1]]),
                     np.eye(4))
    off = calibrated(cam, rng, REAL)
    assert 0 < np.linalg.norm(off.X_WC[:3, 3]) < 0.015
    angle = np.degrees(np.arccos((np.trace(off.X_WC[:3, :3]) - 1) / 2))
    assert 0 < angle < 1.5
    assert off.K[0, 0] == off.K[1, 1] != 615.0
    assert calibrated(cam, rng, CLEAN) is cam


def test_unknown_profile():
    with pytest.raises(ValueError, match="valid: clean, realistic"):
        get_profile("fuzzy")

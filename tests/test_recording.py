"""The recording format: writer/reader round trip, every rejection names its file, and the
paper's and BOP's layouts."""

import json
import re
import shutil

import cv2
import numpy as np
import pytest

from dishwash.cli import main
from dishwash.recording.format import CameraInfo, RecordingError, RecordingMeta
from dishwash.recording.reader import open_recording
from dishwash.recording.writer import RecordingWriter

W, H = 32, 24


def _camera(name, x=0.0):
    K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    X = np.eye(4)
    X[:3, 3] = [x, 0.1, 1.5]
    X[:3, :3] = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    return CameraInfo(name, W, H, K, X, 0.001)


def _frames(n, rng):
    return [{c: (rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                 rng.integers(0, 65535, (H, W), dtype=np.uint16)) for c in ("cam_a", "cam_b")}
            for _ in range(n)]


@pytest.fixture
def recording(tmp_path):
    rng = np.random.default_rng(0)
    cams = [_camera("cam_a"), _camera("cam_b", 0.5)]
    frames = _frames(4, rng)
    out = tmp_path / "rec"
    with RecordingWriter(out, cams) as w:
        for f in frames:
            w.frame(f)
        w.finish(RecordingMeta(30.0, 4, [i / 30 for i in range(4)], {"bowl": "a blue bowl"},
                               (0, 1)))
    return out, cams, frames


def test_round_trip_is_bit_exact(recording):
    out, cams, frames = recording
    rec = open_recording(out)
    assert rec.camera_names == ["cam_a", "cam_b"]
    for cam in cams:
        got = rec.camera(cam.name)
        np.testing.assert_array_equal(got.K, cam.K)
        np.testing.assert_array_equal(got.X_WC, cam.X_WC)
        assert got.depth_unit == cam.depth_unit
    for i, frame in enumerate(rec.frames()):
        for c in ("cam_a", "cam_b"):
            np.testing.assert_array_equal(frame.rgb[c], frames[i][c][0])
            raw = cv2.imread(str(out / c / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
            np.testing.assert_array_equal(raw, frames[i][c][1])
            np.testing.assert_allclose(frame.depth[c], frames[i][c][1] * 0.001, rtol=1e-6)
    assert rec.meta.prompts == {"bowl": "a blue bowl"}
    assert rec.meta.empty_frames == (0, 1)
    assert rec.verify() == 16


def test_nothing_half_written(tmp_path):
    out = tmp_path / "rec"
    with pytest.raises(RuntimeError), RecordingWriter(out, [_camera("cam_a")]) as w:
        w.frame(_frames(1, np.random.default_rng(0))[0])
        raise RuntimeError("interrupted")
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def _corrupt(path, how):
    if how == "text":
        path.write_bytes(b"this is not an image")
    elif how == "truncated":
        path.write_bytes(path.read_bytes()[:60])


@pytest.mark.parametrize("damage, expect", [
    (lambda r: (r / "calibration.json").unlink(), "calibration.json: missing"),
    (lambda r: (r / "calibration.json").write_text("{]"), "calibration.json: not valid JSON"),
    (lambda r: (r / "calibration.json").write_text('{"cameras": [{"name": "cam_a"}]}'),
     "calibration.json: camera entry missing field 'width'"),
    (lambda r: (r / "meta.json").unlink(), "meta.json: missing"),
    (lambda r: shutil.rmtree(r / "cam_b" / "rgb"), "cam_b/rgb: missing"),
    (lambda r: [p.unlink() for p in (r / "cam_b" / "rgb").iterdir()] and
     [p.unlink() for p in (r / "cam_b" / "depth").iterdir()], "cam_b/rgb: camera 'cam_b' has no"),
    (lambda r: (r / "cam_a" / "depth" / "000003.png").unlink(), "cam_a: 4 rgb frames but 3"),
    (lambda r: [(r / "cam_a" / k / "000003.png").unlink() for k in ("rgb", "depth")],
     "cam_a: 3 frames"),
])
def test_reader_rejects_with_the_file_named(recording, damage, expect):
    out, _, _ = recording
    damage(out)
    with pytest.raises(RecordingError, match=re.escape(expect)):
        open_recording(out)


@pytest.mark.parametrize("damage, expect", [
    (lambda p: _corrupt(p, "text"), "cam_b/depth/000002.png: not a PNG"),
    (lambda p: _corrupt(p, "truncated"), "cam_b/depth/000002.png: not a PNG"),
    (lambda p: cv2.imwrite(str(p), np.zeros((H, W), np.uint8)),
     "cam_b/depth/000002.png: depth must be a single-channel 16-bit PNG"),
    (lambda p: cv2.imwrite(str(p), np.zeros((H + 2, W), np.uint16)),
     "cam_b/depth/000002.png: 32x26 image, calibration says 32x24"),
])
def test_bad_frames_found_when_read_and_by_verify(recording, damage, expect, capsys):
    out, _, _ = recording
    damage(out / "cam_b" / "depth" / "000002.png")
    rec = open_recording(out)
    rec.frame(1)  # the good frames still read
    with pytest.raises(RecordingError, match=expect):
        rec.frame(2)
    with pytest.raises(RecordingError, match=expect):
        rec.verify()
    assert main(["inspect", str(out), "--verify"]) == 2
    assert expect in capsys.readouterr().err


def test_inspect(recording, capsys):
    out, _, _ = recording
    assert main(["inspect", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 4 and info["fps"] == 30.0
    assert info["duration_s"] == pytest.approx(4 / 30)
    assert [c["name"] for c in info["cameras"]] == ["cam_a", "cam_b"]
    assert info["prompts"] == {"bowl": "a blue bowl"}


def _write_pngs(folder, frames, kind):
    folder.mkdir(parents=True)
    for i, f in enumerate(frames):
        image = cv2.cvtColor(f[0], cv2.COLOR_RGB2BGR) if kind == "rgb" else f[1]
        cv2.imwrite(str(folder / f"{i:06d}.png"), image)


def test_paper_layout(tmp_path):
    rng = np.random.default_rng(1)
    frames = _frames(3, rng)
    serials = {"cam_a": "f1230045", "cam_b": "f1230046"}
    intr, extr = {}, {}
    for key, serial in serials.items():
        cam = _camera(key, 0.3 if key == "cam_b" else 0.0)
        intr[serial] = cam.K.tolist()
        extr[serial] = cam.X_WC.tolist()
        for kind in ("rgb", "depth"):
            _write_pngs(tmp_path / f"camera_{serial}" / kind, [f[key] for f in frames], kind)
    (tmp_path / "cameras_meta.yml").write_text(
        f"INTRINSICS: {json.dumps(intr)}\nEXTRINSICS: {json.dumps(extr)}\nDEPTH_UNIT: 0.00025\n")
    rec = open_recording(tmp_path)
    assert rec.layout == "paper"
    assert rec.camera_names == ["camera_f1230045", "camera_f1230046"]
    assert rec.meta.frame_count == 3
    cam = rec.camera("camera_f1230046")
    np.testing.assert_array_equal(cam.X_WC, _camera("cam_b", 0.3).X_WC)
    assert (cam.width, cam.height) == (W, H) and cam.depth_unit == 0.00025
    np.testing.assert_allclose(rec.read_depth("camera_f1230046", 2),
                               frames[2]["cam_b"][1] * 0.00025, rtol=1e-6)
    (tmp_path / "cameras_meta.yml").write_text(f"INTRINSICS: {json.dumps(intr)}\n")
    with pytest.raises(RecordingError, match="cameras_meta.yml: missing field 'EXTRINSICS'"):
        open_recording(tmp_path)


def test_bop_scene_camera(tmp_path):
    rng = np.random.default_rng(2)
    frames = _frames(2, rng)
    _write_pngs(tmp_path / "rgb", [f["cam_a"] for f in frames], "rgb")
    _write_pngs(tmp_path / "depth", [f["cam_a"] for f in frames], "depth")
    R = np.eye(3)
    entries = {str(i): {"cam_K": _camera("a").K.ravel().tolist(), "depth_scale": 0.1,
                        "cam_R_w2c": R.ravel().tolist(), "cam_t_w2c": [0.0, 0.0, 1000.0 * i]}
               for i in range(2)}
    (tmp_path / "scene_camera.json").write_text(json.dumps(entries))
    rec = open_recording(tmp_path)
    assert rec.layout == "bop" and rec.camera_names == ["bop"]
    assert rec.camera("bop").depth_unit == pytest.approx(1e-4)
    np.testing.assert_allclose(rec.X_WC("bop", 1)[:3, 3], [0, 0, -1.0])  # camera moved
    np.testing.assert_allclose(rec.read_depth("bop", 1), frames[1]["cam_a"][1] * 1e-4,
                               rtol=1e-6)


def test_meta_checks(tmp_path, recording):
    out, _, _ = recording
    meta = json.loads((out / "meta.json").read_text())
    meta["timestamps"] = meta["timestamps"][:2]
    (out / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match="meta.json: field 'timestamps' has 2 entries"):
        open_recording(out)


def test_frames_read_ahead_are_the_frames(recording):
    from dishwash.vision.player import FramesAhead

    out, cams, frames = recording
    rec = open_recording(out)
    ahead = FramesAhead(rec)
    for i in (0, 2, 3, 1, 1, 0):  # a step of 2, the last frame, back, the same again
        for c in ("cam_a", "cam_b"):
            np.testing.assert_array_equal(ahead.read("rgb", c, i), frames[i][c][0])
            np.testing.assert_array_equal(ahead.read("depth", c, i), rec.read_depth(c, i))
    # a damaged frame read ahead but never asked for raises nothing; asked for, it is named
    (out / "cam_b" / "rgb" / "000003.png").write_bytes(b"not a png")
    ahead = FramesAhead(rec)
    ahead.read("rgb", "cam_a", 1)
    ahead.read("rgb", "cam_a", 2)  # reads 3 ahead
    ahead.read("rgb", "cam_a", 0)
    with pytest.raises(RecordingError, match=re.escape("000003.png: not a PNG")):
        ahead.read("rgb", "cam_b", 3)
    with pytest.raises(IndexError):
        ahead.read("rgb", "cam_a", 4)

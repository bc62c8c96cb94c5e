"""Reading recordings: ours, the paper's recording layout, and BOP scenes.

`open_recording(path)` checks the calibration, the metadata and that every camera has the
same number of frames, then streams frames on demand (a full-size demonstration does not fit
in memory). Every file it opens is checked, and every error names the file.

Layouts read:

- **dishwash** (`calibration.json` + `meta.json` + `<camera>/rgb|depth/%06d.png`).
- **paper** (`cameras_meta.yml` + `camera_<serial>/rgb|depth/%06d.png`): the YAML holds
  `INTRINSICS` ({serial: 3x3}), `EXTRINSICS` ({serial: 4x4 camera pose in the reference
  frame}) and `DEPTH_UNIT` (metres per count: one number, or {serial: number}); optional
  `FPS`. Cameras are keyed by serial and named `camera_<serial>`.
- **BOP** (`scene_camera.json` + `rgb/` + `depth/`): one camera named `bop`, per-image
  `cam_K`, `depth_scale` (mm per count) and optionally `cam_R_w2c`, `cam_t_w2c` (mm), so the
  camera may move from frame to frame.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pydrake.common.yaml import yaml_load_data

from dishwash.recording.format import CameraInfo, RecordingError, RecordingMeta, check_camera

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@dataclass
class Frame:
    index: int
    time: float
    rgb: dict[str, np.ndarray]  # camera -> HxWx3 uint8 (RGB)
    depth: dict[str, np.ndarray]  # camera -> HxW float32 metres (0 = no reading)


def _load_json(path: Path):
    if not path.is_file():
        raise RecordingError(f"{path}: missing")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RecordingError(f"{path}: not valid JSON ({e})") from None


def read_image(path: Path, kind: str, camera: CameraInfo | None = None) -> np.ndarray:
    """An RGB (`kind` 'rgb') or uint16 depth (`kind` 'depth') image, checked."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise RecordingError(f"{path}: missing") from None
    is_png = data.startswith(PNG_MAGIC)
    if kind == "depth" and not is_png:
        raise RecordingError(f"{path}: not a PNG")
    flags = cv2.IMREAD_UNCHANGED if kind == "depth" else cv2.IMREAD_COLOR
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise RecordingError(f"{path}: not a PNG" if is_png or kind == "rgb" and
                             path.suffix == ".png" else f"{path}: not an image")
    if kind == "depth" and (image.dtype != np.uint16 or image.ndim != 2):
        raise RecordingError(f"{path}: depth must be a single-channel 16-bit PNG, got "
                             f"{image.dtype} with {1 if image.ndim == 2 else image.shape[2]} "
                             "channel(s)")
    if camera is not None and image.shape[:2] != (camera.height, camera.width):
        raise RecordingError(f"{path}: {image.shape[1]}x{image.shape[0]} image, calibration "
                             f"says {camera.width}x{camera.height}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if kind == "rgb" else image


class Recording:
    """A recording opened for reading (use `open_recording`)."""

    def __init__(self, root: Path, cameras: list[CameraInfo], meta: RecordingMeta,
                 files: dict[str, tuple[list[Path], list[Path]]], layout: str,
                 poses: dict[str, list[np.ndarray]] | None = None):
        self.root, self.cameras, self.meta, self.layout = root, cameras, meta, layout
        self._files = files
        self._poses = poses or {}

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def camera(self, name: str) -> CameraInfo:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"{self.root}: no camera {name!r}; cameras: {self.camera_names}")

    def X_WC(self, camera: str, index: int) -> np.ndarray:
        """The camera's pose at frame `index` (constant unless the layout says otherwise)."""
        if camera in self._poses:
            return self._poses[camera][index]
        return self.camera(camera).X_WC

    def frame_files(self, camera: str, index: int) -> tuple[Path, Path]:
        rgb, depth = self._files[camera]
        return rgb[index], depth[index]

    def read_rgb(self, camera: str, index: int) -> np.ndarray:
        return read_image(self._files[camera][0][index], "rgb", self.camera(camera))

    def read_depth(self, camera: str, index: int) -> np.ndarray:
        """Depth in metres (float32); zeros where the camera had no reading."""
        cam = self.camera(camera)
        raw = read_image(self._files[camera][1][index], "depth", cam)
        return raw.astype(np.float32) * np.float32(cam.depth_unit)

    def frame(self, index: int, cameras: list[str] | None = None) -> Frame:
        if not 0 <= index < self.meta.frame_count:
            raise IndexError(f"{self.root}: frame {index} of {self.meta.frame_count}")
        names = cameras or self.camera_names
        return Frame(index, self.meta.timestamps[index],
                     {n: self.read_rgb(n, index) for n in names},
                     {n: self.read_depth(n, index) for n in names})

    def frames(self, start: int = 0, stop: int | None = None, step: int = 1,
               cameras: list[str] | None = None) -> Iterator[Frame]:
        """Streams frames, reading each from disk only when it is reached."""
        stop = self.meta.frame_count if stop is None else min(stop, self.meta.frame_count)
        for i in range(start, stop, step):
            yield self.frame(i, cameras)

    def verify(self, progress=None) -> int:
        """Opens every image; raises on the first bad one. Returns the number checked."""
        n = 0
        for name in self.camera_names:
            for i in range(self.meta.frame_count):
                self.read_rgb(name, i)
                self.read_depth(name, i)
                n += 2
            if progress:
                progress(name)
        return n

    def summary(self) -> dict:
        return {"path": str(self.root), "layout": self.layout, "cameras": [
            {"name": c.name, "width": c.width, "height": c.height} for c in self.cameras],
            "frames": self.meta.frame_count, "fps": self.meta.fps,
            "duration_s": self.meta.duration_s, "prompts": self.meta.prompts,
            "empty_frames": list(self.meta.empty_frames),
            "ground_truth": (self.root / "ground_truth").is_dir()}


def _frame_lists(root: Path, cam_dir: Path, name: str, count: int | None):
    lists = []
    for kind in ("rgb", "depth"):
        folder = cam_dir / kind
        if not folder.is_dir():
            raise RecordingError(f"{folder}: missing (camera {name!r} has no {kind} frames)")
        files = sorted(p for p in folder.iterdir() if p.suffix in (".png", ".jpg"))
        if not files:
            raise RecordingError(f"{folder}: camera {name!r} has no frames")
        lists.append(files)
    rgb, depth = lists
    if len(rgb) != len(depth):
        raise RecordingError(f"{cam_dir}: {len(rgb)} rgb frames but {len(depth)} depth frames")
    if count is not None and len(rgb) != count:
        raise RecordingError(f"{cam_dir}: {len(rgb)} frames, {root / 'meta.json'} says {count}")
    for i, (a, b) in enumerate(zip(rgb, depth, strict=True)):
        if a.stem != f"{i:06d}" or b.stem != f"{i:06d}":
            raise RecordingError(f"{cam_dir}: frame {i:06d} is missing (found {a.name}, "
                                 f"{b.name})")
    return rgb, depth


def _open_native(root: Path) -> Recording:
    cal_path = root / "calibration.json"
    calibration = _load_json(cal_path)
    if not isinstance(calibration, dict) or not isinstance(calibration.get("cameras"), list):
        raise RecordingError(f"{cal_path}: missing field 'cameras'")
    if not calibration["cameras"]:
        raise RecordingError(f"{cal_path}: field 'cameras' is empty")
    cameras = [CameraInfo.from_json(c, str(cal_path)) for c in calibration["cameras"]]
    meta = RecordingMeta.from_json(_load_json(root / "meta.json"), str(root / "meta.json"))
    files = {c.name: _frame_lists(root, root / c.name, c.name, meta.frame_count)
             for c in cameras}
    return Recording(root, cameras, meta, files, "dishwash")


def _open_paper(root: Path) -> Recording:
    meta_path = root / "cameras_meta.yml"
    try:
        data = yaml_load_data(meta_path.read_text())
    except Exception as e:
        raise RecordingError(f"{meta_path}: not valid YAML ({e})") from None
    for key in ("INTRINSICS", "EXTRINSICS", "DEPTH_UNIT"):
        if key not in data:
            raise RecordingError(f"{meta_path}: missing field {key!r}")
    cameras, files, count = [], {}, None
    for serial, K in sorted(data["INTRINSICS"].items(), key=lambda kv: str(kv[0])):
        serial = str(serial)
        name = f"camera_{serial}"
        extrinsics = {str(k): v for k, v in data["EXTRINSICS"].items()}
        if serial not in extrinsics:
            raise RecordingError(f"{meta_path}: field 'EXTRINSICS' has no camera {serial}")
        unit = data["DEPTH_UNIT"]
        unit = {str(k): v for k, v in unit.items()}.get(serial) if isinstance(unit, dict) else unit
        if unit is None:
            raise RecordingError(f"{meta_path}: field 'DEPTH_UNIT' has no camera {serial}")
        rgb, depth = _frame_lists(root, root / name, name, count)
        count = len(rgb)
        h, w = read_image(rgb[0], "rgb").shape[:2]
        cam = CameraInfo(name, w, h, np.array(K, float), np.array(extrinsics[serial], float),
                         float(unit))
        check_camera(cam, str(meta_path))
        cameras.append(cam)
        files[name] = (rgb, depth)
    if not cameras:
        raise RecordingError(f"{meta_path}: field 'INTRINSICS' lists no camera")
    fps = float(data.get("FPS", 30.0))
    meta = RecordingMeta(fps, count, [i / fps for i in range(count)], source="paper layout")
    return Recording(root, cameras, meta, files, "paper")


def _open_bop(root: Path) -> Recording:
    cam_path = root / "scene_camera.json"
    entries = _load_json(cam_path)
    if not isinstance(entries, dict) or not entries:
        raise RecordingError(f"{cam_path}: no image entries")
    ids = sorted(entries, key=int)
    rgb_dir, depth_dir = root / "rgb", root / "depth"
    rgb, depth, poses = [], [], []
    for image_id in ids:
        e = entries[image_id]
        for key in ("cam_K", "depth_scale"):
            if key not in e:
                raise RecordingError(f"{cam_path}: image {image_id}: missing field {key!r}")
        stem = f"{int(image_id):06d}"
        found = [p for p in (rgb_dir / f"{stem}.png", rgb_dir / f"{stem}.jpg") if p.exists()]
        if not found:
            raise RecordingError(f"{rgb_dir / (stem + '.png')}: missing")
        rgb.append(found[0])
        depth.append(depth_dir / f"{stem}.png")
        X_CW = np.eye(4)
        if "cam_R_w2c" in e:
            X_CW[:3, :3] = np.array(e["cam_R_w2c"], float).reshape(3, 3)
            X_CW[:3, 3] = np.array(e["cam_t_w2c"], float) / 1000.0
        poses.append(np.linalg.inv(X_CW))
    first = entries[ids[0]]
    h, w = read_image(rgb[0], "rgb").shape[:2]
    cam = CameraInfo("bop", w, h, np.array(first["cam_K"], float).reshape(3, 3), poses[0],
                     float(first["depth_scale"]) / 1000.0)
    check_camera(cam, str(cam_path))
    fps = 30.0
    meta = RecordingMeta(fps, len(ids), [i / fps for i in range(len(ids))], source="BOP scene")
    return Recording(root, [cam], meta, {"bop": (rgb, depth)}, "bop", {"bop": poses})


def open_recording(path) -> Recording:
    """Opens a recording of any supported layout; raises RecordingError naming what is
    wrong."""
    root = Path(path)
    if not root.is_dir():
        raise RecordingError(f"{root}: not a directory")
    if (root / "cameras_meta.yml").is_file():
        return _open_paper(root)
    if (root / "scene_camera.json").is_file():
        return _open_bop(root)
    if not (root / "calibration.json").is_file():
        raise RecordingError(f"{root / 'calibration.json'}: missing (and no cameras_meta.yml "
                             "or scene_camera.json: not a recording)")
    return _open_native(root)

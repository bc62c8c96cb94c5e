"""Writing a recording: into a temporary folder beside the target, renamed into place only
when complete, so an interrupted write leaves nothing half-written under the target name."""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from dishwash.fileio import publish_dir, staging_dir
from dishwash.recording.format import CameraInfo, RecordingMeta


def write_png(path: Path, image: np.ndarray) -> None:
    """An RGB (uint8, HxWx3) or single-channel (uint8/uint16, HxW) image as PNG."""
    if image.ndim == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image[:, :, :3]), cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: cannot write")


def write_json(path: Path, data) -> None:
    path.write_text(json.dumps(data, indent=1))


class RecordingWriter:
    """Use as a context manager; `frame()` adds one frame of every camera. On a clean exit
    the recording appears at `out`; on an error nothing does."""

    def __init__(self, out: Path, cameras: list[CameraInfo], overwrite: bool = False):
        self._out = Path(out)
        self._tmp = staging_dir(self._out, overwrite)
        self._cameras = cameras
        self._count = 0
        self._pool = ThreadPoolExecutor(max_workers=2)
        self._pending = []
        for cam in cameras:
            (self._tmp / cam.name / "rgb").mkdir(parents=True)
            (self._tmp / cam.name / "depth").mkdir(parents=True)

    @property
    def root(self) -> Path:
        """Where files go while writing (for ground truth beside the frames)."""
        return self._tmp

    def frame(self, images: dict[str, tuple[np.ndarray, np.ndarray]]) -> int:
        """Adds frame `i` from {camera: (rgb uint8 HxWx3, depth uint16 HxW)}; returns i."""
        i = self._count
        for cam in self._cameras:
            rgb, depth = images[cam.name]
            if depth.dtype != np.uint16 or depth.shape != (cam.height, cam.width):
                raise ValueError(f"{cam.name}: depth must be uint16 {cam.height}x{cam.width}")
            base = self._tmp / cam.name
            self._pending.append(self._pool.submit(write_png, base / "rgb" / f"{i:06d}.png", rgb))
            self._pending.append(self._pool.submit(write_png, base / "depth" / f"{i:06d}.png",
                                                   depth))
        self._count += 1
        if len(self._pending) > 64:
            self._drain()
        return i

    def _drain(self) -> None:
        for f in self._pending:
            f.result()
        self._pending.clear()

    def finish(self, meta: RecordingMeta, calibration: list[CameraInfo] | None = None) -> Path:
        self._drain()
        if meta.frame_count != self._count:
            raise ValueError(f"meta says {meta.frame_count} frames, {self._count} written")
        write_json(self._tmp / "calibration.json",
                   {"cameras": [c.to_json() for c in (calibration or self._cameras)]})
        write_json(self._tmp / "meta.json", meta.to_json())
        return publish_dir(self._tmp, self._out)

    def abort(self) -> None:
        for f in self._pending:
            f.cancel()
        self._pool.shutdown(wait=True)
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, kind, value, tb):
        if kind is not None or self._tmp.exists():
            self.abort()
        else:
            self._pool.shutdown(wait=True)
        return False

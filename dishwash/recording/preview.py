"""A video of a recording: every camera's colour image tiled, one video frame per frame."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from dishwash.fileio import publish_file
from dishwash.recording.reader import Recording
from dishwash.world.views import tile


def write_preview(recording: Recording, out: Path, *, max_width: int = 1920,
                  progress: Callable[[int, int], None] | None = None) -> Path:
    """Writes an MP4 (mp4v) of the recording's cameras tiled, at the recording's rate."""
    out = Path(out)
    names = recording.camera_names
    n = recording.meta.frame_count
    fd, tmp = tempfile.mkstemp(suffix=out.suffix or ".mp4", dir=out.parent or ".")
    os.close(fd)
    writer = None
    try:
        for frame in recording.frames():
            grid = tile([frame.rgb[c] for c in names], names)
            scale = min(1.0, max_width / grid.shape[1])
            if scale < 1.0:
                grid = cv2.resize(grid, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            h, w = grid.shape[:2]
            grid = np.ascontiguousarray(grid[: h - h % 2, : w - w % 2])
            if writer is None:
                writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"),
                                         recording.meta.fps, (grid.shape[1], grid.shape[0]))
                if not writer.isOpened():
                    raise OSError(f"{out}: cannot open a video writer")
            writer.write(cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
            if progress:
                progress(frame.index + 1, n)
        writer.release()
        publish_file(Path(tmp), out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out

"""Pictures of the station: every camera's view tiled into one image."""

from __future__ import annotations

import math

import cv2
import numpy as np


def tile(images: list[np.ndarray], names: list[str], columns: int = 4) -> np.ndarray:
    """RGB images of equal size in a grid, each captioned with its name."""
    if not images:
        raise ValueError("no images to tile")
    h, w = images[0].shape[:2]
    rows = math.ceil(len(images) / columns)
    cols = min(columns, len(images))
    grid = np.full((rows * h, cols * w, 3), 255, np.uint8)
    scale = max(0.4, w / 640.0)
    for i, (image, name) in enumerate(zip(images, names, strict=True)):
        r, c = divmod(i, columns)
        cell = np.ascontiguousarray(image[:, :, :3])
        cv2.putText(cell, name, (8, int(24 * scale)), cv2.FONT_HERSHEY_SIMPLEX, 0.7 * scale,
                    (0, 0, 0), max(1, int(3 * scale)), cv2.LINE_AA)
        cv2.putText(cell, name, (8, int(24 * scale)), cv2.FONT_HERSHEY_SIMPLEX, 0.7 * scale,
                    (255, 255, 255), max(1, int(scale)), cv2.LINE_AA)
        grid[r * h:(r + 1) * h, c * w:(c + 1) * w] = cell
    return grid


def render_views(station, context) -> np.ndarray:
    """All of a SimStation's RGB views at `context`, tiled (RGB uint8)."""
    names = station.camera_names
    images = [station.GetOutputPort(f"{n}.rgb_image").Eval(context).data for n in names]
    return tile(images, names)


def write_png(path, rgb: np.ndarray) -> None:
    """Writes an RGB image; raises naming the file if it cannot."""
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: cannot write the picture")

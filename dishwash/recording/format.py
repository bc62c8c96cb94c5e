"""The recording format (DESIGN.md "Data").

A recording is a directory:

- `calibration.json`: `{"cameras": [{"name", "width", "height", "K" (3x3), "depth_unit"
  (metres per count), "X_WC" (4x4, the camera's pose in the world)}]}`
- `meta.json`: `{"format": "dishwash-recording", "version": 1, "fps", "frame_count",
  "timestamps" (s, one per frame), "prompts" ({object: text}), "empty_frames" ({"start",
  "stop"}: the frames that show the empty scene), "source"}`
- `<camera>/rgb/%06d.png` (8-bit RGB) and `<camera>/depth/%06d.png` (uint16, depth unit)
- synthetic recordings add `ground_truth/`, which learning code never reads.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FORMAT = "dishwash-recording"
VERSION = 1


class RecordingError(ValueError):
    """A recording that cannot be read; the message names the file (and field)."""


@dataclass(frozen=True)
class CameraInfo:
    name: str
    width: int
    height: int
    K: np.ndarray  # 3x3
    X_WC: np.ndarray  # 4x4
    depth_unit: float = 0.001

    def to_json(self) -> dict:
        return {"name": self.name, "width": self.width, "height": self.height,
                "K": np.asarray(self.K).tolist(), "depth_unit": self.depth_unit,
                "X_WC": np.asarray(self.X_WC).tolist()}

    @staticmethod
    def from_json(d: dict, where: str) -> CameraInfo:
        try:
            cam = CameraInfo(str(d["name"]), int(d["width"]), int(d["height"]),
                             np.array(d["K"], float), np.array(d["X_WC"], float),
                             float(d["depth_unit"]))
        except KeyError as e:
            raise RecordingError(f"{where}: camera entry missing field {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise RecordingError(f"{where}: camera entry has a bad value: {e}") from None
        check_camera(cam, where)
        return cam


def check_camera(cam: CameraInfo, where: str) -> None:
    if cam.K.shape != (3, 3) or cam.K[0, 0] <= 0 or cam.K[1, 1] <= 0:
        raise RecordingError(f"{where}: camera {cam.name!r}: field 'K' must be a 3x3 "
                             "intrinsic matrix with positive focal lengths")
    if cam.X_WC.shape != (4, 4) or not np.allclose(cam.X_WC[3], [0, 0, 0, 1]):
        raise RecordingError(f"{where}: camera {cam.name!r}: field 'X_WC' must be a 4x4 pose")
    R = cam.X_WC[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-5):
        raise RecordingError(f"{where}: camera {cam.name!r}: field 'X_WC' has no rotation")
    if cam.width <= 0 or cam.height <= 0 or cam.depth_unit <= 0:
        raise RecordingError(f"{where}: camera {cam.name!r}: fields 'width', 'height' and "
                             "'depth_unit' must be positive")


@dataclass(frozen=True)
class RecordingMeta:
    fps: float
    frame_count: int
    timestamps: list[float]
    prompts: dict[str, str] = field(default_factory=dict)
    empty_frames: tuple[int, int] = (0, 0)  # [start, stop)
    source: str = ""

    @property
    def duration_s(self) -> float:
        return self.frame_count / self.fps if self.fps > 0 else 0.0

    def to_json(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "fps": self.fps,
                "frame_count": self.frame_count, "timestamps": list(self.timestamps),
                "prompts": dict(self.prompts),
                "empty_frames": {"start": self.empty_frames[0], "stop": self.empty_frames[1]},
                "source": self.source}

    @staticmethod
    def from_json(d: dict, where: str) -> RecordingMeta:
        for key in ("fps", "frame_count", "timestamps"):
            if key not in d:
                raise RecordingError(f"{where}: missing field {key!r}")
        if d.get("format", FORMAT) != FORMAT or int(d.get("version", VERSION)) > VERSION:
            raise RecordingError(f"{where}: field 'format'/'version': not a {FORMAT} "
                                 f"version <= {VERSION}")
        meta = RecordingMeta(
            float(d["fps"]), int(d["frame_count"]), [float(t) for t in d["timestamps"]],
            {str(k): str(v) for k, v in d.get("prompts", {}).items()},
            (int(d.get("empty_frames", {}).get("start", 0)),
             int(d.get("empty_frames", {}).get("stop", 0))),
            str(d.get("source", "")))
        if meta.fps <= 0:
            raise RecordingError(f"{where}: field 'fps' must be positive")
        if len(meta.timestamps) != meta.frame_count:
            raise RecordingError(f"{where}: field 'timestamps' has {len(meta.timestamps)} "
                                 f"entries for frame_count {meta.frame_count}")
        return meta

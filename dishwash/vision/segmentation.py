"""Object segmentation by text prompt (paper step c), behind one protocol.

Back-ends:

- `ColorSegmenter` (the default): finds what a prompt names by its colour word in HSV (the
  paper taped the faucet lever blue and the outlet green); "hand" prompts use a skin range.
- `LabelOracle`: the simulator's label images from `ground_truth/`, allowed for segmentation
  only, marked as an oracle in everything it returns, and degraded the way a real segmenter
  errs (ragged boundaries, missed and spurious pixels, the odd lost frame).
- `GroundedSamSegmenter`: Grounded-SAM, from weights in a configured folder; without them it
  fails with a message that says what is missing.
"""

from __future__ import annotations

import json
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageRgba8U

# Hue (OpenCV's 0..180), saturation and value ranges of the colour words. Yellow has a second,
# dark range: the cup, lit from above, shades its lower wall to a value of 30-100 while it stays
# saturated; without it the cup's model had no lower wall, the face it shows once it is turned
# over. The dark range asks for more saturation, which the beige walls and the wood do not
# have. (The same for orange gave the fork 10 % more pixels and a worse model: ADD-S 5.4 mm
# against 4.2, its contact locations 14.0 mm against 10.9.)
COLORS: dict[str, list[tuple[tuple[int, int, int], tuple[int, int, int]]]] = {
    "red": [((0, 120, 50), (6, 255, 255)), ((172, 120, 50), (180, 255, 255))],
    "orange": [((8, 150, 120), (19, 255, 255))],
    "yellow": [((21, 100, 100), (34, 255, 255)), ((21, 150, 30), (34, 255, 100))],
    "green": [((40, 90, 50), (85, 255, 255))],
    "blue": [((100, 120, 40), (128, 255, 255))],
    "purple": [((129, 70, 40), (155, 255, 255))],
    "pink": [((156, 50, 120), (175, 200, 255)), ((0, 40, 170), (5, 130, 255))],
    "white": [((0, 0, 215), (180, 35, 255))],
}
SKIN = [((4, 60, 90), (20, 190, 255))]
HAND_WORDS = ("hand", "skin")


class SegmenterError(ValueError):
    """A prompt the segmenter cannot serve, or a back-end that cannot run."""


class Segmenter(Protocol):
    name: str
    is_oracle: bool

    def segment(self, rgb: np.ndarray, prompt: str, *, camera: str, frame: int) -> np.ndarray:
        """A boolean mask (H x W) of what `prompt` names in `rgb`."""


def color_word(prompt: str) -> str | None:
    words = re.findall(r"[a-z]+", prompt.lower())
    if any(w in HAND_WORDS for w in words):
        return "skin"
    return next((w for w in words if w in COLORS), None)


def _clean(mask: np.ndarray, min_area: int) -> np.ndarray:
    """Drops speckle: an opening (on images large enough that objects span several pixels),
    then connected components smaller than min_area."""
    mask = mask.astype(np.uint8)
    if mask.shape[1] >= 320:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
    return keep[labels]


@dataclass
class ColorSegmenter:
    """HSV thresholds on the prompt's colour word, then morphology and small-blob removal."""

    min_area_fraction: float = 0.0002
    name: str = "color"
    is_oracle: bool = False
    thread_safe = True  # no state: SegmenterSystem segments its cameras on two threads

    def segment(self, rgb: np.ndarray, prompt: str, *, camera: str = "", frame: int = 0):
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb[:, :, :3]), cv2.COLOR_RGB2HSV)
        return self._segment_hsv(hsv, prompt)

    def segment_many(self, rgb: np.ndarray, prompts: dict[str, str], *, camera: str = "",
                     frame: int = 0) -> dict[str, np.ndarray]:
        """{name: mask} for several prompts: one colour conversion, one mask per colour."""
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb[:, :, :3]), cv2.COLOR_RGB2HSV)
        by_word: dict[str | None, np.ndarray] = {}
        out = {}
        for name, prompt in prompts.items():
            word = color_word(prompt)
            if word not in by_word:
                by_word[word] = self._segment_hsv(hsv, prompt)
            out[name] = by_word[word]
        return out

    def _segment_hsv(self, hsv: np.ndarray, prompt: str) -> np.ndarray:
        word = color_word(prompt)
        if word is None:
            raise SegmenterError(
                f"prompt {prompt!r} names no colour the colour segmenter knows "
                f"(known: {', '.join(COLORS)}, or a hand); use --segmenter label or gsam")
        mask = np.zeros(hsv.shape[:2], bool)
        for lo, hi in SKIN if word == "skin" else COLORS[word]:
            mask |= cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8)) > 0
        return _clean(mask, max(4, int(self.min_area_fraction * mask.size)))


@dataclass(frozen=True)
class OracleErrors:
    """How the label oracle is degraded (per mask)."""

    boundary_px: int = 0  # ragged boundary band at 640 px wide (scaled with the image)
    missed: float = 0.0  # fraction of object pixels dropped
    spurious: float = 0.0  # fraction of the image added as small false blobs
    lost_frame: float = 0.0  # probability that a mask comes back empty


ORACLE_ERRORS = {
    "clean": OracleErrors(),
    "realistic": OracleErrors(boundary_px=2, missed=0.03, spurious=0.00003, lost_frame=0.02),
}


class LabelOracle:
    """Masks from the simulator's label images (an oracle: allowed for segmentation only)."""

    name = "label"
    is_oracle = True

    def __init__(self, recording_root: Path, noise: str = "realistic", seed: int = 0):
        root = Path(recording_root) / "ground_truth"
        labels_path = root / "labels.json"
        if not labels_path.is_file():
            raise SegmenterError(f"{labels_path}: missing (the label oracle needs a synthetic "
                                 "recording's ground truth)")
        names = {int(k): v for k, v in json.loads(labels_path.read_text()).items()}
        meta = json.loads((Path(recording_root) / "meta.json").read_text())
        self._prompts = {v: k for k, v in meta.get("prompts", {}).items()}
        self._ids: dict[str, list[int]] = {}
        for label, name in names.items():
            key = "hand" if name == "human_hand" else name
            self._ids.setdefault(key, []).append(label)
        self._root = root
        self._errors = ORACLE_ERRORS.get(noise, ORACLE_ERRORS["realistic"])
        self._seed = seed

    def segment(self, rgb: np.ndarray, prompt: str, *, camera: str, frame: int) -> np.ndarray:
        obj = self._prompts.get(prompt)
        if obj is None or obj not in self._ids:
            raise SegmenterError(f"prompt {prompt!r} is not one of this recording's prompts "
                                 f"({', '.join(sorted(self._prompts))})")
        path = self._root / "labels" / camera / f"{frame:06d}.png"
        label = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if label is None:
            raise SegmenterError(f"{path}: missing or not a PNG")
        mask = np.isin(label, self._ids[obj])
        rng = np.random.default_rng([self._seed, frame, sum(map(ord, camera + prompt))])
        return degrade(mask, rng, self._errors)


def degrade(mask: np.ndarray, rng: np.random.Generator, e: OracleErrors) -> np.ndarray:
    """A real segmenter's errors on a perfect mask."""
    if e.lost_frame and rng.random() < e.lost_frame:
        return np.zeros_like(mask)
    out = mask.copy()
    band_px = round(e.boundary_px * mask.shape[1] / 640)
    if band_px > 0 and out.any():
        k = np.ones((2 * band_px + 1,) * 2, np.uint8)
        grown = cv2.dilate(out.astype(np.uint8), k).astype(bool)
        shrunk = cv2.erode(out.astype(np.uint8), k).astype(bool)
        band = grown & ~shrunk
        out = shrunk | (band & (rng.random(out.shape) < 0.5))
    if e.missed:
        out &= rng.random(out.shape) >= e.missed
    if e.spurious:
        seeds = rng.random(out.shape) < e.spurious / 9
        out |= cv2.dilate(seeds.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return out


class GroundedSamSegmenter:
    """Grounded-SAM (Grounding DINO boxes from the prompt, SAM masks in them), loaded from
    `weights_dir`. The weights cannot be downloaded here; without them it fails clearly."""

    name = "gsam"
    is_oracle = False
    FILES = ("groundingdino_swint_ogc.pth", "GroundingDINO_SwinT_OGC.py", "sam_vit_h_4b8939.pth")

    def __init__(self, weights_dir: Path | str | None):
        if weights_dir is None:
            raise SegmenterError("Grounded-SAM needs its weights: pass --gsam-weights DIR (or "
                                 "set DISHWASH_GSAM_WEIGHTS) with " + ", ".join(self.FILES))
        root = Path(weights_dir)
        missing = [f for f in self.FILES if not (root / f).is_file()]
        if missing:
            raise SegmenterError(f"{root}: Grounded-SAM weights missing: {', '.join(missing)}")
        try:
            from groundingdino.util.inference import Model  # noqa: F401
            from segment_anything import SamPredictor, sam_model_registry
        except ImportError as e:
            raise SegmenterError(f"Grounded-SAM is not installed ({e.name}); install "
                                 "groundingdino and segment_anything to use it") from None
        from groundingdino.util.inference import Model

        self._dino = Model(str(root / self.FILES[1]), str(root / self.FILES[0]), device="cpu")
        sam = sam_model_registry["vit_h"](checkpoint=str(root / self.FILES[2]))
        self._sam = SamPredictor(sam)

    def segment(self, rgb: np.ndarray, prompt: str, *, camera: str = "", frame: int = 0):
        detections = self._dino.predict_with_classes(
            image=cv2.cvtColor(rgb[:, :, :3], cv2.COLOR_RGB2BGR), classes=[prompt],
            box_threshold=0.35, text_threshold=0.25)
        mask = np.zeros(rgb.shape[:2], bool)
        if len(detections.xyxy) == 0:
            return mask
        self._sam.set_image(np.ascontiguousarray(rgb[:, :, :3]))
        for box in detections.xyxy:
            masks, scores, _ = self._sam.predict(box=box, multimask_output=True)
            mask |= masks[int(np.argmax(scores))]
        return mask


def make_segmenter(kind: str, *, recording_root: Path | None = None, noise: str = "realistic",
                   seed: int = 0, gsam_weights: Path | str | None = None) -> Segmenter:
    if kind == "color":
        return ColorSegmenter()
    if kind == "label":
        return LabelOracle(recording_root, noise, seed)
    if kind == "gsam":
        return GroundedSamSegmenter(gsam_weights)
    raise SegmenterError(f"unknown segmenter {kind!r}; valid: color, label, gsam")


class SegmenterSystem(LeafSystem):
    """Masks for every prompt in every camera's colour image.

    .. pydrake_system::

        name: Segmenter
        input_ports:
        - camera0.rgb_image
        - ...
        - frame_index
        output_ports:
        - masks

    `masks` is {camera: {object: bool mask}}; with the label oracle each mask set also
    carries `"oracle": True`. A segmenter marked `thread_safe` segments the cameras on two
    threads.
    """

    def __init__(self, segmenter: Segmenter, cameras: list[str], prompts: dict[str, str]):
        super().__init__()
        self._segmenter, self._cameras, self._prompts = segmenter, cameras, prompts
        self._pool = ThreadPoolExecutor(2, thread_name_prefix="segmenter") \
            if getattr(segmenter, "thread_safe", False) and len(cameras) > 1 else None
        self._rgb = {c: self.DeclareAbstractInputPort(f"{c}.rgb_image",
                                                      AbstractValue.Make(ImageRgba8U()))
                     for c in cameras}
        self._frame = self.DeclareVectorInputPort("frame_index", 1)
        self.DeclareAbstractOutputPort("masks", lambda: AbstractValue.Make({}), self._calc)

    def _calc(self, context, output) -> None:
        frame = int(self._frame.Eval(context)[0])
        many = getattr(self._segmenter, "segment_many", None)
        rgbs = {cam: self._rgb[cam].Eval(context).data for cam in self._cameras}

        def masks(cam: str) -> dict:
            if many is not None:
                return many(rgbs[cam], self._prompts, camera=cam, frame=frame)
            return {obj: self._segmenter.segment(rgbs[cam], prompt, camera=cam, frame=frame)
                    for obj, prompt in self._prompts.items()}

        # OpenCV lets other threads run while it works on an image
        done = self._pool.map(masks, self._cameras) if self._pool else map(masks, self._cameras)
        out = dict(zip(self._cameras, done, strict=True))
        out["oracle"] = self._segmenter.is_oracle
        output.set_value(out)

"""Sensor noise of the RealSense D435 (FACTS.md), applied to rendered frames.

`realistic`: depth noise with a standard deviation of 1 % of depth² per metre (2 % at 2 m),
missing depth at depth edges and on dark surfaces, a few random drop-outs, readings under
0.2 m lost, 16-bit millimetre quantisation; a little colour noise; and a small calibration
error (the calibration written to the recording is off by about 0.3 degrees and 3 mm per
camera, and 0.5 % in focal length). `clean`: quantisation only.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth16U, ImageRgba8U

from dishwash.recording.format import CameraInfo


@dataclass(frozen=True)
class NoiseProfile:
    name: str
    depth_sigma_per_m2: float = 0.0  # sigma = this * z^2
    edge_hole_probability: float = 0.0
    edge_jump: float = 0.04  # m between neighbours that makes an edge
    dark_hole_probability: float = 0.0
    dark_level: int = 35  # grey level under which a surface is dark
    dropout: float = 0.0
    rgb_sigma: float = 0.0
    calibration_rotation_deg: float = 0.0
    calibration_translation_m: float = 0.0
    focal_error: float = 0.0
    min_range: float = 0.2


PROFILES = {
    "clean": NoiseProfile("clean"),
    "realistic": NoiseProfile("realistic", depth_sigma_per_m2=0.01, edge_hole_probability=0.7,
                              dark_hole_probability=0.3, dropout=0.003, rgb_sigma=2.5,
                              calibration_rotation_deg=0.3, calibration_translation_m=0.003,
                              focal_error=0.005),
}


def get_profile(name: str) -> NoiseProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown noise profile {name!r}; valid: {', '.join(PROFILES)}") from None


def noisy_depth(depth_mm: np.ndarray, rgb: np.ndarray, rng: np.random.Generator,
                p: NoiseProfile) -> np.ndarray:
    """uint16 mm in, uint16 mm out (0 = no reading)."""
    z = depth_mm.astype(np.float32) / np.float32(1000.0)
    valid = z > 0
    if p.depth_sigma_per_m2 > 0:
        z = z + rng.standard_normal(z.shape, dtype=np.float32) * p.depth_sigma_per_m2 * z * z
    holes = ~valid | (z < p.min_range)
    if p.edge_hole_probability > 0:
        zf = np.where(valid, depth_mm, 0).astype(np.float32) / 1000.0
        jump = np.zeros(z.shape, bool)
        jump[:, 1:] |= np.abs(np.diff(zf, axis=1)) > p.edge_jump
        jump[1:, :] |= np.abs(np.diff(zf, axis=0)) > p.edge_jump
        jump = cv2.dilate(jump.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        holes |= jump & (rng.random(z.shape) < p.edge_hole_probability)
    if p.dark_hole_probability > 0:
        dark = rgb.mean(axis=2) < p.dark_level
        holes |= dark & (rng.random(z.shape) < p.dark_hole_probability)
    if p.dropout > 0:
        holes |= rng.random(z.shape) < p.dropout
    out = np.clip(np.round(z * 1000.0), 0, 65535).astype(np.uint16)
    out[holes] = 0
    return out


def noisy_rgb(rgb: np.ndarray, rng: np.random.Generator, p: NoiseProfile) -> np.ndarray:
    if p.rgb_sigma <= 0:
        return rgb
    noisy = rgb + np.float32(p.rgb_sigma) * rng.standard_normal(rgb.shape, dtype=np.float32)
    return np.clip(noisy, 0, 255).astype(np.uint8)


def calibrated(camera: CameraInfo, rng: np.random.Generator, p: NoiseProfile) -> CameraInfo:
    """What a calibration procedure would report for `camera`: the truth, a little off."""
    if p.calibration_rotation_deg == 0 and p.calibration_translation_m == 0 and not p.focal_error:
        return camera
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(p.calibration_rotation_deg) * rng.standard_normal()
    R, _ = cv2.Rodrigues(axis * angle)
    X = camera.X_WC.copy()
    X[:3, :3] = X[:3, :3] @ R
    X[:3, 3] += rng.standard_normal(3) * p.calibration_translation_m / np.sqrt(3)
    K = camera.K.copy()
    K[0, 0] *= 1 + p.focal_error * rng.standard_normal()
    K[1, 1] = K[0, 0]
    return CameraInfo(camera.name, camera.width, camera.height, K, X, camera.depth_unit)


class SensorNoise(LeafSystem):
    """The noise profile applied to live camera images (the sim station renders clean ones):
    what a RealSense between the simulated world and the software would add.

    .. pydrake_system::

        name: SensorNoise
        input_ports:
        - camera0.rgb_image
        - camera0.depth_image
        - ...
        output_ports:
        - camera0.rgb_image
        - camera0.depth_image
        - ...

    Depth is uint16 millimetres in and out. Each image's noise is drawn from a generator
    seeded by (seed, camera, time in ms): the same seed gives the same images.
    """

    def __init__(self, cameras: list[str], profile: str, seed: int = 0):
        super().__init__()
        self._profile, self._seed = get_profile(profile), seed
        self._rgb_in, self._depth_in = {}, {}
        for k, cam in enumerate(cameras):
            self._rgb_in[cam] = self.DeclareAbstractInputPort(
                f"{cam}.rgb_image", AbstractValue.Make(ImageRgba8U()))
            self._depth_in[cam] = self.DeclareAbstractInputPort(
                f"{cam}.depth_image", AbstractValue.Make(ImageDepth16U()))
            self.DeclareAbstractOutputPort(
                f"{cam}.rgb_image", lambda: AbstractValue.Make(ImageRgba8U()),
                lambda ctx, out, cam=cam, k=k: self._calc_rgb(ctx, out, cam, k))
            self.DeclareAbstractOutputPort(
                f"{cam}.depth_image", lambda: AbstractValue.Make(ImageDepth16U()),
                lambda ctx, out, cam=cam, k=k: self._calc_depth(ctx, out, cam, k))

    def _rng(self, context, k: int, channel: int) -> np.random.Generator:
        return np.random.default_rng([self._seed, k, channel, round(context.get_time() * 1e3)])

    def _calc_rgb(self, context, output, cam: str, k: int) -> None:
        image = self._rgb_in[cam].Eval(context)
        data = np.array(image.data, copy=True)
        data[:, :, :3] = noisy_rgb(data[:, :, :3], self._rng(context, k, 0), self._profile)
        out = ImageRgba8U(image.width(), image.height())
        out.mutable_data[:] = data
        output.set_value(out)

    def _calc_depth(self, context, output, cam: str, k: int) -> None:
        image = self._depth_in[cam].Eval(context)
        rgb = np.asarray(self._rgb_in[cam].Eval(context).data)[:, :, :3]
        depth = noisy_depth(np.asarray(image.data)[:, :, 0], rgb, self._rng(context, k, 1),
                            self._profile)
        out = ImageDepth16U(image.width(), image.height())
        out.mutable_data[:, :, 0] = depth
        output.set_value(out)

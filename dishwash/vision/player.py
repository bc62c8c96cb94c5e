"""Plays a recording back as a source system: each camera's colour and depth image at the
recording's frame times, so a recording has the same interface as the station's cameras."""

from __future__ import annotations

import math

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from dishwash.recording.reader import Recording


def frame_at(recording: Recording, t: float) -> int:
    """The frame shown at time t (sample and hold; the last frame after the end)."""
    i = math.floor(t * recording.meta.fps + 1e-9)
    return int(min(max(i, 0), recording.meta.frame_count - 1))


class RecordingPlayer(LeafSystem):
    """A recording's frames on output ports.

    .. pydrake_system::

        name: RecordingPlayer
        output_ports:
        - camera0.rgb_image
        - camera0.depth_image
        - ...
        - frame_index

    Colour is `ImageRgba8U`, depth `ImageDepth32F` in metres (0 where there is no reading).
    Each output depends on time only, so Drake's cache reads a frame from disk once.
    """

    def __init__(self, recording: Recording):
        super().__init__()
        self._recording = recording
        for cam in recording.cameras:
            self.DeclareAbstractOutputPort(
                f"{cam.name}.rgb_image", lambda c=cam: AbstractValue.Make(
                    ImageRgba8U(c.width, c.height)),
                lambda context, out, name=cam.name: self._calc_rgb(context, out, name),
                prerequisites_of_calc={self.time_ticket()})
            self.DeclareAbstractOutputPort(
                f"{cam.name}.depth_image", lambda c=cam: AbstractValue.Make(
                    ImageDepth32F(c.width, c.height)),
                lambda context, out, name=cam.name: self._calc_depth(context, out, name),
                prerequisites_of_calc={self.time_ticket()})
        self.DeclareVectorOutputPort("frame_index", 1, self._calc_index,
                                     prerequisites_of_calc={self.time_ticket()})

    @property
    def recording(self) -> Recording:
        return self._recording

    def _index(self, context) -> int:
        return frame_at(self._recording, context.get_time())

    def _calc_rgb(self, context, output, name: str) -> None:
        rgb = self._recording.read_rgb(name, self._index(context))
        image = output.get_mutable_value()
        image.mutable_data[:, :, :3] = rgb
        image.mutable_data[:, :, 3] = 255

    def _calc_depth(self, context, output, name: str) -> None:
        depth = self._recording.read_depth(name, self._index(context))
        output.get_mutable_value().mutable_data[:, :, 0] = depth

    def _calc_index(self, context, output: BasicVector) -> None:
        output.SetAtIndex(0, float(self._index(context)))


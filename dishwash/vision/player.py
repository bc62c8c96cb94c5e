"""Plays a recording back as a source system: each camera's colour and depth image at the
recording's frame times, so a recording has the same interface as the station's cameras."""

from __future__ import annotations

import math
import threading
from concurrent.futures import Future, ThreadPoolExecutor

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
    Each output depends on time only, so Drake's cache reads a frame from disk once. While
    one frame is worked on, two threads read the next one (the frame as far on as the last
    step went; reading a PNG and decoding it let other threads run): `FramesAhead`.
    """

    def __init__(self, recording: Recording):
        super().__init__()
        self._recording = recording
        self._ahead = FramesAhead(recording)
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
        rgb = self._ahead.read("rgb", name, self._index(context))
        image = output.get_mutable_value()
        image.mutable_data[:, :, :3] = rgb
        image.mutable_data[:, :, 3] = 255

    def _calc_depth(self, context, output, name: str) -> None:
        depth = self._ahead.read("depth", name, self._index(context))
        output.get_mutable_value().mutable_data[:, :, 0] = depth

    def _calc_index(self, context, output: BasicVector) -> None:
        output.SetAtIndex(0, float(self._index(context)))


class FramesAhead:
    """A recording's images read on two threads, one frame ahead: reading frame i starts
    every camera's images of frame i and of i + (i - the frame read before), and keeps
    nothing older. An image is what `Recording.read_rgb` / `read_depth` return, and an
    error reading one is raised when that image is asked for."""

    def __init__(self, recording: Recording, threads: int = 2):
        self._recording = recording
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="frames-ahead")
        self._lock = threading.Lock()
        self._futures: dict[int, dict[tuple[str, str], Future]] = {}
        self._last: int | None = None

    def _start(self, index: int) -> None:
        if index in self._futures or not 0 <= index < self._recording.meta.frame_count:
            return
        self._futures[index] = {
            (kind, cam.name): self._pool.submit(self._reader(kind), cam.name, index)
            for cam in self._recording.cameras for kind in ("rgb", "depth")}

    def _reader(self, kind: str):
        """`Recording.read_rgb` or `read_depth`."""
        return self._recording.read_rgb if kind == "rgb" else self._recording.read_depth

    def read(self, kind: str, camera: str, index: int):
        with self._lock:
            if index != self._last:
                step = index - self._last if self._last is not None and index > self._last \
                    else 1
                self._start(index)
                self._start(index + step)
                self._futures = {i: f for i, f in self._futures.items()
                                 if i in (index, index + step)}
                self._last = index
            future = self._futures.get(index, {}).get((kind, camera))
        if future is None:  # not a frame or a camera of the recording: its own error
            return self._reader(kind)(camera, index)
        return future.result()

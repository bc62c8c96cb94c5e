"""The faucet's mechanics and its water stream.

The lever is a revolute joint with damping (in the kitchen model); this system adds the
detent notches at its off and on angles and shows the water stream: a cylinder from the
outlet down to the sink, present while the lever is past its on angle (as the paper models
water). The stream is geometry of its own SceneGraph source; when the water is off it is
parked far below the floor, out of every camera's view.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Cylinder, FramePoseVector, GeometryFrame, Rgba, SceneGraph
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, LeafSystem

from dishwash.world.kitchens import KitchenSpec
from dishwash.world.scene_geometry import register_visible

#: Render label of the water stream in label images.
WATER_LABEL = 900
WATER_RGBA = Rgba(0.70, 0.85, 1.0, 0.6)
PARKED = RigidTransform([0.0, 0.0, -50.0])


def detent_torque(angle: float, k: KitchenSpec) -> float:
    """Torque of the notches: a spring toward the off or the on angle within its width."""
    for notch in (k.lever_off, k.lever_on + 0.05):
        if abs(angle - notch) < k.detent_width:
            return -k.detent_stiffness * (angle - notch)
    return 0.0


def water_on(angle: float, k: KitchenSpec) -> bool:
    return angle >= k.lever_on


def stream_length(k: KitchenSpec) -> float:
    """From the outlet down to the sink's bottom."""
    return float(k.outlet_position[2] - k.sink_bottom_z)


def stream_axis_hits(points_W: np.ndarray, k: KitchenSpec, margin: float) -> np.ndarray:
    """Which points lie inside the stream's cylinder widened by `margin`."""
    out = k.outlet_position
    d = np.linalg.norm(points_W[:, :2] - out[:2], axis=1)
    return (d < k.stream_radius + margin) & (points_W[:, 2] < out[2]) & (
        points_W[:, 2] > k.sink_bottom_z
    )


class Faucet(LeafSystem):
    """Detent torque on the lever and the water stream's geometry.

    .. pydrake_system::

        name: Faucet
        input_ports:
        - lever_state
        output_ports:
        - detent_torque
        - water_on
        - geometry_pose
    """

    def __init__(self, kitchen: KitchenSpec, scene_graph: SceneGraph):
        super().__init__()
        self._kitchen = kitchen
        self._source_id = scene_graph.RegisterSource("water")
        self._frame_id = scene_graph.RegisterFrame(
            self._source_id, GeometryFrame("water_stream")
        )
        length = stream_length(kitchen)
        register_visible(scene_graph, self._source_id, self._frame_id,
                         Cylinder(kitchen.stream_radius, length),
                         RigidTransform([0, 0, -length / 2]), "water_stream", WATER_RGBA,
                         WATER_LABEL)
        self._lever_port = self.DeclareVectorInputPort("lever_state", 2)
        self.DeclareVectorOutputPort("detent_torque", 1, self._calc_torque)
        self.DeclareVectorOutputPort("water_on", 1, self._calc_water_on)
        self.DeclareAbstractOutputPort(
            "geometry_pose", lambda: AbstractValue.Make(FramePoseVector()), self._calc_pose
        )

    @property
    def source_id(self):
        return self._source_id

    def _angle(self, context) -> float:
        return float(self._lever_port.Eval(context)[0])

    def _calc_torque(self, context, output: BasicVector) -> None:
        output.SetAtIndex(0, detent_torque(self._angle(context), self._kitchen))

    def _calc_water_on(self, context, output: BasicVector) -> None:
        output.SetAtIndex(0, float(water_on(self._angle(context), self._kitchen)))

    def _calc_pose(self, context, output) -> None:
        on = water_on(self._angle(context), self._kitchen)
        X = RigidTransform(self._kitchen.outlet_position) if on else PARKED
        poses = output.get_mutable_value()
        poses.clear()
        poses.set_value(self._frame_id, X)

"""Geometry that lives outside the MultibodyPlant: shapes on frames of a system's own
SceneGraph source, posed by that system (the water stream, the dirt spots)."""

from __future__ import annotations

from pydrake.geometry import (
    FrameId,
    GeometryInstance,
    MakePhongIllustrationProperties,
    PerceptionProperties,
    RenderLabel,
    Rgba,
    SceneGraph,
    Shape,
    SourceId,
)
from pydrake.math import RigidTransform


def register_visible(scene_graph: SceneGraph, source_id: SourceId, frame_id: FrameId,
                     shape: Shape, X_FG: RigidTransform, name: str, rgba: Rgba,
                     label: int) -> None:
    """Registers `shape` on `frame_id` for illustration and for the cameras (colour `rgba`,
    render label `label`); it takes part in no contact."""
    geometry_id = scene_graph.RegisterGeometry(source_id, frame_id,
                                               GeometryInstance(X_FG, shape, name))
    scene_graph.AssignRole(source_id, geometry_id, MakePhongIllustrationProperties(rgba.rgba))
    perception = PerceptionProperties()
    perception.AddProperty("phong", "diffuse", rgba)
    perception.AddProperty("label", "id", RenderLabel(label))
    scene_graph.AssignRole(source_id, geometry_id, perception)

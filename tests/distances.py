"""Signed distances in a planning model, for the planning and execution tests."""

from __future__ import annotations


def distances_to(model, q, name: str, max_distance: float = 1.0) -> dict[str, float]:
    """{body: signed distance (m, without padding)} from each body of the robot (a held object
    counts) at q to the MeshBody `name`, for those within `max_distance`."""
    context = model.checker.UpdatePositions(model.full_q(q))
    query = model.plant.get_geometry_query_input_port().Eval(context)
    inspector = query.inspector()
    out: dict[str, float] = {}
    for p in query.ComputeSignedDistancePairwiseClosestPoints(max_distance):
        a, b = (model.plant.GetBodyFromFrameId(inspector.GetFrameId(g)).name()
                for g in (p.id_A, p.id_B))
        if name in (a, b):
            other = b if a == name else a
            out[other] = min(out.get(other, max_distance), p.distance)
    return out

"""The environment model the planners keep the robot out of, built from the execution
scene's own cameras (paper step i, DESIGN.md "Perception at execution time").

The survey's frames, fused in a signed distance volume (`vision.fusion.tsdf_fuse`), give
the kitchen's cloud; `vision.models.build_meshes` cuts it into convex parts, finely round
the fixtures (there from a finer volume's own surface), with the supports flattened and
the moving fixtures (the lever) left out as bodies of their own; the space round the lever
that no camera saw is added as parts of its own (`perception.unseen_near`). Nothing here
reads the world's ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from pydrake.math import RigidTransform

from dishwash.fileio import atomic_write
from dishwash.manipulation.messages import MeshBody
from dishwash.manipulation.perception import (
    FIXTURE_CLEARANCE,
    FIXTURES,
    IN_ENVIRONMENT,
    flatten_supports,
    unseen_near,
)
from dishwash.vision.fusion import Workspace, tsdf_surface
from dishwash.vision.models import PLANNING_PARTS, build_meshes, environment_model

TRIM = 0.015  # m: environment mesh faces farther than this from its cloud are not there
TSDF_VOXEL = 0.01  # m
FINE_MARGIN = 0.1  # m round the fixtures where the kitchen is decomposed finely
# m: there, its surface is the fused volume's own at this voxel and truncation. Bowl seed 7
# (stop 41): from the kitchen's Poisson surface, 32 % of the faucet's parts stood more than
# 6 mm off the true faucet, 11 % more than 15 mm, and every lever push met them beside the
# spout (52 grasps, 83 pairs tried); from this, 8 % and 1 %, the true faucet outside them by
# 5 mm on 1 % of it (5 % before), and the first pair tried pushed the lever.
FINE_VOXEL, FINE_TRUNCATION = 0.005, 0.015
# m the faucet's parts (those in that box) are grown by. Seen from the front, its 22 mm column
# comes out as a shell, cut back by the lever's keep-out: on cup seed 2 the true column and
# spout stood up to 13 mm outside the reconstruction beside the lever and 21 mm at the back.
# Planned 3 mm clear of it, the hand passed 0.2 mm from the true faucet reaching for the lever
# (and so did link 7 carrying bowl seed 5); grown by 5 mm, 2.5 mm at least on both.
FIXTURE_GROWTH = 0.005


@dataclass(frozen=True)
class EnvironmentModel:
    """The reconstructed kitchen as one body of convex parts, and what it was made of."""

    body: MeshBody
    points: int  # in the cloud it was decomposed from
    parts: int  # convex parts from that cloud
    unseen: int  # parts added for the space round the fixtures that no camera saw


def planning_environment(fused, views: list, depths: list, poses: dict, meshes: dict,
                         work: Path, support_boxes: list) -> EnvironmentModel:
    """The environment model from the survey's fused volume `fused` (`tsdf_fuse` of
    `views`, at TSDF_VOXEL) and each frame's `depths`, with the objects at `poses`
    (`meshes`: their models, in their own frames); `support_boxes` are where the dishes are
    set down (`trajectory.set_down_boxes`). Its parts are written to `work`."""
    cloud = environment_model(flatten_supports(fused), [])
    fixtures = [X.translation() for o, X in poses.items() if o in FIXTURES]
    boxes = [(np.min(fixtures, axis=0) - FINE_MARGIN,
              np.max(fixtures, axis=0) + FINE_MARGIN)] if fixtures else []
    # round the fixtures, the fine volume's own surface (`tsdf_surface`)
    fine = tsdf_surface(views, Workspace(*map(tuple, boxes[0])), FINE_VOXEL,
                        FINE_TRUNCATION) if boxes else None
    # The fixtures that move (the lever), as posed: the hole they leave in the
    # kitchen's surface stays open (they are bodies of their own).
    fixture_points = np.vstack([np.zeros((0, 3))] + [
        poses[o].multiply(meshes[o].vertices.T).T
        for o in poses if o in FIXTURES and o not in IN_ENVIRONMENT and o in meshes])
    files = build_meshes(cloud, work, PLANNING_PARTS, trim=TRIM,
                         fine_boxes=boxes,
                         keep_out=(fixture_points, FIXTURE_CLEARANCE),
                         fine_grow=FIXTURE_GROWTH,
                         support_boxes=support_boxes,
                         fine_surface=fine)
    # and the space round the lever that no camera saw (`unseen_near`)
    parts = [trimesh.load(f, force="mesh") for f in files.parts]
    unseen = [part for o in poses if o in FIXTURES and o not in IN_ENVIRONMENT
              and o in meshes for part in unseen_near(
                  depths, meshes[o].copy().apply_transform(poses[o].GetAsMatrix4()), parts)]
    unseen_files = [work / f"unseen_part{i:02d}.obj" for i in range(len(unseen))]
    for f, part in zip(unseen_files, unseen, strict=True):
        atomic_write(f, trimesh.exchange.obj.export_obj(part))
    body = MeshBody("environment", tuple(str(f) for f in [*files.parts, *unseen_files]),
                    RigidTransform(), "world")
    return EnvironmentModel(body, len(cloud.cloud), len(files.parts), len(unseen))

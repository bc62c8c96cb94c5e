"""The robot's own model of the world for planning: the FR3, its hand and the reconstructed
meshes, with a collision checker over the seven arm joints.

Only reconstructed geometry goes in (the convex parts of `MeshBody`s), never the ground-truth
kitchen. World bodies are welded to the world; a held object is welded to the hand's `tcp`
frame and moves with the arm.

Collision filters (declared in SceneGraph, so the checker, `InverseKinematics` and `clearance`
all agree):

- Drake's defaults: bodies joined by a joint, and bodies welded together (the hand, flange and
  fr3_link7, with a held object; all world bodies with each other).
- Arm links two joints apart (fr3_link0-2, 1-3, 2-4, 3-5, 4-6, 5-7): the capsules of the
  generated FR3 model overlap around the joint housing between them in every configuration
  (3-5 around the folded elbow, where the real links clear each other).
- The two fingers (they touch when the hand is closed), and a held object and the fingers
  (they touch by design).
- The bodies named in `touching` and the hand and fingers: the grasp pose is meant to touch the
  object being grasped. The arm links are still checked against it.
- A world body that is `held_only` (the running stream) and the arm, the hand and the fingers:
  only a held object is checked against it.

The finger joints are not planned: they are held at `opening / 2` each. Planning configurations
are the seven arm joints (`q7`); the checker works on the plant's full q, made by `full_q`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from pydrake.common import Parallelism
from pydrake.geometry import (
    CollisionFilterDeclaration,
    Convex,
    GeometrySet,
    ProximityProperties,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex, RigidBody
from pydrake.planning import (
    CollisionCheckerContext,
    RobotDiagram,
    RobotDiagramBuilder,
    SceneGraphCollisionChecker,
)

from dishwash.manipulation.messages import MeshBody
from dishwash.world.fr3 import FINGER_JOINTS, FR3_JOINTS, HAND_MAX_OPENING, add_fr3_and_hand

logger = logging.getLogger(__name__)

#: Parents a MeshBody may name.
PARENTS = ("world", "hand")
#: Configuration distance (rad) between the checker's samples along an edge.
EDGE_STEP = 0.02
#: Padding (m) between robot bodies.
SELF_PADDING = 0.001
#: Extra padding (m) the planner keeps: between the checker's samples along an edge the
#: distance dips by up to about 1 mm (EDGE_STEP), so a path planned with this margin is free
#: at the model's padding at any resolution.
PLANNING_MARGIN = 0.002
#: The hand's finger bodies.
_FINGERS = ("fr3_leftfinger", "fr3_rightfinger")
#: The arm's links below the wrist (the wrist, the hand and the fingers go near what the
#: hand touches), padded by `arm_padding`.
_ARM_LINKS = tuple(f"fr3_link{i}" for i in range(1, 7))
#: Arm link pairs whose capsules always overlap (two joints apart).
_NEIGHBOUR_LINKS = tuple((f"fr3_link{i}", f"fr3_link{i + 2}") for i in range(6))
_SERIAL = Parallelism(1)
_RGBA = {"world": (0.6, 0.6, 0.65, 0.5), "hand": (0.9, 0.6, 0.2, 0.7)}


class PlanningModel:
    """The FR3 and hand with reconstructed meshes, as a `RobotDiagram` with a
    `SceneGraphCollisionChecker`. Built by `build_planning_model`; not thread-safe (it uses the
    checker's implicit context of the calling thread).

    Attributes: `diagram` (RobotDiagram), `plant`, `scene_graph`, `checker`; `fr3`, `hand` and
    `environment` (model instances; a held object belongs to `hand`); `tcp` (the hand's tcp
    frame); `lower`, `upper` (arm joint limits, rad); `arm_indices`, `finger_indices` (in the
    plant's q); `opening` (m); `padding` (m, robot-environment); `body_names` (MeshBody names
    by parent); `held_only` (the world MeshBodies only a held object is checked against);
    `reach_origin` (fr3_joint1's origin in W) and `reach` (an upper bound on the
    distance from there to the tcp, m); `arm_padding` (m, between the arm's links and the
    environment).
    """

    def __init__(self, diagram: RobotDiagram, checker: SceneGraphCollisionChecker,
                 fr3: ModelInstanceIndex, hand: ModelInstanceIndex,
                 environment: ModelInstanceIndex, opening: float, padding: float,
                 body_names: dict[str, tuple[str, ...]], finger_padding: float | None = None,
                 held_only: tuple[str, ...] = (), arm_padding: float | None = None):
        self.diagram = diagram
        self.plant: MultibodyPlant = diagram.plant()
        self.scene_graph = diagram.scene_graph()
        self.checker = checker
        self.fr3, self.hand, self.environment = fr3, hand, environment
        self.opening, self.padding = float(opening), float(padding)
        self.body_names = body_names
        self.finger_padding = finger_padding
        self.arm_padding = self.padding if arm_padding is None else float(arm_padding)
        self.held_only = tuple(held_only)
        plant = self.plant
        self.tcp = plant.GetFrameByName("tcp", hand)
        arm = [plant.GetJointByName(n, fr3) for n in FR3_JOINTS]
        fingers = [plant.GetJointByName(n, hand) for n in FINGER_JOINTS]
        self.arm_indices = np.array([j.position_start() for j in arm])
        self.finger_indices = np.array([j.position_start() for j in fingers])
        self.lower = np.array([j.position_lower_limits()[0] for j in arm])
        self.upper = np.array([j.position_upper_limits()[0] for j in arm])
        for a in (self.lower, self.upper, self.arm_indices, self.finger_indices):
            a.setflags(write=False)
        self._ik_context = None
        self._q_fixed = np.zeros(plant.num_positions())
        self._q_fixed[self.finger_indices] = self.opening / 2
        self.reach_origin, self.reach = self._reach_bound(arm)

    def _reach_bound(self, arm) -> tuple[np.ndarray, float]:
        """Joint origins are fixed in both bodies a revolute joint joins, so the chain of
        distances between consecutive origins (and on to the tcp) bounds the reach."""
        context = self.plant.CreateDefaultContext()
        points = [j.frame_on_child().CalcPoseInWorld(context).translation() for j in arm]
        points.append(self.tcp.CalcPoseInWorld(context).translation())
        reach = float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))
        return points[0], reach

    @property
    def ik_context(self) -> CollisionCheckerContext:
        """A standalone checker context for IK's distance constraints, made once (about 8 ms
        each; an IK problem is built for every pose solved)."""
        if self._ik_context is None:
            self._ik_context = self.checker.MakeStandaloneModelContext()
        return self._ik_context

    def full_q(self, q7) -> np.ndarray:
        """The plant's full q (arm joints, fingers at opening / 2)."""
        q7 = np.asarray(q7, dtype=float)
        if q7.shape != (7,):
            raise ValueError(f"an arm configuration has 7 joints, got shape {q7.shape}")
        q = self._q_fixed.copy()
        q[self.arm_indices] = q7
        return q

    def arm_q(self, q) -> np.ndarray:
        """The seven arm joints of a full plant q."""
        return np.asarray(q, dtype=float)[self.arm_indices]

    def config_free(self, q7) -> bool:
        """Collision-free (with the padding) at q7? Joint limits are not checked."""
        return bool(self.checker.CheckConfigCollisionFree(self.full_q(q7)))

    def edge_free(self, q7a, q7b) -> bool:
        """The checker's edge check: q7a to q7b, straight in joint space, sampled every
        `EDGE_STEP` rad (Euclidean)."""
        return bool(self.checker.CheckEdgeCollisionFree(self.full_q(q7a), self.full_q(q7b)))

    def path_free(self, path, step: float = 0.01) -> bool:
        """Every waypoint and a sample at most `step` rad (Euclidean) apart along every segment
        collision-free? Segment by segment, stopping at the first collision (serially: an
        OpenMP batch costs about 7 ms to start on 2 cores, more than it saves here)."""
        if step <= 0:
            raise ValueError(f"path_free: step must be positive, got {step}")
        path = np.atleast_2d(np.asarray(path, dtype=float))
        segments = zip(path[:-1], path[1:], strict=True) if len(path) > 1 else [path[:1]]
        for segment in segments:
            configs = [self.full_q(q) for q in densify(np.vstack(segment), step)]
            if not all(self.checker.CheckConfigsCollisionFree(configs, _SERIAL)):
                return False
        return True

    def clearance(self, q7, max_distance: float = 1.0) -> float:
        """The smallest signed distance (m, without padding, negative in penetration) between
        the robot (with a held object) and everything it is checked against: the other robot
        bodies and the reconstructed environment. `max_distance` when nothing is nearer."""
        plant_context = self.checker.UpdatePositions(self.full_q(q7))
        query = self.plant.get_geometry_query_input_port().Eval(plant_context)
        pairs = query.ComputeSignedDistancePairwiseClosestPoints(max_distance)
        return min((p.distance for p in pairs), default=float(max_distance))

    def X_WG(self, q7) -> RigidTransform:
        """Pose of the hand's tcp frame in the world at q7."""
        plant_context = self.checker.UpdatePositions(self.full_q(q7))
        return self.tcp.CalcPoseInWorld(plant_context)

    def body(self, name: str) -> RigidBody:
        """The plant body of a MeshBody."""
        for parent, names in self.body_names.items():
            if name in names:
                instance = self.hand if parent == "hand" else self.environment
                return self.plant.GetBodyByName(name, instance)
        raise ValueError(f"no MeshBody named {name!r}; bodies: {self.body_names}")

    @contextmanager
    def margin(self, margin: float, held: float = 0.0, environment: float = 0.0):
        """Within the block, the checker's robot-environment and robot-robot paddings are
        the model's plus `margin` (m) (0: the model's own, also inside another block), the
        robot-environment ones (the fingers' too) raised by `environment` (m) more, and a
        held object's padding to the world bodies (but those `held_only`) by `held` (m)
        more; the previous paddings are restored on exit."""
        saved = np.array(self.checker.GetPaddingMatrix(), copy=True)
        kitchen = margin + environment  # m more between the robot and the environment
        self.checker.SetPaddingAllRobotEnvironmentPairs(self.padding + kitchen)
        self.checker.SetPaddingAllRobotRobotPairs(SELF_PADDING + margin)
        self._set_arm_padding(kitchen)
        self._set_finger_padding(kitchen)
        if held:
            world = self._kitchen_bodies()
            for name in self.body_names.get("hand", ()):
                for body in world:
                    self.checker.SetPaddingBetween(self.body(name), body,
                                                   self.padding + kitchen + held)
        try:
            yield self
        finally:
            self.checker.SetPaddingMatrix(saved)

    def _kitchen_bodies(self) -> list[RigidBody]:
        """The world MeshBodies' plant bodies, but those `held_only`."""
        return [self.body(n) for n in self.body_names.get("world", ())
                if n not in self.held_only]

    def _set_arm_padding(self, margin: float = 0.0) -> None:
        """The arm links' own padding to the environment's bodies (but those `held_only`)."""
        if self.arm_padding == self.padding:
            return
        world = self._kitchen_bodies()
        for link in _ARM_LINKS:
            body = self.plant.GetBodyByName(link, self.fr3)
            for other in world:
                self.checker.SetPaddingBetween(body, other, self.arm_padding + margin)

    def _set_finger_padding(self, margin: float = 0.0) -> None:
        """The fingers' own padding to the environment's bodies, if the model has one."""
        if self.finger_padding is None:
            return
        for finger in _FINGERS:
            body = self.plant.GetBodyByName(finger, self.hand)
            for name in self.body_names.get("world", ()):
                self.checker.SetPaddingBetween(body, self.body(name),
                                               self.finger_padding + margin)

    def within_limits(self, q7, tolerance: float = 1e-9) -> bool:
        """All seven joints within [lower, upper] (give or take `tolerance` rad)?"""
        q7 = np.asarray(q7, dtype=float)
        return bool(np.all(q7 >= self.lower - tolerance) and np.all(q7 <= self.upper + tolerance))


def densify(path, max_step: float) -> np.ndarray:
    """The path's waypoints with samples added so consecutive ones are at most `max_step`
    apart (Euclidean in joint space); each segment is split evenly."""
    path = np.atleast_2d(np.asarray(path, dtype=float))
    if len(path) == 0:
        raise ValueError("densify: empty path")
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / max_step)))
        s = np.arange(1, n + 1)[:, None] / n
        segment = a + s * (b - a)
        segment[-1] = b
        out.append(segment)
    return np.vstack(out)


def _validate(bodies: Sequence[MeshBody], opening: float, padding: float,
              touching: Sequence[str]) -> None:
    if not 0.0 <= opening <= HAND_MAX_OPENING:
        raise ValueError(f"build_planning_model: opening must be in [0, {HAND_MAX_OPENING}] m, "
                         f"got {opening}")
    if padding < 0:
        raise ValueError(f"build_planning_model: padding must be >= 0, got {padding}")
    names = [b.name for b in bodies]
    for b in bodies:
        if b.parent not in PARENTS:
            raise ValueError(f"MeshBody {b.name!r}: parent {b.parent!r}; valid: {PARENTS}")
        if b.held_only and b.parent != "world":
            raise ValueError(f"MeshBody {b.name!r}: held_only, but its parent is {b.parent!r}; "
                             "only a world body can be")
        if not b.parts:
            raise ValueError(f"MeshBody {b.name!r}: no convex parts")
        if names.count(b.name) > 1:
            raise ValueError(f"MeshBody {b.name!r}: the name is used twice")
        for part in b.parts:
            if not Path(part).is_file():
                raise ValueError(f"MeshBody {b.name!r}: part file {part} does not exist")
    world = {b.name for b in bodies if b.parent == "world"}
    for name in touching:
        if name not in world:
            raise ValueError(f"build_planning_model: touching names {name!r}, which is not a "
                             f"world MeshBody; world bodies: {sorted(world)}")


def _add_mesh_body(plant: MultibodyPlant, instance: ModelInstanceIndex, body: MeshBody,
                   parent_frame) -> RigidBody:
    rigid = plant.AddRigidBody(body.name, instance)
    plant.WeldFrames(parent_frame, rigid.body_frame(), body.X_PB)
    rgba = np.array(_RGBA[body.parent])
    for i, part in enumerate(body.parts):
        shape = Convex(Path(part))
        plant.RegisterCollisionGeometry(rigid, RigidTransform(), shape, f"{body.name}_part{i:02d}",
                                        ProximityProperties())
        plant.RegisterVisualGeometry(rigid, RigidTransform(), shape,
                                     f"{body.name}_visual{i:02d}", rgba)
    return rigid


def build_planning_model(*, X_WBase: RigidTransform, bodies: Sequence[MeshBody],
                         opening: float = 0.08, padding: float = 0.005,
                         touching: Sequence[str] = (),
                         finger_padding: float | None = None,
                         arm_padding: float | None = None) -> PlanningModel:
    """The planning model of the FR3 (base at X_WBase), its hand (fingers held at `opening`)
    and the reconstructed `bodies`: a `RobotDiagram` (continuous plant) and a
    `SceneGraphCollisionChecker` with `padding` (m) between robot and environment.

    `touching`: names of world bodies the hand and fingers may touch (the object being
    grasped); their collisions with the hand and the fingers are filtered, the arm links are
    still checked against them. `finger_padding` (m, may be negative): the fingers' own
    padding to the world bodies in the checker (a pinch of a flat dish rests the fingertips
    on the reconstructed counter; `solve_ik`'s distance constraint, on the checker's padded
    distances, sees it too). `arm_padding` (m, >= 0, default `padding`): the arm links' own
    padding to the world bodies (below the wrist; the hand must come near what it touches,
    the arm need not, and the PD-controlled arm leaves its planned path by up to 0.02 rad).
    Raises ValueError on a bad body, opening or padding.
    """
    start = time.perf_counter()
    bodies = tuple(bodies)
    touching = tuple(touching)
    _validate(bodies, opening, padding, touching)
    if arm_padding is not None and arm_padding < 0:
        raise ValueError(f"build_planning_model: arm_padding must be >= 0, got {arm_padding}")
    builder = RobotDiagramBuilder(time_step=0.0)
    plant = builder.plant()
    fr3, hand = add_fr3_and_hand(plant, X_WBase)
    environment = plant.AddModelInstance("environment")
    tcp = plant.GetFrameByName("tcp", hand)
    added = {"world": [], "hand": []}
    for body in bodies:
        if body.parent == "world":
            rigid = _add_mesh_body(plant, environment, body, plant.world_frame())
        else:
            rigid = _add_mesh_body(plant, hand, body, tcp)
        added[body.parent].append(rigid)
    plant.Finalize()

    def geometries(*rigid: RigidBody) -> GeometrySet:
        return GeometrySet([g for b in rigid for g in plant.GetCollisionGeometriesForBody(b)])

    fingers = [plant.GetBodyByName(n, hand) for n in _FINGERS]
    hand_body = plant.GetBodyByName("fr3_hand", hand)
    declaration = CollisionFilterDeclaration()
    for a, b in _NEIGHBOUR_LINKS:
        declaration.ExcludeBetween(geometries(plant.GetBodyByName(a, fr3)),
                                   geometries(plant.GetBodyByName(b, fr3)))
    declaration.ExcludeBetween(geometries(fingers[0]), geometries(fingers[1]))
    if added["hand"]:
        declaration.ExcludeBetween(geometries(*added["hand"]), geometries(*fingers))
    grasped = [r for r in added["world"] if r.name() in touching]
    if grasped:
        declaration.ExcludeBetween(geometries(*grasped), geometries(hand_body, *fingers))
    held_only = {b.name for b in bodies if b.held_only}
    if held_only:
        held = {r.index() for r in added["hand"]}
        declaration.ExcludeBetween(
            geometries(*(r for r in added["world"] if r.name() in held_only)),
            geometries(*(plant.get_body(i) for m in (fr3, hand)
                         for i in plant.GetBodyIndices(m) if i not in held)))
    builder.scene_graph().collision_filter_manager().Apply(declaration)
    diagram = builder.Build()

    checker = SceneGraphCollisionChecker(
        model=diagram, robot_model_instances=[fr3, hand], edge_step_size=EDGE_STEP,
        env_collision_padding=padding, self_collision_padding=SELF_PADDING)
    names = {k: tuple(r.name() for r in v) for k, v in added.items()}
    model = PlanningModel(diagram, checker, fr3, hand, environment, opening, padding, names,
                          finger_padding, tuple(sorted(held_only)), arm_padding)
    model._set_arm_padding()
    model._set_finger_padding()
    parts = sum(len(b.parts) for b in bodies)
    logger.info("planning model: %d bodies, %d convex parts, built in %.0f ms",
                len(bodies), parts, 1e3 * (time.perf_counter() - start))
    return model


def arm_vector(q, name: str) -> np.ndarray:
    """q as a float (7,) array of the arm's joints (IK seeds, RRT-Connect's ends); a
    ValueError naming the argument `name` otherwise."""
    q = np.asarray(q, dtype=float)
    if q.shape != (7,) or not np.all(np.isfinite(q)):
        raise ValueError(f"{name}: 7 finite joint positions expected, got {q!r}")
    return q

"""The scene a human demonstration is recorded in: the station's kitchen, dishes, water, dirt
and cameras, with the human hand instead of the robot. Nothing in it is simulated: a script
sets the hand, the dishes and the lever frame by frame and the cameras render what it set.

.. pydrake_system::

    name: DemoScene
    output_ports:
    - camera0.rgb_image
    - camera0.depth_image
    - camera0.label_image
    - ...
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from pydrake.geometry import CollisionFilterDeclaration
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.framework import Diagram, DiagramBuilder

from dishwash.world.assembly import WorldFacts, add_world, export_cameras
from dishwash.world.dishes import profile_mesh
from dishwash.world.faucet import PARKED, water_on
from dishwash.world.hand import Grip, HandKinematics, hand_sdf
from dishwash.world.kitchens import KitchenSpec
from dishwash.world.washing import WashState

CONTACT_DISTANCE = 0.003  # m: closer than this counts as touching
KITCHEN_PARTS = ("counter", "sink", "faucet", "outlet", "rack")


def _raycaster(mesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices), o3d.core.float32),
                        o3d.core.Tensor(np.asarray(mesh.faces), o3d.core.uint32))
    return scene


def _stream_hits(scene, X_WO: RigidTransform, kitchen: KitchenSpec) -> bool:
    """Whether the falling stream (five rays over its cross-section) meets the dish before
    it reaches the sink."""
    out = kitchen.outlet_position
    r = kitchen.stream_radius
    starts = out + np.array([[0, 0, 0], [r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0]])
    X_OW = X_WO.inverse()
    origins = X_OW.multiply(starts.T).T
    direction = X_OW.rotation().multiply([0.0, 0.0, -1.0])
    rays = np.hstack([origins, np.tile(direction, (5, 1))]).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return bool((t < out[2] - kitchen.sink_bottom_z).any())


class DemoScene(WorldFacts, Diagram):
    """The demonstration's scene; see the module docstring."""

    def __init__(self, scenario):
        super().__init__()
        self._scenario = scenario
        builder = DiagramBuilder()
        self._world = add_world(builder, scenario, self._add_hand)
        export_cameras(builder, self._world)
        builder.BuildInto(self)
        self.set_name("demo_scene")
        self.hand_kinematics = HandKinematics()
        plant = self._world.plant
        self._lever = plant.GetJointByName("lever_joint")
        self._palm = plant.GetBodyByName("palm", self._hand)
        self._dish_rays = {n: _raycaster(profile_mesh(s)) for n, s in self._world.dishes.items()}
        self._body_owner = {}
        for i in range(plant.num_bodies()):
            body = plant.get_body(BodyIndex(i))
            instance = plant.GetModelInstanceName(body.model_instance())
            owner = "hand" if instance == "human_hand" else body.name()
            self._body_owner[int(body.index())] = owner

    def _add_hand(self, plant, scene_graph, kitchen: KitchenSpec) -> None:
        self._hand = Parser(plant).AddModelsFromString(hand_sdf(), "sdf")[0]
        bodies = [plant.get_body(i) for i in plant.GetBodyIndices(self._hand)]
        scene_graph.collision_filter_manager().Apply(CollisionFilterDeclaration().ExcludeWithin(
            plant.CollectRegisteredGeometries(bodies)))

    # --- what the script sets -------------------------------------------------------------

    def _plant_context(self, context):
        return self._world.plant.GetMyMutableContextFromRoot(context)

    def set_hand(self, context, X_WH: RigidTransform | None, grip: Grip) -> None:
        """Poses the hand (None: out of sight)."""
        plant, pc = self._world.plant, self._plant_context(context)
        plant.SetFreeBodyPose(pc, self._palm, PARKED if X_WH is None else X_WH)
        self.hand_kinematics.set_grip(plant, pc, grip, self._hand)

    def set_dish(self, context, name: str, X_WO: RigidTransform | None) -> None:
        """Poses a dish (None: out of sight)."""
        plant = self._world.plant
        offset = RigidTransform([0, 0, -5.0 - list(self._world.dishes).index(name)])
        plant.SetFreeBodyPose(self._plant_context(context), plant.GetBodyByName(name),
                              PARKED.multiply(offset) if X_WO is None else X_WO)

    def set_lever(self, context, angle: float) -> None:
        self._lever.set_angle(self._plant_context(context), angle)

    def lever_angle(self, context) -> float:
        return self._lever.get_angle(self._plant_context(context))

    def water_running(self, context) -> bool:
        return water_on(self.lever_angle(context), self._world.kitchen)

    def body_pose(self, context, name: str) -> RigidTransform:
        """A body's pose in the world (a dish, 'lever', or a kitchen part)."""
        plant = self._world.plant
        return plant.EvalBodyPoseInWorld(self._plant_context(context), plant.GetBodyByName(name))

    def X_WLever(self, context, angle: float) -> RigidTransform:
        """The lever body's pose at `angle` (the context is left as it was)."""
        plant, pc = self._world.plant, self._plant_context(context)
        old = self._lever.get_angle(pc)
        self._lever.set_angle(pc, angle)
        X = plant.EvalBodyPoseInWorld(pc, plant.GetBodyByName("lever"))
        self._lever.set_angle(pc, old)
        return X

    def set_wash(self, context, state: WashState) -> None:
        """Sets the dirt and the water (as `wash` left them at some instant)."""
        w = self._world
        w.washing.GetMyMutableContextFromRoot(context).SetAbstractState(
            w.washing.state_index, state)

    def wash(self, context, dt: float) -> WashState:
        """Advances dirt and water by dt with the dishes where they are now."""
        w = self._world
        wc = w.washing.GetMyMutableContextFromRoot(context)
        old = wc.get_abstract_state(w.washing.state_index).get_value()
        poses = w.plant.get_body_poses_output_port().Eval(self._plant_context(context))
        new = w.washing.step(old, poses, self.water_running(context), dt)
        self.set_wash(context, new)
        return new

    # --- what the cameras and the ground truth read ---------------------------------------

    def contacts(self, context) -> set[tuple[str, str]]:
        """Pairs (sorted names) closer than CONTACT_DISTANCE: the hand, the dishes, the lever
        and the kitchen's parts; a dish in the stream touches 'water'."""
        pairs = set()
        for a, b, _, _ in self._close_pairs(context, CONTACT_DISTANCE):
            if a != b and not (a in KITCHEN_PARTS and b in KITCHEN_PARTS):
                pairs.add(tuple(sorted((a, b))))
        if self.water_running(context):
            plant = self._world.plant
            pc = self._plant_context(context)
            for name, scene in self._dish_rays.items():
                X = plant.EvalBodyPoseInWorld(pc, plant.GetBodyByName(name))
                if _stream_hits(scene, X, self._world.kitchen):
                    pairs.add(tuple(sorted((name, "water"))))
        return pairs

    def touch_points(self, context, a: str, b: str,
                     distance: float = CONTACT_DISTANCE) -> np.ndarray:
        """Where `a` touches `b`: the witness points on `a` (world frame, N x 3) of the
        geometry pairs of the two closer than `distance`."""
        points = []
        for owner_A, owner_B, p, query in self._close_pairs(context, distance):
            if (owner_A, owner_B) == (a, b):
                points.append(query.GetPoseInWorld(p.id_A).multiply(p.p_ACa))
            elif (owner_A, owner_B) == (b, a):
                points.append(query.GetPoseInWorld(p.id_B).multiply(p.p_BCb))
        return np.array(points).reshape(-1, 3)

    def _close_pairs(self, context, distance: float):
        """(owner of A, owner of B, SignedDistancePair, query object) for every geometry
        pair closer than `distance`."""
        w = self._world
        query = w.scene_graph.get_query_output_port().Eval(
            w.scene_graph.GetMyContextFromRoot(context))
        inspector = query.inspector()
        for p in query.ComputeSignedDistancePairwiseClosestPoints(distance):
            yield (self._owner(w.plant, inspector, p.id_A),
                   self._owner(w.plant, inspector, p.id_B), p, query)

    def _owner(self, plant, inspector, geometry_id) -> str:
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(geometry_id))
        return self._body_owner[int(body.index())]

    def render(self, context, camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(RGB uint8 HxWx3, depth uint16 mm HxW with 0 = no reading, label int16 HxW)."""
        rgb = self.GetOutputPort(f"{camera}.rgb_image").Eval(context).data[:, :, :3]
        depth = self.GetOutputPort(f"{camera}.depth_image").Eval(context).data[:, :, 0].copy()
        depth[depth == np.iinfo(np.uint16).max] = 0  # beyond range reads as no depth
        label = self.GetOutputPort(f"{camera}.label_image").Eval(context).data[:, :, 0]
        return np.array(rgb), depth, np.array(label)

    # --- facts -----------------------------------------------------------------------------

    def initial_dish_pose(self, name: str) -> RigidTransform:
        plant = self._world.plant
        return plant.GetDefaultFloatingBaseBodyPose(plant.GetBodyByName(name))

    def initial_lever_angle(self) -> float:
        return self._lever.get_default_angle()

    def dirt_points(self, dish: str) -> tuple[np.ndarray, np.ndarray]:
        return self._world.washing.dirt_points(dish)

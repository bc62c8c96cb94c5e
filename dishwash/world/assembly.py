"""The parts every simulated scene shares: the kitchen, the dishes, the faucet and its water,
dirt, and the cameras, added to a DiagramBuilder around one MultibodyPlant.

The sim station adds the FR3 to this world; the demonstration scene adds the human hand.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import (
    LightParameter,
    MakeRenderEngineVtk,
    RenderEngineVtkParams,
    SceneGraph,
)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant
from pydrake.multibody.tree import BodyIndex, ModelInstanceIndex
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraConfig, RgbdSensor

from dishwash.world.cameras import camera_configs, intrinsic_matrix
from dishwash.world.dishes import DishSpec, dish_sdf, get_dish
from dishwash.world.faucet import WATER_LABEL, Faucet
from dishwash.world.kitchens import KitchenSpec, get_kitchen, kitchen_sdf
from dishwash.world.washing import Washing

DEPTH_UNIT = 0.001  # metres per depth count
AGENTS = ("fr3", "hand", "human_hand")  # model instances labelled as a whole


@dataclass(frozen=True)
class CameraCalibration:
    """What a recording stores of each camera."""

    name: str
    width: int
    height: int
    K: np.ndarray  # 3x3 intrinsics
    X_WC: np.ndarray  # 4x4 camera pose in the world
    depth_unit: float = DEPTH_UNIT


@dataclass
class World:
    """Handles to what `add_world` built."""

    plant: MultibodyPlant
    scene_graph: SceneGraph
    kitchen: KitchenSpec
    dishes: dict[str, DishSpec]
    kitchen_instance: ModelInstanceIndex
    faucet: Faucet
    washing: Washing
    camera_configs: list[CameraConfig]
    calibration: list[CameraCalibration]
    sensors: dict[str, RgbdSensor]


def dish_pose(kitchen: KitchenSpec, xyz, rpy_deg) -> RigidTransform:
    """A placement's pose; with two numbers the dish stands on the counter."""
    z = kitchen.counter_height if len(xyz) == 2 else xyz[2]
    return RigidTransform(RollPitchYaw(np.radians(rpy_deg)), [xyz[0], xyz[1], z + 1e-4])


def kitchen_lighting() -> RenderEngineVtkParams:
    """A ceiling light over the counter, a window light from the room toward the wall, and
    a dim light at each camera."""
    params = RenderEngineVtkParams()
    params.lights = [
        LightParameter(type="directional", frame="world", direction=[0.3, 0.2, -1.0],
                       intensity=0.75),
        LightParameter(type="directional", frame="world", direction=[1.0, -0.2, -0.4],
                       intensity=0.5),
        LightParameter(type="directional", frame="camera", direction=[0, 0, 1], intensity=0.3),
    ]
    return params


def add_world(builder: DiagramBuilder, scenario, add_agent: Callable[
        [MultibodyPlant, SceneGraph, KitchenSpec], None], with_dishes: bool = True) -> World:
    """Adds the plant (named `plant`), the kitchen, the agent (`add_agent` is called before
    Finalize), the scenario's dishes, the faucet, dirt and water, and the cameras."""
    kitchen = get_kitchen(scenario.kitchen)
    dishes = {d.name: get_dish(d.dish) for d in scenario.dishes} if with_dishes else {}
    plant, scene_graph = AddMultibodyPlant(scenario.plant_config, builder)
    plant.set_name("plant")
    parser = Parser(plant)
    kitchen_instance = parser.AddModelsFromString(kitchen_sdf(kitchen), "sdf")[0]
    # The lever is held by its detents and damping; its own weight is negligible.
    plant.set_gravity_enabled(kitchen_instance, False)
    add_agent(plant, scene_graph, kitchen)
    for name, spec in dishes.items():
        parser.AddModelsFromString(dish_sdf(name, spec), "sdf")
    plant.Finalize()
    plant.GetJointByName("lever_joint").set_default_angle(scenario.lever_angle)
    for d in scenario.dishes if with_dishes else ():
        plant.SetDefaultFloatingBaseBodyPose(plant.GetBodyByName(d.name),
                                             dish_pose(kitchen, d.xyz, d.rpy_deg))
    faucet, washing = _add_effects(builder, plant, scene_graph, kitchen, kitchen_instance,
                                   dishes, scenario.random_seed)
    configs, calibration, sensors = _add_cameras(builder, scene_graph, kitchen,
                                                 scenario.cameras)
    return World(plant, scene_graph, kitchen, dishes, kitchen_instance, faucet, washing,
                 configs, calibration, sensors)


def _add_effects(builder, plant, sg, kitchen, kitchen_instance, dishes, seed):
    faucet = builder.AddNamedSystem("faucet", Faucet(kitchen, sg))
    builder.Connect(plant.get_state_output_port(kitchen_instance),
                    faucet.GetInputPort("lever_state"))
    builder.Connect(faucet.GetOutputPort("detent_torque"),
                    plant.get_actuation_input_port(kitchen_instance))
    builder.Connect(faucet.GetOutputPort("geometry_pose"),
                    sg.get_source_pose_port(faucet.source_id))
    washing = builder.AddNamedSystem("washing", Washing(plant, sg, kitchen, dishes, seed))
    builder.Connect(plant.get_body_poses_output_port(), washing.GetInputPort("body_poses"))
    builder.Connect(faucet.GetOutputPort("water_on"), washing.GetInputPort("water_on"))
    builder.Connect(washing.GetOutputPort("geometry_pose"),
                    sg.get_source_pose_port(washing.source_id))
    builder.Connect(washing.GetOutputPort("spatial_forces"),
                    plant.get_applied_spatial_force_input_port())
    return faucet, washing


def _add_cameras(builder, sg, kitchen, rig):
    configs = camera_configs(kitchen, rig)
    calibration, sensors = [], {}
    for config in configs:
        if not sg.HasRenderer(config.renderer_name):
            sg.AddRenderer(config.renderer_name, MakeRenderEngineVtk(kitchen_lighting()))
        color, depth = config.MakeCameras()
        X_WC = config.X_PB.GetDeterministicValue()
        # Rendered on demand (no periodic capture): a simulation that reads no image port
        # renders nothing.
        sensor = builder.AddNamedSystem(f"rgbd_sensor_{config.name}",
                                        RgbdSensor(sg.world_frame_id(), X_WC, color, depth))
        builder.Connect(sg.get_query_output_port(), sensor.query_object_input_port())
        sensors[config.name] = sensor
        calibration.append(CameraCalibration(
            config.name, config.width, config.height,
            intrinsic_matrix(color), X_WC.GetAsMatrix4()))
    return configs, calibration, sensors


def export_cameras(builder: DiagramBuilder, world: World) -> None:
    """Exports `{camera}.rgb_image`, `.depth_image` (uint16 mm) and `.label_image`."""
    for name, sensor in world.sensors.items():
        builder.ExportOutput(sensor.color_image_output_port(), f"{name}.rgb_image")
        builder.ExportOutput(sensor.depth_image_16U_output_port(), f"{name}.depth_image")
        builder.ExportOutput(sensor.label_image_output_port(), f"{name}.label_image")


def labels(plant: MultibodyPlant) -> dict[int, str]:
    """Render label -> what it marks: kitchen parts and dishes by body name, the robot and the
    human hand by model instance ('fr3', 'hand', 'human_hand'), and 'water'."""
    out = {WATER_LABEL: "water"}
    for i in range(1, plant.num_bodies()):
        body = plant.get_body(BodyIndex(i))
        instance = plant.GetModelInstanceName(body.model_instance())
        out[i] = instance if instance in AGENTS else body.name()
    return out


class WorldFacts:
    """What a Diagram built around a `World` (in `self._world`) tells downstream code."""

    _world: World

    @property
    def kitchen(self) -> KitchenSpec:
        return self._world.kitchen

    @property
    def dishes(self) -> dict[str, DishSpec]:
        return dict(self._world.dishes)

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self._world.camera_configs]

    def camera_calibration(self) -> list[CameraCalibration]:
        return list(self._world.calibration)

    def labels(self) -> dict[int, str]:
        """Render label -> what it marks: kitchen parts and dishes by body name, the robot
        and the human hand by model instance, and 'water'."""
        return labels(self._world.plant)

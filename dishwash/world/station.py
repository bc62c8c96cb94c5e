"""The simulated FR3 station: the kitchen, the dishes, the FR3 with its hand, water, eight
RGB-D cameras, and the robot's own controllers, behind the ports every downstream stage uses.

.. pydrake_system::

    name: SimStation
    input_ports:
    - fr3.position
    - fr3.velocity
    - hand.position
    - hand.force_limit
    output_ports:
    - fr3.position_measured
    - fr3.velocity_estimated
    - fr3.torque_commanded
    - hand.state_measured
    - camera0.rgb_image
    - camera0.depth_image
    - camera0.label_image
    - ...
    - world_state (sim only: ground truth, for task checks and scorers)

Depth images are uint16 millimetres (depth unit 0.001 m), as the D435 gives them; label
images hold the render label of each pixel's body (`SimStation.labels()`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.geometry import (
    CollisionFilterDeclaration,
    LightParameter,
    MakeRenderEngineVtk,
    RenderEngineVtkParams,
)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import Demultiplexer
from pydrake.systems.sensors import RgbdSensor

from dishwash.config import Scenario
from dishwash.world.cameras import camera_configs
from dishwash.world.controllers import HandController, add_fr3_controller, set_fr3_pd_gains
from dishwash.world.dishes import DishSpec, dish_sdf, get_dish
from dishwash.world.faucet import WATER_LABEL, Faucet
from dishwash.world.fr3 import FINGER_JOINTS, add_fr3_and_hand
from dishwash.world.kitchens import KitchenSpec, get_kitchen, kitchen_sdf
from dishwash.world.washing import Washing
from dishwash.world.world_state import WorldStateReporter

DEPTH_UNIT = 0.001  # metres per depth count


@dataclass(frozen=True)
class CameraCalibration:
    """What a recording stores of each camera."""

    name: str
    width: int
    height: int
    K: np.ndarray  # 3x3 intrinsics
    X_WC: np.ndarray  # 4x4 camera pose in the world
    depth_unit: float = DEPTH_UNIT


def dish_pose(kitchen: KitchenSpec, xyz, rpy_deg) -> RigidTransform:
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


class SimStation(Diagram):
    """The sim station as a Diagram; see the module docstring for its ports."""

    def __init__(self, scenario: Scenario):
        super().__init__()
        self._scenario = scenario
        self._kitchen = get_kitchen(scenario.kitchen)
        self._dishes: dict[str, DishSpec] = {d.name: get_dish(d.dish) for d in scenario.dishes}
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlant(scenario.plant_config, builder)
        plant.set_name("plant")
        self._plant, self._scene_graph = plant, scene_graph
        self._add_models(builder)
        self._add_effects(builder)
        self._add_controllers(builder)
        self._add_cameras(builder)
        reporter = builder.AddNamedSystem(
            "world_state", WorldStateReporter(plant, self._fr3, self._hand, list(self._dishes)))
        builder.Connect(plant.get_state_output_port(), reporter.GetInputPort("plant_state"))
        builder.Connect(plant.get_body_poses_output_port(), reporter.GetInputPort("body_poses"))
        builder.Connect(plant.get_body_spatial_velocities_output_port(),
                        reporter.GetInputPort("body_spatial_velocities"))
        builder.Connect(plant.get_contact_results_output_port(),
                        reporter.GetInputPort("contact_results"))
        builder.Connect(self._faucet.GetOutputPort("water_on"), reporter.GetInputPort("water_on"))
        builder.Connect(self._washing.GetOutputPort("wash_state"),
                        reporter.GetInputPort("wash_state"))
        builder.ExportOutput(reporter.get_output_port(), "world_state")
        builder.BuildInto(self)
        self.set_name("sim_station")

    # --- building ---------------------------------------------------------------------------

    def _add_models(self, builder: DiagramBuilder) -> None:
        plant, k = self._plant, self._kitchen
        parser = Parser(plant)
        self._kitchen_instance = parser.AddModelsFromString(kitchen_sdf(k), "sdf")[0]
        # The lever is held by its detents and damping; its own weight is negligible.
        plant.set_gravity_enabled(self._kitchen_instance, False)
        self._fr3, self._hand = add_fr3_and_hand(plant, k.X_WRobotBase)
        set_fr3_pd_gains(plant, self._fr3)
        for name, spec in self._dishes.items():
            parser.AddModelsFromString(dish_sdf(name, spec), "sdf")
        # The robot's own links never push on each other in the simulation (its controller's
        # job, and the planner's); they still collide with everything else.
        robot_bodies = [plant.get_body(i) for inst in (self._fr3, self._hand)
                        for i in plant.GetBodyIndices(inst)]
        self._scene_graph.collision_filter_manager().Apply(
            CollisionFilterDeclaration().ExcludeWithin(
                plant.CollectRegisteredGeometries(robot_bodies)))
        plant.Finalize()
        s = self._scenario
        plant.SetDefaultPositions(self._fr3, np.asarray(s.q0, float))
        for joint in FINGER_JOINTS:
            plant.GetJointByName(joint, self._hand).set_default_translation(0.04)
        plant.GetJointByName("lever_joint").set_default_angle(s.lever_angle)
        for d in s.dishes:
            plant.SetDefaultFloatingBaseBodyPose(plant.GetBodyByName(d.name),
                                         dish_pose(k, d.xyz, d.rpy_deg))

    def _add_effects(self, builder: DiagramBuilder) -> None:
        plant, sg = self._plant, self._scene_graph
        self._faucet = builder.AddNamedSystem("faucet", Faucet(self._kitchen, sg))
        builder.Connect(plant.get_state_output_port(self._kitchen_instance),
                        self._faucet.GetInputPort("lever_state"))
        builder.Connect(self._faucet.GetOutputPort("detent_torque"),
                        plant.get_actuation_input_port(self._kitchen_instance))
        builder.Connect(self._faucet.GetOutputPort("geometry_pose"),
                        sg.get_source_pose_port(self._faucet.source_id))
        self._washing = builder.AddNamedSystem(
            "washing", Washing(plant, sg, self._kitchen, self._dishes, self._scenario.random_seed))
        builder.Connect(plant.get_body_poses_output_port(),
                        self._washing.GetInputPort("body_poses"))
        builder.Connect(self._faucet.GetOutputPort("water_on"),
                        self._washing.GetInputPort("water_on"))
        builder.Connect(self._washing.GetOutputPort("geometry_pose"),
                        sg.get_source_pose_port(self._washing.source_id))
        builder.Connect(self._washing.GetOutputPort("spatial_forces"),
                        plant.get_applied_spatial_force_input_port())

    def _add_controllers(self, builder: DiagramBuilder) -> None:
        plant, fr3, hand = self._plant, self._fr3, self._hand
        desired, self._control_plant = add_fr3_controller(builder, plant, fr3, hand)
        builder.ExportInput(desired.get_input_port(0), "fr3.position")
        builder.ExportInput(desired.get_input_port(1), "fr3.velocity")
        split = builder.AddNamedSystem("fr3_state", Demultiplexer([7, 7]))
        builder.Connect(plant.get_state_output_port(fr3), split.get_input_port())
        builder.ExportOutput(split.get_output_port(0), "fr3.position_measured")
        builder.ExportOutput(split.get_output_port(1), "fr3.velocity_estimated")
        builder.ExportOutput(plant.get_net_actuation_output_port(fr3), "fr3.torque_commanded")
        hand_controller = builder.AddNamedSystem("hand_controller", HandController())
        builder.Connect(plant.get_state_output_port(hand), hand_controller.GetInputPort("state"))
        builder.Connect(hand_controller.GetOutputPort("generalized_force"),
                        plant.get_actuation_input_port(hand))
        builder.ExportInput(hand_controller.GetInputPort("position"), "hand.position")
        builder.ExportInput(hand_controller.GetInputPort("force_limit"), "hand.force_limit")
        builder.ExportOutput(hand_controller.GetOutputPort("state_measured"),
                             "hand.state_measured")

    def _add_cameras(self, builder: DiagramBuilder) -> None:
        sg = self._scene_graph
        self._camera_configs = camera_configs(self._kitchen, self._scenario.cameras)
        self._calibration = []
        for config in self._camera_configs:
            if not sg.HasRenderer(config.renderer_name):
                sg.AddRenderer(config.renderer_name, MakeRenderEngineVtk(kitchen_lighting()))
            color, depth = config.MakeCameras()
            X_WC = config.X_PB.GetDeterministicValue()
            # Rendered on demand (no periodic capture), so a simulation that reads no image
            # port renders nothing.
            sensor = builder.AddNamedSystem(
                f"rgbd_sensor_{config.name}",
                RgbdSensor(sg.world_frame_id(), X_WC, color, depth))
            builder.Connect(sg.get_query_output_port(), sensor.query_object_input_port())
            builder.ExportOutput(sensor.color_image_output_port(), f"{config.name}.rgb_image")
            builder.ExportOutput(sensor.depth_image_16U_output_port(),
                                 f"{config.name}.depth_image")
            builder.ExportOutput(sensor.label_image_output_port(), f"{config.name}.label_image")
            self._calibration.append(CameraCalibration(
                config.name, config.width, config.height,
                np.array(color.core().intrinsics().intrinsic_matrix()), X_WC.GetAsMatrix4()))

    # --- what downstream code may ask ------------------------------------------------------

    def plant(self):
        return self._plant

    def scene_graph(self):
        return self._scene_graph

    @property
    def scenario(self) -> Scenario:
        return self._scenario

    @property
    def kitchen(self) -> KitchenSpec:
        return self._kitchen

    @property
    def dishes(self) -> dict[str, DishSpec]:
        return dict(self._dishes)

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self._camera_configs]

    def camera_calibration(self) -> list[CameraCalibration]:
        return list(self._calibration)

    def labels(self) -> dict[int, str]:
        """Render label -> what it marks: kitchen parts, dishes, 'fr3', 'hand', 'water'."""
        plant = self._plant
        out = {WATER_LABEL: "water"}
        for i in range(1, plant.num_bodies()):
            body = plant.get_body(BodyIndex(i))
            instance = plant.GetModelInstanceName(body.model_instance())
            out[i] = instance if instance in ("fr3", "hand") else body.name()
        return out


def make_sim_station(*, scenario: Scenario) -> SimStation:
    """The sim station for `scenario` (see `SimStation`)."""
    return SimStation(scenario)



def hold_still(station: SimStation, context, q=None, opening: float = 0.08,
               force: float = 40.0) -> None:
    """Fixes the station's inputs to hold the arm at `q` (default: the scenario's q0) with the
    hand at `opening`: what a robot does when nobody commands it."""
    q = np.asarray(station.scenario.q0 if q is None else q, float)
    station.GetInputPort("fr3.position").FixValue(context, q)
    station.GetInputPort("fr3.velocity").FixValue(context, np.zeros(7))
    station.GetInputPort("hand.position").FixValue(context, [opening])
    station.GetInputPort("hand.force_limit").FixValue(context, [force])

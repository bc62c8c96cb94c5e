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
    - query_object (sim only: SceneGraph's geometry, for visualizers such as Meshcat)

Depth images are uint16 millimetres (depth unit 0.001 m), as the D435 gives them; label
images hold the render label of each pixel's body (`SimStation.labels()`).
"""

from __future__ import annotations

import numpy as np
from pydrake.geometry import CollisionFilterDeclaration
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import Demultiplexer

from dishwash.config import Scenario
from dishwash.world.assembly import (
    DEPTH_UNIT,
    CameraCalibration,
    WorldFacts,
    add_world,
    dish_pose,
    export_cameras,
)
from dishwash.world.controllers import HandController, add_fr3_controller, set_fr3_pd_gains
from dishwash.world.fr3 import FINGER_JOINTS, add_fr3_and_hand
from dishwash.world.kitchens import KitchenSpec
from dishwash.world.world_state import WorldStateReporter

__all__ = ["DEPTH_UNIT", "CameraCalibration", "SimStation", "dish_pose", "hold_still",
           "make_sim_station"]


class SimStation(WorldFacts, Diagram):
    """The sim station as a Diagram; see the module docstring for its ports."""

    def __init__(self, scenario: Scenario):
        super().__init__()
        self._scenario = scenario
        builder = DiagramBuilder()
        self._world = add_world(builder, scenario, self._add_robot)
        plant = self._world.plant
        plant.SetDefaultPositions(self._fr3, np.asarray(scenario.q0, float))
        for joint in FINGER_JOINTS:
            plant.GetJointByName(joint, self._hand).set_default_translation(0.04)
        self._add_controllers(builder)
        export_cameras(builder, self._world)
        self._add_world_state(builder)
        # Sim only, as in Drake's hardware_sim station: what a visualizer draws.
        builder.ExportOutput(self._world.scene_graph.get_query_output_port(), "query_object")
        builder.BuildInto(self)
        self.set_name("sim_station")

    def _add_robot(self, plant, scene_graph, kitchen: KitchenSpec) -> None:
        self._fr3, self._hand = add_fr3_and_hand(plant, kitchen.X_WRobotBase)
        set_fr3_pd_gains(plant, self._fr3)
        # The Franka Hand's one motor drives both fingers through a rack: they move together,
        # symmetric about the tcp. Free of each other (each force-limited at the same force),
        # the pair and what it held slid sideways together; letting go, one finger then
        # stayed on the dish and dragged it (cup seed 7, traced at stop 27).
        left, right = (plant.GetJointByName(name, self._hand) for name in FINGER_JOINTS)
        plant.AddCouplerConstraint(left, right, gear_ratio=1.0)
        # The robot's own links never push on each other in the simulation (its controller's
        # job, and the planner's); they still collide with everything else.
        robot_bodies = [plant.get_body(i) for inst in (self._fr3, self._hand)
                        for i in plant.GetBodyIndices(inst)]
        scene_graph.collision_filter_manager().Apply(
            CollisionFilterDeclaration().ExcludeWithin(
                plant.CollectRegisteredGeometries(robot_bodies)))

    def _add_controllers(self, builder: DiagramBuilder) -> None:
        plant, fr3, hand = self._world.plant, self._fr3, self._hand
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

    def _add_world_state(self, builder: DiagramBuilder) -> None:
        w = self._world
        plant = w.plant
        reporter = builder.AddNamedSystem(
            "world_state", WorldStateReporter(plant, self._fr3, self._hand, list(w.dishes)))
        builder.Connect(plant.get_state_output_port(), reporter.GetInputPort("plant_state"))
        builder.Connect(plant.get_body_poses_output_port(), reporter.GetInputPort("body_poses"))
        builder.Connect(plant.get_body_spatial_velocities_output_port(),
                        reporter.GetInputPort("body_spatial_velocities"))
        builder.Connect(plant.get_contact_results_output_port(),
                        reporter.GetInputPort("contact_results"))
        builder.Connect(w.faucet.GetOutputPort("water_on"), reporter.GetInputPort("water_on"))
        builder.Connect(w.washing.GetOutputPort("wash_state"),
                        reporter.GetInputPort("wash_state"))
        builder.ExportOutput(reporter.get_output_port(), "world_state")

    # --- what downstream code may ask ------------------------------------------------------

    def plant(self):
        return self._world.plant

    def scene_graph(self):
        return self._world.scene_graph

    @property
    def scenario(self) -> Scenario:
        return self._scenario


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

"""Grasp physics: a scripted joint-space motion closes the hand on the bowl's rim, lifts it
10 cm (commanded) and the bowl stays in the hand for 3 s."""

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from dishwash.manipulation.grasps import grasps_at
from dishwash.world.dishes import get_dish, profile_mesh
from dishwash.world.fr3 import FINGER_JOINTS
from dishwash.world.station import make_sim_station
from dishwash.world.tasks import TaskMonitor, held_by_both_fingers, task_for

from conftest import small
from scripted import add_joint_script, rim_grasp, solve_tcp_ik

LIFT = 0.10


def _pinch_and_lift(builder, station, q0, X_grasp: RigidTransform, opening: float, times):
    """Scripts the station's arm from q0 to 8 cm above the tcp pose X_grasp, down onto it,
    and LIFT up again (the key configurations at `times`: q0, above twice, the grasp twice,
    lifted twice), the hand open at `opening` until it closes between 6.2 and 6.8 s."""

    def above(dz):
        return RigidTransform(X_grasp.rotation(), X_grasp.translation() + [0, 0, dz])

    q_pre = solve_tcp_ik(station, above(0.08), q0)
    q_grasp = solve_tcp_ik(station, X_grasp, q_pre)
    q_lift = solve_tcp_ik(station, above(LIFT), q_grasp)
    add_joint_script(builder, station, times,
                     [q0, q_pre, q_pre, q_grasp, q_grasp, q_lift, q_lift],
                     [0, 6.2, 6.8, times[-1]], [opening, opening, 0.0, 0.0], force=40.0)


@pytest.fixture(scope="module")
def grasp_run():
    scenario = small(cameras=1, width=64, height=48)
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", make_sim_station(scenario=scenario))
    plant = station.plant()
    X_WB = plant.GetDefaultFloatingBaseBodyPose(plant.GetBodyByName("bowl"))
    X_grasp = rim_grasp(X_WB, station.dishes["bowl"], station.kitchen.robot_base)
    _pinch_and_lift(builder, station, np.asarray(scenario.q0), X_grasp, 0.08,
                    [0, 3.0, 4.0, 6.0, 7.0, 9.0, 12.0])
    monitor = builder.AddNamedSystem("tasks", TaskMonitor(task_for(station)))
    builder.Connect(station.GetOutputPort("world_state"), monitor.GetInputPort("world_state"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    simulator = Simulator(diagram, context)
    station_context = station.GetMyContextFromRoot(context)
    plant_context = plant.GetMyContextFromRoot(context)
    fingers = [plant.GetJointByName(name) for name in FINGER_JOINTS]
    log, finger_log = [], []
    for t in np.arange(0.0, 12.0001, 0.25):
        simulator.AdvanceTo(t)
        state = station.GetOutputPort("world_state").Eval(station_context)
        X_WT = plant.GetFrameByName("tcp").CalcPoseInWorld(plant_context)
        log.append((t, state, X_WT.inverse().multiply(state.X_WO["bowl"])))
        finger_log.append([j.get_translation(plant_context) for j in fingers])
    success = monitor.GetOutputPort("success").Eval(monitor.GetMyContextFromRoot(context))
    return X_WB, log, success, np.array(finger_log)


def test_bowl_is_lifted_and_held_for_3_s(grasp_run):
    X_WB, log, success, _ = grasp_run
    rest_z = X_WB.translation()[2]
    hold = [(t, s, X_TO) for t, s, X_TO in log if t >= 9.0]
    assert len(hold) >= 12  # 3 s of holding
    for t, state, _ in hold:
        assert held_by_both_fingers(state, "bowl"), (t, state.contacts)
        # clear of the counter; the soft Polymetis gains let the arm sag under the bowl's
        # weight, so the bowl rises less than the commanded 10 cm
        assert state.X_WO["bowl"].translation()[2] > rest_z + 0.04, t
        assert state.hand_opening > 0.004  # the wall is between the pads
    # No slip: the bowl's pose in the hand stays put while it is held.
    X_first = hold[0][2]
    for _, _, X_TO in hold[1:]:
        assert np.linalg.norm(X_TO.translation() - X_first.translation()) < 0.003
        angle = np.arccos(np.clip((np.trace(X_first.rotation().inverse().multiply(
            X_TO.rotation()).matrix()) - 1) / 2, -1, 1))
        assert angle < np.radians(2)
    assert success["Pick"]
    assert not success["Place"] and not success["F-On"] and not success["All"]


def test_bowl_rested_until_grasped(grasp_run):
    X_WB, log, _, _ = grasp_run
    for t, state, _ in log:
        if t <= 6.0:
            np.testing.assert_allclose(state.X_WO["bowl"].translation(), X_WB.translation(),
                                       atol=0.003)


def test_the_fingers_move_together(grasp_run):
    """The Franka Hand's fingers are geared to one motor: closed on the rim (the bowl's
    weight to one side of it) and lifting, they stay symmetric about the tcp (free of each
    other, they slid 2.3 mm apart with the rim between them)."""
    *_, fingers = grasp_run
    assert fingers[:, 0].min() < 0.01  # closed on the 4 mm wall
    np.testing.assert_allclose(fingers[:, 0], fingers[:, 1], atol=1e-4)


def test_the_forks_pinch_from_above_holds_it_lifted():
    """The pinch `grasps_at` plans on the fork lying on the counter (its true mesh; the
    counter its support), scripted in the station: closed on the handle where the
    demonstrator held it, lifted 10 cm and held 5 s, the fork turns less than 3 degrees in
    the fingers. (A pinch tilted 12 degrees about the closing line let it fall at the lift,
    README stop 31.)"""
    scenario = small(cameras=1, width=64, height=48, extra=(
        ", noise: clean, dishes: [{name: fork, dish: orange_fork, xyz: [0.21, -0.458], "
        "rpy_deg: [0, 0, 99.4]}]"))
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", make_sim_station(scenario=scenario))
    plant = station.plant()
    X_WF = plant.GetDefaultFloatingBaseBodyPose(plant.GetBodyByName("fork"))
    mesh = profile_mesh(get_dish("orange_fork")).subdivide_to_size(0.004)
    grasps = grasps_at(mesh, [-0.045, 0.0, 0.004], X_WF, support=0.0)
    assert grasps and all(g.support for g in grasps)
    _pinch_and_lift(builder, station, np.asarray(scenario.q0),
                    X_WF.multiply(grasps[0].X_OG), grasps[0].opening,
                    [0, 3.0, 4.0, 6.0, 7.5, 9.5, 14.0])
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    simulator = Simulator(diagram, context)
    plant_context = plant.GetMyContextFromRoot(context)
    fork, tcp = plant.GetBodyByName("fork"), plant.GetFrameByName("tcp")

    def in_hand():
        return tcp.CalcPoseInWorld(plant_context).InvertAndCompose(
            plant.EvalBodyPoseInWorld(plant_context, fork))

    simulator.AdvanceTo(7.5)  # closed on the handle
    held = in_hand()
    simulator.AdvanceTo(14.0)
    turned = held.rotation().InvertAndCompose(in_hand().rotation()).ToAngleAxis().angle()
    assert plant.EvalBodyPoseInWorld(plant_context, fork).translation()[2] > \
        X_WF.translation()[2] + LIFT - 0.02
    assert np.degrees(turned) < 3.0

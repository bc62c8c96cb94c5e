import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator

from dishwash.world.dishes import DISHES, bowl_capacity, dirt_points
from dishwash.world.faucet import detent_torque, water_on
from dishwash.world.kitchens import KITCHENS
from dishwash.world.station import hold_still, make_sim_station
from dishwash.world.washing import (
    WASH_TIME,
    DishWash,
    _Dish,
    step_dish,
)

from conftest import small

LAB = KITCHENS["lab"]
BOWL = DISHES["blue_bowl"]


def test_detent_pulls_into_the_notches():
    assert detent_torque(LAB.lever_off + 0.05, LAB) < 0
    assert detent_torque(LAB.lever_off - 0.05, LAB) > 0
    on_notch = LAB.lever_on + 0.05
    assert detent_torque(on_notch - 0.05, LAB) > 0
    assert detent_torque(on_notch + 0.05, LAB) < 0
    assert detent_torque(0.5 * (LAB.lever_off + LAB.lever_on), LAB) == 0.0


def test_water_runs_past_the_on_angle():
    assert not water_on(LAB.lever_on - 1e-3, LAB)
    assert water_on(LAB.lever_on, LAB)


def _dish(spec=BOWL, seed=0):
    points, normals = dirt_points(spec, seed)
    return _Dish("bowl", spec, 1, points, normals, bowl_capacity(spec))


def _under_stream(dish, spot=0, tilt=0.0):
    """The bowl's pose that puts dirt spot `spot` on the stream's axis, 5 cm under the outlet."""
    R = RollPitchYaw(tilt, 0, 0).ToRotationMatrix()
    p = R.multiply(dish.points_O[spot])
    out = LAB.outlet_position
    return RigidTransform(R, [out[0] - p[0], out[1] - p[1], out[2] - 0.12 - p[2]])


def test_dirt_washes_after_enough_time_under_running_water():
    dish = _dish()
    state = DishWash(np.zeros(len(dish.points_O)))
    X = _under_stream(dish)
    for _ in range(int(0.5 * WASH_TIME / 0.01)):
        state = step_dish(state, dish, X, True, LAB, 0.01)
    assert not state.washed[0]
    for _ in range(int(0.6 * WASH_TIME / 0.01)):
        state = step_dish(state, dish, X, True, LAB, 0.01)
    assert state.washed[0]
    assert state.water > 0  # the bowl filled while upright under the stream


def test_no_washing_with_the_water_off():
    dish = _dish()
    state = DishWash(np.zeros(len(dish.points_O)))
    for _ in range(300):
        state = step_dish(state, dish, _under_stream(dish), False, LAB, 0.01)
    assert not state.washed.any() and state.water == 0


def test_pouring_empties_the_bowl():
    dish = _dish()
    full = DishWash(np.zeros(len(dish.points_O)), dish.capacity)
    upright = step_dish(full, dish, RigidTransform([0.2, -0.4, 0.9]), False, LAB, 0.01)
    assert upright.water == pytest.approx(dish.capacity)
    tipped = RigidTransform(RollPitchYaw(np.radians(40), 0, 0), [0.2, -0.4, 0.9])
    half = step_dish(full, dish, tipped, False, LAB, 0.01)
    assert 0 < half.water < dish.capacity
    flipped = RigidTransform(RollPitchYaw(np.radians(130), 0, 0), [0.2, -0.4, 0.9])
    assert step_dish(full, dish, flipped, False, LAB, 0.01).water == 0.0


def test_station_lever_push_turns_water_on_and_detent_holds_it():
    station = make_sim_station(scenario=small(cameras=8, width=160, height=120))
    context = station.CreateDefaultContext()
    hold_still(station, context)
    plant = station.plant()
    plant_context = plant.GetMyContextFromRoot(context)
    lever = plant.GetJointByName("lever_joint")
    push = np.zeros(plant.num_velocities())
    push[lever.velocity_start()] = 0.4  # N m, a finger pushing the lever
    plant.get_applied_generalized_force_input_port().FixValue(plant_context, push)
    simulator = Simulator(station, context)
    labels = {name: label for label, name in station.labels().items()}

    def water_pixels():
        return sum(int((station.GetOutputPort(f"{n}.label_image").Eval(context).data
                        == labels["water"]).sum()) for n in station.camera_names)

    state = station.GetOutputPort("world_state")
    assert not state.Eval(context).water_on and water_pixels() == 0
    simulator.AdvanceTo(0.5)
    assert lever.get_angle(plant_context) > station.kitchen.lever_on
    assert state.Eval(context).water_on
    assert water_pixels() > 20  # the stream is visible
    # Let go: the detent keeps the lever on.
    plant.get_applied_generalized_force_input_port().FixValue(plant_context, 0 * push)
    simulator.AdvanceTo(1.5)
    assert state.Eval(context).water_on
    # Push it back: water off, stream gone.
    plant.get_applied_generalized_force_input_port().FixValue(plant_context, -push)
    simulator.AdvanceTo(2.5)
    assert not state.Eval(context).water_on and water_pixels() == 0


def test_station_washes_a_bowl_held_under_the_stream():
    """A bowl standing in the sink with a dirt spot under the running water."""
    scenario = small(cameras=1)
    spot = dirt_points(BOWL, scenario.random_seed)[0][0]
    out = LAB.outlet_position
    xyz = [out[0] - spot[0], out[1] - spot[1], LAB.sink_bottom_z]
    scenario = small(cameras=1, extra=(
        f", lever_angle: {LAB.lever_on + 0.05}, dishes: [{{name: bowl, dish: blue_bowl, "
        f"xyz: [{xyz[0]}, {xyz[1]}, {xyz[2]}]}}]"))
    station = make_sim_station(scenario=scenario)
    context = station.CreateDefaultContext()
    hold_still(station, context)
    state = station.GetOutputPort("world_state")
    assert state.Eval(context).dirt_left["bowl"] == BOWL.dirt_count
    Simulator(station, context).AdvanceTo(WASH_TIME + 0.3)
    final = state.Eval(context)
    assert final.water_on
    assert final.dirt_left["bowl"] < BOWL.dirt_count
    assert final.water["bowl"] > 0

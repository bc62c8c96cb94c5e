"""The demonstration sets each dish down in the rack (recording/script.py `rack_rest`) where
it rests: let go there in the simulated kitchen, it stays, flat and in the rack."""

import math

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator

from dishwash.recording.script import rack_rest, rack_turn
from dishwash.recording.synth import demo_scenario
from dishwash.world.dishes import DISHES
from dishwash.world.station import hold_still, make_sim_station
from dishwash.world.tasks import in_rack, task_for
from dishwash.world.washing import tilt

from conftest import small


def settle(task: str, jitter_x: float) -> tuple[RigidTransform, RigidTransform, bool]:
    """Where the script sets `task`'s dish down in the lab's rack (moved by `jitter_x`), and
    where the dish is after 1 s let go there; and whether the Place check holds."""
    station = make_sim_station(
        scenario=demo_scenario(small(cameras=1, width=32, height=24), task))
    spec_task = task_for(station)
    context = station.CreateDefaultContext()
    hold_still(station, context)
    placement = station.scenario.dishes[0]
    spec = DISHES[placement.dish]
    R = rack_turn(spec, RollPitchYaw(np.radians(placement.rpy_deg)).ToRotationMatrix())
    X_set = RigidTransform(R, rack_rest(spec_task.kitchen, spec, R,
                                        np.array([jitter_x, 0.0, 0.0])))
    plant = station.plant()
    body = plant.GetBodyByName(spec_task.dish)
    plant_context = plant.GetMyContextFromRoot(context)
    plant.SetFreeBodyPose(plant_context, body, X_set)
    Simulator(station, context).AdvanceTo(1.0)
    X_end = plant.EvalBodyPoseInWorld(plant_context, body)
    state = station.GetOutputPort("world_state").Eval(context)
    return X_set, X_end, in_rack(state, spec_task)


# The demonstration's jitter is 1 cm (sigma); the lab's wires are 4.8 cm apart, one 2.4 cm
# from the rack's centre. The demonstration of wash_fork at seed 1 drew 2.1 cm: the fork lay
# along that wire and rolled off it onto its side, 27 degrees, in every run of its policy;
# it goes in across the wires now.
@pytest.mark.parametrize("task, jitter_x", [
    ("wash_bowl", 0.0), ("wash_bowl", 0.024), ("wash_cup", 0.024), ("wash_cup", -0.01),
    ("wash_fork", 0.0), ("wash_fork", 0.021), ("wash_fork", -0.012),
])
def test_a_dish_set_down_in_the_rack_stays_where_it_was_put(task, jitter_x):
    X_set, X_end, placed = settle(task, jitter_x)
    assert placed
    if task == "wash_fork":  # across the wires (they run along y)
        assert abs(X_end.rotation().col(0)[1]) < 0.1
    assert math.degrees(tilt(X_end.rotation())) < 3.0
    # set down onto its support, not dropped onto it
    np.testing.assert_allclose(X_end.translation(), X_set.translation(), atol=0.002)

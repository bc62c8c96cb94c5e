import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator

from dishwash.world.dishes import DISHES, bowl_capacity
from dishwash.world.kitchens import KITCHENS
from dishwash.world.station import make_sim_station
from dishwash.world.tasks import (
    BESIDE_FLAT,
    TaskMonitor,
    TaskProgress,
    TaskSpec,
    kitchen_collisions,
    success,
    update_progress,
)
from dishwash.world.world_state import WorldState

from conftest import small

LAB = KITCHENS["lab"]
BOWL = DISHES["blue_bowl"]
TASK = TaskSpec("bowl", BOWL, LAB, rest_z=LAB.counter_height)
FINGERS = {"fr3_leftfinger", "fr3_rightfinger"}


def state(xyz, *, rpy=(0, 0, 0), water_on=False, contacts=(), dirt=0, water=0.0, speed=0.0):
    c = {"bowl": set(contacts)}
    for other in contacts:
        c.setdefault(other, set()).add("bowl")
    return WorldState(water_on=water_on, X_WO={"bowl": RigidTransform(RollPitchYaw(rpy), xyz)},
                      speed={"bowl": speed}, contacts=c, dirt_left={"bowl": dirt},
                      water={"bowl": water})


RACK = [*LAB.rack_center, LAB.counter_height + 0.012]
COUNTER = [0.2, -0.4, LAB.counter_height]


def run(states):
    p = TaskProgress()
    for s in states:
        p = update_progress(p, s, TASK)
    return success(p, TASK)


def test_the_whole_task():
    r = run([
        state(COUNTER, contacts=["counter"], dirt=6),
        state(COUNTER, water_on=True, contacts=["counter"], dirt=6),
        state([0.2, -0.4, 1.0], water_on=True, contacts=FINGERS, dirt=6),
        state([0.2, 0.0, 1.1], water_on=True, contacts=FINGERS, dirt=0, water=3e-4),
        state([0.2, 0.0, 1.1], rpy=(2.5, 0, 0), water_on=True, contacts=FINGERS, water=0.0),
        state(RACK, water_on=True, contacts=["rack"]),
        state(RACK, contacts=["rack"]),
    ])
    assert r == dict.fromkeys(r, True)


@pytest.mark.parametrize("final, failed", [
    (state(RACK, contacts=["rack", *FINGERS]), "Place"),  # not released
    (state(RACK, contacts=["rack"], speed=0.2), "Place"),  # still moving
    (state(RACK, rpy=(np.pi, 0, 0), contacts=["rack"]), "Place"),  # upside down
    (state(COUNTER, contacts=["counter"]), "Place"),  # not in the rack
    (state(RACK, contacts=["rack"], dirt=1), "Rinse"),  # ketchup left
    (state(RACK, contacts=["rack"], water=0.5 * bowl_capacity(BOWL)), "Rinse"),  # not poured
    (state(RACK, water_on=True, contacts=["rack"]), "F-Off"),  # water left running
])
def test_each_failure(final, failed):
    r = run([
        state(COUNTER, water_on=True, contacts=["counter"]),
        state([0.2, -0.4, 1.0], contacts=FINGERS),
        final,
    ])
    assert not r[failed] and not r["All"]
    assert all(v for k, v in r.items() if k not in (failed, "All"))


def test_pick_needs_both_fingers_and_nothing_else():
    assert not run([state([0.2, -0.4, 1.0], contacts=["fr3_leftfinger"])])["Pick"]
    assert not run([state([0.2, -0.4, 1.0], contacts=[*FINGERS, "sink"])])["Pick"]
    assert not run([state([0.2, -0.4, LAB.counter_height + 0.01], contacts=FINGERS)])["Pick"]
    assert run([state([0.2, -0.4, 1.0], contacts=FINGERS)])["Pick"]


def test_kitchen_collisions_leave_out_the_lever_and_fingers_at_the_dishs_foot():
    """A finger on the counter while it touches the bowl standing there is at the bowl's
    foot (pinching a flat dish, the fingertips are on the counter), as is the hand on the
    lever; the same finger on the counter off the bowl, on the faucet beside it, the hand
    on the counter, or an arm link anywhere are not."""
    def touches(*pairs):
        c = {}
        for a, b in pairs:
            c.setdefault(a, set()).add(b)
            c.setdefault(b, set()).add(a)
        return WorldState(contacts=c)

    at_foot = touches(("bowl", "counter"), ("fr3_leftfinger", "bowl"),
                      ("fr3_leftfinger", "counter"), ("fr3_hand", "lever"))
    assert kitchen_collisions(at_foot, "bowl") == set()
    assert kitchen_collisions(at_foot) == {("fr3_leftfinger", "counter")}
    off = touches(("bowl", "counter"), ("fr3_leftfinger", "counter"),
                  ("fr3_rightfinger", "bowl"), ("fr3_rightfinger", "faucet"),
                  ("fr3_hand", "bowl"), ("fr3_hand", "counter"), ("fr3_link5", "sink"))
    assert kitchen_collisions(off, "bowl") == {
        ("fr3_leftfinger", "counter"), ("fr3_rightfinger", "faucet"),
        ("fr3_hand", "counter"), ("fr3_link5", "sink")}


def test_kitchen_collisions_leave_out_fingers_on_a_support_beside_a_flat_dish():
    """A fork is pinched from the counter with the fingertips pressed on it before they
    close on it, and its fingertips meet the rack's wires before it lands there: a finger
    on the counter or the rack while the hand's pads are within BESIDE_FLAT of the fork's
    length is not counted; one with them farther off is, as is one beside a bowl, the hand
    there, or a finger on the faucet."""
    fork = DISHES["orange_fork"]
    X_WO = {"fork": RigidTransform(RollPitchYaw(0, 0, 0.5), [0.2, -0.4, LAB.counter_height])}

    def touching(tcp_xy, *parts, body="fr3_leftfinger"):
        c = {body: set(parts), "fork": {"counter"}}
        return WorldState(X_WO=X_WO, contacts=c,
                          tcp=np.array([*tcp_xy, LAB.counter_height + 0.01]))

    near = [0.2 + fork.radius + BESIDE_FLAT - 0.005, -0.4]
    far = [0.2 + fork.radius + BESIDE_FLAT + 0.005, -0.4]
    assert kitchen_collisions(touching(near, "counter"), "fork", fork) == set()
    assert kitchen_collisions(touching(near, "rack"), "fork", fork) == set()
    assert kitchen_collisions(touching(far, "counter"), "fork", fork) == {
        ("fr3_leftfinger", "counter")}
    assert kitchen_collisions(touching(near, "counter", "faucet"), "fork", fork) == {
        ("fr3_leftfinger", "faucet")}
    assert kitchen_collisions(touching(near, "counter"), "fork", BOWL) == {
        ("fr3_leftfinger", "counter")}
    assert kitchen_collisions(touching(near, "counter"), "fork") == {
        ("fr3_leftfinger", "counter")}
    hand = touching(near, "counter", body="fr3_hand")
    assert kitchen_collisions(hand, "fork", fork) == {("fr3_hand", "counter")}


def test_monitor_in_a_diagram():
    """Nothing happens in an idle station: every check is false."""
    from pydrake.systems.framework import DiagramBuilder

    from dishwash.world.station import hold_still
    from dishwash.world.tasks import task_for

    builder = DiagramBuilder()
    station = builder.AddSystem(make_sim_station(scenario=small(cameras=1, width=32,
                                                                height=24)))
    monitor = builder.AddSystem(TaskMonitor(task_for(station)))
    builder.Connect(station.GetOutputPort("world_state"), monitor.get_input_port())
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    hold_still(station, station.GetMyContextFromRoot(context))
    Simulator(diagram, context).AdvanceTo(0.2)
    r = monitor.get_output_port().Eval(monitor.GetMyContextFromRoot(context))
    assert r == dict.fromkeys(r, False)
    # the dish where it was put, upright, with all its dirt and no water
    dish = monitor.dish_at_end(monitor.GetMyContextFromRoot(context))
    placement = station.scenario.dishes[0]
    np.testing.assert_allclose(dish["xyz"][:2], placement.xyz[:2], atol=0.01)
    assert dish["tilt_deg"] < 5.0 and dish["water_l"] == 0.0
    assert dish["dirt_left"] == DISHES[placement.dish].dirt_count
    # the hand's tcp, for `beside_flat`: between the fingers, where the hand model puts it
    state = station.GetOutputPort("world_state").Eval(station.GetMyContextFromRoot(context))
    plant = station.plant()
    plant_context = plant.GetMyContextFromRoot(context)
    X_WT = plant.GetFrameByName("tcp").CalcPoseInWorld(plant_context)
    np.testing.assert_allclose(state.tcp, X_WT.translation(), atol=1e-9)

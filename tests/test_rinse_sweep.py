"""The demonstration's rinse (recording/script.py `rinse_sweep`) washes dirt wherever it is."""

import numpy as np
import pytest
from pydrake.math import RigidTransform

from dishwash.recording.script import rinse_sweep, steady
from dishwash.world.dishes import DISHES, bowl_capacity, dirt_points
from dishwash.world.kitchens import KITCHENS
from dishwash.world.washing import WASH_TIME, DishWash, _Dish, step_dish


def test_steady_speeds_up_keeps_its_pace_and_slows_down():
    s = np.linspace(0, 1, 1001)
    u = np.array([steady(x) for x in s])
    assert u[0] == 0 and u[-1] == pytest.approx(1.0)
    v = np.diff(u) / np.diff(s)
    assert np.all(v >= 0)
    assert v[300:700] == pytest.approx(np.full(400, 1 / 0.9))  # the steady pace
    assert v[0] < 0.02 and v[-1] < 0.02  # from rest, to rest


@pytest.mark.parametrize("key", ["blue_bowl", "yellow_cup", "red_bowl"])
def test_the_sweep_washes_the_dirt_of_any_seed(key):
    """Spots drawn by 30 scene seeds, not only the demonstration's: every one is under the
    stream for longer than it takes to wash off, with time to spare for a robot that
    replays the sweep a centimetre off."""
    spec, kitchen = DISHES[key], KITCHENS["lab"]
    points, normals = zip(*(dirt_points(spec, seed) for seed in range(30)), strict=True)
    dish = _Dish(key, spec, 0, np.vstack(points), np.vstack(normals), bowl_capacity(spec))
    at, seconds = rinse_sweep(kitchen, spec, RigidTransform([0.2, -0.4, 0.9]))
    for offset, least in (([0, 0, 0], 1.5 * WASH_TIME), ([0.01, 0.01, 0], WASH_TIME)):
        state = DishWash(np.zeros(len(dish.points_O)))
        for t in np.arange(0.0, seconds, 0.01):
            X = at(steady(t / seconds))
            X = RigidTransform(X.rotation(), X.translation() + offset)
            state = step_dish(state, dish, X, True, kitchen, 0.01)
        assert state.exposure.min() > least, (offset, state.exposure.min())

import json

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from dishwash.learning.contacts import (
    ContactClassifier,
    WaterCylinder,
    changes,
    classify,
    cloud_distance,
    contact_locations,
    drop_short_runs,
    fill_held,
    hysteresis,
    intervals,
)
from dishwash.learning.primitives import PrimitiveSequencer, boundary_error, hand_speed, sequence
from dishwash.vision.fusion import Cloud


def test_cloud_distance():
    a = np.array([[0.0, 0, 0], [1, 0, 0]])
    b = np.array([[0.0, 0.3, 0], [5, 5, 5]])
    assert cloud_distance(a, b) == pytest.approx(0.3)
    assert cloud_distance(a, np.zeros((0, 3))) == float("inf")


def test_dual_threshold_ignores_flicker():
    # approach, flicker around 12-18 mm (between the thresholds), touch, leave with flicker
    d = np.array([50, 30, 18, 12, 16, 11, 8, 5, 5, 9, 12, 14, 11, 19, 25, 40, 18, 12]) / 1000
    states = hysteresis(d, make=0.010, brk=0.020)
    assert changes(states) == 2  # one contact
    assert states.tolist() == [False] * 6 + [True] * 8 + [False] * 4
    single = d < 0.015  # one threshold flickers
    assert changes(single) > 4
    with pytest.raises(ValueError, match="must exceed"):
        hysteresis(d, make=0.02, brk=0.01)


def test_forward_and_reverse_keep_fewer_changes():
    # starts in contact (below brk but above make): forward misses it, reverse keeps it
    d = np.array([15, 15, 15, 30, 30, 30, 5, 5, 30]) / 1000
    forward = hysteresis(d)
    chosen = classify(d)
    assert changes(chosen) <= changes(forward)
    assert chosen.tolist() == hysteresis(d[::-1])[::-1].tolist() or chosen.tolist() == \
        forward.tolist()
    unseen = np.array([5, np.nan, np.nan, 5, 30]) / 1000 * np.array([1, 1, 1, 1, 1])
    assert classify(unseen).tolist() == [True, True, True, True, False]


def test_a_held_object_in_the_air_stays_held():
    hand = np.array([1, 1, 0, 0, 1, 1, 0, 0, 1, 0, 0], bool)
    support = np.array([1, 0, 0, 0, 0, 0, 1, 0, 0, 1, 1], bool)
    # The first gap is in the air (filled); the second touches a support; after the last
    # contact nothing is filled.
    assert fill_held(hand, support).tolist() == [1, 1, 1, 1, 1, 1, 0, 0, 1, 0, 0]


def test_one_frame_glitches_are_dropped():
    d = np.array([30, 30, 4, 30, 30, 4, 4, 4, 30, 4, 4, 4]) / 1000
    assert classify(d).tolist() == [False] * 5 + [True] * 3 + [True] + [True] * 3
    assert drop_short_runs(np.array([0, 1, 0, 0, 1], bool), 2).tolist() == [0, 0, 0, 0, 1]


def test_intervals():
    t = np.arange(6.0)
    assert intervals(np.array([0, 1, 1, 0, 1, 1], bool), t) == [(1.0, 3.0), (4.0, 5.0)]


def test_contact_locations_in_the_object_frame():
    X = RigidTransform(RollPitchYaw(0, 0, np.pi / 2), [1.0, 0, 0])
    rng = np.random.default_rng(0)
    ring = np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 400)) * 0.07,
                            np.sin(np.linspace(0, 2 * np.pi, 400)) * 0.07, np.full(400, 0.05)])
    obj_W = X.multiply(ring.T).T
    # two fingertips pinching the rim at the object's +x point (world: +y of its centre)
    p = X.multiply([0.07, 0, 0.05])
    hand_W = np.vstack([p + [0, 0.012, 0], p - [0, 0.012, 0]]) + rng.normal(0, 1e-4, (2, 3))
    centres = contact_locations(obj_W, hand_W, X)
    assert len(centres) == 1
    np.testing.assert_allclose(centres[0], [0.07, 0, 0.05], atol=0.003)


def test_water_cylinder():
    outlet = np.array([[0.3, 0.0, 1.2], [0.31, 0.01, 1.19], [0.29, -0.01, 1.18]])
    water = WaterCylinder.from_outlet(outlet)
    assert water.distance(np.array([[0.3, 0.0, 1.0]])) == 0.0
    assert water.distance(np.array([[0.4, 0.0, 1.0]])) == pytest.approx(0.1 - 0.012, abs=1e-3)
    with pytest.raises(ValueError, match="no outlet points"):
        WaterCylinder.from_outlet(np.zeros((0, 3)))


def test_sequencer_turns_a_known_timeline_into_the_known_primitives():
    t = np.round(np.arange(0, 10.01, 0.1), 3)
    lever = (t >= 1.0) & (t < 2.0)
    bowl = (t >= 4.0) & (t < 8.0)
    bowl_rack = t >= 7.5
    speed = np.full(len(t), 0.5)
    # At rest where the hand entered (0.6 s) and again before reaching for the lever (0.8,
    # 0.9 s: its home); between the contacts at rest at 2.5 s and 3.1 s, back home at 3.1 s;
    # at rest after the last (8.5, 8.6 s) and again where it left (9.5 s on).
    for when, v in [(0.6, 0.0), (0.8, 0.05), (0.9, 0.02), (2.5, 0.01), (3.1, 0.02),
                    (8.5, 0.01), (8.6, 0.03)]:
        speed[np.isclose(t, when)] = v
    speed[t >= 9.5] = 0.0
    centres = np.column_stack([t, np.zeros_like(t), np.ones_like(t)])
    centres[np.isclose(t, 3.1)] = centres[np.isclose(t, 0.9)]
    prims = sequence(t, {"lever": lever, "bowl": bowl}, {("bowl", "rack"): bowl_rack},
                     start=0.5, hand_speed=speed, hand_centres=centres)
    assert [(p.type, p.object) for p in prims] == [
        ("make_contact", "lever"), ("maintain_contact", "lever"), ("break_contact", "lever"),
        ("make_contact", "bowl"), ("maintain_contact", "bowl"), ("break_contact", "bowl")]
    assert prims[0].start == pytest.approx(0.9) and prims[0].end == pytest.approx(1.0)
    assert prims[2].end == pytest.approx(3.1) == prims[3].start  # back home
    assert prims[4].events == [{"time": 7.5, "with": "rack", "contact": True}]
    assert prims[5].end == pytest.approx(8.5)
    no_speed = sequence(t, {"lever": lever}, start=0.5)
    assert no_speed[0].start == 0.5 and no_speed[-1].end == pytest.approx(10.0)
    with pytest.raises(ValueError, match="one object at a time"):
        sequence(t, {"lever": lever, "bowl": (t > 1.5) & (t < 3)})


def test_boundary_error():
    a = [{"type": "make_contact", "object": "x", "start": 0.0, "end": 1.0}]
    b = [{"type": "make_contact", "object": "x", "start": 0.1, "end": 0.8}]
    assert boundary_error(a, b) == pytest.approx(0.15)
    with pytest.raises(ValueError, match="differ"):
        boundary_error(a, [{**b[0], "object": "y"}])


def test_hand_speed_from_centroids():
    t = np.arange(0, 1.01, 0.1)
    centres = np.column_stack([0.3 * t, np.zeros_like(t), np.ones_like(t)])
    centres[5] = np.nan  # unseen
    speed = hand_speed(t, centres, window=0.2)
    assert speed[2] == pytest.approx(0.3) and np.isnan(speed[4]) and np.isnan(speed[6])


def test_classifier_and_sequencer_systems():
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    builder = DiagramBuilder()
    classifier = builder.AddSystem(ContactClassifier([("bowl", "hand")], period=0.1))
    sequencer = builder.AddSystem(PrimitiveSequencer())
    builder.Connect(classifier.get_output_port(), sequencer.get_input_port())
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    simulator = Simulator(diagram, context)
    bowl = Cloud(np.zeros((1, 3)), np.zeros((1, 3)))
    cc = classifier.GetMyContextFromRoot(context)
    for t, gap in [(0.0, 0.1), (0.1, 0.05), (0.2, 0.005), (0.3, 0.004), (0.4, 0.05)]:
        hand = Cloud(np.array([[gap, 0, 0]]), np.zeros((1, 3)))
        classifier.GetInputPort("object_clouds").FixValue(cc, {"bowl": bowl, "hand": hand})
        simulator.AdvanceTo(t + 0.05)
    prims = sequencer.get_output_port().Eval(sequencer.GetMyContextFromRoot(context))
    assert [p.type for p in prims] == ["make_contact", "maintain_contact", "break_contact"]
    assert prims[1].start == pytest.approx(0.2) and prims[1].end == pytest.approx(0.4)


def test_sequencer_on_a_demo_ground_truth(bowl_demo):
    """The ground-truth contacts of a synthetic demo sequence into its labelled primitives."""
    frames = json.loads((bowl_demo / "ground_truth" / "frames.json").read_text())
    truth = json.loads((bowl_demo / "ground_truth" / "primitives.json").read_text())
    t = np.array([f["t"] for f in frames])
    touching = {obj: np.array([["hand", obj] in f["contacts"] or [obj, "hand"] in f["contacts"]
                               for f in frames]) for obj in ("lever", "bowl")}
    prims = sequence(t, touching, start=truth[0]["start"])
    found = [p.to_json() for p in prims]
    assert [(p["type"], p["object"]) for p in found] == [(p["type"], p["object"]) for p in truth]
    on_off = [(p, q) for p, q in zip(found, truth, strict=True) if p["type"] ==
              "maintain_contact"]
    for p, q in on_off:
        assert abs(p["start"] - q["start"]) <= 0.25 and abs(p["end"] - q["end"]) <= 0.25

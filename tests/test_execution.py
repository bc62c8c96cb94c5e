"""The PolicyExecutor's parts: carrying the demonstrated trajectory into a new scene, push
directions, the IK and path steps on a small scene, and the state machine's clear failure
when an object is missing."""

import json
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from distances import distances_to
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder

from dishwash.manipulation.carried import (
    JOIN_SPEED,
    JOIN_TURN,
    MAX_JUMP,
    IkPlan,
    PlanningModels,
    calmest_join,
    carried_free,
    changes_branch,
    join_jumps,
    sweep,
)
from dishwash.manipulation.execution import SHORT, PolicyExecutor
from dishwash.manipulation.follow import (
    AIR_TILT,
    _raised_joins,
    _swing,
    dense_poses,
    fill_in,
    follow_ik,
    in_water_turn,
    upright_turn,
)
from dishwash.manipulation.grasps import grasps_at
from dishwash.manipulation.ik import solve_ik
from dishwash.manipulation.ik_solver import plan_ik
from dishwash.manipulation.messages import MeshBody, PlanRequest, TimedTrajectory
from dishwash.manipulation.path_planner import plan_path
from dishwash.manipulation.perception import SceneObservation
from dishwash.manipulation.progress import Progress
from dishwash.manipulation.proposals import OVER, KeyPose, propose
from dishwash.manipulation.reach import _reachable
from dishwash.manipulation.trajectory import (
    _symmetric_match,
    about_one_axis,
    carried,
    half_turn,
    hinge_turn,
    object_trajectory,
    push_direction,
    push_turn,
    set_down_boxes,
)
from dishwash.world.fr3 import Q_READY


def _m(X: RigidTransform) -> list:
    return X.GetAsMatrix4().tolist()


OUTLET_DEMO = RigidTransform([0.35, 0.0, 1.19])


def _maintain() -> dict:
    """Picked at A, rinsed under the outlet, set down at C (in the world)."""
    A = RigidTransform([0.2, -0.4, 0.9])
    lift = RigidTransform([0.2, -0.4, 1.0])
    under = RigidTransform([0.35, 0.03, 0.98])
    C = RigidTransform([0.33, 0.5, 0.9])
    return {"type": "maintain_contact", "object": "bowl", "start": 1.0, "end": 5.0,
            "parameters": {
                "X_WO_start": _m(A), "X_WO_end": _m(C),
                "contact_set_start": ["environment", "hand"],
                "contact_set_end": ["environment"],
                "events": [
                    {"time": 1.5, "with": "environment", "contact": False,
                     "reference": "environment", "X_WO": _m(lift), "X_RO": _m(lift)},
                    {"time": 2.0, "with": "water", "contact": True, "reference": "water",
                     "X_WO": _m(under), "X_RO": _m(OUTLET_DEMO.inverse().multiply(under))},
                    {"time": 3.0, "with": "water", "contact": False, "reference": "water",
                     "X_WO": _m(under), "X_RO": _m(OUTLET_DEMO.inverse().multiply(under))},
                    {"time": 4.5, "with": "environment", "contact": True,
                     "reference": "environment", "X_WO": _m(C), "X_RO": _m(C)}],
                "waypoints": [{"time": t, "X_WO": _m(X)} for t, X in
                              [(1.0, A), (1.5, lift), (2.0, under), (3.0, under), (5.0, C)]]}}


def test_the_trajectory_follows_the_references_of_the_new_scene():
    start_now = RigidTransform([0.25, -0.38, 0.9])
    outlet_now = RigidTransform([0.37, 0.05, 1.19])
    refs_now = {"environment": RigidTransform(), "water": outlet_now, "outlet": outlet_now}
    refs_demo = {"environment": RigidTransform(), "water": OUTLET_DEMO, "outlet": OUTLET_DEMO}
    poses = object_trajectory(_maintain(), start_now, refs_now, refs_demo, "none")
    assert [k.time for k in poses] == [1.0, 1.5, 2.0, 3.0, 5.0]
    # where the object is now, first
    np.testing.assert_allclose(poses[0].X_WO.translation(), start_now.translation())
    # under the stream: moved with the outlet
    shift = outlet_now.translation() - OUTLET_DEMO.translation()
    for k in poses[2:4]:
        np.testing.assert_allclose(k.X_WO.translation(), np.array([0.35, 0.03, 0.98]) + shift,
                                   atol=1e-9)
        assert "water" in k.touching
    # set down where the demonstration set it (its reference is the world)
    np.testing.assert_allclose(poses[-1].X_WO.translation(), [0.33, 0.5, 0.9], atol=1e-9)
    assert poses[-1].touching == ("environment",) and poses[0].touching == ("environment",)
    assert poses[1].touching == ("environment",)  # the instant it lifts off


def _tipped_before_the_lift() -> dict:
    """`_maintain` as `carried` has it (lifted off where it stood at 1.5 s), with the
    demonstration's fingers tipping the bowl 0.1 rad on the counter at 1.25 s."""
    maintain = _maintain()
    tipped = RigidTransform(RotationMatrix.MakeXRotation(0.1), [0.2, -0.4, 0.9])
    maintain["parameters"]["waypoints"].insert(1, {"time": 1.25, "X_WO": _m(tipped)})
    return carried([maintain], supports=False)[0]


def test_a_held_object_kept_still_stays_where_it_stands_until_it_is_lifted():
    """`still`: the key poses before the lift are the latched pose itself (as demonstrated,
    the one at 1.25 s is tipped 0.1 rad); from the lift on, the poses are as demonstrated."""
    maintain = _tipped_before_the_lift()
    start_now = RigidTransform(RotationMatrix.MakeZRotation(0.3), [0.25, -0.38, 0.9])
    refs_now = {"environment": RigidTransform(), "water": OUTLET_DEMO, "outlet": OUTLET_DEMO}
    refs = (refs_now, dict(refs_now))
    shown = object_trajectory(maintain, start_now, *refs, "none")
    still = object_trajectory(maintain, start_now, *refs, "none", still=True)
    assert [k.time for k in still] == [k.time for k in shown] == [1.0, 1.25, 1.5, 2.0, 3.0, 5.0]
    assert shown[1].X_WO.rotation().InvertAndCompose(start_now.rotation()).ToAngleAxis() \
        .angle() == pytest.approx(0.1)
    for k in still[:2]:
        np.testing.assert_allclose(k.X_WO.GetAsMatrix4(), start_now.GetAsMatrix4(), atol=1e-12)
    for a, b in zip(shown[2:], still[2:], strict=True):
        np.testing.assert_allclose(a.X_WO.GetAsMatrix4(), b.X_WO.GetAsMatrix4(), atol=1e-12)
        assert a.touching == b.touching
    # nothing lifted (a pushed lever, or a dish never on its support): nothing changes
    pushed = _maintain()
    for k, a in zip(object_trajectory(pushed, start_now, *refs, "none", still=True),
                    object_trajectory(pushed, start_now, *refs, "none"), strict=True):
        np.testing.assert_allclose(k.X_WO.GetAsMatrix4(), a.X_WO.GetAsMatrix4())


def _rack_refs(rack: RigidTransform, C_demo: RigidTransform, outlet_now: RigidTransform
               ) -> tuple[dict, dict]:
    """(references now, in the demonstration) with the support `rack` (X_delta) under the
    demonstration's set-down C_demo and the outlet at outlet_now."""
    refs_now = {"environment": RigidTransform(), "water": outlet_now, "outlet": outlet_now,
                "support0": rack.multiply(C_demo)}
    refs_demo = {"environment": RigidTransform(), "water": OUTLET_DEMO, "outlet": OUTLET_DEMO,
                 "support0": C_demo}
    return refs_now, refs_demo


def test_a_dish_is_lifted_where_it_stands_and_set_down_on_its_support_here():
    """In another kitchen the dish stands elsewhere and the rack is elsewhere: it is lifted
    from where it stands (not from where the demonstration lifted it) and set down on the
    rack as found here, as it was set down on the rack there."""
    primitive, = carried([_maintain()])
    refs = [e["reference"] for e in primitive["parameters"]["events"]]
    assert refs == [None, "water", "water", "support0"]
    assert _maintain()["parameters"]["events"][0]["reference"] == "environment"  # a copy
    start_now = RigidTransform([0.25, 0.45, 0.86])  # on the other side of the sink
    rack = RigidTransform(RotationMatrix.MakeZRotation(0.1), [0.0, -1.0, -0.04])  # X_delta
    C_demo = RigidTransform([0.33, 0.5, 0.9])
    refs_now, refs_demo = _rack_refs(rack, C_demo, OUTLET_DEMO)
    poses = object_trajectory(primitive, start_now, refs_now, refs_demo, "none")
    # set down on the rack here, turned with it
    np.testing.assert_allclose(poses[-1].X_WO.GetAsMatrix4(),
                               rack.multiply(C_demo).GetAsMatrix4(), atol=1e-9)
    # lifted on the way from where it stands to the water: not pulled back across the
    # kitchen to where the demonstration lifted it
    lift = poses[1].X_WO.translation()
    assert np.linalg.norm(lift[:2] - start_now.translation()[:2]) < np.linalg.norm(
        lift[:2] - [0.2, -0.4])
    # the place where the fingers reach into the rack moves with it
    (lo, hi), = set_down_boxes([primitive], {"support0": rack})
    np.testing.assert_allclose((lo + hi) / 2, rack.multiply(C_demo.translation())
                               + [0, 0, (0.15 - 0.1) / 2], atol=1e-9)


def test_between_the_water_and_a_far_rack_the_pour_stays_by_the_water():
    """The rack is a metre off in the new scene: the dish still stands where it stands here
    until it is lifted, and what it does just after the rinse (a pour) stays by the water;
    blended in time, a quarter of the way to the rack (the home kitchen, stop 47)."""
    primitive = _maintain()
    A = RigidTransform([0.2, -0.4, 0.9])
    pour = RigidTransform(RotationMatrix.MakeXRotation(2.5), [0.3, 0.0, 1.0])
    waypoints = primitive["parameters"]["waypoints"]
    waypoints.insert(1, {"time": 1.25, "X_WO": _m(A)})  # still on the counter
    waypoints.insert(-1, {"time": 3.5, "X_WO": _m(pour)})
    primitive, = carried([primitive])
    start_now = RigidTransform([0.25, 0.45, 0.86])
    C_demo = RigidTransform([0.33, 0.5, 0.9])
    rack = RigidTransform([0.0, -1.0, -0.04])
    outlet_now = RigidTransform([0.34, 0.12, 1.13])
    refs_now, refs_demo = _rack_refs(rack, C_demo, outlet_now)
    poses = object_trajectory(primitive, start_now, refs_now, refs_demo, "none")
    at = {k.time: k.X_WO for k in poses}
    np.testing.assert_allclose(at[1.25].translation(), start_now.translation(), atol=1e-9)
    np.testing.assert_allclose(at[1.5].translation(), start_now.translation() + [0, 0, 0.1],
                               atol=1e-9)
    by_water = pour.translation() + outlet_now.translation() - OUTLET_DEMO.translation()
    assert np.linalg.norm(at[3.5].translation() - by_water) < 0.02
    np.testing.assert_allclose(at[3.5].rotation().matrix(), pour.rotation().matrix(), atol=1e-9)
    np.testing.assert_allclose(at[5.0].translation(), rack.multiply(C_demo).translation(),
                               atol=1e-9)


def test_the_outlets_orientation_does_not_turn_the_dish():
    """The outlet is followed by its position: the stream falls straight down however the
    spout was posed (perceived 86 degrees off, it had the bowl rinsed upside down)."""
    axis = np.array([0.64, 0.4, -0.65]) / np.linalg.norm([0.64, 0.4, -0.65])
    outlet_now = RigidTransform(RotationMatrix(AngleAxis(1.5, axis)), [0.37, 0.05, 1.19])
    refs_now = {"environment": RigidTransform(), "water": outlet_now, "outlet": outlet_now}
    refs_demo = {"environment": RigidTransform(), "water": OUTLET_DEMO, "outlet": OUTLET_DEMO}
    poses = object_trajectory(_maintain(), RigidTransform([0.2, -0.4, 0.9]), refs_now,
                              refs_demo, "none")
    shift = outlet_now.translation() - OUTLET_DEMO.translation()
    for k in poses[2:4]:
        np.testing.assert_allclose(k.X_WO.translation(), np.array([0.35, 0.03, 0.98]) + shift,
                                   atol=1e-9)
        np.testing.assert_allclose(k.X_WO.rotation().matrix(), np.eye(3), atol=1e-9)


def test_between_references_the_dish_does_not_swing_away():
    """A dish lying turned 90 degrees in the new scene is lifted where the demonstration
    lifted it: halfway, it is halfway between the two, not turned about the world's origin
    (which swung it 30 cm aside)."""
    primitive = _maintain()
    A, lift = RigidTransform([0.2, -0.4, 0.9]), RigidTransform([0.2, -0.4, 1.0])
    halfway = RigidTransform([0.2, -0.4, 0.95])
    primitive["parameters"]["waypoints"].insert(1, {"time": 1.25, "X_WO": _m(halfway)})
    start_now = RigidTransform(RotationMatrix.MakeZRotation(np.pi / 2), [0.25, -0.35, 0.9])
    refs = {"environment": RigidTransform(), "water": OUTLET_DEMO, "outlet": OUTLET_DEMO}
    poses = object_trajectory(primitive, start_now, refs, refs, "none")
    assert [k.time for k in poses][:3] == [1.0, 1.25, 1.5]
    np.testing.assert_allclose(poses[2].X_WO.translation(), lift.translation(), atol=1e-9)
    middle = (start_now.translation() + A.translation()) / 2 + [0, 0, 0.05]
    np.testing.assert_allclose(poses[1].X_WO.translation(), middle, atol=1e-3)


def test_a_symmetric_object_is_turned_to_the_demonstrations_angle():
    X_demo = RigidTransform(RotationMatrix.MakeZRotation(0.3), [0, 0, 0.9])
    X_now = RigidTransform(RotationMatrix.MakeZRotation(2.0), [0.1, 0, 0.9])
    X = _symmetric_match(X_now, X_demo)
    np.testing.assert_allclose(X.rotation().matrix(), X_demo.rotation().matrix(), atol=1e-9)
    np.testing.assert_allclose(X.translation(), X_now.translation())


def test_push_direction_is_where_the_contact_moved():
    def lever(angle):  # tips forward (-x) about y through the origin
        return RigidTransform(RotationMatrix.MakeYRotation(-angle), [0.5, 0, 1.0])

    maintain = {"parameters": {"X_WO_start": _m(lever(0)), "X_WO_end": _m(lever(0.6)),
                               "waypoints": [{"time": t, "X_WO": _m(lever(a))} for t, a in
                                             [(0, 0.0), (0.5, 0.3), (1.0, 0.6)]]}}
    d = push_direction(maintain, [0.0, 0.0, 0.08])
    assert d[0] < -0.9 and abs(d[1]) < 1e-9


def test_a_hinged_objects_turns_are_about_one_axis():
    """A lever tipping about y, tracked with a wobble of up to 10 degrees about z: the
    projected poses turn about one axis, near y, by about the tips."""
    rng = np.random.default_rng(0)
    tips = np.linspace(0.0, 0.6, 10)
    tracked = [RigidTransform(RotationMatrix.MakeYRotation(-a).multiply(
        RotationMatrix.MakeZRotation(rng.uniform(-0.17, 0.17) if a else 0.0)),
        [0.5, 0.0, 1.0]) for a in tips]
    for a, X in list(zip(tips, about_one_axis(tracked), strict=True))[1:]:
        turn = X.rotation().ToAngleAxis()
        assert abs(turn.angle() - a) < np.radians(4)
        assert abs(turn.axis() @ [0.0, -1.0, 0.0]) > np.cos(np.radians(8))
        np.testing.assert_allclose(X.translation(), [0.5, 0.0, 1.0])
    axes = [X.rotation().ToAngleAxis().axis() for X in about_one_axis(tracked)[1:]]
    assert all(abs(v @ axes[0]) > 1 - 1e-9 for v in axes)
    further = about_one_axis(tracked, 1.15)  # a push goes on past the demonstrated turn
    for X, Y in zip(about_one_axis(tracked)[1:], further[1:], strict=True):
        assert Y.rotation().ToAngleAxis().angle() == pytest.approx(
            1.15 * X.rotation().ToAngleAxis().angle(), rel=1e-6)
    still = [RigidTransform([0.1, 0, 0])] * 3
    assert all(X.IsExactlyEqualTo(still[0]) for X in about_one_axis(still))


def _lever(angle: float, X_W: RigidTransform | None = None) -> RigidTransform:
    """A lever on a hinge about y, tipped `angle` from its rest, on a faucet at X_W."""
    tipped = RigidTransform(RotationMatrix.MakeYRotation(-angle), [0.5, 0, 1.0])
    return tipped if X_W is None else X_W.multiply(tipped)


def _push(angles: list[float]) -> dict:
    waypoints = [{"time": 1.0 + 0.5 * k, "X_WO": _m(_lever(a))}
                 for k, a in enumerate(angles)]
    return {"type": "maintain_contact", "object": "lever", "start": 1.0,
            "end": waypoints[-1]["time"], "parameters": {
                "X_WO_start": waypoints[0]["X_WO"], "X_WO_end": waypoints[-1]["X_WO"],
                "waypoints": waypoints}}


def test_a_push_back_to_its_rest_ends_at_the_rest_of_this_scene():
    """The demonstration turned the lever on (0 to 0.6) and off again; its tracking has the
    turn-off start 0.03 late and end 0.05 past the rest. Here, on a faucet turned 90
    degrees, the lever is latched 0.56 from where it was first perceived: the push off
    ends there, not at the shown turn (nor 15 % past it, into the stop), and latched 0.75
    from it, at the shown turn; the push on goes on past its shown turn."""
    axis = np.array([0.0, -1.0, 0.0])
    rest_demo = _lever(0.0)
    here = RigidTransform(RotationMatrix.MakeZRotation(np.pi / 2), [0.1, 0.2, 0.0])
    rest_now, start_now = _lever(0.0, here), _lever(0.56, here)
    off = _push([0.63, 0.3, -0.05])
    shown = [RigidTransform(np.asarray(w["X_WO"])) for w in off["parameters"]["waypoints"]]
    assert push_turn(shown, start_now, (rest_now, rest_demo)) == pytest.approx(0.56 / 0.68)
    refs = {"environment": RigidTransform()}
    poses = object_trajectory(off, start_now, refs, refs, "none", hinged=True,
                              rest=(rest_now, rest_demo))
    assert hinge_turn(rest_now, poses[-1].X_WO, axis) == pytest.approx(0.0, abs=1e-9)
    assert hinge_turn(rest_now, poses[0].X_WO, axis) == pytest.approx(0.56)
    on = [_lever(a) for a in (0.0, 0.3, 0.61)]
    assert push_turn(on, rest_now, (rest_now, rest_demo)) == 1.15
    assert push_turn(shown, start_now, None) == 1.15  # never perceived before: as shown
    further = _lever(0.75, here)  # its rest is further than shown: as shown
    assert push_turn(shown, further, (rest_now, rest_demo)) == 1.0


def test_a_levers_push_ends_where_it_was_first_perceived(tmp_path):
    """The executor keeps each object's first perceived pose through later perceptions,
    and a push of the lever back to its rest ends there."""
    from dishwash.vision.pose import PoseEstimate
    mesh = trimesh.creation.box([0.02, 0.04, 0.1])
    mesh.export(tmp_path / "lever.obj")
    model = {"sdf": "lever.obj", "visual": "lever.obj", "parts": ["lever.obj"]}
    make = {"type": "make_contact", "object": "lever", "start": 0.0, "end": 1.0,
            "parameters": {"X_WO_start": _m(_lever(0.0)),
                           "contact_locations_O": [[0.01, 0, 0.08]]}}
    on, off = _push([0.0, 0.3, 0.6]), _push([0.6, 0.3, 0.0])
    policy = {"objects": {"lever": {"prompt": "the red lever", "model": model,
                                    "symmetry": "none", "X_WO_model": _m(_lever(0.0))}},
              "primitives": [make, on, {**make, "start": 3.0, "end": 4.0}, off]}
    executor = PolicyExecutor(policy, tmp_path, q_home=Q_READY, work_dir=tmp_path / "work")
    context = executor.CreateDefaultContext()
    scene = executor.GetInputPort("scene")
    p = Progress(environment=("built",))
    for angle in (0.02, 0.57):  # first perceived near the rest, then turned on
        scene.FixValue(context, SceneObservation(
            0.0, poses={"lever": PoseEstimate(_lever(angle), 0.9, 0.002, False)}))
        p = executor._perceive(context, p, 0.0)
    assert hinge_turn(p.first["lever"], _lever(0.02), [0, -1, 0]) == pytest.approx(0.0)
    assert hinge_turn(p.poses["lever"], _lever(0.57), [0, -1, 0]) == pytest.approx(0.0)
    end = executor._trajectory(p, off, p.poses["lever"])[-1].X_WO
    assert hinge_turn(_lever(0.02), end, [0, -1, 0]) == pytest.approx(0.0, abs=1e-9)
    end = executor._trajectory(p, on, p.first["lever"])[-1].X_WO
    assert hinge_turn(_lever(0.02), end, [0, -1, 0]) == pytest.approx(0.6 * 1.15)


@pytest.fixture(scope="module")
def box_scene(tmp_path_factory):
    """A 5 cm cube on a small table 45 cm in front of the robot."""
    root = tmp_path_factory.mktemp("scene")
    cube = trimesh.creation.box([0.05, 0.05, 0.05])
    cube.apply_translation([0, 0, 0.025])
    cube.export(root / "cube.obj")
    table = trimesh.creation.box([0.3, 0.3, 0.05])
    table.apply_translation([0.45, 0.0, 0.2])
    table.export(root / "table.obj")
    X_WO = RigidTransform([0.45, 0.0, 0.225])
    return root, cube, X_WO


def _cube_grasps(cube, X_WO: RigidTransform) -> list:
    """The cube's pinches by the contact on its +x face that close across its y faces, 2 cm
    beside its centre (ranked after those over the centre, `grasps.HANG`): the scenes below
    were laid out round them."""
    return [g for g in grasps_at(cube, [0.025, 0.0, 0.04], X_WO)
            if abs(g.X_OG.rotation().col(1)[1]) > 0.9]


def _lift_and_carry(X_WO: RigidTransform) -> tuple:
    """Key poses: on the table, lifted 15 cm, carried 25 cm sideways."""
    up = RigidTransform(X_WO.rotation(), X_WO.translation() + [0.0, 0.0, 0.15])
    beyond = RigidTransform(X_WO.rotation(), X_WO.translation() + [0.0, 0.25, 0.15])
    return KeyPose(0.0, X_WO, ("environment",)), KeyPose(1.0, up), KeyPose(2.0, beyond)


def _box_body(folder, name: str, size, centre) -> MeshBody:
    """A box obstacle written to `folder` as a world MeshBody."""
    box = trimesh.creation.box(size)
    box.apply_translation(centre)
    box.export(folder / f"{name}.obj")
    return MeshBody(name, (str(folder / f"{name}.obj"),))


def test_ik_reaches_a_grasp_and_reports_an_unreachable_one(box_scene):
    root, cube, X_WO = box_scene
    models = PlanningModels(RigidTransform())
    grasps = tuple(_cube_grasps(cube, X_WO)[:4])
    assert grasps
    bodies = (MeshBody("table", (str(root / "table.obj"),)),
              MeshBody("cube", (str(root / "cube.obj"),), X_WO))
    poses = (KeyPose(0.0, X_WO, ("environment",)),)
    request = PlanRequest(step=1, kind="reach", q_start=Q_READY, bodies=bodies,
                          touching=("cube",), poses=poses, grasps=grasps, label="reach")
    rng = np.random.default_rng(0)
    plan = plan_ik(request, propose(list(poses), "none"), models, rng)
    assert plan.failure is None and plan.q.shape == (4, 7)  # above, pre-grasp, halfway, grasp
    path = plan_path(request, plan, models, rng)
    assert path.failure is None
    np.testing.assert_allclose(path.waypoints[0], Q_READY)
    np.testing.assert_allclose(path.waypoints[-1], plan.q[-1])

    far = RigidTransform([2.0, 0.0, 0.225])
    poses = (KeyPose(0.0, far, ("environment",)),)
    bad = PlanRequest(step=2, kind="reach", q_start=Q_READY, bodies=bodies[:1],
                      poses=poses, grasps=grasps, label="reach the cube")
    plan = plan_ik(bad, propose(list(poses), "none"), models, rng)
    assert plan.q is None and plan.failure.startswith("motion planning")
    assert plan_path(bad, plan, models, rng).failure == plan.failure


def test_in_the_water_a_bowl_keeps_its_turn_and_the_stream_goes_round_its_wall():
    """A bowl held by its rim, tipped 20 degrees, the tip going 1.1 times round (the
    demonstration's rinse sweep: the stream on the inner wall, the wall going round under
    it), with a spurious turn about its axis in the poses (a symmetric bowl's tracked turn
    means nothing). Turned freely, the IK turns the bowl back under the hand and the stream
    covers only about 350 degrees of its wall here; in the water the bowl keeps its turn (within
    WET_TURN) and the stream goes round all of it, as in the demonstration."""
    models = PlanningModels(RigidTransform())
    model = models.get((), (), 0.0)
    X_OG = RigidTransform(RotationMatrix.MakeZRotation(np.pi).multiply(
        RotationMatrix.MakeXRotation(np.pi)), [-0.08, 0.0, 0.07])  # the tcp down the rim
    stream, tip, wall = np.array([0.55, 0.0]), np.radians(20.0), (0.06, 0.04)
    keys = []
    for k, phi in enumerate(np.linspace(0.0, 2 * np.pi * 1.1, 30)):
        p_O = np.array([wall[0] * np.cos(phi), wall[0] * np.sin(phi), wall[1]])
        axis = [-np.sin(tip) * np.cos(phi), -np.sin(tip) * np.sin(phi), np.cos(tip)]
        R = _swing(axis).multiply(RotationMatrix.MakeZRotation(0.25 * np.sin(3 * phi)))
        p_W = R.multiply(p_O)
        keys.append(KeyPose(float(k), RigidTransform(R, [*(stream - p_W[:2]), 0.4 - p_W[2]]),
                            ("water",)))
    poses, _, wet, times, _ = dense_poses(keys, X_OG)
    assert all(wet) and times[0] == 0.0 and times[-1] == 29.0
    assert np.all(np.diff(times) >= 0)
    X_GO = X_OG.inverse()
    free_axis = (X_GO.translation(), X_GO.rotation().col(2))
    rng = np.random.default_rng(0)
    q0 = solve_ik(model, poses[0], [0.0, -0.4, 0.0, -2.0, 0.0, 1.6, 0.8], rng=rng,
                  min_distance=0.0).q

    def swept(q) -> float:
        """Degrees of the bowl's wall the stream's axis passes over (round its axis)."""
        azimuth = []
        for qi in q:
            s_O = model.X_WG(qi).multiply(X_GO).inverse().multiply([*stream, 0.5])
            azimuth.append(np.arctan2(s_O[1], s_O[0]))
        return float(np.degrees(np.ptp(np.unwrap(azimuth))))

    q, why, reached = follow_ik(models, model, poses, q0, rng, free_axis=free_axis, wet=wet,
                                X_OG=X_OG)
    assert why == "" and len(reached) == len(poses)
    assert swept(q) > 380.0  # 396 demonstrated
    turns = np.unwrap([upright_turn(model.X_WG(qi).multiply(X_GO).rotation()) for qi in q])
    assert np.ptp(turns) < 2 * np.radians(15.0) + 0.05
    # the poses it aimed at are the demonstration's, only turned about the bowl's axis
    for X, X_demo in zip(reached, poses, strict=True):
        a, b = (Y.multiply(X_GO) for Y in (X, X_demo))
        assert np.linalg.norm(a.translation() - b.translation()) < 0.006
        assert a.rotation().col(2).dot(b.rotation().col(2)) > np.cos(0.05)
    same = in_water_turn(keys[3].X_WO, 0.4)
    assert np.isclose(upright_turn(same.rotation()), 0.4)
    np.testing.assert_allclose(same.rotation().col(2), keys[3].X_WO.rotation().col(2),
                               atol=1e-12)


def test_a_carried_step_whose_segment_collides_is_split(tmp_path):
    """Two follow configurations a swing of the first joint apart, each clear of a small
    block, the straight joint segment between them through it (the tcp swings on an arc,
    the block sits on it, just outside the tcp poses' chord): the step is split at the tcp
    pose halfway, and the path is clear. A clear step is left as it is, and so is one whose
    way is left to RRT-Connect (`joined`)."""
    models = PlanningModels(RigidTransform())
    free = models.get((), (), 0.0)
    a, b = Q_READY + np.eye(7)[0] * 0.3, Q_READY - np.eye(7)[0] * 0.3
    p = free.X_WG(Q_READY).translation()
    outward = np.array([p[0], p[1], 0.0]) / np.linalg.norm(p[:2])
    block = trimesh.creation.box([0.02] * 3)
    block.apply_translation(p + 0.02 * outward)
    block.export(tmp_path / "block.obj")
    model = models.get((MeshBody("block", (str(tmp_path / "block.obj"),)),), (), 0.0)
    poses = [free.X_WG(a), free.X_WG(b)]
    assert model.config_free(a) and model.config_free(b)
    assert not model.path_free(np.array([a, b]))
    q, air, wet, times, joined = fill_in(models, model, poses, [True, True], [False, False],
                                         [1.0, 2.0], np.array([a, b]),
                                         np.random.default_rng(0))
    assert not any(joined) and len(joined) == len(q)
    assert len(q) > 2 and len(air) == len(q) == len(wet) == len(times) and not any(wet)
    assert times[0] == 1.0 and times[-1] == 2.0 and np.all(np.diff(times) > 0)
    np.testing.assert_array_equal(q[0], a)
    np.testing.assert_array_equal(q[-1], b)
    assert model.path_free(q)
    same, *_ = fill_in(models, free, poses, [True, True], [False, False], [1.0, 2.0],
                       np.array([a, b]), np.random.default_rng(0))
    np.testing.assert_array_equal(same, [a, b])
    # a step whose way is left to RRT-Connect (`freed`) is not split
    left, *_, joined = fill_in(models, model, poses, [True, True], [False, False], [1.0, 2.0],
                               np.array([a, b]), np.random.default_rng(0),
                               joined=[False, True])
    np.testing.assert_array_equal(left, [a, b])
    assert joined == (False, True)


def _robot_and_box(tmp_path, name: str, lo, hi) -> tuple:
    """Planning models (fingers 2 cm apart): the memo, the robot alone, and the robot with
    one box (corners lo, hi) in the kitchen."""
    models = PlanningModels(RigidTransform())
    lo, hi = np.asarray(lo), np.asarray(hi)
    trimesh.creation.box(hi - lo, trimesh.transformations.translation_matrix(
        (lo + hi) / 2)).export(tmp_path / f"{name}.obj")
    body = MeshBody(name, (str(tmp_path / f"{name}.obj"),))
    return models, models.get((), (), 0.02), models.get((body,), (), 0.02)


def test_in_the_air_the_hand_tilts_clear_of_an_overhang(tmp_path):
    """A carry passes under an overhang (the spout) that one end of the hand meets at the
    poses themselves, 8 mm deep: in the air the hand tilts (at most AIR_TILT) and passes;
    in the water or on a support (not `air`) it keeps the poses and the carry fails. The
    reach's check of the carry's key poses tilts in the air likewise."""
    models, free, model = _robot_and_box(tmp_path, "spout", [0.45, 0.09, 0.515], [0.65, 0.2, 0.6])
    down = RotationMatrix.MakeXRotation(np.pi)
    poses = [RigidTransform(down, [x, 0.0, 0.35]) for x in (0.42, 0.45, 0.48)]
    rng = np.random.default_rng(0)
    q0 = solve_ik(free, RigidTransform(down, [0.40, 0.0, 0.35]), Q_READY, rng=rng,
                  min_distance=0.0).q
    exact = solve_ik(free, poses[0], q0, rng=rng, min_distance=0.0).q
    assert model.clearance(exact) < -0.005  # the hand itself meets it: no elbow clears it
    q, why, _ = follow_ik(models, model, poses, q0, rng, air=[False] * 3)
    assert q is None and "in collision" in why
    assert not _reachable(models, model, poses[1], (q0,), rng).success  # as a reach checks
    assert _reachable(models, model, poses[1], (q0,), rng, air=True).success
    q, why, reached = follow_ik(models, model, poses, q0, rng, air=[True] * 3)
    assert why == "" and len(q) == 3
    assert all(model.config_free(qi) for qi in q)
    assert np.max(np.abs(np.diff(q, axis=0))) <= MAX_JUMP
    for X, X_reached, qi in zip(poses, reached, q, strict=True):
        assert X_reached.IsNearlyEqualTo(model.X_WG(qi), 1e-9)
        assert np.linalg.norm(X_reached.translation() - X.translation()) < 0.005
        assert 0.0 < X.rotation().InvertAndCompose(X_reached.rotation()).ToAngleAxis(
            ).angle() <= AIR_TILT + 0.01


def test_a_reach_whose_carry_takes_the_held_object_through_the_kitchen_is_refused(
        box_scene, tmp_path):
    """The reach checks the carry with the object in the hand, as the follow will: a block
    that only the cube's underside meets on its way (the arm and the fingers pass above
    it) leaves no grasp, for that reason; without the block one is taken."""
    root, cube, X_WO = box_scene
    block = _box_body(tmp_path, "block", [0.04, 0.04, 0.02],
                      X_WO.translation() + [0.0, 0.125, 0.15])
    models = PlanningModels(RigidTransform())
    grasps = tuple(_cube_grasps(cube, X_WO)[:2])
    poses = _lift_and_carry(X_WO)
    cube_body = MeshBody("cube", (str(root / "cube.obj"),), X_WO)
    for obstacles, free in (((), True), ((block,), False)):
        request = PlanRequest(step=1, kind="reach", q_start=Q_READY, touching=("cube",),
                              bodies=(*obstacles, cube_body), poses=poses, grasps=grasps,
                              label="reach")
        plan = plan_ik(request, propose(list(poses), "none", tilt=False), models,
                       np.random.default_rng(0))
        if free:
            assert plan.failure is None
        else:
            assert plan.failure is not None
            assert f"{len(grasps)}× carrying: with the object in the hand, the carry collides" \
                in plan.failure


def test_the_held_object_is_not_checked_over_a_jump_rrt_will_join(box_scene, tmp_path):
    """A swing of the first joint by 1.2 rad (a jump: `join_jumps` plans it again by
    RRT-Connect with the object in the hand) whose straight segment takes the held cube
    through a block: the follow's check skips it, the path planner's does not."""
    root, cube, X_WO = box_scene
    models = PlanningModels(RigidTransform())
    free = models.get((), (), 0.0)
    a, b = Q_READY + np.eye(7)[0] * 0.6, Q_READY - np.eye(7)[0] * 0.6
    block = trimesh.creation.box([0.04] * 3)  # where the cube is, halfway
    block.apply_translation(free.X_WG(Q_READY).multiply([0.0, 0.0, 0.105]))
    block.export(tmp_path / "block.obj")
    held = MeshBody("cube", (str(root / "cube.obj"),), RigidTransform([0.0, 0.0, 0.08]), "hand")
    request = PlanRequest(step=2, kind="follow", q_start=a, label="carry", bodies=(
        MeshBody("block", (str(tmp_path / "block.obj"),)), held))
    grasp = _cube_grasps(cube, X_WO)[0]
    plan = IkPlan(2, np.array([a, b]), grasp, air=(True, True))
    model = models.get(request.bodies, (), grasp.width)
    assert model.config_free(a) and model.config_free(b) and not model.config_free(Q_READY)
    assert not carried_free(request, plan, models)
    assert carried_free(request, plan, models, over_jumps=False)


def test_a_grasp_is_taken_only_if_the_whole_carry_is_free(box_scene, tmp_path):
    """Lifted, then carried sideways through a wall: each key pose is clear, the way
    between them is not, so no grasp is taken; without the wall one is."""
    root, cube, X_WO = box_scene
    wall = _box_body(tmp_path, "wall", [0.4, 0.02, 0.5], [0.45, 0.12, 0.5])
    models = PlanningModels(RigidTransform())
    grasps = tuple(_cube_grasps(cube, X_WO)[:4])
    poses = _lift_and_carry(X_WO)
    table = MeshBody("table", (str(root / "table.obj"),))
    cube_body = MeshBody("cube", (str(root / "cube.obj"),), X_WO)
    for bodies, free in (((table, cube_body), True),
                         ((table, wall, cube_body), False)):
        request = PlanRequest(step=1, kind="reach", q_start=Q_READY, bodies=bodies,
                              touching=("cube",), poses=poses, grasps=grasps, label="reach")
        plan = plan_ik(request, propose(list(poses), "none", tilt=False), models,
                       np.random.default_rng(0))
        if free:
            assert plan.failure is None
            # the carry it checked goes to the follow, which starts from it
            checked, q_carry = plan.carry
            assert checked == ((0.0, 0.0), 1.0, 0.0, False, 0.0) and q_carry.shape[1] == 7
            follow = PlanRequest(step=2, kind="follow", q_start=plan.q[-1], bodies=(table,),
                                 poses=poses, grasps=(plan.grasp,), carry=plan.carry,
                                 label="carry")
            carried = plan_ik(follow, propose(list(poses), "none", tilt=False), models,
                              np.random.default_rng(1))
            assert carried.failure is None and carried.tried == 1
            np.testing.assert_allclose(carried.q, q_carry, atol=0.05)
        else:
            # the dense check's reason (a key pose alone would say "carrying: key pose")
            assert plan.failure is not None and "carrying: in collision" in plan.failure


def test_the_carried_path_says_where_the_held_object_rests_on_its_support(box_scene):
    """Lifted off the table, set back on it and pressed into it as a demonstration may: the
    follow's path marks the configurations off the support (`JointPath.air`), and once
    retimed the arm carries the cube only in between (`TimedTrajectory.supported`, where
    `FrankaPdCommand`'s load offset learns nothing: cup seed 3, stop 27)."""
    from dishwash.manipulation.retiming import retime_joint_path, tracking_acceleration_limits
    from dishwash.world.fr3 import joint_limits, make_control_plant

    root, cube, X_WO = box_scene
    models = PlanningModels(RigidTransform())
    table = MeshBody("table", (str(root / "table.obj"),))
    up = RigidTransform(X_WO.rotation(), X_WO.translation() + [0.0, 0.0, 0.15])
    pressed = RigidTransform(X_WO.rotation(), X_WO.translation() - [0.0, 0.0, 0.005])
    poses = (KeyPose(0.0, X_WO, ("environment",)), KeyPose(1.0, up),
             KeyPose(2.0, X_WO, ("environment",)), KeyPose(2.5, pressed, ("environment",)))
    reach = PlanRequest(step=1, kind="reach", q_start=Q_READY, touching=("cube",),
                        bodies=(table, MeshBody("cube", (str(root / "cube.obj"),), X_WO)),
                        poses=poses[:1], grasps=tuple(_cube_grasps(cube, X_WO)[:4]),
                        label="reach")
    reached = plan_ik(reach, propose(list(poses[:1]), "none", tilt=False), models,
                      np.random.default_rng(0))
    assert reached.failure is None
    held = MeshBody("cube", (str(root / "cube.obj"),), reached.grasp.X_OG.inverse(), "hand")
    follow = PlanRequest(step=2, kind="follow", q_start=reached.q[-1], bodies=(table, held),
                         poses=poses, grasps=(reached.grasp,), label="carry")
    rng = np.random.default_rng(1)
    plan = plan_ik(follow, propose(list(poses), "none", tilt=False), models, rng)
    assert plan.failure is None
    path = plan_path(follow, plan, models, rng)
    assert path.failure is None and path.carrying
    air = path.air
    assert air is not None and len(air) == len(path.waypoints)
    assert not air[0] and air.any() and not air[-1]  # on the table, lifted, set down
    plant, fr3, _ = make_control_plant()
    timed = retime_joint_path(path, velocity_limits=joint_limits(plant, fr3)["velocity"],
                              acceleration_limits=tracking_acceleration_limits())
    (a0, b0), (a1, b1) = timed.supported
    assert a0 == -np.inf and b1 == np.inf and b0 < a1 < timed.start_time + timed.duration
    set_down = path.waypoints[int(np.flatnonzero(air)[-1]) + 1]
    np.testing.assert_allclose(timed.q(a1), set_down, atol=2e-3)
    assert np.abs(timed.q(a1 - 0.2) - set_down).max() > 2e-3  # not there before
    assert not timed.carrying_at(b0 - 0.01) and timed.carrying_at(b0 + 0.01)
    assert timed.carrying_at(a1 - 0.01) and not timed.carrying_at(a1 + 0.01)


@pytest.mark.parametrize("lifts", [OVER, ()], ids=["lifted over", "the planner's way"])
def test_where_no_carry_is_clear_another_way_from_the_water_to_the_support_is_taken(
        box_scene, tmp_path, monkeypatch, lifts):
    """Rinsed 15 cm above its table, out of the water, then carried sideways through a
    block that only the cube's underside meets, and set down: the demonstration's way is
    refused, so the reach takes the next proposal (`freed`): lifted OVER[0] above, carried
    across and let down onto the descent; without the lifts, the planner's way
    (RRT-Connect's, round the block with the cube in the hand). The follow carries it so,
    and the path planner passes it. Without the block the demonstration's way is taken."""
    import dishwash.manipulation.proposals as proposals_module

    monkeypatch.setattr(proposals_module, "OVER", lifts)
    root, cube, X_WO = box_scene
    block = _box_body(tmp_path, "block", [0.04, 0.04, 0.02],
                      X_WO.translation() + [0.0, 0.125, 0.15])
    models = PlanningModels(RigidTransform())
    grasps = tuple(_cube_grasps(cube, X_WO)[:2])
    R, p = X_WO.rotation(), X_WO.translation()
    poses = (KeyPose(0.0, X_WO, ("environment",)),
             KeyPose(1.0, RigidTransform(R, p + [0.0, 0.0, 0.15]), ("water",)),
             KeyPose(1.5, RigidTransform(R, p + [0.0, 0.03, 0.15])),
             KeyPose(2.0, RigidTransform(R, p + [0.0, 0.125, 0.15])),
             KeyPose(3.0, RigidTransform(R, p + [0.0, 0.25, 0.15])),
             KeyPose(4.0, RigidTransform(R, p + [0.0, 0.25, 0.02]), ("environment",)))
    proposals = propose(list(poses), "none", tilt=False)
    assert [(q.free, q.over) for q in proposals] == [(False, 0.0), *((True, h) for h in lifts),
                                                     (True, 0.0)]
    cube_body = MeshBody("cube", (str(root / "cube.obj"),), X_WO)
    for obstacles, demonstrated in (((), True), ((block,), False)):
        request = PlanRequest(step=1, kind="reach", q_start=Q_READY, touching=("cube",),
                              bodies=(*obstacles, cube_body), poses=poses, grasps=grasps,
                              label="reach")
        plan = plan_ik(request, proposals, models, np.random.default_rng(0))
        assert plan.failure is None
        assert plan.carry[0] == proposals[0 if demonstrated else 1].variant
        if demonstrated:
            continue
        assert plan.tried == len(grasps) + 1  # the demonstration's, with each grasp, first
        held = MeshBody("cube", (str(root / "cube.obj"),), plan.grasp.X_OG.inverse(), "hand")
        follow = PlanRequest(step=2, kind="follow", q_start=plan.q[-1], bodies=(block, held),
                             poses=poses[1:], grasps=(plan.grasp,), carry=plan.carry,
                             label="carry")
        carried = plan_ik(follow, propose(list(poses[1:]), "none", tilt=False), models,
                          np.random.default_rng(1))
        assert carried.failure is None and carried.tried == 1 and carried.joined == ()
        assert carried_free(follow, carried, models)  # every step, the joins' too
        if lifts:  # through the lifted poses, the cube OVER[0] above the way out
            tcp = np.array([models.get((), (), 0.0).X_WG(q).translation() for q in carried.q])
            for y in (0.03, 0.25):
                lifted = RigidTransform(R, p + [0.0, y, 0.15 + lifts[0]]).multiply(plan.grasp.X_OG)
                assert np.linalg.norm(tcp - lifted.translation(), axis=1).min() < 0.01
        path = plan_path(follow, carried, models, np.random.default_rng(2))
        assert path.failure is None
        # out of the water first, and set down at the end, as shown
        tcp = [models.get((), (), 0.0).X_WG(q).translation() for q in path.waypoints]
        X_OG = plan.grasp.X_OG
        np.testing.assert_allclose(tcp[-1], poses[-1].X_WO.multiply(X_OG).translation(),
                                   atol=0.01)


def test_a_follow_whose_own_solve_fails_takes_the_configurations_the_reach_checked(
        box_scene, monkeypatch):
    """The reach found the carry whole; the follow's IK, from other random starts, fails
    (cup seed 9, stop 23): the follow takes the reach's configurations from where the arm
    is, and checks them as its own. A proposal the reach did not check has none to take."""
    import dishwash.manipulation.follow as follow_mod

    root, cube, X_WO = box_scene
    models = PlanningModels(RigidTransform())
    grasps = tuple(_cube_grasps(cube, X_WO)[:4])
    poses = _lift_and_carry(X_WO)
    table = MeshBody("table", (str(root / "table.obj"),))
    request = PlanRequest(step=1, kind="reach", q_start=Q_READY, touching=("cube",),
                          bodies=(table, MeshBody("cube", (str(root / "cube.obj"),), X_WO)),
                          poses=poses, grasps=grasps, label="reach")
    proposals = propose(list(poses), "none", tilt=False)
    plan = plan_ik(request, proposals, models, np.random.default_rng(0))
    assert plan.failure is None
    checked, q_carry = plan.carry
    monkeypatch.setattr(follow_mod, "follow_ik",
                        lambda *args, **kw: (None, "unreachable at key pose 3", []))
    q_start = plan.q[-1] + 0.004  # the arm a little off where the reach put it
    follow = PlanRequest(step=2, kind="follow", q_start=q_start, bodies=(table,),
                         poses=poses, grasps=(plan.grasp,), carry=plan.carry, label="carry")
    carried = plan_ik(follow, proposals, models, np.random.default_rng(1))
    assert carried.failure is None
    np.testing.assert_array_equal(carried.q[0], q_start)
    np.testing.assert_array_equal(carried.q[-1], q_carry[-1])
    for qi in q_carry[1:]:  # every one of them, with whatever the fill-in put between
        assert np.any(np.all(carried.q == qi, axis=1))
    unchecked = replace(follow, carry=())
    failed = plan_ik(unchecked, proposals, models, np.random.default_rng(1))
    assert failed.failure is not None and "unreachable at key pose 3" in failed.failure


def _cube_push(box_scene) -> tuple:
    """The box scene's cube pushed along `_lift_and_carry` by its first two pinches made
    pushes: (X_WO, models, grasps, the reach's request, its one proposal)."""
    root, cube, X_WO = box_scene
    grasps = tuple(replace(g, push=True) for g in _cube_grasps(cube, X_WO)[:2])
    poses = _lift_and_carry(X_WO)
    table = MeshBody("table", (str(root / "table.obj"),))
    request = PlanRequest(step=1, kind="reach", q_start=Q_READY, touching=("cube",),
                          bodies=(table, MeshBody("cube", (str(root / "cube.obj"),), X_WO)),
                          poses=poses, grasps=grasps, label="push")
    return (X_WO, PlanningModels(RigidTransform()), grasps, request,
            propose(list(poses), "none", tilt=False)[:1])


def test_a_push_whose_path_changes_the_arms_branch_is_refused(box_scene, monkeypatch):
    """A push is not joined by RRT-Connect (the finger would leave the lever): a contact
    whose push changes the arm's branch is refused, one whose push does not is taken."""
    import dishwash.manipulation.reach as reach_mod

    X_WO, models, grasps, request, proposals = _cube_push(box_scene)

    def follow_ik(models, model, poses, q_start, rng, **kw):
        q = np.repeat(np.asarray(q_start)[None], len(poses), axis=0)
        q[len(q) // 2:, 0] += 0.0 if jump is None else jump
        return q, "", list(poses)

    monkeypatch.setattr(reach_mod, "follow_ik", follow_ik)
    jump = 2 * MAX_JUMP
    refused = plan_ik(request, proposals, models, np.random.default_rng(0))
    assert refused.failure is not None and "the push changes the arm's branch" in refused.failure
    jump = None
    taken = plan_ik(request, proposals, models, np.random.default_rng(0))
    assert taken.failure is None and taken.carry


def test_a_push_refused_from_the_contacts_first_configuration_is_tried_from_others(
        box_scene, monkeypatch):
    """After every pair, a push that reached its contact clear and could not push from
    there (its arm's branch left the push no way: fork and cup seed 3, stop 39) is planned
    again from other configurations at the same contact (`_other_configuration`), and taken from
    one whose push is clear. Without those restarts it is refused."""
    import dishwash.manipulation.reach as reach_mod

    X_WO, models, grasps, request, proposals = _cube_push(box_scene)
    blocked = []  # the contact configurations the first pass found: no push from them

    def follow_ik(models, model, poses, q_start, rng, **kw):
        q = np.repeat(np.asarray(q_start)[None], len(poses), axis=0)
        if len(blocked) < len(grasps):
            blocked.append(np.asarray(q_start))
        if any(np.max(np.abs(q_start - b)) < MAX_JUMP for b in blocked):
            q[len(q) // 2:, 0] += 2 * MAX_JUMP
        return q, "", list(poses)

    monkeypatch.setattr(reach_mod, "follow_ik", follow_ik)
    plan = plan_ik(request, proposals, models, np.random.default_rng(0))
    assert plan.failure is None and plan.tried > len(grasps)
    assert all(np.max(np.abs(plan.q[-1] - b)) >= MAX_JUMP for b in blocked)
    kinematic = models.get((), (), 0.0)  # at the contact all the same
    contact = X_WO.multiply(plan.grasp.X_OG)
    assert np.linalg.norm(kinematic.X_WG(plan.q[-1]).translation()
                          - contact.translation()) < 0.005
    blocked.clear()
    monkeypatch.setattr(reach_mod, "PUSH_RESTARTS", 0)
    refused = plan_ik(request, proposals, models, np.random.default_rng(0))
    assert refused.failure is not None and refused.tried == len(grasps)
    assert "the push changes the arm's branch" in refused.failure


def test_a_push_whose_step_between_clear_configurations_collides_is_refused(box_scene,
                                                                            tmp_path,
                                                                            monkeypatch):
    """The reach checks a push between its configurations, as the follow does (bowl seeds 5
    and 7, stop 39: each configuration clear, the step between two passed a finger 2 mm from
    the faucet, and the follow refused what the reach had taken). Halfway through, the push
    swings the arm 0.45 rad about its base; a block where the hand passes halfway (and where
    every configuration reaching the tcp's halfway pose puts the hand) is met by no
    configuration, and the push is refused; without it, it is taken."""
    import dishwash.manipulation.reach as reach_mod

    X_WO, models, grasps, request, proposals = _cube_push(box_scene)
    swings = []

    def follow_ik(models, model, poses, q_start, rng, **kw):
        q = np.repeat(np.asarray(q_start)[None], len(poses), axis=0)
        q[len(q) // 2:, 0] += 0.45
        swings.append(q[len(q) // 2 - 1:len(q) // 2 + 1])
        return q, "", [model.X_WG(c) for c in q]

    monkeypatch.setattr(reach_mod, "follow_ik", follow_ik)
    taken = plan_ik(request, proposals, models, np.random.default_rng(0))
    assert taken.failure is None and taken.carry
    kinematic = models.get((), (), 0.0)
    q_a, q_b = swings[0]
    halfway = 0.5 * (kinematic.X_WG(q_a).translation() + kinematic.X_WG(q_b).translation())
    block = _box_body(tmp_path, "block", [0.06] * 3, halfway)
    blocked = replace(request, bodies=(*request.bodies, block))
    model = models.get(blocked.bodies, blocked.touching, 0.0)
    assert model.config_free(q_a) and model.config_free(q_b)
    assert not model.path_free(np.array([q_a, q_b]))
    refused = plan_ik(blocked, proposals, models, np.random.default_rng(0))
    assert refused.failure is not None
    assert "the push collides between its configurations" in refused.failure


def test_a_carry_that_takes_the_held_object_through_the_kitchen_is_refused(box_scene,
                                                                           tmp_path):
    """Lifted and carried sideways over a block that only the cube's underside meets (the
    arm and the fingers pass above it): the follow's IK succeeds, and the plan is still
    refused, in the IK, after every proposal was tried (the path planner used to refuse it
    later, without trying the others). Without the block it is taken."""
    root, cube, X_WO = box_scene
    block = _box_body(tmp_path, "block", [0.04, 0.04, 0.02],
                      X_WO.translation() + [0.0, 0.125, 0.15])
    models = PlanningModels(RigidTransform())
    grasp = _cube_grasps(cube, X_WO)[0]
    poses = _lift_and_carry(X_WO)[1:]
    up = poses[0].X_WO
    held = MeshBody("cube", (str(root / "cube.obj"),), grasp.X_OG.inverse(), "hand")
    rng = np.random.default_rng(0)
    start = plan_ik(PlanRequest(step=1, kind="reach", q_start=Q_READY, bodies=(),
                                poses=(KeyPose(0.0, up),), grasps=(grasp,), label="at"),
                    propose([KeyPose(0.0, up)], "none", tilt=False), models, rng)
    assert start.failure is None
    proposals = propose(list(poses), "none", tilt=False)
    for obstacles, free in (((), True), ((block,), False)):
        follow = PlanRequest(step=2, kind="follow", q_start=start.q[-1],
                             bodies=(*obstacles, held), poses=poses, grasps=(grasp,),
                             label="carry")
        plan = plan_ik(follow, proposals, models, np.random.default_rng(1))
        if free:
            assert plan.failure is None
        else:
            assert plan.failure is not None and "held object collides" in plan.failure
            assert plan.tried == len(proposals)


def test_once_rinsed_a_carry_back_under_the_stream_is_refused(box_scene, tmp_path):
    """A cube held in the water (`stream` hangs from an outlet above it), then carried 20 cm
    sideways: taken, though the arm stays in the stream's column while the cube is in it
    (only a held object keeps clear of the water). Carried back under the stream after
    that (a rinsed bowl would fill again), it is refused for that, after every proposal."""
    root, cube, X_WO = box_scene
    models = PlanningModels(RigidTransform())
    grasp = _cube_grasps(cube, X_WO)[0]
    up = RigidTransform(X_WO.rotation(), X_WO.translation() + [0.0, 0.0, 0.15])
    side = RigidTransform(X_WO.rotation(), X_WO.translation() + [0.0, 0.2, 0.15])
    held = MeshBody("cube", (str(root / "cube.obj"),), grasp.X_OG.inverse(), "hand")
    column = trimesh.creation.cylinder(0.02, 0.6)
    column.apply_translation([0.0, 0.0, -0.3])
    column.export(tmp_path / "stream.obj")
    stream = MeshBody("stream", (str(tmp_path / "stream.obj"),),
                      RigidTransform(up.translation() + [0.0, 0.0, 0.15]), held_only=True)
    rng = np.random.default_rng(0)
    start = plan_ik(PlanRequest(step=1, kind="reach", q_start=Q_READY, bodies=(),
                                poses=(KeyPose(0.0, up),), grasps=(grasp,), label="at"),
                    propose([KeyPose(0.0, up)], "none", tilt=False), models, rng)
    assert start.failure is None
    in_stream = models.get((held, stream), (), grasp.width)
    assert not in_stream.config_free(start.q[-1])
    assert models.get((stream,), (), grasp.width).config_free(start.q[-1])  # the arm alone
    for back, free in ((False, True), (True, False)):
        poses = (KeyPose(0.0, up, ("water",)), KeyPose(1.0, side),
                 KeyPose(2.0, up if back else RigidTransform(side.translation() + [0, 0.1, 0])))
        proposals = propose(list(poses), "none", tilt=False)
        follow = PlanRequest(step=2, kind="follow", q_start=start.q[-1], bodies=(held,),
                             poses=poses, grasps=(grasp,), stream=stream, label="carry")
        plan = plan_ik(follow, proposals, models, np.random.default_rng(1))
        if free:
            assert plan.failure is None and any(plan.wet) and not plan.wet[-1]
            path = plan_path(follow, plan, models, np.random.default_rng(2))
            assert path.failure is None
            # paced by the key poses' times, from the first to the last; this carry's
            # branch change is joined, which makes the times after it later by what the
            # join adds (`join_times`, tested below)
            assert path.pace is not None and len(path.pace) == len(path.waypoints)
            assert path.pace[0] == 0.0 and path.pace[-1] > 2.0
            assert np.all(np.diff(path.pace) >= 0)
        else:
            assert plan.failure is not None
            assert "passes under the stream again" in plan.failure
            assert plan.tried == len(proposals)


def _held_up(box_scene) -> tuple:
    """The cube held 15 cm above its table, still there a second later: (models, grasp, the
    two key poses, their proposals (turns about z), the held cube's MeshBody)."""
    root, cube, X_WO = box_scene
    grasp = _cube_grasps(cube, X_WO)[0]
    up = RigidTransform(X_WO.rotation(), X_WO.translation() + [0.0, 0.0, 0.15])
    poses = (KeyPose(0.0, up), KeyPose(1.0, up))
    held = MeshBody("cube", (str(root / "cube.obj"),), grasp.X_OG.inverse(), "hand")
    return (PlanningModels(RigidTransform()), grasp, poses, propose(list(poses), "z", tilt=False),
            held)


def test_a_branch_change_rrt_cannot_join_gives_way_to_the_next_proposal(box_scene,
                                                                        monkeypatch, caplog):
    """Each proposal's carry swings the first joint by 1.2 rad (a branch change): the IK
    solves them all (none does better) and joins them by RRT-Connect in turn before taking
    one, so a join that fails on the first proposal (bowl seed 1, stop 14: the whole step
    failed) gives way to the second; the plan then has no jump left for the path planner.
    When no join is found the follow fails."""
    import dishwash.manipulation.carried as carried_mod
    import dishwash.manipulation.follow as follow_mod

    models, grasp, poses, proposals, held = _held_up(box_scene)
    assert len(proposals) >= 2
    a, b = Q_READY + np.eye(7)[0] * 0.6, Q_READY - np.eye(7)[0] * 0.6
    monkeypatch.setattr(follow_mod, "follow_ik", lambda models, model, *args, **kw: (
        np.array([a, b]), "", [model.X_WG(a), model.X_WG(b)]))
    real, calls = carried_mod.rrt_connect, []

    def first_fails(model, q_a, q_b, **kw):
        calls.append(1)
        return None if len(calls) == 1 else real(model, q_a, q_b, **kw)

    follow = PlanRequest(step=2, kind="follow", q_start=a, bodies=(held,), poses=poses,
                         grasps=(grasp,), label="carry")
    monkeypatch.setattr(carried_mod, "rrt_connect", first_fails)
    with caplog.at_level("INFO", logger="dishwash.manipulation.carried"):
        plan = plan_ik(follow, proposals, models, np.random.default_rng(0))
    assert plan.failure is None and plan.tried == len(proposals) and len(calls) == 2
    added = len(plan.q) - 2  # the join is logged: where, and what it added
    assert f"branch changes before configurations 1 ({added} added) of 2" in caplog.text
    assert np.abs(np.diff(plan.q, axis=0)).max() <= MAX_JUMP
    np.testing.assert_array_equal(plan.q[[0, -1]], [a, b])
    assert plan_path(follow, plan, models, np.random.default_rng(0)).failure is None
    monkeypatch.setattr(carried_mod, "rrt_connect", lambda *args, **kw: None)
    plan = plan_ik(follow, proposals, models, np.random.default_rng(0))
    assert "no path joins" in plan.failure and plan.tried == len(proposals)


def test_the_carry_with_the_fewest_branch_changes_is_taken(box_scene, monkeypatch):
    """The first proposal's carry swings the first joint by 1.2 rad (a branch change, which
    RRT-Connect would join off the demonstrated path), the third's by 0.2 rad: the third
    is taken, as it is, without a join; the solving stops there."""
    import dishwash.manipulation.carried as carried_mod
    import dishwash.manipulation.follow as follow_mod

    models, grasp, poses, proposals, held = _held_up(box_scene)
    assert len(proposals) >= 4
    a = Q_READY + np.eye(7)[0] * 0.6
    ends = iter([a - np.eye(7)[0] * 1.2, a - np.eye(7)[0] * 1.3, a - np.eye(7)[0] * 0.2])
    solved = []

    def follow_ik(models, model, *args, **kw):
        b = next(ends)
        solved.append(b)
        return np.array([a, b]), "", [model.X_WG(a), model.X_WG(b)]

    monkeypatch.setattr(follow_mod, "follow_ik", follow_ik)
    monkeypatch.setattr(carried_mod, "rrt_connect", lambda *args, **kw: pytest.fail("joined"))
    follow = PlanRequest(step=2, kind="follow", q_start=a, bodies=(held,), poses=poses,
                         grasps=(grasp,), label="carry")
    plan = plan_ik(follow, proposals, models, np.random.default_rng(0))
    assert plan.failure is None and plan.tried == 3 and len(solved) == 3
    np.testing.assert_array_equal(plan.q, [a, solved[2]])


def _distance_to(model, q, name: str) -> float:
    """The signed distance (m) from the robot at q to the MeshBody `name`."""
    return min(distances_to(model, q, name).values())


@pytest.mark.parametrize("depth, backs_out", [(0.001, True), (0.01, False)])
def test_a_retreat_backs_out_of_a_shallow_contact_it_starts_in(tmp_path, depth, backs_out):
    """The hand lets go with a fingertip 1 mm inside a slab's reconstruction (bowl seed 10:
    0.6 mm into the rack's, and no path left from there): the retreat backs out along its
    approach, and the rest of the path is checked as usual. 1 cm inside, it does not."""
    models = PlanningModels(RigidTransform())
    free = models.get((), (), 0.06)
    X = free.X_WG(Q_READY)
    assert X.rotation().col(2)[2] < -0.5  # the approach points down: the retreat goes up
    slab = _box_body(tmp_path, "slab", [0.3, 0.3, 0.02], X.translation() - [0.0, 0.0, 0.1])
    gap = _distance_to(models.get((slab,), (), 0.06), Q_READY, "slab")  # the fingertips'
    slab = _box_body(tmp_path, "slab2", [0.3, 0.3, 0.02],
                     X.translation() - [0.0, 0.0, 0.1 - gap - depth])
    model = models.get((slab,), (), 0.06)
    assert _distance_to(model, Q_READY, "slab2") == pytest.approx(-depth, abs=5e-4)
    request = PlanRequest(step=3, kind="move", q_start=Q_READY, bodies=(slab,), opening=0.06,
                          retreat=0.08, label="retreat")
    rng = np.random.default_rng(0)
    plan = plan_ik(request, [], models, rng)
    assert plan.failure is None and model.config_free(plan.q[0])
    path = plan_path(request, plan, models, rng)
    if backs_out:
        assert path.failure is None
        np.testing.assert_array_equal(path.waypoints, [Q_READY, plan.q[0]])
    else:
        assert path.failure == "motion planning: no path to retreat"


def test_a_retreat_backs_out_at_retreat_speed_then_goes_home_as_fast_as_it_may():
    """Backed out time-optimally, with a finger still on the cup's handle, the measured hand
    left the planned line sideways and dragged the cup it had let go over (cup seed 5, stop
    22): the back-out is paced at RETREAT_SPEED (the pace row), the way home after it is
    not."""
    from dishwash.manipulation.path_planner import RETREAT_SPEED
    from dishwash.manipulation.retiming import retime_joint_path, tracking_acceleration_limits
    from dishwash.world.fr3 import ACCELERATION_LIMIT, joint_limits, make_control_plant

    models = PlanningModels(RigidTransform())
    request = PlanRequest(step=3, kind="move", q_start=Q_READY, opening=0.05, retreat=0.08,
                          q_goal=Q_READY + [0.3, 0.2, 0.0, 0.2, 0.0, 0.0, 0.3],
                          label="retreat")
    rng = np.random.default_rng(0)
    plan = plan_ik(request, [], models, rng)
    path = plan_path(request, plan, models, rng)
    assert path.failure is None and len(path.waypoints) >= 3
    out = 0.08 / RETREAT_SPEED
    assert path.pace[0] == 0.0 and path.pace[1] == pytest.approx(out)
    np.testing.assert_allclose(path.pace[1:], out)
    plant, fr3, _ = make_control_plant()
    limits = dict(velocity_limits=joint_limits(plant, fr3)["velocity"],
                  acceleration_limits=tracking_acceleration_limits())
    fast = dict(limits, acceleration_limits=ACCELERATION_LIMIT)
    # the back-out alone: at least `out`, where time-optimal it is quicker: by far at the
    # FR3's own accelerations, a little at the tracking limits
    back = [replace(path, waypoints=path.waypoints[:2], pace=p) for p in (path.pace[:2], None)]
    for each, quicker in ((limits, 0.99), (fast, 0.7)):
        assert retime_joint_path(back[0], **each).duration >= out * 0.999
        assert retime_joint_path(back[1], **each).duration < quicker * out
    # the whole move, paced and not (at the FR3's own accelerations)
    for each in (limits, fast):
        timed = retime_joint_path(path, **each)
        unpaced = retime_joint_path(replace(path, pace=None), **each)
        assert timed.failure is None and unpaced.failure is None
    assert timed.duration - unpaced.duration > 0.25 * out


def _tiny_policy(tmp_path) -> tuple[dict, object]:
    mesh = trimesh.creation.box([0.05, 0.05, 0.05])
    for name in ("bowl", "outlet"):
        mesh.export(tmp_path / f"{name}.obj")
    model = {"sdf": "bowl.obj", "visual": "bowl.obj", "parts": ["bowl.obj"]}
    policy = {"objects": {"bowl": {"prompt": "a blue bowl", "model": model, "symmetry": "z",
                                   "X_WO_model": _m(RigidTransform())},
                          "outlet": {"prompt": "the green outlet", "model": model,
                                     "symmetry": "none", "X_WO_model": _m(OUTLET_DEMO)}},
              "primitives": [{"type": "make_contact", "object": "bowl", "start": 0.0,
                              "end": 1.0, "parameters": {
                                  "X_WO_start": _m(RigidTransform()),
                                  "contact_locations_O": [[0.025, 0, 0.03]]}}]}
    (tmp_path / "policy.json").write_text(json.dumps(policy))
    return policy, tmp_path


def test_a_missing_object_ends_the_run_with_a_pose_estimation_failure(tmp_path):
    policy, root = _tiny_policy(tmp_path)
    builder = DiagramBuilder()
    executor = builder.AddSystem(PolicyExecutor(policy, root, q_home=Q_READY,
                                                work_dir=tmp_path / "work"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    ex = executor.GetMyContextFromRoot(context)
    scene = SceneObservation(0.0, missing={"bowl": "'a blue bowl' not seen (0 points)",
                                           "outlet": "'the green outlet' not seen"})
    executor.GetInputPort("scene").FixValue(ex, scene)
    executor.GetInputPort("plan").FixValue(ex, None)
    executor.GetInputPort("trajectory").FixValue(ex, TimedTrajectory())
    executor.GetInputPort("fr3.position_measured").FixValue(ex, Q_READY)
    executor.GetInputPort("hand.state_measured").FixValue(ex, [0.08, 0.0])
    from pydrake.systems.analysis import Simulator
    simulator = Simulator(diagram, context)
    simulator.AdvanceTo(0.1)
    status: Progress = executor.GetOutputPort("status").Eval(ex)
    assert status.phase == "failed"
    assert status.failure.kind == "pose_estimation"
    assert "a blue bowl" in status.failure.message and status.failure.step == \
        "make_contact bowl"


def test_the_arm_stays_where_it_is_when_the_policy_ends(tmp_path):
    """Done or failed for good, the hand holds the arm where it is, not where the last
    motion began (that sent the arm from home back to the lever, past the rack)."""
    policy, root = _tiny_policy(tmp_path)
    executor = PolicyExecutor(policy, root, q_home=Q_READY, work_dir=tmp_path / "work")
    context = executor.CreateDefaultContext()
    q_now = Q_READY + 0.1
    executor.GetInputPort("fr3.position_measured").FixValue(context, q_now)
    executor.GetInputPort("hand.state_measured").FixValue(context, [0.0, 0.0])
    elsewhere = PlanRequest(step=7, kind="move", q_start=Q_READY - 0.3, label="retreat")
    p = executor._next(context, Progress(primitive=0, phase="retreat", step=7,
                                         request=elsewhere), 5.0, Q_READY)
    assert p.phase == "done" and p.request.kind == "hold" and p.request.step == 8
    np.testing.assert_allclose(p.request.q_start, Q_READY)
    p = executor._fail(context, Progress(primitive=0, phase="reach", step=3,
                                         request=elsewhere), 5.0, "other", "the last one")
    assert p.phase == "failed" and p.request.kind == "hold"
    np.testing.assert_allclose(p.request.q_start, q_now)


def _two_objects_executor(tmp_path, opening: float):
    """An executor of the tiny policy with a second object's primitives after the first
    (so a failure goes on to them), the arm at Q_READY and the hand at `opening`: the
    executor, its context, the hand's fixed input and a grasp of the 5 cm box."""
    policy, root = _tiny_policy(tmp_path)
    policy["primitives"].append({**policy["primitives"][0], "object": "outlet",
                                 "start": 2.0, "end": 3.0})
    executor = PolicyExecutor(policy, root, q_home=Q_READY, work_dir=tmp_path / "work")
    context = executor.CreateDefaultContext()
    executor.GetInputPort("fr3.position_measured").FixValue(context, Q_READY)
    hand = executor.GetInputPort("hand.state_measured").FixValue(context, [opening, 0.0])
    grasp = grasps_at(trimesh.creation.box([0.05, 0.05, 0.05]), [0.025, 0, 0.0],
                      RigidTransform())[0]
    return executor, context, hand, grasp


def test_a_failure_with_the_dish_in_the_hand_lets_go_before_backing_out(tmp_path):
    """Backing out while the fingers open would carry the dish off (and score a pick the
    policy never made): the recovery opens the hand where it is, then retreats; a hand that
    closed on nothing backs out closed."""
    executor, context, hand, grasp = _two_objects_executor(tmp_path, 0.02)
    holding = Progress(primitive=0, phase="follow", step=4, grasp=grasp)
    p = executor._fail(context, holding, 1.0, "motion_planning", "no proposal carries it")
    assert p.phase == "recover" and p.request.kind == "hold"
    assert p.request.opening == pytest.approx(grasp.opening)
    assert p.failure.kind == "motion_planning" and p.primitive == 0
    p = executor._next(context, p, 2.2, Q_READY)
    assert p.phase == "retreat" and p.request.kind == "move" and p.request.retreat > 0
    # closed on nothing: the fingers may be beside the dish; back out closed
    hand.GetMutableData().set_value([0.0, 0.0])
    p = executor._fail(context, holding, 1.0, "grasp", "the hand closed on nothing")
    assert p.phase == "retreat" and p.request.kind == "move" and p.request.opening == 0.0
    # closed on nothing by the end of a carry: the dish left the hand on the way
    carried = executor._next(context, replace(holding, held=0.02), 5.0, Q_READY)
    assert carried.failure.kind == "grasp" and "left the hand" in carried.failure.message
    assert carried.phase == "retreat" and carried.request.opening == 0.0
    # with the hand open (it was reaching), straight back
    reaching = Progress(primitive=0, phase="reach", step=2, grasp=None)
    p = executor._fail(context, reaching, 1.0, "motion_planning", "no proposal reaches it")
    assert p.phase == "retreat" and p.request.kind == "move"


def test_after_a_failure_the_failed_objects_later_primitives_are_skipped(tmp_path):
    """The bowl, then the outlet, then the bowl again: the bowl's first make contact
    failing, the executor backs out and goes on with the outlet's, and the bowl's second is
    never started (it was shown from where the failed one would have left the bowl); the
    outlet's failing too, nothing is left and the arm stays where it is. A maintained
    contact failing does not give its object up."""
    executor, context, hand, grasp = _two_objects_executor(tmp_path, 0.08)
    primitives = executor.primitives  # the executor's own (`carried`)
    primitives.append({**primitives[0], "start": 4.0, "end": 5.0})
    def fail(p: Progress, primitive: int, phase: str = "reach") -> Progress:
        """Primitive `primitive` failing, reached from `p` (not while recovering)."""
        return executor._fail(context, replace(p, primitive=primitive, phase=phase,
                                               request=PlanRequest(label=phase)),
                              1.0, "motion_planning", "no proposal reaches it")

    p = fail(Progress(), 0)
    assert p.phase == "retreat" and p.primitive == 0 and p.given_up == ("bowl",)
    p = fail(p, 1)
    assert p.phase == "failed" and p.request.kind == "hold"
    assert p.given_up == ("bowl", "outlet") and len(p.failures) == 2
    assert p.failure.step == "make_contact bowl"
    # a maintained contact failing, the object was touched and may have moved as shown:
    # its later primitives still follow
    primitives.insert(1, {**primitives[0], "type": "maintain_contact"})
    p = fail(Progress(), 1, "follow")
    assert p.phase == "retreat" and p.given_up == () and p.primitive == 1
    p = fail(p, 2)
    assert p.phase == "retreat" and p.given_up == ("outlet",) and p.primitive == 2


def test_a_dish_whose_carry_is_out_of_reach_is_reached_again_kept_still_until_lifted(
        tmp_path):
    """Fork seed 4 (stop 49): the carry's first key pose, the demonstration's fork tipped on
    the counter by the closing pinch, was out of reach. A held dish's reach that fails in
    motion planning is requested once more with the dish kept still where it stands until it
    is lifted (`object_trajectory`'s `still`); failing again, it fails."""
    policy, root = _tiny_policy(tmp_path)
    policy["primitives"][0]["parameters"]["contact_locations_O"] = [[0.025, 0, 0.0]]
    policy["primitives"].append(_tipped_before_the_lift())
    executor = PolicyExecutor(policy, root, q_home=Q_READY, work_dir=tmp_path / "work")
    context = executor.CreateDefaultContext()
    executor.GetInputPort("fr3.position_measured").FixValue(context, Q_READY)
    executor.GetInputPort("hand.state_measured").FixValue(context, [0.08, 0.0])
    traj = executor.GetInputPort("trajectory")
    X_now = RigidTransform([0.25, -0.38, 0.9])
    reaching = executor._reach(context, Progress(poses={"bowl": X_now}, step=1), 2.0, Q_READY)
    assert reaching.phase == "reach" and reaching.step == 2
    assert not reaching.request.poses[1].X_WO.IsExactlyEqualTo(X_now)  # tipped, as shown
    traj.FixValue(context, TimedTrajectory(step=2, failure="motion planning: no proposal "
                                                           "lets the arm reach the bowl"))
    again = executor._advance(context, reaching, 3.0)
    assert again.phase == "reach" and again.step == 3 and again.still == ("bowl",)
    assert again.failure is None and "kept still" in again.log[-1][1]
    assert [k.time for k in again.request.poses] == [3.0, 1.25, 1.5, 2.0, 3.0, 5.0]
    assert again.request.poses[1].X_WO.IsExactlyEqualTo(X_now)
    for a, b in zip(reaching.request.poses[2:], again.request.poses[2:], strict=True):
        assert a.X_WO.IsExactlyEqualTo(b.X_WO)
    traj.FixValue(context, TimedTrajectory(step=3, failure="motion planning: no proposal "
                                                           "lets the arm reach the bowl"))
    failed = executor._advance(context, again, 4.0)
    assert failed.failure.kind == "motion_planning" and failed.phase == "failed"
    # other failures are not tried again
    traj.FixValue(context, TimedTrajectory(step=2, failure="grasp: the hand closed on nothing"))
    assert executor._advance(context, reaching, 3.0).failure.kind == "grasp"


def test_the_hand_lets_go_a_little_wider_than_what_it_closed_on(tmp_path):
    """Opened as wide as it came in, a finger beside a cup's wall pressed on the handle and
    the retreat lifted the cup by it: the hand lets go RELEASE_SPARE wider than it closed,
    never wider than it came in, and keeps that opening backing out."""
    from dishwash.manipulation.execution import RELEASE_SPARE

    executor, context, hand, grasp = _two_objects_executor(tmp_path, 0.034)
    assert grasp.opening > 0.034 + RELEASE_SPARE
    # closing measures what the hand holds (here the next primitive is not a maintained
    # contact, so the executor lets go at once and recovers)
    p = executor._next(context, Progress(primitive=0, phase="close", step=3, grasp=grasp),
                       1.0, Q_READY)
    assert p.held == pytest.approx(0.034)
    assert p.phase == "recover" and p.request.opening == pytest.approx(0.034 + RELEASE_SPARE)
    # at the end of a maintained contact
    p = executor._next(context, Progress(primitive=0, phase="follow", step=4, grasp=grasp,
                                         held=0.034), 1.0, Q_READY)
    assert p.phase == "open" and p.request.kind == "hold"
    assert p.request.opening == pytest.approx(0.034 + RELEASE_SPARE)
    p = executor._next(context, p, 1.5, Q_READY)
    assert p.phase == "retreat" and p.request.kind == "move"
    assert p.request.opening == pytest.approx(0.034 + RELEASE_SPARE)
    # a wide dish: no wider than the hand came in
    hand.GetMutableData().set_value([grasp.opening - 0.002, 0.0])
    p = executor._next(context, Progress(primitive=0, phase="follow", step=4, grasp=grasp,
                                         held=grasp.opening - 0.002), 1.0, Q_READY)
    assert p.request.opening == pytest.approx(grasp.opening)


def test_the_support_is_the_top_of_the_parts_under_the_dish(tmp_path):
    """The counter's convex parts under a fork (their tops 3-5 mm proud of it, as the
    reconstruction leaves them) and a sink wall beside it 5 cm lower: the support is the
    counter's top. Parts elsewhere, or above the dish's base, do not count."""
    from dishwash.manipulation.trajectory import support_top

    def part(name, lo, hi):
        path = tmp_path / f"{name}.obj"
        box = trimesh.creation.box(np.subtract(hi, lo))
        box.apply_translation(np.add(lo, hi) / 2)
        box.export(path)
        return str(path)

    parts = (part("a", [0.0, -0.1, 0.8], [0.2, 0.0, 0.903]),
             part("b", [0.2, -0.1, 0.8], [0.4, 0.0, 0.905]),
             part("sink", [0.0, 0.0, 0.8], [0.4, 0.02, 0.855]),
             part("far", [1.0, 1.0, 0.8], [1.2, 1.2, 0.95]),
             part("faucet", [0.1, -0.05, 0.9], [0.12, -0.03, 1.2]))
    fork = np.column_stack([np.linspace(0.1, 0.3, 50), np.full(50, -0.03),
                            np.linspace(0.897, 0.91, 50)])
    assert support_top(parts, fork) == pytest.approx(0.904)
    assert support_top((), fork) is None
    assert support_top(parts[3:4], fork) is None


def test_the_kitchen_is_decomposed_on_its_own_where_a_dish_is_set_down():
    """A box round the end of each maintained contact of a held dish that ends on the
    environment (the rack); none for the lever, which the hand pushes and lets go of in
    the air, nor for a carry that ends in the air."""
    from dishwash.manipulation.trajectory import SET_DOWN_MARGIN, set_down_boxes

    def at(x, y, z):
        return RigidTransform([x, y, z]).GetAsMatrix4().tolist()

    prims = [
        {"type": "maintain_contact", "object": "lever",
         "parameters": {"X_WO_end": at(0.6, 0.0, 1.1), "contact_set_end": ["environment"]}},
        {"type": "make_contact", "object": "fork",
         "parameters": {"X_WO_end": at(0.2, -0.4, 0.9), "contact_set_end": ["environment"]}},
        {"type": "maintain_contact", "object": "fork",
         "parameters": {"X_WO_end": at(0.31, 0.51, 0.91), "contact_set_end": ["environment"]}},
        {"type": "maintain_contact", "object": "cup",
         "parameters": {"X_WO_end": at(0.3, 0.0, 1.0), "contact_set_end": []}},
    ]
    (lower, upper), = set_down_boxes(prims)
    half, below, above = SET_DOWN_MARGIN
    np.testing.assert_allclose(lower, [0.31 - half, 0.51 - half, 0.91 - below])
    np.testing.assert_allclose(upper, [0.31 + half, 0.51 + half, 0.91 + above])
    assert set_down_boxes([]) == []


def test_a_branch_change_moves_back_to_where_the_arm_is_clearest(tmp_path):
    """A carry in the air past a post, whose last two configurations are on another branch
    of the arm (the elbow elsewhere): the change moves back to the first step, where the
    arm is farthest from the post, the later branch solved back to there (every
    configuration still reaches its pose, clear of the post; the last is kept). Where a pose
    before it is on a support (not in the air), the change stays."""
    models, free, model = _robot_and_box(tmp_path, "post", [0.5, 0.15, 0.2], [0.7, 0.3, 0.7])
    down = RotationMatrix.MakeXRotation(np.pi)
    poses = [RigidTransform(down, [x, 0.0, 0.35]) for x in np.linspace(0.40, 0.50, 6)]
    rng = np.random.default_rng(0)
    q = [solve_ik(free, poses[0], Q_READY, rng=rng, min_distance=0.0).q]
    for X in poses[1:4]:
        q.append(solve_ik(free, X, q[-1], rng=rng, min_distance=0.0, starts=1).q)
    elbow = Q_READY + np.array([-1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    last = solve_ik(free, poses[5], elbow, rng=rng, min_distance=0.0, starts=1).q
    q += [solve_ik(free, poses[4], last, rng=rng, min_distance=0.0, starts=1).q, last]
    assert [i for i in range(1, 6) if changes_branch(q[i - 1], q[i])] == [4]
    raised, reached = _raised_joins(models, model, poses, q, list(poses), [True] * 6,
                                    np.random.default_rng(0))
    assert [i for i in range(1, 6) if changes_branch(raised[i - 1], raised[i])] == [1]
    assert model.clearance(raised[0]) > model.clearance(q[3]) + 0.005
    np.testing.assert_array_equal(raised[0], q[0])
    np.testing.assert_array_equal(raised[-1], q[-1])
    for qi, X, X_reached in zip(raised, poses, reached, strict=True):
        assert model.config_free(qi) and X_reached is X
        assert np.linalg.norm(model.X_WG(qi).translation() - X.translation()) < 0.005
    kept, _ = _raised_joins(models, model, poses, q, list(poses),
                            [True, True, False, True, True, True], np.random.default_rng(0))
    assert [i for i in range(1, 6) if changes_branch(kept[i - 1], kept[i])] == [4]


def test_a_join_with_the_object_in_the_hand_is_paced(box_scene):
    """The demonstration's 0.1 s between two configurations a jump apart (the first joint
    swung by 1.2 rad) would have RRT-Connect's join swing the held cube across at the arm's
    full speed (bowl seed 5: it fell from the hand): the join is paced at JOIN_SPEED and
    JOIN_TURN at most, and the demonstration's times after it come that much later. A
    demonstration slow enough is kept."""
    root, cube, X_WO = box_scene
    models = PlanningModels(RigidTransform())
    free = models.get((), (), 0.0)
    a, b = Q_READY + np.eye(7)[0] * 0.6, Q_READY - np.eye(7)[0] * 0.6
    c = b + np.eye(7)[1] * 0.05
    held = MeshBody("cube", (str(root / "cube.obj"),), RigidTransform([0.0, 0.0, 0.08]), "hand")
    request = PlanRequest(step=2, kind="follow", q_start=a, label="carry", bodies=(held,))
    grasp = _cube_grasps(cube, X_WO)[0]
    for times, slow in (((0.0, 0.1, 0.2), False), ((0.0, 100.0, 100.1), True)):
        plan = IkPlan(2, np.array([a, b, c]), grasp, air=(True,) * 3, times=times)
        joined = join_jumps(request, plan, models, np.random.default_rng(0))
        q, t = np.asarray(joined.q), np.asarray(joined.times)
        assert len(t) == len(q) and np.all(np.diff(t) >= 0)
        k_b = len(q) - 2
        assert np.allclose(q[k_b], b) and np.allclose(q[-1], c)
        if slow:
            assert t[k_b] == pytest.approx(100.0) and t[-1] == pytest.approx(100.1)
            continue
        X = [free.X_WG(qi) for qi in q[:k_b + 1]]
        moved = np.linalg.norm(X[-1].translation() - X[0].translation())
        turned = X[0].rotation().InvertAndCompose(X[-1].rotation()).ToAngleAxis().angle()
        assert moved > 0.3  # the tcp swings across
        assert t[k_b] - t[0] >= max(moved / JOIN_SPEED, turned / JOIN_TURN) - 1e-9
        for i in range(k_b):  # no segment faster than the join's speed
            step = np.linalg.norm(X[i + 1].translation() - X[i].translation())
            assert step / (t[i + 1] - t[i]) <= JOIN_SPEED * 1.0001
        assert t[-1] - t[k_b] == pytest.approx(0.1)  # after it, the demonstration's pace


def test_a_join_keeps_the_held_object_further_from_the_kitchen_where_it_can(tmp_path):
    """Round a wall, with a box in the hand: the join keeps the box HELD_JOIN_MARGIN more from
    the wall (free in the model with its padding raised so), where the way planned at the
    model's own padding passes within 1 cm; where no way keeps the margin (one of 0.5 m),
    the join is still found, at the model's own padding."""
    import dishwash.manipulation.carried as carried_mod

    models, _, _ = _robot_and_box(tmp_path, "wall", [0.2, -0.01, 0.0], [0.8, 0.01, 0.55])
    trimesh.creation.box([0.04, 0.04, 0.15], trimesh.transformations.translation_matrix(
        [0.0, 0.0, 0.075])).export(tmp_path / "tray.obj")
    tray = MeshBody("tray", (str(tmp_path / "tray.obj"),), RigidTransform(), "hand")
    wall = MeshBody("wall", (str(tmp_path / "wall.obj"),))
    model = models.get((wall, tray), (), 0.02)
    a, b = Q_READY + np.eye(7)[0] * -1.0, Q_READY + np.eye(7)[0]
    assert not model.edge_free(a, b)

    def held_free(path, margin: float) -> bool:
        with model.margin(0.0, held=margin):
            return model.path_free(path, step=0.005)

    kept = calmest_join(model, a, b, np.random.default_rng(3), tries=2)
    assert held_free(kept, carried_mod.HELD_JOIN_MARGIN)
    near = calmest_join(model, a, b, np.random.default_rng(3), tries=2, held_margin=0.0)
    assert model.path_free(near, step=0.005) and not held_free(near, 0.01)
    fallback = calmest_join(model, a, b, np.random.default_rng(3), tries=2, held_margin=0.5)
    assert fallback is not None and model.path_free(fallback, step=0.005)
    assert not held_free(fallback, 0.5)
    for path in (kept, fallback):
        np.testing.assert_array_equal(path[0], a)
        np.testing.assert_array_equal(path[-1], b)


def test_a_join_takes_the_way_that_sweeps_the_hand_least(tmp_path):
    """Round a wall (the straight edge meets it), the join is the RRT-Connect way, of
    JOIN_TRIES, along which the hand strays least (`sweep`): no more than any of the ways
    the same random stream gives one by one, and collision-free. Where the straight edge is
    free it is taken at once."""
    import dishwash.manipulation.carried as carried_mod

    models, free, model = _robot_and_box(tmp_path, "wall", [0.2, -0.01, 0.0], [0.8, 0.01, 0.55])
    a, b = Q_READY + np.eye(7)[0] * -1.0, Q_READY + np.eye(7)[0]
    assert not model.edge_free(a, b)
    rng = np.random.default_rng(3)
    ways = [carried_mod.rrt_connect(model, a, b, rng=rng) for _ in range(carried_mod.JOIN_TRIES)]
    sweeps = [sweep(model, w) for w in ways]
    assert max(sweeps) > min(sweeps) + 0.01  # the ways differ
    calm = calmest_join(model, a, b, np.random.default_rng(3))
    assert sweep(model, calm) == pytest.approx(min(sweeps))
    assert model.path_free(calm, step=0.005)
    np.testing.assert_array_equal(calm[0], a)
    np.testing.assert_array_equal(calm[-1], b)
    straight = calmest_join(free, a, Q_READY, np.random.default_rng(3))
    direction = (Q_READY - a) / np.linalg.norm(Q_READY - a)
    offsets = straight - a
    np.testing.assert_allclose(offsets - np.outer(offsets @ direction, direction), 0,
                               atol=1e-12)


def test_a_push_that_turned_the_lever_short_is_made_again_with_the_lever_half_turned(
        tmp_path):
    """The home lever points forward and is lifted; the lab's model fits it as well turned
    half a turn about the handle's long axis, and so turned, the push pressed it down into its
    stop. Seen turned short of the turn it was to make (or the other way), the lever is taken
    half a turn about its long axis (the way the push goes is then the other) and its
    primitives are made again; a push that turned it as far as it was to changes nothing."""
    handle = trimesh.creation.box([0.018, 0.018, 0.09])
    handle.apply_translation([0, 0, 0.045])
    F = half_turn(handle)
    # the handle stays where it is, and the faces across it swap
    moved = F.multiply(handle.vertices.T).T
    np.testing.assert_allclose(np.sort(moved, axis=0), np.sort(handle.vertices, axis=0),
                               atol=1e-9)
    np.testing.assert_allclose(F.multiply([0.009, 0, 0.08]), [-0.009, 0, 0.08], atol=1e-9)
    policy, root = _tiny_policy(tmp_path)
    handle.export(root / "lever.obj")
    model = {"sdf": "lever.obj", "visual": "lever.obj", "parts": ["lever.obj"]}
    policy["objects"]["lever"] = {"prompt": "the blue lever", "model": model,
                                  "symmetry": "none", "X_WO_model": _m(RigidTransform())}
    executor = PolicyExecutor(policy, root, q_home=Q_READY, work_dir=tmp_path / "work")
    # the home handle, pointing forward (-x) from its hinge
    X_start = RigidTransform(RotationMatrix.MakeYRotation(-np.pi / 2), [0.55, 0.14, 1.22])
    axis = np.array([0.0, 1.0, 0.0])
    short = X_start.multiply(RigidTransform(RotationMatrix(AngleAxis(0.11, axis))))
    back = X_start.multiply(RigidTransform(RotationMatrix(AngleAxis(-0.11, axis))))
    right = X_start.multiply(RigidTransform(RotationMatrix(AngleAxis(0.5, axis))))
    pushed = ("lever", 3, X_start, axis, 0.55)
    p = Progress(primitive=6, pushed=pushed, poses={"lever": right}, first={"lever": X_start})
    kept = executor._check_push(p, 1.0)
    assert kept.flipped == () and kept.primitive == 6 and kept.pushed == ()
    assert executor._check_push(replace(p, poses={"lever": back}), 1.0).flipped == ("lever",)
    wrong = short
    p = replace(p, poses={"lever": wrong})
    again = executor._check_push(p, 1.0)
    assert again.flipped == ("lever",) and again.primitive == 3 and again.pushed == ()
    np.testing.assert_allclose(again.poses["lever"].GetAsMatrix4(),
                               wrong.multiply(F).GetAsMatrix4(), atol=1e-12)
    np.testing.assert_allclose(again.first["lever"].GetAsMatrix4(),
                               X_start.multiply(F).GetAsMatrix4(), atol=1e-12)
    # the back face the lab's push starts from is now under the handle, and the turn that
    # tipped the lab's handle forward lifts this one
    contact_O = np.array([0.009, 0.0, 0.08])
    assert X_start.multiply(contact_O)[2] > X_start.multiply([0, 0, 0.08])[2]
    assert again.first["lever"].multiply(contact_O)[2] < X_start.multiply([0, 0, 0.08])[2]
    tip_O, tipped = np.array([0, 0, 0.09]), RigidTransform(RotationMatrix(AngleAxis(
        0.3, np.array([0.0, -1.0, 0.0]))))  # the lab's turn on, in its own frame
    before = again.first["lever"].multiply(tip_O)[2]
    after = again.first["lever"].multiply(tipped).multiply(tip_O)[2]
    assert after > before
    assert X_start.multiply(tipped).multiply(tip_O)[2] < X_start.multiply(tip_O)[2]
    # once only
    twice = executor._check_push(replace(again, primitive=6, pushed=pushed), 1.0)
    assert twice.flipped == ("lever",) and twice.primitive == 6
    assert 0.029 / 0.707 < SHORT < 0.412 / 0.699  # the home lever, fork seed 7's (stop 47)

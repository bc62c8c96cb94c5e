"""The planning model (FR3 + reconstructed meshes) and its IK and RRT-Connect algorithms.

Obstacles are trimesh boxes written as OBJ convex parts, the way ModelBuilder's CoACD parts
reach the planner.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from distances import distances_to
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.planning import RobotCollisionType

from dishwash.manipulation.ik import pose_error, pose_error_about, solve_ik, solve_ik_path
from dishwash.manipulation.messages import MeshBody
from dishwash.manipulation.path_planner import TRANSIT_MARGIN, transit
from dishwash.manipulation.planning_model import PLANNING_MARGIN, build_planning_model, densify
from dishwash.manipulation.rrt import Relaxed, rrt_connect, shortcut
from dishwash.world.fr3 import Q_READY, joint_limits, make_control_plant

BASE = RigidTransform()
#: A configuration reachable without trouble (Q_READY, turned and bent a little).
Q_KNOWN = Q_READY + np.array([0.3, 0.2, 0.0, 0.3, 0.0, -0.1, 0.0])
#: The same posture as Q_READY, turned to either side of a wall in front of the robot.
Q_RIGHT = Q_READY + np.array([-1.0, 0, 0, 0, 0, 0, 0])
Q_LEFT = Q_READY + np.array([1.0, 0, 0, 0, 0, 0, 0])


@pytest.fixture(scope="module")
def parts_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("parts")


def box_part(folder, name, lo, hi) -> str:
    """An OBJ box from corner lo to corner hi (in its body's frame)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    path = folder / f"{name}.obj"
    transform = trimesh.transformations.translation_matrix((lo + hi) / 2)
    trimesh.creation.box(extents=hi - lo, transform=transform).export(path)
    return str(path)


def box_around(folder, name, center, size) -> str:
    center = np.asarray(center, float)
    return box_part(folder, name, center - np.asarray(size) / 2, center + np.asarray(size) / 2)


@pytest.fixture(scope="module")
def free_model():
    return build_planning_model(X_WBase=BASE, bodies=[])


@pytest.fixture(scope="module")
def wall(parts_dir):
    """A wall in the x-z plane in front of the robot, up to 0.55 m."""
    return MeshBody("wall", (box_part(parts_dir, "wall", [0.2, -0.01, 0.0], [0.8, 0.01, 0.55]),))


@pytest.fixture(scope="module")
def wall_model(wall):
    return build_planning_model(X_WBase=BASE, bodies=[wall])


def X_WHand(model, q) -> RigidTransform:
    context = model.checker.UpdatePositions(model.full_q(q))
    return model.plant.GetBodyByName("fr3_hand", model.hand).EvalPoseInWorld(context)


# --- the planning model ---------------------------------------------------------------------

def test_model_plans_the_arm_with_fingers_held(free_model):
    model = free_model
    assert model.plant.num_positions() == 9
    q = model.full_q(Q_KNOWN)
    np.testing.assert_array_equal(model.arm_q(q), Q_KNOWN)
    np.testing.assert_allclose(q[model.finger_indices], [0.04, 0.04])
    control, fr3, _ = make_control_plant()
    limits = joint_limits(control, fr3)
    np.testing.assert_array_equal(model.lower, limits["lower"])
    np.testing.assert_array_equal(model.upper, limits["upper"])
    # the tcp is the control plant's
    context = control.CreateDefaultContext()
    control.SetPositions(context, fr3, Q_KNOWN)
    X = control.GetFrameByName("tcp").CalcPoseInWorld(context)
    assert max(pose_error(model.X_WG(Q_KNOWN), X)) < 1e-9
    # the capsules of links two joints apart overlap, and are filtered: the robot is free
    assert model.config_free(Q_READY) and model.config_free(Q_KNOWN)
    assert 0.0 < model.clearance(Q_READY) < 1.0
    with pytest.raises(ValueError, match="7 joints"):
        model.full_q(np.zeros(9))
    closed = build_planning_model(X_WBase=BASE, bodies=[], opening=0.0)
    assert closed.config_free(Q_READY)  # the pads touch each other: filtered


def test_model_rejects_bad_bodies(parts_dir, wall):
    part = wall.parts[0]
    with pytest.raises(ValueError, match="parent 'table'"):
        build_planning_model(X_WBase=BASE, bodies=[MeshBody("a", (part,), parent="table")])
    with pytest.raises(ValueError, match="does not exist"):
        build_planning_model(X_WBase=BASE,
                             bodies=[MeshBody("a", (str(parts_dir / "missing.obj"),))])
    with pytest.raises(ValueError, match="used twice"):
        build_planning_model(X_WBase=BASE, bodies=[wall, wall])
    with pytest.raises(ValueError, match="touching"):
        build_planning_model(X_WBase=BASE, bodies=[wall], touching=["bowl"])
    with pytest.raises(ValueError, match="opening"):
        build_planning_model(X_WBase=BASE, bodies=[], opening=0.2)
    with pytest.raises(ValueError, match="arm_padding must be >= 0"):
        build_planning_model(X_WBase=BASE, bodies=[], arm_padding=-0.01)
    with pytest.raises(ValueError, match="'a': held_only, but its parent is 'hand'"):
        build_planning_model(X_WBase=BASE, bodies=[MeshBody("a", (part,), parent="hand",
                                                            held_only=True)])


def test_model_of_fifty_parts_builds_fast(parts_dir, free_model):
    """50 pebbles (162-vertex convex parts) in a layer at the height of Q_READY's tcp."""
    tcp = free_model.X_WG(Q_READY).translation()
    parts = []
    for i in range(50):
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
        sphere.apply_translation(tcp + [0.07 * (i % 5 - 2), 0.07 * (i // 5 - 4.5), 0.0])
        parts.append(str(parts_dir / f"pebble{i:02d}.obj"))
        sphere.export(parts[-1])
    start = time.perf_counter()
    model = build_planning_model(X_WBase=BASE, bodies=[MeshBody("pebbles", tuple(parts))])
    elapsed = time.perf_counter() - start
    assert elapsed < 3.0  # about 0.3 s on 2 cores
    assert not model.config_free(Q_READY)
    behind = Q_READY + np.array([2.0, 0, 0, 0, 0, 0, 0])
    assert model.config_free(behind)


def test_held_object_is_carried(parts_dir, free_model):
    """A box held at the tcp, reaching 28 cm beyond it: a block there is hit by the box, not
    by the robot. The box overlaps the finger pads, which the model filters."""
    held = MeshBody("tray", (box_part(parts_dir, "tray", [-0.025, -0.047, -0.02],
                                      [0.025, 0.047, 0.28]),), RigidTransform(), "hand")
    tip = free_model.X_WG(Q_READY).multiply([0.0, 0.0, 0.30])
    block = MeshBody("block", (box_around(parts_dir, "block", tip + [0, 0, -0.02], [0.12] * 3),))
    robot_only = build_planning_model(X_WBase=BASE, bodies=[block])
    carrying = build_planning_model(X_WBase=BASE, bodies=[block, held])
    held_alone = build_planning_model(X_WBase=BASE, bodies=[held])
    assert robot_only.config_free(Q_READY)
    assert held_alone.config_free(Q_READY)
    assert carrying.checker.IsCollisionFilteredBetween(
        carrying.body("tray"), carrying.plant.GetBodyByName("fr3_leftfinger"))
    assert not carrying.config_free(Q_READY)
    assert carrying.clearance(Q_READY) < 0.0
    # it moves with the hand: turned away from the block, the box is clear
    assert carrying.config_free(Q_LEFT)
    # a block only a held object keeps clear of (the running stream): the box meets it,
    # the robot does not
    stream = replace(block, held_only=True)
    assert build_planning_model(X_WBase=BASE, bodies=[stream]).config_free(Q_READY)
    assert not build_planning_model(X_WBase=BASE, bodies=[stream, held]).config_free(Q_READY)


def test_a_held_margin_pads_only_the_held_object_against_the_kitchen(parts_dir, free_model):
    """`margin(0, held=m)` raises the held box's padding to the kitchen by m and nothing
    else: the box's end 2 cm from a block is in collision at a held margin of 3 cm, free at
    1 cm; the robot alone at the same spot, and a block only the held object keeps clear of
    (the running stream), are not padded more; the paddings are restored after."""
    held = MeshBody("tray", (box_part(parts_dir, "tray", [-0.025, -0.047, -0.02],
                                      [0.025, 0.047, 0.28]),), RigidTransform(), "hand")
    # square to the tcp's frame, its face 2 cm past the box's end
    block = MeshBody("block", (box_part(parts_dir, "block", [-0.06, -0.06, 0.30],
                                        [0.06, 0.06, 0.42]),), free_model.X_WG(Q_READY))
    carrying = build_planning_model(X_WBase=BASE, bodies=[block, held])
    robot_only = build_planning_model(X_WBase=BASE, bodies=[block])
    stream = build_planning_model(X_WBase=BASE, bodies=[replace(block, held_only=True), held])
    for model in (carrying, robot_only, stream):
        assert model.config_free(Q_READY)
    with carrying.margin(0.0, held=0.01):
        assert carrying.config_free(Q_READY)
    with carrying.margin(0.0, held=0.03):
        assert not carrying.config_free(Q_READY)
        with carrying.margin(0.0):  # inside another block, the model's own
            assert carrying.config_free(Q_READY)
    assert carrying.config_free(Q_READY)  # restored
    for model in (robot_only, stream):
        with model.margin(0.0, held=0.03):
            assert model.config_free(Q_READY)


def test_fingers_may_rest_on_a_counter_with_their_own_padding(parts_dir, free_model):
    """The fingertips 5 mm into a counter (a pinch of a flat fork from it): the model with
    the fingers' padding at -12 mm lets them be; the hand above is still padded as usual,
    and a planning margin adds to the fingers' padding without undoing it."""
    down = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0.5, 0.0, 0.3])
    q0 = solve_ik(free_model, down, Q_READY, rng=np.random.default_rng(0)).q
    tips = down.multiply([0.0, 0.0, 0.015])  # the fingertips' level
    counter = MeshBody("counter", (box_part(parts_dir, "counter", tips + [-0.2, -0.2, -0.1],
                                            tips + [0.2, 0.2, 0.005]),))
    strict = build_planning_model(X_WBase=BASE, bodies=[counter], padding=0.003)
    resting = build_planning_model(X_WBase=BASE, bodies=[counter], padding=0.003,
                                   finger_padding=-0.012)
    assert not strict.config_free(q0)
    assert resting.config_free(q0)
    with resting.margin(0.002):
        assert resting.config_free(q0)  # -12 + 2 mm still lets 5 mm in
    with resting.margin(0.008):
        assert not resting.config_free(q0)
    assert resting.config_free(q0)  # restored
    # lowered 1.5 cm more, the fingers are 2 cm in: deeper than their padding lets them be
    lower = down.multiply(RigidTransform([0.0, 0.0, 0.015]))
    q = solve_ik(free_model, lower, q0, rng=np.random.default_rng(0)).q
    assert not resting.config_free(q)


def test_the_arm_keeps_its_own_padding_and_the_ik_keeps_it_too(parts_dir):
    """A shelf 8 mm above fr3_link5 at Q_KNOWN (the hand far below it): free at the model's
    3 mm padding, not with the arm's links padded by 13 mm, also inside a margin block and
    after it; IK for Q_KNOWN's tcp pose keeps fr3_link5 13 mm from the shelf and still
    reaches the pose. A counter 8 mm below the hand is free either way."""
    shelf = MeshBody("shelf", (box_around(parts_dir, "shelf", [0.0, 0.0, 0.8154],
                                          [0.03, 0.03, 0.03]),))
    plain = build_planning_model(X_WBase=BASE, bodies=[shelf], padding=0.003)
    padded = build_planning_model(X_WBase=BASE, bodies=[shelf], padding=0.003,
                                  arm_padding=0.013)
    assert distances_to(plain, Q_KNOWN, "shelf")["fr3_link5"] == pytest.approx(0.008, abs=5e-4)
    assert plain.config_free(Q_KNOWN) and plain.arm_padding == plain.padding
    assert not padded.config_free(Q_KNOWN)
    with padded.margin(0.0):
        assert not padded.config_free(Q_KNOWN)
    assert not padded.config_free(Q_KNOWN)  # restored
    X = plain.X_WG(Q_KNOWN)
    near = solve_ik(plain, X, Q_KNOWN, min_distance=0.0, rng=np.random.default_rng(0))
    assert near.success and np.max(np.abs(near.q - Q_KNOWN)) < 0.05  # where it was
    result = solve_ik(padded, X, Q_KNOWN, min_distance=0.0, rng=np.random.default_rng(0))
    assert result.success and padded.config_free(result.q)
    assert min(distances_to(padded, result.q, "shelf").values(), default=0.1) >= 0.013
    dp, angle = pose_error(padded.X_WG(result.q), X)
    assert dp < 0.004 and angle < 0.04
    # the hand is not an arm link: 8 mm above a counter it is free with the arm padded
    tcp = X.translation()

    def counter(top: float) -> MeshBody:
        return MeshBody("counter", (box_part(parts_dir, f"counter_{top:.4f}",
                                             tcp - [0.1, 0.1, 0.1], tcp + [0.1, 0.1, top]),))

    probe = build_planning_model(X_WBase=BASE, bodies=[counter(-0.05)])
    gap = min(distances_to(probe, Q_KNOWN, "counter").values())  # to the fingertips
    for arm_padding in (None, 0.013):
        model = build_planning_model(X_WBase=BASE, bodies=[counter(-0.05 + gap - 0.008)],
                                     padding=0.003, arm_padding=arm_padding)
        assert 0.003 < min(distances_to(model, Q_KNOWN, "counter").values()) < 0.013
        assert model.config_free(Q_KNOWN)


# --- inverse kinematics ---------------------------------------------------------------------

def test_ik_reaches_a_reachable_pose(free_model):
    X = free_model.X_WG(Q_KNOWN)
    result = solve_ik(free_model, X, Q_READY, rng=np.random.default_rng(0))
    assert result.success and result.reason == "" and result.attempts >= 1
    dp, angle = pose_error(free_model.X_WG(result.q), X)
    assert dp < 0.004 and angle < 0.04
    assert free_model.config_free(result.q) and free_model.within_limits(result.q)
    assert not result.q.flags.writeable


def test_ik_goes_on_from_the_next_guess_when_a_solve_throws(free_model, monkeypatch,
                                                            caplog):
    """FCL's distance query may throw inside SNOPT (cup seed 6: GJK between two of the arm's
    capsules); that guess has no answer, the next is tried, and the pose is reached."""
    import dishwash.manipulation.ik as ik

    real, calls = ik.Solve, []

    def first_throws(*args, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("Exception while evaluating SNOPT costs and constraints: "
                               "'Error with configuration\n  Original error message: ...")
        return real(*args, **kw)

    monkeypatch.setattr(ik, "Solve", first_throws)
    X = free_model.X_WG(Q_KNOWN)
    with caplog.at_level("WARNING", logger="dishwash.manipulation.ik"):
        result = solve_ik(free_model, X, Q_READY, rng=np.random.default_rng(0))
    assert result.success and result.attempts >= 2
    assert "the solve from one guess threw (Exception while evaluating SNOPT" in caplog.text


@pytest.mark.parametrize("where, reason", [
    (RigidTransform([2.0, 0.0, 0.5]), "beyond reach"),
    (RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0.0, 0.0, 1.45]), "unreachable"),
])
def test_ik_reports_an_unreachable_pose(free_model, where, reason):
    result = solve_ik(free_model, where, Q_READY, rng=np.random.default_rng(0), starts=4)
    assert not result.success and result.q is None
    assert result.reason.startswith(reason)


def test_ik_keeps_its_distance_from_a_box(parts_dir, free_model):
    """A box where the elbow of the natural answer would be: the answer goes around it (or the
    failure is reported)."""
    X = free_model.X_WG(Q_KNOWN)
    natural = solve_ik(free_model, X, Q_READY, rng=np.random.default_rng(0))
    context = free_model.checker.UpdatePositions(free_model.full_q(natural.q))
    elbow = free_model.plant.GetBodyByName("fr3_link4").EvalPoseInWorld(context).translation()
    box = MeshBody("box", (box_around(parts_dir, "elbow_box", elbow, [0.12] * 3),))
    model = build_planning_model(X_WBase=BASE, bodies=[box])
    assert not model.config_free(natural.q)
    result = solve_ik(model, X, Q_READY, min_distance=0.01, rng=np.random.default_rng(0))
    if result.success:
        assert model.config_free(result.q)
        assert model.clearance(result.q) >= 0.01
        dp, angle = pose_error(model.X_WG(result.q), X)
        assert dp < 0.004 and angle < 0.04
    else:
        assert result.reason in ("in collision", "unreachable")


def test_ik_for_a_grasp_filters_the_grasped_object(parts_dir, free_model):
    """The pads touch the object being grasped: `touching` lets the hand touch it."""
    X_WG = free_model.X_WG(Q_KNOWN)
    cube = box_around(parts_dir, "cube", [0.0, 0.0, 0.0], [0.03, 0.09, 0.03])
    bowl = MeshBody("bowl", (cube,), X_WG)
    strict = build_planning_model(X_WBase=BASE, bodies=[bowl])
    grasping = build_planning_model(X_WBase=BASE, bodies=[bowl], touching=["bowl"])
    assert not strict.config_free(Q_KNOWN)
    assert grasping.config_free(Q_KNOWN)
    result = solve_ik(grasping, X_WG, Q_READY, rng=np.random.default_rng(0))
    assert result.success, result.reason


def test_ik_may_turn_about_a_free_axis(parts_dir, free_model):
    """A box where the hand would be at the target: held fixed, the pose is only reachable in
    collision; free to turn about a line 12 cm beside the tcp (a bowl's axis, held at the
    rim), the answer puts the line where the target does and the hand elsewhere on its
    circle."""
    X = free_model.X_WG(Q_KNOWN)
    axis = (np.array([0.0, 0.12, 0.0]), np.array([1.0, 0.0, 0.0]))
    p_W, a_W = X.multiply(axis[0]), X.rotation().multiply(axis[1])
    turn = RigidTransform(p_W).multiply(RigidTransform(RotationMatrix(
        AngleAxis(np.pi / 2, a_W)))).multiply(RigidTransform(-p_W))
    target = turn.multiply(X)
    box = MeshBody("box", (box_around(parts_dir, "hand_box", target.multiply([0, 0, -0.09]),
                                      [0.07] * 3),))
    model = build_planning_model(X_WBase=BASE, bodies=[box])
    assert model.config_free(Q_KNOWN)
    fixed = solve_ik(model, target, Q_KNOWN, rng=np.random.default_rng(0), starts=3)
    assert not fixed.success and fixed.reason == "in collision"
    free = solve_ik(model, target, Q_KNOWN, free_axis=axis, rng=np.random.default_rng(0),
                    starts=3)
    assert free.success, free.reason
    assert model.config_free(free.q)
    dp, angle = pose_error_about(model.X_WG(free.q), target, axis)
    assert dp < 0.004 and angle < 0.04
    assert pose_error(model.X_WG(free.q), target)[1] > 0.5  # turned away from the box


def test_ik_path_is_continuous(free_model):
    X0 = free_model.X_WG(Q_KNOWN)
    down = [RigidTransform(X0.rotation(), X0.translation() - [0.0, 0.0, 0.01 * i])
            for i in range(8)]
    result = solve_ik_path(free_model, down, Q_KNOWN, rng=np.random.default_rng(0))
    assert result.success and result.q.shape == (8, 7) and result.failed_index is None
    assert np.max(np.abs(np.diff(result.q, axis=0))) < 0.1
    for q, X in zip(result.q, down, strict=True):
        dp, angle = pose_error(free_model.X_WG(q), X)
        assert dp < 0.004 and angle < 0.04
    broken = down[:3] + [RigidTransform([2.0, 0.0, 0.5])] + down[3:]
    result = solve_ik_path(free_model, broken, Q_KNOWN, rng=np.random.default_rng(0))
    assert not result.success and result.q is None and result.failed_index == 3
    assert "beyond reach" in result.reason


# --- RRT-Connect ----------------------------------------------------------------------------

def assert_fine_path(model, path, q_start, q_goal):
    assert path is not None
    np.testing.assert_array_equal(path[0], q_start)
    np.testing.assert_array_equal(path[-1], q_goal)
    assert np.max(np.linalg.norm(np.diff(path, axis=0), axis=1)) <= 0.1 + 1e-12
    assert all(model.within_limits(q) for q in path)
    samples = densify(path, 0.005)
    assert all(model.config_free(q) for q in samples)


def test_rrt_connect_goes_around_a_wall(wall_model):
    model = wall_model
    assert model.config_free(Q_RIGHT) and model.config_free(Q_LEFT)
    assert not model.edge_free(Q_RIGHT, Q_LEFT)
    assert not model.path_free([Q_RIGHT, Q_LEFT])
    path = rrt_connect(model, Q_RIGHT, Q_LEFT, rng=np.random.default_rng(0))
    assert_fine_path(model, path, Q_RIGHT, Q_LEFT)
    assert model.path_free(path, step=0.005)
    again = rrt_connect(model, Q_RIGHT, Q_LEFT, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(path, again)


def test_rrt_connect_takes_the_straight_line_when_free(free_model):
    path = rrt_connect(free_model, Q_RIGHT, Q_READY, rng=np.random.default_rng(0))
    assert_fine_path(free_model, path, Q_RIGHT, Q_READY)
    direction = (Q_READY - Q_RIGHT) / np.linalg.norm(Q_READY - Q_RIGHT)
    offsets = path - Q_RIGHT
    np.testing.assert_allclose(offsets - np.outer(offsets @ direction, direction), 0,
                               atol=1e-12)


def test_rrt_connect_fails_when_the_goal_is_in_collision(parts_dir, free_model):
    block = MeshBody("block", (box_part(parts_dir, "hand_block", [-0.03, -0.03, 0.05],
                                        [0.03, 0.03, 0.12]),), X_WHand(free_model, Q_READY))
    model = build_planning_model(X_WBase=BASE, bodies=[block])
    assert not model.config_free(Q_READY)
    assert rrt_connect(model, Q_LEFT, Q_READY, rng=np.random.default_rng(0)) is None
    assert rrt_connect(model, Q_READY, Q_LEFT, rng=np.random.default_rng(0)) is None


def test_rrt_connect_fails_when_the_goal_is_enclosed(parts_dir, free_model):
    """The hand in a closed box; the wrist comes out through a hole the hand cannot pass."""
    t, h = 0.01, 0.055  # wall thickness, half width of the hole around fr3_link7
    x0, x1, y0, y1, z0, z1 = -0.07, 0.11, -0.125, 0.125, -0.015, 0.24  # inside, hand frame
    walls = {
        "bottom": ([x0 - t, y0 - t, z1], [x1 + t, y1 + t, z1 + t]),
        "back": ([x0 - t, y0 - t, z0 - t], [x0, y1 + t, z1]),
        "front": ([x1, y0 - t, z0 - t], [x1 + t, y1 + t, z1]),
        "right": ([x0, y0 - t, z0 - t], [x1, y0, z1]),
        "left": ([x0, y1, z0 - t], [x1, y1 + t, z1]),
        "top_back": ([x0, y0, z0 - t], [-h, y1, z0]),
        "top_front": ([h, y0, z0 - t], [x1, y1, z0]),
        "top_right": ([-h, y0, z0 - t], [h, -h, z0]),
        "top_left": ([-h, h, z0 - t], [h, y1, z0]),
    }
    parts = tuple(box_part(parts_dir, f"cage_{k}", lo, hi) for k, (lo, hi) in walls.items())
    cage = MeshBody("cage", parts, X_WHand(free_model, Q_READY))
    model = build_planning_model(X_WBase=BASE, bodies=[cage])
    assert model.config_free(Q_READY) and model.config_free(Q_LEFT)
    path = rrt_connect(model, Q_LEFT, Q_READY, rng=np.random.default_rng(0),
                       max_iterations=300)
    assert path is None


def kitchen_gap(model, q) -> float:
    """m between the robot and the environment at q, beyond the model's padding (the
    checker's clearance, without the robot's distances to itself)."""
    clearance = model.checker.CalcRobotClearance(model.full_q(q), 0.5)
    kinds = np.array([int(k) for k in clearance.collision_types()])
    gaps = np.asarray(clearance.distances())[kinds == int(RobotCollisionType.kEnvironmentCollision)]
    return float(gaps.min(initial=0.5))


def test_relaxed_cuts_an_edge_where_it_leaves_the_ball_round_an_end():
    a, b = np.zeros(7), np.r_[1.0, np.zeros(6)]
    pieces = Relaxed((a,), 0.25).pieces(a, b)
    assert [inside for *_, inside in pieces] == [True, False]
    np.testing.assert_allclose(pieces[0][1], [0.25, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(pieces[-1][1], b)
    both = Relaxed((a, b), 0.25).pieces(a, b)
    assert [inside for *_, inside in both] == [True, False, True]
    assert [inside for *_, inside in Relaxed().pieces(a, b)] == [False]
    # an edge that passes by a ball, not from it
    off = Relaxed((np.r_[0.5, 0.1, np.zeros(5)],), 0.2).pieces(a, b)
    assert [inside for *_, inside in off] == [False, True, False]


def test_a_transit_keeps_its_margin_from_the_kitchen(wall_model):
    """Round the wall, the plain path keeps the planner's margin and the transit its own
    (less the 1 mm the distance may dip between the 5 mm samples)."""
    model = wall_model
    plain = rrt_connect(model, Q_RIGHT, Q_LEFT, rng=np.random.default_rng(2))
    path = transit(model, Q_RIGHT, Q_LEFT, np.random.default_rng(2))
    assert_fine_path(model, path, Q_RIGHT, Q_LEFT)
    gaps = [kitchen_gap(model, q) for q in densify(path, 0.005)]
    assert min(gaps) >= PLANNING_MARGIN + TRANSIT_MARGIN - 0.001
    assert min(kitchen_gap(model, q) for q in densify(plain, 0.005)) < TRANSIT_MARGIN


def test_an_end_beside_the_kitchen_is_left_at_the_padding_only_near_it(wall_model):
    """From a start 3 mm beside the wall, within the margin: the path keeps the model's
    padding near it, and the whole margin once `step` (0.1 rad) away from it."""
    model = wall_model
    start = next(q for q in (Q_RIGHT + np.eye(7)[0] * a for a in np.linspace(0, 0.6, 121))
                 if kitchen_gap(model, q) < 0.004)
    assert 0.0 < kitchen_gap(model, start) < 0.004
    path = transit(model, start, Q_LEFT, np.random.default_rng(0))
    assert_fine_path(model, path, start, Q_LEFT)
    samples = densify(path, 0.005)
    far = [q for q in samples if np.linalg.norm(q - start) > 0.1]
    assert min(kitchen_gap(model, q) for q in samples) > -0.001
    assert min(kitchen_gap(model, q) for q in far) >= PLANNING_MARGIN + TRANSIT_MARGIN - 0.001


def test_a_transit_falls_back_to_the_planners_margin(wall_model, monkeypatch):
    """When no path keeps the transit's margin in its iterations (none here: it has none),
    the path keeps the planner's."""
    import dishwash.manipulation.path_planner as path_planner

    monkeypatch.setattr(path_planner, "TRANSIT_ITERATIONS", 0)
    path = transit(wall_model, Q_RIGHT, Q_LEFT, np.random.default_rng(2))
    assert_fine_path(wall_model, path, Q_RIGHT, Q_LEFT)
    assert min(kitchen_gap(wall_model, q) for q in densify(path, 0.005)) < TRANSIT_MARGIN


def test_shortcut_straightens_a_detour(free_model):
    detour = np.array([Q_RIGHT, Q_RIGHT + [0, 0.3, 0, 0, 0, 0, 0],
                       Q_READY + [0, 0.3, 0, 0, 0, 0, 0], Q_READY])
    short = shortcut(free_model, densify(detour, 0.1), np.random.default_rng(0),
                     iterations=200)
    np.testing.assert_array_equal(short[0], Q_RIGHT)
    np.testing.assert_array_equal(short[-1], Q_READY)

    def length(p):
        return np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))

    assert length(short) < 0.8 * length(detour)
    assert free_model.path_free(short, step=0.005)

"""Alternative object trajectories: the demonstration first, and every proposal keeps the
demonstration's contacts (a dish that stood on the counter or in the rack still stands
there on its base, a dish under the stream keeps its middle in the water) and its timing;
a symmetric dish is offered a full turn of grips on the same trajectory."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from dishwash.manipulation.messages import PlanRequest
from dishwash.manipulation.proposals import (
    DROP_FAR,
    DROP_NEAR,
    DROPS,
    FREE_WEIGHT,
    OVER,
    SCALES,
    TILTS,
    TURN_STEPS,
    KeyPose,
    PoseProposer,
    Proposal,
    _near_stream,
    freed,
    keeps_contacts,
    propose,
)

CENTRE_O = np.array([0.0, 0.0, 0.03])  # the bowl's middle, above its base (propose's default)
STREAM_XY = np.array([0.52, 0.04])
STREAM_RADIUS = 0.015
ENV, WATER = ("environment",), ("water",)


def in_stream(p_W) -> bool:
    """The water: a vertical column 1.5 cm in radius round STREAM_XY, from the outlet down
    to the sink's bottom (0.67 m in the lab)."""
    p = np.asarray(p_W, float).ravel()
    return bool(np.linalg.norm(p[:2] - STREAM_XY) < STREAM_RADIUS and 0.67 < p[2] < 1.25)


def _with_centre_at(rpy, c_W, centre_O=CENTRE_O) -> RigidTransform:
    """The pose with orientation `rpy` whose point centre_O is at c_W."""
    R = RotationMatrix(RollPitchYaw(*rpy))
    return RigidTransform(R, np.asarray(c_W, float) - R.multiply(centre_O))


def _trajectory(centre_O=CENTRE_O) -> list[KeyPose]:
    """A washed bowl: on the counter, up, under the stream (tilted), up, in the rack."""
    return [
        KeyPose(0.0, RigidTransform(RotationMatrix.MakeZRotation(0.3), [0.30, -0.25, 0.90]), ENV),
        KeyPose(1.5, RigidTransform(RollPitchYaw(0.1, 0.0, 0.3), [0.40, -0.10, 1.05])),
        KeyPose(3.0, _with_centre_at((0.4, 0.0, 0.3), [*STREAM_XY + 0.004, 1.0], centre_O),
                WATER),
        KeyPose(4.0, _with_centre_at((0.9, 0.2, 0.3), [*STREAM_XY - 0.003, 1.02], centre_O),
                WATER),
        KeyPose(5.5, RigidTransform(RollPitchYaw(-0.2, 0.1, 1.0), [0.65, 0.25, 1.10])),
        KeyPose(7.0, RigidTransform(RotationMatrix.MakeZRotation(1.2), [0.70, 0.35, 0.95]), ENV),
    ]


@pytest.fixture(scope="module")
def demo():
    return _trajectory()


@pytest.fixture(scope="module", params=[("z", True), ("z", False), ("none", True),
                                        ("none", False)], ids=lambda p: f"{p[0]}-tilt{p[1]}")
def proposals(request, demo):
    """Those that keep the demonstration's way (all but the last, `freed`, tested alone)."""
    symmetry, tilt = request.param
    return symmetry, tilt, [p for p in propose(demo, symmetry, centre_O=CENTRE_O,
                                               stream_xy=tuple(STREAM_XY), tilt=tilt)
                            if not p.free]


def test_the_demonstration_touches_what_it_says(demo):
    for k in demo:
        assert in_stream(k.X_WO.multiply(CENTRE_O)) == ("water" in k.touching)


def test_first_proposal_is_the_demonstration(demo, proposals):
    _, _, out = proposals
    first = out[0]
    assert first.turn == 0.0 and tuple(first.tilt) == (0.0, 0.0)
    assert first.change == 0.0
    assert len(first.poses) == len(demo)
    for k, p in zip(demo, first.poses, strict=True):
        assert (p.time, p.touching) == (k.time, k.touching)
        np.testing.assert_allclose(p.X_WO.GetAsMatrix4(), k.X_WO.GetAsMatrix4(), atol=1e-12)


def test_proposals_are_in_order_of_change(proposals):
    """In order of change; in the water, those that keep the stream where it fell on the
    dish (the grips round the rim, the drops, less of the turn in the air) before those
    that move it (the tilts), each in order of change."""
    _, tilt, out = proposals
    moves = [p.moves_stream for p in out]
    assert moves == sorted(moves) and any(moves) == tilt
    for group in (False, True):
        changes = [p.change for p in out if p.moves_stream == group]
        assert changes == sorted(changes)
    if tilt:
        keeps = [p for p in out if not p.moves_stream]
        assert {p.drop for p in keeps} == {0.0, *DROPS}
        assert {p.scale for p in keeps} == {1.0, *SCALES}
        assert all(not any(p.tilt) for p in keeps)
        assert all(any(p.tilt) and p.scale == 1.0 and not p.drop
                   for p in out if p.moves_stream)


def test_out_of_the_water_proposals_are_in_order_of_change(demo):
    """A trajectory that never meets the water: tilts and smaller turns in order of change,
    the least first (a 10 degree tilt before three quarters of the turn)."""
    dry = [KeyPose(k.time, k.X_WO, () if "water" in k.touching else k.touching) for k in demo]
    out = propose(dry, "none", centre_O=CENTRE_O, stream_xy=tuple(STREAM_XY))
    assert not any(p.moves_stream for p in out) and not any(p.drop for p in out)
    changes = [p.change for p in out]
    assert changes == sorted(changes) and any(out[1].tilt) and out[-1].scale == min(SCALES)


def _same_poses(a, b, atol=1e-12):
    assert len(a) == len(b)
    for k, q in zip(a, b, strict=True):
        assert (q.time, q.touching) == (k.time, k.touching)
        np.testing.assert_allclose(q.X_WO.GetAsMatrix4(), k.X_WO.GetAsMatrix4(), atol=atol)


def test_full_turn_of_grips_about_the_symmetry_axis(proposals):
    """A bowl turned about its axis looks the same: the trajectory stays, the grip turns."""
    symmetry, _, out = proposals
    by_tilt = {}
    for p in out:
        by_tilt.setdefault((*np.round(p.tilt, 9), p.scale, p.drop), []).append(p)
    for same_tilt in by_tilt.values():
        turns = sorted(round(np.degrees(p.turn)) % 360 for p in same_tilt)
        assert turns == (list(range(0, 360, 360 // TURN_STEPS)) if symmetry == "z" else [0])
        for p in same_tilt:
            _same_poses(same_tilt[0].poses, p.poses)
            np.testing.assert_allclose(
                p.grip().rotation().matrix(), RotationMatrix.MakeZRotation(p.turn).matrix())
            np.testing.assert_allclose(p.grip().translation(), np.zeros(3))
    assert TURN_STEPS == 12


def test_tilts_only_when_allowed(demo, proposals):
    symmetry, tilt, out = proposals
    tilts = {tuple(np.round(np.degrees(p.tilt), 6)) for p in out}
    if tilt:  # about a point in the stream, 10 degrees keep the dish in it
        assert tilts == {(0.0, 0.0), (-10.0, 0.0), (10.0, 0.0), (0.0, -10.0), (0.0, 10.0)}
        assert len(out) == (TURN_STEPS if symmetry == "z" else 1) * (
            1 + 2 * len(TILTS) + len(SCALES) + len(DROPS))
        assert {p.drop for p in out} == {0.0, *DROPS}
        assert {p.scale for p in out} == {1.0, *SCALES}
        return
    assert tilts == {(0.0, 0.0)} and {p.scale for p in out} == {1.0}
    assert {p.drop for p in out} == {0.0}
    assert len(out) == (TURN_STEPS if symmetry == "z" else 1)
    for p in out:
        _same_poses(demo, p.poses)


def test_every_proposal_keeps_the_contacts_and_timing(demo, proposals):
    _, _, out = proposals
    for p in out:
        assert isinstance(p, Proposal)
        assert [(q.time, q.touching) for q in p.poses] == [(k.time, k.touching) for k in demo]
        for k, q in zip(demo, p.poses, strict=True):
            if "environment" in k.touching:  # still standing on its base, where it stood
                np.testing.assert_allclose(q.X_WO.rotation().col(2), [0, 0, 1], atol=1e-9)
                np.testing.assert_allclose(q.X_WO.GetAsMatrix4(), k.X_WO.GetAsMatrix4(),
                                           atol=1e-12)
            if "water" in k.touching:
                assert in_stream(q.X_WO.multiply(CENTRE_O)), (p.turn, p.tilt, q.time)


def test_tilts_turn_the_dish_about_its_middle(demo, proposals):
    _, _, out = proposals
    for p in out:
        if p.drop:
            continue
        for k, q in zip(demo, p.poses, strict=True):
            np.testing.assert_allclose(q.X_WO.multiply(CENTRE_O), k.X_WO.multiply(CENTRE_O),
                                       atol=1e-9)
            R = k.X_WO.rotation().inverse().multiply(q.X_WO.rotation())
            angle = np.arccos(np.clip((np.trace(R.matrix()) - 1) / 2, -1, 1))
            if "environment" in k.touching:
                assert angle < 1e-9
            elif p.scale == 1.0:
                assert angle == pytest.approx(np.hypot(*p.tilt), abs=1e-6)


def test_scaled_proposals_turn_less_in_the_air_from_where_a_contact_left_the_dish(
        demo, proposals):
    """A scaled proposal keeps `scale` of the turn of each pose that touches nothing, away
    from the orientation of the last pose that touched something (the counter at the
    start, the water after the rinse); the poses in the water and on a support are the
    demonstration's, so the stream falls where it fell."""
    _, tilt, out = proposals
    scaled = [p for p in out if p.scale != 1.0 and not any(p.tilt)]
    assert {p.scale for p in scaled} == (set(SCALES) if tilt else set())
    for p in scaled:
        assert not p.moves_stream
        R_left = demo[0].X_WO.rotation()
        for k, q in zip(demo, p.poses, strict=True):
            if k.touching:
                R_left = k.X_WO.rotation()
                np.testing.assert_allclose(q.X_WO.GetAsMatrix4(), k.X_WO.GetAsMatrix4(),
                                           atol=1e-12)
                continue

            def away(X, R=R_left):
                return X.rotation().multiply(R.inverse()).ToAngleAxis().angle()

            assert away(k.X_WO) > 0.05  # the demonstration turns there
            assert away(q.X_WO) == pytest.approx(p.scale * away(k.X_WO), abs=1e-6)
            # about the dish's middle: the middle stays where it was
            np.testing.assert_allclose(q.X_WO.multiply(CENTRE_O), k.X_WO.multiply(CENTRE_O),
                                       atol=1e-12)


def test_keeps_contacts_keeps_the_stream_on_the_same_spot():
    """The stream's axis crossed the dish at one spot (at the dish's height): a proposal
    keeps the water when that spot stays within 2 cm of the axis."""
    water = _trajectory()[2]
    X = water.X_WO

    def moved(dx):
        return RigidTransform(X.rotation(), X.translation() + [dx, 0.0, 0.0])

    assert keeps_contacts(water, X, tuple(STREAM_XY))
    assert keeps_contacts(water, moved(0.015), tuple(STREAM_XY))
    assert not keeps_contacts(water, moved(0.03), tuple(STREAM_XY))
    assert keeps_contacts(water, moved(0.03), None)  # no stream known: nothing to keep
    air = KeyPose(1.0, X)
    assert keeps_contacts(air, moved(0.3), tuple(STREAM_XY))


def test_tilts_that_move_the_stream_off_the_spot_are_dropped(demo):
    """Tilted about a point high above the base, the dish swings the spot under the stream
    more than 2 cm away: those tilts are not proposed; the demonstration and its turns are."""
    high = np.array([0.0, 0.0, 0.25])
    out = propose(demo, "z", centre_O=high, stream_xy=tuple(STREAM_XY))
    every = propose(demo, "z", centre_O=high, stream_xy=None)
    assert len(every) == TURN_STEPS * (1 + 2 * len(TILTS) + len(SCALES) + len(DROPS))
    assert TURN_STEPS <= len(out) < len(every)
    _same_poses(demo, out[0].poses)
    assert out[0].turn == 0.0 and not any(out[0].tilt)
    assert sum(not any(p.tilt) and p.scale == 1.0 and not p.drop and not p.free
               for p in out) == TURN_STEPS


def _request(poses, symmetry="z", tilt=True, step=4, kind="reach") -> PlanRequest:
    return PlanRequest(step=step, kind=kind, poses=tuple(poses), symmetry=symmetry,
                       tilt=tilt, stream_xy=tuple(STREAM_XY))


@pytest.mark.parametrize("symmetry, tilt", [("z", True), ("none", False)])
def test_pose_proposer_system(demo, symmetry, tilt):
    proposer = PoseProposer()
    assert proposer.num_input_ports() == 1 and proposer.num_output_ports() == 1
    context = proposer.CreateDefaultContext()
    proposer.GetInputPort("request").FixValue(context, _request(demo, symmetry, tilt))
    step, out = proposer.GetOutputPort("proposals").Eval(context)
    assert step == 4
    expected = propose(demo, symmetry, stream_xy=tuple(STREAM_XY), tilt=tilt)
    assert len(out) == len(expected) == (
        12 * (5 + len(SCALES) + len(DROPS)) if symmetry == "z" else 1)
    for a, b in zip(out, expected, strict=True):
        assert a.variant == b.variant and a.turn == b.turn
        _same_poses(b.poses, a.poses)
    _same_poses(demo, out[0].poses)


def test_a_follow_is_offered_no_turns(demo):
    """The reach chose where the hand holds a symmetric dish: the follow keeps that grip."""
    proposer = PoseProposer()
    context = proposer.CreateDefaultContext()
    proposer.GetInputPort("request").FixValue(context, _request(demo, "z", kind="follow"))
    _, out = proposer.GetOutputPort("proposals").Eval(context)
    assert len(out) == 5 + len(SCALES) + len(DROPS) and all(p.turn == 0.0 for p in out)


def test_pose_proposer_without_poses():
    proposer = PoseProposer()
    context = proposer.CreateDefaultContext()
    proposer.GetInputPort("request").FixValue(context, _request((), step=2))
    assert proposer.GetOutputPort("proposals").Eval(context) == (2, [])


def test_dropped_proposals_lower_the_dish_in_the_stream_and_on_the_way_in_and_out(demo,
                                                                                  proposals):
    """All of the drop under the stream; on the way from the support to the stream and
    back, a part of it growing with time; nothing where the dish stands."""
    _, _, out = proposals
    wet = [k.time for k in demo if "water" in k.touching]
    for p in out:
        if not p.drop or any(p.tilt) or p.scale != 1.0:
            continue
        for k, q in zip(demo, p.poses, strict=True):
            dz = k.X_WO.translation()[2] - q.X_WO.translation()[2]
            if "environment" in k.touching:
                assert dz == pytest.approx(0.0, abs=1e-12)
            elif wet[0] <= k.time <= wet[-1]:
                assert dz == pytest.approx(p.drop, abs=1e-12)
            else:
                assert -1e-12 <= dz <= p.drop + 1e-12


def test_a_drop_lowers_the_dish_near_the_stream_only(demo, proposals):
    """On the way in and out the dish goes lower only near the stream's axis: where it
    still crosses the counter (beyond DROP_FAR) it keeps the demonstrated height."""
    _, _, out = proposals
    far = [i for i, k in enumerate(demo) if "environment" not in k.touching
           and np.hypot(*(k.X_WO.translation()[:2] - STREAM_XY)) > DROP_FAR]
    assert far, "the test trajectory should cross the counter away from the stream"
    dropped = [p for p in out if p.drop and not any(p.tilt) and p.scale == 1.0]
    assert dropped or not proposals[1]
    for p in dropped:
        for i in far:
            assert p.poses[i].X_WO.translation()[2] == pytest.approx(
                demo[i].X_WO.translation()[2], abs=1e-12)
    assert _near_stream(np.array([*STREAM_XY + [DROP_NEAR, 0.0], 1.0]), STREAM_XY, False) == 1.0
    assert _near_stream(np.array([*STREAM_XY + [0.0, 0.17], 1.0]), STREAM_XY, False) == \
        pytest.approx((DROP_FAR - 0.17) / (DROP_FAR - DROP_NEAR))
    assert _near_stream(np.array([*STREAM_XY + [0.0, 0.3], 1.0]), STREAM_XY, True) == 1.0
    assert _near_stream(np.array([9.0, 9.0, 1.0]), None, False) == 1.0


def test_every_grip_round_the_rim_comes_before_a_tilt(proposals):
    """Turning a symmetric bowl about its axis only moves the hand on the rim: the
    demonstration's turns are all tried before any other change."""
    symmetry, tilt, out = proposals
    plain = [not any(p.tilt) and p.scale == 1.0 and not p.drop for p in out]
    n = TURN_STEPS if symmetry == "z" else 1
    assert all(plain[:n]) and (not tilt or not plain[n])


def _long_way(demo) -> list[KeyPose]:
    """The washed bowl with a longer way from the water to the rack: out of the stream, up
    and across, then above the rack and down into it."""
    R = demo[-1].X_WO.rotation()
    rack = demo[-1].X_WO.translation()
    return [*demo[:4],
            KeyPose(4.5, RigidTransform(RollPitchYaw(0.6, 0.1, 0.3), [*STREAM_XY + [0.06, 0.0],
                                                                      1.05])),
            demo[4],
            KeyPose(6.5, RigidTransform(R, rack + [0.0, 0.0, 0.1])),
            demo[5]]


@pytest.mark.parametrize("symmetry, tilt", [("z", True), ("none", True), ("none", False)])
def test_last_another_way_from_the_water_to_the_support(demo, symmetry, tilt):
    """After every other proposal (each once per grip round the rim), the demonstration with
    the poses after the rinse that touch nothing dropped, but for the first (the way out of
    the stream), up to the descent onto the support (within DESCENT_RADIUS of where the dish
    is set down); between the two, lifted OVER above the higher of them and carried across
    as it was held there; last, the motion planner's way (the descent's first pose
    `joined`). The contacts are the demonstration's. Without water, or with nothing between
    the way out of the water and the descent, there is none."""
    way = _long_way(demo)
    out = propose(way, symmetry, centre_O=CENTRE_O, stream_xy=tuple(STREAM_XY), tilt=tilt)
    free = [p for p in out if p.free]
    turns = TURN_STEPS if symmetry == "z" else 1
    assert len(free) == turns * (len(OVER) + 1) and out[-len(free):] == free
    assert all(p.change >= FREE_WEIGHT for p in free)
    assert sorted(p.over for p in free) == sorted([*OVER, 0.0] * turns)
    assert all(not p.over for p in free[-turns:])  # the planner's way last
    assert [p.change for p in free] == sorted(p.change for p in free)
    top = max(way[4].X_WO.translation()[2], way[6].X_WO.translation()[2])
    for p in free:
        # up to the way out of the water as shown; the pose at 5.5 s (11 cm from the rack)
        # dropped; from above the rack, as shown
        _same_poses(way[:5], p.poses[:5])
        if p.over:
            assert [k.time for k in p.poses] == pytest.approx([0.0, 1.5, 3.0, 4.0, 4.5, 5.1667,
                                                               5.8333, 6.5, 7.0], abs=1e-3)
            _same_poses(way[6:], p.poses[7:])
            for k, under in zip(p.poses[5:7], (way[4], way[6]), strict=True):
                assert not k.touching and not k.joined
                np.testing.assert_allclose(k.X_WO.translation(), [
                    *under.X_WO.translation()[:2], top + p.over], atol=1e-12)
                np.testing.assert_allclose(k.X_WO.rotation().matrix(),
                                           under.X_WO.rotation().matrix(), atol=1e-12)
        else:
            assert [k.time for k in p.poses] == [0.0, 1.5, 3.0, 4.0, 4.5, 6.5, 7.0]
            _same_poses(way[6:], [KeyPose(k.time, k.X_WO, k.touching) for k in p.poses[5:]])
            assert [k.joined for k in p.poses] == [False] * 5 + [True, False]
    assert not any(k.joined for p in out if p.over or not p.free for k in p.poses)
    assert freed(demo) is None and freed(demo, OVER[0]) is None  # its one pose after the
    # water is the way out
    assert freed([KeyPose(k.time, k.X_WO, () if "water" in k.touching else k.touching)
                  for k in way]) is None

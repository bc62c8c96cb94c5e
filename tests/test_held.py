"""A held object tracked with the hand (learning.held)."""

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from dishwash.learning.held import track_held, with_hand
from dishwash.vision.fusion import Cloud


def _box(rng, size, centre, n):
    """n points on the surface of a box: each on one of its faces, by area."""
    size = np.asarray(size, float)
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    axis = rng.choice(3, n, p=areas / areas.sum())
    p = rng.uniform(-0.5, 0.5, (n, 3))
    p[np.arange(n), axis] = rng.choice([-0.5, 0.5], n)
    return p * size + centre


def _angle(a: RigidTransform, b: RigidTransform) -> float:
    return float(np.degrees(a.rotation().InvertAndCompose(b.rotation()).ToAngleAxis().angle()))


def _scene(rng):
    """A fork-like plate 18 x 2 x 0.4 cm (in O, long along x) pinched at one end by a
    hand-sized block above it, lifted, then turned 150 degrees about the plate's long axis
    and back (a fork shaken dry). Returns (model, true poses, object clouds, hand clouds)."""
    plate = _box(rng, [0.18, 0.02, 0.004], [0, 0, 0], 1500)
    hand_O = _box(rng, [0.06, 0.05, 0.08], [0.08, 0.0, 0.05], 1500)
    X_rest = RigidTransform(RotationMatrix.MakeZRotation(0.3), [0.2, -0.4, 0.9])
    poses = [X_rest] * 4
    for k in range(1, 9):  # lifted
        poses.append(RigidTransform(X_rest.rotation(), X_rest.translation() + [0, 0, 0.015 * k]))
    up = poses[-1]
    roll = list(np.radians(np.linspace(5, 150, 30))) + list(np.radians(np.linspace(145, 0, 30)))
    for a in roll:
        poses.append(up.multiply(RigidTransform(RotationMatrix.MakeXRotation(a))))
    objects, hands = [], []
    for k, X in enumerate(poses):
        seen_p = plate[rng.random(len(plate)) < 0.5]
        seen_h = hand_O[rng.random(len(hand_O)) < 0.5]
        noise = 0.003
        objects.append(Cloud(X.multiply(seen_p.T).T + rng.normal(0, noise, (len(seen_p), 3))))
        # the hand arrives at the fourth frame
        hands.append(Cloud(X.multiply(seen_h.T).T + rng.normal(0, noise, (len(seen_h), 3)))
                     if k >= 3 else Cloud())
    return Cloud(plate), poses, objects, hands


def test_a_held_plate_is_followed_through_a_turn_about_its_long_axis():
    rng = np.random.default_rng(0)
    model, truth, objects, hands = _scene(rng)
    # frame by frame alone the plate fit upside down from the lift on: the stand-in keeps
    # the positions and turns every orientation over
    flipped = [X if k < 4 else RigidTransform(
        X.rotation().multiply(RotationMatrix.MakeXRotation(np.pi)), X.translation())
        for k, X in enumerate(truth)]
    poses = track_held(model, list(np.arange(len(truth)) / 15), objects, hands, truth[0], flipped)
    assert poses[:4] == flipped[:4]  # at rest, before the hand has closed: as tracked
    rot = [_angle(p, t) for p, t in zip(poses, truth, strict=True)]
    pos = [np.linalg.norm(p.translation() - t.translation()) for p, t in zip(poses, truth,
                                                                             strict=True)]
    assert max(rot) < 5.0 and max(pos) < 0.008, (max(rot), max(pos))
    # the stand-in is 180 degrees off from the lift on: what is followed is the hand's turn
    assert min(_angle(f, t) for f, t in zip(flipped[4:], truth[4:], strict=True)) > 170


def test_an_object_that_never_moves_keeps_its_tracked_poses():
    rng = np.random.default_rng(1)
    model, truth, objects, hands = _scene(rng)
    still = [truth[0]] * len(truth)
    times = list(np.arange(len(truth)) / 15)
    assert track_held(model, times, objects, hands, truth[0], still) == still


def test_the_body_is_the_model_and_the_hand_near_it_in_the_object_frame():
    model = np.array([[0.0, 0, 0], [0.1, 0, 0]])
    X_WO = RigidTransform(RotationMatrix.MakeZRotation(np.pi / 2), [1.0, 2.0, 3.0])
    near_O, far_O = np.array([0.05, 0.0, 0.06]), np.array([0.05, 0.0, 0.5])
    hand_W = X_WO.multiply(np.array([near_O, far_O]).T).T
    body = with_hand(model, hand_W, X_WO)
    assert len(body) == 3
    assert np.allclose(body[2], near_O)
    assert np.array_equal(with_hand(model, np.zeros((0, 3)), X_WO), model)


def test_set_down_the_object_rests_while_the_fingers_open():
    """Lifted 6 cm, set down 4 cm away, then the hand opens and rises: the fingers no
    longer carry the object, which stays where it landed."""
    rng = np.random.default_rng(2)
    plate = _box(rng, [0.18, 0.02, 0.004], [0, 0, 0], 1500)
    hand_O = _box(rng, [0.06, 0.05, 0.08], [0.08, 0.0, 0.05], 1500)
    X_rest = RigidTransform([0.2, -0.4, 0.9])
    lift = [X_rest.translation() + [0.0, 0.0, 0.015 * k] for k in range(5)]
    down = [lift[-1] + [0.01 * k, 0.0, -0.015 * k] for k in range(1, 5)]
    where = [X_rest.translation()] * 3 + lift[1:] + down + [down[-1]] * 8
    truth = [RigidTransform(p) for p in where]
    # the hand rises 3 mm a frame once the object has landed (the fingers open)
    hand_at = [X if k < len(truth) - 6 else RigidTransform(
        X.translation() + [0, 0, 0.003 * (k - len(truth) + 7)]) for k, X in enumerate(truth)]
    noise = 0.003
    objects = [Cloud(X.multiply(plate.T).T + rng.normal(0, noise, plate.shape)) for X in truth]
    hands = [Cloud(X.multiply(hand_O.T).T + rng.normal(0, noise, hand_O.shape))
             for X in hand_at]
    times = list(np.arange(len(truth)) / 15)
    set_down = len(lift) + 1  # the contact is seen before the object lands
    poses = track_held(Cloud(plate), times, objects, hands, X_rest, truth, set_down)
    last = np.linalg.norm(poses[-1].translation() - truth[-1].translation())
    assert last < 0.003, last
    dragged = track_held(Cloud(plate), times, objects, hands, X_rest, truth, None)
    assert np.linalg.norm(dragged[-1].translation() - truth[-1].translation()) > 0.004

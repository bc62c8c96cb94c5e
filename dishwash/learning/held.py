"""A held object moves with the hand: its poses over each maintained hand contact tracked
again, once the contact timeline is known, with the hand as part of the object.

Seen alone, a held object is half hidden by the fingers, and a thin one fits turned about
its long axis almost as well as the right way up (a fork is 4 mm thick under depth noise of
about 1.4 cm): tracked frame by frame (`vision.pose.estimate_pose`), the fork's estimate
drifted 10-37 degrees while it was held and turned upside down when the hand shook it dry,
and the learned rack pose was built on that. Held, the object and the hand move as one
rigid body, and the hand is large and not symmetric. So over each maintained contact the
model is the object's model together with the hand's points at the moment the object starts
to move (put in the object's frame through the pose it rested in), and each frame's object
and hand points are registered onto it by ICP (Open3D, point to plane, from the last frame's
pose). From where the hand lets go until it takes the object again, the object touches only
its support and stays where it was left: tracked alone there, the fork in the rack turned
100-180 degrees from frame to frame, its few points between the rack's wires.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform

from dishwash.vision.fusion import Cloud
from dishwash.vision.pose import MIN_POINTS, refine

MOVED = 0.005  # m: the object has left where it rested (the hand has closed on it)
HAND_REACH = 0.04  # m: hand points this far beyond the object's extent belong to the body
STILL = 0.03  # m/s: set down, the object is still
VOXEL = 0.005  # m


def with_hand(model: np.ndarray, hand_W: np.ndarray, X_WO: RigidTransform) -> np.ndarray:
    """The points (object frame) of the rigid body of the object and the hand holding it:
    the model's, and the hand's points near the object put in its frame at pose X_WO."""
    if len(hand_W) == 0:
        return np.asarray(model)
    hand_O = X_WO.inverse().multiply(np.asarray(hand_W).T).T
    centre = model.mean(axis=0)
    extent = np.linalg.norm(model - centre, axis=1).max()
    near = np.linalg.norm(hand_O - centre, axis=1) < extent + HAND_REACH
    return np.vstack([model, hand_O[near]])


def track_held(model: Cloud, times: list[float], objects: list[Cloud], hands: list[Cloud],
               X_rest: RigidTransform, tracked: list[RigidTransform],
               set_down: int | None = None) -> list[RigidTransform]:
    """The object's poses over the frames of one held contact, from its start to its end,
    given each frame's object and hand clouds (world), the pose the object rested in when
    the hand touched it, and the poses tracked frame by frame (`tracked`, kept until the
    object moves `MOVED` from where it rested, when the hand has closed on it). After frame
    `set_down`, where the object is set down on a support again (the contact is seen a few
    centimetres above it), it is followed until it is still (slower than `STILL`), and then
    rests there while the hand lets go: the opening fingers no longer move with it."""
    out = list(tracked)
    start = next((k for k, X in enumerate(tracked)
                  if np.linalg.norm(X.translation() - X_rest.translation()) > MOVED), None)
    if start is None or start == 0:
        return out  # never moved (or already moving at the touch): nothing to follow
    k_ref = start - 1
    X = RigidTransform(X_rest.rotation(), tracked[k_ref].translation())
    body = Cloud(with_hand(model.points, hands[k_ref].points, X))
    landed = None
    for k in range(start, len(tracked)):
        if landed is not None:
            out[k] = out[landed]
            continue
        observed = Cloud.concatenate([objects[k], hands[k]])
        if len(objects[k]) + len(hands[k]) >= MIN_POINTS:  # else the last pose kept
            # from the last pose; and, as the object may move far between frames (a carry
            # at 5 fps), at the position tracked alone (good to a centimetre while held),
            # turned as last, or as tracked alone: the best fit of the body
            starts = (X, RigidTransform(X.rotation(), tracked[k].translation()), tracked[k])
            best = None
            for X0 in starts:
                M, _, _ = refine(body, observed, X0.GetAsMatrix4(), 0.02, VOXEL)
                M, fitness, _ = refine(body, observed, M, 0.01, VOXEL)
                if best is None or fitness > best[0]:
                    best = (fitness, M)
            X = RigidTransform(best[1])
        out[k] = X
        if set_down is not None and k > max(set_down, start) and np.linalg.norm(
                X.translation() - out[k - 1].translation()) < STILL * (times[k] - times[k - 1]):
            landed = k
    return out

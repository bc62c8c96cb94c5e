"""Contact detection (paper step f): hand-object and object-object contact from the distance
between their clouds (KD-tree), with two thresholds so that flicker near one threshold
does not count as contact changes: contact is made below `make` and broken above `brk`
(brk > make). The classifier runs forward and in reverse over the whole timeline and keeps
whichever has fewer changes. Contact locations are the centres of clusters of object points
near the hand, in the object's frame. The water is a cylinder deduced at the outlet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial import cKDTree

from dishwash.vision.fusion import Cloud

MAKE = 0.008  # m: closer than this makes contact
BREAK = 0.015  # m: farther than this breaks it
FAR = 0.10  # m: distances beyond this are all just "apart" (inf)


def cloud_distance(a: np.ndarray, b: np.ndarray) -> float:
    """The smallest distance between two point sets (inf if either is empty)."""
    if len(a) == 0 or len(b) == 0:
        return float("inf")
    small, large = (a, b) if len(a) < len(b) else (b, a)
    d, _ = cKDTree(large).query(small, k=1)
    return float(d.min())


def hysteresis(distances: np.ndarray, make: float = MAKE, brk: float = BREAK) -> np.ndarray:
    """Contact state per sample: on below `make`, off above `brk`, else as before."""
    if brk < make:
        raise ValueError(f"the break threshold ({brk}) must exceed the make threshold ({make})")
    state, out = False, np.zeros(len(distances), bool)
    for i, d in enumerate(distances):
        if d < make:
            state = True
        elif d > brk:
            state = False
        out[i] = state
    return out


def changes(states: np.ndarray) -> int:
    return int(np.count_nonzero(np.diff(states.astype(np.int8))))


def drop_short_runs(states: np.ndarray, min_run: int) -> np.ndarray:
    """Runs (of contact, then of no contact) shorter than `min_run` samples flipped: a
    contact seen in one frame only is a segmentation glitch, not a touch. Runs cut off by
    the start or the end are kept."""
    out = np.asarray(states, bool).copy()
    for value in (True, False):
        i = 0
        while i < len(out):
            j = i
            while j < len(out) and out[j] == out[i]:
                j += 1
            if out[i] == value and j - i < min_run and i > 0 and j < len(out):
                out[i:j] = not value
            i = j
    return out


def classify(distances: np.ndarray, make: float = MAKE, brk: float = BREAK,
             max_gap: int = 15, min_run: int = 2) -> np.ndarray:
    """Hysteresis forward and in reverse; the one with fewer contact changes (forward on a
    tie); runs shorter than `min_run` samples dropped. Unknown distances (NaN: not seen)
    hold the previous state for up to `max_gap` samples (a short occlusion); longer gaps
    count as apart."""
    d = np.asarray(distances, float).copy()
    unknown = np.isnan(d)
    run = 0
    for i in range(len(d)):
        run = run + 1 if unknown[i] else 0
        d[i] = ((make + brk) / 2 if run <= max_gap else np.inf) if unknown[i] else d[i]
    if max_gap < len(d):  # a long gap at the start is apart too (seen from the reverse)
        lead = int(np.argmax(~unknown)) if (~unknown).any() else len(d)
        if lead > max_gap:
            d[:lead] = np.inf
    forward = drop_short_runs(hysteresis(d, make, brk), min_run)
    reverse = drop_short_runs(hysteresis(d[::-1], make, brk)[::-1], min_run)
    return reverse if changes(reverse) < changes(forward) else forward


def fill_held(hand: np.ndarray, support: np.ndarray) -> np.ndarray:
    """Hand contact kept through gaps during which the object touches no support: an object
    in the air is held (a thin fork in the fist, or a cup turned to pour, can be hidden from
    every camera for a moment, and its distance to the hand jumps)."""
    out = np.asarray(hand, bool).copy()
    support = np.asarray(support, bool)
    on = np.flatnonzero(out)
    if len(on) == 0:
        return out
    i = on[0]
    while i < on[-1]:
        if out[i]:
            i += 1
            continue
        j = i
        while not out[j]:
            j += 1
        if not support[i:j].any():
            out[i:j] = True
        i = j
    return out


def intervals(states: np.ndarray, times: np.ndarray) -> list[tuple[float, float]]:
    """(start, end) times of each run of True."""
    out, start = [], None
    for i, s in enumerate(states):
        if s and start is None:
            start = times[i]
        if not s and start is not None:
            out.append((start, times[i]))
            start = None
    if start is not None:
        out.append((start, times[-1]))
    return out


def single_linkage(points: np.ndarray, gap: float) -> np.ndarray:
    """Cluster labels of points (N x 3, N >= 1): single linkage cut at `gap` metres."""
    if len(points) == 1:
        return np.ones(1, int)
    return fcluster(linkage(points, "single"), gap, "distance")


def contact_locations(object_points_W: np.ndarray, hand_points_W: np.ndarray,
                      X_WO: RigidTransform, radius: float = 0.015,
                      cluster_distance: float = 0.02) -> np.ndarray:
    """Centres (in the object frame O) of the clusters of object points within `radius` of
    the hand."""
    if len(object_points_W) == 0 or len(hand_points_W) == 0:
        return np.zeros((0, 3))
    d, _ = cKDTree(hand_points_W).query(object_points_W, k=1)
    near = object_points_W[d < radius]
    if len(near) == 0:
        return np.zeros((0, 3))
    labels = single_linkage(near, cluster_distance)
    centres = np.array([near[labels == k].mean(axis=0) for k in np.unique(labels)])
    return X_WO.inverse().multiply(centres.T).T


@dataclass(frozen=True)
class WaterCylinder:
    """The stream deduced at the outlet: a vertical cylinder below the outlet's centroid."""

    top: np.ndarray  # outlet centre (W)
    radius: float = 0.012
    length: float = 0.40

    @staticmethod
    def from_outlet(outlet_points_W: np.ndarray, radius: float = 0.012) -> WaterCylinder:
        if len(outlet_points_W) == 0:
            raise ValueError("no outlet points: the water cannot be deduced")
        top = np.median(outlet_points_W, axis=0)
        top[2] = np.percentile(outlet_points_W[:, 2], 5)  # the outlet's bottom
        return WaterCylinder(top, radius)

    def distance(self, points_W: np.ndarray) -> float:
        """Smallest distance from the points to the cylinder (0 inside)."""
        if len(points_W) == 0:
            return float("inf")
        radial = np.linalg.norm(points_W[:, :2] - self.top[:2], axis=1) - self.radius
        below = self.top[2] - points_W[:, 2]  # how far under the outlet
        axial = np.maximum(np.maximum(-below, below - self.length), 0)
        return float(np.min(np.hypot(np.maximum(radial, 0), axial)))


def pair_distance(a: str, b: str, clouds: dict, static: dict, water: WaterCylinder | None
                  ) -> float:
    """The distance between two named things (NaN when one is not seen): clouds by KD-tree,
    the water by its cylinder, a static model (the environment) by its own KD-tree."""
    if a not in clouds or len(clouds[a]) == 0:
        return np.nan
    points = clouds[a].points
    if b == "water":
        return water.distance(points) if water is not None else np.nan
    if b in static:  # a big tree: stop looking farther than anything that matters
        d, _ = static[b].tree_W.query(points, k=1, distance_upper_bound=FAR)
        return float(d.min())
    if b in clouds and len(clouds[b]):
        return cloud_distance(points, clouds[b].points)
    return np.nan


class History:
    """An append-only record: `append` returns a new History and copies share the entries.
    Drake copies abstract state at every update; deep-copying a growing list each frame
    would make a run quadratic in its length."""

    __slots__ = ("entries",)

    def __init__(self, entries: tuple = ()):
        self.entries = tuple(entries)

    def append(self, entry) -> History:
        return History((*self.entries, entry))

    def __len__(self) -> int:
        return len(self.entries)

    def __deepcopy__(self, memo) -> History:
        return self  # never changed in place


class ContactClassifier(LeafSystem):
    """Records pair distances each update; outputs the classified contact timeline so far.

    .. pydrake_system::

        name: ContactClassifier
        input_ports:
        - object_clouds
        - models
        - poses
        output_ports:
        - contacts

    `object_clouds` is {name: Cloud (W)} including 'hand'; 'water' is deduced from 'outlet'
    (its cloud, else its model), and a static model on the optional `models` port ({name:
    vision.models.Model}, the environment) is a pair member too. Where the optional `poses`
    port (an IcpPoseEstimator's) has a good estimate of an object with a model, the model's
    points at that pose stand in for the object's observed cloud: they are averaged over
    many frames and include the parts the hand hides, where one frame's cloud is as noisy
    as the sensor. For each (object, 'hand') pair closer than `brk` the contact locations
    (`contact_locations`, in the object's frame) are kept too. `contacts` is {"times":
    [...], "pairs": {(a, b): bool array}, "distances": {(a, b): array}, "hand": N x 3 hand
    centroids (NaN where unseen), "locations": {(object, 'hand'): [K x 3 per sample]}}.
    Until a pair's members are all there (a static model arrives late) its distance is
    unknown (NaN).
    """

    def __init__(self, pairs: list[tuple[str, str]], period: float, make: float = MAKE,
                 brk: float = BREAK):
        super().__init__()
        self._pairs, self._make, self._brk = pairs, make, brk
        self._clouds = self.DeclareAbstractInputPort("object_clouds", AbstractValue.Make({}))
        self._models = self.DeclareAbstractInputPort("models", AbstractValue.Make({}))
        self._poses = self.DeclareAbstractInputPort("poses", AbstractValue.Make({}))
        self._history = self.DeclareAbstractState(AbstractValue.Make(History()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareAbstractOutputPort("contacts", lambda: AbstractValue.Make({}), self._calc)

    def _update(self, context, state) -> None:
        models = self._models.Eval(context) if self._models.HasValue(context) else None
        static = {n: m for n, m in (models or {}).items() if m.static}
        clouds = dict(self._clouds.Eval(context))
        poses = self._poses.Eval(context) if self._poses.HasValue(context) else {}
        X_WO = {}
        for name, est in poses.items():
            if est.ok and models and name in models and name in clouds:
                model = models[name].cloud
                clouds[name] = Cloud(est.X_WO.multiply(model.points.T).T, model.colors)
                X_WO[name] = est.X_WO
        water = None
        if "outlet" in clouds and len(clouds["outlet"]):
            water = WaterCylinder.from_outlet(clouds["outlet"].points)
        elif models and "outlet" in models:
            water = WaterCylinder.from_outlet(models["outlet"].points_W())
        hand = clouds.get("hand")
        centre = hand.points.mean(axis=0) if hand is not None and len(hand) else np.full(3, np.nan)
        d = {p: pair_distance(*p, clouds, static, water) for p in self._pairs}
        locations = {}
        for a, b in self._pairs:
            if b == "hand":
                locations[(a, b)] = np.zeros((0, 3))
                if d[(a, b)] < self._brk and a in X_WO:
                    locations[(a, b)] = contact_locations(clouds[a].points, clouds[b].points,
                                                          X_WO[a])
        old = context.get_abstract_state(self._history).get_value()
        state.get_mutable_abstract_state(self._history).set_value(old.append(
            {"time": context.get_time(), "hand": centre, "distances": d,
             "locations": locations}))

    def _calc(self, context, output) -> None:
        h = context.get_abstract_state(self._history).get_value().entries
        distances = {p: np.array([e["distances"][p] for e in h], float) for p in self._pairs}
        output.set_value({
            "times": np.array([e["time"] for e in h]),
            "hand": np.array([e["hand"] for e in h]).reshape(-1, 3),
            "distances": distances,
            "locations": {p: [e["locations"][p] for e in h] for p in self._pairs
                          if p[1] == "hand"},
            "pairs": self._classified(distances)})

    def _classified(self, distances: dict) -> dict:
        pairs = {p: classify(d, self._make, self._brk) for p, d in distances.items()}
        for (a, b), states in pairs.items():
            if b == "hand" and (a, "environment") in pairs:
                pairs[(a, b)] = fill_held(states, pairs[(a, "environment")])
        return pairs

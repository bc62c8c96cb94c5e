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

MAKE = 0.010  # m: closer than this makes contact
BREAK = 0.020  # m: farther than this breaks it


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


def classify(distances: np.ndarray, make: float = MAKE, brk: float = BREAK,
             max_gap: int = 15) -> np.ndarray:
    """Hysteresis forward and in reverse; the one with fewer contact changes (forward on a
    tie). Unknown distances (NaN: not seen) hold the previous state for up to `max_gap`
    samples (a short occlusion); longer gaps count as apart."""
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
    forward = hysteresis(d, make, brk)
    reverse = hysteresis(d[::-1], make, brk)[::-1]
    return reverse if changes(reverse) < changes(forward) else forward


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
    if len(near) == 1:
        centres = near
    else:
        labels = fcluster(linkage(near, "single"), cluster_distance, "distance")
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


class ContactClassifier(LeafSystem):
    """Records pair distances each update; outputs the classified contact timeline so far.

    .. pydrake_system::

        name: ContactClassifier
        input_ports:
        - object_clouds
        output_ports:
        - contacts

    `object_clouds` is {name: Cloud (W)} including 'hand' (and 'water' is deduced from
    'outlet'); `contacts` is {"times": [...], "pairs": {(a, b): bool array}}.
    """

    def __init__(self, pairs: list[tuple[str, str]], period: float, make: float = MAKE,
                 brk: float = BREAK):
        super().__init__()
        self._pairs, self._make, self._brk = pairs, make, brk
        self._clouds = self.DeclareAbstractInputPort("object_clouds", AbstractValue.Make({}))
        self._history = self.DeclareAbstractState(AbstractValue.Make(
            {"times": [], "distances": {p: [] for p in pairs}}))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareAbstractOutputPort("contacts", lambda: AbstractValue.Make({}), self._calc)

    def _update(self, context, state) -> None:
        clouds = self._clouds.Eval(context)
        old = context.get_abstract_state(self._history).get_value()
        new = {"times": [*old["times"], context.get_time()],
               "distances": {p: list(v) for p, v in old["distances"].items()}}
        water = None
        if "outlet" in clouds and len(clouds["outlet"]):
            water = WaterCylinder.from_outlet(clouds["outlet"].points)
        for a, b in self._pairs:
            if b == "water":
                d = water.distance(clouds[a].points) if water and a in clouds else np.nan
            elif a in clouds and b in clouds:
                d = cloud_distance(clouds[a].points, clouds[b].points)
            else:
                d = np.nan
            new["distances"][(a, b)].append(d)
        state.get_mutable_abstract_state(self._history).set_value(new)

    def _calc(self, context, output) -> None:
        h = context.get_abstract_state(self._history).get_value()
        output.set_value({"times": np.asarray(h["times"]), "pairs": {
            p: classify(np.asarray(d, float), self._make, self._brk)
            for p, d in h["distances"].items()}})

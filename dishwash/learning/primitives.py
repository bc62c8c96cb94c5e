"""Primitive segmentation and classification (paper step g): the hand's contact changes with
each object cut the demonstration into make / maintain / break contact primitives.

For each hand-object contact interval [on, off]: `make_contact` runs from the end of the
previous primitive (or, for the first, the hand's most still moment before it: where it
starts to reach) to `on`, `maintain_contact` from `on` to `off`, `break_contact` from `off`
until the hand is most still before its next approach (or, after the last contact, before it
leaves the scene). Object-object contact changes inside a maintain primitive are kept as
its events: they are where the policy's relative poses are learned.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from dishwash.learning.contacts import intervals

TYPES = ("make_contact", "maintain_contact", "break_contact")


@dataclass
class Primitive:
    type: str
    object: str
    start: float
    end: float
    events: list[dict] = field(default_factory=list)  # object-object contact changes

    def to_json(self) -> dict:
        return {"type": self.type, "object": self.object, "start": round(self.start, 4),
                "end": round(self.end, 4), "events": self.events}


def hand_speed(times: np.ndarray, centres: np.ndarray, window: float = 0.15) -> np.ndarray:
    """The hand's speed (m/s) from its centroids, by differences across `window` seconds
    (a cloud's centroid jitters from frame to frame); NaN where the hand is not seen."""
    times, centres = np.asarray(times, float), np.asarray(centres, float).reshape(-1, 3)
    speed = np.full(len(times), np.nan)
    if len(times) < 3:
        return speed
    k = max(1, int(np.floor(0.5 * window / np.median(np.diff(times)) + 0.5)))  # samples
    for i in range(len(times)):
        a, b = max(0, i - k), min(len(times) - 1, i + k)
        if b > a and np.isfinite(centres[a]).all() and np.isfinite(centres[b]).all():
            speed[i] = np.linalg.norm(centres[b] - centres[a]) / (times[b] - times[a])
    return speed


def _split_time(t0: float, t1: float, times: np.ndarray, hand_speed: np.ndarray | None
                ) -> float:
    """Where the free time between t0 and t1 divides: the hand's slowest moment, else the
    middle."""
    if hand_speed is not None:
        inside = (times > t0) & (times < t1) & np.isfinite(hand_speed)
        if inside.any():
            return float(times[inside][np.argmin(hand_speed[inside])])
    return 0.5 * (t0 + t1)


STILL = 0.08  # m/s: slower than this, the hand is at rest


def _rests(t0: float, t1: float, times: np.ndarray, speed: np.ndarray) -> list[int]:
    """The sample where the hand is slowest in each rest (a run of samples under STILL)
    strictly between t0 and t1."""
    inside = np.flatnonzero((times > t0) & (times < t1) & np.isfinite(speed))
    still = inside[speed[inside] < STILL]
    if len(still) == 0:
        return []
    runs = np.split(still, np.flatnonzero(np.diff(still) > 1) + 1)
    return [int(r[np.argmin(speed[r])]) for r in runs]


def _moving_between(i: int, j: int, speed: np.ndarray) -> bool:
    s = speed[min(i, j):max(i, j) + 1]
    return bool(np.any(s[np.isfinite(s)] >= STILL))


def _first_stop(t0: float, t1: float, times: np.ndarray, speed: np.ndarray | None,
                default: float) -> float:
    """Before the first contact: the end of the hand's first motion (it comes into the
    scene, stops, then reaches)."""
    if speed is None:
        return default
    seen = np.flatnonzero((times > t0) & np.isfinite(speed))
    rests = _rests(t0, t1, times, speed)
    moved = [r for r in rests if len(seen) and _moving_between(seen[0], r, speed)]
    return float(times[moved[0]]) if moved else default


def _last_stop(t0: float, t1: float, times: np.ndarray, speed: np.ndarray | None,
               default: float) -> float:
    """After the last contact: where the hand's last motion (leaving) starts."""
    if speed is None:
        return default
    seen = np.flatnonzero((times < t1) & np.isfinite(speed))
    rests = _rests(t0, t1, times, speed)
    before = [r for r in rests if len(seen) and _moving_between(r, seen[-1], speed)]
    return float(times[before[-1]]) if before else default


def _between(t0: float, t1: float, times: np.ndarray, speed: np.ndarray | None,
             centres: np.ndarray | None, home: np.ndarray | None) -> float:
    """Between two contacts: the hand's rest nearest its home (where it first stopped after
    coming into the scene: a demonstrator goes back there between steps), else the slowest
    moment, else the middle."""
    if speed is not None and centres is not None and home is not None:
        rests = _rests(t0, t1, times, speed)
        if rests:
            return float(times[min(rests, key=lambda r: np.linalg.norm(centres[r] - home))])
    return _split_time(t0, t1, times, speed)


def sequence(times: np.ndarray, hand_contacts: dict[str, np.ndarray],
             object_contacts: dict[tuple[str, str], np.ndarray] | None = None,
             start: float | None = None, hand_speed: np.ndarray | None = None,
             hand_centres: np.ndarray | None = None) -> list[Primitive]:
    """Primitives from contact states sampled at `times`: `hand_contacts` maps an object to
    its hand-contact states, `object_contacts` maps pairs to theirs; `hand_speed` and
    `hand_centres` (N x 3) place the boundaries between contacts."""
    times = np.asarray(times, float)
    spans = sorted((on, off, obj) for obj, s in hand_contacts.items()
                   for on, off in intervals(np.asarray(s, bool), times))
    for (_, a_off, a), (b_on, _, b) in zip(spans, spans[1:], strict=False):
        if b_on < a_off:
            raise ValueError(f"the hand touches {a} and {b} at once ({b_on:.2f} s): one object "
                             "at a time is supported")
    out: list[Primitive] = []
    t = times[0] if start is None else start
    home = None
    if spans:
        first = _first_stop(t, spans[0][0], times, hand_speed, t)
        if hand_centres is not None and first != t:
            home = np.asarray(hand_centres, float)[int(np.searchsorted(times, first))]
        t = first
    for k, (on, off, obj) in enumerate(spans):
        if k + 1 == len(spans):
            end = _last_stop(off, times[-1] + 1e-9, times, hand_speed, times[-1])
        else:
            end = _between(off, spans[k + 1][0], times, hand_speed, hand_centres, home)
        maintain = Primitive("maintain_contact", obj, on, off)
        for pair, states in (object_contacts or {}).items():
            if obj not in pair:
                continue
            s = np.asarray(states, bool)
            for i in np.flatnonzero(np.diff(s.astype(np.int8))):
                when = times[i + 1]
                if on <= when <= off:
                    other = pair[1] if pair[0] == obj else pair[0]
                    maintain.events.append({"time": round(float(when), 4), "with": other,
                                            "contact": bool(s[i + 1])})
        out += [Primitive("make_contact", obj, t, on), maintain,
                Primitive("break_contact", obj, off, end)]
        t = end
    return out


def boundary_error(found: list[dict], truth: list[dict]) -> float:
    """Mean |dt| of the primitives' boundaries (start and end), matched in order."""
    if [(p["type"], p["object"]) for p in found] != [(p["type"], p["object"]) for p in truth]:
        raise ValueError("the primitive sequences differ")
    d = [abs(a[k] - b[k]) for a, b in zip(found, truth, strict=True) for k in ("start", "end")]
    return float(np.mean(d)) if d else 0.0


class PrimitiveSequencer(LeafSystem):
    """Primitives from the contact timeline.

    .. pydrake_system::

        name: PrimitiveSequencer
        input_ports:
        - contacts
        output_ports:
        - primitives

    `contacts` is the ContactClassifier's output; pairs with 'hand' give the primitives,
    the others their events.
    """

    def __init__(self, start: float = 0.0):
        super().__init__()
        self._start = start
        self._contacts = self.DeclareAbstractInputPort("contacts", AbstractValue.Make({}))
        self.DeclareAbstractOutputPort("primitives", lambda: AbstractValue.Make([]), self._calc)

    def _calc(self, context, output) -> None:
        c = self._contacts.Eval(context)
        if not c or len(c.get("times", [])) == 0:
            output.set_value([])
            return
        hand = {(b if a == "hand" else a): s for (a, b), s in c["pairs"].items()
                if "hand" in (a, b)}
        objects = {p: s for p, s in c["pairs"].items() if "hand" not in p}
        speed = hand_speed(c["times"], c["hand"]) if "hand" in c else None
        output.set_value(sequence(c["times"], hand, objects, self._start, speed,
                                  c.get("hand")))

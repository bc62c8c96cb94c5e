"""Primitive segmentation and classification (paper step g): the hand's contact changes with
each object cut the demonstration into make / maintain / break contact primitives.

For each hand-object contact interval [on, off]: `make_contact` runs from the end of the
previous primitive (or the first moment after the empty scene) to `on`, `maintain_contact`
from `on` to `off`, `break_contact` from `off` until the hand is most still before its next
approach (or the end). Object-object contact changes inside a maintain primitive are kept as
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


def _split_time(t0: float, t1: float, times: np.ndarray, hand_speed: np.ndarray | None) -> float:
    """Where the free time between two contacts divides: the hand's slowest moment, else the
    middle."""
    if hand_speed is not None:
        inside = (times > t0) & (times < t1) & np.isfinite(hand_speed)
        if inside.any():
            return float(times[inside][np.argmin(hand_speed[inside])])
    return 0.5 * (t0 + t1)


def sequence(times: np.ndarray, hand_contacts: dict[str, np.ndarray],
             object_contacts: dict[tuple[str, str], np.ndarray] | None = None,
             start: float | None = None, hand_speed: np.ndarray | None = None) -> list[Primitive]:
    """Primitives from contact states sampled at `times`: `hand_contacts` maps an object to
    its hand-contact states, `object_contacts` maps pairs to theirs."""
    times = np.asarray(times, float)
    spans = sorted((on, off, obj) for obj, s in hand_contacts.items()
                   for on, off in intervals(np.asarray(s, bool), times))
    for (_, a_off, a), (b_on, _, b) in zip(spans, spans[1:], strict=False):
        if b_on < a_off:
            raise ValueError(f"the hand touches {a} and {b} at once ({b_on:.2f} s): one object "
                             "at a time is supported")
    out: list[Primitive] = []
    t = times[0] if start is None else start
    for k, (on, off, obj) in enumerate(spans):
        nxt = spans[k + 1][0] if k + 1 < len(spans) else None
        end = times[-1] if nxt is None else _split_time(off, nxt, times, hand_speed)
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
        output.set_value(sequence(c["times"], hand, objects, self._start))

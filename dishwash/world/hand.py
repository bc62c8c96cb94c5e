"""A kinematic human hand (right hand, with forearm) for synthetic demonstrations.

Model instance `human_hand`: a floating `palm` body (forearm attached) and fifteen finger
segments on revolute joints, all capsules in skin colour, with collision geometry so that
contact with the objects can be measured. It never takes part in a simulation: the demo
synthesizer sets its pose and joint angles frame by frame.

Hand frame H (the palm body): origin at the palm's centre, x toward the fingertips, y toward
the thumb, z out of the back of the hand. A positive finger joint angle flexes the finger
toward the palm. Each fingertip has a frame `{finger}_tip` at the centre of its rounded end,
so the tip's surface is a sphere of the finger's radius about that frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex

from dishwash.world.sdf import fmt, geometry, inertial

SKIN = (0.87, 0.66, 0.52, 1.0)
SLEEVE = (0.25, 0.32, 0.45, 1.0)

# name: (base xyz in H, base rpy, radius, segment lengths, joint axis in the segment frame)
FINGERS = {
    "index": ((0.045, 0.027, 0.0), (0, 0, 0.05), 0.0085, (0.045, 0.026, 0.021), (0, 1, 0)),
    "middle": ((0.047, 0.009, 0.0), (0, 0, 0.0), 0.0088, (0.049, 0.030, 0.022), (0, 1, 0)),
    "ring": ((0.045, -0.009, 0.0), (0, 0, -0.04), 0.0085, (0.046, 0.028, 0.021), (0, 1, 0)),
    "little": ((0.040, -0.026, 0.0), (0, 0, -0.09), 0.0075, (0.035, 0.021, 0.019), (0, 1, 0)),
    # The thumb leaves the palm forward and down, toward the index, and flexes across it.
    "thumb": ((0.0, 0.035, -0.012), (0.6, 0.35, 1.2), 0.010, (0.040, 0.032, 0.026),
              (0, 0, -1)),
}
PALM_SIZE = (0.09, 0.082, 0.026)
FOREARM_LENGTH = 0.26
FOREARM_RADIUS = 0.032


def joint_names(finger: str) -> list[str]:
    return [f"{finger}_{i}" for i in range(3)]


def hand_sdf() -> str:
    """The hand as an SDF model `human_hand`."""
    capsule = "<capsule><radius>{r}</radius><length>{l}</length></capsule>"
    links, joints = [], []
    palm = "".join([
        geometry("palm", f"<box><size>{fmt(PALM_SIZE)}</size></box>", (0, 0, 0), (0, 0, 0), SKIN),
        geometry("forearm", capsule.format(r=FOREARM_RADIUS, l=FOREARM_LENGTH),
                 (-0.045 - FOREARM_LENGTH / 2, 0, 0.004), (0, math.pi / 2, 0), SLEEVE),
        geometry("wrist", "<sphere><radius>0.03</radius></sphere>", (-0.045, 0, 0), (0, 0, 0),
                 SKIN),
    ])
    links.append(f'<link name="palm">{inertial(0.4, 1e-3, 1e-3, 1e-3)}{palm}</link>')
    for finger, (xyz, rpy, r, lengths, axis) in FINGERS.items():
        parent = "palm"
        pose = f"{fmt(xyz)} {fmt(rpy)}"
        for i, length in enumerate(lengths):
            name = f"{finger}{i}"
            body = geometry(name, capsule.format(r=r, l=length), (length / 2, 0, 0),
                            (0, math.pi / 2, 0), SKIN)
            links.append(f'<link name="{name}"><pose relative_to="{parent}">{pose}</pose>'
                         f'{inertial(0.01, 1e-6, 1e-6, 1e-6)}{body}</link>')
            joints.append(
                f'<joint name="{finger}_{i}" type="revolute"><parent>{parent}</parent>'
                f'<child>{name}</child><axis><xyz>{fmt(axis)}</xyz><limit><lower>-0.5</lower>'
                f"<upper>2.0</upper></limit></axis></joint>")
            parent, pose = name, f"{length:.6g} 0 0 0 0 0"
        links.append(f'<frame name="{finger}_tip" attached_to="{parent}">'
                     f"<pose relative_to=\"{parent}\">{lengths[-1]:.6g} 0 0 0 0 0</pose></frame>")
    return ('<?xml version="1.0"?>\n<sdf version="1.9"><model name="human_hand">'
            + "".join(links) + "".join(joints) + "</model></sdf>\n")


@dataclass(frozen=True)
class Grip:
    """Joint angles (rad) of the five fingers, each the same on its three joints, except the
    thumb which has its own three."""

    index: float = 0.1
    middle: float = 0.1
    ring: float = 0.1
    little: float = 0.1
    thumb: tuple[float, float, float] = (0.1, 0.1, 0.1)

    def angles(self) -> dict[str, float]:
        out = {}
        for finger in ("index", "middle", "ring", "little"):
            a = getattr(self, finger)
            for i, name in enumerate(joint_names(finger)):
                out[name] = a * (1.0, 1.1, 0.8)[i]
        for name, a in zip(joint_names("thumb"), self.thumb, strict=True):
            out[name] = a
        return out

    @staticmethod
    def blend(a: Grip, b: Grip, s: float) -> Grip:
        def mix(x, y):
            return (1 - s) * x + s * y

        return Grip(mix(a.index, b.index), mix(a.middle, b.middle), mix(a.ring, b.ring),
                    mix(a.little, b.little),
                    tuple(mix(x, y) for x, y in zip(a.thumb, b.thumb, strict=True)))


OPEN = Grip(0.1, 0.1, 0.1, 0.1, (0.15, 0.1, 0.1))
POINT = Grip(0.0, 1.35, 1.4, 1.45, (0.5, 0.6, 0.5))  # index out, others curled: push a lever


def pinch(g: float) -> Grip:
    """Thumb against index, the other fingers loosely out (an "OK" sign, clear of a rim);
    g in [0, 1] closes
    it."""
    return Grip(0.15 + 0.55 * g, 0.1, 0.0, -0.1,
                (0.1 + 0.35 * g, 0.1 + 0.6 * g, 0.1 + 0.5 * g))


class HandKinematics:
    """Forward kinematics of the hand on its own plant (for placing it in the script)."""

    def __init__(self):
        from pydrake.multibody.parsing import Parser

        self.plant = MultibodyPlant(0.0)
        self.instance = Parser(self.plant).AddModelsFromString(hand_sdf(), "sdf")[0]
        self.plant.Finalize()
        self._context = self.plant.CreateDefaultContext()

    def set_grip(self, plant: MultibodyPlant, context, grip: Grip,
                 instance: ModelInstanceIndex) -> None:
        for name, angle in grip.angles().items():
            plant.GetJointByName(name, instance).set_angle(context, angle)

    def X_HF(self, grip: Grip, frame: str) -> RigidTransform:
        """Pose of a hand frame (e.g. `index_tip`) in H for a grip."""
        self.set_grip(self.plant, self._context, grip, self.instance)
        return self.plant.CalcRelativeTransform(
            self._context, self.plant.GetFrameByName("palm"), self.plant.GetFrameByName(frame))

    def tip_gap(self, grip: Grip) -> float:
        """Distance between the surfaces of the thumb and index tips."""
        a = self.X_HF(grip, "index_tip").translation()
        b = self.X_HF(grip, "thumb_tip").translation()
        return float(np.linalg.norm(a - b)) - FINGERS["index"][2] - FINGERS["thumb"][2]

    def pinch_gap(self, g: float) -> float:
        return self.tip_gap(pinch(g))

    def pinch_for_gap(self, gap: float) -> float:
        """The g whose pinch leaves `gap` between the tips (bisection; the gap shrinks as g
        grows)."""
        lo, hi = 0.0, 1.0
        if not self.pinch_gap(hi) <= gap <= self.pinch_gap(lo):
            raise ValueError(f"a pinch cannot hold {gap * 1000:.1f} mm")
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.pinch_gap(mid) > gap else (lo, mid)
        return 0.5 * (lo + hi)

    def X_HP(self, grip: Grip) -> RigidTransform:
        """The pinch frame P in H: origin between the two tips, y from the index tip toward
        the thumb tip, x as close to the hand's x as that allows."""
        a = self.X_HF(grip, "index_tip").translation()
        b = self.X_HF(grip, "thumb_tip").translation()
        y = (b - a) / np.linalg.norm(b - a)
        x = np.array([1.0, 0, 0]) - y[0] * y
        x /= np.linalg.norm(x)
        return RigidTransform(RotationMatrix(np.column_stack([x, y, np.cross(x, y)])),
                              (a + b) / 2)

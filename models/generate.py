"""Writes models/fr3.urdf and models/fr3_hand.urdf from Franka's published numbers.

Run `python3 models/generate.py` after changing a number here; the URDFs are committed and
tests/test_fr3.py checks that they match this script's output.

Kinematics: Franka's published joint frames (FACTS.md; the FR3 has the Panda's geometry).
Inertials: the published link masses, each spread as a solid cylinder along the link's
collision capsule (Franka's exact inertia tensors are not needed for simulation of this task).
Collision: capsules that cover each link. Visual: the same capsules, in Franka's white.

The hand is the Franka Hand with the paper's long fingers (Fig. 3b): each finger goes
`FINGER_PROXIMAL` straight out of the hand, then bends by 45 degrees (a 135 degree inner
angle) for `FINGER_DISTAL`, so the grasp point sits beside the wrist axis and the wrist stays
out of the water stream.
"""

from __future__ import annotations

import math
from pathlib import Path

HERE = Path(__file__).resolve().parent

# (name, xyz, rpy) of joint i relative to link i-1 (FACTS.md).
JOINTS = [
    ("fr3_joint1", (0, 0, 0.333), (0, 0, 0)),
    ("fr3_joint2", (0, 0, 0), (-math.pi / 2, 0, 0)),
    ("fr3_joint3", (0, -0.316, 0), (math.pi / 2, 0, 0)),
    ("fr3_joint4", (0.0825, 0, 0), (math.pi / 2, 0, 0)),
    ("fr3_joint5", (-0.0825, 0.384, 0), (-math.pi / 2, 0, 0)),
    ("fr3_joint6", (0, 0, 0), (math.pi / 2, 0, 0)),
    ("fr3_joint7", (0.088, 0, 0), (math.pi / 2, 0, 0)),
]
FLANGE_XYZ = (0, 0, 0.107)
# lower, upper, velocity, effort (FACTS.md, FR3).
LIMITS = [
    (-2.7437, 2.7437, 2.62, 87),
    (-1.7837, 1.7837, 2.62, 87),
    (-2.9007, 2.9007, 2.62, 87),
    (-3.0421, -0.1518, 2.62, 87),
    (-2.8065, 2.8065, 5.26, 12),
    (0.5445, 4.5169, 4.18, 12),
    (-3.0159, 3.0159, 5.26, 12),
]
MASSES = [2.40, 2.93, 2.94, 2.24, 2.62, 2.33, 1.82, 0.63]
# Reflected rotor inertia (kg m^2) per joint: the FR3's harmonic drives make the joints far
# stiffer to accelerate than the bare links; without it the light wrist links ring at 1 kHz.
ROTOR_INERTIA = [0.3, 0.3, 0.3, 0.3, 0.1, 0.1, 0.1]
JOINT_DAMPING = 0.2  # N m s / rad, viscous friction

# Capsules per link: (radius, p0, p1) in the link frame.
CAPSULES = {
    "fr3_link0": [(0.09, (-0.04, 0, 0.03), (-0.04, 0, 0.12)), (0.07, (0, 0, 0.12), (0, 0, 0.2))],
    "fr3_link1": [(0.065, (0, 0, -0.14), (0, 0, -0.02)), (0.065, (0, -0.06, 0), (0, 0.06, 0))],
    "fr3_link2": [(0.065, (0, 0, -0.06), (0, 0, 0.06)), (0.06, (0, -0.06, 0), (0, -0.24, 0))],
    "fr3_link3": [(0.06, (0, 0, -0.22), (0, 0, -0.08)), (0.06, (0.03, 0, 0), (0.0825, 0, 0))],
    "fr3_link4": [(0.06, (0, 0, -0.06), (0, 0, 0.06)), (0.055, (-0.0825, 0.06, 0), (0, 0.06, 0))],
    "fr3_link5": [(0.055, (0, 0, -0.30), (0, 0, -0.20)),
                  (0.035, (0, 0.08, -0.20), (0, 0.08, -0.06)),
                  (0.055, (0, 0, -0.06), (0, 0, 0.02))],
    "fr3_link6": [(0.05, (0, 0, -0.04), (0, 0, 0.02)), (0.045, (0, 0, 0), (0.088, 0, 0))],
    "fr3_link7": [(0.045, (0, 0, -0.01), (0, 0, 0.08))],
}

HAND_MASS = 0.73
FINGER_MASS = 0.05
FINGER_STROKE = 0.04
FINGER_FORCE = 70.0
FINGER_JOINT_Z = 0.0584
FINGER_PROXIMAL = 0.09
FINGER_DISTAL = 0.07
FINGER_WIDTH = 0.02  # along the hand's x before the bend
FINGER_THICK = 0.012
PAD_THICK = 0.004
PAD_LENGTH = 0.03
BEND = math.radians(45.0)  # 180 - 135


def _fmt(v) -> str:
    return " ".join(f"{x:.12g}" for x in v)


def _capsule_pose(p0, p1):
    """Origin (xyz, rpy) and length of a capsule whose axis runs from p0 to p1."""
    d = [b - a for a, b in zip(p0, p1, strict=True)]
    length = math.sqrt(sum(x * x for x in d))
    mid = [(a + b) / 2 for a, b in zip(p0, p1, strict=True)]
    ux, uy, uz = (x / length for x in d)
    # R = Ry(pitch) Rx(roll) maps z to (cos r sin p, -sin r, cos r cos p) = u.
    roll = math.atan2(-uy, math.hypot(ux, uz))
    pitch = math.atan2(ux, uz)
    return mid, (roll, pitch, 0.0), length


def _inertial(mass, capsules) -> str:
    """Solid-cylinder inertia along the longest capsule (a coarse but positive-definite model)."""
    r, p0, p1 = max(capsules, key=lambda c: math.dist(c[1], c[2]))
    mid, rpy, length = _capsule_pose(p0, p1)
    ixx = mass * (3 * r * r + length * length) / 12
    izz = mass * r * r / 2
    return (
        f'    <inertial><origin xyz="{_fmt(mid)}" rpy="{_fmt(rpy)}"/><mass value="{mass}"/>'
        f'<inertia ixx="{ixx:.6g}" iyy="{ixx:.6g}" izz="{izz:.6g}" ixy="0" ixz="0" iyz="0"/>'
        "</inertial>\n"
    )


def _capsule_geometry(link, capsules, rgba) -> str:
    out = []
    for i, (r, p0, p1) in enumerate(capsules):
        mid, rpy, length = _capsule_pose(p0, p1)
        origin = f'<origin xyz="{_fmt(mid)}" rpy="{_fmt(rpy)}"/>'
        geom = f'<geometry><drake:capsule radius="{r}" length="{length:.6g}"/></geometry>'
        out.append(
            f'    <visual name="{link}_visual{i}">{origin}{geom}'
            f'<material><color rgba="{rgba}"/></material></visual>\n'
            f'    <collision name="{link}_collision{i}">{origin}{geom}</collision>\n'
        )
    return "".join(out)


def fr3_urdf() -> str:
    parts = ['<?xml version="1.0"?>\n',
             '<!-- Generated by models/generate.py; edit that, not this. -->\n',
             '<robot name="fr3" xmlns:drake="http://drake.mit.edu">\n']
    links = [f"fr3_link{i}" for i in range(8)]
    for i, link in enumerate(links):
        color = "0.95 0.95 0.95 1" if i % 2 == 0 else "0.85 0.85 0.87 1"
        parts.append(f'  <link name="{link}">\n')
        parts.append(_inertial(MASSES[i], CAPSULES[link]))
        parts.append(_capsule_geometry(link, CAPSULES[link], color))
        parts.append("  </link>\n")
    parts.append('  <link name="fr3_flange"/>\n')
    for i, (name, xyz, rpy) in enumerate(JOINTS):
        lo, hi, vel, eff = LIMITS[i]
        parts.append(
            f'  <joint name="{name}" type="revolute"><parent link="{links[i]}"/>'
            f'<child link="{links[i + 1]}"/><origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>'
            f'<axis xyz="0 0 1"/><limit lower="{lo}" upper="{hi}" velocity="{vel}" effort="{eff}"/>'
            f'<dynamics damping="{JOINT_DAMPING}"/></joint>\n'
        )
        parts.append(
            f'  <transmission name="{name}_tr"><type>transmission_interface/SimpleTransmission'
            f'</type><joint name="{name}"><hardwareInterface>EffortJointInterface'
            f'</hardwareInterface></joint><actuator name="{name}_motor">'
            f'<drake:rotor_inertia value="{ROTOR_INERTIA[i] / 100.0**2:.6g}"/>'
            f'<drake:gear_ratio value="100"/></actuator></transmission>\n'
        )
    parts.append(
        f'  <joint name="fr3_joint8" type="fixed"><parent link="fr3_link7"/>'
        f'<child link="fr3_flange"/><origin xyz="{_fmt(FLANGE_XYZ)}" rpy="0 0 0"/></joint>\n'
    )
    parts.append("</robot>\n")
    return "".join(parts)


def _box(name, xyz, rpy, size, rgba, collide=True) -> str:
    origin = f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>'
    geom = f'<geometry><box size="{_fmt(size)}"/></geometry>'
    out = (f'    <visual name="{name}_visual">{origin}{geom}'
           f'<material><color rgba="{rgba}"/></material></visual>\n')
    if collide:
        out += f'    <collision name="{name}_collision">{origin}{geom}</collision>\n'
    return out


# The spheres of 1.5 mm stand 3 and 2.8 mm apart, so that no channel is left between them: a
# 3 x 2 grid of 2 mm spheres left one 12 mm wide across the pad, and a cup's 12 mm handle
# bar wedged in it (stop 28). And so that a strip as thin as a fork's handle (3.3 mm, the
# purple fork's), lying across the pad any way, touches several spheres far apart along it:
# with a 4 x 3 grid of 3 mm spheres (8 and 7 mm apart) the orange fork's 4 mm handle touched
# one sphere on each pad, and with no friction about the line between the two, the fork
# spun in the fingers from 32 to 68 degrees in 0.1 s (fork seed 3, traced every 10 ms at
# stop 33).
PAD_SPHERE = 0.0015
PAD_GRID = (10, 7)  # spheres along the pad's length, across its width


def _pad_spheres(side: str, sign: int) -> str:
    """The pad's collision: a grid of small spheres whose surfaces reach the pad face y = 0.
    Several contact points per pad give the grasp torsional friction (one box-box point
    contact would let a pinched bowl pivot)."""
    sb, cb = math.sin(BEND), math.cos(BEND)
    d_pad = FINGER_DISTAL - PAD_LENGTH / 2
    out = []
    n_len, n_wid = PAD_GRID
    for i in range(n_len):
        along = d_pad + (i - (n_len - 1) / 2) * (PAD_LENGTH - 2 * PAD_SPHERE) / (n_len - 1)
        for j in range(n_wid):
            across = (j - (n_wid - 1) / 2) * (FINGER_WIDTH - 2 * PAD_SPHERE) / (n_wid - 1)
            # the distal direction is (sin, 0, cos); across the finger is (cos, 0, -sin)
            xyz = (sb * along + cb * across, sign * PAD_SPHERE,
                   FINGER_PROXIMAL + cb * along - sb * across)
            out.append(f'    <collision name="{side}_pad_sphere{i}{j}"><origin xyz="{_fmt(xyz)}" '
                       f'rpy="0 0 0"/><geometry><sphere radius="{PAD_SPHERE}"/></geometry>'
                       f'<drake:proximity_properties><drake:mu_dynamic value="1.0"/>'
                       f'<drake:mu_static value="1.1"/></drake:proximity_properties>'
                       f'</collision>\n')
    return "".join(out)


def _finger(side: str, sign: int) -> str:
    """One long finger. Its frame sits at the joint; its inner (pad) face is at y = 0 and the
    finger lies on the side y * sign > 0, so at zero opening the two pads touch."""
    s = sign
    grey = "0.2 0.2 0.22 1"
    pad = "0.1 0.1 0.1 1"
    body_y = s * (PAD_THICK + FINGER_THICK / 2)
    pad_y = s * PAD_THICK / 2
    bend = (0.0, 0.0, FINGER_PROXIMAL)
    sb, cb = math.sin(BEND), math.cos(BEND)
    d_mid = FINGER_DISTAL / 2
    d_pad = FINGER_DISTAL - PAD_LENGTH / 2
    distal_mid = (bend[0] + sb * d_mid, body_y, bend[2] + cb * d_mid)
    pad_mid = (bend[0] + sb * d_pad, pad_y, bend[2] + cb * d_pad)
    rpy = (0.0, BEND, 0.0)
    link = f"fr3_{side}finger"
    m = FINGER_MASS
    inertia = (f'    <inertial><origin xyz="0 {body_y:.6g} {FINGER_PROXIMAL / 2:.6g}" rpy="0 0 0"/>'
               f'<mass value="{m}"/><inertia ixx="{m * 0.1**2 / 12:.6g}" '
               f'iyy="{m * 0.1**2 / 12:.6g}" izz="{m * 0.02**2 / 12:.6g}" '
               'ixy="0" ixz="0" iyz="0"/></inertial>\n')
    return "".join([
        f'  <link name="{link}">\n', inertia,
        _box(f"{side}_proximal", (0, body_y, FINGER_PROXIMAL / 2 + 0.005), (0, 0, 0),
             (FINGER_WIDTH, FINGER_THICK, FINGER_PROXIMAL + 0.01), grey),
        _box(f"{side}_distal", distal_mid, rpy,
             (FINGER_WIDTH, FINGER_THICK, FINGER_DISTAL), grey),
        _box(f"{side}_pad", pad_mid, rpy, (FINGER_WIDTH, PAD_THICK, PAD_LENGTH), pad,
             collide=False),
        _pad_spheres(side, s),
        "  </link>\n",
        f'  <frame name="{side}_pad" link="{link}" xyz="{_fmt((pad_mid[0], 0, pad_mid[2]))}" '
        f'rpy="{_fmt(rpy)}"/>\n',
    ])


def tcp_in_hand() -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The tool centre point (between the pads) in the hand frame, and its rpy."""
    d_pad = FINGER_DISTAL - PAD_LENGTH / 2
    xyz = (math.sin(BEND) * d_pad, 0.0, FINGER_JOINT_Z + FINGER_PROXIMAL + math.cos(BEND) * d_pad)
    return xyz, (0.0, BEND, 0.0)


def hand_urdf() -> str:
    tcp_xyz, tcp_rpy = tcp_in_hand()
    white = "0.95 0.95 0.95 1"
    hand = "".join([
        '  <link name="fr3_hand">\n',
        f'    <inertial><origin xyz="0 0 0.03"/><mass value="{HAND_MASS}"/>'
        '<inertia ixx="0.0025" iyy="0.0006" izz="0.0024" ixy="0" ixz="0" iyz="0"/></inertial>\n',
        _box("hand_body", (0, 0, 0.033), (0, 0, 0), (0.05, 0.2, 0.052), white),
        _box("hand_mount", (0, 0, 0.004), (0, 0, 0), (0.09, 0.09, 0.008), white),
        "  </link>\n",
    ])
    joints = []
    for side, sign in (("left", 1), ("right", -1)):
        joints.append(
            f'  <joint name="fr3_finger_joint_{side}" type="prismatic"><parent link="fr3_hand"/>'
            f'<child link="fr3_{side}finger"/><origin xyz="0 0 {FINGER_JOINT_Z}" rpy="0 0 0"/>'
            f'<axis xyz="0 {sign} 0"/><limit lower="0" upper="{FINGER_STROKE}" velocity="0.2" '
            f'effort="{FINGER_FORCE}"/><dynamics damping="2.0"/></joint>\n'
            f'  <transmission name="finger_{side}_tr"><type>transmission_interface/'
            f'SimpleTransmission</type><joint name="fr3_finger_joint_{side}">'
            f'<hardwareInterface>EffortJointInterface</hardwareInterface></joint>'
            f'<actuator name="finger_{side}_motor"/></transmission>\n'
        )
    return "".join([
        '<?xml version="1.0"?>\n',
        '<!-- Generated by models/generate.py; edit that, not this. -->\n',
        '<robot name="hand" xmlns:drake="http://drake.mit.edu">\n',
        hand, _finger("left", 1), _finger("right", -1), *joints,
        f'  <frame name="tcp" link="fr3_hand" xyz="{_fmt(tcp_xyz)}" rpy="{_fmt(tcp_rpy)}"/>\n',
        "</robot>\n",
    ])


def main() -> None:
    (HERE / "fr3.urdf").write_text(fr3_urdf())
    (HERE / "fr3_hand.urdf").write_text(hand_urdf())


if __name__ == "__main__":
    main()

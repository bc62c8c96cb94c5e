"""Procedural kitchens: counter, sink basin, faucet with a lever on a revolute joint, a green
water outlet, a drying rack, and where the robot stands.

World frame W: origin on the floor, x from the counter's front edge toward the wall, y to the
left when facing the wall, z up. Each kitchen is one SDF model `kitchen` with bodies
`counter`, `sink`, `faucet`, `outlet`, `rack` (welded to the world) and `lever` (on the
revolute joint `lever_joint`), so every part has its own render label.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform

from dishwash.world.assets import box_mesh, texture_image, write_mesh
from dishwash.world.sdf import box, cylinder, inertial, mesh_visual

LEVER_BLUE = (0.05, 0.25, 0.95, 1.0)  # the paper's blue tape
OUTLET_GREEN = (0.05, 0.80, 0.15, 1.0)  # the paper's green tape


@dataclass(frozen=True)
class KitchenSpec:
    """The few parameters a kitchen is built from (metres, radians, RGB in 0..1)."""

    counter_height: float = 0.90
    counter_depth: float = 0.65
    counter_width: float = 2.0
    sink_center: tuple[float, float] = (0.32, 0.0)  # (x, y) of the basin's centre
    sink_size: tuple[float, float] = (0.40, 0.50)  # inner (x, y) size
    sink_depth: float = 0.20
    faucet_xy: tuple[float, float] = (0.58, 0.0)
    faucet_height: float = 0.32  # spout height above the counter
    spout_length: float = 0.22  # reach of the spout toward -x
    faucet_type: str = "side_lever"  # "side_lever" (tipped forward) or "top_lever" (lifted)
    lever_off: float = 0.0
    lever_on: float = 0.55  # the water runs while the lever is past this angle
    lever_damping: float = 0.02
    detent_stiffness: float = 0.6  # N m / rad, pulls into the off and on notches
    detent_width: float = 0.12
    stream_radius: float = 0.009
    rack_center: tuple[float, float] = (0.33, 0.52)
    rack_size: tuple[float, float] = (0.32, 0.30)
    robot_base: tuple[float, float] = (-0.13, -0.02)  # FR3 base on a pedestal, at counter height
    counter_rgb: tuple[float, float, float] = (0.78, 0.78, 0.76)
    counter_texture: str = "speckle"
    cabinet_rgb: tuple[float, float, float] = (0.92, 0.92, 0.90)
    wall_rgb: tuple[float, float, float] = (0.90, 0.85, 0.74)
    wall_texture: str = "speckle"
    sink_rgb: tuple[float, float, float] = (0.62, 0.63, 0.66)
    rack_rgb: tuple[float, float, float] = (0.35, 0.35, 0.38)
    seed: int = 0  # texture noise

    @property
    def outlet_position(self) -> np.ndarray:
        """Centre of the outlet's opening, in W."""
        x, y = self.faucet_xy
        return np.array([x - self.spout_length, y, self.counter_height + self.faucet_height - 0.03])

    @property
    def sink_bottom_z(self) -> float:
        return self.counter_height - self.sink_depth

    @property
    def X_WRobotBase(self) -> RigidTransform:
        return RigidTransform([*self.robot_base, self.counter_height])

    @property
    def lever_range(self) -> tuple[float, float]:
        """Joint limits: a little past off and a little past on."""
        return self.lever_off - 0.08, self.lever_on + 0.15


KITCHENS: dict[str, KitchenSpec] = {
    # The mock-up kitchen of the lab, where demonstrations are recorded.
    "lab": KitchenSpec(),
    # A home kitchen: lower counter, wider and deeper sink, faucet off-centre with a lifting
    # lever, rack on the other side, wood and tiles.
    "home": KitchenSpec(
        counter_height=0.86, counter_depth=0.62, sink_center=(0.30, 0.05),
        sink_size=(0.38, 0.56), sink_depth=0.23, faucet_xy=(0.55, 0.14), faucet_height=0.30,
        spout_length=0.20, faucet_type="top_lever", lever_off=0.0, lever_on=0.5,
        rack_center=(0.31, -0.52), rack_size=(0.30, 0.30), robot_base=(-0.13, 0.02),
        counter_rgb=(0.62, 0.44, 0.28), counter_texture="wood", cabinet_rgb=(0.95, 0.93, 0.86),
        wall_rgb=(0.96, 0.96, 0.95), wall_texture="tiles", sink_rgb=(0.88, 0.88, 0.88),
        rack_rgb=(0.85, 0.85, 0.86), seed=1,
    ),
}


def get_kitchen(key: str) -> KitchenSpec:
    """The kitchen `key`; a ValueError lists the valid keys."""
    try:
        return KITCHENS[key]
    except KeyError:
        raise ValueError(f"unknown kitchen {key!r}; valid: {', '.join(sorted(KITCHENS))}") from None


def _textured(name: str, boxes, rgb, pattern: str, seed: int, tile: float) -> str:
    """One textured visual mesh for a group of (centre, size) boxes, plus box collisions.
    The texture repeats once per `tile` metres over the first box's largest face."""
    parts = [box_mesh(c, s) for c, s in boxes]
    face = sorted(boxes[0][1])[1:]
    verts, faces, uvs, offset = [], [], [], 0
    for v, f, uv in parts:
        verts.append(v)
        faces.append(f + offset)
        uvs.append(uv)
        offset += len(v)
    tex = texture_image(pattern, rgb, (face[0] / tile, face[1] / tile), seed=seed)
    obj = write_mesh(name, np.vstack(verts), np.vstack(faces), np.vstack(uvs), tex)
    collisions = "".join(box(f"{name}{i}", c, s, visual=False) for i, (c, s) in enumerate(boxes))
    return mesh_visual(name, obj) + collisions


def _counter_boxes(k: KitchenSpec):
    """The counter top as four slabs around the sink's opening, and the cabinet below."""
    H, D, W = k.counter_height, k.counter_depth, k.counter_width
    (sx, sy), (lx, ly) = k.sink_center, k.sink_size
    rim = 0.02
    x0, x1 = sx - lx / 2 - rim, sx + lx / 2 + rim
    y0, y1 = sy - ly / 2 - rim, sy + ly / 2 + rim
    t = 0.04
    z = H - t / 2
    top = [
        ((x0 / 2, 0, z), (x0, W, t)),
        (((x1 + D) / 2, 0, z), (D - x1, W, t)),
        (((x0 + x1) / 2, (y0 - W / 2) / 2, z), (x1 - x0, y0 + W / 2, t)),
        (((x0 + x1) / 2, (y1 + W / 2) / 2, z), (x1 - x0, W / 2 - y1, t)),
    ]
    low = H - k.sink_depth - 0.08
    cabinet = [((D / 2, 0, low / 2), (D, W, low)),
               ((0.01, 0, H / 2 - 0.02), (0.02, W, H - 0.04))]  # front panel
    return top, cabinet


def _sink(k: KitchenSpec) -> str:
    (sx, sy), (lx, ly) = k.sink_center, k.sink_size
    d, t = k.sink_depth, 0.01
    zb = k.counter_height - d
    rgba = (*k.sink_rgb, 1)
    return "".join([
        box("bottom", (sx, sy, zb - t / 2), (lx + 2 * t, ly + 2 * t, t), rgba),
        box("front", (sx - lx / 2 - t / 2, sy, zb + d / 2), (t, ly + 2 * t, d), rgba),
        box("back", (sx + lx / 2 + t / 2, sy, zb + d / 2), (t, ly + 2 * t, d), rgba),
        box("left", (sx, sy + ly / 2 + t / 2, zb + d / 2), (lx, t, d), rgba),
        box("right", (sx, sy - ly / 2 - t / 2, zb + d / 2), (lx, t, d), rgba),
        cylinder("drain", (sx, sy, zb + 0.001), 0.03, 0.002, (0.3, 0.3, 0.3, 1), collide=False),
    ])


def _faucet(k: KitchenSpec) -> tuple[str, str, str, tuple]:
    """Faucet body, outlet body, lever body, and the lever joint's (xyz, axis)."""
    fx, fy = k.faucet_xy
    H, h = k.counter_height, k.faucet_height
    chrome = (0.80, 0.81, 0.84, 1)
    faucet = "".join([
        cylinder("base", (fx, fy, H + 0.01), 0.035, 0.02, chrome),
        cylinder("column", (fx, fy, H + h / 2 + 0.01), 0.022, h + 0.02, chrome),
        box("spout", (fx - k.spout_length / 2, fy, H + h), (k.spout_length + 0.044, 0.04, 0.03),
            chrome),
    ])
    out = k.outlet_position
    outlet = cylinder("outlet", (out[0], out[1], out[2] + 0.01), 0.018, 0.02, OUTLET_GREEN)
    if k.faucet_type == "side_lever":
        # Hinge on the column's side; the lever stands up and is tipped forward (-x) to turn
        # the water on, back up to turn it off.
        hinge = (fx, fy + 0.045, H + 0.6 * h)
        axis = (0, -1, 0)
        lever = (cylinder("hub", (0, 0, 0), 0.016, 0.03, chrome, rpy=(math.pi / 2, 0, 0))
                 + box("handle", *HANDLES["side_lever"], LEVER_BLUE))
    elif k.faucet_type == "top_lever":
        # Hinge on the column's top; the lever points forward (-x) and is lifted to turn on.
        hinge = (fx, fy, H + h + 0.06)  # high enough for a finger under the handle
        axis = (0, 1, 0)
        lever = (cylinder("hub", (0, 0, 0), 0.02, 0.03, chrome, rpy=(math.pi / 2, 0, 0))
                 + box("handle", *HANDLES["top_lever"], LEVER_BLUE))
    else:
        raise ValueError(f"unknown faucet_type {k.faucet_type!r}; valid: side_lever, top_lever")
    return faucet, outlet, lever, (hinge, axis)


# The lever's handle (centre, size) in the lever frame, per faucet type.
HANDLES = {
    "side_lever": ((0.0, 0.0, 0.055), (0.018, 0.018, 0.09)),  # stands up, tipped forward
    "top_lever": ((-0.06, 0.0, 0.005), (0.10, 0.018, 0.014)),  # points forward, lifted
}


def lever_push_point(k: KitchenSpec, turn_on: bool) -> tuple[np.ndarray, np.ndarray]:
    """Where a finger pushes the handle to turn the water on (or off), in the lever frame:
    a point on the handle's surface and the surface's outward normal there."""
    (cx, cy, cz), (sx, sy, sz) = HANDLES[k.faucet_type]
    if k.faucet_type == "side_lever":  # near the top, on the back face (on) or front (off)
        sign = 1.0 if turn_on else -1.0
        return np.array([cx + sign * sx / 2, cy, cz + 0.3 * sz]), np.array([sign, 0.0, 0.0])
    sign = -1.0 if turn_on else 1.0  # near the tip, from below (on) or above (off)
    return np.array([cx - 0.35 * sx, cy, cz + sign * sz / 2]), np.array([0.0, 0.0, sign])


# The drying rack: a tray, four rails round it and wires along y across the tray.
RACK_TRAY_TOP = 0.012  # m above the counter
RACK_WIRE_SIZE = (0.006, 0.008)  # m: width (along x) and height, on the tray
RACK_WIRE_TOP = RACK_TRAY_TOP + RACK_WIRE_SIZE[1]


def rack_wire_xs(k: KitchenSpec) -> np.ndarray:
    """The x of each rack wire's centre line (the wires run along y)."""
    rx, lx = k.rack_center[0], k.rack_size[0]
    return rx + np.linspace(-lx / 2 + 0.04, lx / 2 - 0.04, 6)


def _rack(k: KitchenSpec) -> str:
    (rx, ry), (lx, ly) = k.rack_center, k.rack_size
    H = k.counter_height
    rgba = (*k.rack_rgb, 1)
    parts = [box("tray", (rx, ry, H + RACK_TRAY_TOP / 2), (lx, ly, RACK_TRAY_TOP), rgba)]
    rail_h = 0.05
    for i, (dx, dy, sx, sy) in enumerate([(lx / 2, 0, 0.008, ly), (-lx / 2, 0, 0.008, ly),
                                          (0, ly / 2, lx, 0.008), (0, -ly / 2, lx, 0.008)]):
        parts.append(box(f"rail{i}", (rx + dx, ry + dy, H + RACK_TRAY_TOP + rail_h / 2),
                         (sx, sy, rail_h), rgba))
    wx, wz = RACK_WIRE_SIZE
    for i, x in enumerate(rack_wire_xs(k)):
        parts.append(box(f"wire{i}", (x, ry, H + RACK_TRAY_TOP + wz / 2), (wx, ly, wz), rgba))
    return "".join(parts)


def kitchen_sdf(k: KitchenSpec) -> str:
    """The kitchen as one SDF model named `kitchen`."""
    top, cabinet = _counter_boxes(k)
    D, W = k.counter_depth, k.counter_width
    wall = [((D + 0.02, 0, 1.2), (0.04, W, 2.4))]
    floor = [((0.5, 0, -0.01), (4.0, 4.0, 0.02))]
    pedestal = [((k.robot_base[0], k.robot_base[1], k.counter_height / 2),
                 (0.22, 0.22, k.counter_height))]
    counter = "".join([
        _textured("countertop", top, k.counter_rgb, k.counter_texture, k.seed, 0.25),
        _textured("backsplash", wall, k.wall_rgb, k.wall_texture, k.seed + 1, 0.4),
        "".join(box(f"cabinet{i}", c, s, (*k.cabinet_rgb, 1)) for i, (c, s) in enumerate(cabinet)),
        "".join(box(f"floor{i}", c, s, (0.55, 0.52, 0.48, 1)) for i, (c, s) in enumerate(floor)),
        "".join(box(f"pedestal{i}", c, s, (0.25, 0.25, 0.27, 1))
                for i, (c, s) in enumerate(pedestal)),
    ])
    faucet, outlet, lever, (hinge, axis) = _faucet(k)
    lo, hi = k.lever_range

    def fixed_link(name: str, body: str) -> str:
        return (f'<link name="{name}">{body}</link><joint name="{name}_weld" type="fixed">'
                f"<parent>world</parent><child>{name}</child></joint>")

    return f"""<?xml version="1.0"?>
<sdf version="1.9" xmlns:drake="http://drake.mit.edu">
<model name="kitchen">
  {fixed_link("counter", counter)}
  {fixed_link("sink", _sink(k))}
  {fixed_link("faucet", faucet)}
  {fixed_link("outlet", outlet)}
  {fixed_link("rack", _rack(k))}
  <link name="lever"><pose>{hinge[0]:.6g} {hinge[1]:.6g} {hinge[2]:.6g} 0 0 0</pose>
    {inertial(0.05, 4e-5, 4e-5, 4e-5)}{lever}</link>
  <joint name="lever_joint" type="revolute"><parent>faucet</parent><child>lever</child>
    <axis><xyz expressed_in="__model__">{axis[0]} {axis[1]} {axis[2]}</xyz>
      <limit><lower>{lo:.6g}</lower><upper>{hi:.6g}</upper><effort>5</effort></limit>
      <dynamics><damping>{k.lever_damping}</damping></dynamics></axis></joint>
</model>
</sdf>
"""

"""Parametric dishes: bowls, cups and forks, as SDF models with mass, inertia and dirt.

A dish's frame O sits at the centre of its base, z up (the opening of a bowl or cup faces +z).
Visuals are revolved meshes (trimesh); collision is a ring of thin boxes for the wall plus a
base disc, so that point contact with the fingers and the rack is well defined.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

from dishwash.world.assets import write_mesh
from dishwash.world.sdf import box, fmt, mesh_visual

KETCHUP_RGBA = (0.75, 0.05, 0.03, 1.0)
MUSTARD_RGBA = (0.95, 0.75, 0.05, 1.0)
DIRT_RGBA = {"ketchup": KETCHUP_RGBA, "mustard": MUSTARD_RGBA}
DIRT_BAND = (0.15, 0.7)  # dirt on a bowl's or cup's inner wall: this fraction of the way up


@dataclass(frozen=True)
class DishSpec:
    """The parameters of one dish."""

    kind: str  # "bowl", "cup" or "fork"
    color: str  # the colour word used in its prompt
    rgba: tuple[float, float, float, float]
    radius: float = 0.075  # rim radius (bowl, cup); half the length for a fork
    height: float = 0.06
    wall: float = 0.004
    base_ratio: float = 0.55  # bowl: base radius / rim radius
    mass: float = 0.25
    dirt: str | None = None  # "ketchup" or "mustard"
    dirt_count: int = 6
    symmetry: str = "z"  # "z" (revolved about its z axis) or "none"

    @property
    def prompt(self) -> str:
        return f"a {self.color} {self.kind}"


DISHES: dict[str, DishSpec] = {
    # Seen: the demonstration's dishes.
    "blue_bowl": DishSpec("bowl", "blue", (0.10, 0.30, 0.85, 1), dirt="ketchup"),
    "yellow_cup": DishSpec("cup", "yellow", (0.95, 0.85, 0.15, 1), radius=0.04, height=0.095,
                           mass=0.2, dirt="ketchup", dirt_count=4, symmetry="none"),
    "orange_fork": DishSpec("fork", "orange", (0.95, 0.45, 0.05, 1), radius=0.095,
                            height=0.012, mass=0.04, dirt="ketchup", dirt_count=3,
                            symmetry="none"),
    # Unseen: other sizes, shapes and colours.
    "pink_bowl": DishSpec("bowl", "pink", (0.95, 0.55, 0.70, 1), radius=0.07, height=0.055,
                          mass=0.22, dirt="ketchup"),
    "red_bowl": DishSpec("bowl", "red", (0.80, 0.10, 0.12, 1), radius=0.085, height=0.07,
                         base_ratio=0.5, mass=0.32, dirt="mustard"),
    "white_cup": DishSpec("cup", "white", (0.93, 0.93, 0.90, 1), radius=0.045, height=0.085,
                          mass=0.24, dirt="ketchup", dirt_count=4, symmetry="none"),
    "purple_fork": DishSpec("fork", "purple", (0.55, 0.25, 0.70, 1), radius=0.09,
                            height=0.01, mass=0.035, dirt="mustard", dirt_count=3,
                            symmetry="none"),
}
SEEN = ("blue_bowl", "yellow_cup", "orange_fork")
UNSEEN = ("pink_bowl", "red_bowl", "white_cup", "purple_fork")


def profile_mesh(spec: DishSpec) -> trimesh.Trimesh:
    """The dish's solid as a mesh in its own frame O."""
    if spec.kind == "fork":
        return trimesh.util.concatenate([
            trimesh.creation.box(size, transform=trimesh.transformations.translation_matrix(c))
            for c, size in fork_boxes(spec)
        ])
    r_top, h, t = spec.radius, spec.height, spec.wall
    r_base = base_radius(spec)
    profile = [(0, 0), (r_base, 0), (r_top, h), (r_top - t, h), (r_base - t, t), (0, t)]
    mesh = trimesh.creation.revolve(np.array(profile, float), sections=48)
    if spec.kind == "cup":
        handle = [
            trimesh.creation.box(size, transform=trimesh.transformations.translation_matrix(c))
            for c, size in cup_handle_boxes(spec)
        ]
        mesh = trimesh.util.concatenate([mesh, *handle])
    return mesh


def cup_handle_boxes(spec: DishSpec):
    r, h = spec.radius, spec.height
    out = 0.03
    return [
        ((r + out / 2, 0, 0.8 * h), (out, 0.012, 0.008)),
        ((r + out / 2, 0, 0.25 * h), (out, 0.012, 0.008)),
        ((r + out - 0.004, 0, 0.525 * h), (0.008, 0.012, 0.55 * h + 0.008)),
    ]


def fork_boxes(spec: DishSpec):
    """(centre, size) of the fork's parts: a flat handle along x, a neck and four tines."""
    half = spec.radius
    th = spec.height / 3
    z = th / 2
    parts = [((-half * 0.35, 0, z), (half * 1.3, 0.016, th)),
             ((half * 0.4, 0, z), (half * 0.2, 0.022, th))]
    for i in range(4):
        y = (i - 1.5) * 0.0065
        parts.append(((half * 0.75, y, z), (half * 0.5, 0.0035, th)))
    return parts


def fork_half_width(spec: DishSpec) -> float:
    """Half the fork's widest extent across its length (the tines or the neck), m."""
    return max(abs(c[1]) + size[1] / 2 for c, size in fork_boxes(spec))


def _collision_boxes(spec: DishSpec):
    """(xyz, rpy, size) of the collision boxes in O."""
    if spec.kind == "fork":
        return [(c, (0, 0, 0), s) for c, s in fork_boxes(spec)]
    r_top, h = spec.radius, spec.height
    r_base = base_radius(spec)
    t = max(spec.wall, 0.006)
    n = 18
    slope = math.atan2(r_top - r_base, h)
    length = math.hypot(r_top - r_base, h)
    r_mid = (r_top + r_base) / 2 - t / 2
    width = 2 * math.pi * (r_top - t / 2) / n * 1.08
    boxes = []
    for i in range(n):
        phi = 2 * math.pi * i / n
        # Roll-pitch-yaw with R = Rz(phi) Ry(slope): the box's z runs up the wall.
        boxes.append(((r_mid * math.cos(phi), r_mid * math.sin(phi), h / 2), (0, slope, phi),
                      (t, width, length)))
    side = r_base * math.sqrt(2) * 0.98
    boxes.append(((0, 0, t / 2), (0, 0, 0), (side, side, t)))
    boxes.append(((0, 0, t / 2), (0, 0, math.pi / 4), (side, side, t)))
    if spec.kind == "cup":
        boxes += [(c, (0, 0, 0), s) for c, s in cup_handle_boxes(spec)]
    return boxes


def dirt_points(spec: DishSpec, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Dirt spots on the surface that food touches: the inner wall of a bowl or cup, the top
    of a fork's tines. Positions and outward (food-side) normals in O."""
    if spec.dirt is None:
        return np.zeros((0, 3)), np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    points, normals = [], []
    if spec.kind == "fork":
        tines = fork_boxes(spec)[2:]
        for _ in range(spec.dirt_count):
            (cx, cy, cz), (lx, _, lz) = tines[rng.integers(len(tines))]
            points.append((cx + rng.uniform(-0.4, 0.4) * lx, cy, cz + lz / 2 + 0.0005))
            normals.append((0.0, 0.0, 1.0))
        return np.array(points), np.array(normals)
    for _ in range(spec.dirt_count):
        phi = rng.uniform(0, 2 * math.pi)
        point, normal = inner_wall(spec, phi, rng.uniform(*DIRT_BAND))
        points.append(point)
        normals.append(normal)
    return np.array(points), np.array(normals)


def base_radius(spec: DishSpec) -> float:
    """The outer radius of a bowl's or cup's base (a cup's wall is nearly upright)."""
    return spec.radius * (spec.base_ratio if spec.kind == "bowl" else 0.95)


def inner_wall(spec: DishSpec, phi: float, s: float) -> tuple[np.ndarray, np.ndarray]:
    """The point of a bowl's or cup's inner wall at angle `phi` about its axis and fraction
    `s` of the way up, just above the surface, and the wall's normal there (inward and up,
    the side food is on). In O."""
    r_top, h, t = spec.radius, spec.height, spec.wall
    r_base = base_radius(spec)
    slope = math.atan2(r_top - r_base, h)
    z = t + s * (h - t)
    r = (r_base - t) + s * (r_top - r_base) - 0.0005
    return (np.array([r * math.cos(phi), r * math.sin(phi), z]),
            np.array([-math.cos(phi) * math.cos(slope), -math.sin(phi) * math.cos(slope),
                      math.sin(slope)]))


def bowl_capacity(spec: DishSpec) -> float:
    """Volume of water (m^3) an upright bowl or cup holds when full to 80 % of its height."""
    if spec.kind == "fork":
        return 0.0
    r_base = base_radius(spec) - spec.wall
    r_top = spec.radius - spec.wall
    h = 0.8 * (spec.height - spec.wall)
    r_fill = r_base + 0.8 * (r_top - r_base)
    return math.pi * h / 3 * (r_base**2 + r_base * r_fill + r_fill**2)


def dish_sdf(name: str, spec: DishSpec) -> str:
    """The SDF of one dish as a free body named `{name}` in model `{name}`."""
    mesh = profile_mesh(spec)
    obj = write_mesh(f"dish-{spec.kind}", mesh.vertices, mesh.faces)
    # Inertia about the centre of mass, from the solid scaled to the dish's mass.
    mesh.density = spec.mass / mesh.volume
    com = mesh.center_mass
    inertia = mesh.moment_inertia
    collisions = "".join(
        box(f"wall{i}", xyz, size, rpy=rpy, visual=False, mu=1.0)
        for i, (xyz, rpy, size) in enumerate(_collision_boxes(spec))
    )
    return f"""<?xml version="1.0"?>
<sdf version="1.9" xmlns:drake="http://drake.mit.edu">
<model name="{name}">
  <link name="{name}">
    <inertial><pose>{fmt(com)} 0 0 0</pose><mass>{spec.mass}</mass><inertia>
      <ixx>{inertia[0, 0]:.6g}</ixx><iyy>{inertia[1, 1]:.6g}</iyy><izz>{inertia[2, 2]:.6g}</izz>
      <ixy>{inertia[0, 1]:.6g}</ixy><ixz>{inertia[0, 2]:.6g}</ixz><iyz>{inertia[1, 2]:.6g}</iyz>
    </inertia></inertial>
    {mesh_visual("body", obj, spec.rgba)}
    {collisions}
  </link>
</model>
</sdf>
"""


def get_dish(key: str) -> DishSpec:
    """The catalogue entry `key`; a ValueError lists the valid keys."""
    try:
        return DISHES[key]
    except KeyError:
        raise ValueError(f"unknown dish {key!r}; valid: {', '.join(sorted(DISHES))}") from None

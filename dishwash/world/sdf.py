"""Small helpers that write SDF elements for the procedurally built models."""

from __future__ import annotations

from pathlib import Path


def fmt(values) -> str:
    """Space-separated numbers, as SDF wants them."""
    return " ".join(f"{float(x):.6g}" for x in values)


def surface(mu: float = 0.8) -> str:
    """Drake proximity properties with a friction coefficient."""
    return (f"<drake:proximity_properties><drake:mu_dynamic>{mu:.3g}</drake:mu_dynamic>"
            f"<drake:mu_static>{mu:.3g}</drake:mu_static></drake:proximity_properties>")


def _pose(xyz, rpy) -> str:
    return f"<pose>{fmt(xyz)} {fmt(rpy)}</pose>"


def geometry(name: str, shape: str, xyz, rpy, rgba=None, collide: bool = True,
             visual: bool = True, mu: float = 0.8) -> str:
    """A visual and (optionally) a collision element for one shape given as SDF text, e.g.
    `<box><size>1 1 1</size></box>`."""
    out = ""
    if visual:
        material = f"<material><diffuse>{fmt(rgba)}</diffuse></material>" if rgba else ""
        out += (f'<visual name="{name}_v">{_pose(xyz, rpy)}<geometry>{shape}</geometry>'
                f"{material}</visual>")
    if collide:
        out += (f'<collision name="{name}_c">{_pose(xyz, rpy)}<geometry>{shape}</geometry>'
                f"{surface(mu)}</collision>")
    return out


def box(name, xyz, size, rgba=None, rpy=(0, 0, 0), **kw) -> str:
    return geometry(name, f"<box><size>{fmt(size)}</size></box>", xyz, rpy, rgba, **kw)


def cylinder(name, xyz, radius, length, rgba=None, rpy=(0, 0, 0), **kw) -> str:
    shape = f"<cylinder><radius>{radius:.6g}</radius><length>{length:.6g}</length></cylinder>"
    return geometry(name, shape, xyz, rpy, rgba, **kw)


def mesh_visual(name: str, path: Path, rgba=None, xyz=(0, 0, 0), rpy=(0, 0, 0)) -> str:
    """A visual from a mesh file (a texture in its MTL shows when rgba is None)."""
    shape = f"<mesh><uri>file://{path}</uri></mesh>"
    return geometry(name, shape, xyz, rpy, rgba, collide=False)


def inertial(mass: float, ixx: float, iyy: float, izz: float, xyz=(0, 0, 0)) -> str:
    return (f"<inertial>{_pose(xyz, (0, 0, 0))}<mass>{mass:.6g}</mass><inertia>"
            f"<ixx>{ixx:.6g}</ixx><iyy>{iyy:.6g}</iyy><izz>{izz:.6g}</izz>"
            "<ixy>0</ixy><ixz>0</ixz><iyz>0</iyz></inertia></inertial>")

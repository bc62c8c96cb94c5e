"""Generated mesh and texture files, cached on disk by content.

Kitchens and dishes are built from parameters; their meshes (OBJ + MTL + PNG texture) are
written once into a cache folder keyed by a hash of what they contain, so two runs with the
same parameters share the files and a changed parameter never reuses a stale one.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import cv2
import numpy as np
import trimesh

from dishwash.fileio import atomic_write


def cache_dir() -> Path:
    """$DISHWASH_CACHE, else ~/.cache/dishwash."""
    root = os.environ.get("DISHWASH_CACHE") or Path.home() / ".cache" / "dishwash"
    path = Path(root) / "assets"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _obj_text(vertices, faces, uv, mtl_name: str | None) -> str:
    normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
    lines = []
    if mtl_name:
        lines += [f"mtllib {mtl_name}.mtl", f"usemtl {mtl_name}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in normals]
    if uv is not None:
        lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv]
        lines += ["f " + " ".join(f"{i + 1}/{i + 1}/{i + 1}" for i in face) for face in faces]
    else:
        lines += ["f " + " ".join(f"{i + 1}//{i + 1}" for i in face) for face in faces]
    return "\n".join(lines) + "\n"


def write_mesh(
    stem: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray | None = None,
    texture: np.ndarray | None = None,
) -> Path:
    """Writes an OBJ (with an MTL and PNG texture when `texture`, an RGB uint8 image, is
    given) into the cache and returns its path. The name carries a hash of the content."""
    digest = hashlib.sha1()
    for array in (vertices, faces, uv, texture):
        if array is not None:
            digest.update(np.ascontiguousarray(array).tobytes())
    name = f"{stem}-{digest.hexdigest()[:12]}"
    obj = cache_dir() / f"{name}.obj"
    if obj.exists():
        return obj
    if texture is not None:
        if uv is None:
            raise ValueError(f"{stem}: a texture needs uv coordinates")
        ok, png = cv2.imencode(".png", cv2.cvtColor(texture, cv2.COLOR_RGB2BGR))
        if not ok:
            raise ValueError(f"{stem}: cannot encode its texture")
        atomic_write(cache_dir() / f"{name}.png", png.tobytes())
        mtl = f"newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {name}.png\n"
        atomic_write(cache_dir() / f"{name}.mtl", mtl.encode())
    text = _obj_text(vertices, faces, uv, name if texture is not None else None)
    atomic_write(obj, text.encode())
    return obj


def box_mesh(center, size):
    """A box's 24 vertices, 12 triangles and uvs that span each face once (Drake's VTK clamps
    texture coordinates to [0, 1], so repeats belong in the texture image itself)."""
    c = np.asarray(center, float)
    h = np.asarray(size, float) / 2
    verts, faces, uvs = [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u_ax, v_ax = [a for a in range(3) if a != axis]
            corners = []
            for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[axis] = sign * h[axis]
                p[u_ax] = du * h[u_ax]
                p[v_ax] = dv * h[v_ax]
                corners.append(c + p)
            base = len(verts)
            verts += corners
            uvs += [((du + 1) / 2, (dv + 1) / 2)
                    for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            tri = [(0, 1, 2), (0, 2, 3)] if sign > 0 else [(0, 2, 1), (0, 3, 2)]
            if axis == 1:  # keep outward winding for the y faces
                tri = [(a, c_, b) for a, b, c_ in tri]
            faces += [(base + a, base + b, base + c_) for a, b, c_ in tri]
    return np.array(verts), np.array(faces), np.array(uvs)


def texture_image(pattern: str, rgb, repeats=(1, 1), seed: int = 0) -> np.ndarray:
    """A procedural texture: 'speckle' (laminate), 'wood' (grain) or 'tiles' (grout lines),
    one 128-pixel tile repeated (across, down)."""
    size = 128
    rng = np.random.default_rng(seed)
    base = np.asarray(rgb, float)[None, None, :] * 255.0
    img = np.repeat(np.repeat(base, size, 0), size, 1)
    if pattern == "speckle":
        img += rng.normal(0, 12, (size, size, 1))
    elif pattern == "wood":
        y = np.arange(size)[:, None]
        x = np.arange(size)[None, :]
        grain = np.sin(2 * np.pi * (y / 23.0 + 0.15 * np.sin(2 * np.pi * x / 97.0)))
        img += (18 * grain)[..., None] + rng.normal(0, 4, (size, size, 1))
    elif pattern == "tiles":
        img += rng.normal(0, 4, (size, size, 1))
        grout = np.zeros((size, size), bool)
        step = size // 4
        for offset in range(2):
            grout[offset::step, :] = True
            grout[:, offset::step] = True
        img[grout] = 0.55 * img[grout]
    else:
        raise ValueError(f"unknown texture pattern {pattern!r}; valid: speckle, wood, tiles")
    tile = np.clip(img, 0, 255).astype(np.uint8)
    return np.tile(tile, (max(1, round(repeats[1])), max(1, round(repeats[0])), 1))

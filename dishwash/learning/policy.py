"""The policy file (paper step h): primitives with their learned parameters, and the models
they refer to, in a directory beside `policy.json`.

Schema (version 1)::

    {"schema": "dishwash-policy", "version": 1, "task": str,
     "objects": {name: {"prompt": str, "model": {"sdf": str, "visual": str,
                                                  "parts": [str]}, "symmetry": "z" | "none",
                       "X_WO_model": 4x4}},
     "environment": {"sdf": str, "visual": str, "parts": [str], "cloud": str},
     "primitives": [{"type": "make_contact" | "maintain_contact" | "break_contact",
                     "object": str, "start": float, "end": float,
                     "parameters": {...}}],
     "provenance": {...}}

Model paths are relative to the policy directory. The environment's `cloud` (a PLY of the
environment model's points, what the executor finds a set-down's support by) is optional:
policies learned before it have none. `load_policy` validates every field and
names the one that is wrong; `write_policy` writes into a temporary directory and renames it
into place, so a failed run leaves no half-written policy.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from dishwash.fileio import publish_dir, staging_dir

SCHEMA = "dishwash-policy"
VERSION = 1
TYPES = ("make_contact", "maintain_contact", "break_contact")
SYMMETRIES = ("z", "none")


class PolicyError(ValueError):
    """A policy that fails validation; the message names the file and the field."""


def _require(d: dict, key: str, kind, where: str):
    if not isinstance(d, dict) or key not in d:
        raise PolicyError(f"{where}: missing field '{key}'")
    value = d[key]
    if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
        names = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise PolicyError(f"{where}: field '{key}' must be {names}, got {type(value).__name__}")
    return value


def _check_model(model, root: Path, where: str) -> None:
    for key in ("sdf", "visual"):
        rel = _require(model, key, str, where)
        if not (root / rel).is_file():
            raise PolicyError(f"{where}: field '{key}': {root / rel} does not exist")
    for i, rel in enumerate(_require(model, "parts", list, where)):
        if not isinstance(rel, str) or not (root / rel).is_file():
            raise PolicyError(f"{where}: field 'parts[{i}]': {root / str(rel)} does not exist")


def _check_pose(value, where: str, key: str) -> None:
    """A 4x4 rigid transform (nested lists of numbers, the rotation orthonormal)."""
    try:
        X = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        X = None
    if X is None or X.shape != (4, 4) or not np.all(np.isfinite(X)):
        raise PolicyError(f"{where}: field '{key}' must be a 4x4 matrix of numbers")
    R = X[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0 or \
            not np.allclose(X[3], [0, 0, 0, 1]):
        raise PolicyError(f"{where}: field '{key}' is not a rigid transform")


def validate(policy: dict, root: Path, path: str = "policy.json") -> dict:
    """Checks a policy dict (whose model paths are relative to `root`)."""
    if not isinstance(policy, dict):
        raise PolicyError(f"{path}: not a JSON object")
    if policy.get("schema") != SCHEMA:
        raise PolicyError(f"{path}: field 'schema' must be {SCHEMA!r}")
    if _require(policy, "version", int, path) > VERSION:
        raise PolicyError(f"{path}: field 'version' {policy['version']} is newer than {VERSION}")
    _require(policy, "task", str, path)
    objects = _require(policy, "objects", dict, path)
    for name, obj in objects.items():
        where = f"{path}: objects.{name}"
        _require(obj, "prompt", str, where)
        _check_model(_require(obj, "model", dict, where), root, f"{where}.model")
        if _require(obj, "symmetry", str, where) not in SYMMETRIES:
            raise PolicyError(f"{where}: field 'symmetry' must be one of {SYMMETRIES}")
        _check_pose(_require(obj, "X_WO_model", list, where), where, "X_WO_model")
    env = _require(policy, "environment", dict, path)
    _check_model(env, root, f"{path}: environment")
    if "cloud" in env and not (isinstance(env["cloud"], str) and (root / env["cloud"]).is_file()):
        raise PolicyError(f"{path}: environment: field 'cloud': {root / str(env['cloud'])} "
                          "does not exist")
    for i, p in enumerate(_require(policy, "primitives", list, path)):
        where = f"{path}: primitives[{i}]"
        if _require(p, "type", str, where) not in TYPES:
            raise PolicyError(f"{where}: field 'type' must be one of {', '.join(TYPES)}")
        if _require(p, "object", str, where) not in objects:
            raise PolicyError(f"{where}: field 'object' {p['object']!r} is not in 'objects'")
        start = _require(p, "start", (int, float), where)
        if _require(p, "end", (int, float), where) < start:
            raise PolicyError(f"{where}: field 'end' is before 'start'")
        _require(p, "parameters", dict, where)
    return policy


def load_policy(path) -> tuple[dict, Path]:
    """The validated policy and its directory (`path` is the directory or its policy.json)."""
    path = Path(path)
    file = path / "policy.json" if path.is_dir() else path
    if not file.is_file():
        raise PolicyError(f"{file}: missing")
    try:
        policy = json.loads(file.read_text())
    except json.JSONDecodeError as e:
        raise PolicyError(f"{file}: not valid JSON ({e})") from None
    return validate(policy, file.parent, str(file)), file.parent


class PolicyWriter:
    """Collects a policy's files in a temporary directory beside `out`; `commit` validates
    and renames it into place. Used as a context manager, an error leaves nothing behind."""

    def __init__(self, out, overwrite: bool = False):
        self.out = Path(out)
        self.root = staging_dir(self.out, overwrite)

    def commit(self, policy: dict) -> Path:
        policy = {"schema": SCHEMA, "version": VERSION, **policy}
        validate(policy, self.root, str(self.out / "policy.json"))
        (self.root / "policy.json").write_text(json.dumps(policy, indent=1))
        return publish_dir(self.root, self.out)

    def __enter__(self):
        return self

    def __exit__(self, kind, value, tb):
        if self.root.exists():
            shutil.rmtree(self.root, ignore_errors=True)
        return False

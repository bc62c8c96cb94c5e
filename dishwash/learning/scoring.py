"""Scores a learned policy against a synthetic recording's `ground_truth/`.

- `sequence_match`: the same primitive types, objects and order.
- `boundary_error_s`: the mean |dt| of the primitives' starts and ends (matched in order).
- `pose_add_s_median_m`, `pose_add_s_p95_m`: ADD-S of the dish's estimated poses over every
  tracked frame, on the true dish's surface. The model is reconstructed, so its frame O is
  not the dish's frame D; O is tied to D once, where the model was built (X_OD from the
  true pose then), and every later estimate is scored through that fixed X_OD.
- `contact_location_error_m`: for each make-contact, the distance from each true touch point
  (`ground_truth/contacts.json`) to the nearest learned contact location, both in the
  object's true frame (for an object symmetric about z, in radius and height: the angle
  about the axis is not defined); the mean and the largest.
- a contact timeline plot (PNG), like the paper's Fig. 4 top row: for each pair, the
  estimated contact intervals over the true ones, with the primitive boundaries.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform

from dishwash.learning.pipeline import TRACK_FILE
from dishwash.learning.policy import PolicyError, load_policy
from dishwash.learning.primitives import boundary_error
from dishwash.vision.pose import add_s
from dishwash.world.dishes import get_dish, profile_mesh

KITCHEN_PARTS = ("counter", "sink", "faucet", "outlet", "rack")  # all 'environment'


def _truth(root: Path, name: str):
    path = root / "ground_truth" / name
    if not path.is_file():
        raise ValueError(f"{path}: missing (score-learning needs a synthetic recording's "
                         "ground truth)")
    return json.loads(path.read_text())


def _X(m) -> RigidTransform:
    return RigidTransform(np.asarray(m, float))


def true_contacts(frames: list[dict], pairs: list[tuple[str, str]]) -> dict:
    """{pair: bool array over the frames} from the ground truth's per-frame contact lists
    (kitchen parts count as 'environment')."""
    out = {p: np.zeros(len(frames), bool) for p in pairs}
    for i, f in enumerate(frames):
        names = set()
        for a, b in f["contacts"]:
            a = "environment" if a in KITCHEN_PARTS else a
            b = "environment" if b in KITCHEN_PARTS else b
            names.add((a, b))
            names.add((b, a))
        for p in pairs:
            out[p][i] = p in names
    return out


def _add_s_series(track: dict, frames: list[dict], dish: str, key: str, X_WO_model) -> list:
    """ADD-S of every tracked estimate of the dish."""
    points = np.asarray(profile_mesh(get_dish(key)).sample(2000, seed=0))
    poses = track["poses"].get(dish)
    if not poses or not poses["t"]:
        return []
    times = np.array([f["t"] for f in frames])
    first = int(np.argmin(np.abs(times - poses["t"][0])))
    X_OD = _X(X_WO_model).inverse().multiply(_X(frames[first]["objects"][dish]))
    out = []
    for t, X_WO in zip(poses["t"], poses["X_WO"], strict=True):
        i = int(np.argmin(np.abs(times - t)))
        X_est = _X(X_WO).multiply(X_OD)
        out.append(add_s(points, X_est, _X(frames[i]["objects"][dish])))
    return out


def _radius_height(p_D: np.ndarray) -> np.ndarray:
    return np.column_stack([np.linalg.norm(p_D[:, :2], axis=1), p_D[:, 2]])


def _location_errors(policy: dict, truth: list[dict]) -> list[float]:
    """Per true touch point, the distance to the nearest learned location (m)."""
    makes = [p for p in policy["primitives"] if p["type"] == "make_contact"]
    # Where each object's true frame D was when its model was built: an object does not
    # move before it is first touched, so its first touch's pose.
    X_WD_model = {}
    for true in truth:
        X_WD_model.setdefault(true["object"], _X(true["X_WO"]))
    errors = []
    for learned, true in zip(makes, truth, strict=False):
        if learned["object"] != true["object"] or not true["locations_O"]:
            continue
        found = np.asarray(learned["parameters"].get("contact_locations_O", []),
                           float).reshape(-1, 3)
        if len(found) == 0:
            errors += [np.inf] * len(true["locations_O"])
            continue
        # Learned locations are in the model frame O; the truth in the body frame D.
        X_WO_model = _X(policy["objects"][true["object"]]["X_WO_model"])
        X_DO = X_WD_model[true["object"]].inverse().multiply(X_WO_model)
        found_D = X_DO.multiply(found.T).T
        true_D = np.asarray(true["locations_O"], float)
        if policy["objects"][true["object"]]["symmetry"] == "z":
            # No angle about the axis is defined (nor learned): compare radius and height.
            found_D, true_D = _radius_height(found_D), _radius_height(true_D)
        for p in true_D:
            errors.append(float(np.min(np.linalg.norm(found_D - p, axis=1))))
    return errors


def timeline_plot(path: Path, track: dict, frames: list[dict], policy: dict,
                  truth_prims: list[dict]) -> Path:
    """The contact timeline (estimated over true) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_est = np.asarray(track["contacts"]["t"])
    pairs = [tuple(k.split("|")) for k in track["contacts"]["pairs"]]
    t_true = np.array([f["t"] for f in frames])
    true = true_contacts(frames, pairs)
    fig, ax = plt.subplots(figsize=(12, 0.6 * len(pairs) + 1.6))
    for row, pair in enumerate(pairs):
        est = np.asarray(track["contacts"]["pairs"]["|".join(pair)], bool)
        for states, times, y, color in ((true[pair], t_true, row + 0.18, "0.6"),
                                        (est, t_est, row - 0.18, "tab:blue")):
            dt = np.median(np.diff(times)) if len(times) > 1 else 0.1
            on = times[states]
            ax.broken_barh([(t, dt) for t in on], (y - 0.15, 0.3), color=color)
    for p in truth_prims:
        ax.axvline(p["start"], color="0.75", lw=0.8, ls=":")
    for p in policy["primitives"]:
        ax.axvline(p["start"], color="tab:red", lw=0.8, alpha=0.6)
    ax.set_yticks(range(len(pairs)), [f"{a} – {b}" for a, b in pairs])
    ax.set_xlabel("time (s)")
    ax.set_title("contacts: estimated (blue) over true (grey); primitive starts: learned "
                 "(red), true (dotted)", fontsize=9)
    ax.set_ylim(-0.6, len(pairs) - 0.4)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def score_learning(*, policy_path, recording, plot: Path | None = None) -> dict:
    """The scores of a policy learned from `recording` (a synthetic one)."""
    policy, policy_dir = load_policy(policy_path)
    root = Path(recording)
    prims = _truth(root, "primitives.json")
    frames = _truth(root, "frames.json")
    scenario = _truth(root, "scenario.json")
    track_path = policy_dir / TRACK_FILE
    if not track_path.is_file():
        raise PolicyError(f"{track_path}: missing (written by dishwash learn beside the policy)")
    track = json.loads(track_path.read_text())
    found = policy["primitives"]
    match = [(p["type"], p["object"]) for p in found] == [(p["type"], p["object"])
                                                          for p in prims]
    dish, key = scenario["dish"]["name"], scenario["dish"]["key"]
    adds = _add_s_series(track, frames, dish, key, policy["objects"][dish]["X_WO_model"]) \
        if dish in policy["objects"] else []
    contacts_truth = root / "ground_truth" / "contacts.json"
    loc = _location_errors(policy, json.loads(contacts_truth.read_text())) \
        if contacts_truth.is_file() else []
    result = {
        "sequence_match": match,
        "primitives_found": len(found), "primitives_true": len(prims),
        "boundary_error_s": boundary_error(found, prims) if match else None,
        "boundary_error_max_s": max(abs(a[k] - b[k]) for a, b in zip(found, prims, strict=True)
                                    for k in ("start", "end")) if match else None,
        "pose_add_s_median_m": float(np.median(adds)) if adds else None,
        "pose_add_s_p95_m": float(np.percentile(adds, 95)) if adds else None,
        "pose_frames": len(adds),
        "contact_location_error_m": float(np.mean(loc)) if loc else None,
        "contact_location_error_max_m": float(np.max(loc)) if loc else None,
        "oracle": policy["provenance"].get("oracle"),
        "segmenter": policy["provenance"].get("segmenter"),
    }
    if plot is not None:
        plot = Path(plot)
        plot.parent.mkdir(parents=True, exist_ok=True)
        result["plot"] = str(timeline_plot(plot, track, frames, policy, prims))
    return result

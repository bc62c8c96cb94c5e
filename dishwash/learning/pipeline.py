"""Learning from one demonstration: a recording in, a policy directory out.

The learning Diagram plays the recording back through the vision and learning systems::

    RecordingPlayer -> Segmenter -> ObjectClouds -> IcpPoseEstimator
                  \\-> PointCloudFusion -> ModelBuilder -/   ContactClassifier -> PrimitiveSequencer

The ModelBuilder builds the model clouds over the empty-scene frames (the environment, and
each object while nothing hides it); pose estimation and contact detection start on the
next frame. `learn` steps the Diagram frame by frame, keeps the pose trajectories and each
frame's clouds (once the contacts are known, each held dish is tracked again with the hand
holding it, `held`), builds the meshes (Poisson + CoACD) in a worker process meanwhile,
and writes the policy: the primitives with their learned parameters (contact locations in
the object frame, object poses and contact sets at every contact change, relative to what
the object touches, the final pose at break contact), atomically with the models.
"""

from __future__ import annotations

import json
import multiprocessing
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from dishwash.fileio import atomic_write
from dishwash.learning.contacts import ContactClassifier, single_linkage
from dishwash.learning.held import track_held
from dishwash.learning.policy import PolicyWriter
from dishwash.learning.primitives import Primitive, PrimitiveSequencer
from dishwash.learning.waypoints import waypoints
from dishwash.recording.reader import Recording, open_recording
from dishwash.vision.fusion import Cloud, PointCloudFusion, Workspace
from dishwash.vision.models import Model, ModelBuilder, ModelFiles, build_meshes
from dishwash.vision.object_clouds import ObjectClouds
from dishwash.vision.player import RecordingPlayer
from dishwash.vision.pose import IcpPoseEstimator
from dishwash.vision.segmentation import SegmenterSystem, color_word, make_segmenter

FIXTURES = ("lever", "outlet")  # kitchen parts in the prompts: the hand or a dish touch them
REQUIRED = ("hand", "lever", "outlet")
SYMMETRIC_WORDS = ("bowl",)  # a bowl is symmetric about its z axis
# px: each object's masked depth is averaged over this window (vision.object_clouds); the
# hand keeps the raw depth of its thin parts, which the average leaves out: a fingertip on
# the lever is two or three pixels wide in some views.
SMOOTH = 5


class LearningError(ValueError):
    """The recording cannot be learned from; the message says what is missing."""


@dataclass
class Learned:
    policy_dir: Path
    policy: dict
    fitness: dict[str, float]  # median ICP fitness per object
    seconds: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict:
        return {"policy": str(self.policy_dir),
                "primitives": [f"{p['type']} {p['object']} {p['start']:.2f}-{p['end']:.2f} s"
                               for p in self.policy["primitives"]],
                "pose_fitness": {o: round(f, 3) for o, f in self.fitness.items()},
                "seconds": {k: round(v, 2) for k, v in self.seconds.items()}}


def symmetry(prompt: str) -> str:
    """"z" for an object symmetric about its z axis (a bowl), else "none"."""
    return "z" if any(w in prompt for w in SYMMETRIC_WORDS) else "none"


def mask_keys(prompts: dict[str, str], oracle: bool) -> dict[str, str]:
    """Which objects share a mask: by colour word for the colour segmenter, none for others."""
    if oracle:
        return {o: o for o in prompts}
    return {o: color_word(p) or o for o, p in prompts.items()}


def contact_pairs(prompts: dict[str, str]) -> list[tuple[str, str]]:
    """The hand with every object; each dish with the water and the environment."""
    dishes = [o for o in prompts if o not in (*FIXTURES, "hand")]
    pairs = [(o, "hand") for o in prompts if o not in ("hand", "outlet")]
    return pairs + [(d, "water") for d in dishes] + [(d, "environment") for d in dishes]


def learning_diagram(rec: Recording, segmenter, prompts: dict[str, str], period: float,
                     stride: int = 1, workspace: Workspace | None = None,
                     object_window: float = 0.3):
    """The Diagram that plays `rec` back through the vision and learning systems, and its
    systems by name. The environment is modelled from the empty-scene frames, the objects
    from those and the next `object_window` seconds (before the hand reaches them)."""
    workspace = workspace or Workspace()
    empty_until = (rec.meta.empty_frames[1] - 1) / rec.meta.fps
    objects_until = empty_until + max(object_window, period)
    builder = DiagramBuilder()
    player = builder.AddNamedSystem("recording", RecordingPlayer(rec))
    seg = builder.AddNamedSystem("segmenter", SegmenterSystem(
        segmenter, rec.camera_names, prompts))
    clouds = builder.AddNamedSystem("object_clouds", ObjectClouds(
        rec.cameras, mask_keys(prompts, segmenter.is_oracle), period, workspace,
        stride=stride, anchors={"lever": "outlet"},
        smooth={o: SMOOTH for o in prompts}, thin_objects=("hand",)))
    fusion = builder.AddNamedSystem("fusion", PointCloudFusion(
        rec.cameras, workspace, voxel=0.01, stride=2))
    models = builder.AddNamedSystem("models", ModelBuilder(
        [o for o in prompts if o != "hand"], empty_until, objects_until, period))
    poses = builder.AddNamedSystem("poses", IcpPoseEstimator(None, period, skip=("outlet",)))
    contacts = builder.AddNamedSystem("contacts", ContactClassifier(contact_pairs(prompts),
                                                                    period))
    sequencer = builder.AddNamedSystem("primitives", PrimitiveSequencer(
        start=rec.meta.empty_frames[1] / rec.meta.fps))
    for c in rec.camera_names:
        builder.Connect(player.GetOutputPort(f"{c}.rgb_image"), seg.GetInputPort(f"{c}.rgb_image"))
        builder.Connect(player.GetOutputPort(f"{c}.rgb_image"),
                        fusion.GetInputPort(f"{c}.rgb_image"))
        for sink in (clouds, fusion):
            builder.Connect(player.GetOutputPort(f"{c}.depth_image"),
                            sink.GetInputPort(f"{c}.depth_image"))
    builder.Connect(player.GetOutputPort("frame_index"), seg.GetInputPort("frame_index"))
    builder.Connect(seg.GetOutputPort("masks"), clouds.GetInputPort("masks"))
    builder.Connect(fusion.GetOutputPort("cloud"), models.GetInputPort("cloud"))
    for sink in (models, poses, contacts):
        builder.Connect(clouds.get_output_port(), sink.GetInputPort("object_clouds"))
    for sink in (poses, contacts):
        builder.Connect(models.get_output_port(), sink.GetInputPort("models"))
    builder.Connect(poses.get_output_port(), contacts.GetInputPort("poses"))
    builder.Connect(contacts.get_output_port(), sequencer.get_input_port())
    diagram = builder.Build()
    diagram.set_name("learning")
    return diagram, {"recording": player, "segmenter": seg, "clouds": clouds, "models": models,
                     "poses": poses, "contacts": contacts, "primitives": sequencer}


def _matrix(X: RigidTransform) -> list:
    return X.GetAsMatrix4().round(5).tolist()


class _Trajectory:
    """An object's estimated poses over time (sample and hold)."""

    def __init__(self, first: RigidTransform):
        self.times, self.poses = [], []
        self._first = first

    def add(self, t: float, X: RigidTransform) -> None:
        self.times.append(t)
        self.poses.append(X)

    def at(self, t: float) -> RigidTransform:
        if not self.times or t < self.times[0]:
            return self._first
        return self.poses[int(np.searchsorted(self.times, t + 1e-9)) - 1]


def _set_down(p: Primitive) -> float | None:
    """When a held object is set down on a support for the last time while still held:
    the last contact made with the environment during the maintained contact, if no break
    of it follows."""
    spans = _spans(p.events, "environment", np.inf)
    return spans[-1][0] if spans and spans[-1][1] == np.inf else None


def _follow_the_hand(trajectories: dict[str, _Trajectory], primitives: list[Primitive],
                     models: dict[str, Model], seen: dict[float, dict[str, Cloud]]) -> None:
    """Each dish's poses over each maintained hand contact tracked again with the hand
    holding it (`held.track_held`); from where the hand lets go until it takes the dish
    again, the dish stays where it was left. `seen` is each frame's clouds."""
    for k, p in enumerate(primitives):
        if p.type != "maintain_contact" or p.object in FIXTURES or p.object not in trajectories:
            continue
        tr, model = trajectories[p.object], models[p.object].cloud
        t = np.asarray(tr.times)
        again = [q.start for q in primitives[k + 1:]
                 if q.object == p.object and q.type == "maintain_contact"]
        during = np.flatnonzero((t >= p.start - 1e-9) & (t <= p.end + 1e-9))
        after = np.flatnonzero((t > p.end + 1e-9) & (t < (again[0] if again else np.inf)))
        if len(during) == 0:
            continue
        down = _set_down(p)
        poses = track_held(model, list(t[during]),
                           [seen[t[i]].get(p.object, Cloud()) for i in during],
                           [seen[t[i]].get("hand", Cloud()) for i in during],
                           tr.at(p.start), [tr.poses[i] for i in during],
                           None if down is None else int(np.searchsorted(t[during], down)))
        poses += [poses[-1]] * len(after)
        for i, X in zip(np.concatenate([during, after]), poses, strict=True):
            tr.poses[i] = X


def _contact_set(contacts: dict, obj: str, t: float) -> list[str]:
    """What `obj` touches at time t (from the classified timeline)."""
    i = int(np.clip(np.searchsorted(contacts["times"], t + 1e-9) - 1, 0,
                    len(contacts["times"]) - 1))
    return sorted(b if a == obj else a for (a, b), s in contacts["pairs"].items()
                  if obj in (a, b) and s[i])


def contact_locations_over(contacts: dict, obj: str, start: float, end: float,
                           support: float = 0.3, cluster: float = 0.015) -> np.ndarray:
    """Where the hand holds `obj` (object frame) over a maintained contact: the per-frame
    contact locations from `start` to `end`, clustered, keeping the clusters seen in at
    least `support` of the frames (a held object's contact stays put in its own frame; the
    frames just before the touch, when the fingers hover close, fall away)."""
    history = contacts.get("locations", {}).get((obj, "hand"))
    if not history:
        return np.zeros((0, 3))
    t = np.asarray(contacts["times"])
    frames = [(k, h) for k, h in enumerate(history) if start - 1e-9 <= t[k] <= end + 1e-9]
    points = [(k, p) for k, h in frames for p in h]
    if not points:
        return np.zeros((0, 3))
    xyz = np.array([p for _, p in points])
    labels = single_linkage(xyz, cluster)
    out = []
    for label in np.unique(labels):
        members = labels == label
        seen = {points[i][0] for i in np.flatnonzero(members)}
        if len(seen) >= support * len(frames):
            out.append(np.median(xyz[members], axis=0))
    return np.array(out).reshape(-1, 3)


def parameters(p: Primitive, traj: _Trajectory, references: dict[str, RigidTransform],
               contacts: dict, maintain: Primitive | None = None,
               symmetric: bool = False) -> dict:
    """The learned parameters of one primitive: the object's pose at its start and end, the
    contact set there; for make contact the contact locations (object frame); for maintain
    contact the pose relative to what the object touches at each contact change and the
    timed key poses of its trajectory (`waypoints`); for break contact the final pose. A
    make contact's locations are learned over the `maintain` primitive that follows it."""
    X_start, X_end = traj.at(p.start), traj.at(p.end)
    out = {"X_WO_start": _matrix(X_start), "X_WO_end": _matrix(X_end),
           "contact_set_start": _contact_set(contacts, p.object, p.start),
           "contact_set_end": _contact_set(contacts, p.object, p.end)}
    if p.type == "make_contact":
        span = (maintain.start, maintain.end) if maintain is not None else (p.end, p.end)
        out["contact_locations_O"] = contact_locations_over(
            contacts, p.object, *span).round(4).tolist()
    if p.type == "maintain_contact":
        events = []
        for e in p.events:
            X = traj.at(e["time"])
            ref = references.get(e["with"], RigidTransform())
            events.append({**e, "X_WO": _matrix(X), "reference": e["with"],
                           "X_RO": _matrix(ref.inverse().multiply(X)),
                           "contact_set": _contact_set(contacts, p.object, e["time"])})
        out["events"] = events
        out["waypoints"] = [{"time": round(t, 4), "X_WO": _matrix(X)} for t, X in waypoints(
            traj.times, traj.poses, p.start, p.end, symmetric=symmetric,
            in_water=_spans(p.events, "water", p.end))]
    if p.type == "break_contact":
        out["final_pose_W"] = _matrix(X_start)
    return out


def _spans(events: list[dict], other: str, end: float) -> list[tuple[float, float]]:
    """(from, to) of each stretch the object touched `other`, by the contact events (a
    contact still on at the end lasts to `end`)."""
    spans, since = [], None
    for e in sorted((e for e in events if e["with"] == other), key=lambda e: e["time"]):
        if e["contact"] and since is None:
            since = e["time"]
        elif not e["contact"] and since is not None:
            spans.append((since, e["time"]))
            since = None
    return spans + ([(since, end)] if since is not None else [])


TRACK_FILE = "track.json"  # beside policy.json: what was estimated at every frame
ENVIRONMENT_CLOUD = "environment.ply"  # beside policy.json: the environment model's points


def _json_array(a, decimals: int) -> list:
    """A float array as nested lists, NaN (unknown) as null."""
    a = np.round(np.asarray(a, float), decimals)
    return np.where(np.isfinite(a), a, None).tolist()


def _write_track(path: Path, trajectories: dict[str, _Trajectory], contacts: dict,
                 fitness: dict[str, list[float]]) -> None:
    """The pose of each object and the contact timeline at every frame, for scoring and
    plots (the executor needs only policy.json)."""
    atomic_write(path, json.dumps({
        "poses": {o: {"t": [round(t, 5) for t in tr.times],
                      "X_WO": [_matrix(X) for X in tr.poses], "fitness": fitness.get(o, [])}
                  for o, tr in trajectories.items()},
        "contacts": {"t": _json_array(contacts["times"], 5),
                     "pairs": {f"{a}|{b}": s.astype(int).tolist()
                               for (a, b), s in contacts["pairs"].items()},
                     "distances": {f"{a}|{b}": _json_array(d, 4)
                                   for (a, b), d in contacts["distances"].items()},
                     "hand": _json_array(contacts["hand"], 4)}}))


def _check_prompts(rec: Recording, seg, prompts: dict[str, str]) -> None:
    """Fails before anything is written if a prompt is missing or the segmenter cannot
    serve it (segments the first frame of the first camera with every prompt)."""
    for needed in REQUIRED:
        if needed not in prompts:
            raise LearningError(f"{rec.root / 'meta.json'}: field 'prompts' has no "
                                f"{needed!r} (the learning needs {', '.join(REQUIRED)})")
    if len(prompts) == len(REQUIRED):
        raise LearningError(f"{rec.root / 'meta.json'}: field 'prompts' names no object "
                            "besides the hand, the lever and the outlet")
    cam = rec.camera_names[0]
    rgb = rec.read_rgb(cam, 0)
    for obj, prompt in prompts.items():
        try:
            seg.segment(rgb, prompt, camera=cam, frame=0)
        except ValueError as e:
            raise LearningError(f"{rec.root / 'meta.json'}: prompts.{obj}: {e}") from None


def _mesh_job(model: Model, out: Path) -> tuple[ModelFiles, float]:
    t = time.perf_counter()
    return build_meshes(model, out), time.perf_counter() - t


@contextmanager
def _worker():
    """One worker process for the meshes. Spawned, not forked: this process holds Drake's
    and Open3D's threads. On the way out, pending jobs are cancelled and a running one is
    waited for, so nothing writes into the policy's staging folder after it is removed."""
    executor = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
    try:
        yield executor
    finally:
        executor.shutdown(wait=True, cancel_futures=True)


def learn(*, recording, out, segmenter: str = "color", gsam_weights=None, frame_step: int = 1,
          stride: int | None = None, overwrite: bool = False,
          progress: Callable[[int, int], None] | None = None) -> Learned:
    """Learns `recording` (a path) into the policy directory `out`; nothing is left at `out`
    if it fails. `stride` deprojects every n-th pixel (default: enough for about 320 pixels
    across, finer than the 4 mm voxels the clouds are reduced to at the cameras' range)."""
    t0 = time.perf_counter()
    rec = open_recording(recording)
    prompts = dict(rec.meta.prompts)
    seg = make_segmenter(segmenter, recording_root=rec.root, gsam_weights=gsam_weights)
    _check_prompts(rec, seg, prompts)
    start, stop = rec.meta.empty_frames
    if stop <= start:
        raise LearningError(f"{rec.root / 'meta.json'}: field 'empty_frames' is empty: the "
                            "models need frames of the scene without the hand")
    if stop >= rec.meta.frame_count:
        raise LearningError(f"{rec.root}: no frames after the empty scene (frames "
                            f"{start}..{stop - 1} of {rec.meta.frame_count})")
    if stride is None:
        stride = max(1, rec.cameras[0].width // 320)
    seconds: dict[str, float] = {}
    period = frame_step / rec.meta.fps
    diagram, systems = learning_diagram(rec, seg, prompts, period, stride)
    context = diagram.CreateDefaultContext()
    simulator = Simulator(diagram, context)
    sys_ctx = {n: s.GetMyContextFromRoot(context) for n, s in systems.items()}
    frames = list(range(0, rec.meta.frame_count, frame_step))
    # Spawned, not forked: this process holds Drake's and Open3D's threads.
    with PolicyWriter(out, overwrite=overwrite) as writer, _worker() as executor:
        jobs, models, trajectories = {}, {}, {}
        seen: dict[float, dict[str, Cloud]] = {}  # each tracked frame's clouds
        fitness: dict[str, list[float]] = {}
        t = time.perf_counter()
        for n, i in enumerate(frames):
            time_i = i / rec.meta.fps
            simulator.AdvanceTo(time_i + 1e-6)
            if not models:
                models = systems["models"].get_output_port().Eval(sys_ctx["models"])
                if models:
                    missing = systems["models"].missing(sys_ctx["models"])
                    if missing:
                        raise LearningError(
                            f"{rec.root}: {', '.join(f'{o} ({prompts[o]!r})' for o in missing)}"
                            " not seen whole (apart from the hand) in the first "
                            f"{time_i:.2f} s: no model can be built")
                    jobs = {name: executor.submit(_mesh_job, m, writer.root)
                            for name, m in models.items()}
                    trajectories = {o: _Trajectory(m.X_WO) for o, m in models.items()
                                    if not m.static and o not in ("outlet",)}
                    seconds["models"] = time.perf_counter() - t
                    t = time.perf_counter()
            else:
                for o, est in systems["poses"].estimates(sys_ctx["poses"]).items():
                    trajectories[o].add(time_i, est.X_WO)
                    fitness.setdefault(o, []).append(est.fitness)
                seen[time_i] = dict(systems["clouds"].get_output_port().Eval(sys_ctx["clouds"]))
            if progress:
                progress(n + 1, len(frames))
        if not models:
            raise LearningError(f"{rec.root}: the recording ends ({rec.meta.duration_s:.2f} s) "
                                "before the objects' models are built")
        seconds["tracking"] = time.perf_counter() - t
        t = time.perf_counter()
        contacts = systems["contacts"].get_output_port().Eval(sys_ctx["contacts"])
        primitives = systems["primitives"].get_output_port().Eval(sys_ctx["primitives"])
        if not primitives:
            raise LearningError(f"{rec.root}: the hand touches nothing: no primitive found")
        _follow_the_hand(trajectories, primitives, models, seen)
        references = {"water": models["outlet"].X_WO, "outlet": models["outlet"].X_WO,
                      "environment": RigidTransform()}
        policy_prims = [{**p.to_json(), "parameters": parameters(
            p, trajectories[p.object], references, contacts,
            primitives[k + 1] if k + 1 < len(primitives) else None,
            symmetric=symmetry(prompts[p.object]) == "z")}
            for k, p in enumerate(primitives)]
        files = {name: job.result() for name, job in jobs.items()}
        seconds["meshes_wait"] = time.perf_counter() - t
        seconds["meshes_worker"] = sum(s for _, s in files.values())

        def entry(name: str) -> dict:
            f = files[name][0]
            return {"sdf": f.sdf.name, "visual": f.visual.name,
                    "parts": [q.name for q in f.parts]}

        _write_track(writer.root / TRACK_FILE, trajectories, contacts, fitness)
        # the environment model's points: what a dish is set down on is found in another
        # scene by them (`vision.support`; the Poisson surface fattens the rack's rails)
        o3d.io.write_point_cloud(str(writer.root / ENVIRONMENT_CLOUD),
                                 models["environment"].cloud.to_open3d(), write_ascii=False)
        policy = {
            "task": rec.meta.source or "demonstration",
            "objects": {o: {"prompt": prompts[o], "model": entry(o),
                            "symmetry": symmetry(prompts[o]),
                            "X_WO_model": _matrix(models[o].X_WO)}
                        for o in models if not models[o].static},
            "environment": {**entry("environment"), "cloud": ENVIRONMENT_CLOUD},
            "primitives": policy_prims,
            "provenance": {"recording": str(rec.root), "segmenter": seg.name,
                           "oracle": seg.is_oracle, "frame_step": frame_step,
                           "stride": stride},
        }
        path = writer.commit(policy)
    seconds["total"] = time.perf_counter() - t0
    return Learned(path, policy, {o: float(np.median(f)) for o, f in fitness.items()}, seconds)

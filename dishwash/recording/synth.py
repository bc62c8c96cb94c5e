"""The demonstration synthesizer: a scripted human demonstration, rendered by the station's
cameras, written as a recording with its ground truth kept apart in `ground_truth/`.

The recording starts with about a second of the empty kitchen (no dish, no hand), then the
task (`script.build_script`). Sensor noise follows the scenario's noise profile; the
calibration written beside the frames carries that profile's calibration error, the true one
is in `ground_truth/calibration.json`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from dishwash.config import DishPlacement, Scenario
from dishwash.recording.format import CameraInfo, RecordingMeta
from dishwash.recording.noise import calibrated, get_profile, noisy_depth, noisy_rgb
from dishwash.recording.script import TASKS, build_script
from dishwash.recording.writer import RecordingWriter, write_json, write_png
from dishwash.world.demo_scene import DemoScene
from dishwash.world.dishes import SEEN, get_dish

log = logging.getLogger(__name__)
LEVER_PROMPT = "the blue faucet lever"
OUTLET_PROMPT = "the green water outlet"
HAND_PROMPT = "a human hand"
RENDER_BLOCK = 8  # frames handed to the two rendering processes at a time
PARALLEL_PIXELS = 50e6  # frames x cameras x pixels from which a second process renders


def demo_scenario(scenario: Scenario, task: str, *, cameras: int | None = None,
                  width: int | None = None, height: int | None = None,
                  fps: float | None = None, noise: str | None = None,
                  seed: int | None = None) -> Scenario:
    """The scenario with one dish for `task` (the scenario's own dish of that kind, else the
    seen one at its first dish's place) and the command line's camera and noise choices."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid: {', '.join(TASKS)}")
    kind = TASKS[task]
    dish = next((d for d in scenario.dishes if get_dish(d.dish).kind == kind), None)
    if dish is None:
        if not scenario.dishes:
            raise ValueError("the scenario has no dish placement to put the dish at")
        first = scenario.dishes[0]
        key = next(k for k in SEEN if get_dish(k).kind == kind)
        # A cup's handle faces the person; a fork lies along the counter's edge.
        yaw = {"cup": 180.0, "fork": 90.0}.get(kind, first.rpy_deg[2])
        dish = DishPlacement(name=kind, dish=key, xyz=list(first.xyz),
                             rpy_deg=[0.0, 0.0, yaw])
    rig = dataclasses.replace(
        scenario.cameras, count=cameras or scenario.cameras.count,
        width=width or scenario.cameras.width, height=height or scenario.cameras.height,
        fps=fps or scenario.cameras.fps)
    get_profile(noise or scenario.noise)
    return dataclasses.replace(scenario, dishes=[dish], cameras=rig, noise=noise or scenario.noise,
                               random_seed=scenario.random_seed if seed is None else seed)


def _camera_infos(scene: DemoScene) -> list[CameraInfo]:
    return [CameraInfo(c.name, c.width, c.height, c.K, c.X_WC, c.depth_unit)
            for c in scene.camera_calibration()]


def _pose(X) -> list | None:
    return None if X is None else np.round(X.GetAsMatrix4(), 7).tolist()


def _set_scene(scene: DemoScene, context, state) -> None:
    """Puts the hand, the dishes and the lever where the script's state has them."""
    scene.set_hand(context, state.X_WH, state.grip)
    for name, X in state.dishes.items():
        scene.set_dish(context, name, X)
    scene.set_lever(context, state.lever)


def contact_truth(scene: DemoScene, script, cluster: float = 0.02) -> list[dict]:
    """For each make-contact primitive of the script, where the hand touches the object when
    it makes contact: the centres of the clusters of touch points, in the object's frame
    (a dish's body frame; the lever's body frame)."""
    from scipy.cluster.hierarchy import fcluster, linkage

    context = scene.CreateDefaultContext()
    out = []
    for prim in script.primitives:
        if prim["type"] != "make_contact":
            continue
        t = prim["end"] + 1e-3
        _set_scene(scene, context, script.state(t))
        p_W = scene.touch_points(context, prim["object"], "hand", distance=0.01)
        if len(p_W) > 1:
            labels = fcluster(linkage(p_W, "single"), cluster, "distance")
            p_W = np.array([p_W[labels == k].mean(axis=0) for k in np.unique(labels)])
        X_WO = scene.body_pose(context, prim["object"])
        out.append({"object": prim["object"], "time": prim["end"],
                    "X_WO": _pose(X_WO),
                    "locations_O": np.round(X_WO.inverse().multiply(p_W.T).T, 5).tolist()})
    return out


class _Renderer:
    """A second process that renders frames of the same scene, so that the demonstration
    renders on two cores (rendering is most of its time, and Drake's render holds the GIL).
    Spawned, not forked: this process holds Drake's and VTK's threads. Each job is a list of
    (script state, wash state): the dirt and the water depend on every frame before, so this
    process steps them and the other only sets them."""

    _scene: DemoScene | None = None
    _context = None

    def __init__(self, scenario: Scenario):
        from pydrake.common.yaml import yaml_dump_typed

        self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_Renderer._start,
                                         initargs=(yaml_dump_typed(scenario),))

    @staticmethod
    def _start(scenario_yaml: str) -> None:
        from pydrake.common.yaml import yaml_load_typed

        scene = DemoScene(yaml_load_typed(schema=Scenario, data=scenario_yaml))
        # A scene's first context renders a few pixels differently from the ones made after
        # it (camera0's view of the lab's rack: 8 pixels, by up to 40 of 255), and
        # `synthesize_demo` renders from its second (`build_script` makes the first): so
        # does this process.
        scene.CreateDefaultContext()
        _Renderer._scene, _Renderer._context = scene, scene.CreateDefaultContext()

    @staticmethod
    def _render(shown: list) -> list[dict]:
        return [_render_frame(_Renderer._scene, _Renderer._context, state, wash)
                for state, wash in shown]

    def submit(self, shown: list):
        return self._pool.submit(_Renderer._render, shown)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _render_frame(scene: DemoScene, context, state, wash) -> dict:
    """{camera: (rgb, depth, label)} of one frame (`DemoScene.render`), clean."""
    _set_scene(scene, context, state)
    scene.set_wash(context, wash)
    return {name: scene.render(context, name) for name in scene.camera_names}


def two_processes(scenario: Scenario, frames: int) -> bool:
    """Whether the demonstration is worth a second rendering process: one takes about 10 s
    to start, so small demonstrations (the tests') render in this one alone."""
    rig = scenario.cameras
    return (os.cpu_count() or 1) > 1 and frames * rig.count * rig.width * rig.height \
        >= PARALLEL_PIXELS


def synthesize_demo(*, scenario: Scenario, task: str, out: Path,
                    progress: Callable[[int, int], None] | None = None,
                    overwrite: bool = False, parallel: bool | None = None) -> Path:
    """Renders the demonstration of `task` in `scenario` (see `demo_scenario`) to `out`.
    `parallel`: render every other frame in a second process (`_Renderer`; None: when
    `two_processes` says so). The recording is the same either way: the noise is drawn here,
    frame by frame, in order."""
    scene = DemoScene(scenario)
    script = build_script(scene, task, np.random.default_rng(scenario.random_seed))
    fps = scenario.cameras.fps
    frames = math.ceil(script.duration * fps)
    profile = get_profile(scenario.noise)
    noise_rng = np.random.default_rng([scenario.random_seed, 1])
    truth = _camera_infos(scene)
    reported = [calibrated(c, noise_rng, profile) for c in truth]
    (dish, spec), = scene.dishes.items()
    labels = scene.labels()
    context = scene.CreateDefaultContext()
    names = scene.camera_names
    per_frame = []
    parallel = two_processes(scenario, frames) if parallel is None else parallel
    with RecordingWriter(Path(out), truth, overwrite=overwrite) as writer, \
            contextlib.closing(_Renderer(scenario)) if parallel \
            else contextlib.nullcontext() as renderer:
        gt = writer.root / "ground_truth"
        for name in names:
            (gt / "labels" / name).mkdir(parents=True)
        for first in range(0, frames, RENDER_BLOCK):
            block = range(first, min(first + RENDER_BLOCK, frames))
            shown = []
            for i in block:
                t = i / fps
                state = script.state(t)
                _set_scene(scene, context, state)
                wash = scene.wash(context, 1.0 / fps)
                shown.append((state, wash))
                per_frame.append({
                    "t": round(t, 6), "hand": _pose(state.X_WH),
                    "objects": {n: _pose(X) for n, X in state.dishes.items()},
                    "lever": round(state.lever, 6), "water_on": scene.water_running(context),
                    "dirt_left": {n: int((~w.washed).sum()) for n, w in wash.dishes.items()},
                    "water_m3": {n: w.water for n, w in wash.dishes.items()},
                    "contacts": sorted(list(p) for p in scene.contacts(context)),
                })
            theirs = renderer.submit(shown[1::2]) if renderer else None
            mine = [_render_frame(scene, context, *s) for s in (shown[0::2] if renderer
                                                                else shown)]
            scene.set_wash(context, shown[-1][1])  # the next frame's wash goes on from here
            rendered = mine
            if theirs is not None:
                rendered = [None] * len(shown)
                rendered[0::2], rendered[1::2] = mine, theirs.result()
            for i, views in zip(block, rendered, strict=True):
                images = {}
                for name in names:
                    rgb, depth, label = views[name]
                    images[name] = (noisy_rgb(rgb, noise_rng, profile),
                                    noisy_depth(depth, rgb, noise_rng, profile))
                    write_png(gt / "labels" / name / f"{i:06d}.png", label.astype(np.uint16))
                writer.frame(images)
                if progress:
                    progress(i + 1, frames)
        write_json(gt / "frames.json", per_frame)
        write_json(gt / "primitives.json", script.primitives)
        write_json(gt / "contacts.json", contact_truth(scene, script))
        write_json(gt / "script.json", [{"name": s.name, "start": round(s.start, 6),
                                         "duration": round(s.duration, 6)}
                                        for s in script.segments])
        write_json(gt / "calibration.json", {"cameras": [c.to_json() for c in truth]})
        write_json(gt / "labels.json", {str(k): v for k, v in sorted(labels.items())})
        write_json(gt / "scenario.json", {"task": task, "kitchen": scenario.kitchen,
                                          "dish": {"name": dish, "key": next(
                                              d.dish for d in scenario.dishes)},
                                          "noise": scenario.noise,
                                          "seed": scenario.random_seed})
        empty = min(frames, math.ceil(script.empty_until * fps - 1e-9))
        meta = RecordingMeta(
            fps, frames, [round(i / fps, 6) for i in range(frames)],
            {dish: spec.prompt, "lever": LEVER_PROMPT, "outlet": OUTLET_PROMPT,
             "hand": HAND_PROMPT}, (0, empty),
            f"dishwash synthetic demonstration: {task} in the {scenario.kitchen} kitchen")
        path = writer.finish(meta, reported)
    log.info("wrote %s: %d frames x %d cameras", path, frames, len(names))
    return path

"""One trial of a learned policy in a scenario: the scene (the scenario with its dishes
swapped for seen or unseen ones of the same kind and, for a non-zero seed, their placement
and the faucet lever jittered) and `run_trial`, which executes the policy there
(`dishwash.manipulation.run.run`) and returns the result as JSON.

Seed variation: with a seed S != 0, each dish moves by up to ±2 cm in x and y and turns by
up to ±15° about its vertical axis, and the lever starts up to ±0.03 rad from the scenario's
angle (within its joint range), all drawn from `numpy.random.default_rng(S)`. A jittered dish
stays on the counter and clear of the sink's opening and the rack (a draw that is not is
halved until it is, and dropped after three halvings), so seeds 1..10 are ten different
scenes and seed 0 is the scenario as written.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dishwash.config import Scenario, ScenarioError, load_scenario
from dishwash.fileio import publish_file
from dishwash.learning.policy import PolicyError, load_policy
from dishwash.recording.script import TASKS
from dishwash.recording.synth import demo_scenario
from dishwash.vision.segmentation import SegmenterError
from dishwash.world.dishes import SEEN, UNSEEN, DishSpec, get_dish
from dishwash.world.kitchens import KITCHENS, KitchenSpec

log = logging.getLogger(__name__)

DISH_SETS = {"seen": SEEN, "unseen": UNSEEN}
JITTER_XY = 0.02  # m, each of x and y
JITTER_YAW_DEG = 15.0
JITTER_LEVER = 0.03  # rad
CLEARANCE = 0.01  # m a jittered dish keeps from the sink's opening and from the rack
CUP_HANDLE = 0.03  # m the handle reaches beyond a cup's rim (dishes.cup_handle_boxes)


def failed_result(step: str, message: str) -> dict:
    """The result of a trial that could not start: nothing succeeded, failure kind "other"."""
    from dishwash.manipulation.progress import Failure
    from dishwash.manipulation.run import RunResult
    from dishwash.world.tasks import COLUMNS

    return RunResult({c: False for c in COLUMNS}, Failure("other", step, message).to_json(),
                     0, {"total": 0}, [], {}, 0.0).to_json()


class TrialError(ValueError):
    """A trial that cannot start (a bad policy, scenario or prompt). The message names the
    file and the field; `result` is the trial's result all the same (see `failed_result`)."""

    def __init__(self, step: str, message: str):
        super().__init__(message)
        self.step = step
        self.result = failed_result(step, message)


def counterpart(key: str, which: str) -> str:
    """The first dish of the `which` set ("seen" or "unseen") of the same kind as dish `key`,
    or `key` itself when it is in that set already (blue_bowl -> pink_bowl for "unseen")."""
    if which not in DISH_SETS:
        raise ValueError(f"unknown dish set {which!r}; valid: {', '.join(DISH_SETS)}")
    kind = get_dish(key).kind
    if key in DISH_SETS[which]:
        return key
    for other in DISH_SETS[which]:
        if get_dish(other).kind == kind:
            return other
    raise ValueError(f"no {which} dish of kind {kind!r} (for {key!r})")


def swap_dishes(scenario: Scenario, which: str) -> Scenario:
    """The scenario with each dish replaced by its `which` counterpart, at the same place."""
    dishes = [dataclasses.replace(d, dish=counterpart(d.dish, which)) for d in scenario.dishes]
    return dataclasses.replace(scenario, dishes=dishes)


def dish_prompts(scenario: Scenario) -> dict[str, str]:
    """{placement name: the dish's prompt}, e.g. {"bowl": "a pink bowl"}."""
    return {d.name: get_dish(d.dish).prompt for d in scenario.dishes}


def _footprint(spec: DishSpec) -> float:
    """The radius (m) of a circle about the dish's base centre that covers it from above."""
    return spec.radius + (CUP_HANDLE if spec.kind == "cup" else 0.0)


def _rect_distance(p, center, size) -> float:
    """Distance (m) from a point to an axis-aligned rectangle (0 inside it)."""
    d = np.abs(np.asarray(p, float) - center) - np.asarray(size, float) / 2
    return float(np.linalg.norm(np.maximum(d, 0.0)))


def fits(kitchen: KitchenSpec, spec: DishSpec, xy) -> bool:
    """Whether the dish at `xy` stands on the counter, clear of the sink and the rack."""
    r = _footprint(spec)
    x, y = xy
    on_counter = r <= x <= kitchen.counter_depth - r and abs(y) <= kitchen.counter_width / 2 - r
    return (on_counter
            and _rect_distance(xy, kitchen.sink_center, kitchen.sink_size) >= r + CLEARANCE
            and _rect_distance(xy, kitchen.rack_center, kitchen.rack_size) >= r + CLEARANCE)


def jitter(scenario: Scenario, seed: int) -> Scenario:
    """The scenario with its dishes' placement and the lever's angle varied by `seed` (see the
    module docstring); seed 0 returns it unchanged."""
    if seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    if seed == 0:
        return scenario
    rng = np.random.default_rng(seed)
    kitchen = KITCHENS[scenario.kitchen]
    dishes = []
    for d in scenario.dishes:
        delta = rng.uniform(-JITTER_XY, JITTER_XY, 2)
        yaw = rng.uniform(-JITTER_YAW_DEG, JITTER_YAW_DEG)
        spec, xy = get_dish(d.dish), np.asarray(d.xyz[:2], float)
        for _ in range(3):
            if fits(kitchen, spec, xy + delta):
                break
            delta = delta / 2
        else:
            if not fits(kitchen, spec, xy + delta):
                delta = np.zeros(2)
        xyz = [*(round(float(v), 4) for v in xy + delta), *d.xyz[2:]]
        rpy = [*d.rpy_deg[:2], round(float(d.rpy_deg[2] + yaw), 2)]
        dishes.append(dataclasses.replace(d, xyz=xyz, rpy_deg=rpy))
    lo, hi = kitchen.lever_range
    lever = float(np.clip(scenario.lever_angle + rng.uniform(-JITTER_LEVER, JITTER_LEVER),
                          lo, hi))
    return dataclasses.replace(scenario, dishes=dishes, lever_angle=round(lever, 4))


def _overrides(seed: int | None, cameras: int | None, width: int | None,
               height: int | None) -> str | None:
    """The inline YAML override for load_scenario, e.g. "{random_seed: 3, cameras: {...}}"."""
    parts = [] if seed is None else [f"random_seed: {seed}"]
    rig = [f"{k}: {v}" for k, v in (("count", cameras), ("width", width), ("height", height))
           if v is not None]
    if rig:
        parts.append(f"cameras: {{{', '.join(rig)}}}")
    return f"{{{', '.join(parts)}}}" if parts else None


def trial_scenario(scenario, *, dishes: str | None = None, seed: int | None = None,
                   cameras: int | None = None, width: int | None = None,
                   height: int | None = None, task: str | None = None) -> Scenario:
    """The scene of one trial: `scenario` (a shipped name or a file) with the command line's
    seed and cameras, with the dish of `task` (e.g. wash_cup: the scenario's cup, else the
    seen cup at its first dish's place), its dishes swapped for the `dishes` set ("seen",
    "unseen" or None to keep them), jittered by the seed."""
    loaded = load_scenario(scenario, _overrides(seed, cameras, width, height))
    if task is not None:
        loaded = demo_scenario(loaded, task)
    if dishes is not None:
        loaded = swap_dishes(loaded, dishes)
    return jitter(loaded, seed or 0)


def describe(scenario: Scenario) -> dict:
    """What a result says of its scene."""
    return {"kitchen": scenario.kitchen, "lever_angle": scenario.lever_angle,
            "random_seed": scenario.random_seed,
            "cameras": dataclasses.asdict(scenario.cameras),
            "dishes": [dataclasses.asdict(d) for d in scenario.dishes]}


def trial_prompts(policy: dict, scenario: Scenario, given: dict[str, str] | None) -> dict:
    """The prompts the robot is given: each policy object that is a dish placement of the
    scene gets that dish's prompt ("a pink bowl"), then the `given` ones (--prompt) win.
    A given name that is not one of the policy's objects is a PolicyError."""
    from dishwash.manipulation.run import prompts_for

    prompts = {n: p for n, p in dish_prompts(scenario).items() if n in policy["objects"]}
    prompts.update(given or {})
    prompts_for(policy, prompts)  # a name the policy does not have is a PolicyError
    return prompts


def run_trial(*, policy, scenario, dishes: str | None = None, seed: int | None = None,
              segmenter: str = "color", prompts: dict[str, str] | None = None,
              cameras: int | None = None, width: int | None = None, height: int | None = None,
              html: Path | None = None, time_limit: float | None = None,
              wall_limit: float | None = None,
              progress: Callable[[float, float, str], None] | None = None) -> dict:
    """Runs `policy` (its directory or policy.json) once in the trial's scene (see
    `trial_scenario`) and returns the RunResult's JSON with the scene and the prompts used.
    A policy, scenario or prompt that cannot be used raises TrialError (with its `result`);
    whatever goes wrong once the robot runs is in the result's `failure`. `progress` gets
    (simulated time, time limit, what the executor does)."""
    from dishwash.manipulation.run import TIME_LIMIT, run

    time_limit = TIME_LIMIT if time_limit is None else time_limit
    try:
        policy_dict, _ = load_policy(policy)
    except PolicyError as e:
        raise TrialError("load policy", str(e)) from None
    try:
        task = next((t for t in TASKS if t in str(policy_dict.get("task", ""))), None)
        scene = trial_scenario(scenario, dishes=dishes, seed=seed, cameras=cameras,
                               width=width, height=height, task=task)
    except ValueError as e:  # ScenarioError, or a bad seed or dish set
        raise TrialError("load scenario", str(e)) from None
    try:
        used = trial_prompts(policy_dict, scene, prompts)
    except PolicyError as e:
        raise TrialError("prompts", str(e)) from None
    log.info("trial: %s kitchen, %s, lever %.3f rad, seed %d; prompts %s", scene.kitchen,
             ", ".join(f"{d.name} {d.dish} at {d.xyz} yaw {d.rpy_deg[2]:g} deg"
                       for d in scene.dishes), scene.lever_angle, scene.random_seed, used)

    def report(t: float, status) -> None:
        progress(t, time_limit, f"{status.phase} {status.request.label}")

    tmp = None
    if html is not None:
        html = Path(html)
        html.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=html.parent, prefix=f".{html.name}.tmp-")
        os.close(fd)
    try:
        result = run(policy=policy, scenario=scene, segmenter=segmenter, prompts=used,
                     seed=scene.random_seed, html=None if tmp is None else Path(tmp),
                     time_limit=time_limit, wall_limit=wall_limit,
                     progress=report if progress else None)
        if tmp is not None:
            publish_file(Path(tmp), html)
    except (PolicyError, SegmenterError, ScenarioError) as e:
        raise TrialError("build", str(e)) from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
    if progress:
        progress(result.sim_time, result.sim_time, "finished")
    out = result.to_json()
    out["scene"] = describe(scene)
    out["prompts"] = used
    if html is not None:
        out["html"] = str(html)
    return out

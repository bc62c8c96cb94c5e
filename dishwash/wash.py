"""`dishwash wash`: the whole method in one job.

1. Synthesize the lab's `wash_bowl` demonstration (`recording.synth`), cached.
2. Learn a policy from it (`learning.pipeline.learn`), cached, and score it against the
   recording's ground truth (`learning.scoring.score_learning`, which draws the contact
   timeline).
3. Run the policy once in the home kitchen with the unseen pink bowl ("a pink bowl")
   (`trial.run_trial`, which calls `manipulation.run.run`), with a Meshcat replay.
4. Write the report folder: `report.json`, `success.md`, `timeline.png`, `replay.html`,
   through a staging folder renamed into place.

The cache (`cache_root()`: $DISHWASH_CACHE, else ~/.cache/dishwash) keeps the demonstration
under `demos/` and the policy under `policies/`, each named by a hash of the parameters it
was made with (and the package version), so a second run reuses them and a changed
parameter never picks up a stale one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from dishwash import __version__
from dishwash.fileio import atomic_write, publish_dir, staging_dir

log = logging.getLogger(__name__)

TASK = "wash_bowl"
DEMO_KITCHEN = "lab"
RUN_KITCHEN = "home"
# Table I of the paper (FACTS.md), success rates over 5 trials.
PAPER_ROWS = {
    ("S", "S", "S"): {"F-On": 0.9, "F-Off": 0.8, "Pick": 0.8, "Place": 1.0, "Rinse": 0.8,
                      "All": 0.4},
    ("U", "U", "U"): {"F-On": 0.5, "F-Off": 0.5, "Pick": 0.6, "Place": 1.0, "Rinse": 0.6,
                      "All": 0.2},
}
BUDGET = 13.5 * 60  # s: the run stops when the whole job has taken this long (the report
# and the replay still get written, inside the 15 minutes)
REPORT_FILES = ("report.json", "success.md", "timeline.png", "replay.html")


@dataclass(frozen=True)
class WashConfig:
    """What the job is made of. The cameras serve both the demonstration and the run."""

    cameras: int = 8
    width: int = 320
    height: int = 240
    fps: float = 15.0
    noise: str = "realistic"
    demo_seed: int = 1
    segmenter: str = "color"
    frame_step: int = 1
    time_limit: float | None = None  # s of simulated time for the run (None: run's default)


DEFAULT = WashConfig()
# The smallest demonstration the learning tests learn from (tests/test_learning.py): at
# 160 x 120 the green outlet is too few pixels for its model.
QUICK = WashConfig(cameras=4, width=320, height=240, fps=5.0, demo_seed=3, time_limit=5.0)

ProgressFactory = Callable[[str], Callable[..., None]]


def cache_root() -> Path:
    """$DISHWASH_CACHE, else ~/.cache/dishwash (as the generated assets use)."""
    return Path(os.environ.get("DISHWASH_CACHE") or Path.home() / ".cache" / "dishwash")


def _key(params: dict) -> str:
    text = json.dumps({**params, "dishwash": __version__}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def demo_params(config: WashConfig) -> dict:
    return {"task": TASK, "kitchen": DEMO_KITCHEN, "cameras": config.cameras,
            "width": config.width, "height": config.height, "fps": config.fps,
            "noise": config.noise, "seed": config.demo_seed}


def policy_params(config: WashConfig) -> dict:
    return {"demo": demo_params(config), "segmenter": config.segmenter,
            "frame_step": config.frame_step}


def demo_dir(cache: Path, config: WashConfig) -> Path:
    """Where the cache keeps the demonstration for `config`."""
    return Path(cache) / "demos" / f"{TASK}-{_key(demo_params(config))}"


def policy_dir(cache: Path, config: WashConfig) -> Path:
    """Where the cache keeps the policy for `config`."""
    return Path(cache) / "policies" / f"{TASK}-{_key(policy_params(config))}"


MADE_FILE = "synth.json"  # beside meta.json in the cache: how long the synthesis took


def cached_demo(*, cache: Path, config: WashConfig, progress=None) -> tuple[Path, dict]:
    """The demonstration recording for `config`, synthesized unless it is in the cache
    already; and {"seconds", "cached"}."""
    from dishwash.config import load_scenario
    from dishwash.recording.synth import demo_scenario, synthesize_demo

    params = demo_params(config)
    out = demo_dir(cache, config)
    if (out / "meta.json").is_file():
        log.info("demonstration: cached in %s", out)
        made = out / MADE_FILE
        made = json.loads(made.read_text()) if made.is_file() else {}
        return out, {"seconds": 0.0, "cached": True, "path": str(out), **made, **params}
    log.info("demonstration: synthesizing %s in the %s kitchen (%d cameras, %dx%d, %g fps, "
             "%s noise) into %s", TASK, DEMO_KITCHEN, config.cameras, config.width,
             config.height, config.fps, config.noise, out)
    scenario = demo_scenario(load_scenario(DEMO_KITCHEN), TASK, cameras=config.cameras,
                             width=config.width, height=config.height, fps=config.fps,
                             noise=config.noise, seed=config.demo_seed)
    start = time.perf_counter()
    synthesize_demo(scenario=scenario, task=TASK, out=out, progress=progress)
    made = {"synth_seconds": round(time.perf_counter() - start, 1)}
    atomic_write(out / MADE_FILE, json.dumps(made))
    return out, {"seconds": made["synth_seconds"], "cached": False, "path": str(out), **made,
                 **params}


SUMMARY_FILE = "learned.json"  # beside policy.json in the cache: the learning's summary


def cached_policy(*, cache: Path, recording: Path, config: WashConfig,
                  progress=None) -> tuple[Path, dict]:
    """The policy learned from `recording`, learned unless it is in the cache already; and
    the learning's summary with {"seconds" (of this call), "cached"}."""
    from dishwash.learning.pipeline import learn

    out = policy_dir(cache, config)
    if (out / "policy.json").is_file():
        log.info("policy: cached in %s", out)
        summary_path = out / SUMMARY_FILE
        summary = json.loads(summary_path.read_text()) if summary_path.is_file() \
            else {"policy": str(out)}
        return out, {**summary, "cached": True, "learn_seconds": 0.0}
    log.info("policy: learning %s into %s", recording, out)
    start = time.perf_counter()
    learned = learn(recording=recording, out=out, segmenter=config.segmenter,
                    frame_step=config.frame_step, progress=progress)
    summary = learned.summary()
    atomic_write(out / SUMMARY_FILE, json.dumps(summary, indent=1))
    return out, {**summary, "cached": False, "learn_seconds": time.perf_counter() - start}


def success_table(success: dict, condition: tuple[str, str, str], seed: int) -> str:
    """The Markdown table of the run beside the paper's Table I rows."""
    from dishwash.world.tasks import COLUMNS

    head = "| | Obj | Loc | Env | " + " | ".join(COLUMNS) + " |\n"
    head += "|---" * (4 + len(COLUMNS)) + "|\n"
    rows = [f"| this run (1 trial, seed {seed}) | " + " | ".join(condition) + " | "
            + " | ".join(str(int(bool(success[c]))) for c in COLUMNS) + " |"]
    for cond, values in PAPER_ROWS.items():
        which = "row 1" if cond == ("S", "S", "S") else "same condition"
        rows.append(f"| paper, Table I {which} (5 trials) | " + " | ".join(cond) + " | "
                    + " | ".join(f"{values[c]:.1f}" for c in COLUMNS) + " |")
    return ("# dishwash wash: task success\n\n"
            "Obj, Loc, Env: seen (S) or unseen (U) objects, initial locations and environment. "
            "This run: 1 = succeeded, 0 = not; the paper: success rate over 5 trials.\n\n"
            + head + "\n".join(rows) + "\n")


def _prepare_out(out: Path) -> Path:
    """A staging folder for the report; an existing `out` is replaced only when it is a
    report (it has report.json), so a second run refreshes the first."""
    out = Path(out)
    if out.exists() and not (out / "report.json").is_file():
        raise FileExistsError(f"{out}: exists and is not a dishwash wash report (no "
                              "report.json); choose another --out")
    return staging_dir(out, overwrite=True)


def wash(*, out: Path, cache: Path | None = None, seed: int = 0, quick: bool = False,
         progress: ProgressFactory | None = None) -> dict:
    """The whole job (see the module docstring); returns what report.json holds.
    `progress(label)` makes a progress callback for one stage."""
    from dishwash.learning.scoring import score_learning
    from dishwash.trial import run_trial

    t0 = time.perf_counter()
    if seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    config = QUICK if quick else DEFAULT
    cache = Path(cache) if cache else cache_root()
    out = Path(out)
    stage = _prepare_out(out)
    try:
        log.info("[1/4] demonstration")
        demo, demo_info = cached_demo(cache=cache, config=config,
                                      progress=progress("rendering") if progress else None)
        log.info("[2/4] learning")
        policy, learned = cached_policy(cache=cache, recording=demo, config=config,
                                        progress=progress("learning") if progress else None)
        t = time.perf_counter()
        scores = score_learning(policy_path=policy, recording=demo,
                                plot=stage / "timeline.png")
        scores["plot"] = str(out / "timeline.png")
        score_seconds = time.perf_counter() - t
        log.info("[3/4] running the policy in the %s kitchen with the unseen bowl",
                 RUN_KITCHEN)
        t = time.perf_counter()
        result = run_trial(policy=policy, scenario=RUN_KITCHEN, dishes="unseen", seed=seed,
                           segmenter=config.segmenter, cameras=config.cameras,
                           width=config.width, height=config.height,
                           html=stage / "replay.html", time_limit=config.time_limit,
                           wall_limit=max(60.0, BUDGET - (time.perf_counter() - t0)),
                           progress=progress("simulating") if progress else None)
        result["html"] = str(out / "replay.html")
        run_seconds = time.perf_counter() - t
        log.info("[4/4] report")
        report = {
            "out": str(out), "quick": quick, "seed": seed, "config": dataclasses.asdict(config),
            "demo": demo_info, "learning": {**learned, "scores": scores}, "run": result,
            "seconds": {"demo": round(demo_info["seconds"], 1),
                        "learn": round(learned["learn_seconds"], 1),
                        "score": round(score_seconds, 1), "run": round(run_seconds, 1),
                        "total": round(time.perf_counter() - t0, 1)},
            "files": [str(out / f) for f in REPORT_FILES],
        }
        (stage / "success.md").write_text(success_table(result["success"], ("U", "U", "U"),
                                                        seed))
        (stage / "report.json").write_text(json.dumps(report, indent=1))
        publish_dir(stage, out)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    return report

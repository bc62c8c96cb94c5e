"""The `dishwash` command line. It parses arguments and calls keyword-only functions."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

log = logging.getLogger("dishwash")


def _scene(args) -> dict:
    from pydrake.systems.analysis import Simulator

    from dishwash.config import load_scenario
    from dishwash.world.station import hold_still, make_sim_station
    from dishwash.world.views import render_views, write_png

    scenario = load_scenario(args.scenario)
    log.info("building the %s station (%d cameras)", scenario.kitchen, scenario.cameras.count)
    station = make_sim_station(scenario=scenario)
    context = station.CreateDefaultContext()
    hold_still(station, context)
    Simulator(station, context).AdvanceTo(0.3)  # let the dishes settle
    log.info("rendering %d views", len(station.camera_names))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_png(out, render_views(station, context))
    return {"out": str(out), "cameras": station.camera_names, "kitchen": scenario.kitchen}


def _diagrams(args) -> dict:
    from dishwash.diagrams import write_diagrams

    return {"written": [str(p) for p in write_diagrams(Path(args.out))]}


def _bench(args) -> dict:
    from dishwash.bench import bench_learn, bench_station, station_once

    if args.what == "run":
        from dishwash.bench_trials import bench_run, parse_seeds

        if not args.inputs:
            raise ValueError("bench run needs a policy: dishwash bench run POLICY... --seeds 1-10")
        run_args = ["--scenario", args.scenario]
        for flag in ("dishes", "cameras", "width", "height"):
            if getattr(args, flag) is not None:
                run_args += [f"--{flag}", str(getattr(args, flag))]
        return bench_run(policies=args.inputs, seeds=parse_seeds(args.seeds),
                         out=Path(args.out), run_args=run_args, jobs=args.jobs,
                         again=args.again, report=args.report)
    if args.what == "learn":
        if len(args.inputs) != 1:
            raise ValueError("bench learn needs a recording (one): dishwash bench learn REC")
        return bench_learn(recording=args.inputs[0], runs=args.runs, segmenter=args.segmenter,
                           frame_step=args.frame_step, profile=not args.no_profile)
    if args.once:
        return station_once(scenario_name=args.scenario, sim_seconds=args.sim_seconds,
                            frames=args.frames)
    return bench_station(scenario_name=args.scenario, runs=args.runs,
                         sim_seconds=args.sim_seconds, frames=args.frames)


class Progress:
    """A one-line progress bar on stderr (only when it is a terminal, or when asked)."""

    def __init__(self, label: str, force: bool = False):
        self._label, self._start = label, time.perf_counter()
        self._on = force or sys.stderr.isatty()
        self._last = -1.0

    def __call__(self, done: float, total: float, note: str = "") -> None:
        now = time.perf_counter()
        if not self._on or (now - self._last < 0.5 and done < total):
            return
        self._last = now
        rate = done / max(now - self._start, 1e-9)
        bar = "#" * int(30 * done / max(total, 1e-9))
        end = "\n" if done >= total else ""
        note = f" {note:<36.36}" if note else ""
        print(f"\r{self._label} [{bar:<30}] {done:g}/{total:g} ({rate:.1f}/s){note}", end=end,
              file=sys.stderr, flush=True)


def _demo(args) -> dict:
    from dishwash.config import load_scenario
    from dishwash.recording.synth import demo_scenario, synthesize_demo

    scenario = demo_scenario(load_scenario(args.scenario), args.task, cameras=args.cameras,
                             width=args.width, height=args.height, fps=args.fps,
                             noise=args.noise, seed=args.seed)
    rig = scenario.cameras
    start = time.perf_counter()
    out = synthesize_demo(scenario=scenario, task=args.task, out=Path(args.out),
                          progress=Progress("rendering", args.progress),
                          overwrite=args.overwrite)
    seconds = time.perf_counter() - start
    from dishwash.recording.reader import open_recording

    summary = open_recording(out).summary()
    frames = summary["frames"] * rig.count
    return {**summary, "render_seconds": seconds, "camera_frames_per_s": frames / seconds}


def _inspect(args) -> dict:
    from dishwash.recording.reader import open_recording

    recording = open_recording(args.dir)
    result = recording.summary()
    if args.verify:
        result["files_checked"] = recording.verify()
    return result


def _preview(args) -> dict:
    from dishwash.recording.preview import write_preview
    from dishwash.recording.reader import open_recording

    recording = open_recording(args.dir)
    out = write_preview(recording, Path(args.out), progress=Progress("encoding", args.progress))
    return {"out": str(out), "frames": recording.meta.frame_count}


def _learn(args) -> dict:
    from dishwash.learning.pipeline import learn

    learned = learn(recording=args.recording, out=Path(args.out), segmenter=args.segmenter,
                    gsam_weights=args.gsam_weights, frame_step=args.frame_step,
                    overwrite=args.overwrite, progress=Progress("learning", args.progress))
    return learned.summary()


def _score_learning(args) -> dict:
    from dishwash.learning.scoring import score_learning

    plot = Path(args.plot) if args.plot else Path(args.policy) / "timeline.png"
    return score_learning(policy_path=args.policy, recording=args.recording, plot=plot)


def prompt_arg(text: str) -> tuple[str, str]:
    """--prompt NAME=TEXT -> (NAME, TEXT)."""
    name, sep, prompt = text.partition("=")
    if not sep or not name.strip() or not prompt.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=TEXT, e.g. bowl='a pink bowl'")
    return name.strip(), prompt.strip()


def _run(args) -> dict:
    from dishwash.trial import run_trial

    return run_trial(policy=args.policy, scenario=args.scenario, dishes=args.dishes,
                     seed=args.seed, segmenter=args.segmenter, prompts=dict(args.prompt),
                     cameras=args.cameras, width=args.width, height=args.height,
                     html=Path(args.html) if args.html else None, time_limit=args.time_limit,
                     progress=Progress("simulating", args.progress))


def _wash(args) -> dict:
    from dishwash.wash import wash

    return wash(out=Path(args.out), cache=Path(args.cache) if args.cache else None,
                seed=args.seed, quick=args.quick,
                progress=lambda label: Progress(label, args.progress))


def _run_summary(result: dict) -> str:
    success = " ".join(f"{k} {int(v)}" for k, v in result["success"].items())
    f = result["failure"]
    failure = "no failure" if f is None else f"failed: {f['kind']} at {f['step']}: {f['message']}"
    return (f"{success}; {failure}; {result['sim_time']:.1f} s simulated, "
            f"{result['limit_violations']} limit violations, "
            f"{len(result['kitchen_collisions'])} kitchen collisions")


def _summary(command: str, result: dict) -> str:
    if command == "run":
        return _run_summary(result)
    if command == "wash":
        stages = ", ".join(f"{k} {v:.0f} s" for k, v in result["seconds"].items())
        return f"wrote {result['out']}/: {_run_summary(result['run'])}\ntime: {stages}"
    if command == "scene":
        return f"wrote {result['out']}: {len(result['cameras'])} views of the {result['kitchen']}"
    if command == "demo":
        return (f"wrote {result['path']}: {result['frames']} frames x "
                f"{len(result['cameras'])} cameras, {result['duration_s']:.1f} s of demonstration"
                f" in {result['render_seconds']:.0f} s ({result['camera_frames_per_s']:.1f} "
                "camera frames/s)")
    if command == "inspect":
        cams = ", ".join(f"{c['name']} {c['width']}x{c['height']}" for c in result["cameras"])
        checked = f"; verified {result['files_checked']} files" if "files_checked" in result else ""
        return (f"{result['path']} ({result['layout']}): {result['frames']} frames at "
                f"{result['fps']:g} fps = {result['duration_s']:.2f} s; cameras: {cams}; "
                f"prompts: {result['prompts']}{checked}")
    if command == "preview":
        return f"wrote {result['out']} ({result['frames']} frames)"
    if command == "learn":
        fit = ", ".join(f"{o} {f:.2f}" for o, f in result["pose_fitness"].items())
        stages = ", ".join(f"{k} {v:.1f} s" for k, v in result["seconds"].items())
        return (f"wrote {result['policy']}: {len(result['primitives'])} primitives\n  "
                + "\n  ".join(result["primitives"])
                + f"\npose fitness (median): {fit}\ntime: {stages}")
    if command == "score-learning":
        def fmt(key, unit, scale=1.0, digits=1):
            v = result[key]
            return "n/a" if v is None else f"{v * scale:.{digits}f} {unit}"
        return (f"sequence match: {result['sequence_match']} ({result['primitives_found']} "
                f"found, {result['primitives_true']} true); boundary error "
                f"{fmt('boundary_error_s', 's', 1, 3)}; ADD-S median "
                f"{fmt('pose_add_s_median_m', 'mm', 1e3)}, p95 "
                f"{fmt('pose_add_s_p95_m', 'mm', 1e3)}; contact location error "
                f"{fmt('contact_location_error_m', 'mm', 1e3)}; plot {result.get('plot')}")
    if command == "diagrams":
        return f"wrote {len(result['written'])} files: " + ", ".join(result["written"])
    if "learn_wall_s_median" in result:
        stages = "".join(f"\n  {k}: {v:.1f} s" for k, v in result.get("stages_s", {}).items())
        return (f"learning {result['frames']} frames x {result['cameras']} cameras "
                f"{result['resolution'][0]}x{result['resolution'][1]} "
                f"({result['demo_duration_s']:.1f} s of demonstration): "
                f"{result['learn_wall_s_median']:.1f} s, ratio {result['ratio']:.2f} (median of "
                f"{result['runs']} processes, {result['machine']}){stages}")
    if "paper_row_1" in result:  # bench run
        rows = "".join(
            f"\n  {name}: {r['trials']} trials, "
            + ", ".join(f"{c} {v:.2f}" for c, v in r["rates"].items())
            + f"; {r['limit_violations']} limit violations; {r['with_kitchen_contact']} with a "
            f"kitchen contact; median {r['wall_s_median']:.0f} s a trial"
            for name, r in result["policies"].items())
        return (f"ran {result['ran']} trials, {result['out']}/table.md ({result['machine']})"
                + rows)
    if "realtime_rate_median" in result:
        return (f"station: {result['realtime_rate_median']:.2f}x real time (robot moving, no "
                f"rendering), {result['camera_frames_per_s_median']:.1f} camera frames/s "
                f"(median of {result['runs']} processes, {result['machine']})")
    return json.dumps(result)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dishwash", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("scene", help="render every camera's view of a scenario into one picture")
    p.add_argument("--scenario", default="lab")
    p.add_argument("--out", default="views.png")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_scene)
    p = sub.add_parser("demo", help="synthesize a recorded human demonstration")
    p.add_argument("--scenario", default="lab")
    p.add_argument("--task", default="wash_bowl", choices=["wash_bowl", "wash_cup", "wash_fork"])
    p.add_argument("--out", required=True)
    p.add_argument("--cameras", type=int, default=8)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--noise", choices=["clean", "realistic"], default=None,
                   help="default: the scenario's")
    p.add_argument("--seed", type=int, default=None, help="default: the scenario's")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--progress", action="store_true", help="a progress bar even when piped")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_demo)
    p = sub.add_parser("inspect", help="describe (and --verify) a recording")
    p.add_argument("dir")
    p.add_argument("--verify", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_inspect)
    p = sub.add_parser("preview", help="tile a recording's cameras into a video")
    p.add_argument("dir")
    p.add_argument("--out", required=True)
    p.add_argument("--progress", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_preview)
    p = sub.add_parser("learn", help="learn a policy from a recorded demonstration")
    p.add_argument("recording")
    p.add_argument("--out", required=True, help="the policy directory to write")
    p.add_argument("--segmenter", choices=["color", "label", "gsam"], default="color",
                   help="label: the simulator's label oracle (marked as such in the policy)")
    p.add_argument("--gsam-weights", default=None,
                   help="Grounded-SAM weights directory (for --segmenter gsam)")
    p.add_argument("--frame-step", type=int, default=1, help="use every n-th frame")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--progress", action="store_true", help="a progress bar even when piped")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_learn)
    p = sub.add_parser("score-learning",
                       help="score a learned policy against a synthetic recording's truth")
    p.add_argument("policy")
    p.add_argument("recording")
    p.add_argument("--plot", default=None, help="contact timeline PNG (default: in the policy)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_score_learning)
    from dishwash.trial import JITTER_LEVER, JITTER_XY, JITTER_YAW_DEG

    p = sub.add_parser(
        "run", help="execute a learned policy once in a scenario and score it",
        description="Execute a learned policy once in a simulated scenario and report the "
        "paper's Table I checks (F-On, F-Off, Pick, Place, Rinse, All). Each policy object "
        "that is one of the scene's dish placements is prompted with that dish's own prompt "
        "(e.g. bowl='a pink bowl') unless --prompt says otherwise. Seed variation: with "
        f"--seed S other than 0, each dish moves by up to +-{JITTER_XY * 100:g} cm in x and "
        f"y and turns by up to +-{JITTER_YAW_DEG:g} deg, and the faucet lever starts up to "
        f"+-{JITTER_LEVER:g} rad from the scenario's angle (seeded by S; the dish stays on "
        "the counter, clear of the sink and the rack), so seeds 1..10 are ten different "
        "scenes. Exit status 0 when the trial ran, whatever its outcome; 2 for a bad "
        "policy, scenario or argument.")
    p.add_argument("policy", help="the policy directory (or its policy.json)")
    p.add_argument("--scenario", default="lab", help="lab, home or a scenario YAML file")
    p.add_argument("--dishes", choices=["seen", "unseen"], default=None,
                   help="swap each dish for the first seen / unseen one of its kind, at the "
                   "same place (default: the scenario's own)")
    p.add_argument("--seed", type=int, default=None,
                   help="the scenario's random_seed and the run's; S != 0 also varies the "
                   "scene (above)")
    p.add_argument("--segmenter", choices=["color", "label", "gsam"], default="color")
    p.add_argument("--prompt", type=prompt_arg, action="append", default=[],
                   metavar="NAME=TEXT", help="the prompt for the policy's object NAME "
                   "(repeatable), e.g. --prompt bowl='a red bowl'")
    p.add_argument("--cameras", type=int, default=None, help="default: the scenario's")
    p.add_argument("--width", type=int, default=None, help="default: the scenario's")
    p.add_argument("--height", type=int, default=None, help="default: the scenario's")
    p.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="simulated seconds before the run is stopped (default 450)")
    p.add_argument("--html", default=None, help="write a Meshcat replay of the run here")
    p.add_argument("--progress", action="store_true", help="a progress bar even when piped")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_run)
    p = sub.add_parser(
        "wash", help="the whole method: demonstrate, learn, wash an unseen bowl at home",
        description="Synthesize the lab's wash_bowl demonstration (8 cameras, 320x240, "
        "15 fps, realistic noise), learn a policy from it, run it once in the home kitchen "
        "with the unseen pink bowl, and write the report folder: report.json, success.md "
        "(this run beside the paper's Table I), timeline.png (the learned contacts over "
        "the true ones), replay.html (Meshcat). The demonstration and the policy are "
        "cached, keyed by their parameters, so a second run only runs the robot.")
    p.add_argument("--out", default="wash-report",
                   help="the report folder (replaced if it holds an earlier report)")
    p.add_argument("--cache", default=None,
                   help="where the demonstration and the policy are kept (default: "
                   "$DISHWASH_CACHE, else ~/.cache/dishwash)")
    p.add_argument("--seed", type=int, default=0,
                   help="the run's seed; S != 0 varies the home scene as `run --seed` does")
    p.add_argument("--quick", action="store_true",
                   help="a small configuration for tests: 4 cameras, 320x240, 5 fps, 5 s "
                   "of simulated time")
    p.add_argument("--progress", action="store_true", help="progress bars even when piped")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_wash)
    p = sub.add_parser("diagrams", help="write GraphViz renders of the Diagrams")
    from dishwash.diagrams import DIAGRAMS_DIR

    p.add_argument("--out", default=str(DIAGRAMS_DIR))
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_diagrams)
    p = sub.add_parser("bench", help="benchmarks (whole-process medians)")
    p.add_argument("what", choices=["station", "learn", "run"])
    p.add_argument("inputs", nargs="*", metavar="PATH",
                   help="bench learn: the recording to learn; bench run: the policies to run")
    p.add_argument("--segmenter", choices=["color", "label"], default="color")
    p.add_argument("--frame-step", type=int, default=1)
    p.add_argument("--no-profile", action="store_true",
                   help="bench learn: skip the profiled run that splits the time by stage")
    p.add_argument("--scenario", default="lab")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--sim-seconds", type=float, default=10.0)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--seeds", default="1-10", help="bench run: the seeds, e.g. 1-10 or 1,3,5")
    p.add_argument("--jobs", type=int, default=2, help="bench run: trials at a time")
    p.add_argument("--out", default="bench-run", help="bench run: where the trials' results "
                   "go; the ones already there are kept (see --again)")
    p.add_argument("--again", action="store_true", help="bench run: run the kept trials again")
    p.add_argument("--report", action="store_true",
                   help="bench run: run nothing; the tables of the trials kept in --out")
    p.add_argument("--dishes", choices=["seen", "unseen"], help="bench run: as `run --dishes`")
    p.add_argument("--cameras", type=int, help="bench run: as `run --cameras`")
    p.add_argument("--width", type=int, help="bench run: as `run --width`")
    p.add_argument("--height", type=int, help="bench run: as `run --height`")
    p.add_argument("--once", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # `bench run --seeds 1-10 POLICY...`: argparse takes `bench`'s positionals in one run, so
    # the paths after an option come back unparsed; they are paths all the same
    if extra and args.command == "bench" and not any(e.startswith("-") for e in extra):
        args.inputs = [*args.inputs, *extra]
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(message)s", stream=sys.stderr)
    start = time.perf_counter()
    try:
        result = args.func(args)
    except (ValueError, FileExistsError) as e:  # bad input: a clear message, no traceback
        print(f"dishwash {args.command}: error: {e}", file=sys.stderr)
        if args.json and getattr(e, "result", None) is not None:  # run: a result all the same
            print(json.dumps(e.result))
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{_summary(args.command, result)} ({time.perf_counter() - start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

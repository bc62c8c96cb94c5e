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
    from dishwash.bench import bench_station, station_once

    if args.what != "station":
        raise SystemExit(f"unknown benchmark {args.what!r}; valid: station")
    if args.once:
        return station_once(scenario_name=args.scenario, sim_seconds=args.sim_seconds,
                            frames=args.frames)
    return bench_station(scenario_name=args.scenario, runs=args.runs,
                         sim_seconds=args.sim_seconds, frames=args.frames)


def _summary(command: str, result: dict) -> str:
    if command == "scene":
        return f"wrote {result['out']}: {len(result['cameras'])} views of the {result['kitchen']}"
    if command == "diagrams":
        return f"wrote {len(result['written'])} files: " + ", ".join(result["written"])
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
    p = sub.add_parser("diagrams", help="write GraphViz renders of the Diagrams")
    from dishwash.diagrams import DIAGRAMS_DIR

    p.add_argument("--out", default=str(DIAGRAMS_DIR))
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_diagrams)
    p = sub.add_parser("bench", help="benchmarks (whole-process medians)")
    p.add_argument("what", choices=["station"])
    p.add_argument("--scenario", default="lab")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--sim-seconds", type=float, default=10.0)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--once", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(message)s", stream=sys.stderr)
    start = time.perf_counter()
    try:
        result = args.func(args)
    except ValueError as e:  # bad input: a clear message, no traceback
        print(f"dishwash {args.command}: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{_summary(args.command, result)} ({time.perf_counter() - start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmarks: whole-process runs, reported as medians.

`dishwash bench station` starts `--runs` fresh processes; each builds the station, simulates
the robot moving (no image rendered) and then renders all cameras, and reports
sim-seconds per wall-second and camera frames rendered per second.

`dishwash bench learn REC` times `--runs` whole `dishwash learn` processes on a recording
and reports the median against the demonstration's length (processing time / demo
duration); one more run in this process under cProfile splits the time by stage.
"""

from __future__ import annotations

import cProfile
import json
import os
import platform
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import Adder, ConstantVectorSource, Sine

from dishwash.config import load_scenario
from dishwash.world.station import make_sim_station

AMPLITUDE = np.array([0.4, 0.3, 0.4, 0.3, 0.5, 0.4, 0.6])  # rad
FREQUENCY = np.full(7, 2 * np.pi / 4.0)  # one swing every 4 s


def moving_robot_diagram(scenario):
    """The station with its arm swinging sinusoidally about q0 and the hand held open."""
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", make_sim_station(scenario=scenario))
    sine = builder.AddNamedSystem("swing", Sine(AMPLITUDE, FREQUENCY, np.zeros(7)))
    q0 = builder.AddNamedSystem("q0", ConstantVectorSource(np.asarray(scenario.q0, float)))
    add = builder.AddNamedSystem("q_desired", Adder(2, 7))
    builder.Connect(q0.get_output_port(), add.get_input_port(0))
    builder.Connect(sine.get_output_port(0), add.get_input_port(1))
    builder.Connect(add.get_output_port(), station.GetInputPort("fr3.position"))
    builder.Connect(sine.get_output_port(1), station.GetInputPort("fr3.velocity"))
    for port, value in (("hand.position", [0.08]), ("hand.force_limit", [40.0])):
        src = builder.AddSystem(ConstantVectorSource(value))
        builder.Connect(src.get_output_port(), station.GetInputPort(port))
    return builder.Build(), station


def station_once(*, scenario_name: str, sim_seconds: float, frames: int) -> dict:
    """One process's measurement."""
    scenario = load_scenario(scenario_name)
    diagram, station = moving_robot_diagram(scenario)
    context = diagram.CreateDefaultContext()
    simulator = Simulator(diagram, context)
    simulator.Initialize()
    start = time.perf_counter()
    simulator.AdvanceTo(sim_seconds)
    sim_wall = time.perf_counter() - start
    station_context = station.GetMyContextFromRoot(context)
    names = station.camera_names
    start = time.perf_counter()
    for _ in range(frames):
        simulator.AdvanceTo(context.get_time() + 1.0 / scenario.cameras.fps)
        for n in names:
            station.GetOutputPort(f"{n}.rgb_image").Eval(station_context)
            station.GetOutputPort(f"{n}.depth_image").Eval(station_context)
    render_wall = time.perf_counter() - start
    return {
        "realtime_rate": sim_seconds / sim_wall,
        "camera_frames_per_s": frames * len(names) / render_wall,
        "cameras": len(names),
        "resolution": [scenario.cameras.width, scenario.cameras.height],
    }


def bench_station(*, scenario_name: str = "lab", runs: int = 3, sim_seconds: float = 10.0,
                  frames: int = 10) -> dict:
    """Medians over `runs` fresh processes."""
    results = []
    for _ in range(runs):
        out = subprocess.run(
            [sys.executable, "-m", "dishwash.cli", "bench", "station", "--once", "--json",
             "--scenario", scenario_name, "--sim-seconds", str(sim_seconds),
             "--frames", str(frames)],
            check=True, capture_output=True, text=True)
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    return {
        "runs": runs,
        "machine": _machine(),
        "realtime_rate_median": statistics.median(r["realtime_rate"] for r in results),
        "camera_frames_per_s_median": statistics.median(r["camera_frames_per_s"]
                                                         for r in results),
        "per_run": results,
    }


def _machine() -> str:
    return f"{os.cpu_count()} cores, {platform.processor() or platform.machine()}"


# Stage -> the functions whose cumulative time is that stage's (none calls another's).
STAGES = {
    "read frames (PNG decode)": [("reader.py", "read_rgb"), ("reader.py", "read_depth")],
    "segmentation": [("segmentation.py", "segment"), ("segmentation.py", "segment_many")],
    "object clouds (deproject, fuse, cluster)": [("object_clouds.py", "object_clouds")],
    "scene cloud + models": [("fusion.py", "fuse"), ("models.py", "object_model"),
                             ("models.py", "environment_model")],
    "pose estimation (ICP)": [("pose.py", "estimate_pose")],
    "contacts + primitives": [("contacts.py", "pair_distance"), ("contacts.py", "classify"),
                              ("primitives.py", "sequence"), ("primitives.py", "hand_speed")],
    "meshes (Poisson + CoACD, in the worker)": [],
}


def _stage_seconds(stats: pstats.Stats) -> dict[str, float]:
    """Each stage's cumulative time, counting only calls from outside every stage (`fuse`
    called by `object_clouds` is not the scene cloud's)."""
    staged = [f for funcs in STAGES.values() for f in funcs]

    def is_staged(func) -> bool:
        return any(func[0].endswith(f) and func[2] == n for f, n in staged)

    out = {}
    for stage, funcs in STAGES.items():
        total = 0.0
        for func, (_, _, _, cum, callers) in stats.stats.items():
            if any(func[0].endswith(f) and func[2] == n for f, n in funcs):
                total += sum(c[3] for k, c in callers.items() if not is_staged(k)) \
                    if callers else cum
        out[stage] = total
    return out


def learn_once(*, recording: str, segmenter: str, frame_step: int) -> dict:
    """One `dishwash learn` in a fresh process: its wall time and its own stage times."""
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        out = subprocess.run(
            [sys.executable, "-m", "dishwash.cli", "learn", recording, "--out",
             str(Path(tmp) / "policy"), "--segmenter", segmenter, "--frame-step",
             str(frame_step), "--json"], check=True, capture_output=True, text=True)
        wall = time.perf_counter() - start
    return {"wall_s": wall, **json.loads(out.stdout.strip().splitlines()[-1])}


def bench_learn(*, recording: str, runs: int = 3, segmenter: str = "color",
                frame_step: int = 1, profile: bool = True) -> dict:
    """Median whole-process learning time over `runs` processes, and the ratio to the
    demonstration's duration; with `profile`, the time per stage from one profiled run."""
    from dishwash.learning.pipeline import learn
    from dishwash.recording.reader import open_recording

    rec = open_recording(recording)
    duration = rec.meta.frame_count / rec.meta.fps
    results = [learn_once(recording=recording, segmenter=segmenter, frame_step=frame_step)
               for _ in range(runs)]
    wall = statistics.median(r["wall_s"] for r in results)
    report = {
        "recording": str(rec.root), "machine": _machine(), "runs": runs,
        "cameras": len(rec.cameras), "resolution": [rec.cameras[0].width, rec.cameras[0].height],
        "fps": rec.meta.fps, "frames": rec.meta.frame_count, "frame_step": frame_step,
        "segmenter": segmenter, "demo_duration_s": duration, "learn_wall_s_median": wall,
        "ratio": wall / duration, "per_run": results,
    }
    if profile:
        with tempfile.TemporaryDirectory() as tmp:
            profiler = cProfile.Profile()
            start = time.perf_counter()
            learned = profiler.runcall(learn, recording=recording, out=Path(tmp) / "policy",
                                       segmenter=segmenter, frame_step=frame_step)
            total = time.perf_counter() - start
        stages = _stage_seconds(pstats.Stats(profiler))
        stages["meshes (Poisson + CoACD, in the worker)"] = learned.seconds["meshes_worker"]
        stages["other (Drake, Python)"] = total - sum(
            v for k, v in stages.items() if "worker" not in k)
        report["profiled_total_s"] = total
        report["stages_s"] = stages
    return report

"""Benchmarks: whole-process runs, reported as medians.

`dishwash bench station` starts `--runs` fresh processes; each builds the station, simulates
the robot moving (no image rendered) and then renders all cameras, and reports
sim-seconds per wall-second and camera frames rendered per second.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time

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
        "machine": f"{os.cpu_count()} cores, {platform.processor() or platform.machine()}",
        "realtime_rate_median": statistics.median(r["realtime_rate"] for r in results),
        "camera_frames_per_s_median": statistics.median(r["camera_frames_per_s"]
                                                         for r in results),
        "per_run": results,
    }

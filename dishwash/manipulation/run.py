"""Executing a policy in a scene: the execution Diagram and `run`.

    station cameras -> SensorNoise -> ScenePerception --scene--> PolicyExecutor
    PolicyExecutor --request--> PoseProposer -> IkSolver -> RrtConnectPlanner -> ToppraRetimer
    ToppraRetimer --trajectory--> FrankaPdCommand (1 kHz) -> station fr3.position/velocity, hand
                              \\-> PolicyExecutor (when the step ends)

The station is the sim station here; everything from the noise model on connects only to
the station's exported ports, so a hardware station would take its place. Only the task
monitor (the scorer) reads `world_state`.
"""

from __future__ import annotations

import logging
import signal
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import VectorLogSink

from dishwash.config import Scenario
from dishwash.learning.policy import PolicyError, load_policy
from dishwash.manipulation.command import FrankaPdCommand, limit_violations
from dishwash.manipulation.execution import PolicyExecutor
from dishwash.manipulation.ik_solver import IkSolver
from dishwash.manipulation.path_planner import RrtConnectPlanner
from dishwash.manipulation.perception import ScenePerception, model_cloud
from dishwash.manipulation.progress import Failure
from dishwash.manipulation.proposals import PoseProposer
from dishwash.manipulation.retiming import ToppraRetimer, tracking_acceleration_limits
from dishwash.manipulation.trajectory import hinge_axis, holds_object, matrix
from dishwash.recording.format import CameraInfo
from dishwash.recording.noise import SensorNoise, calibrated, get_profile
from dishwash.vision.segmentation import make_segmenter
from dishwash.world.station import make_sim_station
from dishwash.world.tasks import COLUMNS, TaskMonitor, task_for

logger = logging.getLogger(__name__)

# s of simulated time: a finished fork trial took 256 at stop 43, with the retimer's
# tracking error 0.008 rad (200 at 0.02)
TIME_LIMIT = 450.0
CHECK_PERIOD = 0.5  # s between checks whether the executor is done


def unfinished(step: str, timed_out: bool, wall_limit, time_limit: float) -> dict:
    """The `failure` of a run that neither finished nor failed: stopped by the wall clock,
    or out of simulated time. `step` is the request's label; none yet (stopped in the first
    perception, as `wash`'s home run from an empty cache is) names the perception."""
    message = (f"stopped after {wall_limit:.0f} s of wall-clock time" if timed_out
               else f"not done after {time_limit:.0f} s of simulated time")
    return Failure("other", step or "the first perception", message).to_json()


class WallClockLimit(BaseException):
    """The run's wall-clock limit has passed. A BaseException, so that the planners'
    `except Exception` (a failed step) does not take it for their own failure."""


@contextmanager
def wall_clock(seconds: float | None):
    """Raises WallClockLimit in the block once `seconds` of wall-clock time have passed,
    even inside a simulator step (one plan can take minutes: the reach of wash's home run
    at ab53730, given 60 s, took 245): a SIGALRM timer, in the main thread only (signals
    reach no other); elsewhere, or with None, the block runs unbounded. A timer set before
    (pytest-timeout's) is put back as it was, less the time passed; if it rings first, it
    is left to ring."""
    if seconds is None or threading.current_thread() is not threading.main_thread():
        yield
        return

    def expired(signum, frame):
        raise WallClockLimit

    start = time.perf_counter()
    handler = signal.signal(signal.SIGALRM, expired)
    delay, interval = signal.setitimer(signal.ITIMER_REAL, max(seconds, 1e-3))
    if 0.0 < delay <= seconds:  # a timer of someone else's (pytest-timeout) rings first
        signal.signal(signal.SIGALRM, handler)
        signal.setitimer(signal.ITIMER_REAL, delay, interval)
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGALRM, handler)
        left = delay - (time.perf_counter() - start)
        signal.setitimer(signal.ITIMER_REAL, max(left, 1e-3) if delay > 0.0 else 0.0,
                         interval)


@dataclass
class RunResult:
    success: dict
    failure: dict | None
    limit_violations: int
    violations: dict
    kitchen_collisions: list
    seconds: dict
    sim_time: float
    log: list = field(default_factory=list)
    dish: dict = field(default_factory=dict)  # the dish at the end (`TaskMonitor.dish_at_end`)

    def to_json(self) -> dict:
        return {"success": self.success, "failure": self.failure,
                "limit_violations": self.limit_violations, "violations": self.violations,
                "kitchen_collisions": self.kitchen_collisions,
                "seconds": {k: round(v, 2) for k, v in self.seconds.items()},
                "sim_time": round(self.sim_time, 3), "dish": self.dish, "log": self.log}


def camera_infos(station, noise: str, seed: int) -> list[CameraInfo]:
    """What the robot's calibration says of the station's cameras (a little off, as
    calibration is, under the `realistic` profile)."""
    rng = np.random.default_rng([seed, 7])
    return [calibrated(CameraInfo(c.name, c.width, c.height, c.K, c.X_WC, c.depth_unit), rng,
                       get_profile(noise)) for c in station.camera_calibration()]


def prompts_for(policy: dict, overrides: dict | None = None) -> dict[str, str]:
    prompts = {o: v.get("prompt", "") for o, v in policy["objects"].items()}
    for name, text in (overrides or {}).items():
        if name not in prompts:
            raise PolicyError(f"--prompt {name}: the policy has no object {name!r}; "
                              f"objects: {', '.join(prompts)}")
        prompts[name] = text
    return prompts


def hinges_of(policy: dict) -> dict:
    """{object: (R_WO at the demonstration's first turn, the hinge axis in that frame)} for
    each object the hand pushes rather than holds and the demonstration turned (the lever)."""
    out = {}
    for prim in policy["primitives"]:
        obj = prim["object"]
        if prim["type"] != "maintain_contact" or holds_object(obj) or obj in out:
            continue
        poses = [matrix(w["X_WO"]) for w in prim["parameters"].get("waypoints", [])]
        axis = hinge_axis(poses) if poses else None
        if axis is not None:
            out[obj] = (poses[0].rotation(), axis)
    return out


def execution_diagram(policy: dict, root: Path, scenario: Scenario, *, segmenter: str = "color",
                      prompts: dict | None = None, seed: int = 0, work_dir: Path | None = None,
                      meshcat=None, gsam_weights: Path | None = None):
    """The station with the execution systems around it, and those systems by name."""
    if segmenter == "label":
        raise ValueError("--segmenter label: the label oracle reads a recording's ground "
                         "truth, which execution must not; use color or gsam")
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", make_sim_station(scenario=scenario))
    kitchen = station.kitchen
    cams = camera_infos(station, scenario.noise, seed)
    noise = builder.AddNamedSystem("sensor_noise", SensorNoise(
        station.camera_names, scenario.noise, seed))
    prompts = prompts_for(policy, prompts)
    models = {o: model_cloud(root / v["model"]["visual"], seed=seed)
              for o, v in policy["objects"].items()}
    # Where each object stood in the demonstration: breaks the ties of a global alignment
    # (a spout seen by 58 points fits as well turned 45 degrees; posed so, the outlet turned
    # the rinse and cut the reconstructed faucet where it was not)
    priors = {}
    for prim in policy["primitives"]:
        priors.setdefault(prim["object"], matrix(prim["parameters"]["X_WO_start"]))
    for o, v in policy["objects"].items():
        priors.setdefault(o, matrix(v["X_WO_model"]))
    perception = builder.AddNamedSystem("perception", ScenePerception(
        cams, make_segmenter(segmenter, gsam_weights=gsam_weights), prompts, models,
        kitchen.X_WRobotBase,
        priors=priors, hinges=hinges_of(policy)))
    executor = builder.AddNamedSystem("executor", PolicyExecutor(
        policy, root, q_home=scenario.q0, work_dir=work_dir))
    proposer = builder.AddNamedSystem("proposer", PoseProposer())
    ik = builder.AddNamedSystem("ik", IkSolver(kitchen.X_WRobotBase, seed))
    rrt = builder.AddNamedSystem("rrt", RrtConnectPlanner(ik.models, seed))
    retimer = builder.AddNamedSystem("retimer", ToppraRetimer(
        acceleration_limits=tracking_acceleration_limits()))
    command = builder.AddNamedSystem("command", FrankaPdCommand(np.asarray(scenario.q0)))
    monitor = builder.AddNamedSystem("tasks", TaskMonitor(task_for(station)))
    for c in station.camera_names:
        for k in ("rgb_image", "depth_image"):
            builder.Connect(station.GetOutputPort(f"{c}.{k}"), noise.GetInputPort(f"{c}.{k}"))
            builder.Connect(noise.GetOutputPort(f"{c}.{k}"),
                            perception.GetInputPort(f"{c}.{k}"))
    for port in ("fr3.position_measured", "hand.state_measured"):
        builder.Connect(station.GetOutputPort(port), perception.GetInputPort(port))
        builder.Connect(station.GetOutputPort(port), executor.GetInputPort(port))
    builder.Connect(perception.GetOutputPort("scene"), executor.GetInputPort("scene"))
    builder.Connect(executor.GetOutputPort("request"), proposer.GetInputPort("request"))
    builder.Connect(executor.GetOutputPort("request"), ik.GetInputPort("request"))
    builder.Connect(proposer.GetOutputPort("proposals"), ik.GetInputPort("proposals"))
    builder.Connect(executor.GetOutputPort("request"), rrt.GetInputPort("request"))
    builder.Connect(ik.GetOutputPort("plan"), rrt.GetInputPort("plan"))
    builder.Connect(ik.GetOutputPort("plan"), executor.GetInputPort("plan"))
    builder.Connect(rrt.GetOutputPort("path"), retimer.GetInputPort("path"))
    builder.Connect(retimer.GetOutputPort("trajectory"), command.GetInputPort("trajectory"))
    builder.Connect(retimer.GetOutputPort("trajectory"), executor.GetInputPort("trajectory"))
    for port in ("fr3.position", "fr3.velocity", "hand.position", "hand.force_limit"):
        builder.Connect(command.GetOutputPort(port), station.GetInputPort(port))
    builder.Connect(station.GetOutputPort("fr3.position_measured"),
                    command.GetInputPort("fr3.position_measured"))
    builder.Connect(station.GetOutputPort("world_state"), monitor.GetInputPort("world_state"))
    log = builder.AddNamedSystem("command_log", VectorLogSink(7, publish_period=0.001))
    builder.Connect(command.GetOutputPort("fr3.position"), log.get_input_port())
    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams
        MeshcatVisualizer.AddToBuilder(builder, station.GetOutputPort("query_object")
                                       if station.HasOutputPort("query_object")
                                       else station.scene_graph().get_query_output_port(),
                                       meshcat, MeshcatVisualizerParams(publish_period=0.04))
    diagram = builder.Build()
    diagram.set_name("execution")
    return diagram, {"station": station, "perception": perception, "executor": executor,
                     "proposer": proposer, "ik": ik, "rrt": rrt, "retimer": retimer,
                     "command": command, "tasks": monitor, "command_log": log}


def run(*, policy, scenario: Scenario, segmenter: str = "color", prompts: dict | None = None,
        seed: int = 0, html: Path | None = None, time_limit: float = TIME_LIMIT,
        progress=None, work_dir: Path | None = None, wall_limit: float | None = None,
        gsam_weights: Path | None = None) -> RunResult:
    """Executes the policy (a directory or its policy.json) in `scenario`. A policy that
    fails validation raises PolicyError; everything that goes wrong while running ends in
    the result's `failure`. The reconstructed kitchen's meshes go to `work_dir` (kept) or a
    temporary directory. `wall_limit` (s of wall-clock time) ends a run that takes longer
    with an `other` failure; the checks are still made."""
    t0 = time.perf_counter()
    policy_dict, root = load_policy(policy)
    meshcat = None
    if html is not None:
        from pydrake.geometry import Meshcat
        meshcat = Meshcat()
    with tempfile.TemporaryDirectory(prefix="dishwash-run-") as temp:
        work = Path(work_dir) if work_dir is not None else Path(temp)
        work.mkdir(parents=True, exist_ok=True)
        diagram, systems = execution_diagram(policy_dict, root, scenario, segmenter=segmenter,
                                             prompts=prompts, seed=seed, work_dir=work,
                                             meshcat=meshcat, gsam_weights=gsam_weights)
        seconds = {"build": time.perf_counter() - t0}
        context = diagram.CreateDefaultContext()
        simulator = Simulator(diagram, context)
        simulator.set_target_realtime_rate(0.0)
        executor = systems["executor"]
        ex_context = executor.GetMyContextFromRoot(context)
        if meshcat is not None:
            meshcat.StartRecording()
        t_sim = time.perf_counter()
        status = executor.GetOutputPort("status").Eval(ex_context)
        t = 0.0
        timed_out = False
        remaining = None if wall_limit is None else wall_limit - (time.perf_counter() - t0)
        try:
            with wall_clock(remaining):
                while t < time_limit:
                    if wall_limit is not None and time.perf_counter() - t0 > wall_limit:
                        raise WallClockLimit
                    t = min(t + CHECK_PERIOD, time_limit)
                    simulator.AdvanceTo(t)
                    status = executor.GetOutputPort("status").Eval(ex_context)
                    if progress:
                        progress(t, status)
                    if status.phase in ("done", "failed"):
                        break
        except WallClockLimit:  # perhaps inside a step, planning
            timed_out = True
        if not timed_out and status.phase in ("done", "failed"):
            simulator.AdvanceTo(t + 2.0)  # let things come to rest for the checks
        seconds["simulation"] = time.perf_counter() - t_sim
        if meshcat is not None:
            meshcat.StopRecording()
            meshcat.PublishRecording()
            Path(html).write_text(meshcat.StaticHtml())
        tasks = systems["tasks"]
        success = tasks.GetOutputPort("success").Eval(tasks.GetMyContextFromRoot(context))
        collisions = tasks.kitchen_collisions(tasks.GetMyContextFromRoot(context))
        dish = tasks.dish_at_end(tasks.GetMyContextFromRoot(context))
        samples = systems["command_log"].FindLog(context).data().T
    failure = status.failure.to_json() if status.failure else None
    if failure is None and (timed_out or status.phase != "done"):
        failure = unfinished(status.request.label, timed_out, wall_limit, time_limit)
    violations = limit_violations(samples) if len(samples) > 3 else {"total": 0}
    seconds["total"] = time.perf_counter() - t0
    return RunResult({c: bool(success[c]) for c in COLUMNS}, failure, violations["total"],
                     violations, collisions, seconds, float(context.get_time()),
                     [list(e) for e in status.log], dish)

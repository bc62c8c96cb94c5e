"""`dishwash bench run`: a policy's execution trials over seeds, each `dishwash run` a whole
process of its own, and the table the README reports (issue 5's acceptance runs).

Each trial's result is written to `OUT/NAME_sSEED.json` (with its wall time, the commit and the
command) as soon as it ends, so a bench that is stopped goes on where it left off when run
again; `OUT/summary.json` and `OUT/table.md` are written again after every trial."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from dishwash.bench import _machine
from dishwash.fileio import atomic_write
from dishwash.recording.script import TASKS
from dishwash.trial import failed_result
from dishwash.world.tasks import COLUMNS

# The paper's first row of Table I (seen scene, seen dishes, the same skill; 5 trials).
PAPER = {"F-On": 0.9, "F-Off": 0.8, "Pick": 0.8, "Place": 1.0, "Rinse": 0.8, "All": 0.4}


def parse_seeds(text: str) -> list[int]:
    """"1-10", "1,3,5" or "2-4,7" -> the seeds, in order and each once."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            lo, _, hi = part.partition("-")
            span = range(int(lo), int(hi or lo) + 1)
        except ValueError:
            raise ValueError(f"--seeds: {part!r} is not a seed or a range like 1-10") from None
        if not span:
            raise ValueError(f"--seeds: the range {part!r} is empty")
        seeds += [s for s in span if s not in seeds]
    return seeds


def _commit() -> str | None:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--",
                                str(here)], capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def trial_once(*, policy: str, seed: int, run_args: list[str], out: Path) -> dict:
    """One `dishwash run POLICY --seed SEED --json` process; its result, with `wall_s`,
    `commit`, `command`, `policy` and `seed`, written to `out` (its log beside it)."""
    command = [sys.executable, "-m", "dishwash.cli", "run", policy, "--seed", str(seed),
               *run_args, "--json"]
    log_path = out.with_suffix(".log")
    start = time.perf_counter()
    with open(log_path, "w") as log:
        done = subprocess.run(command, stdout=subprocess.PIPE, stderr=log, text=True)
    wall = time.perf_counter() - start
    lines = done.stdout.strip().splitlines()
    try:
        result = json.loads(lines[-1])
    except (IndexError, json.JSONDecodeError):
        result = failed_result("process", f"exit {done.returncode} without a result; see "
                                          f"{log_path}")
    result.update(policy=policy, seed=seed, wall_s=round(wall, 1), commit=_commit(),
                  command=" ".join(command[1:]), returncode=done.returncode)
    atomic_write(out, json.dumps(result))
    return result


def summarize(trials: list[dict]) -> dict:
    """Per policy: each column's success rate, the limit violations, the trials with an
    unintended kitchen contact (and with the faucet), the median wall time."""
    by_policy: dict[str, list[dict]] = {}
    for t in trials:
        by_policy.setdefault(t["policy"], []).append(t)
    rows = {}
    for policy, ts in by_policy.items():
        rows[policy] = {
            "trials": len(ts), "seeds": sorted(t["seed"] for t in ts),
            "task": ts[0].get("task"),
            "rates": {c: sum(bool(t["success"].get(c)) for t in ts) / len(ts) for c in COLUMNS},
            "limit_violations": sum(int(t["limit_violations"]) for t in ts),
            "with_kitchen_contact": sum(bool(t["kitchen_collisions"]) for t in ts),
            "with_faucet_contact": sum(any("faucet" in str(c[-1]) for c in t["kitchen_collisions"])
                                       for t in ts),
            "failures": {str(t["seed"]): t["failure"] for t in ts if t["failure"]},
            "wall_s_median": statistics.median(t["wall_s"] for t in ts),
        }
    return {"machine": _machine(), "policies": rows, "paper_row_1": PAPER}


def _contacts(t: dict) -> str:
    cs = t["kitchen_collisions"]
    return f"{len(cs)}: " + (", ".join(f"{c[2]} {float(c[0]):.0f} s ({c[1]})" for c in cs)
                             if cs else "-")


def table(trials: list[dict]) -> str:
    """The README's two tables: one row per policy beside the paper's, one per trial."""
    summary = summarize(trials)
    head = ("| policy | trials (seeds) | " + " | ".join(COLUMNS)
            + " | limit violations | trials with a kitchen contact | with the faucet |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for policy, r in summary["policies"].items():
        rates = " | ".join(f"{r['rates'][c]:.2f}" for c in COLUMNS)
        lines.append(f"| {r['task'] or policy} | {r['trials']} "
                     f"({', '.join(map(str, r['seeds']))}) | {rates} | {r['limit_violations']} "
                     f"| {r['with_kitchen_contact']} | {r['with_faucet_contact']} |")
    lines.append("| *paper, S/S/S (5 trials)* | 5 | "
                 + " | ".join(f"{PAPER[c]:.1f}" for c in COLUMNS) + " | | | |")
    head = ("| policy | seed | commit | " + " | ".join(COLUMNS) + " | first failure | dirt left "
            "| water left | limit violations | kitchen contacts (part, when, robot body) "
            "| sim time | wall time |")
    lines += ["", head, "|" + "---|" * (head.count("|") - 1)]
    for t in sorted(trials, key=lambda t: (t["policy"], t["seed"])):
        f = t["failure"]
        dish = t.get("dish") or {}
        lines.append(
            f"| {t.get('task') or t['policy']} | {t['seed']} | {t.get('commit')} | "
            + " | ".join(str(int(bool(t["success"].get(c)))) for c in COLUMNS)
            + f" | {'none' if f is None else f['kind'] + ' at ' + str(f['step'])} | "
            f"{dish.get('dirt_left', '-')} | "
            + (f"{dish['water_l']:.2f} l" if "water_l" in dish else "-")
            + f" | {t['limit_violations']} | {_contacts(t)} | {float(t['sim_time']):.0f} s | "
            f"{float(t['wall_s']):.0f} s |")
    return "\n".join(lines) + "\n"


def _task(policy: str) -> str | None:
    path = Path(policy)
    path = path / "policy.json" if path.is_dir() else path
    try:
        task = json.loads(path.read_text()).get("task")
    except (OSError, ValueError, AttributeError):
        return None  # the trial itself reports what is wrong with it
    # the demonstration's description names its task ("... wash_bowl in the lab kitchen")
    return next((t for t in TASKS if t in task), task) if isinstance(task, str) else None


def bench_run(*, policies: list[str], seeds: list[int], out: Path, run_args: list[str],
              jobs: int = 2, again: bool = False, report: bool = False) -> dict:
    """Every (policy, seed) trial not yet in `out` (all of them with `again`; none with
    `report`), `jobs` at a time; returns the summary of every trial in `out` for these
    policies and seeds."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = {p: Path(p).resolve().name for p in policies}
    if len(set(names.values())) < len(names):
        raise ValueError(f"bench run: two policies share a directory name: {sorted(names)}")
    trials = {(p, s): out / f"{names[p]}_s{s}.json" for p in policies for s in seeds}
    todo = [] if report else [(p, s) for (p, s), path in trials.items()
                              if again or not path.exists()]
    results: dict[tuple[str, int], dict] = {}

    def load(path: Path) -> dict:
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"bench run: {path}: not a trial result ({e}); remove it or "
                             "run with --again") from None

    for key, path in trials.items():
        if key not in todo and path.exists():
            results[key] = load(path)

    lock = threading.Lock()
    tasks = {p: _task(p) for p in policies}

    def write() -> dict:
        done = [dict(r, policy=names[k[0]], task=tasks[k[0]])
                for k, r in sorted(results.items())]
        summary = summarize(done) if done else {"machine": _machine(), "policies": {}}
        summary["trials"] = {f"{t['policy']}_s{t['seed']}": t["failure"] for t in done}
        atomic_write(out / "summary.json", json.dumps(summary, indent=1))
        atomic_write(out / "table.md", table(done) if done else "")
        return summary

    def one(key: tuple[str, int]) -> None:
        policy, seed = key
        result = trial_once(policy=policy, seed=seed, run_args=run_args, out=trials[key])
        with lock:
            results[key] = result
            write()

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        list(pool.map(one, todo))
    summary = write()
    summary["out"] = str(out)
    summary["ran"] = len(todo)
    return summary

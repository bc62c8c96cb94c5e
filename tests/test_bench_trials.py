"""`dishwash bench run`: the seeds, the table, and trials as whole processes that resume."""

from __future__ import annotations

import json

import pytest

from dishwash.bench_trials import bench_run, parse_seeds, summarize, table
from dishwash.cli import main
from dishwash.world.tasks import COLUMNS


def test_seeds_are_ranges_and_lists_each_once():
    assert parse_seeds("1-3,5,2") == [1, 2, 3, 5]
    assert parse_seeds("7") == [7]
    with pytest.raises(ValueError, match="--seeds: 'a' is not a seed"):
        parse_seeds("1,a")
    with pytest.raises(ValueError, match="empty"):
        parse_seeds("5-3")


def _trial(policy, seed, failed=(), contacts=(), violations=0):
    return {"policy": policy, "seed": seed, "task": "wash_cup",
            "success": {c: c not in failed and not (failed and c == "All") for c in COLUMNS},
            "failure": {"kind": "motion_planning", "step": "reach lever"} if failed else None,
            "limit_violations": violations, "kitchen_collisions": [list(c) for c in contacts],
            "sim_time": 100.0, "wall_s": 600.0 + seed, "commit": "abc1234",
            "dish": {"dirt_left": 0, "water_l": 0.0}}


def test_the_summary_counts_each_step_the_contacts_and_the_violations():
    trials = [_trial("cup", 1), _trial("cup", 2, failed=("F-On", "F-Off", "Rinse")),
              _trial("cup", 3, contacts=[(11.4, "fr3_rightfinger", "faucet")]),
              _trial("cup", 4, contacts=[(32.0, "fr3_leftfinger", "counter")], violations=2)]
    r = summarize(trials)["policies"]["cup"]
    assert r["trials"] == 4 and r["seeds"] == [1, 2, 3, 4]
    assert r["rates"]["F-On"] == 0.75 and r["rates"]["Pick"] == 1.0 and r["rates"]["All"] == 0.75
    assert r["limit_violations"] == 2
    assert (r["with_kitchen_contact"], r["with_faucet_contact"]) == (2, 1)
    assert list(r["failures"]) == ["2"] and r["wall_s_median"] == 602.5
    text = table(trials)
    assert "| wash_cup | 4 (1, 2, 3, 4) | 0.75 | 0.75 | 1.00 | 1.00 | 0.75 | 0.75 | 2 | 2 | 1 |" \
        in text
    assert "| wash_cup | 3 | abc1234 | 1 | 1 | 1 | 1 | 1 | 1 | none | 0 | 0.00 l | 0 | " \
        "1: faucet 11 s (fr3_rightfinger) | 100 s | 603 s |" in text
    assert "motion_planning at reach lever" in text


def test_a_trial_that_cannot_start_is_a_failed_row_and_a_kept_trial_is_not_run_again(tmp_path):
    policy = tmp_path / "broken"
    policy.mkdir()
    (policy / "policy.json").write_text(json.dumps({"schema": "dishwash-policy",
                                                         "task": "a demo: wash_fork in the lab"}))
    out = tmp_path / "bench"
    summary = bench_run(policies=[str(policy)], seeds=[3], out=out,
                        run_args=["--scenario", "lab"], jobs=1)
    assert summary["ran"] == 1
    kept = json.loads((out / "broken_s3.json").read_text())
    assert kept["seed"] == 3 and kept["returncode"] == 2 and kept["wall_s"] > 0
    assert kept["failure"]["kind"] == "other" and kept["failure"]["step"] == "load policy"
    assert "policy.json" in kept["failure"]["message"]
    assert summary["policies"]["broken"]["rates"]["All"] == 0.0
    assert "| wash_fork | 3 |" in (out / "table.md").read_text()  # the task it names
    assert (out / "broken_s3.log").read_text()  # the trial's own log
    again = bench_run(policies=[str(policy)], seeds=[3], out=out,
                      run_args=["--scenario", "lab"], jobs=1)
    assert again["ran"] == 0 and again["policies"] == summary["policies"]
    reported = bench_run(policies=[str(policy)], seeds=[3, 4], out=out, run_args=[],
                         report=True)  # seed 4 was never run: not run now, not in the table
    assert reported["ran"] == 0 and reported["policies"]["broken"]["seeds"] == [3]


def test_a_kept_result_that_is_not_one_is_named(tmp_path):
    (tmp_path / "p_s1.json").write_text("{half")
    with pytest.raises(ValueError, match="p_s1.json: not a trial result"):
        bench_run(policies=[str(tmp_path / "p")], seeds=[1], out=tmp_path, run_args=[])
    assert main(["bench", "run", "--seeds", "1"]) == 2  # no policy: a message, not a traceback


def test_the_policies_may_come_after_the_options(tmp_path):
    """`dishwash bench run --report --out DIR POLICY`: the policy after the options is a
    policy (argparse alone called it an unrecognized argument); an unknown option is still
    refused."""
    assert main(["bench", "run", "--report", "--out", str(tmp_path), "--seeds", "1",
                 str(tmp_path / "p")]) == 0
    assert (tmp_path / "table.md").exists()
    with pytest.raises(SystemExit):
        main(["bench", "run", "--out", str(tmp_path), str(tmp_path / "p"), "--nonsense"])

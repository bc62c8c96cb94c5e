"""`dishwash wash --quick` end to end. The cache is seeded with the learning tests'
demonstration and policy (the same configuration as --quick), so only the run and the report
are made here; `wash` itself makes them when the cache is empty (measured in the README)."""

import json
import shutil

from dishwash.cli import main
from dishwash.wash import QUICK, REPORT_FILES, demo_dir, policy_dir
from dishwash.world.tasks import COLUMNS


def test_wash_quick(learn_demo, learned, tmp_path, capsys):
    cache, out = tmp_path / "cache", tmp_path / "report"
    shutil.copytree(learn_demo, demo_dir(cache, QUICK))
    shutil.copytree(learned[1], policy_dir(cache, QUICK))
    argv = ["wash", "--quick", "--out", str(out), "--cache", str(cache), "--json"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert sorted(p.name for p in out.iterdir()) == sorted(REPORT_FILES)
    assert report["demo"]["cached"] and report["learning"]["cached"]
    assert report["learning"]["scores"]["sequence_match"]
    run = report["run"]
    assert set(run["success"]) == set(COLUMNS)
    assert run["prompts"] == {"bowl": "a pink bowl"}
    assert run["scene"]["kitchen"] == "home" and run["scene"]["dishes"][0]["dish"] == "pink_bowl"
    assert run["failure"] is None or run["failure"]["kind"] in (
        "pose_estimation", "motion_planning", "grasp", "other")
    assert json.loads((out / "report.json").read_text())["run"]["success"] == run["success"]
    table = (out / "success.md").read_text()
    assert "| 0.9 | 0.8 | 0.8 | 1.0 | 0.8 | 0.4 |" in table
    assert (out / "timeline.png").stat().st_size > 1000
    assert "<html" in (out / "replay.html").read_text()[:2000].lower()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "report"]  # none staged

"""`dishwash run` and `dishwash wash`: arguments, errors and the trial's scene (nothing here
simulates; the end-to-end `wash --quick` is too slow for the suite)."""

import json

import numpy as np
import pytest

from dishwash import trial
from dishwash.cli import build_parser, main
from dishwash.config import load_scenario
from dishwash.learning.policy import PolicyError
from dishwash.world.dishes import get_dish
from dishwash.world.kitchens import KITCHENS
from dishwash.world.tasks import COLUMNS


def _policy(tmp_path, **changes):
    """A policy that passes validation (its model files exist, empty) unless `changes`."""
    root = tmp_path / "policy"
    root.mkdir()
    for f in ("m.sdf", "m.obj"):
        (root / f).write_text("")
    model = {"sdf": "m.sdf", "visual": "m.obj", "parts": []}
    policy = {"schema": "dishwash-policy", "version": 1, "task": "wash_bowl",
              "objects": {o: {"prompt": p, "model": model, "symmetry": "none",
                              "X_WO_model": np.eye(4).tolist()}
                          for o, p in (("bowl", "a blue bowl"), ("lever", "the blue lever"))},
              "environment": model,
              "primitives": [{"type": "make_contact", "object": "lever", "start": 0.0,
                              "end": 1.0, "parameters": {}}]}
    policy.update(changes)
    (root / "policy.json").write_text(json.dumps(policy))
    return root


def _bad_policy(tmp_path):
    model = {"sdf": "m.sdf", "visual": "m.obj", "parts": []}
    return _policy(tmp_path, objects={"bowl": {"prompt": 3, "model": model,
                                               "symmetry": "none"}})


def test_run_bad_policy_is_a_clear_error(tmp_path, capsys):
    policy = _bad_policy(tmp_path)
    assert main(["run", str(policy), "--scenario", "lab"]) == 2
    captured = capsys.readouterr()
    assert "objects.bowl" in captured.err and "'prompt'" in captured.err
    assert "Traceback" not in captured.err and captured.out == ""


def test_run_bad_policy_json_result(tmp_path, capsys):
    assert main(["run", str(_bad_policy(tmp_path)), "--json"]) == 2
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert result["failure"]["kind"] == "other"
    assert result["failure"]["step"] == "load policy"
    assert "'prompt'" in result["failure"]["message"]
    assert result["success"] == {c: False for c in COLUMNS}
    assert "Traceback" not in captured.err


def test_run_missing_scenario_file(tmp_path, capsys):
    missing = tmp_path / "nowhere.yaml"
    assert main(["run", str(_policy(tmp_path)), "--scenario", str(missing), "--json"]) == 2
    captured = capsys.readouterr()
    assert str(missing) in captured.err and "Traceback" not in captured.err
    assert json.loads(captured.out)["failure"]["step"] == "load scenario"


def test_run_unknown_prompt_name(tmp_path, capsys):
    assert main(["run", str(_policy(tmp_path)), "--prompt", "cup=a white cup"]) == 2
    err = capsys.readouterr().err
    assert "--prompt cup" in err and "bowl, lever" in err and "Traceback" not in err


def test_run_arguments():
    args = build_parser().parse_args(
        ["run", "pol", "--scenario", "home", "--dishes", "unseen", "--seed", "4",
         "--prompt", "bowl=a pink bowl", "--prompt", "lever = the lever", "--cameras", "2",
         "--width", "160", "--height", "120", "--time-limit", "30", "--html", "r.html"])
    assert args.prompt == [("bowl", "a pink bowl"), ("lever", "the lever")]
    assert (args.dishes, args.seed, args.cameras, args.time_limit) == ("unseen", 4, 2, 30.0)


@pytest.mark.parametrize("bad", ["bowl", "=a bowl", "bowl="])
def test_run_bad_prompt_argument(bad, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["run", "pol", "--prompt", bad])
    assert e.value.code == 2 and "NAME=TEXT" in capsys.readouterr().err


@pytest.mark.parametrize("key, which, expected", [
    ("blue_bowl", "unseen", "pink_bowl"), ("yellow_cup", "unseen", "white_cup"),
    ("orange_fork", "unseen", "purple_fork"), ("red_bowl", "unseen", "red_bowl"),
    ("pink_bowl", "seen", "blue_bowl"), ("blue_bowl", "seen", "blue_bowl")])
def test_counterpart(key, which, expected):
    assert trial.counterpart(key, which) == expected


def test_unseen_dishes_and_their_prompts():
    lab = load_scenario("lab")
    unseen = trial.swap_dishes(lab, "unseen")
    assert [(d.name, d.dish, d.xyz) for d in unseen.dishes] == [("bowl", "pink_bowl",
                                                                  lab.dishes[0].xyz)]
    assert trial.dish_prompts(unseen) == {"bowl": "a pink bowl"}
    policy = {"objects": {"bowl": {}, "lever": {}}}
    assert trial.trial_prompts(policy, unseen, None) == {"bowl": "a pink bowl"}
    assert trial.trial_prompts(policy, unseen, {"bowl": "a red bowl"}) == {"bowl": "a red bowl"}
    with pytest.raises(PolicyError, match="no object 'cup'"):
        trial.trial_prompts(policy, unseen, {"cup": "a cup"})


@pytest.mark.parametrize("name", ["lab", "home"])
def test_seeds_vary_the_scene_within_bounds(name):
    scenario = load_scenario(name)
    kitchen = KITCHENS[scenario.kitchen]
    assert trial.jitter(scenario, 0) == scenario
    scenes = [trial.jitter(scenario, s) for s in range(1, 11)]
    assert trial.jitter(scenario, 3) == scenes[2]  # deterministic
    keys = {(tuple(s.dishes[0].xyz), s.dishes[0].rpy_deg[2], s.lever_angle) for s in scenes}
    assert len(keys) == 10
    lo, hi = kitchen.lever_range
    for s in scenes:
        d, d0 = s.dishes[0], scenario.dishes[0]
        assert np.all(np.abs(np.subtract(d.xyz, d0.xyz)) <= 0.02 + 1e-9)
        assert abs(d.rpy_deg[2] - d0.rpy_deg[2]) <= 15.0
        assert abs(s.lever_angle - scenario.lever_angle) <= 0.03 + 1e-9
        assert lo <= s.lever_angle <= hi
        assert trial.fits(kitchen, get_dish(d.dish), d.xyz[:2])


def test_failed_result_has_the_run_result_keys():
    result = trial.failed_result("load policy", "bad")
    assert set(result) >= {"success", "failure", "limit_violations", "seconds", "sim_time",
                           "kitchen_collisions", "log"}


def test_wash_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["wash", "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "--quick" in out and "--cache" in out


def test_wash_refuses_a_folder_that_is_not_a_report(tmp_path, capsys):
    (tmp_path / "mine.txt").write_text("keep me")
    assert main(["wash", "--out", str(tmp_path), "--cache", str(tmp_path / "c")]) == 2
    assert "not a dishwash wash report" in capsys.readouterr().err
    assert (tmp_path / "mine.txt").read_text() == "keep me"


def test_wash_replaces_an_earlier_report_only(tmp_path):
    from dishwash.fileio import publish_dir
    from dishwash.wash import _prepare_out

    out = tmp_path / "report"
    out.mkdir()
    (out / "report.json").write_text("{}")
    stage = _prepare_out(out)
    (stage / "report.json").write_text('{"new": 1}')
    publish_dir(stage, out)
    assert json.loads((out / "report.json").read_text()) == {"new": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]


def test_the_policys_task_puts_its_dish_in_the_scene():
    from dishwash.trial import trial_scenario

    scene = trial_scenario("lab", dishes="seen", task="wash_cup")
    assert [(d.name, d.dish) for d in scene.dishes] == [("cup", "yellow_cup")]
    unseen = trial_scenario("lab", dishes="unseen", task="wash_fork")
    assert [d.name for d in unseen.dishes] == ["fork"] and unseen.dishes[0].dish != "orange_fork"

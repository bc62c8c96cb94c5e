"""The demonstration synthesizer end to end, on small fast demos (few small cameras, 5 fps)."""

import json

import numpy as np
import pytest
from pydrake.math import RigidTransform

from dishwash.cli import main
from dishwash.recording.reader import open_recording
from dishwash.recording.synth import demo_scenario, synthesize_demo

from conftest import small

FPS = 5.0


def _demo(tmp_path_factory, task, cameras=4, width=96, height=72, kitchen="lab"):
    scenario = demo_scenario(small(kitchen), task, cameras=cameras, width=width, height=height,
                             fps=FPS, noise="realistic", seed=3)
    out = tmp_path_factory.mktemp(task) / "rec"
    synthesize_demo(scenario=scenario, task=task, out=out)
    return out


def _gt(root, name):
    return json.loads((root / "ground_truth" / name).read_text())


def _touching(frame, a, b):
    return sorted([a, b]) in frame["contacts"]


def test_reads_back_and_verifies(bowl_demo):
    rec = open_recording(bowl_demo)
    assert rec.camera_names == ["camera0", "camera1", "camera2", "camera3"]
    assert rec.meta.fps == FPS
    assert rec.meta.prompts["bowl"] == "a blue bowl"
    assert {"lever", "outlet", "hand"} <= set(rec.meta.prompts)
    assert 20 < rec.meta.duration_s < 60
    assert rec.verify() == 2 * 4 * rec.meta.frame_count
    # the calibration written carries the noise profile's error; the truth is kept apart
    truth = _gt(bowl_demo, "calibration.json")["cameras"]
    for cam, true in zip(rec.cameras, truth, strict=True):
        assert 0 < np.linalg.norm(cam.X_WC[:3, 3] - np.array(true["X_WC"])[:3, 3]) < 0.02


def test_starts_with_the_empty_kitchen(bowl_demo):
    rec = open_recording(bowl_demo)
    start, stop = rec.meta.empty_frames
    assert start == 0 and 0.7 <= stop / FPS <= 1.2
    labels = {v: int(k) for k, v in _gt(bowl_demo, "labels.json").items()}
    import cv2

    for i in range(stop):
        for cam in rec.camera_names:
            label = cv2.imread(str(bowl_demo / "ground_truth" / "labels" / cam / f"{i:06d}.png"),
                               cv2.IMREAD_UNCHANGED)
            assert not np.isin(label, [labels["bowl"], *[k for k, v in _label_names(bowl_demo)
                                                          if v == "human_hand"]]).any()
    frames = _gt(bowl_demo, "frames.json")
    assert frames[0]["hand"] is None and frames[0]["objects"]["bowl"] is None
    assert frames[stop]["objects"]["bowl"] is not None


def _label_names(root):
    return [(int(k), v) for k, v in _gt(root, "labels.json").items()]


def test_hand_visible_while_it_touches_the_bowl(bowl_demo):
    import cv2

    frames = _gt(bowl_demo, "frames.json")
    hand_labels = [k for k, v in _label_names(bowl_demo) if v == "human_hand"]
    touching = [i for i, f in enumerate(frames) if _touching(f, "bowl", "hand")]
    assert len(touching) > 10
    seen_most = 0
    for cam in open_recording(bowl_demo).camera_names:
        seen = sum(np.isin(cv2.imread(str(bowl_demo / "ground_truth" / "labels" / cam /
                                          f"{i:06d}.png"), cv2.IMREAD_UNCHANGED),
                           hand_labels).sum() > 10 for i in touching)
        seen_most += seen > 0.5 * len(touching)
    assert seen_most >= 2


@pytest.mark.parametrize("obj", ["lever", "bowl"])
def test_contacts_and_primitives_agree_with_the_script(bowl_demo, obj):
    primitives = _gt(bowl_demo, "primitives.json")
    mine = [p for p in primitives if p["object"] == obj]
    kinds = [p["type"] for p in mine]
    expected = ["make_contact", "maintain_contact", "break_contact"]
    assert kinds == expected * (2 if obj == "lever" else 1)
    for k in range(0, len(mine), 3):  # each interaction: make, maintain, break, end to end
        make, maintain, brk = mine[k:k + 3]
        assert make["end"] == maintain["start"] and maintain["end"] == brk["start"]
    frames = _gt(bowl_demo, "frames.json")
    tol = 1.5 / FPS
    for p in mine:
        inside = [f for f in frames if p["start"] + tol < f["t"] < p["end"] - tol]
        assert inside, p
        touching = [_touching(f, "hand", obj) for f in inside]
        if p["type"] == "maintain_contact":
            assert all(touching), p
        else:
            assert not any(touching), p


def test_the_bowl_is_washed_poured_and_placed(bowl_demo):
    frames = _gt(bowl_demo, "frames.json")
    assert frames[-1]["dirt_left"]["bowl"] == 0
    assert max(f["water_m3"]["bowl"] for f in frames) > 1e-4
    assert frames[-1]["water_m3"]["bowl"] == 0
    tilts = [np.degrees(np.arccos(np.clip(np.array(f["objects"]["bowl"])[2, 2], -1, 1)))
             for f in frames if f["objects"]["bowl"] is not None]
    assert max(tilts) > 120  # the wrist flip
    assert frames[-1]["water_on"] is False and any(f["water_on"] for f in frames)
    assert _touching(frames[-1], "bowl", "rack")
    X = RigidTransform(np.array(frames[-1]["objects"]["bowl"]))
    assert X.rotation().matrix()[2, 2] > 0.99  # upright


def test_in_the_air_the_bowl_touches_only_the_hand_and_the_water(bowl_demo):
    """From the lift to the rack, nothing but the hand and the stream touches the bowl (the
    pour after the rinse sweep once swung it into the sink's edge: the policy learned that
    contact, and the robot could not carry it)."""
    frames = _gt(bowl_demo, "frames.json")
    maintain = next(p for p in _gt(bowl_demo, "primitives.json")
                    if p["type"] == "maintain_contact" and p["object"] == "bowl")
    lifted = maintain["start"] + 1.0
    racked = min(f["t"] for f in frames if f["t"] > lifted and _touching(f, "bowl", "rack"))
    for f in frames:
        if lifted < f["t"] < racked:
            others = {x for pair in f["contacts"] if "bowl" in pair for x in pair} - {"bowl"}
            assert others <= {"hand", "water"}, (f["t"], others)


def test_held_bowl_moves_with_the_hand(bowl_demo):
    frames = _gt(bowl_demo, "frames.json")
    held = [f for f in frames if _touching(f, "bowl", "hand")]
    X_HO = [RigidTransform(np.array(f["hand"])).inverse().multiply(
        RigidTransform(np.array(f["objects"]["bowl"]))) for f in held]
    for X in X_HO[2:-2]:
        np.testing.assert_allclose(X.translation(), X_HO[2].translation(), atol=0.004)


@pytest.mark.parametrize("task, dish", [("wash_cup", "cup"), ("wash_fork", "fork")])
def test_other_tasks(tmp_path_factory, task, dish):
    root = _demo(tmp_path_factory, task, cameras=1, width=48, height=36)
    primitives = _gt(root, "primitives.json")
    assert [(p["type"], p["object"]) for p in primitives][3:6] == [
        ("make_contact", dish), ("maintain_contact", dish), ("break_contact", dish)]
    frames = _gt(root, "frames.json")
    maintain = primitives[4]
    inside = [f for f in frames if maintain["start"] + 0.3 < f["t"] < maintain["end"] - 0.3]
    assert all(_touching(f, "hand", dish) for f in inside)
    assert frames[-1]["dirt_left"][dish] == 0
    assert _touching(frames[-1], dish, "rack")


def test_same_seed_same_demo(tmp_path):
    outs = []
    for i in range(2):
        scenario = demo_scenario(small(), "wash_bowl", cameras=1, width=32, height=24, fps=2.0,
                                 noise="realistic", seed=9)
        outs.append(synthesize_demo(scenario=scenario, task="wash_bowl", out=tmp_path / str(i)))
    a, b = (json.loads((o / "ground_truth" / "frames.json").read_text()) for o in outs)
    assert a == b
    last = open_recording(outs[0]).meta.frame_count - 1
    for o in outs[1:]:
        np.testing.assert_array_equal(open_recording(o).read_depth("camera0", last),
                                      open_recording(outs[0]).read_depth("camera0", last))


def test_cli_demo_inspect_preview(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--scenario", "lab", "--task", "wash_bowl", "--out", str(out),
                 "--cameras", "2", "--fps", "2", "--width", "48", "--height", "36",
                 "--noise", "clean", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] > 40 and result["camera_frames_per_s"] > 0
    assert main(["inspect", str(out), "--verify"]) == 0
    printed = capsys.readouterr().out
    assert "2 cameras" in printed or "camera0 48x36, camera1 48x36" in printed
    video = tmp_path / "demo.mp4"
    assert main(["preview", str(out), "--out", str(video)]) == 0
    assert video.stat().st_size > 1000
    import cv2

    cap = cv2.VideoCapture(str(video))
    ok, first = cap.read()
    assert ok and first.shape[1] == 96  # two 48-pixel views side by side
    # a second run refuses to overwrite
    assert main(["demo", "--out", str(out), "--cameras", "1", "--fps", "1", "--width", "32",
                 "--height", "24"]) == 2
    assert "already exists" in capsys.readouterr().err


def test_contact_truth_is_on_the_touched_surface(bowl_demo):
    """Where the hand touches at each make contact, from SceneGraph's witness points: on the
    lever's handle, and on the bowl's wall near its rim."""
    from dishwash.world.dishes import get_dish

    truth = _gt(bowl_demo, "contacts.json")
    assert [c["object"] for c in truth] == ["lever", "bowl", "lever"]
    spec = get_dish("blue_bowl")
    for p in truth[1]["locations_O"]:
        assert 0.6 * spec.radius < np.hypot(p[0], p[1]) < spec.radius + 0.005
        assert 0.0 < p[2] < spec.height + 0.005
    assert all(len(c["locations_O"]) >= 1 for c in truth)


def test_two_processes_render_the_same_demo(tmp_path):
    # 320 x 240: at 48 x 36 a second process rendering from its scene's first context (which
    # renders camera0's rack a few pixels differently) made the same recording
    scenario = demo_scenario(small(), "wash_bowl", cameras=1, width=320, height=240, fps=1.0,
                             noise="realistic", seed=4)
    one, two = (synthesize_demo(scenario=scenario, task="wash_bowl", out=tmp_path / name,
                                parallel=parallel)
                for name, parallel in (("one", False), ("two", True)))
    files = sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file())
    assert len(files) > 3 * open_recording(one).meta.frame_count
    assert files == sorted(p.relative_to(two) for p in two.rglob("*") if p.is_file())
    for f in files:
        assert (one / f).read_bytes() == (two / f).read_bytes(), f

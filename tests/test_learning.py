"""The ModelBuilder system, the learning Diagram end to end, and its clear failures."""

import json
import shutil

import numpy as np
import pytest

from dishwash.cli import main
from dishwash.learning.pipeline import LearningError, learn, learning_diagram
from dishwash.learning.policy import load_policy
from dishwash.learning.scoring import score_learning
from dishwash.recording.format import RecordingError
from dishwash.recording.reader import open_recording
from dishwash.vision.fusion import Cloud
from dishwash.vision.models import ModelBuilder
from dishwash.vision.segmentation import make_segmenter


def _cloud(centre, n=200, size=0.05, seed=0):
    rng = np.random.default_rng(seed)
    p = np.asarray(centre) + rng.uniform(-size, size, (n, 3))
    return Cloud(p, np.full((n, 3), 0.5))


def test_model_builder_system():
    """The environment from the empty frames without the object's points; the object from
    the frames where the hand is away from it, in a world-aligned frame at its base."""
    from pydrake.systems.analysis import Simulator

    builder = ModelBuilder(["bowl", "cup"], environment_until=0.2, objects_until=0.4,
                           period=0.1)
    context = builder.CreateDefaultContext()
    simulator = Simulator(builder, context)
    counter = Cloud(np.column_stack([np.random.default_rng(1).uniform(-0.5, 0.5, (4000, 2)),
                                     np.full(4000, 0.9)]), np.full((4000, 3), 0.7))
    bowl = _cloud([0.2, 0.1, 0.95], seed=2)
    far_hand, near_hand = _cloud([-0.4, -0.4, 1.3], seed=3), _cloud([0.2, 0.1, 1.02], seed=4)
    for k, hand in enumerate([far_hand, far_hand, far_hand, far_hand, near_hand]):
        builder.GetInputPort("cloud").FixValue(
            context, Cloud.concatenate([counter, bowl if k < 3 else Cloud()]))
        clouds = {"bowl": _cloud([0.2, 0.1, 0.95], seed=10 + k), "hand": hand}
        builder.GetInputPort("object_clouds").FixValue(context, clouds)
        simulator.AdvanceTo(0.1 * k + 1e-6)
        models = builder.get_output_port().Eval(context)
        assert bool(models) == (k >= 4)
    assert set(models) == {"bowl", "environment"} and builder.missing(context) == ["cup"]
    bowl_model = models["bowl"]
    # Built from the four frames with the hand away (the fifth has it 2 cm above the bowl).
    origin = bowl_model.X_WO.translation()
    assert origin == pytest.approx([0.2, 0.1, 0.9], abs=0.01)
    assert np.allclose(bowl_model.X_WO.rotation().matrix(), np.eye(3))
    env = models["environment"].points_W()
    assert models["environment"].static and len(env) > 1000
    assert np.linalg.norm(env[:, :2] - [0.2, 0.1], axis=1).min() > 0.05  # bowl's points out


def test_learns_the_demonstrated_primitives(learn_demo, learned):
    result, out = learned
    truth = json.loads((learn_demo / "ground_truth" / "primitives.json").read_text())
    policy, root = load_policy(out)
    assert [(p["type"], p["object"]) for p in policy["primitives"]] == \
        [(p["type"], p["object"]) for p in truth]
    assert policy["provenance"]["segmenter"] == "color" and not policy["provenance"]["oracle"]
    assert policy["objects"]["bowl"]["symmetry"] == "z"
    assert policy["objects"]["lever"]["symmetry"] == "none"
    for name in ("bowl", "lever", "outlet"):
        assert (root / policy["objects"][name]["model"]["sdf"]).is_file()
    make_bowl = next(p for p in policy["primitives"]
                     if p["type"] == "make_contact" and p["object"] == "bowl")
    assert make_bowl["parameters"]["contact_locations_O"]
    maintain = next(p for p in policy["primitives"]
                    if p["type"] == "maintain_contact" and p["object"] == "bowl")
    withs = {e["with"] for e in maintain["parameters"]["events"]}
    assert "water" in withs and "environment" in withs  # rinsed; lifted and set down
    assert result.fitness["bowl"] > 0.5


def test_scores_against_the_ground_truth(learn_demo, learned, tmp_path):
    _, out = learned
    plot = tmp_path / "timeline.png"
    score = score_learning(policy_path=out, recording=learn_demo, plot=plot)
    assert score["sequence_match"]
    # 4 cameras at 5 fps: loose bounds; the README has the full-size figures.
    assert score["boundary_error_s"] < 0.8
    assert score["pose_add_s_median_m"] < 0.02
    assert score["contact_location_error_m"] < 0.05
    assert plot.stat().st_size > 10_000


def test_the_learned_policy_loads_in_drake(learned):
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    _, out = learned
    policy, root = load_policy(out)
    plant = MultibodyPlant(0.0)
    parser = Parser(plant)
    for obj in policy["objects"].values():
        parser.AddModels(str(root / obj["model"]["sdf"]))
    parser.AddModels(str(root / policy["environment"]["sdf"]))
    plant.Finalize()
    assert plant.HasBodyNamed("bowl") and plant.HasBodyNamed("environment")


def test_learning_diagram_ports(learn_demo):
    rec = open_recording(learn_demo)
    diagram, systems = learning_diagram(rec, make_segmenter("color"), dict(rec.meta.prompts),
                                        0.2)
    assert diagram.get_name() == "learning"
    assert set(systems) >= {"recording", "segmenter", "clouds", "models", "poses", "contacts",
                            "primitives"}


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def _leftovers(parent):
    return [p.name for p in parent.iterdir() if p.name.startswith(".")]


def _set_prompts(root, **prompts):
    meta = json.loads((root / "meta.json").read_text())
    meta["prompts"].update(prompts)
    (root / "meta.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("name, prompt, match", [
    ("plate", "the plate", r"meta.json: prompts.plate: .*names no colour"),  # unknown prompt
    ("mug", "a purple mug", r"mug \('a purple mug'\) not seen"),  # an object never seen
])
def test_bad_prompts_fail_and_leave_nothing(learn_demo, tmp_path, name, prompt, match):
    rec = _copy(learn_demo, tmp_path / "rec")
    _set_prompts(rec, **{name: prompt})
    with pytest.raises(LearningError, match=match):
        learn(recording=rec, out=tmp_path / "policy")
    assert not (tmp_path / "policy").exists() and not _leftovers(tmp_path)


def test_truncated_recording(learn_demo, tmp_path):
    rec = _copy(learn_demo, tmp_path / "rec")
    last = sorted((rec / "camera1" / "depth").iterdir())[-1]
    last.unlink()
    with pytest.raises(RecordingError, match="camera1"):
        learn(recording=rec, out=tmp_path / "policy")
    assert not (tmp_path / "policy").exists()


def test_corrupt_frame_leaves_no_policy(learn_demo, tmp_path):
    rec = _copy(learn_demo, tmp_path / "rec")
    frame = sorted((rec / "camera2" / "rgb").iterdir())[40]
    frame.write_bytes(frame.read_bytes()[:100])
    with pytest.raises(RecordingError, match=frame.name):
        learn(recording=rec, out=tmp_path / "policy")
    assert not (tmp_path / "policy").exists() and not _leftovers(tmp_path)


def test_cli_learn_error_is_a_message(learn_demo, tmp_path, capsys):
    rec = _copy(learn_demo, tmp_path / "rec")
    _set_prompts(rec, plate="the plate")
    assert main(["learn", str(rec), "--out", str(tmp_path / "policy")]) == 2
    err = capsys.readouterr().err
    assert "prompts.plate" in err and "Traceback" not in err


def test_cli_learn_without_grounded_sam_weights(learn_demo, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISHWASH_GSAM_WEIGHTS", raising=False)
    out = tmp_path / "policy"
    assert main(["learn", str(learn_demo), "--out", str(out), "--segmenter", "gsam"]) == 2
    assert "weights" in capsys.readouterr().err and not out.exists()

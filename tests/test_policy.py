import copy
import json

import pytest

from dishwash.learning.policy import PolicyError, PolicyWriter, load_policy


def _files(root):
    for name in ("bowl.sdf", "bowl.obj", "bowl_part00.obj", "env.sdf", "env.obj",
                 "env_part00.obj"):
        (root / name).write_text("x")


GOOD = {
    "task": "wash_bowl",
    "objects": {"bowl": {"prompt": "a blue bowl", "symmetry": "z", "model": {
        "sdf": "bowl.sdf", "visual": "bowl.obj", "parts": ["bowl_part00.obj"]},
        "X_WO_model": [[1, 0, 0, 0.2], [0, 1, 0, -0.4], [0, 0, 1, 0.9], [0, 0, 0, 1]]}},
    "environment": {"sdf": "env.sdf", "visual": "env.obj", "parts": ["env_part00.obj"]},
    "primitives": [{"type": "make_contact", "object": "bowl", "start": 1.0, "end": 2.0,
                    "parameters": {"contact_locations_O": [[0.07, 0, 0.05]]}}],
    "provenance": {"recording": "demo", "segmenter": "color", "oracle": False},
}


def test_round_trip(tmp_path):
    with PolicyWriter(tmp_path / "policy") as w:
        _files(w.root)
        out = w.commit(copy.deepcopy(GOOD))
    policy, root = load_policy(out)
    assert root == out and policy["version"] == 1 and policy["schema"] == "dishwash-policy"
    assert policy["primitives"][0]["type"] == "make_contact"
    assert [p.name for p in tmp_path.iterdir()] == ["policy"]


@pytest.mark.parametrize("change, field", [
    (lambda p: p.pop("primitives"), "missing field 'primitives'"),
    (lambda p: p["primitives"][0].update(type="grab"), "primitives[0]: field 'type'"),
    (lambda p: p["primitives"][0].update(object="cup"), "primitives[0]: field 'object'"),
    (lambda p: p["primitives"][0].update(end=0.5), "field 'end' is before 'start'"),
    (lambda p: p["objects"]["bowl"].update(symmetry="x"), "objects.bowl: field 'symmetry'"),
    (lambda p: p["objects"]["bowl"]["model"].update(sdf="nope.sdf"),
     "objects.bowl.model: field 'sdf'"),
    (lambda p: p["objects"]["bowl"].pop("X_WO_model"), "objects.bowl: missing field 'X_WO_model'"),
    (lambda p: p["objects"]["bowl"].update(X_WO_model=[[1, 0, 0]]),
     "objects.bowl: field 'X_WO_model' must be a 4x4 matrix"),
    (lambda p: p["objects"]["bowl"]["X_WO_model"][0].__setitem__(0, 2),
     "objects.bowl: field 'X_WO_model' is not a rigid transform"),
    (lambda p: p.update(version="1"), "field 'version' must be int"),
    (lambda p: p.update(schema="other"), "field 'schema'"),
])
def test_bad_policies_name_the_field(tmp_path, change, field):
    root = tmp_path / "policy"
    root.mkdir()
    _files(root)
    bad = {"schema": "dishwash-policy", "version": 1, **copy.deepcopy(GOOD)}
    change(bad)
    (root / "policy.json").write_text(json.dumps(bad))
    with pytest.raises(PolicyError, match=field.replace("[", r"\[").replace("]", r"\]")) as e:
        load_policy(root)
    assert str(root / "policy.json") in str(e.value)


def test_failed_write_leaves_nothing(tmp_path):
    bad = copy.deepcopy(GOOD)
    bad["primitives"][0]["type"] = "grab"
    with pytest.raises(PolicyError), PolicyWriter(tmp_path / "policy") as w:
        _files(w.root)
        w.commit(bad)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "policy").mkdir()
    with pytest.raises(FileExistsError):
        PolicyWriter(tmp_path / "policy")


def test_not_json(tmp_path):
    (tmp_path / "policy.json").write_text("{")
    with pytest.raises(PolicyError, match="not valid JSON"):
        load_policy(tmp_path)

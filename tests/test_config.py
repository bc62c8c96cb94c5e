import pytest

from dishwash.config import Scenario, ScenarioError, load_scenario, shipped_scenarios


def test_shipped_scenarios_load():
    assert {"lab", "home"} <= set(shipped_scenarios())
    lab = load_scenario("lab")
    assert isinstance(lab, Scenario)
    assert lab.kitchen == "lab" and lab.dishes[0].dish == "blue_bowl"
    assert lab.cameras.count == 8 and (lab.cameras.width, lab.cameras.height) == (640, 480)
    assert lab.plant_config.time_step == 0.001
    assert load_scenario("home").kitchen == "home"


def test_override_string():
    s = load_scenario("lab", "{random_seed: 7, cameras: {count: 3}}")
    assert s.random_seed == 7 and s.cameras.count == 3 and s.cameras.width == 640


def _write(tmp_path, text):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    return path


GOOD_DISH = "dishes: [{name: bowl, dish: blue_bowl, xyz: [0.2, -0.4]}]\n"


@pytest.mark.parametrize("text, field", [
    ("kitchen: castle\n" + GOOD_DISH, "kitchen"),
    ("kitchen: lab\ndishes: [{name: bowl, dish: gold_bowl, xyz: [0.2, -0.4]}]\n",
     "dishes[0].dish"),
    (GOOD_DISH, "kitchen"),
    ("kitchen: lab\ndishes: [{name: bowl, xyz: [0.2, -0.4]}]\n", "dishes[0].dish"),
    ("kitchen: lab\ndishes: [{name: bowl, dish: blue_bowl}]\n", "dishes[0].xyz"),
    ("kitchen: lab\n", "dishes"),
    ("kitchen: lab\nnoise: fuzzy\n" + GOOD_DISH, "noise"),
    ("kitchen: lab\nlever_angle: 3.0\n" + GOOD_DISH, "lever_angle"),
    ("kitchen: lab\ncameras: {count: 12}\n" + GOOD_DISH, "cameras.count"),
    ("kitchen: lab\nq0: [0, 0]\n" + GOOD_DISH, "q0"),
])
def test_bad_file_names_file_and_field(tmp_path, text, field):
    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as e:
        load_scenario(path)
    message = str(e.value)
    assert str(path) in message
    assert field in message


def test_unknown_key_names_file_and_key(tmp_path):
    path = _write(tmp_path, "kitchen: lab\nsink_colour: red\n" + GOOD_DISH)
    with pytest.raises(ScenarioError, match="sink_colour") as e:
        load_scenario(path)
    assert str(path) in str(e.value)


def test_valid_options_are_listed(tmp_path):
    path = _write(tmp_path, "kitchen: castle\n" + GOOD_DISH)
    with pytest.raises(ScenarioError, match="valid: home, lab"):
        load_scenario(path)


def test_missing_file():
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario("/nonexistent/scenario.yaml")

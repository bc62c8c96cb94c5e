import subprocess
import sys

import cv2

from dishwash.cli import main


def _small_scenario(tmp_path):
    path = tmp_path / "small.yaml"
    path.write_text("kitchen: lab\ndishes: [{name: bowl, dish: blue_bowl, xyz: [0.22, -0.45]}]\n"
                    "cameras: {count: 8, width: 160, height: 120}\n")
    return path


def test_scene_writes_a_picture(tmp_path, capsys):
    out = tmp_path / "views.png"
    assert main(["scene", "--scenario", str(_small_scenario(tmp_path)), "--out", str(out)]) == 0
    image = cv2.imread(str(out))
    assert image.shape == (240, 640, 3)  # 4 x 2 views of 160 x 120
    assert image.std() > 20  # not blank
    assert "8 views of the lab" in capsys.readouterr().out


def test_bad_scenario_is_a_clear_error(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text("kitchen: castle\ndishes: []\n")
    assert main(["scene", "--scenario", str(path), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "kitchen" in err and "Traceback" not in err
    assert not (tmp_path / "x.png").exists()


def test_diagrams(tmp_path):
    assert main(["diagrams", "--out", str(tmp_path)]) == 0
    dot = (tmp_path / "sim_station.dot").read_text()
    assert "plant" in dot and "fr3.position" in dot
    assert "camera0.rgb_image" in (tmp_path / "demo_scene.dot").read_text()
    execution = (tmp_path / "execution.dot").read_text()
    assert "executor" in execution and "retimer" in execution


def test_console_script_entry_point():
    result = subprocess.run([sys.executable, "-m", "dishwash.cli", "--help"],
                            capture_output=True, text=True, check=True)
    assert "scene" in result.stdout and "diagrams" in result.stdout


def test_bench_learn_needs_a_recording(capsys):
    assert main(["bench", "learn"]) == 2
    assert "needs a recording" in capsys.readouterr().err

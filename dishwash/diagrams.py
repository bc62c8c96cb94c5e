"""GraphViz renders of the top-level Diagrams, written to diagrams/."""

from __future__ import annotations

import logging
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from dishwash.config import load_scenario
from dishwash.learning.pipeline import learning_diagram
from dishwash.recording.format import CameraInfo, RecordingMeta
from dishwash.recording.reader import Recording
from dishwash.recording.synth import HAND_PROMPT, LEVER_PROMPT, OUTLET_PROMPT
from dishwash.vision.segmentation import ColorSegmenter
from dishwash.world.demo_scene import DemoScene
from dishwash.world.station import make_sim_station

log = logging.getLogger(__name__)
DIAGRAMS_DIR = Path(__file__).resolve().parent.parent / "diagrams"


def _learning(station) -> object:
    """The learning Diagram for a recording of the station's cameras (the recording's frames
    are not read to build it)."""
    cameras = [CameraInfo(c.name, c.width, c.height, c.K, c.X_WC, c.depth_unit)
               for c in station.camera_calibration()]
    prompts = {"bowl": "a blue bowl", "lever": LEVER_PROMPT, "outlet": OUTLET_PROMPT,
               "hand": HAND_PROMPT}
    meta = RecordingMeta(30.0, 2, [0.0, 1 / 30], prompts, (0, 1))
    rec = Recording(Path("recording"), cameras, meta, {}, "dishwash")
    diagram, _ = learning_diagram(rec, ColorSegmenter(), prompts, 1 / 30)
    return diagram


def _execution() -> object:
    """The execution Diagram on the lab with two small cameras, around a stand-in policy: a
    5 cm cube for each object's model and one primitive (the systems and their ports do not
    depend on the models, and nothing is simulated)."""
    from dishwash.manipulation.run import execution_diagram

    eye = np.eye(4).tolist()
    model = {"sdf": "cube.sdf", "visual": "cube.obj", "parts": []}
    prompts = {"bowl": "a blue bowl", "lever": LEVER_PROMPT, "outlet": OUTLET_PROMPT}
    policy = {
        "task": "wash_bowl",
        "objects": {o: {"prompt": p, "model": model, "symmetry": "none", "X_WO_model": eye}
                    for o, p in prompts.items()},
        "environment": model,
        "primitives": [{"type": "make_contact", "object": "lever", "start": 0.0, "end": 1.0,
                        "parameters": {"X_WO_start": eye}}],
    }
    scenario = load_scenario("lab", "{cameras: {count: 2, width: 160, height: 120}}")
    with tempfile.TemporaryDirectory(prefix="dishwash-diagram-") as tmp:
        trimesh.creation.box((0.05, 0.05, 0.05)).export(Path(tmp) / "cube.obj")
        diagram, _ = execution_diagram(policy, Path(tmp), scenario, work_dir=Path(tmp))
    return diagram


def write_diagrams(out_dir: Path = DIAGRAMS_DIR) -> list[Path]:
    """Writes `<name>.dot` for each top-level Diagram (and `<name>.svg` where GraphViz's `dot`
    is installed). Returns the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    scenario = load_scenario("lab")
    station = make_sim_station(scenario=scenario)
    diagrams = {"sim_station": station, "demo_scene": DemoScene(scenario),
                "learning": _learning(station), "execution": _execution()}
    written = []
    for name, diagram in diagrams.items():
        dot = out_dir / f"{name}.dot"
        dot.write_text(diagram.GetGraphvizString(max_depth=1))
        written.append(dot)
        if shutil.which("dot"):
            svg = dot.with_suffix(".svg")
            subprocess.run(["dot", "-Tsvg", str(dot), "-o", str(svg)], check=True)
            written.append(svg)
        else:
            log.warning("GraphViz 'dot' not found: wrote %s only", dot.name)
    return written

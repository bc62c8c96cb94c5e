"""GraphViz renders of the top-level Diagrams, written to diagrams/."""

from __future__ import annotations

import logging
import shutil
import subprocess
from pathlib import Path

from dishwash.config import load_scenario
from dishwash.world.demo_scene import DemoScene
from dishwash.world.station import make_sim_station

log = logging.getLogger(__name__)
DIAGRAMS_DIR = Path(__file__).resolve().parent.parent / "diagrams"


def write_diagrams(out_dir: Path = DIAGRAMS_DIR) -> list[Path]:
    """Writes `<name>.dot` for each top-level Diagram (and `<name>.svg` where GraphViz's `dot`
    is installed). Returns the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    scenario = load_scenario("lab")
    diagrams = {"sim_station": make_sim_station(scenario=scenario),
                "demo_scene": DemoScene(scenario)}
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

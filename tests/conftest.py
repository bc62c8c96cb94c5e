import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dishwash.config import load_scenario  # noqa: E402


def small(name: str = "lab", cameras: int = 2, width: int = 160, height: int = 120,
          extra: str = ""):
    """A shipped scenario with few, small cameras (fast to render)."""
    override = f"{{cameras: {{count: {cameras}, width: {width}, height: {height}}}{extra}}}"
    return load_scenario(name, override)


@pytest.fixture(params=["lab", "home"])
def kitchen_name(request):
    return request.param


@pytest.fixture(autouse=True)
def _asset_cache(tmp_path_factory, monkeypatch):
    """Generated meshes go to one cache per test session, not the user's home."""
    monkeypatch.setenv("DISHWASH_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


def _bowl_demo(tmp_path_factory, folder: str, width: int, height: int):
    """A wash_bowl demonstration in the lab: 4 cameras at width x height, 5 fps, realistic
    noise, seed 3."""
    from dishwash.recording.synth import demo_scenario, synthesize_demo

    scenario = demo_scenario(small("lab"), "wash_bowl", cameras=4, width=width, height=height,
                             fps=5.0, noise="realistic", seed=3)
    out = tmp_path_factory.mktemp(folder) / "rec"
    synthesize_demo(scenario=scenario, task="wash_bowl", out=out)
    return out


@pytest.fixture(scope="session")
def learn_demo(tmp_path_factory):
    """A small wash_bowl demonstration for learning (4 cameras, 320 x 240, 5 fps, realistic
    noise): the configuration of `dishwash wash --quick`."""
    return _bowl_demo(tmp_path_factory, "learn", 320, 240)


@pytest.fixture(scope="session")
def bowl_demo(learn_demo):
    """The small synthetic wash_bowl demonstration the recording, segmentation and contact
    tests read: `learn_demo` itself (a second one at 96 x 72 took 70-140 s of rendering
    here, a tenth of the suite, for tests that hold at either size)."""
    return learn_demo


@pytest.fixture(scope="session")
def learned(learn_demo, tmp_path_factory):
    """The policy learned from `learn_demo` (colour segmenter): (Learned, its directory)."""
    from dishwash.learning.pipeline import learn

    out = tmp_path_factory.mktemp("policy") / "policy"
    return learn(recording=learn_demo, out=out, segmenter="color"), out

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

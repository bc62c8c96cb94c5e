"""Scenarios: one typed YAML file drives the station, the demo synthesizer and evaluations.

`load_scenario("lab")` reads a scenario shipped with the package; any other argument is a
path. The YAML is read with Drake's `yaml_load_typed` into `Scenario`; names are then checked
against the kitchen and dish catalogues, and every error names the file and the field.
"""


from dataclasses import dataclass, field
from pathlib import Path

from pydrake.common.yaml import yaml_load_data, yaml_load_typed
from pydrake.multibody.plant import MultibodyPlantConfig

from dishwash.world.cameras import CameraRig
from dishwash.world.dishes import DISHES
from dishwash.world.fr3 import Q_READY
from dishwash.world.kitchens import KITCHENS

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
NOISE_PROFILES = ("clean", "realistic")


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the file and the field."""


@dataclass
class DishPlacement:
    """One dish in the scene. `xyz` is its base centre in the world; with two numbers the
    dish stands on the counter."""

    name: str = ""
    dish: str = ""
    xyz: list[float] = field(default_factory=list)
    rpy_deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


def _default_plant_config() -> MultibodyPlantConfig:
    return MultibodyPlantConfig(time_step=0.001, contact_model="point",
                                discrete_contact_approximation="lagged")


@dataclass
class Scenario:
    kitchen: str = "lab"
    dishes: list[DishPlacement] = field(default_factory=list)
    lever_angle: float = 0.0  # initial faucet lever angle (rad)
    q0: list[float] = field(default_factory=lambda: [float(x) for x in Q_READY])
    cameras: CameraRig = field(default_factory=CameraRig)
    noise: str = "realistic"
    random_seed: int = 0
    plant_config: MultibodyPlantConfig = field(default_factory=_default_plant_config)


REQUIRED = {"kitchen": (), "dishes": ("name", "dish", "xyz")}


def shipped_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def _resolve(name_or_path) -> Path:
    if isinstance(name_or_path, str) and name_or_path in shipped_scenarios():
        return SCENARIO_DIR / f"{name_or_path}.yaml"
    path = Path(name_or_path)
    if not path.is_file():
        raise ScenarioError(
            f"{path}: no such scenario file (shipped: {', '.join(shipped_scenarios())})")
    return path


def _check_required(path: Path, raw) -> None:
    if not isinstance(raw, dict):
        raise ScenarioError(f"{path}: expected a mapping of fields at the top level")
    for key in REQUIRED:
        if key not in raw:
            raise ScenarioError(f"{path}: missing field '{key}'")
    if not isinstance(raw["dishes"], list):
        raise ScenarioError(f"{path}: field 'dishes' must be a list")
    for i, entry in enumerate(raw["dishes"]):
        if not isinstance(entry, dict):
            raise ScenarioError(f"{path}: field 'dishes[{i}]' must be a mapping")
        for sub in REQUIRED["dishes"]:
            if sub not in entry:
                raise ScenarioError(f"{path}: missing field 'dishes[{i}].{sub}'")


def _validate(path: Path, s: Scenario) -> None:
    if s.kitchen not in KITCHENS:
        raise ScenarioError(f"{path}: field 'kitchen': unknown kitchen {s.kitchen!r}; "
                            f"valid: {', '.join(sorted(KITCHENS))}")
    names = set()
    for i, d in enumerate(s.dishes):
        if d.dish not in DISHES:
            raise ScenarioError(f"{path}: field 'dishes[{i}].dish': unknown dish {d.dish!r}; "
                                f"valid: {', '.join(sorted(DISHES))}")
        if not d.name.isidentifier() or d.name in names or d.name in ("kitchen", "fr3", "hand"):
            raise ScenarioError(f"{path}: field 'dishes[{i}].name': {d.name!r} must be a "
                                "unique identifier other than kitchen, fr3, hand")
        names.add(d.name)
        if len(d.xyz) not in (2, 3) or len(d.rpy_deg) != 3:
            raise ScenarioError(f"{path}: field 'dishes[{i}].xyz' needs 2 or 3 numbers and "
                                "'rpy_deg' 3")
    if s.noise not in NOISE_PROFILES:
        raise ScenarioError(f"{path}: field 'noise': unknown profile {s.noise!r}; "
                            f"valid: {', '.join(NOISE_PROFILES)}")
    if len(s.q0) != 7:
        raise ScenarioError(f"{path}: field 'q0' needs 7 joint angles, got {len(s.q0)}")
    if not 1 <= s.cameras.count <= 8:
        raise ScenarioError(f"{path}: field 'cameras.count' must be 1..8, got {s.cameras.count}")
    if s.plant_config.contact_model != "point":
        raise ScenarioError(f"{path}: field 'plant_config.contact_model' must be 'point' "
                            "(the dishes' thin walls are boxes for point contact)")
    lo, hi = KITCHENS[s.kitchen].lever_range
    if not lo <= s.lever_angle <= hi:
        raise ScenarioError(f"{path}: field 'lever_angle' must lie in [{lo:.3g}, {hi:.3g}]")


def load_scenario(name_or_path, overrides: str | None = None) -> Scenario:
    """The scenario `name_or_path` (a shipped name or a YAML file), then an inline YAML
    override string (e.g. "{random_seed: 3}")."""
    path = _resolve(name_or_path)
    try:
        raw = yaml_load_data(path.read_text())
        _check_required(path, raw)
        scenario = yaml_load_typed(schema=Scenario, filename=str(path))
        if overrides:
            scenario = yaml_load_typed(schema=Scenario, data=overrides, defaults=scenario)
    except ScenarioError:
        raise
    except Exception as e:  # Drake's YAML reader: unknown key, wrong type, bad syntax
        raise ScenarioError(f"{path}: {e}") from None
    _validate(path, scenario)
    return scenario

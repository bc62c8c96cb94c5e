"""dishwash: learning a multi-step manipulation task from a single human demonstration."""

from pathlib import Path

__version__ = "0.3.0"

#: The repository's models/ folder (the FR3 and its hand).
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"

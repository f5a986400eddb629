"""Where the files shipped with the project live (``assets/`` beside the packages)."""
from __future__ import annotations

from pathlib import Path

ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"
DATASET_PRESETS_DIR = ASSETS_DIR / "presets"          # dataset presets, NAME.yaml
PIPELINE_PRESETS_DIR = ASSETS_DIR / "pipelines"       # pipeline presets, NAME.yaml
PAPER_RESULTS = PIPELINE_PRESETS_DIR / "paper_results.yaml"
ICBIN_PLAIN_MODELS_DIR = ASSETS_DIR / "icbin" / "models"    # the plain built-in IC-BIN stand-ins (preset icbinplain)

"""Where the project keeps what it computes once per machine (convex decompositions, symmetry
checks): ``$DLTPOSE_CACHE_DIR/NAME``, else ``$XDG_CACHE_HOME/dltpose/NAME``, else
``~/.cache/dltpose/NAME``. The one place that spells this rule."""
from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV = "DLTPOSE_CACHE_DIR"


def cache_dir(name: str) -> Path:
    """The cache folder ``name`` (not created)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser() / name
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "dltpose" / name

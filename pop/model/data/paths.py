"""Where the built dataset lives: ``$POP_DATA_DIR``, else ``./data``."""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_DATA_DIR = "data"  # relative to the working directory; ignored by git


def default_data_dir() -> Path:
    """The dataset directory: ``$POP_DATA_DIR`` when set, else ``DEFAULT_DATA_DIR``."""
    return Path(os.environ.get("POP_DATA_DIR", DEFAULT_DATA_DIR))

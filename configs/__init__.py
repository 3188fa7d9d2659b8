"""Every number of the paper, once: YAML task and trainer configs, and the NEAT config file.

``load("grid")`` returns the dict of ``configs/grid.yaml``; ``path("neat.ini")`` the path of a
file shipped here. Trainer configs name the task config they use under ``task:``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

CONFIG_DIR = Path(__file__).resolve().parent


def path(name: str) -> Path:
    """Path of a config file shipped in this folder (``"neat.ini"``, ``"grid.yaml"``)."""
    p = CONFIG_DIR / name
    if not p.is_file():
        available = sorted(q.name for q in CONFIG_DIR.iterdir() if q.suffix in {".yaml", ".ini"})
        raise ValueError(f"no config file {name!r} in {CONFIG_DIR}; available: {available}")
    return p


def load(name: str) -> dict[str, Any]:
    """Load ``configs/<name>.yaml`` (or a path to any YAML file) as a dict."""
    p = Path(name)
    if p.suffix not in {".yaml", ".yml"}:
        p = path(f"{name}.yaml")
    elif not p.is_file():
        p = path(p.name)
    with open(p) as f:
        data = yaml.safe_load(f)
    if not isinstance(data, dict):
        raise ValueError(f"config {p} must hold a mapping at top level, got {type(data).__name__}")
    return data

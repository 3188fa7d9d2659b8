"""Race maps shipped with the package, drawn the way the pygame NEAT car tutorial's users draw theirs.

Each map is a PNG in this folder (white = off-track, anything else is road; see
:meth:`envs.tracks.Track.from_png`) made by a generator module of the same name, which paints it
deterministically from named constants, so the picture can be checked against, and remade from, its
source. :func:`path` finds a map by name for ``CarEnv(track=str(path(name)))`` or
``python -m envs.car --track ...``; ``python -m envs.maps`` paints them all again.

* ``tutorial`` (:mod:`envs.maps.tutorial`): 2000 x 2080 px, one hand-brushed loop of uneven width with
  hairpins and S-bends and a chequered start line; the car starts at the tutorial's (860, 950), heading +x.

Example::

    >>> from envs.maps import path
    >>> path("tutorial").name
    'tutorial.png'
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from PIL import Image

NAMES = ("tutorial",)  # every shipped map; each is a module envs.maps.<name> with draw() and a <name>.png here
FOLDER = Path(__file__).resolve().parent


def _check(name: str) -> str:
    if name not in NAMES:
        raise ValueError(f"unknown map {name!r}; the shipped maps are {', '.join(NAMES)}")
    return name


def path(name: str) -> Path:
    """The shipped PNG of map ``name`` (inside the installed package). Raises ValueError for an unknown name
    and FileNotFoundError, saying how to make it, when the PNG is missing."""
    file = FOLDER / f"{_check(name)}.png"
    if not file.is_file():
        raise FileNotFoundError(f"map {name!r}: {file} is missing; paint it with `python -m envs.maps {name}`")
    return file


def draw(name: str) -> Image.Image:
    """Paint map ``name`` afresh with its generator (:func:`envs.maps.<name>.draw`)."""
    return importlib.import_module(f"{__name__}.{_check(name)}").draw()


def write(name: str, folder=None) -> Path:
    """Paint map ``name`` and save it as ``<folder>/<name>.png`` (default: this package's folder, where
    :func:`path` finds it). Returns the file's path."""
    out = (FOLDER if folder is None else Path(folder)) / f"{_check(name)}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    draw(name).save(out, optimize=True)
    return out


__all__ = ["NAMES", "draw", "path", "write"]

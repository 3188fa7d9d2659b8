"""Command-line pieces the trainers share: a parser whose errors are one line, and typed arguments."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line errors: ``SystemExit("<prog>: error: <message>")``, no usage block, no traceback."""

    def error(self, message):
        raise SystemExit(f"{self.prog}: error: {message}")


def _checked(text: str, cast: Callable[[str], float], ok: Callable[[float], bool], expected: str):
    """``cast(text)`` if it parses and passes ``ok``; else an ``ArgumentTypeError`` naming ``expected``."""
    try:
        value = cast(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An argparse type: an integer > 0."""
    return _checked(text, int, lambda v: v > 0, "a positive integer")


def non_negative_int(text: str) -> int:
    """An argparse type: an integer >= 0."""
    return _checked(text, int, lambda v: v >= 0, "an integer >= 0")


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    return _checked(text, float, lambda v: math.isfinite(v) and v > 0, "a finite number > 0")


def unit_float(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    return _checked(text, float, lambda v: 0.0 <= v <= 1.0, "a number in [0, 1]")


def writable_dir(path: Path, prog: str) -> Path:
    """Create ``path`` and check it can be written; otherwise exit with a one-line ``prog: error``."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise SystemExit(f"{prog}: error: cannot write to --out {str(path)!r}: {exc.strerror or exc}") from None
    return path

"""Command-line pieces every trainer shares: one-line errors with exit code 2, and checked argument types.

Every trainer and sub-command follows one convention: a bad value is reported as a single line
``PROG: error: MESSAGE`` on stderr, exit code 2 (argparse's own code for usage errors), with no usage
block and no traceback, and nothing is written. Errors found after parsing (an env constructor's
``ValueError``, a bad run directory) go through :func:`fail` so they look the same.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

import torch
import yaml

SEED_MAX = 2**31 - 1


def fail(prog: str, message: str) -> NoReturn:
    """Print ``prog: error: message`` (one line) to stderr and exit with code 2."""
    print(f"{prog}: error: {' '.join(str(message).split())}", file=sys.stderr)
    raise SystemExit(2)


class OneLineParser(argparse.ArgumentParser):
    """argparse whose ``--help`` shows every default and whose errors are one line with exit code 2."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        fail(self.prog, message)


def _checked(text: str, cast: Callable[[str], float], ok: Callable[[float], bool], expected: str):
    """``cast(text)`` if it parses and passes ``ok``; else an ``ArgumentTypeError`` naming ``expected``."""
    try:
        value = cast(text)
    except (ValueError, OverflowError):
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


def non_negative_float(text: str) -> float:
    """An argparse type: a finite number >= 0."""
    return _checked(text, float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")


def unit_float(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    return _checked(text, float, lambda v: 0.0 <= v <= 1.0, "a number in [0, 1]")


def seed_int(text: str) -> int:
    """An argparse type: a seed in [0, 2**31 - 1] (every generator of a run is derived from it)."""
    return _checked(text, int, lambda v: 0 <= v <= SEED_MAX, f"a seed in [0, {SEED_MAX}]")


def check_device(name: str) -> str:
    """``name`` if it is a torch device this machine has; otherwise ``ValueError`` saying what is missing."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise ValueError(f"expected a torch device such as cpu or cuda, got {name!r}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} asked for, but CUDA is not available on this machine")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device {name!r} asked for, but this machine has {torch.cuda.device_count()} GPU(s)")
    elif device.type == "mps":
        if not torch.backends.mps.is_available():
            raise ValueError(f"device {name!r} asked for, but MPS is not available on this machine")
    elif device.type != "cpu":
        raise ValueError(f"expected a device of type cpu, cuda or mps, got {name!r}")
    return name


def device_arg(text: str) -> str:
    """An argparse type: a torch device this machine has (``cuda`` on a CPU-only machine is refused)."""
    try:
        return check_device(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def yaml_file(text: str) -> dict:
    """An argparse type: a readable YAML file holding a mapping, returned as a dict."""
    try:
        with open(text) as f:
            data = yaml.safe_load(f)
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"cannot read {text!r}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        at = f" at line {where.line + 1}" if where is not None else ""
        raise argparse.ArgumentTypeError(f"{text!r} is not valid YAML{at}") from None
    if not isinstance(data, dict):
        raise argparse.ArgumentTypeError(f"{text!r} must hold a mapping of config keys, got {type(data).__name__}")
    return data


def writable_dir(path: Path | str, prog: str) -> Path:
    """Create ``path`` and check it can be written; otherwise exit with a one-line ``prog: error`` (code 2)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        fail(prog, f"--out {str(path)!r} is a file, expected a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        fail(prog, f"cannot write to --out {str(path)!r}: {exc.strerror or exc}")
    return path


def distinct_seeds(seeds: list[int], prog: str) -> list[int]:
    """``--seeds`` in increasing order; a seed given twice exits with a one-line ``prog: error`` (code 2)."""
    twice = sorted({k for k in seeds if seeds.count(k) > 1})
    if twice:
        fail(prog, f"--seeds {' '.join(map(str, seeds))}: seed {twice[0]} appears twice; expected distinct seeds")
    return sorted(seeds)

"""Experiments made of units: one unit is one trainer run in its own run directory.

A compare or sweep is a list of :class:`Unit` (a trainer, its arguments, its run directory) handed to
:func:`run_units`, which skips units that finished, resumes units that have a checkpoint, retries a
failing unit once and reports it without stopping the others, and logs each unit to its own file.
The grids of each trainer's compare and sweep follow in sections of their own.
"""

from __future__ import annotations

import contextlib
import importlib
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from trainers.rundir import METRICS, RunDir, RunError

TRAINERS = ("qtable", "neat", "dqn")


@dataclass
class Unit:
    """One trainer run: ``python -m trainers.<trainer> <argv> --out <out>``."""

    name: str
    trainer: str
    argv: list[str]
    out: Path
    meta: dict = field(default_factory=dict)  # what the report needs to place the unit (arm, seed, noise)

    def __post_init__(self):
        if self.trainer not in TRAINERS:
            raise ValueError(f"unit {self.name!r}: trainer must be one of {TRAINERS}, got {self.trainer!r}")
        self.out = Path(self.out)


def run_unit(unit: Unit) -> dict:
    """Run (or reuse, or resume) one unit in this process; its output goes to ``out/unit.log``."""
    run = RunDir(unit.out)
    if run.finished():
        return {"status": "reused", "error": None, "metrics": run.read_json(METRICS), "wall_s": 0.0}
    main = importlib.import_module(f"trainers.{unit.trainer}").main
    unit.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(unit.out / "unit.log", "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        argv = ["--resume", str(unit.out)] if run.has_checkpoint() else [*unit.argv, "--out", str(unit.out),
                                                                         "--overwrite"]
        print(f"$ python -m trainers.{unit.trainer} {' '.join(argv)}", flush=True)
        metrics = main(argv)
    return {"status": "done", "error": None, "metrics": metrics, "wall_s": time.perf_counter() - start}


def _attempt(unit: Unit, retries: int) -> dict:
    errors = []
    for _ in range(retries + 1):
        try:
            return run_unit(unit)
        except (Exception, SystemExit) as exc:  # a unit's failure must not stop the others
            last = traceback.format_exception_only(type(exc), exc)[-1].strip()
            errors.append(f"{type(exc).__name__}: {last}" if isinstance(exc, SystemExit) else last)
    return {"status": "failed", "error": " | ".join(errors), "metrics": None, "wall_s": 0.0}


def run_units(units: list[Unit], progress: bool = True, retries: int = 1) -> dict[str, dict]:
    """Run every unit (see the module docstring); returns ``{name: {status, error, metrics, wall_s}}``."""
    names = [u.name for u in units]
    if len(set(names)) != len(names):
        raise ValueError(f"unit names must be unique, got duplicates in {names}")
    results = {}
    for unit in tqdm(units, desc="units", unit="unit", disable=not progress):
        results[unit.name] = _attempt(unit, retries)
    return results


def unit_metrics(unit: Unit) -> dict:
    """A finished unit's ``metrics.json`` (``RunError`` naming the file if it is missing or corrupt)."""
    return RunDir(unit.out).read_json(METRICS)


__all__ = ["Unit", "run_unit", "run_units", "unit_metrics", "RunError"]

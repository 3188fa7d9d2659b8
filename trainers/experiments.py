"""Experiments made of units: one unit is one trainer run in its own run directory.

A compare or sweep is a list of :class:`Unit` (a trainer, its arguments, its run directory) handed to
:func:`run_units`, which skips units that finished, resumes units that have a checkpoint, retries a
failing unit once and reports it without stopping the others, and logs each unit to its own file,
in this process or on Ray (local cores, or a cluster). Ray core tasks rather than Ray Tune: a unit is a
fixed run with its own run directory, checkpoint and resume, not a trial of a search, so each unit is
one task of one CPU and the run directories stay the record of what finished.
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
        if self.trainer not in TRAINERS and not all(part.isidentifier() for part in self.trainer.split(".")):
            raise ValueError(f"unit {self.name!r}: trainer must be one of {TRAINERS} or a module path, "
                             f"got {self.trainer!r}")
        self.out = Path(self.out)

    @property
    def module(self) -> str:
        return f"trainers.{self.trainer}" if self.trainer in TRAINERS else self.trainer


def run_unit(unit: Unit) -> dict:
    """Run (or reuse, or resume) one unit in this process; its output goes to ``out/unit.log``."""
    run = RunDir(unit.out)
    if run.finished():
        return {"status": "reused", "error": None, "metrics": run.read_json(METRICS), "wall_s": 0.0}
    main = importlib.import_module(unit.module).main
    unit.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(unit.out / "unit.log", "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        argv = ["--resume", str(unit.out)] if run.has_checkpoint() else [*unit.argv, "--out", str(unit.out),
                                                                         "--overwrite"]
        print(f"$ python -m {unit.module} {' '.join(argv)}", flush=True)
        metrics = main(argv)
    return {"status": "done", "error": None, "metrics": metrics, "wall_s": time.perf_counter() - start}


def _attempt(unit: Unit, retries: int) -> dict:
    errors = []
    for _ in range(retries + 1):
        try:
            return run_unit(unit)
        except (Exception, SystemExit) as exc:  # a unit's failure must not stop the others
            errors.append(_describe(exc))
    return {"status": "failed", "error": " | ".join(errors), "metrics": None, "wall_s": 0.0}


def _describe(exc: BaseException) -> str:
    last = traceback.format_exception_only(type(exc), exc)[-1].strip()
    return f"{type(exc).__name__}: {last}" if isinstance(exc, SystemExit) else last


def _ray_unit(unit: Unit, threads: int) -> dict:
    """A unit inside a Ray worker: one torch thread (the worker owns one CPU), errors raised so Ray retries."""
    import torch

    torch.set_num_threads(threads)
    try:
        return run_unit(unit)
    except SystemExit as exc:  # a trainer's one-line CLI error: make it an exception Ray can retry and report
        raise RuntimeError(f"{unit.name}: exited with {exc.code}") from None


def run_units(units: list[Unit], workers: int = 0, address: str | None = None, progress: bool = True,
              retries: int = 1) -> dict[str, dict]:
    """Run every unit (see the module docstring); returns ``{name: {status, error, metrics, wall_s}}``.

    ``workers=0`` and no ``address``: one after another in this process. Otherwise on Ray, one CPU and one
    torch thread per unit: ``address=None`` starts a local Ray with ``workers`` CPUs; ``"auto"`` or
    ``"ray://HOST:PORT"`` joins a cluster (every node needs this package installed and must see the run
    directories at the same path). A unit that raises, or whose worker process dies, is retried
    ``retries`` times and then reported as failed; the other units still run.
    """
    names = [u.name for u in units]
    if len(set(names)) != len(names):
        raise ValueError(f"unit names must be unique, got duplicates in {names}")
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers!r}")
    if workers == 0 and address is None:
        return {u.name: _attempt(u, retries) for u in tqdm(units, desc="units", unit="unit", disable=not progress)}
    return _run_on_ray(units, workers, address, progress, retries)


def _run_on_ray(units: list[Unit], workers: int, address: str | None, progress: bool, retries: int) -> dict:
    import os

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    started = not ray.is_initialized()
    if started:
        env = {"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}}
        if address is None:
            ray.init(num_cpus=max(workers, 1), include_dashboard=False, log_to_driver=False, runtime_env=env)
        else:
            ray.init(address=address, log_to_driver=False, runtime_env=env)
    task = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=True)(_ray_unit)
    results: dict[str, dict] = {}
    try:
        pending = {task.remote(u, 1): u for u in units}
        with tqdm(total=len(units), desc="units", unit="unit", disable=not progress) as bar:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                unit = pending.pop(done[0])
                try:
                    results[unit.name] = ray.get(done[0])
                except Exception as exc:  # the unit failed on every try (an exception, or its worker died)
                    cause = getattr(exc, "cause", None) or exc
                    results[unit.name] = {"status": "failed", "error": _describe(cause).splitlines()[-1],
                                          "metrics": None, "wall_s": 0.0}
                bar.set_postfix_str(f"{unit.name}: {results[unit.name]['status']}")
                bar.update()
    finally:
        if started:
            ray.shutdown()
    return {u.name: results[u.name] for u in units}


def unit_metrics(unit: Unit) -> dict:
    """A finished unit's ``metrics.json`` (``RunError`` naming the file if it is missing or corrupt)."""
    return RunDir(unit.out).read_json(METRICS)


__all__ = ["Unit", "run_unit", "run_units", "unit_metrics", "RunError"]

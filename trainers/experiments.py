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

from trainers.rundir import METRICS, RunDir, RunError, holds_files, json_ready, read_json, write_json

TRAINERS = ("qtable", "neat", "dqn")


@dataclass
class Unit:
    """One trainer run: ``python -m trainers.<trainer> <argv> --out <out>``. With ``seeds``, the run of several
    seeds side by side (the trainer's ``--seeds``): each seed's run directory is ``out/seed-<k>``."""

    name: str
    trainer: str
    argv: list[str]
    out: Path
    meta: dict = field(default_factory=dict)  # what the report needs to place the unit (arm, seed, noise)
    seeds: list[int] | None = None

    def __post_init__(self):
        if self.trainer not in TRAINERS and not all(part.isidentifier() for part in self.trainer.split(".")):
            raise ValueError(f"unit {self.name!r}: trainer must be one of {TRAINERS} or a module path, "
                             f"got {self.trainer!r}")
        self.out = Path(self.out)

    @property
    def module(self) -> str:
        return f"trainers.{self.trainer}" if self.trainer in TRAINERS else self.trainer

    def runs(self) -> list[tuple[dict, Path]]:
        """``(meta, run directory)`` of each run the unit makes: itself, or one per seed (``meta["seed"]`` its seed)."""
        if self.seeds is None:
            return [(self.meta, self.out)]
        return [(self.meta | {"seed": k}, self.out / f"seed-{k}") for k in self.seeds]


UNIT_FILE = "unit.json"  # in a unit's directory: the trainer and arguments its runs were made with


class UnitMismatch(RunError):
    """A unit's directory holds runs made with other arguments than the unit's (another scale, other flags)."""


def finished(unit: Unit) -> bool:
    """Whether every run of ``unit`` has finished (its ``metrics.json`` written)."""
    return all(RunDir(path).finished() for _, path in unit.runs())


def flag_values(argv: list[str]) -> dict[str, tuple[str, ...]]:
    """``["--a", "1", "--b", "x", "y", "--c"]`` -> ``{"--a": ("1",), "--b": ("x", "y"), "--c": ()}``."""
    flags: dict[str, tuple[str, ...]] = {}
    key = None
    for word in argv:
        if word.startswith("--"):
            key = word
            flags[key] = ()
        elif key is not None:
            flags[key] += (word,)
    return flags


def mismatch(unit: Unit) -> str | None:
    """Why the runs in ``unit.out`` are not the unit's, or ``None`` when they are: ``unit.json`` records the trainer
    and arguments the directory's runs were made with; a directory without it (or with another trainer or other
    arguments) holds runs of unknown or other provenance, never reused as the unit's."""
    path = unit.out / UNIT_FILE
    if not path.is_file():
        return f"{path} is missing: the runs in {unit.out} were not made by this unit"
    try:
        made = read_json(path)
        trainer, argv = made["trainer"], made["argv"]
        if not isinstance(trainer, str) or not isinstance(argv, list) or not all(isinstance(w, str) for w in argv):
            raise TypeError("trainer must be a string and argv a list of strings")
    except (RunError, KeyError, TypeError) as e:
        return f"{path}: not a unit record ({e})"
    if trainer != unit.trainer:
        return f"{path}: made by trainer {trainer!r}, the unit runs {unit.trainer!r}"
    old, new = flag_values(argv), flag_values(unit.argv)
    differ = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
    if differ:
        shown = "; ".join(f"{k} {' '.join(old[k]) if k in old else '(absent)'} -> "
                          f"{' '.join(new[k]) if k in new else '(absent)'}" for k in differ[:4])
        return f"{unit.out}: its runs were made with other flags ({shown}{'; ...' if len(differ) > 4 else ''})"
    return None


def refuse_mismatched(units: list[Unit]) -> None:
    """Raise :class:`UnitMismatch` (one line: the first such unit, and how many) when any unit's directory holds
    runs it did not make (:func:`mismatch`)."""
    bad = [(u, why) for u in units if u.out.is_dir() and holds_files(u.out) and (why := mismatch(u))]
    if bad:
        more = f" (and {len(bad) - 1} more units)" if len(bad) > 1 else ""
        raise UnitMismatch(f"{bad[0][0].name}: {bad[0][1]}{more}; pass --rerun-mismatched to run them again, "
                           "or another --out")


def run_unit(unit: Unit, rerun_mismatched: bool = False) -> dict:
    """Run (or reuse, or resume) one unit in this process; its output goes to ``out/unit.log``. The metrics are
    the run's, or ``{seed: metrics}`` for a unit of several seeds.

    Runs are reused or resumed only when ``unit.json`` says the unit made them with its own arguments (see
    :func:`mismatch`); otherwise :class:`UnitMismatch` names the difference, or, with ``rerun_mismatched``, the
    unit runs again from scratch over them.
    """
    runs = [RunDir(path) for _, path in unit.runs()]
    found = unit.out.is_dir() and holds_files(unit.out)
    why = mismatch(unit) if found else None
    if why is not None and not rerun_mismatched:
        raise UnitMismatch(f"{unit.name}: {why}; pass --rerun-mismatched to run it again over them")
    if why is None and finished(unit):
        metrics = [run.read_json(METRICS) for run in runs]
        return {"status": "reused", "error": None, "wall_s": 0.0,
                "metrics": metrics[0] if unit.seeds is None else dict(zip(unit.seeds, metrics))}
    main = importlib.import_module(unit.module).main
    unit.out.mkdir(parents=True, exist_ok=True)
    write_json(unit.out / UNIT_FILE, {"trainer": unit.trainer, "argv": list(unit.argv)})
    start = time.perf_counter()
    with open(unit.out / "unit.log", "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        argv = (["--resume", str(unit.out)] if why is None and _resumable(unit, runs)
                else [*unit.argv, "--out", str(unit.out), "--overwrite"])
        print(f"$ python -m {unit.module} {' '.join(argv)}", flush=True)
        metrics = main(argv)
    return {"status": "done", "error": None, "metrics": metrics, "wall_s": time.perf_counter() - start}


def _resumable(unit: Unit, runs: list[RunDir]) -> bool:
    """Whether ``--resume`` continues exactly the unit's runs: a checkpoint in each of them (a unit of several
    seeds resumes the ``seed-<k>`` runs it finds, so those must be its seeds, each with a checkpoint; a
    seed that never reached one makes the unit start again)."""
    if unit.seeds is not None:
        found = {p.name for p in unit.out.glob("seed-*")}
        if found != {f"seed-{k}" for k in unit.seeds}:
            return False
    return all(run.has_checkpoint() for run in runs)


def _attempt(unit: Unit, retries: int, rerun_mismatched: bool = False) -> dict:
    errors = []
    for _ in range(retries + 1):
        try:
            return run_unit(unit, rerun_mismatched)
        except UnitMismatch:
            raise
        except (Exception, SystemExit) as exc:  # a unit's failure must not stop the others
            errors.append(_describe(exc, unit))
    return {"status": "failed", "error": " | ".join(errors), "metrics": None, "wall_s": 0.0}


def _describe(exc: BaseException, unit: Unit | None = None) -> str:
    last = traceback.format_exception_only(type(exc), exc)[-1].strip()
    if isinstance(exc, SystemExit):  # the trainer printed its one-line reason into the unit's log
        return f"exited with {exc.code}: {_last_line(unit.out / 'unit.log')}" if unit is not None else last
    return last


def _ray_unit(unit: Unit, threads: int, rerun_mismatched: bool = False) -> dict:
    """A unit inside a Ray worker: one torch thread (the worker owns one CPU), errors raised so Ray retries."""
    import torch

    torch.set_num_threads(threads)
    try:
        return run_unit(unit, rerun_mismatched)
    except SystemExit as exc:  # a trainer's one-line CLI error: make it an exception Ray can retry and report
        raise RuntimeError(f"{unit.name}: exited with {exc.code}: {_last_line(unit.out / 'unit.log')}") from None


def _last_line(log: Path) -> str:
    """The last non-empty line of a unit's log (a trainer's one-line error ends it)."""
    try:
        lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        return "(no unit.log)"
    return lines[-1].strip() if lines else "(unit.log is empty)"


def run_units(units: list[Unit], workers: int = 0, address: str | None = None, progress: bool = True,
              retries: int = 1, on_result=None, rerun_mismatched: bool = False) -> dict[str, dict]:
    """Run every unit (see the module docstring); returns ``{name: {status, error, metrics, wall_s}}``.

    ``workers=0`` and no ``address``: one after another in this process. Otherwise on Ray, one CPU and one
    torch thread per unit: ``address=None`` starts a local Ray with ``workers`` CPUs; ``"auto"`` or
    ``"ray://HOST:PORT"`` joins a cluster (every node needs this package installed and must see the run
    directories at the same path). A unit that raises, or whose worker process dies, is retried
    ``retries`` times and then reported as failed; the other units still run. ``on_result(unit, result)``, if
    given, is called as each unit ends (to keep a record that an interrupted run leaves behind).

    Before anything runs, every unit whose directory holds runs made with other arguments (:func:`mismatch`) is
    refused in one :class:`UnitMismatch` (naming the first and how many), unless ``rerun_mismatched``: then
    those units run again from scratch.
    """
    names = [u.name for u in units]
    if len(set(names)) != len(names):
        raise ValueError(f"unit names must be unique, got duplicates in {names}")
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers!r}")
    if not rerun_mismatched:
        refuse_mismatched(units)
    report = on_result or (lambda unit, result: None)
    if workers == 0 and address is None:
        results = {}
        for u in tqdm(units, desc="units", unit="unit", disable=not progress):
            results[u.name] = _attempt(u, retries, rerun_mismatched)
            report(u, results[u.name])
        return results
    return _run_on_ray(units, workers, address, progress, retries, report, rerun_mismatched)


def _run_on_ray(units: list[Unit], workers: int, address: str | None, progress: bool, retries: int, report,
                rerun_mismatched: bool = False) -> dict:
    import os

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    started = not ray.is_initialized()
    if started:
        env = {"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}}
        if address is None:
            # Ray starts its workers 15 nice levels down, so on a machine doing anything else the units get
            # what is left over; a local run's units are the work, so they keep this process's priority.
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(num_cpus=max(workers, 1), include_dashboard=False, log_to_driver=False, runtime_env=env)
        else:
            ray.init(address=address, log_to_driver=False, runtime_env=env)
    task = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=True)(_ray_unit)
    results: dict[str, dict] = {}
    try:
        pending = {task.remote(u, 1, rerun_mismatched): u for u in units}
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
                report(unit, results[unit.name])
                bar.set_postfix_str(f"{unit.name}: {results[unit.name]['status']}")
                bar.update()
    finally:
        if started:
            ray.shutdown()
    return {u.name: results[u.name] for u in units}


def unit_metrics(unit: Unit) -> dict:
    """A finished unit's ``metrics.json``, for a unit of one run (``RunError`` naming the file if it is missing or
    corrupt); :func:`finished_runs` gives every run of units of several seeds."""
    return RunDir(unit.out).read_json(METRICS)


def finished_runs(units: list[Unit], results: dict[str, dict] | None = None) -> list[tuple[dict, Path]]:
    """``(meta, run directory)`` of every finished run of ``units`` (those of a unit that failed left out)."""
    return [(meta, path) for u in units if results is None or results[u.name]["status"] != "failed"
            for meta, path in u.runs() if RunDir(path).finished()]


__all__ = ["Unit", "UnitMismatch", "finished", "finished_runs", "mismatch", "run_unit", "run_units", "unit_metrics",
           "RunError"]


# ---- qtable experiments
def _qtable_grid() -> dict:
    import configs

    cfg = configs.load("qtable")
    return {"compare": cfg["compare"], "sweep": cfg["sweep"]}


def qtable_compare_units(out: Path | str, seeds: list[int] | None = None, filters: list[str] | None = None,
                         flags: list[str] = ()) -> list[Unit]:
    """The Q-learning arms side by side (the paper's Tables 1-2): one unit per filter and seed,
    ``out/<filter>-s<seed>``, each ``python -m trainers.qtable --filter F --seed S <flags>``. Filters and the
    number of seeds default to ``compare`` in ``configs/qtable.yaml``."""
    grid = _qtable_grid()["compare"]
    seeds = list(range(grid["seeds"])) if seeds is None else list(seeds)
    return [Unit(f"qtable/{f}-s{s}", "qtable", ["--filter", f, "--seed", str(s), "--no-figures", *flags],
                 Path(out) / f"{f}-s{s}", {"stage": "qtable", "filter": f, "seed": s})
            for f in (filters or grid["filters"]) for s in seeds]


def qtable_sweep_units(out: Path | str, seeds: list[int] | None = None, filters: list[str] | None = None,
                       flags: list[str] = ()) -> list[Unit]:
    """Greedy success against noise: every filter at each Cartesian sigma of ``sweep`` in
    ``configs/qtable.yaml`` and under the radar model, one unit per level, filter and seed
    (``out/<level>-<filter>-s<seed>``); ``meta["level"]`` names the level, in the sweep's order."""
    grid = _qtable_grid()["sweep"]
    seeds = list(range(grid["seeds"])) if seeds is None else list(seeds)
    levels = [(f"cart{s:g}", f"Cartesian {s:g}", ["--obs-model", "cartesian", "--obs-sigma", str(s)])
              for s in grid["cartesian_sigmas"]]
    if grid["radar"]:
        levels.append(("radar", "radar", ["--obs-model", "radar"]))
    return [Unit(f"sweep/{tag}-{f}-s{s}", "qtable", ["--filter", f, "--seed", str(s), "--no-figures", *flags, *lv],
                 Path(out) / f"{tag}-{f}-s{s}", {"stage": "sweep", "level": name, "filter": f, "seed": s})
            for tag, name, lv in levels for f in (filters or grid["filters"]) for s in seeds]


# ---- neat experiments
NEAT_ARMS = {"none": ["--filter", "none"], "oracle": ["--filter", "oracle"],
             "dead-reckoning": ["--filter", "dead-reckoning"], "pf": ["--filter", "pf"],
             "pose": ["--filter", "pf", "--pf-model", "pose"], "kf": ["--filter", "kf"],
             "learned": ["--filter", "pf", "--pf-model", "learned"]}  # learned: its --radar-model among the flags


def neat_sweep_units(out: Path | str, seeds: list[int] | None = None, levels: list[list[float]] | None = None,
                     filters: list[str] | None = None, flags: list[str] = (), cars: dict | None = None,
                     tracks: list[str] | None = None) -> list[Unit]:
    """NEAT with and without a filter over noise levels (the paper's NEAT figures), car settings and tracks: one
    unit per track, car setting, ``(angle deg, distance px)`` level and arm, ``out/<arm>-a<angle>-d<distance>``
    (then ``-<car>`` for a car other than ``deterministic`` and ``-<track>`` for a track other than
    ``default``), each the seeds side by side in one batched env, ``python -m trainers.neat <arm> --angle-noise
    A --distance-noise D --seeds S1 S2 ... <car flags> --track T <flags>``, each seed's run in ``seed-<k>/``
    (equal to its ``--seed k`` run; its winner re-tested at the training noise and at the higher re-test
    noise). Arms (``NEAT_ARMS``): ``none``, the controls ``oracle`` (true readings) and ``dead-reckoning`` (the
    pose filter without its measurement update), ``pf`` (one filter per radar), ``pose`` (Monte Carlo
    localisation) and ``kf`` (one Kalman filter per radar). ``cars``: a name per car setting and its flags
    (``deterministic``: none, the paper's car). Defaults: ``sweep`` in ``configs/neat.yaml``."""
    import configs

    grid = configs.load("neat")["sweep"]
    seeds = list(grid["seeds"] if seeds is None else seeds)
    cars = grid["cars"] if cars is None else cars
    units = []
    for track in tracks or grid["tracks"]:
        for car, car_flags in cars.items():
            for a, d in levels or grid["noise_levels"]:
                for f in filters or grid["filters"]:
                    if f not in NEAT_ARMS:
                        raise ValueError(f"NEAT arm must be one of {sorted(NEAT_ARMS)}, got {f!r}")
                    tag = f"{f}-a{a:g}-d{d:g}" + _setting_suffix({"car": car, "track": str(track)})
                    argv = [*NEAT_ARMS[f], "--angle-noise", str(a), "--distance-noise", str(d),
                            "--seeds", *map(str, seeds), "--quiet", "--no-plots", *flag_words(car_flags or {}),
                            "--track", str(track), *flags]
                    units.append(Unit(f"neat/{tag}", "neat", argv, Path(out) / tag,
                                      {"stage": "neat", "level": f"{a:g}/{d:g}", "angle_noise": a,
                                       "distance_noise": d, "filter": f, "car": car, "track": str(track)},
                                      seeds=seeds))
    return units


def _setting_suffix(meta: dict) -> str:
    return (("" if meta["car"] == "deterministic" else f"-{meta['car']}")
            + ("" if meta["track"] == "default" else f"-{Path(meta['track']).stem}"))


def flag_words(flags: dict) -> list[str]:
    """``{"--episodes": 3000, "--filters": ["a", "b"], "--no-plots": []}`` as command-line words."""
    words = []
    for flag, value in flags.items():
        words += [flag, *map(str, value)] if isinstance(value, list) else [flag, str(value)]
    return words


def neat_sweep_table(units: list[Unit], results: dict[str, dict] | None = None) -> list[dict]:
    """Per noise level and arm, over the finished runs' ``metrics.json``: the mean and t interval
    (``trainers.stats.mean_ci``) of the best and mean fitness at the last generation and of the winners'
    re-test returns at the training and the higher noise. Runs that did not finish, and the runs of a unit that
    failed, are counted in ``failed``."""
    from trainers.stats import mean_ci as _mean_ci

    def mean_ci(values):  # an interval over one run is None
        return json_ready(_mean_ci(values))

    def key(meta):
        return meta["track"], meta["car"], meta["level"], meta["filter"]

    groups: dict[tuple, dict] = {}
    for u in units:
        groups.setdefault(key(u.meta), {"track": u.meta["track"], "car": u.meta["car"], "level": u.meta["level"],
                                        "filter": u.meta["filter"], "angle_noise": u.meta["angle_noise"],
                                        "distance_noise": u.meta["distance_noise"], "metrics": [],
                                        "failed": 0})["failed"] += len(u.runs())
    for meta, path in finished_runs(units, results):
        group = groups[key(meta)]
        group["metrics"].append(RunDir(path).read_json(METRICS))
        group["failed"] -= 1
    rows = []
    for g in groups.values():
        ms = g.pop("metrics")
        rows.append(g | {"runs": len(ms), "best": mean_ci([m["best"] for m in ms]),
                         "mean": mean_ci([m["mean"] for m in ms]),
                         "retest_trained": mean_ci([m["retest"]["trained"]["mean"] for m in ms]),
                         "retest_higher": mean_ci([m["retest"]["higher"]["mean"] for m in ms]),
                         "higher_noise": [ms[0]["retest"]["higher"][k] for k in ("angle_noise", "distance_noise")]
                         if ms else None})
    return rows


def neat_sweep(out: Path | str, seeds: list[int] | None = None, levels: list[list[float]] | None = None,
               filters: list[str] | None = None, flags: list[str] = (), workers: int = 0, address: str | None = None,
               progress: bool = True, cars: dict | None = None, tracks: list[str] | None = None) -> dict:
    """Run :func:`neat_sweep_units` (finished units reused), then write ``out/sweep.json`` (the units' status and
    :func:`neat_sweep_table`), a fitness figure per track, car setting and level
    (``fitness-a<A>-d<D>[-<car>][-<track>].png``) and a ``retest[-<car>][-<track>].png`` per track and car."""
    from trainers import plots
    from trainers.rundir import write_json

    units = neat_sweep_units(out, seeds, levels, filters, flags, cars, tracks)
    results = run_units(units, workers=workers, address=address, progress=progress)
    table = neat_sweep_table(units, results)
    done = finished_runs(units, results)
    setting: dict[tuple, dict[str, dict[str, list[Path]]]] = {}  # (track, car) -> level -> arm -> runs
    for meta, path in done:
        levels_ = setting.setdefault((meta["track"], meta["car"]), {})
        levels_.setdefault(meta["level"], {}).setdefault(meta["filter"], []).append(path)
    for meta in {(m["track"], m["car"], m["level"]): m for m, _ in done}.values():
        a, d, suffix = meta["angle_noise"], meta["distance_noise"], _setting_suffix(meta)
        plots.neat_fitness(setting[(meta["track"], meta["car"])][meta["level"]],
                           Path(out) / f"fitness-a{a:g}-d{d:g}{suffix}.png",
                           title=f"NEAT by input, noise {a:g} deg / {d:g} px, {meta['car']} car, track {meta['track']}")
    for (track, car), by_level in setting.items():
        plots.neat_retest(by_level, Path(out) / f"retest{_setting_suffix({'track': track, 'car': car})}.png")
    summary = {"units": {n: {k: r[k] for k in ("status", "error", "wall_s")} for n, r in results.items()},
               "table": table}
    write_json(Path(out) / "sweep.json", summary)
    return summary


# ---- dqn experiments
def dqn_compare_units(out: Path | str, seeds: list[int] | None = None, filters: list[str] | None = None,
                      flags: list[str] = ()) -> list[Unit]:
    """TorchRL's DQN with each filter in the env's transform stack: one unit per filter and seed,
    ``out/<filter>-s<seed>``, each ``python -m trainers.dqn --filter F --seed S <flags>``. Filters and the
    number of seeds default to ``compare`` in ``configs/dqn.yaml``."""
    import configs

    grid = configs.load("dqn")["compare"]
    seeds = list(range(grid["seeds"])) if seeds is None else list(seeds)
    return [Unit(f"dqn/{f}-s{s}", "dqn", ["--filter", f, "--seed", str(s), "--quiet", "--no-figures", *flags],
                 Path(out) / f"{f}-s{s}", {"stage": "dqn", "filter": f, "seed": s})
            for f in (filters or grid["filters"]) for s in seeds]


def dqn_compare_table(units: list[Unit], results: dict[str, dict] | None = None) -> list[dict]:
    """Per filter, over the finished units' ``metrics.json``: the greedy success rate (t interval over seeds, and
    the Wilson interval of all evaluation episodes pooled), the greedy return and the observation RMSE."""
    from trainers.stats import mean_ci, wilson_interval

    def ci(values):  # an interval over one run is None
        return json_ready(mean_ci(values))

    rows = []
    for f in dict.fromkeys(u.meta["filter"] for u in units):
        mine = [u for u in units if u.meta["filter"] == f]
        ms = [unit_metrics(u) for u in mine if (results is None or results[u.name]["status"] != "failed")
              and RunDir(u.out).finished()]
        k, n = sum(m["successes"] for m in ms), sum(m["episodes"] for m in ms)
        rows.append({"filter": f, "runs": len(ms), "failed": len(mine) - len(ms),
                     "success": ci([m["success_rate"] for m in ms]), "successes": k, "episodes": n,
                     "pooled_ci": list(wilson_interval(k, n)) if n else None,
                     "return": ci([m["mean_return"] for m in ms]), "obs_rmse": ci([m["obs_rmse"] for m in ms])})
    return rows


def dqn_compare(out: Path | str, seeds: list[int] | None = None, filters: list[str] | None = None,
                flags: list[str] = (), workers: int = 0, address: str | None = None, progress: bool = True) -> dict:
    """Run :func:`dqn_compare_units` (finished units reused), then write ``out/compare.json`` (the units' status
    and :func:`dqn_compare_table`) and ``out/compare.png``."""
    from trainers import plots
    from trainers.rundir import write_json

    units = dqn_compare_units(out, seeds, filters, flags)
    results = run_units(units, workers=workers, address=address, progress=progress)
    arms: dict[str, list[Path]] = {}
    for u in units:
        if results[u.name]["status"] != "failed":
            arms.setdefault(u.meta["filter"], []).append(u.out)
    if arms:
        plots.dqn_compare_figure(arms, Path(out) / "compare.png")
    summary = {"units": {n: {k: r[k] for k in ("status", "error", "wall_s")} for n, r in results.items()},
               "table": dqn_compare_table(units, results)}
    write_json(Path(out) / "compare.json", summary)
    return summary

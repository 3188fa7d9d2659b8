"""One command reproduces the paper: every experiment, a report with its tables, figures and claims (issue 8).

Run it::

    python -m trainers.reproduce                       # the paper's scale (hours on 2 CPU cores)
    python -m trainers.reproduce --quick               # the same end to end in a few minutes (not the paper's numbers)
    python -m trainers.reproduce --scale medium        # the README headline's intermediate scale
    python -m trainers.reproduce --seeds 3 --out results/
    python -m trainers.reproduce --stages qtable sweep # only some stages (the report covers what exists)

What it runs, in one process, each stage calling a trainer's own ``main(argv)`` (Song & Bao, Secs.
"Simulation and Experimental Setup" and "Results and Analysis"; SPEC "The paper's numbers"):

1. ``qtable``: ``python -m trainers.qtable compare --filters none kf pf`` (paper Tables 1-2, Figs. 1-6):
   tabular Q-learning with no filter, the (extended) Kalman filter and the particle filter.
2. ``sweep``: ``python -m trainers.qtable sweep`` (beyond the paper, SPEC pre-study): greedy success against
   Cartesian observation noise 0.07 ... 1.0 and the radar model.
3. ``neat``: ``python -m trainers.neat --sweep`` (paper Figs. 7-10): NEAT with and without the per-radar
   particle filter at the noise levels of ``configs/neat.ini`` ``[trainer]``, winners re-tested at the higher
   noise there. One unit per seed (``neat/seed<k>``), so an interrupted sweep keeps its finished seeds (a seed
   interrupted half-way starts again: ``--sweep`` has no resume of its own).
4. ``dqn``: ``python -m trainers.dqn`` for every filter and seed (the extension: TorchRL's DQN with the
   filter in the transform stack): what ``trainers.dqn compare`` runs, called run by run so that each is one
   unit and an interrupted run continues with ``--resume``; the comparison figure is drawn here.

Outputs (``--out``, default ``results/``): one sub-folder per stage with the trainers' own files, a
``STAGE.json`` marker per finished stage (its settings, start/finish times, seconds) and per finished unit
(``UNIT.json``); ``REPORT.md`` (every table next to the paper's numbers, the figures, a verdict per claim of
the paper's conclusion, machine, versions, seeds, wall times) and ``reproduce.json`` (the same numbers).

Reuse: a stage whose ``STAGE.json`` holds the same settings is skipped; inside a stage a unit whose
``UNIT.json`` matches is skipped, and the trainers reuse or resume their own runs (qtable reuses every
finished run of the same config, dqn resumes from its checkpoint). The report is rebuilt every time
from the saved files.

Scales (``--scale``; ``--quick`` is ``--scale quick``): ``paper`` passes nothing (every trainer runs its
config's defaults: 30 000 episodes, 500 particles, 20 generations of 30 genomes, ...); ``medium``,
``quick`` and ``tiny`` (the test suite's) override the flags listed in :data:`SCALES`. Seeds per stage
come from the scale (``paper``: the trainers' config defaults); ``--seeds K`` sets every stage to K.

Statistics: a value over seeds is given as its mean and a 95 % Student-t interval (``n=1``: no interval
over seeds; a success rate of one run then carries its Wilson interval over evaluation episodes). A
claim's verdict is computed: "supported" when the filtered arm's interval lies wholly on the better side
of the unfiltered arm's, "not supported" when it lies wholly on the worse side, "inconclusive" otherwise.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib.metadata
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from trainers.cli import OneLineParser, positive_int, writable_dir

PROG = "python -m trainers.reproduce"
STAGES = ("qtable", "sweep", "neat", "dqn")
CONFIDENCE = 0.95

# Flags passed to each trainer at each scale (flag -> value; a list value is passed as several words).
# ``seeds``: seeds per stage (None: the trainer's config default). ``paper`` overrides nothing.
SCALES: dict[str, dict] = {
    "paper": {"qtable": {}, "sweep": {}, "neat": {}, "dqn": {},
              "seeds": {"qtable": None, "sweep": None, "neat": None, "dqn": 2}},
    # The README headline (~30 min on 2 shared cores): the paper's Q-learning (30 000 episodes, 500 particles)
    # with 3 seeds; the sweep at full length for none and Kalman (a 500-particle PF costs ~10x a KF here and
    # matched it in the pre-study and in stage 1); NEAT as in the paper-scale run (configs/neat.ini: 20
    # generations of 30 genomes, 3 episodes per genome, 3 seeds); a short DQN (60k frames, 100 particles).
    "medium": {"qtable": {},
               "sweep": {"--filters": ["none", "kf"]},
               "neat": {},
               "dqn": {"--total-frames": 60000, "--num-particles": 100, "--eps-frames": 30000,
                       "--eval-every": 20000, "--eval-episodes": 500, "--checkpoint-every": 20000},
               "seeds": {"qtable": 3, "sweep": 3, "neat": 3, "dqn": 2}},
    "quick": {"qtable": {"--episodes": 3000, "--num-envs": 256, "--num-particles": 100, "--eval-episodes": 500,
                         "--log-every": 1000, "--checkpoint-every": 1000},
              "sweep": {"--episodes": 3000, "--num-envs": 256, "--num-particles": 100, "--eval-episodes": 500,
                        "--log-every": 1000, "--checkpoint-every": 1000},
              "neat": {"--generations": 5, "--pop-size": 12, "--episodes-per-genome": 1, "--max-steps": 300},
              "dqn": {"--total-frames": 20000, "--num-particles": 50, "--init-random-frames": 1000,
                      "--eps-frames": 10000, "--updates-per-batch": 8, "--eval-every": 0, "--eval-episodes": 200,
                      "--checkpoint-every": 3000, "--log-every": 5},
              "seeds": {"qtable": 2, "sweep": 1, "neat": 1, "dqn": 1}},
    # The test suite's scale: every stage end to end in seconds; its numbers mean nothing.
    "tiny": {"qtable": {"--episodes": 150, "--num-envs": 32, "--num-particles": 16, "--eval-episodes": 40,
                        "--log-every": 150, "--checkpoint-every": 150},
             "sweep": {"--episodes": 100, "--num-envs": 32, "--num-particles": 16, "--eval-episodes": 30,
                       "--log-every": 100, "--checkpoint-every": 100, "--filters": ["none"]},
             "neat": {"--generations": 2, "--pop-size": 6, "--episodes-per-genome": 1, "--max-steps": 25,
                      "--no-plots": []},
             "dqn": {"--total-frames": 256, "--num-envs": 16, "--frames-per-batch": 128, "--num-particles": 16,
                     "--init-random-frames": 128, "--eps-frames": 256, "--batch-size": 32, "--updates-per-batch": 1,
                     "--buffer-size": 1024, "--eval-every": 0, "--eval-episodes": 16, "--eval-episodes-during": 8,
                     "--checkpoint-every": 256, "--log-every": 1},
             "seeds": {"qtable": 2, "sweep": 1, "neat": 1, "dqn": 1}},
}


# ==============================================================================================
# Command line
# ==============================================================================================
def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description="Run every experiment of the paper (Q-learning none/kf/pf, the noise "
                                       "sweep, NEAT with/without filtering with the robustness re-test, the DQN "
                                       "extension) and write OUT/REPORT.md: the tables beside the paper's numbers, "
                                       "the figures, a computed verdict per claim, machine, versions, wall times. "
                                       "Finished stages in OUT are reused.")
    p.add_argument("--quick", action="store_true",
                   help="a few minutes on a laptop CPU (same as --scale quick; not the paper's numbers)")
    p.add_argument("--scale", choices=tuple(SCALES), default=None,
                   help="paper (default), medium (the README headline), quick, tiny (the tests')")
    p.add_argument("--seeds", type=positive_int, default=None,
                   help="seeds per stage (default: the scale's; paper: each trainer's config)")
    p.add_argument("--seed", type=int, default=0, help="first seed (default %(default)s)")
    p.add_argument("--out", default="results", help="output folder (default %(default)s)")
    p.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES),
                   help="stages to run (default: all); the report covers every stage found in OUT")
    p.add_argument("--neat-pf-model", choices=("radar", "pose"), default="radar",
                   help="the NEAT filter: radar (the paper's one filter per radar) or pose (Monte Carlo "
                        "localisation, beyond the paper) (default %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no trainer progress lines (stage lines stay)")
    return p


def _flags(d: dict) -> list[str]:
    words = []
    for flag, value in d.items():
        words.append(flag)
        words += [str(v) for v in value] if isinstance(value, list) else [str(value)]
    return words


def _log(msg: str) -> None:
    print(f"[reproduce] {msg}", flush=True)


def _now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def _read_json(path: Path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _write_json(path: Path, data) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1)
    os.replace(tmp, path)


# ==============================================================================================
# Stages and units: a unit is one trainer call with a marker; a stage is its units plus a summary step
# ==============================================================================================
def run_unit(name: str, folder: Path, settings: dict, call) -> tuple[dict, bool]:
    """Run ``call()`` unless ``folder/UNIT.json`` records the same ``settings``; returns (marker, reused)."""
    marker = folder / "UNIT.json"
    old = _read_json(marker)
    if old is not None and old.get("settings") == json.loads(json.dumps(settings)):
        _log(f"  unit {name}: reused ({old['seconds']:.1f} s, finished {old['finished']})")
        return old, True
    folder.mkdir(parents=True, exist_ok=True)
    _log(f"  unit {name}: start")
    started, t0 = _now(), time.perf_counter()
    try:
        status = call()
    except SystemExit as exc:  # the trainers exit with a one-line message on bad values
        raise SystemExit(f"{PROG}: error: {name} failed: {exc.code}") from None
    if isinstance(status, int) and not isinstance(status, bool) and status != 0:
        raise SystemExit(f"{PROG}: error: {name} failed with exit status {status}")
    data = {"unit": name, "settings": settings, "started": started, "finished": _now(),
            "seconds": time.perf_counter() - t0}
    _write_json(marker, data)
    _log(f"  unit {name}: done in {data['seconds']:.1f} s")
    return data, False


def run_stage(stage: str, out: Path, settings: dict, body) -> dict:
    """Run ``body()`` (which runs the stage's units and draws its figures) unless ``STAGE.json`` matches."""
    folder = out / stage
    marker = folder / "STAGE.json"
    old = _read_json(marker)
    if old is not None and old.get("settings") == json.loads(json.dumps(settings)):
        _log(f"stage {stage}: reused (ran {old['seconds']:.1f} s, finished {old['finished']})")
        return old | {"reused": True}
    folder.mkdir(parents=True, exist_ok=True)
    _log(f"stage {stage}: start")
    started, t0 = _now(), time.perf_counter()
    body(folder)
    data = {"stage": stage, "settings": settings, "started": started, "finished": _now(),
            "seconds": time.perf_counter() - t0}
    _write_json(marker, data)
    _log(f"stage {stage}: done in {data['seconds']:.1f} s")
    return data | {"reused": False}


def stage_qtable(out: Path, scale: dict, seeds: int | None, first_seed: int, quiet: bool) -> dict:
    from trainers import qtable

    seeds = seeds or qtable.default_config()["compare"]["seeds"]
    argv = ["compare", "--filters", "none", "kf", "pf", "--seed", str(first_seed), "--seeds", str(seeds)]
    argv += _flags(scale["qtable"]) + (["--quiet"] if quiet else [])
    settings = {"argv": argv, "seeds": list(range(first_seed, first_seed + seeds))}

    def body(folder):
        run_unit("qtable compare", folder, settings, lambda: qtable.main(argv + ["--out", str(folder)]))

    return run_stage("qtable", out, settings, body)


def stage_sweep(out: Path, scale: dict, seeds: int | None, first_seed: int, quiet: bool) -> dict:
    from trainers import qtable

    flags = dict(scale["sweep"])
    flags.setdefault("--filters", ["none", "kf", "pf"])
    seeds = seeds or qtable.default_config()["sweep"]["seeds"]
    argv = ["sweep", "--seed", str(first_seed), "--seeds", str(seeds)] + _flags(flags) + (["--quiet"] if quiet else [])
    settings = {"argv": argv, "seeds": list(range(first_seed, first_seed + seeds))}

    def body(folder):
        run_unit("qtable sweep", folder, settings, lambda: qtable.main(argv + ["--out", str(folder)]))

    return run_stage("sweep", out, settings, body)


def _neat_seeds(seeds: int | None, first_seed: int) -> list[int]:
    from trainers import neat

    if seeds is None:
        return list(neat.load_config()[1]["sweep_seeds"])
    return list(range(first_seed, first_seed + seeds))


def stage_neat(out: Path, scale: dict, seeds: int | None, first_seed: int, pf_model: str, quiet: bool) -> dict:
    from trainers import neat

    seed_list = _neat_seeds(seeds, first_seed)
    base = ["--sweep", "--pf-model", pf_model, "--threads", "1"] + _flags(scale["neat"])
    settings = {"argv": base, "seeds": seed_list}

    def body(folder):
        for s in seed_list:
            argv = base + ["--seeds", str(s)]
            sub = folder / f"seed{s}"
            run_unit(f"neat sweep seed {s}", sub, {"argv": argv},
                     lambda argv=argv, sub=sub: neat.main(argv + ["--out", str(sub)]))
        draw_neat_figures(folder, seed_list)

    return run_stage("neat", out, settings, body)


def stage_dqn(out: Path, scale: dict, seeds: int | None, first_seed: int, quiet: bool) -> dict:
    from trainers import dqn

    n = seeds or SCALES["paper"]["seeds"]["dqn"]
    flags = _flags(scale["dqn"])
    filters = ["none", "kf", "pf"]
    settings = {"argv": flags, "filters": filters, "seeds": list(range(first_seed, first_seed + n))}

    def body(folder):
        for filt in filters:
            for s in range(first_seed, first_seed + n):
                run_dir = folder / f"{filt}-seed{s}"
                fresh = ["--filter", filt, "--seed", str(s), "--out", str(run_dir)] + flags

                def call(run_dir=run_dir, fresh=fresh):
                    done = _read_json(run_dir / "UNIT.json")
                    if done is None and (run_dir / "checkpoint.pt").is_file():
                        _log(f"  resuming {run_dir}")
                        return dqn.main(["--resume", str(run_dir)] + flags)
                    return dqn.main(fresh)

                run_unit(f"dqn {filt} seed {s}", run_dir, {"argv": fresh}, call)
        draw_dqn_figure(folder, filters, settings["seeds"])

    return run_stage("dqn", out, settings, body)


# ==============================================================================================
# Statistics
# ==============================================================================================
def _t_cdf(x: float, df: int) -> float:
    """Student-t CDF by Simpson integration of the density from 0 (enough for a quantile to 1e-6)."""
    if x == 0:
        return 0.5
    c = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(df * math.pi)
    n = 2000
    h = abs(x) / n
    ts = np.linspace(0.0, abs(x), n + 1)
    f = c * (1 + ts**2 / df) ** (-(df + 1) / 2)
    area = h / 3 * (f[0] + f[-1] + 4 * f[1:-1:2].sum() + 2 * f[2:-1:2].sum())
    return 0.5 + math.copysign(area, x)


def t_quantile(p: float, df: int) -> float:
    """The ``p`` quantile of Student's t with ``df`` degrees of freedom (``df = 1``: exact)."""
    if df == 1:
        return math.tan(math.pi * (p - 0.5))
    lo, hi = 0.0, 1.0
    while _t_cdf(hi, df) < p:
        hi *= 2
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if _t_cdf(mid, df) < p else (lo, mid)
    return (lo + hi) / 2


def mean_ci(values, bounds: tuple[float | None, float | None] = (None, None)) -> dict:
    """Mean and the 95 % t-interval over seeds (``lo = hi = None`` for one value), clipped to ``bounds``
    (a rate lies in [0, 1], a variance or a CV is >= 0)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "mean": float("nan"), "lo": None, "hi": None}
    if v.size == 1:
        return {"n": 1, "mean": float(v[0]), "lo": None, "hi": None}
    half = t_quantile(0.5 + CONFIDENCE / 2, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size)
    lo, hi = float(v.mean() - half), float(v.mean() + half)
    if bounds[0] is not None:
        lo = max(lo, bounds[0])
    if bounds[1] is not None:
        hi = min(hi, bounds[1])
    return {"n": int(v.size), "mean": float(v.mean()), "lo": lo, "hi": hi}


RATE, NONNEG = (0.0, 1.0), (0.0, None)


def _num(v: float, pct: bool = False) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    if pct:
        return f"{100 * v:.1f}%"
    if 1e3 <= abs(v) < 1e6:
        return f"{v:,.0f}"
    return f"{v:.3g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def fmt_ci(s: dict, pct: bool = False) -> str:
    if s["n"] == 0:
        return "n/a"
    if s["lo"] is None:
        return f"{_num(s['mean'], pct)} (n=1)"
    return f"{_num(s['mean'], pct)} [{_num(s['lo'], pct)}, {_num(s['hi'], pct)}]"


def verdict(filtered: dict, unfiltered: dict, higher_is_better: bool = True) -> str:
    """Supported / not supported / inconclusive from two intervals (each ``{mean, lo, hi}``)."""
    if filtered.get("lo") is None or unfiltered.get("lo") is None:
        return "inconclusive (one seed: no interval)"
    better_lo, better_hi = (filtered["lo"], filtered["hi"])
    other_lo, other_hi = (unfiltered["lo"], unfiltered["hi"])
    if not higher_is_better:
        better_lo, better_hi, other_lo, other_hi = -better_hi, -better_lo, -other_hi, -other_lo
    if better_lo > other_hi:
        return "supported"
    if better_hi < other_lo:
        return "not supported"
    return "inconclusive (intervals overlap)"


def success_stats(runs: list[dict]) -> dict:
    """Greedy success over seeds; with one seed, the Wilson interval of its evaluation episodes."""
    s = mean_ci([m["eval"]["success_rate"] for m in runs], RATE)
    if s["n"] == 1:
        lo, hi = runs[0]["eval"]["ci95"]
        s.update(lo=lo, hi=hi, wilson=True)
    return s


def fmt_success(s: dict) -> str:
    text = fmt_ci({**s, "lo": s["lo"], "hi": s["hi"]}, pct=True) if s["n"] else "n/a"
    return text + (" (n=1 seed; Wilson interval over evaluation episodes)" if s.get("wilson") else "")


# ==============================================================================================
# Loading what the stages saved
# ==============================================================================================
ARM_LABELS = {"none": "no filter", "kf": "Kalman filter", "pf": "particle filter"}


def stage_settings(folder: Path) -> dict | None:
    """The settings of a finished stage (its ``STAGE.json``), or ``None``."""
    marker = _read_json(folder / "STAGE.json")
    return None if marker is None else marker["settings"]


def argv_values(argv: list[str], flag: str) -> list[str]:
    """The words after ``flag`` in ``argv`` up to the next flag."""
    if flag not in argv:
        return []
    words = argv[argv.index(flag) + 1:]
    return [w for w in words[: next((k for k, w in enumerate(words) if w.startswith("--")), len(words))]]


def load_qtable_runs(folder: Path, arms: list[str], seeds: list[int]) -> dict[str, list[dict]]:
    """``{arm: [metrics.json of each seed]}`` of a ``qtable compare`` folder (only the given arms and seeds)."""
    found: dict[str, list[dict]] = {}
    for arm in arms:
        for seed in seeds:
            m = _read_json(folder / f"{arm}-s{seed}" / "metrics.json")
            if m is not None:
                found.setdefault(arm, []).append(m)
    return found


def load_sweep_runs(folder: Path, arms: list[str], seeds: list[int]) -> dict[str, dict[str, list[dict]]]:
    """``{noise level tag: {arm: [metrics]}}`` of a ``qtable sweep`` folder, levels in the sweep's order."""
    from trainers import qtable

    sweep = qtable.default_config()["sweep"]
    tags = [f"cart{sigma}" for sigma in sweep["cartesian_sigmas"]] + (["radar"] if sweep["radar"] else [])
    levels: dict[str, dict[str, list[dict]]] = {}
    for tag in tags:
        for arm in arms:
            for seed in seeds:
                m = _read_json(folder / f"{tag}-{arm}-s{seed}" / "metrics.json")
                if m is not None:
                    levels.setdefault(tag, {}).setdefault(arm, []).append(m)
    return levels


def load_neat_runs(folder: Path, seeds: list[int]) -> tuple[list[dict], dict]:
    """Rows of every seed's ``sweep.json`` and ``{(angle, distance): {filter: [stats histories]}}``."""
    rows, curves = [], {}
    for sub in [folder / f"seed{s}" for s in seeds]:
        for r in _read_json(sub / "sweep.json") or []:
            run = sub / f"{r['filter']}-a{r['angle_noise']:g}-d{r['distance_noise']:g}-s{r['seed']}"
            history = _read_json(run / "stats.json") or []
            r = dict(r, run=str(run.relative_to(folder.parent)),
                     mean_over_generations=float(np.mean([h["mean"] for h in history])) if history else None)
            rows.append(r)
            curves.setdefault((r["angle_noise"], r["distance_noise"]), {}).setdefault(r["filter"], []).append(history)
    return rows, curves


def load_dqn_runs(folder: Path, filters: list[str], seeds: list[int]) -> dict[str, list[dict]]:
    """``{filter: [eval.json of each finished run]}`` of the dqn stage folder."""
    arms: dict[str, list[dict]] = {}
    for filt in filters:
        for seed in seeds:
            d = folder / f"{filt}-seed{seed}"
            e = _read_json(d / "eval.json")
            if e is not None and (d / "UNIT.json").is_file():
                arms.setdefault(filt, []).append(e | {"dir": d.name})
    return arms


# ==============================================================================================
# Figures drawn here (the trainers draw the Q-learning ones)
# ==============================================================================================
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_neat_figures(folder: Path, seeds: list[int]) -> None:
    """Per noise level, mean and best fitness per generation with and without the filter (paper Figs.
    7-10, all seeds); and the winners' re-test at the training and the higher noise (``retest.png``)."""
    from trainers import neat

    rows, curves = load_neat_runs(folder, seeds)
    for (a, d), arms in curves.items():
        named = {("particle filter" if k == "pf" else "no filter"): v for k, v in arms.items() if all(v)}
        if named:
            neat.plot_fitness(named, folder / f"fitness-a{a:g}-d{d:g}.png",
                              title=f"NEAT, noise {a:g} deg / {d:g} px ({len(seeds)} seed(s))")
    if not rows:
        return
    _, settings = neat.load_config()
    plt = _pyplot()
    levels = sorted({(r["angle_noise"], r["distance_noise"]) for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, key, title in ((axes[0], "retest_trained", "re-test at the training noise"),
                           (axes[1], "retest_higher", f"re-test at {settings['retest_angle_noise']:g} deg / "
                                                       f"{settings['retest_distance_noise']:g} px")):
        for j, filt in enumerate(("none", "pf")):
            means, errs = [], []
            for lv in levels:
                s = mean_ci([r[key] for r in rows if (r["angle_noise"], r["distance_noise"]) == lv
                             and r["filter"] == filt])
                means.append(s["mean"])
                errs.append(0.0 if s["lo"] is None else s["hi"] - s["mean"])
            x = np.arange(len(levels)) + (j - 0.5) * 0.35
            ax.bar(x, means, width=0.35, yerr=errs, capsize=3, label=ARM_LABELS[filt])
        ax.set_xticks(np.arange(len(levels)), [f"trained {a:g}/{d:g}" for a, d in levels])
        ax.set_title(title)
        ax.grid(alpha=0.3, axis="y")
    axes[0].set_ylabel("winner's mean return (fitness)")
    axes[0].legend()
    fig.suptitle("NEAT winners re-tested (mean over seeds, 95% t-interval)")
    fig.tight_layout()
    fig.savefig(folder / "retest.png", dpi=100)
    plt.close(fig)


def draw_dqn_figure(folder: Path, filters: list[str], seeds: list[int]) -> None:
    """Greedy success per filter (seed dots) and the greedy success during training."""
    arms = load_dqn_runs(folder, filters, seeds)
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for i, filt in enumerate(filters):
        runs = arms.get(filt, [])
        if not runs:
            continue
        s = [r["success_rate"] for r in runs]
        left.bar(i, np.mean(s), color=f"C{i}")
        left.scatter(np.full(len(s), i), s, color="k", s=12, zorder=3)
        for r in runs:
            rows = _read_json(folder / r["dir"] / "metrics.json") or []
            pts = [(row["frames"], row["eval_success"]) for row in rows if row.get("eval_success") is not None]
            if pts:
                right.plot(*zip(*pts), "o-", color=f"C{i}", label=f"{filt} ({r['dir']})")
    left.set_xticks(range(len(filters)), filters)
    left.set_ylabel("final greedy success")
    left.set_ylim(0, 1.02)
    right.set_xlabel("frames")
    right.set_ylabel("greedy success during training")
    right.set_ylim(-0.02, 1.02)
    if right.lines:
        right.legend(fontsize=7)
    fig.suptitle("DQN (TorchRL) on the grid task with the filter in the transform stack")
    fig.tight_layout()
    fig.savefig(folder / "compare.png", dpi=100)
    plt.close(fig)


# ==============================================================================================
# The report
# ==============================================================================================
def machine_info() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    versions = {"python": platform.python_version()}
    for pkg in ("torch", "torchrl", "tensordict", "neat-python", "numpy", "matplotlib"):
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            versions[pkg] = "not installed"
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "versions": versions}


def _phase_cell(runs, phase, kind, key) -> dict:
    return mean_ci([m["phases"][phase][kind][key] for m in runs], NONNEG if key in ("variance", "cv") else (None, None))


def _cv_note(runs, phase, kind) -> str:
    return "" if all(m["phases"][phase][kind]["cv_meaningful"] for m in runs) else " (mean ~ 0)"


def qtable_section(folder: Path, paper: dict, claims: list, headline: dict) -> list[str]:
    settings = stage_settings(folder)
    arms = {} if settings is None else load_qtable_runs(folder, argv_values(settings["argv"], "--filters"),
                                                          settings["seeds"])
    if not arms:
        return ["*Stage not run (or not finished).*", ""]
    m0 = next(iter(arms.values()))[0]
    cfg = m0["config"]
    env = cfg["env"]
    noise = (f"radar (range {env['range_sigma']}, bearing {env['bearing_sigma']} rad)" if env["obs_model"] == "radar"
             else f"Cartesian sigma {env['obs_sigma']}")
    lines = [f"{cfg['episodes']} episodes per run, {noise}, {cfg['num_particles']} particles, {cfg['num_envs']} "
             f"envs at once, greedy success over {cfg['eval_episodes']} fresh noisy episodes per seed. Seeds: "
             + ", ".join(f"{ARM_LABELS[a]} {sorted(m['seed'] for m in r)}" for a, r in arms.items()) + ".", "",
             "### Table 1: mean reward, variance and CV, early vs late phase", "",
             "Early = the first third of the episodes (paper: 0-10k of 30k), late = the last third (20k-30k). "
             "CV = std / |mean| of the raw episode rewards; 'sliding' is the CV of the 50-episode sliding mean "
             "(the paper's late 0.016 looks like a smoothed one). Values: mean [95% t-interval] over seeds.", "",
             "| arm | early mean | early variance | early CV | early CV (sliding) | late mean | late variance | "
             "late CV | late CV (sliding) |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    stats = {}
    for arm, runs in arms.items():
        cells = []
        for ph in ("early", "late"):
            cells += [fmt_ci(_phase_cell(runs, ph, "raw", "mean")), fmt_ci(_phase_cell(runs, ph, "raw", "variance")),
                      fmt_ci(_phase_cell(runs, ph, "raw", "cv")) + _cv_note(runs, ph, "raw"),
                      fmt_ci(_phase_cell(runs, ph, "sliding_mean", "cv")) + _cv_note(runs, ph, "sliding_mean")]
        lines.append(f"| {ARM_LABELS[arm]} | " + " | ".join(cells) + " |")
        stats[arm] = {
            "success": success_stats(runs),
            "late_mean": _phase_cell(runs, "late", "raw", "mean"),
            "late_cv_sliding": _phase_cell(runs, "late", "sliding_mean", "cv"),
            "late_cv_raw": _phase_cell(runs, "late", "raw", "cv"),
            "early_cv_raw": _phase_cell(runs, "early", "raw", "cv"),
            "early_train_success": mean_ci([m["phases"]["early"]["train_success_rate"] for m in runs], RATE),
            "early_cv_sliding": _phase_cell(runs, "early", "sliding_mean", "cv"),
        }
    headline["qtable"] = stats
    for name, p in (("paper: with PF", paper["filtered"]), ("paper: without", paper["unfiltered"])):
        e, la = p["early"], p["late"]
        lines.append(f"| {name} | {_num(e['mean'])} | {_num(e['variance'])} | {e['cv']} | - | {_num(la['mean'])} | "
                     f"{_num(la['variance'])} | {la['cv']} | - |")
    lines += ["", "The paper's text says the unfiltered agent has the higher CV in both phases, but its own "
              f"Table 1 shows {paper['unfiltered']['early']['cv']} (none) against "
              f"{paper['filtered']['early']['cv']} (filtered) early. Its absolute means (~1e8) come from reward "
              "shaping it does not state; compare CVs, success rates and the shapes of the curves.", "",
              "### Table 2: success rate after training", "",
              "| arm | greedy success [95% interval] | random policy |", "| --- | --- | --- |"]
    for arm, runs in arms.items():
        rnd = np.mean([m["random_policy"]["success_rate"] for m in runs])
        lines.append(f"| {ARM_LABELS[arm]} | {fmt_success(stats[arm]['success'])} | {_num(rnd, pct=True)} |")
    lines += [f"| paper: with PF | {100 * paper['filtered']['success_rate']:.2f}% | - |",
              f"| paper: without | {100 * paper['unfiltered']['success_rate']:.2f}% | - |", "",
              "### Figures (paper Figs. 1-6, redrawn from our runs)", "",
              "Average reward (50-episode sliding mean) with and without filtering (Figs. 1-2):", "",
              "![learning curves](qtable/learning_curves.png)", "",
              "Late phase: band between the lowest and highest sliding mean per block, and the smoothed curve "
              "(Figs. 3-4):", "", "![late phase](qtable/late_phase.png)", "",
              "The trained greedy policy's first evaluation path per arm (Figs. 5-6):", "",
              "![paths](qtable/paths.png)", ""]
    if "pf" in stats and "none" in stats:
        f, u = stats["pf"], stats["none"]
        claims += [
            ("Q-learning: filtering raises the success rate after training (Table 2: 66.98% vs 32.85%)",
             verdict(f["success"], u["success"]),
             f"greedy success PF {fmt_success(f['success'])} vs none {fmt_success(u['success'])}"),
            ("Q-learning: filtering lowers the reward variance / instability late in training (Table 1: late CV "
             "0.016 vs 0.20)", verdict(f["late_cv_sliding"], u["late_cv_sliding"], higher_is_better=False),
             f"late CV of the sliding mean PF {fmt_ci(f['late_cv_sliding'])} vs none "
             f"{fmt_ci(u['late_cv_sliding'])}; raw PF {fmt_ci(f['late_cv_raw'])} vs none {fmt_ci(u['late_cv_raw'])}"
             + ("" if all(m["phases"]["late"]["raw"]["cv_meaningful"] for m in arms["none"]) else
                "; the unfiltered late mean is indistinguishable from 0 in some seed, so its CV is not meaningful")),
            ("Q-learning: filtering yields higher average returns", verdict(f["late_mean"], u["late_mean"]),
             f"late-phase mean reward PF {fmt_ci(f['late_mean'])} vs none {fmt_ci(u['late_mean'])}"),
            ("Q-learning: filtering accelerates convergence (measured as the training success rate in the early "
             "phase)", verdict(f["early_train_success"], u["early_train_success"]),
             f"early-phase training success PF {fmt_ci(f['early_train_success'], pct=True)} vs none "
             f"{fmt_ci(u['early_train_success'], pct=True)}"),
            ("Q-learning: the unfiltered CV is higher in the early phase too (the paper's text; its own table "
             "says 0.60 vs 0.69, the other way)", verdict(u["early_cv_raw"], f["early_cv_raw"]),
             f"early CV (raw) none {fmt_ci(u['early_cv_raw'])} vs PF {fmt_ci(f['early_cv_raw'])} "
             "(supported = none's interval above PF's)"),
        ]
    return lines


def sweep_section(folder: Path, claims: list) -> list[str]:
    settings = stage_settings(folder)
    levels = {} if settings is None else load_sweep_runs(folder, argv_values(settings["argv"], "--filters"),
                                                           settings["seeds"])
    if not levels:
        return ["*Stage not run (or not finished).*", ""]
    arms = [a for a in ("none", "kf", "pf") if any(a in v for v in levels.values())]
    m0 = next(iter(next(iter(levels.values())).values()))[0]
    cfg = m0["config"]
    lines = [f"Beyond the paper (SPEC pre-study): greedy success against observation noise, {cfg['episodes']} "
             f"episodes per run, {cfg['num_particles']} particles, {cfg['eval_episodes']} evaluation episodes per "
             "run; mean [95% t-interval] over seeds (one seed: Wilson interval over evaluation episodes). At the "
             "paper's 0.07 the noise is small next to the 0.24 table cell and the 0.8 target squares, so the "
             "sweep and the radar model are where filtering can show.", "",
             "| noise | " + " | ".join(ARM_LABELS[a] for a in arms) + " |", "| --- | " + " | ".join("---" for _ in arms)
             + " |"]
    per = {}
    for tag, by_arm in levels.items():
        name = "radar" if tag == "radar" else f"Cartesian {tag.removeprefix('cart')}"
        per[tag] = {a: success_stats(by_arm[a]) for a in arms if a in by_arm}
        lines.append(f"| {name} | " + " | ".join(fmt_success(per[tag][a]).replace(
            " (n=1 seed; Wilson interval over evaluation episodes)", "") if a in per[tag] else "-" for a in arms)
            + " |")
    lines += ["", "![noise sweep](sweep/sweep.png)", ""]
    cart = [t for t in levels if t != "radar"]
    filt = "pf" if "pf" in arms else ("kf" if "kf" in arms else None)
    if cart and filt and "none" in arms:
        top = cart[-1]
        if filt in per[top] and "none" in per[top]:
            claims.append((f"Noise sweep (beyond the paper): at the highest Cartesian noise "
                           f"({top.removeprefix('cart')}) the {ARM_LABELS[filt]} raises the success rate",
                           verdict(per[top][filt], per[top]["none"]),
                           f"{ARM_LABELS[filt]} {fmt_success(per[top][filt])} vs none {fmt_success(per[top]['none'])}"))
    return lines


def neat_section(folder: Path, claims: list, headline: dict) -> list[str]:
    from trainers import neat

    settings = stage_settings(folder)
    rows, curves = ([], {}) if settings is None else load_neat_runs(folder, settings["seeds"])
    if not rows:
        return ["*Stage not run (or not finished).*", ""]
    _, settings = neat.load_config()
    args = _read_json(Path(folder.parent / rows[0]["run"]) / "args.json") or {}
    higher = f"{settings['retest_angle_noise']:g} deg / {settings['retest_distance_noise']:g} px"
    pop = args.get("pop_size") or neat.load_config()[0].pop_size
    lines = [f"{args.get('generations', '?')} generations, population {pop}, "
             f"{args.get('episodes_per_genome', '?')} episode(s) per genome, at most {args.get('max_steps', '?')} "
             f"steps, filter model '{args.get('pf_model', '?')}'. Seeds: {sorted({r['seed'] for r in rows})}. Winners "
             f"re-tested over {settings['retest_episodes']} episodes at the training noise and at {higher}. Values: "
             "mean [95% t-interval] over seeds.", "",
             "| noise (deg / px) | filter | best at last gen | mean at last gen | mean fitness over generations | "
             f"re-test, trained noise | re-test, {higher} |", "| --- | --- | --- | --- | --- | --- | --- |"]
    levels = sorted({(r["angle_noise"], r["distance_noise"]) for r in rows})
    stat = {}
    for lv in levels:
        for filt in ("none", "pf"):
            rs = [r for r in rows if (r["angle_noise"], r["distance_noise"]) == lv and r["filter"] == filt]
            if not rs:
                continue
            s = {k: mean_ci([r[k] for r in rs]) for k in ("best", "mean", "mean_over_generations", "retest_trained",
                                                          "retest_higher")}
            stat[(lv, filt)] = s
            lines.append(f"| {lv[0]:g} / {lv[1]:g} | {ARM_LABELS[filt]} | " + " | ".join(
                fmt_ci(s[k]) for k in ("best", "mean", "mean_over_generations", "retest_trained", "retest_higher"))
                + " |")
    lines += ["", "### Figures (paper Figs. 7-10: average and best fitness per generation, with and without the "
              "filter)", ""]
    for a, d in levels:
        lines += [f"Noise {a:g} deg / {d:g} px:", "", f"![NEAT fitness {a:g}/{d:g}](neat/fitness-a{a:g}-d{d:g}.png)",
                  ""]
    lines += ["Winners re-tested (robustness):", "", "![NEAT re-test](neat/retest.png)", ""]
    top, first = levels[-1], min(r["seed"] for r in rows)
    drives = [(f, r["run"]) for f in ("pf", "none") for r in rows
              if r["filter"] == f and r["seed"] == first and (r["angle_noise"], r["distance_noise"]) == top
              and (folder.parent / r["run"] / "trajectory.png").is_file()]
    if drives:
        lines += [f"Navigation traces: the winners' drives at {top[0]:g} deg / {top[1]:g} px, seed {first}:", ""]
        lines += [f"![{ARM_LABELS[f]} drive]({run}/trajectory.png)" for f, run in drives] + [""]
    noisy = [lv for lv in levels if lv != (0.0, 0.0)] or levels
    headline["neat"] = {"level": levels[-1], "higher": higher,
                        "stat": {f: stat[(levels[-1], f)] for f in ("none", "pf") if (levels[-1], f) in stat}}
    for lv in noisy:
        f, u = stat.get((lv, "pf")), stat.get((lv, "none"))
        if f is None or u is None:
            continue
        tag = f"{lv[0]:g} deg / {lv[1]:g} px"
        claims += [
            (f"NEAT at {tag}: higher average fitness per generation with filtering",
             verdict(f["mean_over_generations"], u["mean_over_generations"]),
             f"population mean fitness averaged over generations PF {fmt_ci(f['mean_over_generations'])} vs none "
             f"{fmt_ci(u['mean_over_generations'])}"),
            (f"NEAT at {tag}: higher best fitness with filtering", verdict(f["best"], u["best"]),
             f"best fitness at the last generation PF {fmt_ci(f['best'])} vs none {fmt_ci(u['best'])}"),
            (f"NEAT trained at {tag}: filtered winners are more robust at elevated noise ({higher})",
             verdict(f["retest_higher"], u["retest_higher"]),
             f"winner's mean return at {higher} PF {fmt_ci(f['retest_higher'])} vs none {fmt_ci(u['retest_higher'])}"),
        ]
    claims.append(("NEAT: smoother navigation paths with filtering", "not tested (qualitative in the paper)",
                   "no path-smoothness measure is computed; the winners' drives are in each run's trajectory.png "
                   "when NEAT runs with plots"))
    return lines


def dqn_section(folder: Path, claims: list) -> list[str]:
    settings = stage_settings(folder)
    arms = {} if settings is None else load_dqn_runs(folder, settings["filters"], settings["seeds"])
    if not arms:
        return ["*Stage not run (or not finished).*", ""]
    cfg = _read_json(folder / f"{next(iter(arms))}-seed{arms[next(iter(arms))][0]['seed']}" / "config.json") or {}
    lines = [f"The extension beyond the paper: TorchRL's collector, replay buffer and DQNLoss on the grid task, "
             f"{cfg.get('total_frames', '?')} frames per run, {cfg.get('num_envs', '?')} envs, "
             f"{cfg.get('num_particles', '?')} particles; greedy policy over {cfg.get('eval_episodes', '?')} noisy "
             "episodes; mean [95% t-interval] over seeds.", "",
             "| filter | seeds | greedy success (final) | best greedy success during training | greedy return | "
             "position RMSE of what the agent sees |", "| --- | --- | --- | --- | --- | --- |"]
    st = {}
    for filt, runs in arms.items():
        st[filt] = mean_ci([r["success_rate"] for r in runs], RATE)
        peaks = []
        for r in runs:
            during = [row["eval_success"] for row in _read_json(folder / r["dir"] / "metrics.json") or []
                      if row.get("eval_success") is not None]
            peaks.append(max(during + [r["success_rate"]]))
        lines.append(f"| {ARM_LABELS[filt]} | {len(runs)} | {fmt_ci(st[filt], pct=True)} | "
                     f"{fmt_ci(mean_ci(peaks, RATE), pct=True)} | "
                     f"{fmt_ci(mean_ci([r['mean_return'] for r in runs]))} | "
                     f"{fmt_ci(mean_ci([r['obs_rmse'] for r in runs], NONNEG))} |")
    lines += ["", "The final policy is the last one trained (no best-checkpoint selection): a DQN that peaked during "
              "training can have fallen back by the end, which is what the two success columns show.", "",
              "![DQN](dqn/compare.png)", ""]
    claims.append(("Extension: the filter transform plugs into a stock TorchRL DQN pipeline",
                   "supported" if set(arms) == {"none", "kf", "pf"} else "inconclusive (not every arm finished)",
                   f"runs finished: {', '.join(f'{k} x{len(v)}' for k, v in arms.items())}"))
    if "pf" in st and "none" in st:
        claims.append(("Extension: DQN with the particle filter succeeds more often than without",
                       verdict(st["pf"], st["none"]), f"PF {fmt_ci(st['pf'], pct=True)} vs none "
                                                      f"{fmt_ci(st['none'], pct=True)}"))
    return lines


def stage_run_seconds(out: Path, stage: str, settings: dict) -> float:
    """Seconds of every run a finished stage holds, whichever invocation ran it."""
    folder = out / stage
    if stage in ("qtable", "sweep"):
        arms, seeds = argv_values(settings["argv"], "--filters"), settings["seeds"]
        if stage == "qtable":
            runs = [m for arm_runs in load_qtable_runs(folder, arms, seeds).values() for m in arm_runs]
        else:
            runs = [m for level in load_sweep_runs(folder, arms, seeds).values() for arm_runs in level.values()
                    for m in arm_runs]
        return sum(m.get("train_time_s", 0.0) + m.get("eval_time_s", 0.0) for m in runs)
    dirs = ([folder / f"seed{k}" for k in settings["seeds"]] if stage == "neat" else
            [folder / f"{f}-seed{k}" for f in settings["filters"] for k in settings["seeds"]])
    return sum((_read_json(d / "UNIT.json") or {}).get("seconds", 0.0) for d in dirs)


def headline_table(headline: dict, paper: dict) -> list[str]:
    """The paper's headline numbers beside ours (mean [95% interval] over seeds), for the top of the report."""
    if not headline:
        return []
    lines = ["## Headline", "", "| measure | paper: filtered | paper: unfiltered | ours: particle filter | "
             "ours: Kalman filter | ours: no filter |", "| --- | --- | --- | --- | --- | --- |"]
    q = headline.get("qtable")
    if q:
        def row(name, key, p_f, p_u, pct=False):
            cells = [(fmt_success(q[a][key]).replace(" (n=1 seed; Wilson interval over evaluation episodes)", "")
                      if key == "success" else fmt_ci(q[a][key], pct)) if a in q else "-" for a in ("pf", "kf", "none")]
            return f"| {name} | {p_f} | {p_u} | " + " | ".join(cells) + " |"

        f, u = paper["filtered"], paper["unfiltered"]
        lines += [row("Q-learning: greedy success after training", "success", f"{100 * f['success_rate']:.2f}%",
                      f"{100 * u['success_rate']:.2f}%"),
                  row("Q-learning: reward CV, early phase (raw episodes)", "early_cv_raw", f["early"]["cv"],
                      u["early"]["cv"]),
                  row("Q-learning: reward CV, late phase (raw episodes)", "late_cv_raw", f["late"]["cv"],
                      u["late"]["cv"]),
                  row("Q-learning: reward CV, late phase (50-episode sliding mean)", "late_cv_sliding",
                      f["late"]["cv"], u["late"]["cv"])]
    n = headline.get("neat")
    if n and n["stat"]:
        tag = f"{n['level'][0]:g} deg / {n['level'][1]:g} px"

        def nrow(name, key, claim):
            cells = [fmt_ci(n["stat"][a][key]) if a in n["stat"] else "-" for a in ("pf", "none")]
            return f"| {name} | {claim} | - | {cells[0]} | - | {cells[1]} |"

        lines += [nrow(f"NEAT at {tag}: best fitness at the last generation", "best", "higher"),
                  nrow(f"NEAT at {tag}: population mean fitness over generations", "mean_over_generations", "higher"),
                  nrow(f"NEAT trained at {tag}: winner's return at {n['higher']}", "retest_higher", "more robust")]
    lines += ["", "Intervals: 95% Student-t over seeds; with one seed, a success rate carries the Wilson interval "
              "over its evaluation episodes. The paper does not say whether its late CV is of raw or smoothed "
              "rewards; its early CVs contradict its text (see Table 1).", ""]
    return lines


def write_report(out: Path, scale_name: str, command: str, stage_info: dict) -> Path:
    """``OUT/REPORT.md`` and ``OUT/reproduce.json`` from the files every stage saved."""
    import configs

    paper = configs.load("qtable")["paper"]
    claims: list[tuple[str, str, str]] = []
    info = machine_info()
    lines = ["# Reproduction of Song & Bao: particle filtering in Q-learning and NEAT", ""]
    if scale_name != "paper":
        lines += [f"**This is a `{scale_name}` run: a reduced scale (see the settings below). Its numbers are NOT the "
                  "paper-scale ones; run `python -m trainers.reproduce` for those.**", ""]
    lines += [f"Command: `{command}`  ", f"Written {_now()}.", ""]
    start = len(lines)
    lines += ["## 1. Q-learning on the grid (paper Tables 1-2, Figs. 1-6)", ""]
    headline: dict = {}
    lines += qtable_section(out / "qtable", paper, claims, headline)
    lines += ["## 2. Q-learning success against noise", ""] + sweep_section(out / "sweep", claims)
    lines += ["## 3. NEAT on the car track (paper Figs. 7-10)", ""] + neat_section(out / "neat", claims, headline)
    lines += ["## 4. DQN with the filter as a TorchRL transform", ""] + dqn_section(out / "dqn", claims)

    # the conclusion's third claim follows from the others
    def _first(prefix):
        return [v for c, v, _ in claims if c.startswith(prefix)]

    q = _first("Q-learning: filtering raises the success rate")
    n = [v for c, v, _ in claims if c.startswith("NEAT at") and "best fitness" in c]
    if q and n:
        both = q + n[-1:]
        combined = ("supported" if all(v == "supported" for v in both) else
                    "not supported" if any(v == "not supported" for v in both) else "inconclusive")
        claims.append(("Both tasks: a gap between filtered and unfiltered runs (state estimation is a critical "
                       "component, not preprocessing)", combined,
                       f"Q-learning success: {q[0]}; NEAT best fitness at the highest noise: {n[-1]}"))
    lines[start:start] = headline_table(headline, paper)
    lines += ["## 5. The paper's conclusions, checked", "",
              "Verdicts are computed from the data: 'supported' when the filtered arm's 95% interval lies wholly on "
              "the better side of the unfiltered arm's, 'not supported' when wholly on the worse side, "
              "'inconclusive' otherwise.", "", "| claim | verdict | evidence |", "| --- | --- | --- |"]
    lines += [f"| {c} | **{v}** | {e} |" for c, v, e in claims]
    lines += ["", "## 6. Machine, versions, seeds, wall times", "",
              f"- machine: {info['cpu']}, {info['cores']} cores, {info['platform']}",
              "- versions: " + ", ".join(f"{k} {v}" for k, v in info["versions"].items()),
              f"- scale: `{scale_name}`", "",
              "| stage | settings (trainer flags) | seeds | run time, summed over its runs (s) | wall time of the "
              "invocation that finished it (s) | finished | this invocation |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for stage in STAGES:
        s = stage_info.get(stage) or _read_json(out / stage / "STAGE.json")
        if s is None:
            lines.append(f"| {stage} | - | - | - | not run | - |")
            continue
        argv = " ".join(s["settings"].get("argv", []))
        seeds = s["settings"].get("seeds", "see flags (--seeds) or the trainer's config")
        state = "reused" if s.get("reused", True) else "ran"
        lines.append(f"| {stage} | `{argv}` | {seeds} | {stage_run_seconds(out, stage, s['settings']):.0f} | "
                     f"{s['seconds']:.1f} | {s['finished']} | {state} |")
    lines += ["", "Run time summed over a stage's runs counts every run once, also those an earlier invocation "
              "finished (Q-learning: training + evaluation of each run; NEAT and DQN: each unit's wall time). "
              "Timings come from a shared machine unless said otherwise; other work running at the same time "
              "slows them.", ""]
    report = out / "REPORT.md"
    tmp = report.with_name("REPORT.md.tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, report)
    _write_json(out / "reproduce.json", {"scale": scale_name, "command": command, "machine": info,
                                         "claims": [{"claim": c, "verdict": v, "evidence": e} for c, v, e in claims],
                                         "stages": {k: v for k, v in stage_info.items() if v is not None}})
    return report


# ==============================================================================================
# main
# ==============================================================================================
def main(argv: list[str] | None = None) -> Path:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    if args.quick and args.scale not in (None, "quick"):
        raise SystemExit(f"{PROG}: error: --quick conflicts with --scale {args.scale}")
    scale_name = "quick" if args.quick else (args.scale or "paper")
    scale = SCALES[scale_name]
    out = writable_dir(Path(args.out), PROG)
    command = " ".join([PROG] + argv)
    _log(f"scale {scale_name}, stages {' '.join(args.stages)}, out {out}")
    t0 = time.perf_counter()
    seeds = {k: (args.seeds if args.seeds is not None else v) for k, v in scale["seeds"].items()}
    info: dict[str, dict | None] = {}
    if "qtable" in args.stages:
        info["qtable"] = stage_qtable(out, scale, seeds["qtable"], args.seed, args.quiet)
    if "sweep" in args.stages:
        info["sweep"] = stage_sweep(out, scale, seeds["sweep"], args.seed, args.quiet)
    if "neat" in args.stages:
        info["neat"] = stage_neat(out, scale, seeds["neat"], args.seed, args.neat_pf_model, args.quiet)
    if "dqn" in args.stages:
        info["dqn"] = stage_dqn(out, scale, seeds["dqn"], args.seed, args.quiet)
    report = write_report(out, scale_name, command, info)
    _log(f"report {report} ({time.perf_counter() - t0:.1f} s in all)")
    return report


if __name__ == "__main__":
    main()

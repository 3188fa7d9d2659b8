"""The reproduction's report: every table computed first as data, then rendered as markdown.

:func:`build` reads what a reproduction saved (``OUT/units.json``: each unit's stage, run directory and
place in its grid, and each run's ``config.json`` and ``metrics.json``) and returns the report as data:
sections of tables (cells are numbers with their intervals), figures, and the paper's claims, each with
its test (the difference between the arms with its interval, an equivalence test, or Fisher's exact test
on counts), its raw p-value, that p Holm-adjusted over every claim of the report that carries one, and the
verdict on the adjusted p (:func:`trainers.stats.verdict`). :func:`render` turns that into markdown;
:func:`write` draws the figures and writes ``REPORT.md`` and ``report.json``. Redraw a report from saved
runs with ``python -m trainers.report OUT``.
"""

from __future__ import annotations

import datetime as dt
import importlib.metadata
import math
import os
import platform
import sys
from pathlib import Path

import configs
from trainers import cli, plots, stats
from trainers.plots import LABELS
from trainers.rundir import RunDir, RunError, atomic_write_text, json_ready, read_json, validate, write_json

PROG = "python -m trainers.report"
ARMS = ("none", "dead-reckoning", "kf", "pf", "pose", "learned", "oracle")
STAGES = ("qtable", "sweep", "neat", "dqn")
CARS = ("deterministic", "actuation")  # a NEAT unit without "car" in its meta ran the deterministic car
CAR_TEXT = {"deterministic": "deterministic car", "actuation": "car with actuation noise"}
NEAT_FILTERS = {"pf": "the per-radar particle filter", "pose": "the pose filter (MCL)", "kf": "the Kalman filter",
                "learned": "the learned filter"}  # each tested against no filter; "oracle" is the bound, untested

ALPHA = 0.05  # the family-wise error rate of the report's claims, held by Holm's adjustment over all of them
# "PF and KF are level" on Q-learning's greedy success: equivalent within 2 percentage points. Filtering itself
# moves greedy success by tens of points (34 in the paper's Table 2), so a gap under 2 changes no conclusion about
# it; and 2 points is about four times the Wilson half-width of one run's evaluation (2000 episodes near 99 %
# success), so the margin is set by what matters, not by what one evaluation can resolve.
PF_KF_MARGIN = 0.02
# A DQN run "learned" when its final greedy success is at least 50 %: runs end bimodal (near 90 % or at 0 %), so
# any threshold between the two modes counts the same runs, and 50 % lies halfway between them.
LEARNED_THRESHOLD = 0.5


# ---- cells and claims (data) -----------------------------------------------------------------
def ci(values, pct: bool = False, note: str = "", low: float | None = None) -> dict:
    """A table cell: the mean over runs with its 95 % t interval, clipped to what the value can be (a rate lies
    in [0, 1]; ``low``: a variance or a CV is >= 0)."""
    c = {**stats.mean_ci([v for v in values if v is not None]), "pct": pct, "note": note}
    low = 0.0 if pct else low
    if low is not None and math.isfinite(c["lo"]):
        c["lo"] = max(c["lo"], low)
    if pct and math.isfinite(c["hi"]):
        c["hi"] = min(c["hi"], 1.0)
    return c


def count_cell(k: int, n: int, what: str) -> dict:
    """A table cell of ``k`` of ``n`` runs: the proportion with its Wilson interval, the count in the note."""
    lo, hi = stats.wilson_interval(k, n) if n else (math.nan, math.nan)
    return {"n": n, "mean": k / n if n else math.nan, "lo": lo, "hi": hi, "pct": True, "note": f"{k} of {n} {what}"}


def success_cell(runs: list[dict]) -> dict:
    """Greedy success over seeds; with one seed, the Wilson interval over its evaluation episodes."""
    if len(runs) == 1:
        e = runs[0]["metrics"]["eval"]
        return {"n": 1, "mean": e["success_rate"], "lo": e["ci95"][0], "hi": e["ci95"][1], "pct": True,
                "note": "1 seed, Wilson"}
    return ci([r["metrics"]["eval"]["success_rate"] for r in runs], pct=True)


def decide(c: dict, p_adjusted: float | None = None, family_size: int = 1) -> dict:
    """``c`` with its verdict on ``p_adjusted`` (its p Holm-adjusted over a family of ``family_size`` claims; the
    raw p, a family of one, when not given): :func:`trainers.stats.verdict` for a difference,
    :func:`trainers.stats.equivalence_verdict` for an equivalence."""
    if c["kind"] == "equivalence":
        v = stats.equivalence_verdict(c["equivalence"], p_adjusted, ALPHA)
    else:
        v = stats.verdict(c["difference"], c["higher_is_better"], p_adjusted, family_size, ALPHA)
    return c | v | {"family_size": family_size}


def holm_adjust(claims: list[dict]) -> int:
    """Decide every tested claim (a ``kind``) on its p-value Holm-adjusted over all of them, in place, once every
    section has added its claims; returns the family's size (the claims with a p-value). Claims without a test
    (not tested, not decidable, a pipeline that runs, one combined from others) are not in the family."""
    tested = [c for c in claims if "kind" in c]
    adjusted = stats.holm([math.nan if c["p"] is None else c["p"] for c in tested])
    m = int(sum(math.isfinite(q) for q in adjusted))
    for c, q in zip(tested, adjusted):
        c.update(decide(c, float(q), m))
    return m


def paired_values(a: list[dict], b: list[dict], value) -> tuple[list, list, bool]:
    """``value(run)`` per run of each arm, and whether the arms pair: both ran the same seeds (which share their
    env seeds), at least two; then both lists are in seed order."""
    va, vb = [value(r) for r in a], [value(r) for r in b]
    seeds_a, seeds_b = [r["config"]["seed"] for r in a], [r["config"]["seed"] for r in b]
    paired = sorted(seeds_a) == sorted(seeds_b) and len(a) >= 2
    if paired:
        va = [va[i] for i in sorted(range(len(a)), key=lambda i: seeds_a[i])]
        vb = [vb[i] for i in sorted(range(len(b)), key=lambda i: seeds_b[i])]
    return va, vb, paired


def claim(cid: str, text: str, measure: str, a: tuple[str, list[dict]], b: tuple[str, list[dict]], value,
          higher_is_better: bool = True, pct: bool = False, counts=None, low: float | None = None) -> dict:
    """A claim "arm a beats arm b on ``value(run)``" with the difference a - b, its p-value and its verdict (as a
    family of one: :func:`build` re-decides it on the Holm-adjusted p).

    Over seeds (paired when both arms ran the same seeds, which share their env seeds); with fewer than two
    seeds in an arm and ``counts(run) -> (successes, episodes)``, over the pooled evaluation episodes."""
    (la, ra), (lb, rb) = a, b
    va, vb, paired = paired_values(ra, rb, value)
    if min(len(ra), len(rb)) < 2 and counts is not None:
        (ka, na), (kb, nb) = [tuple(map(sum, zip(*[counts(r) for r in runs]))) for runs in (ra, rb)]
        diff, method = stats.proportion_difference(ka, na, kb, nb), "Newcombe interval over evaluation episodes"
    else:
        diff = stats.difference(va, vb, paired=paired)
        method = ("paired t over seeds" if paired else "Welch t over seeds" if min(len(ra), len(rb)) >= 2
                  else "one run in an arm: no interval")
    return decide({"id": cid, "claim": text, "measure": measure, "higher_is_better": higher_is_better, "pct": pct,
                   "a": {"arm": la, **ci(va, pct, low=low)}, "b": {"arm": lb, **ci(vb, pct, low=low)},
                   "difference": diff, "method": method, "kind": "difference", "p": diff["p"]})


def equivalence_claim(cid: str, text: str, measure: str, a: tuple[str, list[dict]], b: tuple[str, list[dict]],
                      value, margin: float, pct: bool = False) -> dict:
    """A claim "arms a and b are level on ``value(run)``": TOST within +-``margin`` over seeds (paired when both
    arms ran the same seeds), verdict ``equivalent`` or ``not shown equivalent``."""
    (la, ra), (lb, rb) = a, b
    va, vb, paired = paired_values(ra, rb, value)
    test = stats.tost(va, vb, margin, paired=paired, alpha=ALPHA)
    method = ("paired t over seeds" if paired else "Welch t over seeds" if min(len(ra), len(rb)) >= 2
              else "one run in an arm: no test")
    return decide({"id": cid, "claim": text, "measure": measure, "pct": pct, "a": {"arm": la, **ci(va, pct)},
                   "b": {"arm": lb, **ci(vb, pct)}, "equivalence": test, "method": method, "kind": "equivalence",
                   "p": test["p"]})


def learned_claim(cid: str, text: str, a: tuple[str, list[dict]], b: tuple[str, list[dict]], learned) -> dict:
    """A claim "arm a learns in more runs than arm b": the runs with ``learned(run)`` counted per arm and compared
    by Fisher's exact test (the difference of proportions with Newcombe's interval beside it)."""
    (la, ra), (lb, rb) = a, b
    (ka, na), (kb, nb) = [(sum(bool(learned(r)) for r in runs), len(runs)) for runs in (ra, rb)]
    diff = stats.fisher_exact(ka, na, kb, nb)
    return decide({"id": cid, "claim": text, "measure": f"runs that learned (final greedy success >= "
                   f"{LEARNED_THRESHOLD:.0%})", "higher_is_better": True, "pct": True,
                   "a": {"arm": la, **count_cell(ka, na, "runs learned")},
                   "b": {"arm": lb, **count_cell(kb, nb, "runs learned")}, "difference": diff,
                   "method": "Fisher's exact test on the runs that learned", "kind": "difference", "p": diff["p"]})


def not_tested(cid: str, text: str, why: str) -> dict:
    return {"id": cid, "claim": text, "verdict": "not tested", "why": why}


# ---- loading what the units saved -----------------------------------------------------------
def _reads() -> dict:
    """What the report reads from each stage's ``metrics.json`` (its other keys are free): a run whose file does
    not fit is reported as unreadable (one line naming the file and the key), never a traceback."""
    from trainers.rundir import Bool, Float, Int, ListOf, Nullable, Record

    number = Nullable(Float())  # NaN and infinities are stored as null
    phase = Record({"n": Int(0), "mean": number, "variance": number, "std": number, "cv": number,
                    "cv_meaningful": Bool()}, extra=True)
    qtable = Record({"eval": Record({"success_rate": Float(0, 1), "successes": Int(0), "episodes": Int(1)},
                                    extra=True),
                     "phases": Record({ph: Record({"raw": phase, "sliding_mean": phase,
                                                   "train_success_rate": Nullable(Float(0, 1))}, extra=True)
                                       for ph in ("early", "late")}, extra=True)}, extra=True)
    retest = Record({"mean": Float(), "angle_noise": Float(0), "distance_noise": Float(0)}, extra=True)
    neat = Record({"best": Float(), "mean": Float(), "mean_per_generation": ListOf(Float(), min_len=1),
                   "retest": Record({"trained": retest, "higher": retest}, extra=True)}, extra=True)
    dqn = Record({"success_rate": Float(0, 1), "mean_return": number, "obs_rmse": number}, extra=True)
    return {"qtable": qtable, "sweep": qtable, "neat": neat, "dqn": dqn}


def read_plan(out: Path) -> dict:
    """``OUT/units.json``, checked: ``RunError`` (one line naming the file) when it is not a reproduction's record
    or when its units were run at more than one scale (a report never mixes scales)."""
    path = Path(out) / "units.json"
    plan = read_json(path)
    try:
        scale, units = plan["scale"], plan["units"]
        if not isinstance(scale, str) or not isinstance(units, list):
            raise TypeError("'scale' must be a string and 'units' a list")
        for r in units:
            if not (isinstance(r, dict) and isinstance(r["name"], str) and isinstance(r["out"], str)
                    and isinstance(r["meta"], dict) and (r.get("seeds") is None or isinstance(r["seeds"], list))):
                raise TypeError(f"unit {r.get('name') if isinstance(r, dict) else r!r} lacks name/out/meta")
    except (KeyError, TypeError, AttributeError) as exc:
        raise RunError(f"{path}: not a reproduction's record ({type(exc).__name__}: {exc})") from None
    scales = sorted({r.get("scale", scale) for r in units})
    if len(scales) > 1:
        raise RunError(f"{path}: its units ran at the scales {scales}; a report is of one scale (run each in its "
                       "own --out)")
    return plan


def load_units(out: Path) -> list[dict]:
    """``OUT/units.json``, a record per run (a unit of several seeds gives one per seed, in ``OUT/<unit>/seed-<k>``,
    sharing the unit's wall time), with each run's ``config`` and ``metrics`` (``problem``: one line, if
    unreadable)."""
    plan = read_plan(out)
    records = []
    for r in plan["units"]:
        seeds = r.get("seeds")
        if not seeds:
            records.append(r)
            continue
        for k in seeds:
            records.append(r | {"name": f"{r['name']}/seed-{k}", "out": f"{r['out']}/seed-{k}",
                                "meta": r["meta"] | {"seed": k}, "seeds": None,
                                "wall_s": (r.get("wall_s") or 0.0) / len(seeds),
                                "ran_s": None if r.get("ran_s") is None else r["ran_s"] / len(seeds)})
    reads = _reads()
    for r in records:
        run = RunDir(out / r["out"])
        try:
            r["config"], r["metrics"] = run.read_json("config.json"), run.read_json("metrics.json")
            if not isinstance(r["config"], dict):
                raise RunError(f"{run.file('config.json')}: holds {type(r['config']).__name__}, expected a mapping")
            if r["meta"].get("stage") in reads:
                validate(r["metrics"], reads[r["meta"]["stage"]], str(run.file("metrics.json")))
        except RunError as exc:
            r["config"] = r["metrics"] = None
            r["problem"] = str(exc) if r.get("status") != "failed" else r.get("error") or str(exc)
    return records


def by_arm(records: list[dict], stage: str, **meta) -> dict[str, list[dict]]:
    """Finished runs of ``stage`` matching ``meta``, by filter (in the order of ``ARMS``)."""
    found = [r for r in records if r["meta"].get("stage") == stage and r["metrics"] is not None
             and all(r["meta"].get(k) == v for k, v in meta.items())]
    arms = sorted({r["meta"]["filter"] for r in found}, key=lambda a: ARMS.index(a) if a in ARMS else len(ARMS))
    return {a: [r for r in found if r["meta"]["filter"] == a] for a in arms}


def label(arm: str) -> str:
    return LABELS.get(arm, arm)


def car_of(record: dict) -> str:
    """The setting a NEAT run drove in: its car (``meta["car"]``, ``"deterministic"`` for runs from before the car
    had a choice), then ``-<track>`` when the track is not the default one (``meta["track"]``)."""
    car, track = record["meta"].get("car") or "deterministic", record["meta"].get("track") or "default"
    return car if track == "default" else f"{car}-{Path(track).stem}"


def setting_text(setting: str) -> str:
    """``actuation-tutorial`` -> ``car with actuation noise, track tutorial``."""
    car, _, track = setting.partition("-")
    return CAR_TEXT.get(car, car) + (f", track {track}" if track else "")


# ---- sections ------------------------------------------------------------------------------
def zero_tol(run: dict) -> float:
    """The run's ``cv_zero_tol`` (``configs/qtable.yaml``'s where its config predates the key)."""
    return run["config"].get("cv_zero_tol", configs.load("qtable")["cv_zero_tol"])


def cv_ok(run: dict, ph: str, kind: str) -> bool:
    """Whether the run's CV of ``kind`` (``raw`` or ``sliding_mean``) in phase ``ph`` means anything.

    The raw flag is the run's own. The sliding mean's is recomputed from its mean, std and count with the
    effective sample size of overlapping windows (:func:`trainers.stats.cv_meaningful`): runs that flagged it
    themselves counted each of the ~10,000 overlapping windows as an independent value, a standard error
    about sqrt(window) times too small."""
    s = run["metrics"]["phases"][ph][kind]
    if kind != "sliding_mean":
        return bool(s["cv_meaningful"])
    if not s["n"] or s["mean"] is None or s["std"] is None:
        return False
    return stats.cv_meaningful(s["mean"], s["std"], s["n"], zero_tol(run), run["config"]["window"])


def cv_claim(cid: str, text: str, measure: str, a: tuple[str, list[dict]], b: tuple[str, list[dict]], ph: str,
             kind: str, higher_is_better: bool = True) -> dict:
    """A claim on the CV of ``kind`` in phase ``ph``, or ``not decidable`` (with why, and both arms' CVs shown but
    not tested) where the CV of some run of either arm is not meaningful (its mean cannot be told from zero: a CV
    divides by it)."""

    def value(r):
        return r["metrics"]["phases"][ph][kind]["cv"]

    runs = dict((a, b))
    bad = {arm: sum(not cv_ok(r, ph, kind) for r in rs) for arm, rs in runs.items()}
    if not any(bad.values()):
        return claim(cid, text, measure, a, b, value, higher_is_better=higher_is_better, low=0.0)
    first = a[1][0]
    w = first["config"]["window"]
    what = f"{ph} mean reward" + (f" ({w}-episode sliding mean)" if kind == "sliding_mean" else "")
    se = (f"standard errors, counting the overlapping windows as about n / {w} independent values"
          if kind == "sliding_mean" else "standard errors")
    where = "; ".join(f"{label(arm)} in {k} of {len(runs[arm])} runs" for arm, k in bad.items() if k)
    cells = {side: {"arm": arm, **ci([value(r) for r in rs], low=0.0)} for side, (arm, rs) in zip("ab", (a, b))}
    return {"id": cid, "claim": text, "measure": measure, "higher_is_better": higher_is_better, "pct": False, **cells,
            "verdict": "not decidable",
            "why": f"the {what} cannot be told from zero ({where}: |mean| below {zero_tol(first):g} {se}): a CV "
            "divides by that mean, so it measures nothing there and the claim cannot be decided on it"}


def qtable_section(records: list[dict], claims: list[dict], headline: dict) -> dict:
    arms = by_arm(records, "qtable")
    section = {"id": "qtable", "title": "1. Q-learning on the grid (paper Tables 1-2, Figs. 1-6)", "blocks": []}
    if not arms:
        section["blocks"].append({"text": "*Stage not run (or no run finished).*"})
        return section
    paper = configs.load("qtable")["paper"]
    cfg = next(iter(arms.values()))[0]["config"]
    env = cfg["env"]
    noise = (f"radar (range {env['range_sigma']}, bearing {env['bearing_sigma']} rad)" if env["obs_model"] == "radar"
             else f"Cartesian sigma {env['obs_sigma']}")
    section["blocks"].append({"text": f"{cfg['episodes']} episodes per run, {noise}, {cfg['num_particles']} particles, "
                              f"{cfg['num_envs']} envs at once, greedy success over {cfg['eval_episodes']} fresh noisy "
                              "episodes per run ('1 seed, Wilson': the Wilson interval over one run's evaluation "
                              "episodes). Seeds: " + ", ".join(
                                  f"{label(a)} {sorted(r['config']['seed'] for r in rs)}" for a, rs in arms.items())
                              + ". Early = the first third of the episodes (paper: 0-10k of 30k), late = the last "
                              "third. CV = std / |mean|; 'sliding' is the CV of the sliding mean of "
                              f"{cfg['window']} episodes. A CV is not meaningful where the mean is within "
                              f"{zero_tol(next(iter(arms.values()))[0]):g} standard errors of zero; the sliding "
                              "mean's overlapping windows are not independent, so its standard error counts about "
                              f"n / {cfg['window']} values, not n. Cells: mean [95% t interval] over seeds."})

    def phase(runs, ph, kind, key):
        return [r["metrics"]["phases"][ph][kind][key] for r in runs]

    def cv_cell(runs, ph, kind):
        ok = all(cv_ok(r, ph, kind) for r in runs)
        return ci(phase(runs, ph, kind, "cv"), note="" if ok else "mean ~ 0 in some run: CV not meaningful", low=0.0)

    rows = []
    for arm, runs in arms.items():
        cells = []
        for ph in ("early", "late"):
            cells += [ci(phase(runs, ph, "raw", "mean")), ci(phase(runs, ph, "raw", "variance"), low=0.0),
                      cv_cell(runs, ph, "raw"), cv_cell(runs, ph, "sliding_mean")]
        rows.append([label(arm), len(runs), *cells])
    for name, p in (("paper: with PF", paper["filtered"]), ("paper: without", paper["unfiltered"])):
        rows.append([name, "-", p["early"]["mean"], p["early"]["variance"], p["early"]["cv"], "-",
                     p["late"]["mean"], p["late"]["variance"], p["late"]["cv"], "-"])
    section["blocks"].append({"title": "Table 1: mean reward, variance and CV, early vs late phase",
                              "columns": ["arm", "seeds", "early mean", "early variance", "early CV",
                                          "early CV (sliding)", "late mean", "late variance", "late CV",
                                          "late CV (sliding)"], "rows": rows})
    section["blocks"].append({"text": "The paper's text says the unfiltered agent has the higher CV in both phases; "
                              f"its own Table 1 shows {paper['unfiltered']['early']['cv']} (none) against "
                              f"{paper['filtered']['early']['cv']} (filtered) early. Its absolute means (~1e8) come "
                              "from reward shaping it does not state: compare CVs, success rates and shapes."})
    rows = [[label(a), success_cell(rs), ci([r["metrics"]["random_policy"]["success_rate"] for r in rs], pct=True)]
            for a, rs in arms.items()]
    rows += [["paper: with PF", {"value": paper["filtered"]["success_rate"], "pct": True}, "-"],
             ["paper: without", {"value": paper["unfiltered"]["success_rate"], "pct": True}, "-"]]
    section["blocks"].append({"title": "Table 2: success rate after training",
                              "columns": ["arm", "greedy success [95% interval]", "random policy"], "rows": rows})
    section["blocks"] += [
        {"figure": "figures/qtable_learning_curves.png", "caption": "Average reward (sliding mean), with and "
         "without filtering (Figs. 1-2): mean over seeds, min..max band"},
        {"figure": "figures/qtable_late_phase.png", "caption": "Late phase: band between the lowest and highest "
         "sliding mean per block, and the smoothed curve (Figs. 3-4)"},
        {"figure": "figures/qtable_paths.png", "caption": "The trained greedy policy's first evaluation path per "
         "arm (Figs. 5-6)"}]
    headline["qtable"] = {a: {"success": success_cell(rs), "early_cv": cv_cell(rs, "early", "raw"),
                              "late_cv": cv_cell(rs, "late", "raw"),
                              "late_cv_sliding": cv_cell(rs, "late", "sliding_mean")} for a, rs in arms.items()}

    def success(r):
        return r["metrics"]["eval"]["success_rate"]

    if "pf" in arms and "none" in arms:
        pf, none = ("pf", arms["pf"]), ("none", arms["none"])

        def ph(p, kind, key):
            return lambda r: r["metrics"]["phases"][p][kind][key]

        claims += [
            claim("qtable.success", "Q-learning: filtering raises the success rate after training (Table 2: 66.98% "
                  "vs 32.85%)", "greedy success rate", pf, none, success,
                  pct=True, counts=lambda r: (r["metrics"]["eval"]["successes"], r["metrics"]["eval"]["episodes"])),
            cv_claim("qtable.late_cv", "Q-learning: filtering lowers the reward's instability late in training "
                     "(Table 1: late CV 0.016 vs 0.20)", "late CV of the sliding mean", pf, none, "late",
                     "sliding_mean", higher_is_better=False),
            claim("qtable.late_mean", "Q-learning: filtering yields higher average returns", "late mean reward",
                  pf, none, ph("late", "raw", "mean")),
            claim("qtable.convergence", "Q-learning: filtering accelerates convergence", "training success rate in "
                  "the early phase", pf, none, lambda r: r["metrics"]["phases"]["early"]["train_success_rate"],
                  pct=True),
            cv_claim("qtable.early_cv", "Q-learning: the unfiltered CV is the higher one early too (the paper's text; "
                     "its table says 0.60 vs 0.69, the other way)", "early CV of the raw rewards", none, pf, "early",
                     "raw")]
    if "pf" in arms and "kf" in arms:
        claims.append(equivalence_claim(
            "qtable.pf_kf_level", f"Q-learning: the particle filter and the Kalman filter are level (greedy success "
            f"within +-{100 * PF_KF_MARGIN:g} percentage points)", "greedy success rate", ("pf", arms["pf"]),
            ("kf", arms["kf"]), success, PF_KF_MARGIN, pct=True))
    return section


def sweep_section(records: list[dict], claims: list[dict]) -> dict:
    section = {"id": "sweep", "title": "2. Q-learning success against noise (beyond the paper)", "blocks": []}
    levels = list(dict.fromkeys(r["meta"]["level"] for r in records if r["meta"].get("stage") == "sweep"))
    grid = {lv: by_arm(records, "sweep", level=lv) for lv in levels}
    grid = {lv: a for lv, a in grid.items() if a}
    if not grid:
        section["blocks"].append({"text": "*Stage not run (or no run finished).*"})
        return section
    cfg = next(iter(next(iter(grid.values())).values()))[0]["config"]
    arms = [a for a in ARMS if any(a in g for g in grid.values())]
    section["blocks"].append({"text": f"Greedy success against observation noise, {cfg['episodes']} episodes per "
                              f"run, {cfg['num_particles']} particles, {cfg['eval_episodes']} evaluation episodes per "
                              "run; mean [95% t interval] over seeds ('1 seed, Wilson': the Wilson interval over one "
                              "run's evaluation episodes). At the paper's 0.07 the noise is small next to "
                              "the 0.24 table cell and the 0.8 target squares: the sweep and the radar model are "
                              "where filtering can show."})
    section["blocks"].append({"title": "Greedy success rate by noise level", "columns": ["noise", *map(label, arms)],
                              "rows": [[lv, *(success_cell(g[a]) if a in g else "-" for a in arms)]
                                       for lv, g in grid.items()]})
    section["blocks"].append({"figure": "figures/sweep.png", "caption": "Greedy success against noise"})
    cartesian = [lv for lv in grid if lv != "radar"]
    filt = next((f for f in ("pf", "kf") if cartesian and f in grid[cartesian[-1]]), None)
    if filt and "none" in grid[cartesian[-1]]:
        g = grid[cartesian[-1]]
        claims.append(claim("sweep.highest_noise", f"Noise sweep: at the highest noise ({cartesian[-1]}) the "
                            f"{label(filt)} raises the success rate", "greedy success rate", (filt, g[filt]),
                            ("none", g["none"]), lambda r: r["metrics"]["eval"]["success_rate"], pct=True,
                            counts=lambda r: (r["metrics"]["eval"]["successes"], r["metrics"]["eval"]["episodes"])))
    return section


def neat_fitness_figure(car: str, a: float, d: float) -> str:
    """The fitness figure of one car and noise level, relative to ``OUT`` (the deterministic car's keeps its name
    from before the car had a choice)."""
    return f"figures/neat_fitness-{'' if car == 'deterministic' else car + '-'}a{a:g}-d{d:g}.png"


def neat_groups(records: list[dict]) -> list[tuple[str, float, float]]:
    """``(car, angle noise, distance noise)`` of the finished NEAT runs, cars in the order of ``CARS``."""
    found = {(car_of(r), r["meta"]["angle_noise"], r["meta"]["distance_noise"]) for r in records
             if r["meta"].get("stage") == "neat" and r["metrics"] is not None}
    def order(g):
        car = g[0].partition("-")[0]
        return ("-" in g[0], CARS.index(car) if car in CARS else len(CARS), *g)

    return sorted(found, key=order)


def neat_section(records: list[dict], claims: list[dict], headline: dict) -> dict:
    section = {"id": "neat", "title": "3. NEAT on the car track (paper Figs. 7-10)", "blocks": []}
    groups = neat_groups(records)
    if not groups:
        section["blocks"].append({"text": "*Stage not run (or no run finished).*"})
        return section
    found = [r for r in records if r["meta"].get("stage") == "neat" and r["metrics"] is not None]
    c, m0 = found[0]["config"], found[0]["metrics"]
    higher = f"{m0['retest']['higher']['angle_noise']:g} deg / {m0['retest']['higher']['distance_noise']:g} px"
    section["blocks"].append({"text": f"{c['generations']} generations, population {c['pop_size'] or 'of neat.ini'}, "
                              f"{c['episodes_per_genome']} episode(s) per genome, at most {c['max_steps']} steps, "
                              f"track '{c['track']}'; the particle filter is one filter per radar, the pose filter "
                              "Monte Carlo localisation on the track, dead reckoning the pose filter without its "
                              "measurement update; the oracle reads the true radar distances (the upper bound: shown, "
                              "not tested). The car with actuation noise turns and moves with per-step noise and "
                              "starts from a random pose, none of which any filter sees. Winners re-tested over "
                              f"{c['retest_episodes']} episodes at the training noise and at {higher}. Each claim's "
                              "measure is the winner's re-test at the training noise: the best fitness at the last "
                              "generation is the best of the population's noisy scores, biased upwards by that "
                              "selection, and shown beside it only. Cells: mean [95% t interval] over seeds."})

    def values(key):
        return {"best": lambda r: r["metrics"]["best"], "mean": lambda r: r["metrics"]["mean"],
                "over_generations": lambda r: sum(r["metrics"]["mean_per_generation"]) /
                len(r["metrics"]["mean_per_generation"]),
                "retest_trained": lambda r: r["metrics"]["retest"]["trained"]["mean"],
                "retest_higher": lambda r: r["metrics"]["retest"]["higher"]["mean"]}[key]

    keys = ("retest_trained", "best", "mean", "over_generations", "retest_higher")
    rows, at = [], {}
    for car, a, d in groups:
        at[(car, a, d)] = by_arm([r for r in records if car_of(r) == car], "neat", angle_noise=a, distance_noise=d)
        for arm, runs in at[(car, a, d)].items():
            rows.append([car, f"{a:g}/{d:g}", label(arm), len(runs), *(ci([values(k)(r) for r in runs]) for k in keys)])
        section["blocks"].append({"figure": neat_fitness_figure(car, a, d), "caption": f"Mean and best fitness per "
                                  f"generation at {a:g} deg / {d:g} px, {setting_text(car)}"})
    section["blocks"].insert(1, {"title": "NEAT: the winners' re-test and the fitness during training",
                                 "columns": ["car", "noise (deg / px)", "filter", "seeds",
                                             "re-test, trained noise (the claims' measure)",
                                             "best at last generation (selection-biased)", "mean at last generation",
                                             "mean over generations", f"re-test, {higher}"], "rows": rows})
    section["blocks"].append({"figure": "figures/neat_retest.png", "caption": "The winners re-tested"})
    cars = list(dict.fromkeys(car for car, _, _ in groups))
    top_car = "deterministic" if "deterministic" in cars else cars[0]
    top = [g for g in groups if g[0] == top_car][-1]
    headline["neat"] = {"level": f"{top[1]:g} deg / {top[2]:g} px", "car": top_car, "higher": higher,
                        "arms": {arm: {k: ci([values(k)(r) for r in runs]) for k in keys}
                                 for arm, runs in at[top].items()}}
    trained = f"winner's mean return over {c['retest_episodes']} re-test episodes at the training noise"
    for car in cars:
        levels = [(a, d) for cr, a, d in groups if cr == car]
        for lv in [lv for lv in levels if lv != (0, 0)] or levels:
            g, tag, where = at[(car, *lv)], f"{lv[0]:g} deg / {lv[1]:g} px", f"{car}/{lv[0]:g}/{lv[1]:g}"
            place = f"NEAT, {setting_text(car)}"
            for arm, what in NEAT_FILTERS.items():
                if arm not in g or "none" not in g:
                    continue
                ours, none = (arm, g[arm]), ("none", g["none"])
                claims += [claim(f"neat.retest.{arm}-vs-none@{where}", f"{place}, {tag}: winners evolved with {what} "
                                 "score higher than without a filter (re-tested at the training noise)", trained, ours,
                                 none, values("retest_trained")),
                           claim(f"neat.robust.{arm}-vs-none@{where}", f"{place}, trained at {tag}: winners evolved "
                                 f"with {what} are more robust at higher noise ({higher})",
                                 "winner's mean return at the higher noise", ours, none, values("retest_higher"))]
            if "pose" in g and "dead-reckoning" in g:
                actuated = car.partition("-")[0] == "actuation"
                caveat = ("" if actuated else "; on this car dead reckoning has no actuation noise to drift "
                          "from, so this does not test whether the pose filter helps because it filters")
                claims.append(claim(f"neat.retest.pose-vs-dead-reckoning@{where}", f"{place}, {tag}: the pose filter "
                                    f"beats dead reckoning (re-tested at the training noise{caveat})", trained,
                                    ("pose", g["pose"]), ("dead-reckoning", g["dead-reckoning"]),
                                    values("retest_trained")))
    claims.append(not_tested("neat.paths", "NEAT: smoother navigation paths with filtering",
                             "qualitative in the paper; no path-smoothness measure is computed"))
    return section


def learned(run: dict) -> bool:
    """Whether a DQN run learned the task: its final greedy success is at least ``LEARNED_THRESHOLD``."""
    return run["metrics"]["success_rate"] >= LEARNED_THRESHOLD


def dqn_section(records: list[dict], claims: list[dict]) -> dict:
    section = {"id": "dqn", "title": "4. DQN with the filter as a TorchRL transform (beyond the paper)", "blocks": []}
    arms = by_arm(records, "dqn")
    planned = {r["meta"]["filter"] for r in records if r["meta"].get("stage") == "dqn"}
    if not arms:
        section["blocks"].append({"text": "*Stage not run (or no run finished).*"})
        return section
    c = next(iter(arms.values()))[0]["config"]
    section["blocks"].append({"text": f"TorchRL's collector, replay buffer and DQNLoss on the {c['env']['task']} task, "
                              f"{c['collector']['total_frames']} frames per run, {c['env']['num_envs']} envs; greedy "
                              f"policy over {c['logging']['eval_episodes']} noisy episodes. A run learned when its "
                              f"final greedy success is at least {LEARNED_THRESHOLD:.0%}: runs end either near the top "
                              "or at 0 %, so a mean over seeds with its t interval says little, and the arms are "
                              "compared by how many of their runs learned (Fisher's exact test; the Wilson interval "
                              "of that share). Return and RMSE: mean [95% t interval] over seeds."})
    section["blocks"].append({"title": "DQN greedy policy", "columns": [
        "filter", "seeds", f"runs that learned (final greedy success >= {LEARNED_THRESHOLD:.0%})",
        "greedy success of each run", "greedy return", "RMSE of what the agent sees"],
        "rows": [[label(a), len(rs), count_cell(sum(map(learned, rs)), len(rs), "runs learned"),
                  ", ".join(number(r["metrics"]["success_rate"], pct=True)
                            for r in sorted(rs, key=lambda r: r["config"]["seed"])),
                  ci([r["metrics"]["mean_return"] for r in rs]), ci([r["metrics"]["obs_rmse"] for r in rs], low=0.0)]
                 for a, rs in arms.items()]})
    section["blocks"].append({"figure": "figures/dqn_compare.png", "caption": "DQN: greedy success during training "
                              "and at the end"})
    ran = "runs" if planned <= set(arms) else "did not run in every arm"
    claims.append({"id": "dqn.plugs_in", "claim": "Extension: the filter transform plugs into a stock TorchRL DQN "
                   "pipeline (that it runs, not that it helps)", "verdict": ran,
                   "why": "runs finished per filter: " + ", ".join(f"{label(a)} {len(rs)}" for a, rs in arms.items())
                   + "".join(f", {label(a)} 0" for a in sorted(planned - set(arms)))
                   + "; whether the filter helps is the next claim"})
    if "pf" in arms and "none" in arms:
        claims.append(learned_claim("dqn.learned", "Extension: DQN with the particle filter learns in more runs than "
                                    "without", ("pf", arms["pf"]), ("none", arms["none"]), learned))
    return section


def both_tasks(claims: list[dict]) -> dict | None:
    """The conclusion's last claim, from the Q-learning success claim and NEAT's primary claim for the paper's
    per-radar filter at the top noise (on the deterministic car, the paper's, where it ran)."""
    by_id = {c["id"]: c for c in claims}
    neat = [c for c in claims if c["id"].startswith("neat.retest.pf-vs-none@")]
    neat = [c for c in neat if c["id"].startswith("neat.retest.pf-vs-none@deterministic/")] or neat
    if "qtable.success" not in by_id or not neat:
        return None
    parts = [by_id["qtable.success"], neat[-1]]
    verdicts = [p["verdict"] for p in parts]
    return {"id": "both_tasks", "claim": "Both tasks: a gap between filtered and unfiltered runs (state estimation "
            "is a critical component, not preprocessing)", "from": [p["id"] for p in parts],
            "verdict": ("supported" if all(v == "supported" for v in verdicts) else
                        "contradicted" if "contradicted" in verdicts else "inconclusive"),
            "why": "; ".join(f"{p['id']}: {p['verdict']}" for p in parts)}


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), cpu)
    except OSError:
        pass
    versions = {"python": platform.python_version()}
    for pkg in ("torch", "torchrl", "tensordict", "neat-python", "numpy", "scipy", "matplotlib"):
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            versions[pkg] = "not installed"
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "versions": versions}


def build(out: Path | str) -> dict:
    """The report of the reproduction in ``out``, as data (see the module docstring)."""
    out = Path(out)
    plan = read_plan(out)
    records = load_units(out)
    claims: list[dict] = []
    headline: dict = {}
    sections = [qtable_section(records, claims, headline), sweep_section(records, claims),
                neat_section(records, claims, headline), dqn_section(records, claims)]
    family = holm_adjust(claims)  # once, over the claims of every section
    if (combined := both_tasks(claims)) is not None:
        claims.append(combined)
    stages = []
    for stage in STAGES:
        rs = [r for r in records if r["meta"].get("stage") == stage]
        if rs:
            stages.append({"stage": stage, "units": len(rs), "finished": sum(r["metrics"] is not None for r in rs),
                           **{s: sum(r.get("status") == s for r in rs)
                              for s in ("done", "reused", "failed", "pending")},
                           "wall_s": sum(r.get("wall_s") or 0.0 for r in rs),
                           "ran_s": sum(r["ran_s"] for r in rs if r.get("ran_s") is not None),
                           "untimed": sum(r.get("ran_s") is None and r["metrics"] is not None for r in rs),
                           "problems": [f"{r['name']}: {r['problem']}" for r in rs
                                        if r.get("problem") and r.get("status") != "pending"]})
    return json_ready({"scale": plan["scale"], "command": plan["command"], "written": dt.datetime.now().astimezone()
                   .isoformat(timespec="seconds"), "headline": headline, "sections": sections, "claims": claims,
                   "family_size": family, "stages": stages, "invocation": plan.get("invocation"), "machine": machine()})


# ---- figures ------------------------------------------------------------------------------
def draw_figures(out: Path | str) -> None:
    """Every figure the report links, drawn from the units' run directories into ``OUT/figures``."""
    out = Path(out)
    records = [r for r in load_units(out) if r["metrics"] is not None]
    fig = out / "figures"
    fig.mkdir(exist_ok=True)

    def dirs(stage, among=None, **meta):
        return {a: [out / r["out"] for r in rs] for a, rs in by_arm(records if among is None else among, stage,
                                                                    **meta).items()}

    if q := dirs("qtable"):
        plots.qtable_learning_curves(q, fig / "qtable_learning_curves.png")
        plots.qtable_late_phase(q, fig / "qtable_late_phase.png")
        plots.qtable_paths({a: rs[0] for a, rs in q.items()}, fig / "qtable_paths.png")
    levels = list(dict.fromkeys(r["meta"]["level"] for r in records if r["meta"]["stage"] == "sweep"))
    if levels:
        plots.qtable_sweep({lv: dirs("sweep", level=lv) for lv in levels}, fig / "sweep.png")
    neat = neat_groups(records)
    for car, a, d in neat:
        mine = [r for r in records if car_of(r) == car]
        plots.neat_fitness(dirs("neat", mine, angle_noise=a, distance_noise=d), out / neat_fitness_figure(car, a, d),
                           title=f"NEAT with and without the filter, noise {a:g} deg / {d:g} px, "
                           f"{setting_text(car)}")
    if neat:
        plots.neat_retest({f"{'' if car == 'deterministic' else car + ' '}{a:g}/{d:g}":
                           dirs("neat", [r for r in records if car_of(r) == car], angle_noise=a, distance_noise=d)
                           for car, a, d in neat}, fig / "neat_retest.png")
    if dqn := dirs("dqn"):
        plots.dqn_compare_figure(dqn, fig / "dqn_compare.png")


# ---- markdown -----------------------------------------------------------------------------
def number(v, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if pct:
        return f"{100 * v:.1f}%"
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    if 1e3 <= abs(v) < 1e6:
        return f"{v:,.0f}"
    return f"{v:.3g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def cell(c) -> str:
    if isinstance(c, dict) and "value" in c:
        return number(c["value"], c.get("pct", False))
    if isinstance(c, dict):
        if not c["n"]:
            return "n/a"
        text = number(c["mean"], c["pct"])
        bounded = c["lo"] is not None and math.isfinite(c["lo"])
        text += f" [{number(c['lo'], c['pct'])}, {number(c['hi'], c['pct'])}]" if bounded else " (n=1)"
        return text + (f" ({c['note']})" if c["note"] else "")
    return number(c) if isinstance(c, (int, float)) and not isinstance(c, bool) else str(c)


def evidence(c: dict) -> str:
    """A claim's evidence in words: both arms, the test and its numbers (the p-values have columns of their own)."""
    if "a" not in c:
        return c["why"]
    pct = c["pct"]
    arms = f"{c['measure']}: {label(c['a']['arm'])} {cell(c['a'])} vs {label(c['b']['arm'])} {cell(c['b'])}"
    if "kind" not in c:  # shown, not tested
        return f"{c['why']}; {arms}"
    if c["kind"] == "equivalence":
        t = c["equivalence"]
        margin = f"{100 * t['margin']:g} percentage points" if pct else number(t["margin"])
        return (f"{arms}; difference {number(t['diff'], pct)}, {100 * t['confidence']:.0f}% interval "
                f"[{number(t['lo'], pct)}, {number(t['hi'], pct)}] against the margin +-{margin} "
                f"(TOST, {c['method']}: one-sided p {number(t['p_lower'])} and {number(t['p_upper'])}, p the larger); "
                f"n = {c['a']['n']} and {c['b']['n']} seeds")
    d = c["difference"]
    over = ("episodes" if c["method"].startswith("Newcombe") else "runs" if c["method"].startswith("Fisher")
            else "seeds")
    size = ("Cohen's h" if over != "seeds" else "Cohen's d of the paired differences" if d.get("paired")
            else "Cohen's d")
    interval = "Newcombe interval; " if over == "runs" else ""
    text = (f"{arms}; difference {number(d['diff'], pct)} [{number(d['lo'], pct)}, {number(d['hi'], pct)}] "
            f"({interval}{c['method']}; {'higher' if c['higher_is_better'] else 'lower'} is better)")
    text += f"; effect size ({size}) {number(d.get('effect_size'))}; n = {c['a']['n']} and {c['b']['n']} {over}"
    if c.get("seeds_to_decide"):
        per, m = "runs" if over == "runs" else "seeds", max(c.get("family_size") or 1, 1)
        text += (f"; about {c['seeds_to_decide']} {per} per arm would give 80% power for an effect this size at "
                 f"alpha {number(ALPHA / m)} (= {ALPHA:g} / {m})")
    return text


def p_cell(c: dict, key: str) -> str:
    return number(c.get(key)) if "kind" in c else "-"


def render(report: dict) -> str:
    """``REPORT.md`` from :func:`build`'s data."""
    lines = ["# Reproduction of Song & Bao: particle filtering in Q-learning and NEAT", ""]
    if report["scale"] != "paper":
        lines += [f"**This is a `{report['scale']}` run: a reduced scale. Its numbers are NOT the paper-scale ones; "
                  "run `python -m trainers.reproduce` for those.**", ""]
    units = sum(st["units"] for st in report["stages"])
    lines += [f"Command: `{report['command']}`  ", f"Written {report['written']}; every one of its {units} runs was "
              f"made at the `{report['scale']}` scale (each unit's directory records the flags it ran with).", ""]
    h = report["headline"]
    if h:
        lines += ["## Headline", "", "| measure | ours: particle filter | ours: Kalman filter | ours: no filter |",
                  "| --- | --- | --- | --- |"]
        q = h.get("qtable", {})
        for key, name in (("success", "Q-learning: greedy success (paper: 66.98% filtered, 32.85% not)"),
                          ("early_cv", "Q-learning: reward CV, early (paper: 0.69 filtered, 0.60 not)"),
                          ("late_cv", "Q-learning: reward CV, late, raw (paper: 0.016 filtered, 0.20 not)"),
                          ("late_cv_sliding", "Q-learning: reward CV, late, sliding mean")):
            if q:
                cells = [cell(q[a][key]) if a in q else "-" for a in ("pf", "kf", "none")]
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
        if n := h.get("neat"):
            for key, name in (("retest_trained", "winner's re-test at the training noise"),
                              ("best", "best fitness at the last generation (selection-biased)"),
                              ("over_generations", "mean fitness over generations"),
                              ("retest_higher", f"winner's return at {n['higher']}")):
                car = "" if n["car"] == "deterministic" else f", {setting_text(n['car'])}"
                lines.append(f"| NEAT at {n['level']}{car}: {name} | " + " | ".join(
                    cell(n["arms"][a][key]) if a in n["arms"] else "-" for a in ("pf", "kf", "none")) + " |")
        lines.append("")
    for s in report["sections"]:
        lines += [f"## {s['title']}", ""]
        for b in s["blocks"]:
            if "text" in b:
                lines += [b["text"], ""]
            elif "figure" in b:
                lines += [f"{b['caption']}:", "", f"![{b['caption']}]({b['figure']})", ""]
            else:
                lines += [f"### {b['title']}", "", "| " + " | ".join(b["columns"]) + " |",
                          "| " + " | ".join("---" for _ in b["columns"]) + " |"]
                lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in b["rows"]] + [""]
    family = report.get("family_size", 0)
    lines += ["## 5. The paper's conclusions, checked", "",
              f"Verdicts are Holm-adjusted over the {family} claims below that carry a p-value (family-wise error "
              f"{ALPHA:.0%}): a claim that one arm beats another (filtered against unfiltered unless said otherwise) "
              f"is supported when its Holm-adjusted p is below {ALPHA:g} and the difference lies in the claimed "
              f"direction, contradicted when it is below {ALPHA:g} the other way, inconclusive otherwise; a claim "
              f"that two arms are level is a TOST equivalence test within its stated margin, equivalent when its "
              f"Holm-adjusted p is below {ALPHA:g}. The intervals shown are the unadjusted 95% ones (90% for TOST), "
              "so one may exclude 0 while its verdict, adjusted for the family, stays inconclusive. For an "
              "inconclusive claim, the seeds per arm at which a t-test would reach 80% power for the observed effect "
              "at alpha / (family size), the strictest of Holm's thresholds. Claims without a p-value (not tested, "
              "not decidable, a pipeline that runs, one combined from others) are outside the family.", "",
              "| claim | verdict | p | Holm-adjusted p | evidence |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {c['claim']} | **{c['verdict']}** | {p_cell(c, 'p')} | {p_cell(c, 'p_adjusted')} | {evidence(c)} |"
              for c in report["claims"]]
    m = report["machine"]
    lines += ["", "## 6. Machine, versions, units, wall times", "",
              f"- machine: {m['cpu']}, {m['cores']} cores, {m['platform']}",
              "- versions: " + ", ".join(f"{k} {v}" for k, v in m["versions"].items()), "",
              "| stage | runs | finished | ran now | reused | failed | not run (stopped before) "
              "| wall time of the runs made now (s) | wall time of every finished run, now or before (s) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {s['stage']} | {s['units']} | {s['finished']} | {s['done']} | {s['reused']} | {s['failed']} | "
              f"{s['pending']} | {s['wall_s']:.1f} | {ran_cell(s)} |" for s in report["stages"]]
    if (run := report.get("invocation")) and run.get("how") and run.get("wall_s") is not None:
        lines += ["", f"The last invocation ran its units {run['how']} in {run['wall_s']:.0f} s of wall time; the wall "
                  "times of the runs made then add up to the time they would take one after another."]
    problems = [p for s in report["stages"] for p in s["problems"]]
    if problems:
        lines += ["", "Units without results:", ""] + [f"- {p}" for p in problems]
    lines += ["", "Timings come from a shared machine unless said otherwise; other work running at the same time "
              "slows them.", ""]
    return "\n".join(lines)


def ran_cell(stage: dict) -> str:
    """The stage's recorded wall time, and how many of its finished runs no invocation timed."""
    if stage["untimed"] and stage["untimed"] == stage["finished"]:
        return "not timed"
    return f"{stage['ran_s']:.1f}" + (f" ({stage['untimed']} runs not timed)" if stage["untimed"] else "")


def write(out: Path | str) -> Path:
    """Draw the figures, then write ``OUT/REPORT.md`` and ``OUT/report.json``; returns the report's path."""
    out = Path(out)
    report = build(out)
    draw_figures(out)
    write_json(out / "report.json", report)
    atomic_write_text(out / "REPORT.md", render(report))
    return out / "REPORT.md"


def main(argv: list[str] | None = None) -> Path:
    p = cli.OneLineParser(prog=PROG, description="Redraw REPORT.md, report.json and the figures of a reproduction "
                          "from its saved runs.")
    p.add_argument("out", help="the reproduction's output folder (holding units.json)")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        return write(args.out)
    except RunError as exc:
        cli.fail(PROG, exc)


if __name__ == "__main__":
    print(main())

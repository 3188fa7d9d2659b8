"""Tests of the report on constructed data: verdicts on a clear effect, a clear reverse effect and pure noise
(over seeds, paired, and over evaluation episodes with one seed), claims combined by id, the rendered tables,
a unit whose metrics file is broken; verdicts Holm-adjusted over the report's claims, PF and KF level by an
equivalence test, a late CV that cannot be decided, NEAT judged by the winners' re-test per car, DQN by the runs
that learned; and the phase statistics (mean, variance, CV, sliding mean) against values computed by hand."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from trainers import qtable, report, stats


# ---- constructed reproductions ---------------------------------------------------------------
def phase(cv: float, mean: float = 100.0) -> dict:
    std = cv * abs(mean)
    return {"n": 100, "mean": mean, "variance": std**2, "std": std, "cv": cv, "cv_meaningful": True,
            "min": mean - std, "max": mean + std}


def fake_run(out: Path, arm: str, seed: int, success: float, late_cv: float = 0.1, episodes: int = 1000) -> dict:
    """A Q-learning unit's run directory holding only what the report reads."""
    name = f"{arm}-s{seed}"
    run = out / "qtable" / name
    run.mkdir(parents=True)
    k = round(success * episodes)
    config = {"seed": seed, "filter": arm, "episodes": 300, "num_particles": 10, "num_envs": 8,
              "eval_episodes": episodes, "window": 50,
              "env": {"obs_model": "radar", "range_sigma": 0.07, "bearing_sigma": 0.05, "obs_sigma": 0.07}}
    late = {"raw": phase(late_cv), "sliding_mean": phase(late_cv / 2), "train_success_rate": 0.5}
    metrics = {"phases": {"early": {"raw": phase(0.7), "sliding_mean": phase(0.3), "train_success_rate": 0.1},
                          "late": late},
               "eval": {"success_rate": k / episodes, "successes": k, "episodes": episodes,
                        "ci95": list(stats.wilson_interval(k, episodes))},
               "random_policy": {"success_rate": 0.002}}
    (run / "config.json").write_text(json.dumps(config))
    (run / "metrics.json").write_text(json.dumps(metrics))
    return {"name": f"qtable/{name}", "trainer": "qtable", "out": f"qtable/{name}",
            "meta": {"stage": "qtable", "filter": arm, "seed": seed}, "status": "done", "error": None, "wall_s": 1.0}


def reproduction(tmp_path: Path, arms: dict[str, list[float]], late_cv: dict[str, list[float]] | None = None) -> Path:
    """``{arm: [success rate per seed]}`` as a reproduction folder with its units.json."""
    records = [fake_run(tmp_path, arm, seed, rate, (late_cv or {}).get(arm, [0.1] * len(rates))[seed])
               for arm, rates in arms.items() for seed, rate in enumerate(rates)]
    (tmp_path / "units.json").write_text(json.dumps({"scale": "test", "command": "constructed", "units": records}))
    return tmp_path


def claims(out: Path) -> dict[str, dict]:
    return {c["id"]: c for c in report.build(out)["claims"]}


def test_clear_effect_is_supported(tmp_path):
    c = claims(reproduction(tmp_path, {"pf": [0.90, 0.92, 0.91, 0.93], "none": [0.30, 0.35, 0.33, 0.31]}))
    s = c["qtable.success"]
    assert s["verdict"] == "supported" and s["method"] == "paired t over seeds"
    assert s["difference"]["diff"] == pytest.approx(0.915 - 0.3225)
    assert s["difference"]["lo"] > 0


def test_clear_reverse_effect_is_contradicted(tmp_path):
    c = claims(reproduction(tmp_path, {"pf": [0.30, 0.35, 0.33, 0.31], "none": [0.90, 0.92, 0.91, 0.93]}))
    assert c["qtable.success"]["verdict"] == "contradicted" and c["qtable.success"]["difference"]["hi"] < 0


def test_pure_noise_is_inconclusive(tmp_path):
    """Both arms hold the same seed-to-seed spread around the same mean (the per-seed rates permuted)."""
    rates = [0.45, 0.55, 0.50, 0.60, 0.40]
    c = claims(reproduction(tmp_path, {"pf": rates, "none": [0.55, 0.45, 0.60, 0.40, 0.50]}))
    s = c["qtable.success"]
    assert s["verdict"] == "inconclusive" and s["difference"]["lo"] < 0 < s["difference"]["hi"]
    assert s["seeds_to_decide"] is None or s["seeds_to_decide"] > 5


def test_lower_is_better_claims_flip(tmp_path):
    """The late-CV claim: the filtered arm's lower CV is what supports it."""
    arms = {"pf": [0.9, 0.9, 0.9], "none": [0.3, 0.3, 0.3]}
    c = claims(reproduction(tmp_path / "a", arms, {"pf": [0.01, 0.012, 0.011], "none": [0.2, 0.22, 0.19]}))
    assert c["qtable.late_cv"]["verdict"] == "supported" and c["qtable.late_cv"]["difference"]["diff"] < 0
    c = claims(reproduction(tmp_path / "b", arms, {"pf": [0.2, 0.22, 0.19], "none": [0.01, 0.012, 0.011]}))
    assert c["qtable.late_cv"]["verdict"] == "contradicted"


@pytest.mark.parametrize("pf, none, expected", [(0.9, 0.3, "supported"), (0.3, 0.9, "contradicted"),
                                                (0.5, 0.5, "inconclusive")])
def test_one_seed_decides_over_evaluation_episodes(tmp_path, pf, none, expected):
    c = claims(reproduction(tmp_path, {"pf": [pf], "none": [none]}))["qtable.success"]
    assert c["method"].startswith("Newcombe") and c["verdict"] == expected
    assert c["difference"]["n_a"] == c["difference"]["n_b"] == 1000


def test_combined_claim_is_keyed_on_ids_not_text():
    parts = [{"id": "qtable.success", "claim": "anything at all", "verdict": "supported"},
             {"id": "neat.retest.pf-vs-none@deterministic/10/25", "claim": "x", "verdict": "supported"},
             {"id": "neat.retest.pf-vs-none@deterministic/20/50", "claim": "Q-learning: filtering raises",
              "verdict": "contradicted"},
             {"id": "neat.retest.pf-vs-none@actuation/20/50", "claim": "x", "verdict": "supported"}]
    combined = report.both_tasks(parts)
    top = "neat.retest.pf-vs-none@deterministic/20/50"  # the paper's car, where it ran
    assert combined["verdict"] == "contradicted" and combined["from"] == ["qtable.success", top]
    assert report.both_tasks(parts[:1]) is None
    parts[2]["verdict"] = "supported"
    assert report.both_tasks(parts)["verdict"] == "supported"
    assert report.both_tasks([parts[0], parts[3]])["from"] == ["qtable.success", parts[3]["id"]]


def test_rendered_tables_hold_the_data(tmp_path):
    out = reproduction(tmp_path, {"none": [0.30, 0.35], "pf": [0.90, 0.92]})
    data = report.build(out)
    text = report.render(data)
    table2 = text.split("### Table 2")[1].split("##")[0]
    mean_ci = stats.mean_ci([0.90, 0.92])
    assert f"| particle filter | 91.0% [{100 * mean_ci['lo']:.1f}%, 100.0%] | 0.2% [0.2%, 0.2%] |" in table2
    assert "| paper: with PF | 67.0% | - |" in table2
    row = next(ln for ln in text.splitlines() if ln.startswith("| Q-learning: filtering raises the success rate"))
    assert "**" + data["claims"][0]["verdict"] + "**" in row and "paired t over seeds" in row
    c = data["claims"][0]  # the raw and the Holm-adjusted p have columns of their own
    assert f"| {report.number(c['p'])} | {report.number(c['p_adjusted'])} |" in row
    json.dumps(data, allow_nan=False)  # report.json holds no NaN


def test_interval_cells_are_clipped_to_what_the_value_can_be():
    rate = report.ci([0.0, 1.0], pct=True)
    assert (rate["lo"], rate["hi"]) == (0.0, 1.0)
    assert report.ci([0.1, 5.0], low=0.0)["lo"] == 0.0
    assert report.ci([-5.0, 5.0])["lo"] < -5.0  # a mean reward is not clipped
    assert report.cell(report.ci([0.5], pct=True)) == "50.0% (n=1)"


def test_broken_metrics_file_is_one_line_naming_it(tmp_path):
    out = reproduction(tmp_path, {"none": [0.3, 0.35], "pf": [0.9, 0.92]})
    broken = out / "qtable" / "pf-s1" / "metrics.json"
    broken.write_text('{"eval": {"succ')
    data = report.build(out)
    problems = data["stages"][0]["problems"]
    assert len(problems) == 1 and str(broken) in problems[0] and "\n" not in problems[0]
    assert data["stages"][0]["finished"] == 3
    assert str(broken) in report.render(data)


# ---- phase statistics by hand ----------------------------------------------------------------
def test_phase_stats_by_hand():
    s = stats.phase_stats([1.0, 2.0, 3.0, 4.0], zero_tol=2.0)
    assert (s["n"], s["mean"], s["variance"]) == pytest.approx((4, 2.5, 1.25))  # variance with ddof=0
    assert s["cv"] == pytest.approx(math.sqrt(1.25) / 2.5) and s["cv_meaningful"]
    noise = stats.phase_stats([-1.0, 1.0, -1.0, 1.2], zero_tol=2.0)  # mean 0.05, standard error ~0.52
    assert not noise["cv_meaningful"] and noise["cv"] == pytest.approx(math.sqrt(np.var([-1, 1, -1, 1.2])) / 0.05)


def test_phase_metrics_by_hand():
    """12 episodes with returns 0..11, window 3: early = episodes 0-3, late = 8-11; the sliding values are
    1..10 and end at episodes 2..11, so early holds the two ending at 2 and 3, late the four ending at 8-11."""
    cfg = {**qtable.training_defaults(), "window": 3, "cv_zero_tol": 2.0}
    returns = torch.arange(12, dtype=torch.float64)
    successes = torch.tensor([0, 0, 0, 1, 0, 0, 0, 0, 1, 1, 0, 1], dtype=torch.bool)
    ph = qtable.phase_metrics(cfg, returns, successes)
    early, late = ph["early"], ph["late"]
    assert early["episodes"] == [0, 4] and late["episodes"] == [8, 12]
    assert (early["raw"]["mean"], early["raw"]["variance"]) == pytest.approx((1.5, 1.25))
    assert early["raw"]["cv"] == pytest.approx(math.sqrt(1.25) / 1.5)
    assert (late["raw"]["mean"], late["raw"]["variance"]) == pytest.approx((9.5, 1.25))
    sl = early["sliding_mean"]
    assert (sl["n"], sl["mean"], sl["variance"]) == pytest.approx((2, 1.5, 0.25))
    assert early["sliding_mean"]["cv"] == pytest.approx(0.5 / 1.5)
    sl = late["sliding_mean"]
    assert (sl["n"], sl["mean"], sl["variance"]) == pytest.approx((4, 8.5, 1.25))
    assert late["sliding_mean"]["cv"] == pytest.approx(math.sqrt(1.25) / 8.5)
    assert (early["train_success_rate"], late["train_success_rate"]) == (0.25, 0.75)


def test_sliding_mean_and_wilson_by_hand():
    np.testing.assert_allclose(stats.sliding_mean([1.0, 2.0, 3.0, 4.0, 5.0], 2), [1.5, 2.5, 3.5, 4.5])
    assert stats.sliding_mean([1.0, 2.0], 3).size == 0
    # Wilson: k = 30, n = 100, z = 1.959964: centre (0.3 + z^2/200) / (1 + z^2/100), half-width by the formula
    z, p, n = 1.959964, 0.3, 100
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    lo, hi = stats.wilson_interval(30, 100)
    assert lo == pytest.approx(centre - half, abs=1e-6) and hi == pytest.approx(centre + half, abs=1e-6)


# ---- the numbers behind Table 1 and the Q-learning figures ---------------------------------------------
def test_table_one_cells_hold_each_phase_statistic_of_the_runs(tmp_path):
    """Every run gets its own value in each of the 8 columns: each cell is the interval over that arm's seeds of
    that column's value, and the headline CVs are the same cells."""
    out = reproduction(tmp_path, {"none": [0.3, 0.35], "pf": [0.9, 0.92]})
    columns = [(ph, kind, key) for ph in ("early", "late") for kind, key in
               (("raw", "mean"), ("raw", "variance"), ("raw", "cv"), ("sliding_mean", "cv"))]
    want = {}
    for a, arm in enumerate(("none", "pf")):
        for seed in (0, 1):
            path = out / "qtable" / f"{arm}-s{seed}" / "metrics.json"
            metrics = json.loads(path.read_text())
            for c, (ph, kind, key) in enumerate(columns):
                value = 1 + c + 0.1 * seed + 0.01 * a  # distinct per column, seed and arm
                metrics["phases"][ph][kind][key] = value
                want.setdefault((arm, c), []).append(value)
            path.write_text(json.dumps(metrics))
    data = report.build(out)
    table = next(b for b in data["sections"][0]["blocks"] if b.get("title", "").startswith("Table 1"))
    for row, arm in zip(table["rows"], ("none", "pf")):
        assert row[:2] == [report.label(arm), 2]
        for c, (_, _, key) in enumerate(columns):
            assert row[2 + c] == report.ci(want[arm, c], low=None if key == "mean" else 0.0), (arm, columns[c])
        head = data["headline"]["qtable"][arm]
        assert (head["early_cv"], head["late_cv"], head["late_cv_sliding"]) == (row[4], row[8], row[9])


def _qtable_figure_run(path: Path, arm: str, returns, window: int) -> Path:
    from trainers.rundir import save_tensors

    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"window": window, "filter": arm}))
    (path / "eval.json").write_text("{}")
    save_tensors(path / "episodes.pt", {"returns": torch.tensor(returns, dtype=torch.float64)})
    return path


def _drawn(monkeypatch):
    """Keep the figures a plotting function saves (instead of writing them)."""
    from trainers import plots

    figures = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, dpi=110: figures.append(fig))
    return plots, figures


def test_qtable_figures_plot_the_sliding_means_of_the_runs(tmp_path, monkeypatch):
    plots, figures = _drawn(monkeypatch)
    rng = np.random.default_rng(0)
    returns = [rng.integers(-50, 50, 60).astype(float), rng.integers(0, 100, 60).astype(float)]
    w = 3

    def sliding(x, k):  # by hand: the mean of each k consecutive values
        return np.array([np.mean(x[i:i + k]) for i in range(len(x) - k + 1)])

    runs = [_qtable_figure_run(tmp_path / f"pf-s{i}", "pf", r, w) for i, r in enumerate(returns)]
    # learning curve: the mean over runs of the sliding means, each value at the episode count that completes it,
    # with the band between the runs' lowest and highest
    plots.qtable_learning_curves({"pf": runs}, tmp_path / "lc.png")
    ax = figures.pop().axes[0]
    curves = np.stack([sliding(r, w) for r in returns])
    (line,) = ax.get_lines()
    np.testing.assert_allclose(line.get_xdata(), np.arange(58) + w)
    np.testing.assert_allclose(line.get_ydata(), curves.mean(0))
    lo, hi = curves.min(0), curves.max(0)
    for x, y in ax.collections[0].get_paths()[0].vertices:
        i = int(round(x)) - w
        assert np.isclose(y, lo[i]) or np.isclose(y, hi[i]), (x, y)
    # late phase (first run), blocks of 5 and a smoothing window of 4: episodes 40-59 are the last third, the
    # sliding means that end there are the last 20
    monkeypatch.setattr(plots, "_qtable_plot_settings", lambda: {"late_block": 5, "late_smooth": 4})
    plots.qtable_late_phase({"pf": runs}, tmp_path / "late.png")
    left, right = figures.pop().axes
    late = sliding(returns[0], w)[-20:]
    blocks = late.reshape(4, 5)
    (line,) = left.get_lines()
    np.testing.assert_allclose(line.get_xdata(), 40 + 5 * (np.arange(4) + 0.5))
    np.testing.assert_allclose(line.get_ydata(), blocks.mean(1))
    ys = left.collections[0].get_paths()[0].vertices[:, 1]
    assert np.isclose(ys.min(), blocks.min()) and np.isclose(ys.max(), blocks.max())
    (line,) = right.get_lines()
    np.testing.assert_allclose(line.get_xdata(), 40 + np.arange(17) + 3)
    np.testing.assert_allclose(line.get_ydata(), sliding(late, 4))


# ---- the claim family: Holm-adjusted verdicts ---------------------------------------------------------
def test_verdicts_are_holm_adjusted_over_the_whole_family(tmp_path):
    """Five Q-learning claims carry a p-value (success, late CV, late mean, convergence, early CV; the last three
    have no difference here, p = 1). The late CV is clear; the success gain is borderline: decided alone (raw p
    below 0.05), inconclusive once adjusted for the family."""
    pf, none = [0.52, 0.55, 0.52, 0.55, 0.51, 0.54], [0.50, 0.51, 0.51, 0.50, 0.51, 0.50]
    raw = stats.difference(pf, none, paired=True)
    assert 0.0125 < raw["p"] < 0.05  # below 0.05 alone, above it times 4 (second smallest of the five)
    out = reproduction(tmp_path, {"pf": pf, "none": none},
                       {"pf": [0.01, 0.012, 0.011, 0.01, 0.012, 0.011], "none": [0.2, 0.22, 0.19, 0.2, 0.21, 0.2]})
    data = report.build(out)
    assert data["family_size"] == 5
    c = {x["id"]: x for x in data["claims"]}
    success = c["qtable.success"]
    assert success["p"] == pytest.approx(raw["p"]) and success["p_adjusted"] == pytest.approx(4 * raw["p"])
    assert success["verdict"] == "inconclusive" and success["family_size"] == 5
    assert stats.verdict(success["difference"])["verdict"] == "supported"  # what a family of one would say
    assert success["seeds_to_decide"] == stats.seeds_to_decide(success["difference"]["effect_size"], True, 1 - 0.01)
    assert c["qtable.late_cv"]["verdict"] == "supported"
    tested = [x for x in data["claims"] if "kind" in x]
    assert all(x["p_adjusted"] >= x["p"] for x in tested)
    text = report.render(data)
    assert "Holm-adjusted over the 5 claims" in text and "| claim | verdict | p | Holm-adjusted p | evidence |" in text
    assert "80% power" in next(ln for ln in text.splitlines() if ln.startswith("| Q-learning: filtering raises"))


def test_pf_and_kf_level_is_an_equivalence_test(tmp_path):
    """PF and KF within a point of each other on every seed: equivalent within the 2-point margin; 10 points
    apart: not shown equivalent."""
    level = claims(reproduction(tmp_path / "a", {"pf": [0.90, 0.92, 0.91, 0.93], "kf": [0.905, 0.915, 0.91, 0.925],
                                                 "none": [0.3, 0.35, 0.33, 0.31]}))["qtable.pf_kf_level"]
    assert level["kind"] == "equivalence" and level["verdict"] == "equivalent"
    assert level["equivalence"]["margin"] == report.PF_KF_MARGIN == 0.02
    assert -0.02 < level["equivalence"]["lo"] and level["equivalence"]["hi"] < 0.02
    apart = claims(reproduction(tmp_path / "b", {"pf": [0.90, 0.92, 0.91, 0.93], "kf": [0.80, 0.83, 0.81, 0.82]}))
    assert apart["qtable.pf_kf_level"]["verdict"] == "not shown equivalent"


def test_late_cv_is_not_decidable_when_the_sliding_mean_cannot_be_told_from_zero(tmp_path):
    """The unfiltered arm's late sliding mean: 100 values of a 50-episode window, CV 1. Counted as 100 independent
    values (what the run flagged) the mean is 20 standard errors from zero; over its effective ~2.4 values it is
    1.5, under the 2 of cv_zero_tol: its CV measures nothing and the claim is not decided on it."""
    out = reproduction(tmp_path, {"pf": [0.9, 0.91, 0.92], "none": [0.3, 0.31, 0.32]},
                       {"pf": [0.02, 0.022, 0.021], "none": [2.0, 2.0, 2.0]})  # sliding CV = half of these
    late = json.loads((out / "qtable" / "none-s0" / "metrics.json").read_text())["phases"]["late"]["sliding_mean"]
    assert late["cv_meaningful"] and not stats.cv_meaningful(late["mean"], late["std"], late["n"], 2.0, 50)
    data = report.build(out)
    c = {x["id"]: x for x in data["claims"]}["qtable.late_cv"]
    assert c["verdict"] == "not decidable" and "kind" not in c and "no filter in 3 of 3 runs" in c["why"]
    assert (c["a"]["arm"], c["b"]["arm"], c["higher_is_better"]) == ("pf", "none", False)  # shown, not tested
    assert c["b"]["mean"] == pytest.approx(1.0)
    row = next(ln for ln in report.render(data).splitlines() if ln.startswith("| Q-learning: filtering lowers"))
    assert "| **not decidable** | - | - |" in row and "cannot be told from zero" in row
    assert data["family_size"] == 4  # not in the family
    table = next(b for b in data["sections"][0]["blocks"] if b.get("title", "").startswith("Table 1"))
    none_row = next(r for r in table["rows"] if r[0] == "no filter")
    assert "not meaningful" in none_row[9]["note"] and not table["rows"][1][9]["note"]


# ---- NEAT: the re-test is the measure, arms per car ------------------------------------------------
def fake_neat_run(out: Path, arm: str, seed: int, retest: float, best: float, car: str | None = None,
                  level: tuple[float, float] = (20, 50), track: str | None = None) -> dict:
    """A NEAT unit's run (one seed) holding only what the report reads; ``car=None`` (``track=None``): a run from
    before the car (the track) had a choice."""
    a, d = level
    name = f"{car or 'old'}-{track or 'default'}-{arm}-a{a:g}-d{d:g}-s{seed}"
    run = out / "neat" / name
    run.mkdir(parents=True)
    config = {"seed": seed, "generations": 20, "pop_size": 30, "episodes_per_genome": 1, "max_steps": 500,
              "track": "oval", "retest_episodes": 20}
    metrics = {"best": best, "mean": best / 2, "mean_per_generation": [best / 4, best / 2],
               "retest": {"trained": {"mean": retest, "angle_noise": a, "distance_noise": d},
                          "higher": {"mean": retest / 2, "angle_noise": 30, "distance_noise": 75}}}
    (run / "config.json").write_text(json.dumps(config))
    (run / "metrics.json").write_text(json.dumps(metrics))
    meta = {"stage": "neat", "level": f"{a:g}/{d:g}", "angle_noise": a, "distance_noise": d, "filter": arm,
            "seed": seed} | ({} if car is None else {"car": car}) | ({} if track is None else {"track": track})
    return {"name": f"neat/{name}", "trainer": "neat", "out": f"neat/{name}", "meta": meta, "status": "done",
            "error": None, "wall_s": 1.0}


def write_units(out: Path, records: list[dict]) -> Path:
    (out / "units.json").write_text(json.dumps({"scale": "test", "command": "constructed", "units": records}))
    return out


def test_neat_claims_measure_the_retest_not_the_best_fitness(tmp_path):
    """Old runs (no car: the deterministic car). The filtered winners re-test higher while their best fitness at
    the last generation is lower: the claim follows the re-test; the best fitness is in the table beside it."""
    records = [fake_neat_run(tmp_path, arm, s, retest, best)
               for s in range(4) for arm, retest, best in (("pf", 900 + 10 * s, 8000 + s), ("none", 500 + 12 * s,
                                                                                               9000 + 3 * s))]
    data = report.build(write_units(tmp_path, records))
    c = {x["id"]: x for x in data["claims"]}
    primary = c["neat.retest.pf-vs-none@deterministic/20/50"]
    assert primary["verdict"] == "supported" and primary["measure"].startswith("winner's mean return over 20 re-test")
    assert (primary["a"]["mean"], primary["b"]["mean"]) == pytest.approx((915, 518))
    assert c["neat.robust.pf-vs-none@deterministic/20/50"]["measure"] == "winner's mean return at the higher noise"
    assert not any(k.startswith("neat.best") or k.startswith("neat.mean_fitness") for k in c)
    table = next(b for b in data["sections"][2]["blocks"] if "rows" in b)
    assert table["columns"][4].startswith("re-test, trained noise") and "best" in table["columns"][5]
    pf_row = next(r for r in table["rows"] if r[2] == "particle filter")
    assert pf_row[:4] == ["deterministic", "20/50", "particle filter", 4]
    assert pf_row[4]["mean"] == pytest.approx(915) and pf_row[5]["mean"] == pytest.approx(8001.5)


def test_neat_arms_are_grouped_by_car_with_pose_against_dead_reckoning(tmp_path):
    arms = {"none": 500, "oracle": 3000, "dead-reckoning": 700, "pose": 2000, "pf": 400, "kf": 450, "learned": 800}
    records = [fake_neat_run(tmp_path, arm, s, v + 7 * s * (i + 1), 8000, car=car)
               for car in ("deterministic", "actuation") for i, (arm, v) in enumerate(arms.items()) for s in range(3)]
    records += [fake_neat_run(tmp_path, arm, s, 900 + 50 * s * (arm == "pf"), 9000, car="deterministic",
                              level=(0, 0)) for arm in ("none", "pf") for s in range(3)]  # no noise: no claims
    records += [fake_neat_run(tmp_path, arm, s, v + 5 * s, 8000, car="actuation", track="tutorial")
                for arm, v in (("none", 400), ("pose", 1500)) for s in range(3)]  # a second track: its own setting
    data = report.build(write_units(tmp_path, records))
    ids = [x["id"] for x in data["claims"] if x["id"].startswith("neat.")]
    assert not any(i.endswith("@deterministic/0/0") for i in ids)
    for car in ("deterministic", "actuation"):
        for arm in ("pf", "pose", "kf", "learned"):
            assert f"neat.retest.{arm}-vs-none@{car}/20/50" in ids and f"neat.robust.{arm}-vs-none@{car}/20/50" in ids
        assert f"neat.retest.pose-vs-dead-reckoning@{car}/20/50" in ids
    assert not any("oracle" in i for i in ids)  # the upper bound: in the table, not a claim
    c = {x["id"]: x for x in data["claims"]}
    det, act = c["neat.retest.pose-vs-dead-reckoning@deterministic/20/50"], c[
        "neat.retest.pose-vs-dead-reckoning@actuation/20/50"]
    assert (det["a"]["arm"], det["b"]["arm"]) == ("pose", "dead-reckoning")
    assert "deterministic car" in det["claim"] and "does not test" in det["claim"]
    assert "actuation noise" in act["claim"] and "does not test" not in act["claim"]
    table = next(b for b in data["sections"][2]["blocks"] if "rows" in b)
    assert "neat.retest.pose-vs-none@actuation-tutorial/20/50" in ids
    assert "track tutorial" in c["neat.retest.pose-vs-none@actuation-tutorial/20/50"]["claim"]
    assert {(r[0], r[1], r[2]) for r in table["rows"]} >= {("actuation", "20/50", "oracle (true readings)"),
                                                           ("deterministic", "0/0", "particle filter")}
    figures = [b["figure"] for b in data["sections"][2]["blocks"] if "figure" in b]
    assert "figures/neat_fitness-a20-d50.png" in figures and "figures/neat_fitness-actuation-a20-d50.png" in figures
    assert "figures/neat_fitness-actuation-tutorial-a20-d50.png" in figures


# ---- DQN: judged by the runs that learned -------------------------------------------------------------
def fake_dqn_run(out: Path, arm: str, seed: int, success: float) -> dict:
    name = f"{arm}-s{seed}"
    run = out / "dqn" / name
    run.mkdir(parents=True)
    config = {"seed": seed, "env": {"task": "reach", "num_envs": 4}, "collector": {"total_frames": 1000},
              "logging": {"eval_episodes": 100}}
    k = round(100 * success)
    metrics = {"success_rate": k / 100, "successes": k, "episodes": 100, "mean_return": success, "obs_rmse": 0.1}
    (run / "config.json").write_text(json.dumps(config))
    (run / "metrics.json").write_text(json.dumps(metrics))
    return {"name": f"dqn/{name}", "trainer": "dqn", "out": f"dqn/{name}",
            "meta": {"stage": "dqn", "filter": arm, "seed": seed}, "status": "done", "error": None, "wall_s": 1.0}


def test_dqn_is_judged_by_the_runs_that_learned(tmp_path):
    """Bimodal runs: the particle filter's 5 runs all learn (~90 %), none of the unfiltered 5 does (0 %). Fisher's
    exact test on 5 of 5 against 0 of 5: p = 2 / 252, supported; no t interval over the success rates. A run at
    exactly the 50 % threshold counts as learned."""
    rates = {"pf": [0.9, 0.88, 0.92, 0.9, 0.5], "none": [0.0] * 5}
    records = [fake_dqn_run(tmp_path, a, s, r) for a, rs in rates.items() for s, r in enumerate(rs)]
    data = report.build(write_units(tmp_path, records))
    c = {x["id"]: x for x in data["claims"]}
    learned = c["dqn.learned"]
    assert learned["method"] == "Fisher's exact test on the runs that learned"
    assert learned["p"] == pytest.approx(2 / 252) and learned["verdict"] == "supported"
    assert (learned["a"]["note"], learned["b"]["note"]) == ("5 of 5 runs learned", "0 of 5 runs learned")
    assert "dqn.success" not in c
    text = report.render(data)
    row = next(ln for ln in text.splitlines() if ln.startswith("| Extension: DQN with the particle filter"))
    assert "5 of 5 runs learned" in row and "Fisher" in row
    assert report.LEARNED_THRESHOLD == 0.5


def test_dqn_pipeline_that_runs_at_zero_success_is_not_evidence(tmp_path):
    """Every arm at 0 %: the pipeline runs (verdict "runs", outside the family), and nothing is supported."""
    records = [fake_dqn_run(tmp_path, a, s, 0.0) for a in ("none", "kf", "pf") for s in range(3)]
    data = report.build(write_units(tmp_path, records))
    c = {x["id"]: x for x in data["claims"]}
    assert c["dqn.plugs_in"]["verdict"] == "runs" and "kind" not in c["dqn.plugs_in"]
    assert c["dqn.learned"]["verdict"] == "inconclusive" and c["dqn.learned"]["p"] == 1.0
    assert data["family_size"] == 1  # only dqn.learned
    assert not any(x["verdict"] == "supported" for x in data["claims"])
    row = next(ln for ln in report.render(data).splitlines() if ln.startswith("| Extension: the filter transform"))
    assert "| **runs** | - | - |" in row


def test_a_run_whose_metrics_the_report_cannot_read_is_listed_not_a_traceback(tmp_path):
    records = [fake_neat_run(tmp_path, arm, s, 500 + 10 * s, 8000, car="deterministic")
               for arm in ("none", "pf") for s in range(3)]
    bad = tmp_path / records[1]["out"] / "metrics.json"
    bad.write_text(json.dumps({"best": 1.0}))  # valid JSON, not a NEAT run's metrics
    data = report.build(write_units(tmp_path, records))
    problems = [p for st in data["stages"] for p in st["problems"]]
    assert any(str(bad) in p and "'mean'" in p for p in problems), problems
    retest = next(c for c in data["claims"] if c["id"] == "neat.retest.pf-vs-none@deterministic/20/50")
    assert (retest["a"]["n"], retest["b"]["n"]) == (3, 2)

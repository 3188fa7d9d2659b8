"""Tests of trainers.qtable: the batched update rule, a small run that learns, exact resume, the
run directory (metrics, figures, checkpoints), compare/sweep outputs, and clean CLI errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from trainers import qtable

SMALL = ["--episodes", "800", "--num-envs", "64", "--num-particles", "20", "--eval-episodes", "1000",
         "--obs-model", "cartesian", "--checkpoint-every", "400", "--quiet"]


def reference_update(q, s, a, r, s_next, terminated, alpha, gamma):
    """The documented rule, one transition at a time: TD errors from the table before the step, each
    touched entry moved by alpha x the mean of its TD errors."""
    before = q.clone()
    groups: dict[tuple[int, int], list[float]] = {}
    for i in range(len(s)):
        boot = 0.0 if bool(terminated[i]) else float(before[s_next[i]].max())
        delta = float(r[i]) + gamma * boot - float(before[s[i], a[i]])
        groups.setdefault((int(s[i]), int(a[i])), []).append(delta)
    for (si, ai), deltas in groups.items():
        q[si, ai] += alpha * sum(deltas) / len(deltas)
    return q


def test_update_equals_python_loop_with_collisions():
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    s = torch.tensor([0, 0, 0, 1, 2, 2, 3, 3, 1, 0])
    a = torch.tensor([1, 1, 1, 0, 2, 2, 1, 0, 0, 2])  # (0, 1) three times, (2, 2) and (1, 0) twice
    s_next = torch.tensor([1, 2, 3, 0, 0, 1, 2, 3, 3, 0])
    r = torch.randn(10, generator=gen)
    terminated = torch.tensor([0, 1, 0, 0, 1, 0, 0, 1, 0, 0], dtype=torch.bool)
    ref = reference_update(q.clone(), s, a, r, s_next, terminated, 0.1, 0.9)
    got = q.clone()
    qtable.q_update(got, s, a, r, s_next, terminated, 0.1, 0.9)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)


def test_update_collision_rule_is_the_mean():
    q = torch.zeros(2, 2, dtype=torch.float64)
    s, a = torch.tensor([0, 0]), torch.tensor([1, 1])
    term = torch.tensor([True, True])
    qtable.q_update(q, s, a, torch.tensor([1.0, 3.0]), s, term, 0.5, 0.9)
    assert q[0, 1].item() == pytest.approx(0.5 * 2.0)  # alpha x mean(1, 3), not x their sum
    assert q.sum().item() == pytest.approx(1.0)


def test_truncation_bootstraps_termination_does_not():
    q = torch.tensor([[0.0, 0.0], [10.0, 4.0]], dtype=torch.float64)
    for terminated, expected in ((False, 0.5 * (1.0 + 0.9 * 10.0)), (True, 0.5)):
        qq = q.clone()
        qtable.q_update(qq, torch.tensor([0]), torch.tensor([0]), torch.tensor([1.0]), torch.tensor([1]),
                        torch.tensor([terminated]), 0.5, 0.9)
        assert qq[0, 0].item() == pytest.approx(expected)


def test_epsilon_decays_exponentially_from_start_to_end():
    cfg = {**qtable.default_config(), "episodes": 100}
    assert qtable.epsilon_at(cfg, 0) == pytest.approx(1.0)
    assert qtable.epsilon_at(cfg, 50) == pytest.approx(10 ** -2.5)
    assert qtable.epsilon_at(cfg, 100) == pytest.approx(1e-5)


def test_wilson_interval_contains_the_rate():
    lo, hi = qtable.wilson_interval(30, 100, 1.959964)
    assert lo < 0.3 < hi and hi - lo < 0.2
    assert qtable.wilson_interval(0, 50, 1.959964)[0] == 0.0


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("qtable") / "run"
    metrics = qtable.main(["--filter", "pf", "--out", str(out), "--seed", "0", *SMALL])
    return out, metrics


def test_small_run_learns(small_run):
    _, m = small_run
    assert m["eval"]["episodes"] >= 1000
    # the trained greedy policy beats a random one well beyond both intervals
    assert m["eval"]["ci95"][0] > m["random_policy"]["ci95"][1]
    assert m["eval"]["success_rate"] > m["random_policy"]["success_rate"] + 0.1


def test_run_directory_and_metrics_fields(small_run):
    out, _ = small_run
    with open(out / "metrics.json") as f:
        m = json.load(f)
    for phase in ("early", "late"):
        for series in ("raw", "sliding_mean"):
            stats = m["phases"][phase][series]
            assert {"mean", "variance", "cv", "cv_meaningful", "n"} <= set(stats)
    assert len(m["sliding_mean"]) == m["episodes"] - m["window"] + 1
    assert {"success_rate", "ci95", "episodes"} <= set(m["eval"])
    assert m["eval"]["ci95"][0] <= m["eval"]["success_rate"] <= m["eval"]["ci95"][1]
    assert m["train_time_s"] > 0 and m["episodes_per_s"] > 0
    assert np.load(out / "returns.npy").shape == (800,)
    assert np.load(out / "successes.npy").dtype == bool
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["filter"] == "pf" and cfg["env"]["obs_model"] == "cartesian" and cfg["alpha"] == 0.001
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    torch.testing.assert_close(ckpt["q"], torch.load(out / "q_table.pt", weights_only=True))
    assert ckpt["q"].shape == (51, 51, 24)
    for name in ("learning_curve.png", "late_phase.png", "path.png"):
        assert (out / name).stat().st_size > 1000


def test_resume_equals_uninterrupted(tmp_path):
    args = ["--filter", "pf", "--episodes", "300", "--num-envs", "32", "--num-particles", "10",
            "--eval-episodes", "100", "--checkpoint-every", "100", "--quiet", "--seed", "3"]
    full = qtable.main([*args, "--out", str(tmp_path / "full")])
    assert qtable.main([*args, "--out", str(tmp_path / "cut"), "--stop-after", "100"]) is None
    assert not (tmp_path / "cut" / "metrics.json").exists()
    resumed = qtable.main(["--resume", str(tmp_path / "cut"), "--quiet"])
    q_full = torch.load(tmp_path / "full" / "q_table.pt", weights_only=True)
    q_cut = torch.load(tmp_path / "cut" / "q_table.pt", weights_only=True)
    assert torch.equal(q_full, q_cut) and q_full.abs().sum() > 0
    np.testing.assert_array_equal(np.load(tmp_path / "full" / "returns.npy"), np.load(tmp_path / "cut" / "returns.npy"))
    timing = {"train_time_s", "train_cpu_time_s", "eval_time_s", "episodes_per_s", "env_steps_per_s", "config"}
    assert {k: v for k, v in full.items() if k not in timing} == {k: v for k, v in resumed.items() if k not in timing}


@pytest.mark.parametrize("argv", [
    ["--filter", "foo"],
    ["--episodes", "0"],
    ["--obs-sigma", "-0.1"],
    ["--range-sigma", "nan"],
    ["--num-envs", "two"],
    ["--gamma", "1.5"],
    ["--resume", "/nonexistent/run"],
    ["compare", "--filters", "pf", "bogus"],
])
def test_bad_cli_values_exit_with_one_line(argv):
    with pytest.raises(SystemExit) as info:
        qtable.main(argv)
    message = info.value.code
    assert isinstance(message, str) and "\n" not in message and "error" in message


def test_unwritable_out_exits_with_one_line(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(SystemExit) as info:
        qtable.main(["--out", str(blocker / "run"), "--episodes", "10"])
    assert isinstance(info.value.code, str) and "\n" not in info.value.code and "--out" in info.value.code


def test_cli_error_has_no_traceback():
    proc = subprocess.run([sys.executable, "-m", "trainers.qtable", "--filter", "foo"], capture_output=True,
                          text=True, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode != 0
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr and "--filter" in lines[0]


def test_compare_and_sweep_write_tables_and_figures(tmp_path):
    common = ["--episodes", "100", "--num-envs", "32", "--eval-episodes", "20", "--seeds", "1", "--quiet"]
    qtable.main(["compare", "--filters", "none", "kf", "--out", str(tmp_path / "cmp"), *common])
    text = (tmp_path / "cmp" / "compare.md").read_text()
    assert "paper: with PF" in text and "66.98%" in text and "Kalman filter" in text
    for name in ("learning_curves.png", "late_phase.png", "paths.png"):
        assert (tmp_path / "cmp" / name).stat().st_size > 1000
    qtable.main(["sweep", "--filters", "none", "--out", str(tmp_path / "sweep"), *common])
    sweep = (tmp_path / "sweep" / "sweep.md").read_text()
    assert "Cartesian 1.0" in sweep and "radar" in sweep
    assert (tmp_path / "sweep" / "sweep.png").stat().st_size > 1000


def test_node_index_adds_the_next_node_to_the_state():
    cfg = {**qtable.default_config(), "node_index": True, "filter": "none"}
    env = qtable.make_env(cfg, 2, 0)
    assert qtable.table_shape(cfg, env) == (51, 51, env.num_nodes, env.num_actions)
    obs = torch.tensor([[3.0, 3.0], [3.0, 3.0]])
    idx = qtable.state_index(obs, torch.tensor([0, 5]), env, cfg)
    assert idx[0] != idx[1] and int(idx.max()) < 51 * 51 * env.num_nodes

"""Tests of trainers.qtable: the batched update rule and that the flags reach it, a small run that learns, the
run directory, exact resume (and that a resume really starts from the checkpoint), checkpoints that are data,
edited or broken run files (a malformed config.json, a loadable checkpoint of the wrong structure, another
trainer's directory, a read-only one), one writer per run directory (real processes), Ctrl-C, runs too big
for the memory, and one-line CLI errors with exit code 2."""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import configs
from envs.grid import GridNavEnv
from tests.cli_exit import dead_pid, deny_writes, expect_one_line_exit, lock_held_elsewhere, snapshot
from trainers import cli, qtable, rundir
from trainers.rundir import RunDir, load_tensors

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--episodes", "800", "--num-envs", "64", "--num-particles", "20", "--eval-episodes", "1000",
         "--obs-model", "cartesian", "--checkpoint-every", "400", "--quiet"]
TINY = ["--filter", "pf", "--episodes", "300", "--num-envs", "32", "--num-particles", "10", "--eval-episodes", "100",
        "--checkpoint-every", "100", "--quiet", "--no-figures", "--seed", "3"]
TIMING = {"train_time_s", "train_cpu_time_s", "eval_time_s", "episodes_per_s", "env_steps_per_s"}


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


def one_line_exit(capsys, argv) -> str:
    return expect_one_line_exit(capsys, qtable.main, "python -m trainers.qtable", argv)


# ---- the update ------------------------------------------------------------------------------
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
    qtable.q_update(q, s, a, torch.tensor([1.0, 3.0]), s, torch.tensor([True, True]), 0.5, 0.9)
    assert q[0, 1].item() == pytest.approx(0.5 * 2.0)  # alpha x mean(1, 3), not x their sum
    assert q.sum().item() == pytest.approx(1.0)


def test_update_by_hand_truncation_bootstraps_termination_does_not():
    q = torch.tensor([[2.0, 0.0], [10.0, 4.0]], dtype=torch.float64)
    # Q(0,0) = 2 -> 2 + 0.3 * (1 + 0.5 * max(10, 4) - 2) = 3.2 when not terminated; 2 + 0.3 * (1 - 2) = 1.7 if it is
    for terminated, expected in ((False, 3.2), (True, 1.7)):
        qq = q.clone()
        qtable.q_update(qq, torch.tensor([0]), torch.tensor([0]), torch.tensor([1.0]), torch.tensor([1]),
                        torch.tensor([terminated]), 0.3, 0.5)
        assert qq[0, 0].item() == pytest.approx(expected)


def test_hyperparameters_reach_the_update(tmp_path, monkeypatch):
    """--alpha and --gamma (not the config defaults) are what the loop's updates use."""
    real, seen = qtable.q_update, {"steps": 0, "bootstrapped": 0}

    def spy(q, s, a, r, s_next, terminated, alpha, gamma):
        before = q.clone()
        delta = real(q, s, a, r, s_next, terminated, alpha, gamma)
        torch.testing.assert_close(q, reference_update(before, s, a, r, s_next, terminated, 0.3, 0.5), rtol=0,
                                   atol=1e-9)
        seen["steps"] += 1
        seen["bootstrapped"] += int(((before[s_next].amax(-1) != 0) & ~terminated).sum())
        return delta

    monkeypatch.setattr(qtable, "q_update", spy)
    qtable.main(["--filter", "none", "--episodes", "20", "--num-envs", "8", "--eval-episodes", "10", "--alpha", "0.3",
                 "--gamma", "0.5", "--quiet", "--no-figures", "--out", str(tmp_path / "run")])
    assert seen["steps"] > 10 and seen["bootstrapped"] > 0  # gamma entered the TD errors


def test_epsilon_decays_exponentially_from_start_to_end():
    cfg = {**qtable.training_defaults(), "episodes": 100}
    assert qtable.epsilon_at(cfg, 0) == pytest.approx(1.0)
    assert qtable.epsilon_at(cfg, 50) == pytest.approx(10 ** -2.5)
    assert qtable.epsilon_at(cfg, 100) == pytest.approx(1e-5)


def test_node_index_adds_the_next_node_to_the_state():
    cfg = {**qtable.training_defaults(), "node_index": True}
    env = GridNavEnv(batch_size=[2])
    obs = torch.tensor([[3.0, 3.0], [3.0, 3.0]])
    idx = qtable.state_index(obs, torch.tensor([0, 5]), env, cfg)
    assert idx[0] != idx[1] and int(idx.max()) < 51 * 51 * env.num_nodes


# ---- a small run -----------------------------------------------------------------------------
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
    out, returned = small_run
    m = json.loads((out / "metrics.json").read_text())
    assert m == returned
    for phase in ("early", "late"):
        for series in ("raw", "sliding_mean"):
            assert {"mean", "variance", "cv", "cv_meaningful", "n"} <= set(m["phases"][phase][series])
    assert m["phases"]["late"]["episodes"] == [800 - 266, 800]
    assert m["eval"]["ci95"][0] <= m["eval"]["success_rate"] <= m["eval"]["ci95"][1]
    assert m["train_time_s"] > 0 and m["episodes_per_s"] > 0
    episodes = load_tensors(out / "episodes.pt")
    assert episodes["returns"].shape == (800,) and episodes["successes"].dtype == torch.bool
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["filter"] == "pf" and cfg["env"]["obs_model"] == "cartesian" and cfg["alpha"] == 0.001
    torch.testing.assert_close(load_tensors(out / "checkpoint.pt")["q"], load_tensors(out / "q_table.pt"))
    assert load_tensors(out / "q_table.pt").shape == (51, 51, 24)
    assert len(json.loads((out / "eval.json").read_text())["greedy"]["path"]["true"]) >= 2
    for name in ("learning_curve.png", "late_phase.png", "path.png"):
        assert (out / name).stat().st_size > 1000


# ---- resume ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An uninterrupted run and one stopped at episode 200 (checkpoints at 100 and 200), with the number of
    env steps each executed."""
    root = tmp_path_factory.mktemp("resume")
    calls = count_steps()
    with calls:
        full = qtable.main([*TINY, "--out", str(root / "full")])
        full_steps = calls.n
        assert qtable.main([*TINY, "--out", str(root / "cut"), "--stop-after", "200"]) is None
        cut_steps = calls.n - full_steps
    return {"root": root, "full": full, "full_steps": full_steps, "cut_steps": cut_steps}


class count_steps:
    """Counts GridNavEnv._step calls while active (training and evaluation alike)."""

    def __enter__(self):
        self.n, self.real = 0, GridNavEnv._step

        def counted(env, td):
            self.n += 1
            return self.real(env, td)

        GridNavEnv._step = counted
        return self

    def __exit__(self, *exc):
        GridNavEnv._step = self.real


def cut_copy(runs, tmp_path) -> Path:
    dest = tmp_path / "cut"
    shutil.copytree(runs["root"] / "cut", dest)
    return dest


def same_result(full: dict, resumed: dict, full_dir: Path, resumed_dir: Path) -> None:
    assert {k: v for k, v in full.items() if k not in TIMING} == {k: v for k, v in resumed.items() if k not in TIMING}
    assert torch.equal(load_tensors(full_dir / "q_table.pt"), load_tensors(resumed_dir / "q_table.pt"))
    for key, value in load_tensors(full_dir / "episodes.pt").items():
        assert torch.equal(value, load_tensors(resumed_dir / "episodes.pt")[key])


def test_resume_equals_uninterrupted_and_starts_from_the_checkpoint(runs, tmp_path):
    cut = cut_copy(runs, tmp_path)
    assert not (cut / "metrics.json").exists()
    assert load_tensors(cut / "checkpoint.pt")["counters"]["finished"] == 200
    with count_steps() as calls:
        resumed = qtable.main(["--resume", str(cut), "--quiet"])
    same_result(runs["full"], resumed, runs["root"] / "full", cut)
    # a restart from scratch would redo the cut run's steps: the two parts add up to the whole
    assert runs["cut_steps"] > 0 and runs["cut_steps"] + calls.n == runs["full_steps"]


def test_resume_falls_back_to_the_previous_checkpoint(runs, tmp_path, capsys):
    cut = cut_copy(runs, tmp_path)
    (cut / "checkpoint.pt").write_bytes((cut / "checkpoint.pt").read_bytes()[:1000])  # truncated
    resumed = qtable.main(["--resume", str(cut), "--quiet"])
    err = capsys.readouterr().err
    assert "checkpoint.prev.pt" in err and "checkpoint.pt" in err and len(err.strip().splitlines()) == 1
    same_result(runs["full"], resumed, runs["root"] / "full", cut)


@pytest.mark.parametrize("content", [b"", b"garbage, not a checkpoint", "truncated"])
def test_broken_checkpoint_without_fallback_is_one_line(runs, tmp_path, capsys, content):
    cut = cut_copy(runs, tmp_path)
    (cut / "checkpoint.prev.pt").unlink()
    data = (cut / "checkpoint.pt").read_bytes()
    (cut / "checkpoint.pt").write_bytes(data[: len(data) // 2] if content == "truncated" else content)
    assert "checkpoint.pt" in one_line_exit(capsys, ["--resume", str(cut), "--quiet"])


class WritesAFile:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


@pytest.mark.parametrize("how", ["torch.save", "pickle"])
def test_crafted_pickle_checkpoint_is_refused(runs, tmp_path, capsys, how):
    cut, marker = cut_copy(runs, tmp_path), tmp_path / "pwned"
    (cut / "checkpoint.prev.pt").unlink()
    with open(cut / "checkpoint.pt", "wb") as f:
        if how == "torch.save":
            torch.save({"q": WritesAFile(marker)}, f)
        else:
            pickle.dump({"q": WritesAFile(marker)}, f, protocol=2)
    line = one_line_exit(capsys, ["--resume", str(cut), "--quiet"])
    assert "checkpoint.pt" in line and "refused" in line
    assert not any(w in line for w in ("weights_only", "can still be loaded", "trust"))  # no advice to load it
    assert not marker.exists()


@pytest.mark.parametrize("edit, key", [({"alpha": 0.5}, "alpha"), ({"episodes": "many"}, "episodes"),
                                        ({"env": {"obs_model": "cartesian"}}, "env.obs_model")])
def test_edited_config_is_refused_naming_the_key(runs, tmp_path, capsys, edit, key):
    cut = cut_copy(runs, tmp_path)
    cfg = json.loads((cut / "config.json").read_text())
    for k, v in edit.items():
        cfg[k] = {**cfg[k], **v} if isinstance(v, dict) else v
    (cut / "config.json").write_text(json.dumps(cfg))
    assert repr(key) in one_line_exit(capsys, ["--resume", str(cut), "--quiet"])


def test_config_file_with_resume_is_refused(runs, tmp_path, capsys):
    cut = cut_copy(runs, tmp_path)
    (tmp_path / "c.yaml").write_text("alpha: 0.5\n")
    assert "--config" in one_line_exit(capsys, ["--resume", str(cut), "--config", str(tmp_path / "c.yaml")])


@pytest.mark.parametrize("text", ["", "{\"filter\": \"pf\", \"epis", "not json at all"])
def test_broken_config_is_one_line_naming_the_file(runs, tmp_path, capsys, text):
    cut = cut_copy(runs, tmp_path)
    (cut / "config.json").write_text(text)
    assert "config.json" in one_line_exit(capsys, ["--resume", str(cut), "--quiet"])


def test_new_run_into_another_run_is_refused_unless_overwrite(runs, tmp_path, capsys):
    cut = cut_copy(runs, tmp_path)
    before = (cut / "config.json").read_text()
    assert "--overwrite" in one_line_exit(capsys, [*TINY, "--out", str(cut)])
    assert (cut / "config.json").read_text() == before
    argv = [*TINY, "--episodes", "40", "--checkpoint-every", "20", "--out", str(cut), "--overwrite"]
    assert qtable.main(argv)["episodes"] == 40


# ---- one writer per run directory, and Ctrl-C ----------------------------------------------------------
LONG = ["--filter", "none", "--episodes", "1000000", "--num-envs", "8", "--eval-episodes", "10",
        "--checkpoint-every", "200", "--quiet", "--no-figures"]
SHORT = ["--filter", "none", "--episodes", "20", "--num-envs", "8", "--eval-episodes", "10", "--quiet", "--no-figures"]
CHILD_ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def test_a_second_writer_and_a_resume_of_a_live_run_are_refused_and_ctrl_c_names_the_resume_command(tmp_path,
                                                                                                        capsys):
    out = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "-m", "trainers.qtable", *LONG, "--seed", "1", "--out", str(out)],
                             cwd=ROOT, env=CHILD_ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 180
        while not (out / "checkpoint.pt").is_file():  # it trains
            assert first.poll() is None and time.monotonic() < deadline, first.stderr.read() if first.poll() else ""
            time.sleep(0.1)
        # another writer into the same directory (two runs started with --overwrite), a real process: refused
        second = subprocess.run([sys.executable, "-m", "trainers.qtable", *SHORT, "--seed", "2", "--out", str(out),
                                 "--overwrite"], cwd=ROOT, env=CHILD_ENV, capture_output=True, text=True, timeout=180)
        lines = second.stderr.strip().splitlines()
        assert second.returncode == 2 and len(lines) == 1 and f"pid {first.pid}" in lines[0], second.stderr
        assert f"pid {first.pid}" in one_line_exit(capsys, ["--resume", str(out), "--quiet"])  # a resume of it too
        assert json.loads((out / "config.json").read_text())["seed"] == 1  # the first run's files only
        first.send_signal(signal.SIGINT)
        _, err = first.communicate(timeout=180)
    finally:
        first.kill()
        first.wait()
    lines = err.strip().splitlines()
    assert first.returncode == 130 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("python -m trainers.qtable: interrupted: ") and str(out / "checkpoint.pt") in lines[0]
    assert f"python -m trainers.qtable --resume {out}" in lines[0]
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no lock or temporary file left behind
    assert qtable.main(["--resume", str(out), "--quiet", "--stop-after", "1"]) is None  # the command it names


def test_a_run_directory_another_process_holds_is_refused_and_nothing_is_written(runs, tmp_path, capsys):
    cut = cut_copy(runs, tmp_path)
    before = snapshot(cut)
    with lock_held_elsewhere(cut) as holder, count_steps() as calls:
        line = one_line_exit(capsys, ["--resume", str(cut), "--quiet"])
        assert f"pid {holder.pid}" in line and str(cut) in line
        assert f"pid {holder.pid}" in one_line_exit(capsys, [*TINY, "--out", str(cut), "--overwrite"])
        assert snapshot(cut) == before and calls.n == 0
    with lock_held_elsewhere(tmp_path / "seeds") as holder:  # a run of several seeds: its directory is locked
        assert f"pid {holder.pid}" in one_line_exit(capsys, [*ONE_SEED, "--seeds", "1", "2", "--out",
                                                             str(tmp_path / "seeds")])
        assert snapshot(tmp_path / "seeds") == {}


def test_ctrl_c_in_a_run_names_its_last_checkpoint_and_releases_the_directory(tmp_path, monkeypatch):
    real, saves = qtable.q_update, []
    monkeypatch.setattr(RunDir, "save_checkpoint", lambda self, state, real_save=RunDir.save_checkpoint: (
        saves.append(1), real_save(self, state)))

    def interrupted_after_a_checkpoint(*args):
        if saves:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(qtable, "q_update", interrupted_after_a_checkpoint)
    out = tmp_path / "run"
    with pytest.raises(cli.Interrupted) as info:  # still a KeyboardInterrupt for in-process callers
        qtable.main([*TINY, "--out", str(out)])
    message = str(info.value)
    assert str(out / "checkpoint.pt") in message and f"python -m trainers.qtable --resume {out}" in message
    assert not (out / rundir.LOCK).exists()
    monkeypatch.undo()
    assert qtable.main(["--resume", str(out), "--quiet"])["episodes"] == 300


def test_stale_temp_files_of_a_killed_writer_are_removed_on_resume(runs, tmp_path):
    cut = cut_copy(runs, tmp_path)
    stale = [cut / f".checkpoint.pt.{dead_pid()}.tmp", cut / f".config.json.{dead_pid()}.tmp"]
    for path in stale:
        path.write_bytes(b"half a checkpoint")
    same_result(runs["full"], qtable.main(["--resume", str(cut), "--quiet"]), runs["root"] / "full", cut)
    assert not any(p.exists() for p in stale)


@pytest.mark.parametrize("wrong", ["a list", "other keys", "a tensor of another shape", "logs out of step"])
def test_a_loadable_checkpoint_of_the_wrong_structure_falls_back_to_the_previous(runs, tmp_path, capsys, wrong):
    cut = cut_copy(runs, tmp_path)
    state = load_tensors(cut / "checkpoint.pt")
    bad = {"a list": [1, 2, 3], "other keys": {"config": state["config"], "q": torch.zeros(3)},
           "a tensor of another shape": {**state, "ret": torch.zeros(5, dtype=torch.float64)},
           "logs out of step": {**state, "counters": {**state["counters"], "finished": 150}}}[wrong]
    torch.save(bad, cut / "checkpoint.pt")  # a valid torch file, but not a checkpoint of this run
    resumed = qtable.main(["--resume", str(cut), "--quiet"])
    err = capsys.readouterr().err
    assert "checkpoint.pt" in err and "previous checkpoint" in err and len(err.strip().splitlines()) == 1
    same_result(runs["full"], resumed, runs["root"] / "full", cut)


# ---- every saved file checked before anything runs ------------------------------------------------------
@pytest.mark.parametrize("edit, words", [
    ({"episodes": None}, ["'episodes'", "missing"]),  # None: the key deleted
    ({"num_envs": "32"}, ["'num_envs'", '"32"']),
    ({"filter": 3}, ["'filter'", "3"]),
    ({"episodes": [300]}, ["'episodes'", "[300]"]),
    ({"device": "cuda:7"}, ["'device'", "cuda:7"]),
    ({"threads": 10000}, ["'threads'", "10000"]),
    ({"num_envs": 2147483647}, ["num_envs 2147483647", "memory"]),
    ({"num_particles": 2000000000}, ["num_particles 2000000000", "memory"]),
    ({"eval_episodes": 2000000000}, ["eval_episodes 2000000000", "memory"]),
    ({"env": {"obs_model": "sonar"}}, ["'env.obs_model'", "sonar"]),
    ({"env": None}, ["'env'", "missing"]),
])
def test_a_malformed_config_json_is_one_line_before_anything_runs(runs, tmp_path, capsys, edit, words):
    cut = cut_copy(runs, tmp_path)
    cfg = json.loads((cut / "config.json").read_text())
    for key, value in edit.items():
        if value is None:
            del cfg[key]
        else:
            cfg[key] = {**cfg[key], **value} if isinstance(value, dict) else value
    (cut / "config.json").write_text(json.dumps(cfg))
    before = snapshot(cut)
    with count_steps() as calls:
        line = one_line_exit(capsys, ["--resume", str(cut), "--quiet"])
    assert "config.json" in line and all(w in line for w in words), line
    assert snapshot(cut) == before and calls.n == 0


def test_another_trainers_run_directory_is_one_line(runs, tmp_path, capsys):
    from trainers import dqn
    from trainers import neat as tn

    cut = cut_copy(runs, tmp_path)
    (cut / "config.json").write_text(json.dumps(configs.load("dqn")))  # a dqn run's keys
    before = snapshot(cut)
    assert "not a config of python -m trainers.qtable" in one_line_exit(capsys, ["--resume", str(cut)])
    shutil.copy(runs["root"] / "cut" / "config.json", cut / "config.json")
    for trainer, prog in ((dqn, "python -m trainers.dqn"), (tn, "python -m trainers.neat")):
        line = expect_one_line_exit(capsys, trainer.main, prog, ["--resume", str(cut)])
        assert f"not a config of {prog}" in line and "config.json" in line
    assert snapshot(cut) == {**before, "config.json": (runs["root"] / "cut" / "config.json").read_bytes()}


def test_a_read_only_run_directory_is_refused_before_training(runs, tmp_path, capsys, monkeypatch):
    cut = cut_copy(runs, tmp_path)
    deny_writes(monkeypatch, cut)
    before = snapshot(cut)
    with count_steps() as calls:
        line = one_line_exit(capsys, ["--resume", str(cut), "--quiet"])
    assert str(cut) in line and "read-only" in line and calls.n == 0 and snapshot(cut) == before


@pytest.mark.parametrize("argv, words", [
    (["--num-envs", "2147483647"], ["num_envs 2147483647"]),
    (["--num-particles", "2000000000"], ["num_particles 2000000000"]),
    (["--eval-episodes", "2000000000"], ["eval_episodes 2000000000"]),
    (["--config", "CONFIG"], ["grid_points 100000"]),
])
def test_a_run_that_cannot_fit_in_memory_is_one_line_before_anything_is_written(tmp_path, capsys, argv, words):
    (tmp_path / "c.yaml").write_text("grid_points: 100000\n")  # a Q-table of 100000^2 x 24 entries
    argv = [str(tmp_path / "c.yaml") if w == "CONFIG" else w for w in argv]
    line = one_line_exit(capsys, [*TINY, *argv, "--out", str(tmp_path / "run")])
    assert "memory" in line and all(w in line for w in words), line
    assert not (tmp_path / "run").exists()


def test_threads_beyond_the_machines_cores_are_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "trainers.qtable", *SHORT, "--threads", "10000", "--out",
                           str(tmp_path / "run")], capture_output=True, text=True, cwd=ROOT, env=CHILD_ENV, timeout=300)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "--threads" in lines[0] and "10000" in lines[0], proc.stderr
    assert not (tmp_path / "run").exists()


# ---- bad command lines -----------------------------------------------------------------------
@pytest.mark.parametrize("argv, words", [
    (["--filter", "foo"], "--filter"),
    (["--episodes", "0"], "--episodes"),
    (["--obs-sigma", "-0.1"], "--obs-sigma"),
    (["--range-sigma", "nan"], "--range-sigma"),
    (["--num-envs", "two"], "--num-envs"),
    (["--gamma", "1.5"], "--gamma"),
    (["--threads", "-1"], "--threads"),
    (["--seed", "-1"], "--seed"),
    (["--seed", str(2**31)], "--seed"),
    (["--seed", "1" * 40], "--seed"),
    (["--device", "cuda"], "cuda"),
    (["--device", "mps"], "mps"),
    (["--device", "tpu"], "--device"),
    (["--resume", "/nonexistent/run"], "/nonexistent/run"),
])
def test_bad_cli_values_exit_2_with_one_line(capsys, tmp_path, monkeypatch, argv, words):
    monkeypatch.chdir(tmp_path)
    assert words in one_line_exit(capsys, [*argv, "--episodes", "10"] if argv[0] != "--episodes" else argv)
    assert list(tmp_path.iterdir()) == []  # nothing written (the default --out is under runs/)


@pytest.mark.parametrize("text, words", [
    ("episodes: [1, 2\n", "not valid YAML"),
    ("- a list\n", "mapping"),
    ("alpha: fast\n", "'alpha'"),
    ("no_such_key: 1\n", "'no_such_key'"),
    ("env: {obs_sigma: -1.0}\n", "obs_sigma"),
    ("seed: -5\n", "seed"),
    ("threads: -1\n", "threads"),
    ("confidence: 1.5\n", "confidence"),
    ("device: cuda\n", "cuda"),
])
def test_bad_config_file_exits_2_with_one_line(capsys, tmp_path, text, words):
    (tmp_path / "c.yaml").write_text(text)
    line = one_line_exit(capsys, ["--config", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "run")])
    assert words in line
    assert not (tmp_path / "run").exists()


def test_config_file_sets_the_defaults_and_flags_win(tmp_path):
    (tmp_path / "c.yaml").write_text("episodes: 30\nnum_envs: 8\neval_episodes: 10\nalpha: 0.25\nfigures: false\n")
    qtable.main(["--config", str(tmp_path / "c.yaml"), "--filter", "none", "--alpha", "0.5", "--quiet",
                 "--out", str(tmp_path / "run")])
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert (cfg["episodes"], cfg["num_envs"], cfg["alpha"]) == (30, 8, 0.5)


@pytest.mark.parametrize("make_out", ["file", "under-a-file"])
def test_out_that_cannot_be_a_directory_exits_2(capsys, tmp_path, make_out):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    out = blocker if make_out == "file" else blocker / "run"
    assert "--out" in one_line_exit(capsys, ["--out", str(out), "--episodes", "10"])


def test_cli_error_has_exit_code_2_and_no_traceback():
    proc = subprocess.run([sys.executable, "-m", "trainers.qtable", "--device", "cuda:7"], capture_output=True,
                          text=True, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"})
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr and "cuda:7" in lines[0]


# ---- several seeds -------------------------------------------------------------------------------
ONE_SEED = TINY[: TINY.index("--seed")]  # TINY without its --seed


def test_seeds_each_write_the_run_their_seed_writes_alone(runs, tmp_path):
    threads = torch.get_num_threads()
    many = qtable.main([*ONE_SEED, "--seeds", "4", "3", "--out", str(tmp_path)])  # TINY is the run of seed 3
    assert sorted(many) == [3, 4] and torch.get_num_threads() == threads
    alone, seed3 = runs["root"] / "full", tmp_path / "seed-3"
    for name in ("config.json", "eval.json"):
        assert json.loads((seed3 / name).read_text()) == json.loads((alone / name).read_text()), name
    same_result(runs["full"], many[3], alone, seed3)
    assert json.loads((tmp_path / "seed-4" / "config.json").read_text())["seed"] == 4
    assert not torch.equal(load_tensors(seed3 / "q_table.pt"), load_tensors(tmp_path / "seed-4" / "q_table.pt"))


def test_seeds_keep_finished_runs_and_refuse_another_config_unless_overwrite(tmp_path, capsys):
    argv = [*ONE_SEED, "--episodes", "60", "--checkpoint-every", "30", "--seeds", "1", "2", "--out", str(tmp_path)]
    first = qtable.main(argv)
    with count_steps() as calls:
        again = qtable.main(argv)
    assert calls.n == 0 and again == first  # finished runs are reused, not run again
    line = one_line_exit(capsys, [*argv, "--alpha", "0.5"])
    assert "seed-1" in line and "alpha" in line and "--overwrite" in line
    qtable.main([*argv, "--alpha", "0.5", "--overwrite"])
    assert all(json.loads((tmp_path / f"seed-{k}" / "config.json").read_text())["alpha"] == 0.5 for k in (1, 2))


def test_seeds_finish_again_a_run_whose_metrics_json_is_no_metrics(tmp_path, capsys):
    argv = [*ONE_SEED, "--episodes", "60", "--checkpoint-every", "30", "--seeds", "1", "--out", str(tmp_path)]
    first = qtable.main(argv)
    (tmp_path / "seed-1" / "metrics.json").write_text('{"eval": "high"}')  # JSON, but no run's metrics
    again = qtable.main(argv)
    assert "metrics.json" in capsys.readouterr().err
    assert {k: v for k, v in again[1].items() if k not in TIMING} == {k: v for k, v in first[1].items()
                                                                     if k not in TIMING}


def test_a_resume_may_change_the_thread_count_alone(runs, tmp_path):
    cut = cut_copy(runs, tmp_path)
    cfg = json.loads((cut / "config.json").read_text())
    (cut / "config.json").write_text(json.dumps({**cfg, "threads": 1}))  # another machine: it does not change results
    same_result(runs["full"], qtable.main(["--resume", str(cut), "--quiet"]), runs["root"] / "full", cut)


@pytest.mark.parametrize("argv, words", [
    (["--seeds", "3", "3"], "appears twice"),
    (["--seeds", "3", "--seed", "4"], "not allowed with"),
    (["--workers", "2"], "--workers needs --seeds"),
    (["--seeds", "1", "--resume", "somewhere"], "--resume"),
])
def test_bad_seeds_exit_2_with_one_line(capsys, tmp_path, argv, words):
    assert words in one_line_exit(capsys, [*argv, "--episodes", "10", "--out", str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()


# ---- the default thread rule -----------------------------------------------------------------------
def test_default_threads_split_the_cores_among_runs_and_return_when_they_end(tmp_path):
    # the runs are the processes holding a run directory's lock, counted from the system's lock table
    before = torch.get_num_threads()
    a = rundir.CoreShare(scope=tmp_path, cores=4, recheck_s=3600.0)
    try:
        assert a.threads == 4 and torch.get_num_threads() == 4  # alone: all of torch's default
        with lock_held_elsewhere(tmp_path / "b", real=False):
            assert a.poll() == 4  # a re-counts only every recheck_s ...
            assert a.poll(force=True) == 2  # ... and then takes its half
            c = rundir.CoreShare(threads=3, scope=tmp_path, cores=4)  # an explicit count is kept
            with lock_held_elsewhere(tmp_path / "c", real=False):
                assert c.threads == 3 and a.poll(force=True) == 1 and c.poll(force=True) == 3
            c.close()
        assert a.poll(force=True) == 4
        with rundir.RunLock(tmp_path / "mine"):  # this process's own runs count once: it is one run
            assert a.poll(force=True) == 4
    finally:
        a.close()
    assert torch.get_num_threads() == before


def test_a_run_that_dies_gives_its_cores_back(tmp_path):
    # another run's lock, held by a process that is then killed: the system drops it, the share comes back
    with lock_held_elsewhere(tmp_path / "other", real=False) as child:
        share = rundir.CoreShare(scope=tmp_path, cores=2)
        try:
            assert share.threads == 1
            child.kill()
            child.wait()
            assert share.poll(force=True) == 2
        finally:
            share.close()


def test_the_thread_rule_keeps_no_file_outside_the_run_directory(tmp_path, monkeypatch):
    # no lock directory in the shared temp dir any more: a run's only lock is the one in its own directory
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)
    qtable.main(["--filter", "none", "--episodes", "20", "--num-envs", "8", "--eval-episodes", "10", "--quiet",
                 "--no-figures", "--out", str(tmp_path / "run")])
    assert list((tmp_path / "tmp").iterdir()) == []
    assert not (tmp_path / "run" / rundir.LOCK).exists()  # released and removed at the end


def test_a_training_run_re_counts_the_runs_as_it_goes(tmp_path, monkeypatch):
    real_share, real_update, seen = rundir.CoreShare, qtable.q_update, []
    monkeypatch.setattr(qtable, "CoreShare", lambda threads: real_share(threads, scope=tmp_path, recheck_s=0.0,
                                                                         cores=4))
    with contextlib.ExitStack() as others:  # another run, started while this one trains

        def spy(*args):
            seen.append(torch.get_num_threads())
            if len(seen) == 3:
                others.enter_context(lock_held_elsewhere(tmp_path / "other", real=False))
            return real_update(*args)

        monkeypatch.setattr(qtable, "q_update", spy)
        before = torch.get_num_threads()
        qtable.main(["--filter", "none", "--episodes", "20", "--num-envs", "8", "--eval-episodes", "10", "--quiet",
                     "--no-figures", "--out", str(tmp_path / "run")])
    assert seen[:3] == [4, 4, 4] and seen[-1] == 2 and torch.get_num_threads() == before

"""trainers.dqn: a short run writes its files, no particle cloud reaches the replay buffer, the filtered agent
sees the estimate, kill-and-resume equals an uninterrupted run, checkpoints are data, and every bad input
(flag, config file, run directory) fails in one line with exit code 2 and writes nothing: a config's values
stay values, a run directory another process holds is refused, a run too big for the memory is refused
before it starts, and a loadable checkpoint of the wrong structure falls back to the previous one."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import DEVICES
from tensordict import TensorDict
from torch.nn import functional as F
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tests.cli_exit import dead_pid, deny_writes, expect_one_line_exit, lock_held_elsewhere, snapshot
from trainers import cli, dqn, experiments, plots
from trainers.rundir import RunDir, RunError, load_tensors

# tiny but complete runs: few envs, few particles, few gradient steps; checkpoints every 256 frames
TINY = ["--num-envs", "8", "--frames-per-batch", "64", "--init-random-frames", "128", "--batch-size", "32",
        "--updates-per-batch", "2", "--eval-every", "256", "--eval-episodes", "8", "--eval-episodes-during", "4",
        "--checkpoint-every", "256", "--log-every", "2", "--num-particles", "16", "--hidden", "16", "16",
        "--quiet", "--no-figures"]
TIMING = ("fps", "wall", "train_fps", "wall_s")


def _untimed(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished 512-frame PF run (checkpoints at 256 and 512 frames) and its metrics; copy it before changing it."""
    out = tmp_path_factory.mktemp("dqn") / "run"
    return out, dqn.main([*TINY, "--filter", "pf", "--total-frames", "512", "--out", str(out)])


@pytest.fixture
def run_copy(finished, tmp_path):
    return Path(shutil.copytree(finished[0], tmp_path / "run"))


def _fails(argv, capsys, *words):
    """``dqn.main(argv)`` exits with code 2 and one stderr line holding every word; returns the line."""
    with pytest.raises(SystemExit) as info:
        dqn.main(argv)
    err = capsys.readouterr().err.strip()
    assert info.value.code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert all(w in err for w in words), err
    return err


def test_run_writes_its_files_and_the_buffer_holds_no_cloud(finished):
    out, metrics = finished
    for name in ("config.json", "checkpoint.pt", "checkpoint.prev.pt", "history.json", "policy.pt", "metrics.json"):
        assert (out / name).is_file(), name
    rows = json.loads((out / "history.json").read_text())
    assert [r["frames"] for r in rows] == list(range(64, 513, 64))
    assert [r["eval_success"] is not None for r in rows if "eval_success" in r] == [True, True]
    assert metrics == json.loads((out / "metrics.json").read_text())
    assert metrics["episodes"] == 8 and 0 <= metrics["successes"] <= 8 and metrics["frames"] == 512
    assert metrics["filter"] == "pf" and metrics["obs_rmse"] > 0
    config = json.loads((out / "config.json").read_text())
    assert config["env"]["filter"] == "pf" and config["collector"]["total_frames"] == 512
    assert config["env"]["reward_scale"] == 0.001  # the task's value, resolved

    # the checkpoint is data (weights_only) and its replay buffer has the diagnostics but not the cloud
    ckpt = load_tensors(out / "checkpoint.pt")
    assert ckpt["frames"] == 512 and ckpt["iteration"] == 8 and ckpt["config"] == config
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(config["buffer"]["buffer_size"]), batch_size=64)
    buffer.load_state_dict(ckpt["replay"])
    assert len(buffer) == 512
    keys = set(buffer.sample().keys(True, True))
    assert ("pf", "ess") in keys and ("next", "pf", "ess") in keys and "agent_input" in keys
    assert not any(isinstance(k, tuple) and any(p.startswith("_") for p in k) for k in keys), keys

    actor, args = dqn.load_policy(out)
    td = TensorDict({"agent_input": torch.zeros(3, 3)}, [3])
    assert actor(td)["action"].shape == (3, 24) and args.filter == "pf"


def test_figures_are_drawn_from_the_saved_files(run_copy):
    plots.dqn_run_figures(run_copy)
    assert (run_copy / "returns.png").stat().st_size > 0 and (run_copy / "success.png").stat().st_size > 0
    plots.dqn_compare_figure({"pf": [run_copy]}, run_copy / "compare.png")
    assert (run_copy / "compare.png").is_file()
    (run_copy / "history.json").write_text('[{"frames": 64,')
    with pytest.raises(RunError, match="history.json"):
        plots.dqn_run_figures(run_copy)


@pytest.mark.parametrize("filt", ["pf", "kf"])
def test_filtered_agent_sees_the_estimate_not_the_measurement(filt):
    args = dqn.parse([*TINY, "--filter", filt])[0]
    env = dqn.make_env(args, 6, seed=3)
    assert list(dqn.make_actor(args, env).in_keys) == [dqn.AGENT_INPUT]
    with torch.no_grad():
        nxt = env.rollout(5, dqn.make_actor(args, env), break_when_any_done=False)["next"]
    if filt == "pf":
        w = torch.softmax(nxt["pf", "_log_weights"], -1)
        estimate = (w.unsqueeze(-1) * nxt["pf", "_particles"]).sum(-2)
    else:
        estimate = nxt["kf", "_mean"]
    torch.testing.assert_close(nxt["observation"], estimate, atol=1e-4, rtol=1e-4)
    lo, hi = env.base_env.lo, env.base_env.hi
    scaled = lambda x: (x - (lo + hi) / 2) / ((hi - lo) / 2)  # noqa: E731
    torch.testing.assert_close(nxt["agent_input"][..., :2], scaled(nxt["observation"]))
    assert not torch.allclose(nxt["agent_input"][..., :2], scaled(nxt["measurement"]))
    torch.testing.assert_close(nxt["agent_input"][..., 2], nxt["target_index"].float() / env.base_env.num_nodes)
    raw_args = dqn.parse([*TINY, "--filter", "none"])[0]
    raw_env = dqn.make_env(raw_args, 6, seed=3)
    with torch.no_grad():
        raw = raw_env.rollout(3, dqn.make_actor(raw_args, raw_env), break_when_any_done=False)["next"]
    assert "measurement" not in raw.keys()
    torch.testing.assert_close(raw["agent_input"][..., :2], scaled(raw["observation"]))


def test_killed_run_resumes_from_its_checkpoint_and_ends_as_the_uninterrupted_one(tmp_path, monkeypatch):
    argv = [*TINY, "--filter", "pf", "--total-frames", "512"]
    whole = dqn.main([*argv, "--out", str(tmp_path / "whole")])

    saves = []
    save = RunDir.save_checkpoint

    def killed_after_the_first(self, state):
        save(self, state)
        saves.append(state["frames"])
        raise KeyboardInterrupt  # as if killed before the next checkpoint

    monkeypatch.setattr(RunDir, "save_checkpoint", killed_after_the_first)
    with pytest.raises(cli.Interrupted) as info:  # a KeyboardInterrupt still, carrying its one line
        dqn.main([*argv, "--out", str(tmp_path / "killed")])
    assert saves == [256] and not (tmp_path / "killed" / "metrics.json").exists()
    message = str(info.value)
    assert str(tmp_path / "killed" / "checkpoint.pt") in message
    assert f"python -m trainers.dqn --resume {tmp_path / 'killed'}" in message
    monkeypatch.setattr(RunDir, "save_checkpoint", save)
    stale = tmp_path / "killed" / f".checkpoint.pt.{dead_pid()}.tmp"  # a write the kill cut short
    stale.write_bytes(b"half a checkpoint")

    collected = []

    class Counting(dqn.Collector):
        def iterator(self):
            for data in super().iterator():
                collected.append(data.numel())
                yield data

    monkeypatch.setattr(dqn, "Collector", Counting)
    resumed = dqn.main(["--resume", str(tmp_path / "killed"), "--quiet"])
    assert not stale.exists()
    assert sum(collected) == 512 - 256  # the frames before the checkpoint are not collected again
    assert _untimed([resumed]) == _untimed([whole])
    a, b = (load_tensors(tmp_path / d / "policy.pt") for d in ("whole", "killed"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    history = [json.loads((tmp_path / d / "history.json").read_text()) for d in ("whole", "killed")]
    assert _untimed(history[0]) == _untimed(history[1])


def test_resume_extends_a_finished_run_and_refuses_other_changes(run_copy, capsys):
    before = load_tensors(run_copy / "policy.pt")
    again = dqn.main(["--resume", str(run_copy), "--quiet"])  # nothing left to collect: the same weights
    assert again["frames"] == 512
    assert all(torch.equal(before[k], v) for k, v in load_tensors(run_copy / "policy.pt").items())
    _fails(["--resume", str(run_copy), "--lr", "0.5"], capsys, "--lr 0.5", "--total-frames")
    longer = dqn.main(["--resume", str(run_copy), "--total-frames", "768", "--quiet"])
    rows = json.loads((run_copy / "history.json").read_text())
    assert longer["frames"] == 768 and [r["iteration"] for r in rows] == list(range(1, 13))
    assert json.loads((run_copy / "config.json").read_text())["collector"]["total_frames"] == 768
    assert any(not torch.equal(before[k], v) for k, v in load_tensors(run_copy / "policy.pt").items())


def test_crafted_pickle_checkpoint_is_refused(run_copy, tmp_path, capsys):
    marker = tmp_path / "pwned"

    class Crafted:
        def __reduce__(self):
            return open, (str(marker), "w")  # unpickling this would create the marker file

    torch.save({"config": json.loads((run_copy / "config.json").read_text()), "x": Crafted()},
               run_copy / "checkpoint.pt")
    (run_copy / "checkpoint.prev.pt").unlink()
    line = _fails(["--resume", str(run_copy)], capsys, "checkpoint.pt", "refused")
    assert not any(w in line for w in ("weights_only", "can still be loaded", "trust"))  # no advice to load it
    assert not marker.exists()


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage"])
def test_broken_checkpoint_names_the_file_or_falls_back_to_the_previous(run_copy, damage, capsys):
    path = run_copy / "checkpoint.pt"
    data = path.read_bytes()
    path.write_bytes({"empty": b"", "truncated": data[: len(data) // 2], "garbage": b"not a checkpoint"}[damage])
    metrics = dqn.main(["--resume", str(run_copy), "--quiet"])  # checkpoint.prev.pt (256 frames) is intact
    err = capsys.readouterr().err
    assert "checkpoint.pt" in err and "previous checkpoint" in err and metrics["frames"] == 512
    assert [r["frames"] for r in json.loads((run_copy / "history.json").read_text())] == list(range(64, 513, 64))
    path.write_bytes(b"")
    (run_copy / "checkpoint.prev.pt").write_bytes(data[:100])
    _fails(["--resume", str(run_copy)], capsys, "checkpoint")


@pytest.mark.parametrize("edit, words", [
    (lambda text: "", ["config.json", "empty"]),
    (lambda text: text[: len(text) // 2], ["config.json", "not valid JSON"]),
    (lambda text: text.replace('"filter": "pf"', '"filter": "none"'), ["config.json", "env.filter"]),
    (lambda text: text.replace('"num_envs": 8', '"num_envs": "eight"'), ["config.json", "num_envs"]),
])
def test_damaged_or_edited_config_json_is_refused(run_copy, edit, words, capsys):
    path = run_copy / "config.json"
    path.write_text(edit(path.read_text()))
    _fails(["--resume", str(run_copy)], capsys, *words)


def test_new_run_into_another_runs_directory_needs_overwrite(run_copy, capsys):
    _fails([*TINY, "--total-frames", "128", "--out", str(run_copy)], capsys, "--overwrite")
    assert load_tensors(run_copy / "checkpoint.pt")["frames"] == 512  # untouched
    assert dqn.main([*TINY, "--total-frames", "128", "--out", str(run_copy), "--overwrite"])["frames"] == 128


def test_a_run_directory_another_process_holds_is_refused_and_nothing_is_written(run_copy, capsys):
    before = snapshot(run_copy)
    with lock_held_elsewhere(run_copy) as holder:  # the run is still going, in another process
        line = _fails(["--resume", str(run_copy), "--total-frames", "768"], capsys, str(run_copy))
        assert f"pid {holder.pid}" in line
        assert f"pid {holder.pid}" in _fails([*TINY, "--total-frames", "128", "--out", str(run_copy), "--overwrite"],
                                             capsys)
        assert snapshot(run_copy) == before


@pytest.mark.parametrize("damage", ["a list", "other keys", "another network", "history out of step"])
def test_a_loadable_checkpoint_of_the_wrong_structure_falls_back_to_the_previous(run_copy, capsys, damage):
    state = load_tensors(run_copy / "checkpoint.pt")
    bad = {"a list": [1, 2], "other keys": {"config": state["config"], "frames": 512},
           "another network": {**state, "actor": {k: torch.zeros(3) for k in state["actor"]}},
           "history out of step": {**state, "iteration": 3}}[damage]
    torch.save(bad, run_copy / "checkpoint.pt")  # a valid torch file, but not a checkpoint of this run
    metrics = dqn.main(["--resume", str(run_copy), "--quiet"])  # checkpoint.prev.pt (256 frames) is intact
    err = capsys.readouterr().err
    assert "checkpoint.pt" in err and "previous checkpoint" in err and metrics["frames"] == 512
    assert [r["frames"] for r in json.loads((run_copy / "history.json").read_text())] == list(range(64, 513, 64))


def _edit(config: dict, key: str, value) -> dict:
    group, _, name = key.rpartition(".")
    part = config[group] if group else config
    if value is None:
        del part[name]
    else:
        part[name] = value
    return config


@pytest.mark.parametrize("key, value, words", [
    ("network.hidden", [16, 16, "--seed=7"], ["'network.hidden[2]'", "--seed=7"]),  # a value, never a flag
    ("env.track", "--seed=7", ["'env.track'", "edited"]),  # a string is a value: here, an edit of the config
    ("collector.total_frames", None, ["'collector.total_frames'", "missing"]),
    ("env.num_envs", "8", ["'env.num_envs'", '"8"']),
    ("threads", 10000, ["'threads'", "10000"]),
    ("device", "cuda:7", ["'device'", "cuda:7"]),
    ("buffer.buffer_size", 10**12, ["buffer_size 1000000000000", "memory"]),
    ("env", None, ["'env'", "missing"]),
])
def test_a_malformed_config_json_is_one_line_and_its_values_are_never_flags(run_copy, capsys, key, value, words):
    config = _edit(json.loads((run_copy / "config.json").read_text()), key, value)
    (run_copy / "config.json").write_text(json.dumps(config))
    before = snapshot(run_copy)
    if key == "env.track":  # the words in a value stay in it: the seed is the config's own
        args = dqn.settings(config)
        assert args.track == "--seed=7" and args.seed == config["seed"] == 0
    assert "config.json" in _fails(["--resume", str(run_copy), "--quiet"], capsys, *words)
    assert snapshot(run_copy) == before


def test_another_trainers_run_directory_is_one_line(run_copy, capsys):
    from trainers import neat as tn
    from trainers import qtable

    before = snapshot(run_copy)
    for trainer, prog in ((qtable, "python -m trainers.qtable"), (tn, "python -m trainers.neat")):
        line = expect_one_line_exit(capsys, trainer.main, prog, ["--resume", str(run_copy)])
        assert f"not a config of {prog}" in line and "config.json" in line
    assert snapshot(run_copy) == before


def test_a_read_only_run_directory_is_refused_before_training(run_copy, capsys, monkeypatch):
    deny_writes(monkeypatch, run_copy)
    before = snapshot(run_copy)
    _fails(["--resume", str(run_copy), "--total-frames", "768"], capsys, str(run_copy), "read-only")
    assert snapshot(run_copy) == before


@pytest.mark.parametrize("argv, words", [
    (["--buffer-size", str(10**12)], ["buffer_size 1000000000000", "memory"]),
    (["--num-envs", "2147483648", "--frames-per-batch", "2147483648"], ["num_envs 2147483648", "memory"]),
    (["--eval-episodes", "2000000000"], ["eval_episodes 2000000000", "memory"]),
    (["--hidden", "1000000", "1000000"], ["hidden [1000000, 1000000]", "memory"]),
    (["--threads", "10000"], ["--threads", "10000"]),
])
def test_a_run_that_cannot_fit_or_oversubscribes_the_machine_is_one_line(argv, words, tmp_path, capsys):
    _fails([*TINY, *argv, "--out", str(tmp_path / "out")], capsys, *words)
    assert not (tmp_path / "out").exists()


def _bad_config(tmp_path, text):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("argv, words", [
    (["--threads", "-1"], ["--threads", "-1"]),
    (["--seed", "-1"], ["--seed", "-1"]),
    (["--seed", str(2**31)], ["--seed", str(2**31)]),
    (["--device", "cuda:7"], ["--device", "cuda:7"]),
    (["--device", "tpu"], ["--device", "tpu"]),
    (["--num-envs", "0"], ["--num-envs", "'0'"]),
    (["--filter", "bogus"], ["--filter", "bogus"]),
    (["--lr", "fast"], ["--lr", "fast"]),
    (["--frames-per-batch", "100"], ["--frames-per-batch 100", "--num-envs"]),
    (["--task", "car", "--filter", "kf"], ["--filter kf"]),
    (["--obs-sigma", "-1"], ["--obs-sigma", "-1"]),
    (["--task", "car", "--track", "/nonexistent/map.png"], ["map.png"]),
    (["--resume", "/nonexistent/run"], ["/nonexistent/run"]),
    (["CONFIG", "collector: {total_frames: [1"], ["bad.yaml", "YAML"]),
    (["CONFIG", "total_frames: 100"], ["total_frames", "collector"]),
    (["CONFIG", "env: {num_envs: 0}"], ["bad.yaml", "'env.num_envs'", "holds 0"]),
    (["CONFIG", "buffer: 5"], ["bad.yaml", "buffer"]),
])
def test_bad_values_fail_in_one_line_and_write_nothing(argv, words, tmp_path, capsys):
    if argv[0] == "CONFIG":
        argv = ["--config", _bad_config(tmp_path, argv[1])]
    _fails([*argv, "--out", str(tmp_path / "out")], capsys, *words)
    assert not (tmp_path / "out").exists()


def test_out_that_is_a_file_or_unwritable_fails_in_one_line(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    _fails([*TINY, "--out", str(tmp_path / "file")], capsys, "--out", "file")
    if os.geteuid() != 0:  # root writes anywhere
        (tmp_path / "locked").mkdir(mode=0o500)
        _fails([*TINY, "--out", str(tmp_path / "locked" / "run")], capsys, "--out", "locked")


def test_command_line_exit_code_is_2_without_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "trainers.dqn", "--threads", "-1", "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "--threads" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "out").exists()


def test_every_config_key_is_a_flag_with_its_default_shown(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        dqn.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert info.value.code == 0
    for key, value in dqn.DEFAULTS_FLAT.items():
        assert f"--{key.replace('_', '-')}" in text, key
        shown = value if not isinstance(value, bool) else value
        assert f"(default: {shown})" in text or isinstance(value, list), key
    assert set(dqn.DEFAULTS) == {*dqn.GROUPS, *dqn.SECTIONS, "seed", "device", "threads"}
    # a grouped config file overrides the same keys
    config = _bad_config(tmp_path, "collector: {total_frames: 128}\nnetwork: {hidden: [8]}\n")
    args, saved, _ = dqn.parse(["--config", config, "--lr", "0.01"])
    assert args.total_frames == 128 and args.hidden == [8] and args.lr == 0.01
    assert saved["collector"]["total_frames"] == 128 and saved["optim"]["lr"] == 0.01


def test_compare_runs_every_filter_and_writes_its_table(tmp_path):
    summary = experiments.dqn_compare(tmp_path / "cmp", seeds=[0], filters=["none", "kf"],
                                      flags=[*TINY, "--total-frames", "128"], progress=False)
    assert [row["filter"] for row in summary["table"]] == ["none", "kf"]
    assert all(row["runs"] == 1 and row["episodes"] == 8 for row in summary["table"])
    assert (tmp_path / "cmp" / "compare.png").is_file() and (tmp_path / "cmp" / "compare.json").is_file()
    assert (tmp_path / "cmp" / "kf-s0" / "metrics.json").is_file()


@pytest.mark.parametrize("filt, extra", [("none", ["--track", "oval"]), ("pf", ["--car-filter", "pose"])])
def test_car_runs(tmp_path, filt, extra):
    metrics = dqn.main([*TINY, "--task", "car", "--filter", filt, *extra, "--total-frames", "128",
                        "--num-particles", "8", "--out", str(tmp_path / "car")])
    assert metrics["frames"] == 128 and metrics["task"] == "car" and metrics["obs_rmse"] > 0
    config = json.loads((tmp_path / "car" / "config.json").read_text())
    assert config["env"]["track"] == extra[1] if extra[0] == "--track" else config["env"]["car_filter"] == "pose"


@pytest.mark.parametrize("device", DEVICES)
def test_run_resumes_on_the_device_it_names(tmp_path, device):
    out = tmp_path / device
    dqn.main([*TINY, "--filter", "pf", "--total-frames", "128", "--checkpoint-every", "128", "--device", device,
              "--out", str(out)])
    metrics = dqn.main(["--resume", str(out), "--total-frames", "256", "--quiet"])
    assert metrics["frames"] == 256 and load_tensors(out / "checkpoint.pt")["config"]["device"] == device
    assert all(t.device.type == device for t in load_tensors(out / "policy.pt").values())


def test_discount_and_learning_rate_reach_the_update(tmp_path, monkeypatch):
    """--gamma and --lr (not the config's 0.99 and 0.001) are what the loss and the optimiser use: the first
    gradient step against the double-DQN target and Adam's first step, computed by hand."""
    gamma, lr = 0.5, 0.05
    seen = {}

    def q_values(x):
        with torch.no_grad():
            return seen["mlp"](x)

    class SpyLoss(dqn.DQNLoss):
        def forward(self, tensordict):
            if "by_hand" not in seen:  # before the first step the target network equals the online one
                nxt = tensordict["next"]
                q_taken = (q_values(tensordict["agent_input"]) * tensordict["action"]).sum(-1)
                best_next = q_values(nxt["agent_input"]).amax(-1)
                live = (~nxt["terminated"]).squeeze(-1).float()
                seen["by_hand"] = {g: F.smooth_l1_loss(q_taken, nxt["reward"].squeeze(-1) + g * live * best_next)
                                   for g in (gamma, 0.99)}
            out = super().forward(tensordict)
            seen.setdefault("loss", out["loss"].detach())
            return out

    class SpyAdam(torch.optim.Adam):
        def step(self, closure=None):
            params = [p for group in self.param_groups for p in group["params"] if p.grad is not None]
            before = [(p.detach().clone(), p.grad.detach().clone()) for p in params]
            out = super().step(closure)
            seen.setdefault("adam", [(p0, g, p.detach().clone()) for (p0, g), p in zip(before, params)])
            return out

    real_make_actor = dqn.make_actor

    def make_actor(args, env):
        actor = real_make_actor(args, env)
        seen.setdefault("mlp", next(m for m in actor.modules() if isinstance(m, dqn.MLP)))
        return actor

    monkeypatch.setattr(dqn, "DQNLoss", SpyLoss)
    monkeypatch.setattr(dqn, "make_actor", make_actor)
    monkeypatch.setattr(torch.optim, "Adam", SpyAdam)
    dqn.main([*TINY, "--filter", "none", "--total-frames", "128", "--gamma", str(gamma), "--lr", str(lr),
              "--out", str(tmp_path / "run")])
    torch.testing.assert_close(seen["loss"], seen["by_hand"][gamma], rtol=1e-5, atol=1e-7)
    assert abs(float(seen["by_hand"][0.99] - seen["by_hand"][gamma])) > 0.1 * float(seen["loss"])  # gamma mattered
    # Adam's first step, bias-corrected m / (sqrt(v) + eps), is lr g / (|g| + eps): each weight moves by ~lr
    for p0, g, p1 in seen["adam"]:
        torch.testing.assert_close(p1, p0 - lr * g / (g.abs() + 1e-8), rtol=1e-5, atol=1e-6)
    assert sum(int(((p1 - p0).abs() > 0.5 * lr).sum()) for p0, _, p1 in seen["adam"]) > 0

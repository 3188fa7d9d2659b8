"""trainers.dqn: a short run writes its outputs, no particle cloud reaches the replay buffer, the
filtered agent sees the estimate, resume continues, bad flags fail in one line, CUDA and car paths."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from trainers import dqn

# tiny but complete runs: few envs, few particles, few gradient steps
TINY = ["--num-envs", "8", "--frames-per-batch", "64", "--init-random-frames", "128", "--batch-size", "32",
        "--updates-per-batch", "2", "--eval-every", "256", "--eval-episodes", "8", "--eval-episodes-during", "4",
        "--checkpoint-every", "256", "--log-every", "2", "--num-particles", "16", "--hidden", "16", "16"]


def _run(tmp_path, name, *extra):
    out = tmp_path / name
    result = dqn.main([*TINY, "--out", str(out), *extra])
    return out, result


def _cfg(**overrides):
    return dqn.resolve({**dqn.load_config(), "resume": False, "num_particles": 16, **overrides})


def test_short_pf_run_writes_outputs_and_buffer_holds_no_cloud(tmp_path):
    out, result = _run(tmp_path, "pf", "--filter", "pf", "--total-frames", "512")
    for name in ("config.json", "metrics.json", "metrics.csv", "policy.pt", "checkpoint.pt", "eval.json",
                 "returns.png", "success.png"):
        assert (out / name).is_file(), name
    rows = json.loads((out / "metrics.json").read_text())
    assert [r["frames"] for r in rows] == list(range(64, 513, 64))
    assert any(r.get("eval_success") is not None for r in rows)
    assert result["episodes"] == 8 and 0.0 <= result["success_rate"] <= 1.0 and result["frames"] == 512
    assert json.loads((out / "config.json").read_text())["filter"] == "pf"

    # the replay buffer's contents, as checkpointed: the diagnostics are there, the cloud is not
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(ckpt["config"]["buffer_size"]), batch_size=64)
    buffer.load_state_dict(ckpt["replay"])
    assert len(buffer) == 512
    sample = buffer.sample()
    keys = set(sample.keys(True, True))
    assert ("pf", "ess") in keys and ("next", "pf", "ess") in keys and "agent_input" in keys
    assert not any(isinstance(k, tuple) and any(str(p).startswith("_") for p in k) for k in keys), keys
    for key in (("pf", "_particles"), ("pf", "_log_weights"), ("next", "pf", "_particles")):
        assert key not in keys

    # the saved weights rebuild the greedy actor
    actor, cfg = dqn.load_policy(out)
    td = TensorDict({"agent_input": torch.zeros(3, 3)}, [3])
    assert actor(td)["action"].shape == (3, 24) and cfg["filter"] == "pf"


@pytest.mark.parametrize("filt", ["pf", "kf"])
def test_filtered_agent_sees_the_estimate_not_the_measurement(filt):
    cfg = _cfg(filter=filt)
    env = dqn.make_env(cfg, 6, seed=3)
    actor = dqn.make_actor(cfg, env)
    assert list(actor.in_keys) == [dqn.AGENT_INPUT]
    with torch.no_grad():
        td = env.rollout(5, actor, break_when_any_done=False)
    nxt = td["next"]
    if filt == "pf":
        w = torch.softmax(nxt["pf", "_log_weights"], -1)
        estimate = (w.unsqueeze(-1) * nxt["pf", "_particles"]).sum(-2)
    else:
        estimate = nxt["kf", "_mean"]
    torch.testing.assert_close(nxt["observation"], estimate, atol=1e-4, rtol=1e-4)
    lo, hi = env.base_env.config["domain"]
    scaled = lambda x: (x - (lo + hi) / 2) / ((hi - lo) / 2)  # noqa: E731
    torch.testing.assert_close(nxt["agent_input"][..., :2], scaled(nxt["observation"]))
    assert not torch.allclose(nxt["agent_input"][..., :2], scaled(nxt["measurement"]))
    torch.testing.assert_close(nxt["agent_input"][..., 2], nxt["target_index"].float() / env.base_env.num_nodes)
    # the unfiltered agent sees the raw measurement
    raw_cfg = _cfg(filter="none")
    raw_env = dqn.make_env(raw_cfg, 6, seed=3)
    with torch.no_grad():
        raw = raw_env.rollout(3, dqn.make_actor(raw_cfg, raw_env), break_when_any_done=False)
    assert "measurement" not in raw["next"].keys()
    torch.testing.assert_close(raw["next", "agent_input"][..., :2], scaled(raw["next", "observation"]))


def test_resume_continues_frames_and_loads_weights(tmp_path):
    out, _ = _run(tmp_path, "run", "--filter", "none", "--total-frames", "256")
    policy = torch.load(out / "policy.pt", weights_only=True)
    # a resume with nothing left to collect keeps the weights as they were
    dqn.main(["--resume", str(out), "--total-frames", "256"])
    again = torch.load(out / "policy.pt", weights_only=True)
    assert all(torch.equal(policy[k], again[k]) for k in policy)
    # a resume with more frames continues the count from the checkpoint
    result = dqn.main(["--resume", str(out), "--total-frames", "512"])
    rows = json.loads((out / "metrics.json").read_text())
    assert [r["frames"] for r in rows] == list(range(64, 513, 64))
    assert [r["iteration"] for r in rows] == list(range(1, 9))
    assert result["frames"] == 512
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ckpt["frames"] == 512 and ckpt["config"]["total_frames"] == 512
    moved = torch.load(out / "policy.pt", weights_only=True)
    assert any(not torch.equal(policy[k], moved[k]) for k in policy)  # it trained on


@pytest.mark.parametrize("argv, words", [
    (["--num-envs", "0"], "num_envs"),
    (["--filter", "bogus"], "bogus"),
    (["--env", "car", "--filter", "kf"], "kf"),
    (["--frames-per-batch", "100", "--num-envs", "32"], "multiple"),
    (["--lr", "fast"], "--lr"),
    (["--obs-sigma", "-1"], "obs_sigma"),
    (["--device", "tpu"], "device"),
    (["--resume", "/nonexistent/run"], "config.json"),
])
def test_bad_values_fail_in_one_line(argv, words, capsys):
    with pytest.raises(SystemExit) as info:
        dqn.main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err and words in err, err


def test_every_config_key_is_a_flag(capsys):
    cfg = dqn.load_config()
    assert set(cfg) - {"tasks"} == set(dqn.FLAGS)
    with pytest.raises(SystemExit) as info:
        dqn.main(["--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    assert all(f"--{k.replace('_', '-')}" in text for k in dqn.FLAGS) and "compare" in text


def test_compare_writes_table_and_figure(tmp_path):
    out = tmp_path / "cmp"
    results = dqn.main(["compare", *TINY, "--filter", "none", "kf", "--seeds", "1", "--total-frames", "128",
                        "--out", str(out)])
    assert [r["filter"] for r in results] == ["none", "kf"]
    table = (out / "compare.md").read_text()
    assert "| none | 1 |" in table and "| kf | 1 |" in table
    assert (out / "compare.png").is_file() and (out / "kf-seed0" / "eval.json").is_file()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_run(tmp_path):
    out, result = _run(tmp_path, "cuda", "--filter", "pf", "--total-frames", "256", "--device", "cuda")
    assert result["frames"] == 256
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False, map_location="cpu")
    assert ckpt["config"]["device"] == "cuda"


def _car_importable() -> bool:
    try:
        import envs.car  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.skipif(not _car_importable(), reason="envs/car.py (CarEnv) does not import yet")
@pytest.mark.parametrize("filt", ["none", "pf"])
def test_car_env_runs(tmp_path, filt):
    out, result = _run(tmp_path, f"car-{filt}", "--env", "car", "--filter", filt, "--total-frames", "128",
                       "--num-particles", "8")
    assert result["frames"] == 128 and result["task"] == "car"
    assert (out / "policy.pt").is_file()

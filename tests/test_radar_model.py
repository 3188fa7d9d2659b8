"""The learned per-radar prediction (envs.car_models.LearnedWallDynamics) and its trainer (trainers.radar_model):
shapes, the untrained model equal to the hand-written one, gradients through the filter's evidence, a tiny
training run, the data-only loader and the command line."""

import pickle

import pytest
import torch
from cli_exit import expect_one_line_exit
from tensordict import TensorDict

from envs.car import CarEnv, centering_policy
from envs.car_models import (
    LearnedRadarFilterModel,
    LearnedWallDynamics,
    RadarFilterModel,
    load_learned_dynamics,
)
from torchpf.filter import ParticleFilter
from torchpf.kalman import KalmanFilter
from trainers import radar_model
from trainers.filter_study import SOURCES, filter_drive, record_drive

PROG = radar_model.PROG
TURN, STRAIGHT = (0.17453292, 22.0), (0.0, 20.0)


def _env(cars=3):
    return CarEnv(batch_size=[cars], angle_noise=10.0, distance_noise=25.0, seed=0)


def _controls(cars):
    """One turning car, the others straight: ``[cars, 5, 2]``."""
    u = torch.tensor([TURN] + [STRAIGHT] * (cars - 1))
    return u.unsqueeze(-2).expand(cars, 5, 2)


def _randomise_output(dyn: LearnedWallDynamics, seed=0):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        dyn.output.weight.copy_(torch.randn(dyn.output.weight.shape, generator=gen))
        dyn.output.bias.fill_(0.1)


def test_shapes_and_the_untrained_model_is_the_hand_written_one():
    env = _env()
    hand, learned = RadarFilterModel(env).dynamics, LearnedRadarFilterModel(env).dynamics
    gen = torch.Generator().manual_seed(1)
    particles = 300.0 * torch.rand(3, 5, 30, 1, generator=gen)
    means = 300.0 * torch.rand(3, 5, 1, generator=gen)
    u = _controls(3)
    for states in (particles, means):
        out = learned.mean(states, u)
        assert out.shape == states.shape
        assert torch.equal(out, hand.mean(states, u))  # a zero residual: exactly the hand-written prediction
    assert learned.covariance(u).shape == (3, 5, 1, 1)
    torch.testing.assert_close(learned.covariance(u), hand.covariance(u))
    assert torch.equal(learned.jacobian(means, u), hand.jacobian(means, u))
    assert learned.sample(particles, u, torch.Generator().manual_seed(0)).shape == particles.shape
    assert learned.state_dim == 1

    # with a nonzero residual the Jacobian is the wall's slope plus the residual's derivative in the own reading
    # (the local map held fixed), as a central difference gives it
    learned = learned.double()
    _randomise_output(learned)
    m, ud, eps = means.double().clamp(20.0, 280.0), u.double(), 1e-5
    step = (learned.residual(m + eps, m[..., 0], ud) - learned.residual(m - eps, m[..., 0], ud)) / (2 * eps)
    jac = learned.jacobian(m, ud)
    assert jac.shape == (3, 5, 1, 1)
    inside = (learned.mean(m, ud) > 0) & (learned.mean(m, ud) < learned.max_length)
    expected = torch.where(inside, hand.double().jacobian(m, ud)[..., 0] + step, torch.zeros_like(step))
    torch.testing.assert_close(jac[..., 0], expected, atol=1e-6, rtol=1e-6)

    # the per-radar Kalman filter runs the learned prediction
    model = LearnedRadarFilterModel(env)
    kf = KalmanFilter(model)
    z = 300.0 * torch.rand(3, 5, 1, generator=gen)
    state = kf.step(kf.init((3, 5), observation=z), z, u)
    assert state.mean.shape == (3, 5, 1) and torch.isfinite(state.log_evidence).all()


def test_gradients_reach_the_net_and_the_sigmas_through_the_filters_evidence():
    env = _env(4)
    drive = record_drive(env, centering_policy, 8)
    model = LearnedRadarFilterModel(env)
    _randomise_output(model.dynamics)
    pf = ParticleFilter(model, num_particles=30, gradient="stop_gradient", ess_threshold=1.0)  # resample every step
    gen = torch.Generator().manual_seed(0)
    raw = drive["raw"].unsqueeze(-1)
    state = pf.init((4, 5), observation=raw[0], generator=gen)
    for t in range(drive["action"].shape[0]):
        u = model.control(TensorDict(action=drive["action"][t], speed=drive["speed"][t].unsqueeze(-1), batch_size=[4]))
        state = pf.step(state, raw[t + 1], u, generator=gen)
    state.log_evidence.mean().backward()
    for name, p in model.dynamics.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_offline_filtering_is_the_filter_studys(tmp_path):
    cfg = radar_model.defaults() | {"drives": 3, "steps": 12}
    drive = radar_model.record(cfg, 3, 5)
    env = radar_model.make_env(cfg, 1, 5)
    ours = radar_model.filter_offline(RadarFilterModel(env), drive, seed=9)[0]
    assert torch.equal(ours, filter_drive(SOURCES["radar"], env, drive, seed=9))


def test_a_tiny_training_run_lowers_the_loss_and_writes_its_files(tmp_path, capsys):
    out = tmp_path / "run"
    # at this size (the default 8-step burn-in) the probe loss fell in each of seeds 0-7, by 0.010-0.040 nats a reading
    metrics = radar_model.main(["--out", str(out), "--drives", "8", "--heldout-drives", "2", "--steps", "60",
                                "--window", "10", "--batch-windows", "32", "--epochs", "3"])
    for name in ("model.pt", "config.json", "metrics.json", "rmse_by_phase.png"):
        assert (out / name).is_file(), name
    train = metrics["train"]
    assert train["probe_loss_after"] < train["probe_loss_before"]
    printed = capsys.readouterr().out
    assert "epoch 1/3: loss" in printed and "epoch 3/3: loss" in printed
    rmse = metrics["heldout"]["rmse"]
    assert set(rmse) == {"raw", "hand-written", "learned"}
    assert all(len(rmse[n]["all"]["rmse"]) == 5 for n in rmse)
    # the saved state dict reads back (data only) into the same prediction
    state = load_learned_dynamics(out / "model.pt")
    env = _env()
    reloaded = LearnedRadarFilterModel(env, state).dynamics
    assert all(torch.equal(state[k], v) for k, v in reloaded.state_dict().items())
    assert float(reloaded.output.weight.detach().abs().sum()) > 0  # trained: no longer the zero residual
    # a second run into the same directory is refused with one line
    line = expect_one_line_exit(capsys, radar_model.main, PROG, ["--out", str(out)])
    assert "already holds a run; pass --overwrite" in line


class _NotData:
    """Any object that only a full unpickler could rebuild."""


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_the_loader_refuses_wrong_keys_shapes_and_pickled_objects(tmp_path):
    good = LearnedWallDynamics(torch.zeros(5), 300.0, 4.0, 4.0, 0.17, 40.0).state_dict()

    def refused(obj, name, match):
        path = tmp_path / name
        if isinstance(obj, bytes):
            path.write_bytes(obj)
        else:
            torch.save(obj, path)
        with pytest.raises(ValueError, match=match) as info:
            load_learned_dynamics(path)
        message = str(info.value)
        assert "\n" not in message and message.startswith(str(path)), message

    renamed = {("net.weight" if k == "inputs.weight" else k): v for k, v in good.items()}
    refused(renamed, "renamed.pt", "missing key 'inputs.weight'.*unexpected key 'net.weight'")
    refused(good | {"extra": torch.zeros(1)}, "extra.pt", "unexpected key 'extra'")
    refused(good | {"log_sigma": torch.zeros(3, 5)}, "shape.pt", r"'log_sigma' has shape \(3, 5\), expected \(2, 5\)")
    refused(good | {"hidden.weight": torch.zeros(16, 32)}, "hidden.pt", "'hidden.weight' has shape")
    refused(good | {"log_sigma": torch.full((2, 5), float("nan"))}, "nan.pt", "NaN")
    refused(_NotData(), "object.pt", "refused, it holds more than tensors")
    refused(pickle.dumps({"inputs.weight": _NotData()}), "plain.pickle", "not a readable torch file|refused")
    refused(b"not a torch file", "garbage.pt", "not a readable torch file|refused")
    refused([1, 2], "list.pt", "expected a state dict")
    with pytest.raises(ValueError, match="no such file"):
        load_learned_dynamics(tmp_path / "missing.pt")
    torch.save(good, tmp_path / "good.pt")
    assert set(load_learned_dynamics(tmp_path / "good.pt")) == set(good)
    with pytest.raises(ValueError, match="trained for radar angles"):
        LearnedRadarFilterModel(_env(), good)  # every angle 0: not this env's radars


def test_the_command_line(capsys, tmp_path):
    with pytest.raises(SystemExit) as info:
        radar_model.main(["--help"])
    assert info.value.code == 0
    helped = capsys.readouterr().out
    assert "--objective" in helped and "--gradient" in helped and "(default: evidence)" in helped
    for argv in (["--out", str(tmp_path / "a"), "--objective", "likelihood"],
                 ["--out", str(tmp_path / "b"), "--epochs", "0"],
                 ["--out", str(tmp_path / "c"), "--no-such-flag"],
                 ["--out", str(tmp_path / "d"), "--weave-min-speed", "50"],
                 ["--out", str(tmp_path / "e"), "--steps", "10", "--window", "24"]):
        expect_one_line_exit(capsys, radar_model.main, PROG, argv)
        assert not any(tmp_path.iterdir()), argv  # nothing written
    bad = tmp_path.parent / f"{tmp_path.name}-bad.yaml"
    bad.write_text("epochz: 3\n")
    line = expect_one_line_exit(capsys, radar_model.main, PROG, ["--out", str(tmp_path / "f"), "--config", str(bad)])
    assert "unknown key 'epochz'" in line

"""The car task's arms (envs.car_arms): the controls that tell filtering apart from dead reckoning.

Drives are the scripted centering driver's (it reads the true radar, so every arm sees one trajectory); an
arm's input error is its ``observation`` against ``true_radar`` over the cars still driving.
"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import check_env_specs
from torchrl.envs.utils import step_mdp

from envs.car import CarEnv, CenteringPolicy
from envs.car_arms import ARMS, car_env
from envs.car_models import LearnedRadarFilterModel


@torch.no_grad()
def input_error(env, steps: int) -> torch.Tensor:
    """``|observation - true_radar|`` ``[T, B, 5]`` of a drive of ``steps`` steps, NaN once a car is done."""
    policy, td = CenteringPolicy(), env.reset()
    alive = torch.ones(env.batch_size, dtype=torch.bool)
    errors = []
    for _ in range(steps):
        td = env.step(policy(td))
        err = (td["next", "observation"] - td["next", "true_radar"]).abs()
        errors.append(torch.where(alive.unsqueeze(-1), err, torch.nan))
        alive &= ~td["next", "done"][..., 0]
        td = step_mdp(td)
    return torch.stack(errors)


def rms(errors: torch.Tensor) -> float:
    return float(errors[~errors.isnan()].square().mean().sqrt())


@pytest.fixture(scope="module")
def untrained_radar_model(tmp_path_factory):
    """The ``model.pt`` of a learned prediction that has learned nothing: zero correction, the hand-written noise."""
    path = tmp_path_factory.mktemp("radar-model") / "model.pt"
    torch.save(LearnedRadarFilterModel(CarEnv()).dynamics.state_dict(), path)
    return path


@pytest.mark.parametrize("arm", ARMS)
def test_every_arm_passes_torchrl_spec_checks_and_keeps_the_raw_reading(arm, untrained_radar_model):
    model = {"radar_model": untrained_radar_model} if arm == "learned" else {}
    env = car_env(arm, 3, distance_noise=25.0, seed=0, **model)
    check_env_specs(env)
    td = env.rollout(4, break_when_any_done=False)
    raw = td["next", "measurement"] if arm != "none" else td["next", "observation"]
    assert raw.shape == (3, 4, 5) and torch.isfinite(td["next", "observation"]).all()


def test_the_oracle_reads_the_true_radar():
    td = car_env("oracle", 4, angle_noise=20.0, distance_noise=50.0, seed=0).rollout(10, break_when_any_done=False)
    assert torch.equal(td["next", "observation"], td["next", "true_radar"])
    assert not torch.equal(td["next", "measurement"], td["next", "true_radar"])


def test_dead_reckoning_on_a_deterministic_car_returns_the_true_rays_whatever_the_noise():
    errors = input_error(car_env("dead-reckoning", 8, angle_noise=20.0, distance_noise=50.0, seed=0), 150)
    assert rms(errors) < 0.5


def test_dead_reckoning_drifts_under_actuation_noise_while_the_pose_filter_holds():
    car = dict(angle_noise=10.0, distance_noise=25.0, heading_noise=1.0, speed_noise=1.0, seed=0)
    reckoned = input_error(car_env("dead-reckoning", 16, **car), 150)
    filtered = input_error(car_env("pose", 16, **car), 150)
    raw = input_error(car_env("none", 16, **car), 150)
    assert rms(reckoned[100:]) > 40.0           # the unseen actuation noise accumulates in the pose
    assert rms(filtered[100:]) < 0.5 * rms(reckoned[100:])
    assert rms(filtered) < rms(raw)             # and the readings' own noise is filtered out


def test_dead_reckoning_starts_from_the_nominal_start_and_misses_a_random_one():
    exact = input_error(car_env("dead-reckoning", 8, seed=0), 5)
    spread = input_error(car_env("dead-reckoning", 8, start_spread=15.0, start_heading_spread=3.0, seed=0), 5)
    assert rms(exact) < 0.5 < rms(spread)


def test_unknown_arm_is_refused_by_name():
    with pytest.raises(ValueError, match="'ukf'"):
        car_env("ukf", 2)


def test_the_learned_arm_with_an_untrained_model_is_the_per_radar_filter(untrained_radar_model):
    car = dict(angle_noise=10.0, distance_noise=25.0, seed=0)
    learned = car_env("learned", 4, radar_model=untrained_radar_model, **car)
    hand = car_env("pf", 4, **car)
    torch.manual_seed(0)
    a = learned.rollout(20, break_when_any_done=False)
    torch.manual_seed(0)
    b = hand.rollout(20, break_when_any_done=False)
    assert torch.allclose(a["next", "observation"], b["next", "observation"], atol=1e-3)


def test_the_learned_arm_needs_its_model_file_and_no_other_arm_takes_one(tmp_path, untrained_radar_model):
    with pytest.raises(ValueError, match="radar_model"):
        car_env("learned", 2)
    with pytest.raises(ValueError, match="radar_model"):
        car_env("pf", 2, radar_model=untrained_radar_model)
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="bad.pt"):
        car_env("learned", 2, radar_model=tmp_path / "bad.pt")


def test_the_module_example_runs():
    import doctest

    import envs.car_arms

    assert doctest.testmod(envs.car_arms, raise_on_error=False).failed == 0

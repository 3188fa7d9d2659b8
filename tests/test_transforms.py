"""ParticleFilterTransform / KalmanFilterTransform on the grid env: specs, partial resets, collectors,
replay buffers, batched envs, and that filtering really lowers the estimation error."""

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import (
    Compose,
    InitTracker,
    ParallelEnv,
    PendulumEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs

from envs.grid import GridNavEnv
from torchpf import KalmanFilterTransform, ParticleFilterTransform
from torchpf.models import GaussianPrior, LinearGaussianDynamics, LinearGaussianObservation, StateSpaceModel


def make(kind, batch=4, obs_model="radar", num_particles=64, seed=0, **env_kw):
    env = GridNavEnv(batch_size=[batch], obs_model=obs_model, seed=seed, **env_kw)
    t = (ParticleFilterTransform(num_particles=num_particles, seed=seed) if kind == "pf"
         else KalmanFilterTransform())
    return TransformedEnv(env, t)


def random_policy(generator, batch):
    """A uniformly random grid policy drawing from its own generator (reproducible rollouts)."""

    def policy(td):
        return td.set("action", torch.randint(24, (batch,), generator=generator))

    return policy


def rmse(td, key="observation"):
    return ((td["next", key] - td["next", "true_state"]) ** 2).sum(-1).mean().sqrt().item()


@pytest.mark.parametrize("kind", ["pf", "kf"])
@pytest.mark.parametrize("obs_model", ["radar", "cartesian"])
@pytest.mark.parametrize("batch", [1, 7])
def test_check_env_specs(kind, obs_model, batch):
    env = make(kind, batch=batch, obs_model=obs_model)
    check_env_specs(env)
    check_env_specs(env, break_when_any_done="both")


def test_keys_and_measurement_moved():
    env = make("pf", obs_model="cartesian")
    td = env.reset()
    assert td["pf", "_particles"].shape == (4, 64, 2) and td["pf", "_log_weights"].shape == (4, 64)
    assert td["pf", "ess"].shape == (4,) and td["pf", "collapses"].dtype == torch.int64
    # cartesian: the raw z moved to "measurement"; "observation" is now the weighted mean
    w = td["pf", "_log_weights"].exp()
    est = (w.unsqueeze(-1) * td["pf", "_particles"]).sum(-2) / w.sum(-1, keepdim=True)
    torch.testing.assert_close(td["observation"], est)
    assert not torch.equal(td["observation"], td["measurement"])


def test_partial_resets_fresh_cloud_others_carry_over():
    env = make("pf", batch=6, num_particles=32)
    td = env.rollout(200, break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)  # [B, T]
    assert done[:, :-1].sum() > 10, "the random policy should end many episodes"
    root_p, next_p = td["pf", "_particles"][:, 1:], td["next", "pf", "_particles"][:, :-1]
    root_ev, next_ev = td["pf", "log_evidence"][:, 1:], td["next", "pf", "log_evidence"][:, :-1]
    carried, fresh = ~done[:, :-1], done[:, :-1]
    # rows that did not reset: the cloud at t+1 is exactly the cloud the step at t returned
    assert torch.equal(root_p[carried], next_p[carried])
    assert torch.equal(root_ev[carried], next_ev[carried])
    # rows that reset: a new cloud around the start, a fresh evidence (one update only)
    assert not torch.equal(root_p[fresh], next_p[fresh])
    start = torch.tensor([2.8, 2.8])
    assert (root_p[fresh].mean(-2) - start).norm(dim=-1).max() < 0.3
    assert torch.all(td["pf", "collapses"][:, 1:][fresh] == 0)


def test_reset_leaves_other_rows_bit_identical():
    env = make("pf", batch=5)
    td = env.reset()
    td = env.step(td.set("action", torch.arange(5)))
    td = td["next"].clone()
    before = td["pf", "_particles"].clone()
    mask = torch.tensor([[False], [True], [False], [False], [True]])
    out = env.reset(td.set("_reset", mask))
    keep = ~mask.squeeze(-1)
    assert torch.equal(out["pf", "_particles"][keep], before[keep])
    assert not torch.equal(out["pf", "_particles"][~keep], before[~keep])


def test_collector_partial_resets_and_replay_buffer_has_no_cloud():
    env = TransformedEnv(GridNavEnv(batch_size=[8], seed=0), ParticleFilterTransform(num_particles=32, seed=0))
    rb = ReplayBuffer(storage=LazyTensorStorage(4000))
    collector = Collector(env, None, frames_per_batch=8 * 50, total_frames=8 * 150,
                          auto_register_policy_transforms=False)
    resets = 0
    for data in collector:
        assert ("pf", "_particles") not in data.keys(True) and ("next", "pf", "_particles") not in data.keys(True)
        done = data["next", "done"].squeeze(-1)[:, :-1]
        root_ev, next_ev = data["pf", "log_evidence"][:, 1:], data["next", "pf", "log_evidence"][:, :-1]
        assert torch.equal(root_ev[~done], next_ev[~done])  # carried over exactly
        if done.any():
            assert not torch.equal(root_ev[done], next_ev[done])
        resets += int(done.sum())
        rb.extend(data.reshape(-1))
    collector.shutdown()
    assert resets > 5
    sample = rb.sample(32)
    keys = sample.keys(True, True)
    assert not any("_particles" in k or "_log_weights" in k for k in map(str, keys))
    assert ("pf", "ess") in keys and "measurement" in keys


def test_serial_env_and_compose_with_torchrl_transforms():
    base = SerialEnv(2, functools.partial(GridNavEnv, batch_size=[3]))
    env = TransformedEnv(base, Compose(ParticleFilterTransform(num_particles=16, seed=0), StepCounter(),
                                       RewardSum(), InitTracker()))
    check_env_specs(env)
    td = env.rollout(30, break_when_any_done=False)
    assert td.shape == (2, 3, 30) and td["next", "pf", "_particles"].shape == (2, 3, 30, 16, 2)
    assert torch.isfinite(td["next", "observation"]).all()
    env.close()


def test_parallel_env():
    base = ParallelEnv(2, functools.partial(GridNavEnv, batch_size=[2], obs_model="cartesian"), mp_start_method="fork")
    env = TransformedEnv(base, KalmanFilterTransform())
    try:
        check_env_specs(env)
        assert env.rollout(10, break_when_any_done=False).shape == (2, 2, 10)
    finally:
        env.close()


def test_filtering_lowers_error_cartesian_pf_matches_kalman():
    # measured at sigma 0.5 on the same trajectories: raw 0.709, PF(500) 0.2423, KF 0.2416 (+0.3 %)
    res = {}
    for kind in ("pf", "kf"):
        env = make(kind, batch=64, obs_model="cartesian", num_particles=500, seed=1, obs_sigma=0.5)
        env.set_seed(1)  # same env seed and same policy draws: both filters see the same trajectories
        td = env.rollout(150, random_policy(torch.Generator().manual_seed(1), 64), break_when_any_done=False)
        res[kind], res["raw"] = rmse(td), rmse(td, "measurement")
    assert res["pf"] < 0.5 * res["raw"]
    assert abs(res["pf"] - res["kf"]) / res["kf"] < 0.02


def test_radar_pf_beats_raw_by_half():
    # measured at the paper's radar noise: raw 0.330, PF(500) 0.144 (2.3x lower)
    env = make("pf", batch=64, obs_model="radar", num_particles=500, seed=1)
    env.set_seed(1)
    td = env.rollout(150, random_policy(torch.Generator().manual_seed(1), 64), break_when_any_done=False)
    assert rmse(td) < 0.5 * rmse(td, "measurement")


def test_radar_pf_beats_ekf_when_bearing_noise_is_large():
    # bearing 1.5 rad, range 0.2, process 0.5: the posterior is a bent arc the EKF linearises badly.
    # Measured (N=2000, B=128, 60 steps, seeds 1-3): PF 1.44 against EKF 1.51 mean RMSE (raw ~7.8); the
    # edge is a few percent and varies by seed, so the test averages seeds.
    kw = dict(batch=128, obs_model="radar", process_sigma=0.5, bearing_sigma=1.5, range_sigma=0.2)
    out = {"pf": [], "kf": []}
    for seed in (1, 2, 3):
        for kind in out:
            env = make(kind, num_particles=2000, seed=seed, **kw)
            env.set_seed(seed)
            gen = torch.Generator().manual_seed(seed)
            td = env.rollout(60, random_policy(gen, 128), break_when_any_done=False)
            out[kind].append(rmse(td))
    pf, kf = sum(out["pf"]) / 3, sum(out["kf"]) / 3
    assert pf < 0.98 * kf, out


def test_no_model_found_raises():
    with pytest.raises(ValueError, match="model="):
        TransformedEnv(PendulumEnv(), ParticleFilterTransform()).reset()


def test_explicit_model_and_bad_arguments():
    model = StateSpaceModel(GaussianPrior([2.8, 2.8], 0.07), LinearGaussianDynamics(2, 0.07),
                            LinearGaussianObservation(2, 0.07))
    env = TransformedEnv(GridNavEnv(batch_size=[2], obs_model="cartesian"), ParticleFilterTransform(model, 32))
    td = env.rollout(5)  # no control hook: predicts with the noise only, still runs
    assert torch.isfinite(td["next", "observation"]).all()
    with pytest.raises(ValueError, match="num_particles"):
        ParticleFilterTransform(num_particles=0)
    with pytest.raises(ValueError, match="resampling"):
        ParticleFilterTransform(resampling="bogus")
    with pytest.raises(ValueError, match="differ"):
        ParticleFilterTransform(out_key="x", measurement_key="x")


def test_step_without_state_raises():
    env = make("pf")
    env.reset()
    with pytest.raises(KeyError, match="reset"):
        env.step(TensorDict({"action": torch.zeros(4, dtype=torch.long)}, batch_size=[4]))


def test_seeded_transform_is_reproducible():
    def policy(td):
        return td.set("action", torch.ones(4, dtype=torch.long))

    a = make("pf", seed=5).rollout(20, policy, break_when_any_done=False)
    b = make("pf", seed=5).rollout(20, policy, break_when_any_done=False)
    assert torch.equal(a["next", "observation"], b["next", "observation"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda():
    env = TransformedEnv(GridNavEnv(batch_size=[8], device="cuda"), ParticleFilterTransform(num_particles=128))
    check_env_specs(env)
    td = env.rollout(20, break_when_any_done=False)
    assert td["next", "observation"].device.type == "cuda"


def test_step_and_maybe_reset_draws_only_the_reset_rows():
    # TorchRL's maybe_reset passes the "_reset" mask without the filter state: the transform must
    # still draw prior particles for the reset rows only, and the merge must keep the other rows.
    env = make("pf", batch=6, num_particles=32)
    td = env.reset()
    drawn = []
    model = env.transform.model
    sample_prior = model.sample_prior

    def spy(batch_shape, n, generator=None, observation=None):
        drawn.append(tuple(batch_shape))
        return sample_prior(batch_shape, n, generator=generator, observation=observation)

    model.sample_prior = spy
    resets = 0
    for _ in range(60):
        td.set("action", torch.randint(24, (6,)))
        out, nxt = env.step_and_maybe_reset(td)
        done = out["next", "done"].squeeze(-1)
        carried = ~done
        assert torch.equal(nxt["pf", "_particles"][carried], out["next", "pf", "_particles"][carried])
        if done.any():
            resets += 1
            assert drawn[-1] == (int(done.sum()),)
            assert (nxt["pf", "_particles"][done].mean(-2) - torch.tensor([2.8, 2.8])).norm(dim=-1).max() < 0.3
        td = nxt
    assert resets > 3

"""ParticleFilterTransform / KalmanFilterTransform: specs on every env and batch shape, keys, partial
resets, collectors and evaluation rollouts, replay buffers, batched envs, state_dict, clone, seeding,
and that filtering really lowers the estimation error."""

import doctest
import functools
import io
import warnings

import pytest
import torch
from conftest import DEVICES
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import (
    CatTensors,
    Compose,
    InitTracker,
    ObservationNorm,
    ParallelEnv,
    PendulumEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs

import torchpf.transforms
from envs.car import CarEnv
from envs.grid import STATE_KEYS, GridNavEnv
from torchpf import KalmanFilterTransform, ParticleFilter, ParticleFilterTransform
from torchpf.models import GaussianPrior, LinearGaussianDynamics, LinearGaussianObservation, StateSpaceModel
from torchpf.transforms import seed_filters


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


BASES = {
    "grid-radar": functools.partial(GridNavEnv, seed=0),
    "grid-cartesian": functools.partial(GridNavEnv, obs_model="cartesian", seed=0),
    "car": functools.partial(CarEnv, angle_noise=5.0, distance_noise=10.0, seed=0),
}
FILTERS = {
    "none": lambda: None,
    "pf": lambda: ParticleFilterTransform(num_particles=16, seed=0),
    "kf": KalmanFilterTransform,
}


def with_filter(base, kind):
    t = FILTERS[kind]()
    return base if t is None else TransformedEnv(base, t)


@pytest.mark.parametrize("kind", list(FILTERS))
@pytest.mark.parametrize("name", list(BASES))
@pytest.mark.parametrize("batch", [[], [4], [2, 3]])
def test_check_env_specs_every_env_filter_and_batch_shape(name, kind, batch):
    env = with_filter(BASES[name](batch_size=batch), kind)
    check_env_specs(env)
    check_env_specs(env, break_when_any_done="both")
    if kind != "none":
        td = env.rollout(5, break_when_any_done=False)
        diag = (*batch, 5, 5 if name == "car" else 1)  # per-env scalars [*B, 1]; per radar [*B, 5]
        assert td["next", kind, "log_evidence"].shape == diag and td["next", kind, "collapses"].shape == diag
        if kind == "pf":
            assert td["next", "pf", "ess"].shape == diag


def test_check_env_specs_car_pose_filter():
    base = CarEnv(batch_size=[2], angle_noise=5.0, distance_noise=10.0, seed=0)
    env = TransformedEnv(base, ParticleFilterTransform(base.state_space_model("pose"), num_particles=32, seed=0))
    check_env_specs(env)
    assert env.rollout(3)["next", "pf", "ess"].shape == (2, 3, 1)


@pytest.mark.parametrize("kind", list(FILTERS))
@pytest.mark.parametrize("name", list(BASES))
def test_check_env_specs_under_serial_env(name, kind):
    sub = [3] if name == "grid-radar" else []  # batched and unbatched sub-envs
    env = with_filter(SerialEnv(2, functools.partial(BASES[name], batch_size=sub)), kind)
    try:
        check_env_specs(env)
        assert env.rollout(4, break_when_any_done=False).shape == (2, *sub, 4)
    finally:
        env.close()


@pytest.mark.parametrize("name, kind, sub", [("grid-radar", "pf", [2]), ("car", "kf", [])])
def test_check_env_specs_under_parallel_env(name, kind, sub):
    base = ParallelEnv(2, functools.partial(BASES[name], batch_size=sub), mp_start_method="fork")
    env = with_filter(base, kind)
    try:
        check_env_specs(env)
        td = env.rollout(6, break_when_any_done=False)
        assert td.shape == (2, *sub, 6) and torch.isfinite(td["next", "observation"]).all()
    finally:
        env.close()


def test_keys_and_measurement_moved():
    env = make("pf", obs_model="cartesian")
    td = env.reset()
    assert td["pf", "_particles"].shape == (4, 64, 2) and td["pf", "_log_weights"].shape == (4, 64)
    assert td["pf", "ess"].shape == (4, 1) and td["pf", "collapses"].dtype == torch.int64
    assert td["pf", "log_evidence"].shape == (4, 1) and td["pf", "collapses"].shape == (4, 1)
    # cartesian: the raw z moved to "measurement"; "observation" is now the weighted mean
    w = td["pf", "_log_weights"].exp()
    est = (w.unsqueeze(-1) * td["pf", "_particles"]).sum(-2) / w.sum(-1, keepdim=True)
    torch.testing.assert_close(td["observation"], est)
    assert not torch.equal(td["observation"], td["measurement"])


def test_diagnostics_concatenate_with_the_observation():
    # [*B, 1] like reward and done: CatTensors of the estimate and the ESS is a [*B, 3] vector
    env = TransformedEnv(GridNavEnv(batch_size=[2, 3], seed=0),
                         Compose(ParticleFilterTransform(num_particles=32, seed=0),
                                 CatTensors(["observation", ("pf", "ess")], "obs_ess", del_keys=False)))
    check_env_specs(env)
    td = env.rollout(4, break_when_any_done=False)
    assert td["next", "obs_ess"].shape == (2, 3, 4, 3)
    assert torch.equal(td["next", "obs_ess"][..., 2:], td["next", "pf", "ess"])


def test_keys_and_repr():
    pf = ParticleFilterTransform(num_particles=64, seed=3)
    assert pf.in_keys == [] and pf.out_keys == ["observation"]  # no env yet: the measured key is not known
    env = TransformedEnv(GridNavEnv(batch_size=[2]), Compose(pf, StepCounter()))
    assert pf.in_keys == ["radar"] and pf.out_keys == ["observation"]
    assert repr(pf) == ("ParticleFilterTransform(in_keys=['radar'], out_keys=['observation'], num_particles=64, "
                        "resampling='systematic', ess_threshold=0.5, measurement_key='measurement', prefix='pf', "
                        "seed=3)")
    kf = KalmanFilterTransform(measurement_key="raw")
    kenv = TransformedEnv(GridNavEnv(obs_model="cartesian"), kf)  # noqa: F841 (a transform's parent is a weakref)
    assert kf.in_keys == ["observation"] and kf.out_keys == ["observation"] and "measurement_key='raw'" in repr(kf)
    car_env = TransformedEnv(CarEnv(), ParticleFilterTransform())
    car = car_env.transform
    assert car.in_keys == ["observation"] and car.num_particles == 30 and "num_particles=30" in repr(car)
    assert "ParticleFilterTransform(in_keys=['radar']" in repr(env)


def test_docstring_examples():
    assert doctest.testmod(torchpf.transforms, raise_on_error=False).failed == 0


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


@pytest.mark.parametrize("device", DEVICES)
def test_transform_runs_on_the_env_device(device):
    env = TransformedEnv(GridNavEnv(batch_size=[8], device=device), ParticleFilterTransform(num_particles=128))
    check_env_specs(env)
    td = env.rollout(20, break_when_any_done=False)
    assert td["next", "observation"].device.type == device and td["next", "pf", "_particles"].device.type == device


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


# -- fixed-seed outputs ------------------------------------------------------------------------------------
def _seeded_partial_reset_run(obs_model, steps=40):
    """A seeded grid run (B=16, N=40) through ``step_and_maybe_reset`` with a seeded random policy: every step's
    output, the reset outputs, and (for the reference) the readings, controls and done masks."""
    env = TransformedEnv(GridNavEnv(batch_size=[16], obs_model=obs_model, seed=1),
                         ParticleFilterTransform(num_particles=40, seed=2))
    policy = random_policy(torch.Generator().manual_seed(0), 16)
    td = env.reset()
    first, steps_out = td.clone(), []
    for _ in range(steps):
        out, td = env.step_and_maybe_reset(policy(td))
        steps_out.append((out.clone(), td.clone()))
    return env, first, steps_out


# Sums over the run above, computed before the transform's reset path was rewritten (they hold to float32
# round-off: a change in what is drawn or computed moves them by far more than the tolerance).
PINNED = {
    "radar": {"next_obs": 4983.963706298033, "root_obs": 5021.32119397819, "log_ev": 17590.5094666481,
              "ess": 11261.695996522903, "particles": 5953.041355013847, "resets": 25, "collapses": 0},
    "cartesian": {"next_obs": 4978.258970413357, "root_obs": 5016.661091078073, "log_ev": 11775.749459326267,
                  "ess": 8536.586459040642, "particles": 5940.801603555679, "resets": 25, "collapses": 0},
}


@pytest.mark.parametrize("obs_model", list(PINNED))
def test_fixed_seed_outputs_are_pinned(obs_model):
    _, _, steps = _seeded_partial_reset_run(obs_model)

    def total(key, tds):
        return sum(t[key].double().sum().item() for t in tds)

    nexts, roots = [out["next"] for out, _ in steps], [root for _, root in steps]
    got = {"next_obs": total("observation", nexts), "root_obs": total("observation", roots),
           "log_ev": total(("pf", "log_evidence"), nexts), "ess": total(("pf", "ess"), nexts),
           "particles": roots[-1]["pf", "_particles"].double().sum().item(),
           "resets": int(total("done", nexts)), "collapses": int(total(("pf", "collapses"), nexts))}
    for key, expected in PINNED[obs_model].items():
        assert got[key] == pytest.approx(expected, rel=1e-5, abs=0), key


def test_transform_computes_what_the_filter_driven_by_hand_computes():
    """Over a run with many partial resets, the transform's clouds, evidence and counters equal (bit for bit)
    those of ``ParticleFilter.init`` / ``step`` / ``reset`` fed the same readings, controls and done masks
    from a generator with the same seed; estimates agree to float32 round-off (the weighted mean's
    summation order may follow the cloud's memory layout)."""
    env, first, steps = _seeded_partial_reset_run("radar")
    model = env.transform.model
    flt, gen = ParticleFilter(model, num_particles=40), torch.Generator().manual_seed(2)

    def check(td, state):
        for field in ("particles", "log_weights"):
            assert torch.equal(td["pf", f"_{field}"], getattr(state, field)), field
        assert torch.equal(td["pf", "log_evidence"].squeeze(-1), state.log_evidence)
        assert torch.equal(td["pf", "collapses"].squeeze(-1), state.collapses)
        torch.testing.assert_close(td["observation"], flt.estimate(state), rtol=0, atol=1e-5)
        torch.testing.assert_close(td["pf", "ess"].squeeze(-1), flt.ess(state), rtol=1e-5, atol=0)

    state = flt.init((16,), observation=first["radar"], generator=gen)
    check(first, state)
    for out, root in steps:
        state = flt.step(state, out["next", "radar"], model.control(out), generator=gen)
        check(out["next"], state)
        done = out["next", "done"].squeeze(-1)
        if done.any():
            state = flt.reset(state, done, observation=root["radar"], generator=gen)
        check(root, state)
    assert max(int(out["next", "done"].sum()) for out, _ in steps) >= 2  # several rows reset at one step


# -- state_dict, clone, seeding ------------------------------------------------------------------------
def _fixed_policy(td):
    return td.set("action", (td["episode_steps"].squeeze(-1) * 7 + 3) % 24)


def test_state_dict_round_trips_into_a_fresh_transform_and_resumes_bit_for_bit():
    env = TransformedEnv(GridNavEnv(batch_size=[3], seed=2), ParticleFilterTransform(num_particles=32, seed=5))
    td = env.rollout(10, _fixed_policy, break_when_any_done=False)[..., -1]["next"].clone()
    # a checkpoint: the carried tensordict (env and filter state), the env's and the filter's generators
    buffer = io.BytesIO()
    torch.save({"td": td.to_dict(), "env_rng": env.base_env.generator.get_state(),
                "transform": env.transform.state_dict()}, buffer)
    assert list(env.transform.state_dict()) == ["_extra_state"]  # the env's model is not the transform's state
    expected = env.rollout(10, _fixed_policy, tensordict=td.clone(), auto_reset=False, break_when_any_done=False)

    buffer.seek(0)
    ckpt = torch.load(buffer, weights_only=True)
    fresh = ParticleFilterTransform(num_particles=32, seed=0)  # never used, other seed
    fresh.load_state_dict(ckpt["transform"])
    env2 = TransformedEnv(GridNavEnv(batch_size=[3]), fresh)
    env2.base_env.generator.set_state(ckpt["env_rng"])
    resumed = env2.rollout(10, _fixed_policy, tensordict=TensorDict(ckpt["td"], batch_size=[3]), auto_reset=False,
                           break_when_any_done=False)
    for key in ("observation", "true_state", ("pf", "_particles"), ("pf", "log_evidence")):
        assert torch.equal(resumed["next", key], expected["next", key]), key


def test_state_dict_of_an_explicit_model_holds_its_parameters_once():
    model = StateSpaceModel(GaussianPrior([2.8, 2.8], 0.07), LinearGaussianDynamics(2, 0.07),
                            LinearGaussianObservation(2, 0.3, learnable=True))
    t = ParticleFilterTransform(model, 32, seed=1)
    TransformedEnv(GridNavEnv(batch_size=[2], obs_model="cartesian"), t).rollout(3)
    keys = list(t.state_dict())
    assert sorted(keys) == sorted(["model.prior.mean", "model.prior.scale.log", "model.dynamics.transition",
                                   "model.dynamics.control_matrix", "model.dynamics.scale.log",
                                   "model.observation.matrix", "model.observation.scale.log", "_extra_state"])
    with torch.no_grad():
        model.observation.scale.log.fill_(-1.0)  # "fitted"
    fresh = ParticleFilterTransform(StateSpaceModel(GaussianPrior([2.8, 2.8], 0.07), LinearGaussianDynamics(2, 0.07),
                                                    LinearGaussianObservation(2, 0.3, learnable=True)), 32)
    fresh.load_state_dict(t.state_dict())
    assert fresh.model.observation.scale.log.item() == -1.0 and fresh.generator is not None


def test_clone_takes_its_model_from_its_new_parent():
    used = TransformedEnv(GridNavEnv(batch_size=[4], seed=0), ParticleFilterTransform(num_particles=64, seed=1))
    used.rollout(5)
    assert used.transform.model.observation_key == "radar"
    assert used.transform.clone().in_keys == []  # detached: no parent, so no model of the first env either
    # onto a Cartesian env with other noise: the clone filters with that env's model, like a fresh transform
    runs = []
    for t in (used.transform.clone(), ParticleFilterTransform(num_particles=64, seed=1)):
        env = TransformedEnv(GridNavEnv(batch_size=[4], obs_model="cartesian", obs_sigma=0.5, seed=3), t)
        check_env_specs(env)
        assert t.in_keys == ["observation"] and float(t.model.observation.scale()) == pytest.approx(0.5)
        t.set_seed(1)  # the clone carries the used generator's state: restart both from one seed
        runs.append(env.rollout(20, _fixed_policy, break_when_any_done=False))
    assert torch.equal(runs[0]["next", "observation"], runs[1]["next", "observation"])
    # TorchRL's own re-wrapping clones the transforms: the filter still works there
    wrapped = TransformedEnv(TransformedEnv(GridNavEnv(batch_size=[2], obs_model="cartesian"),
                                            ParticleFilterTransform(num_particles=16)), StepCounter())
    check_env_specs(wrapped)


def test_default_seed_follows_torch_global_rng_and_seed_filters_reaches_a_compose():
    def run(seed=None):
        env = TransformedEnv(GridNavEnv(batch_size=[3]), Compose(ParticleFilterTransform(num_particles=32),
                                                                 StepCounter(), RewardSum()))
        assert env.transform[0].generator is None  # torch's global RNG
        torch.manual_seed(0)
        env.set_seed(0)
        if seed is not None:
            seed_filters(env, seed)
            assert isinstance(env.transform[0].generator, torch.Generator)
        return env.rollout(15, _fixed_policy, break_when_any_done=False)["next", "observation"]

    assert torch.equal(run(), run())
    assert torch.equal(run(7), run(7)) and not torch.equal(run(7), run(8))
    t = ParticleFilterTransform(seed=3)
    t.set_seed(None)
    assert t.generator is None


# -- collectors and evaluation rollouts ----------------------------------------------------------------
def test_evaluation_rollout_between_batches_leaves_the_collector_consistent():
    # an evaluation rollout on the collector's own env (as TorchRL's PPO tutorial does) resets and steps
    # it; the collector's next batch must continue its own episodes and filters exactly
    env = TransformedEnv(GridNavEnv(batch_size=[8], seed=0), ParticleFilterTransform(num_particles=64, seed=0))
    collector = Collector(env, None, frames_per_batch=8 * 20, total_frames=8 * 80,
                          auto_register_policy_transforms=False)
    previous, errors = None, []
    for data in collector:
        if previous is not None:
            last, first = previous[:, -1], data[:, 0]
            going = ~last["next", "done"].squeeze(-1)
            assert going.any()
            for key in (*STATE_KEYS, "observation", ("pf", "log_evidence")):
                assert torch.equal(first[key][going], last["next", key][going]), key
            errors.append((data["next", "observation"] - data["next", "true_state"]).norm(dim=-1)[:, :5].mean())
            assert int((data["next", "pf", "collapses"] - data["pf", "collapses"]).sum()) == 0
        previous = data
        with torch.no_grad():
            env.rollout(30, break_when_any_done=False)  # the evaluation rollout
    collector.shutdown()
    assert max(errors) < 0.3, errors  # the usual filter error (~0.15), not a mismatched cloud's


# -- bad keys and key clashes ----------------------------------------------------------------------------
def test_a_missing_key_is_a_value_error_naming_it():
    for call in (lambda e: e.reset(), lambda e: e.observation_spec, check_env_specs):
        env = TransformedEnv(GridNavEnv(batch_size=[2]), ParticleFilterTransform(out_key="nope"))
        with pytest.raises(ValueError, match="out_key 'nope' is not in the env's"):
            call(env)
    radar_model = GridNavEnv().state_space_model()  # reads "radar", which a Cartesian env does not emit
    env = TransformedEnv(GridNavEnv(batch_size=[2], obs_model="cartesian"), KalmanFilterTransform(radar_model))
    with pytest.raises(ValueError, match="observation_key 'radar' is not in"):
        env.reset()
    with pytest.raises(ValueError, match="out_key must be a tensordict key"):
        ParticleFilterTransform(out_key=3)
    with pytest.raises(ValueError, match="prefix"):
        ParticleFilterTransform(prefix="_pf")


def test_a_normaliser_before_the_filter_on_its_keys_warns_and_after_it_does_not():
    def build(*transforms):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            env = TransformedEnv(GridNavEnv(batch_size=[2], obs_model="cartesian"), Compose(*transforms))
            env.rollout(3)
        return [str(w.message) for w in caught if "precedes" in str(w.message)]

    def norm(key):
        return ObservationNorm(loc=0.0, scale=2.0, in_keys=[key])

    before = build(norm("observation"), ParticleFilterTransform(num_particles=16))
    assert len(before) >= 1 and "ObservationNorm precedes ParticleFilterTransform on ['observation']" in before[0]
    assert build(ParticleFilterTransform(num_particles=16), norm("observation")) == []
    assert build(norm("true_state"), KalmanFilterTransform()) == []

"""Online noise fitting in the particle-filter transform (torchpf.fit.OnlineNoiseFit): the fitted sensor
sigmas move from a wrong guess to the truth on the grid env, partial resets leave the fit alone, a
state_dict round trip resumes it exactly, bad arguments are refused, and with the option off the transform
computes what it always did."""

from __future__ import annotations

import io
import math

import pytest
import torch
from torch.optim.optimizer import register_optimizer_step_pre_hook
from torchrl.envs import TransformedEnv

from envs.grid import GridNavEnv
from torchpf import OnlineNoiseFit, ParticleFilterTransform
from torchpf.fit import learnable_observation

TRUE = torch.tensor([0.07, 0.05])  # the grid radar's range and bearing sigmas


def fitted_env(guess: float, batch: int = 64, particles: int = 100, seed: int = 0, every: int = 2, lr: float = 0.05):
    grid = GridNavEnv(batch_size=[batch], seed=seed)
    model = learnable_observation(grid.state_space_model(), guess=guess)
    pf = ParticleFilterTransform(model, num_particles=particles, seed=seed + 1,
                                 fit_noise=OnlineNoiseFit(every=every, lr=lr))
    return TransformedEnv(grid, pf)


def drive(env, steps: int, gen: torch.Generator, td=None):
    """``steps`` random actions with auto-reset; returns ``(last td, step outputs, finished episodes)``."""
    td = env.reset() if td is None else td
    outs, finished = [], 0
    with torch.no_grad():
        for _ in range(steps):
            td["action"] = torch.randint(24, env.batch_size, generator=gen)
            out, td = env.step_and_maybe_reset(td)
            outs.append(out)
            finished += int(out["next", "done"].sum())
    return td, outs, finished


@pytest.mark.parametrize("guess", [2.0, 0.5])
def test_fitted_sigmas_move_from_a_wrong_guess_to_the_truth(guess):
    # Measured on this seed: within 3 % (range) and 2 % (bearing) of the truth after 60 fit steps, from
    # either guess; over seeds 0-2 within 7 %. Episodes end and restart all along (random actions).
    env = fitted_env(guess)
    fit = env.transform.fit_noise
    _, outs, finished = drive(env, 120, torch.Generator().manual_seed(2))
    ratio = fit.scale_vector(env.transform.model) / TRUE
    assert finished > 100 and fit.updates == 60 and fit.skipped == 0
    assert torch.allclose(ratio, torch.ones(2), atol=0.10), ratio
    # the scales each step used are in the tensordict, the same in every row; the first step used the guess
    scales = outs[0]["next", "pf", "noise_scales"]
    assert scales.shape == (64, 2) and torch.allclose(scales, guess * TRUE.expand(64, 2))
    assert torch.equal(outs[-1]["next", "pf", "noise_scales"][5], outs[-1]["next", "pf", "noise_scales"][0])
    assert set(env.transform.noise_scales) == {"observation.scale"}


def test_the_gradient_is_the_posterior_weighted_score_of_each_rows_own_episode():
    """A row reset in the middle of a fit window: the reset touches no accumulator, and the next step's
    gradient is the sum over every row (the fresh one included, from its fresh cloud) of the
    posterior-weighted score of the reading."""
    env = fitted_env(2.0, batch=8, particles=50, every=4)
    fit, pf = env.transform.fit_noise, env.transform
    td, _, _ = drive(env, 2, torch.Generator().manual_seed(0))
    before = (fit._pending, fit._count, [s.clone() for s in fit._sums], fit.updates)
    assert before[0] == 2 and before[1] == 16
    reset = torch.zeros(8, 1, dtype=torch.bool)
    reset[3] = True
    td.set("_reset", reset)
    fresh = env.reset(td.clone())
    assert (fit._pending, fit._count, fit.updates) == (before[0], before[1], before[3])
    assert all(torch.equal(a, b) for a, b in zip(fit._sums, before[2]))
    assert fresh["episode_steps"][3].item() == 0
    assert torch.equal(fresh["pf", "_particles"][0], td["pf", "_particles"][0])
    fresh.set("action", torch.full((8,), 5))
    out = env.step(fresh)["next"]
    log = pf.model.observation.scale.log
    ll = pf.model.log_likelihood(out["radar"], out["pf", "_particles"])
    (expected,) = torch.autograd.grad((out["pf", "_log_weights"].exp() * ll).sum(), [log])
    assert fit._count == 24
    assert torch.allclose(fit._sums[0] - before[2][0], expected, rtol=1e-4, atol=1e-4)


def test_env_specs_hold_with_the_fit_on():
    from torchrl.envs.utils import check_env_specs

    env = fitted_env(2.0, batch=3, particles=20, every=1)
    check_env_specs(env)
    assert env.observation_spec["pf", "noise_scales"].shape == (3, 2)
    assert "fit_noise=OnlineNoiseFit(every=1, lr=0.05, betas=(0.9, 0.999))" in repr(env.transform)


def test_the_filter_state_carries_no_autograd_graph_outside_no_grad():
    env = fitted_env(2.0, batch=4, particles=20, every=1)
    td = env.reset()  # grad mode on: the learnable scales must not leak into the state
    assert not td["pf", "_log_weights"].requires_grad and not td["observation"].requires_grad
    td.set("action", torch.zeros(4, dtype=torch.long))
    out = env.step(td)["next"]
    assert not out["pf", "_log_weights"].requires_grad and not out["pf", "log_evidence"].requires_grad
    assert env.transform.fit_noise.updates == 1


def test_collapsed_and_nan_rows_add_nothing_and_a_nan_gradient_is_skipped_and_counted():
    env = fitted_env(1.0, batch=4, particles=30, every=100)
    fit = env.transform.fit_noise
    td = env.reset()
    td.set("action", torch.zeros(4, dtype=torch.long))
    out = env.step(td)["next"]
    nan_reading = out.clone()
    nan_reading["radar"][1] = float("nan")  # row 1's step collapses: it adds nothing
    model = env.transform.model
    state = env.transform._read_state(td, model)
    after = env.transform._read_state(out, model)
    collapsed = after._replace(collapses=after.collapses + torch.tensor([0, 1, 0, 0]))
    sums, count = [s.clone() for s in fit._sums], fit._count
    fit.update(model, state, collapsed, nan_reading["radar"])
    assert fit._count == count + 3 and all(torch.isfinite(s).all() for s in fit._sums)
    assert not torch.equal(fit._sums[0], sums[0])
    # a likelihood that is NaN for every particle of a row that did not collapse: skipped, counted, no update
    sums, count = [s.clone() for s in fit._sums], fit._count
    broken = after._replace(particles=torch.full_like(after.particles, float("nan")))
    fit.update(model, state, broken, out["radar"])
    assert fit.skipped == 1 and fit._count == count and all(torch.equal(a, b) for a, b in zip(fit._sums, sums))
    assert torch.isfinite(model.observation.scale.log).all()


@pytest.mark.parametrize("twin_used", [False, True], ids=["fresh-twin", "twin-already-fitting"])
def test_state_dict_round_trip_resumes_the_fit_exactly(twin_used):
    env = fitted_env(2.0, batch=16, particles=40, every=3)
    gen = torch.Generator().manual_seed(4)
    td, _, _ = drive(env, 10, gen)  # 3 fit steps and one step into the next window
    assert env.transform.fit_noise.updates == 3 and env.transform.fit_noise._pending == 1
    buffer = io.BytesIO()
    torch.save(env.transform.state_dict(), buffer)
    buffer.seek(0)
    saved = torch.load(buffer, weights_only=True)

    twin = fitted_env(2.0, batch=16, particles=40, every=3, seed=9)  # another seed: everything comes from the save
    if twin_used:  # its optimiser already exists and has stepped
        drive(twin, 4, torch.Generator().manual_seed(8))
    twin.transform.load_state_dict(saved)
    twin.base_env.generator.set_state(env.base_env.generator.get_state())
    assert torch.equal(twin.transform.fit_noise.scale_vector(twin.transform.model),
                       env.transform.fit_noise.scale_vector(env.transform.model))
    a_gen, b_gen = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    _, a, _ = drive(env, 8, a_gen, td.clone())
    _, b, _ = drive(twin, 8, b_gen, td.clone())
    assert twin.transform.fit_noise.updates == env.transform.fit_noise.updates == 6
    for x, y in zip(a, b):
        assert torch.equal(x["next", "pf", "noise_scales"], y["next", "pf", "noise_scales"])
        assert torch.equal(x["next", "observation"], y["next", "observation"])
    assert torch.equal(twin.transform.model.observation.scale.log, env.transform.model.observation.scale.log)
    state, twin_state = env.transform.fit_noise.get_extra_state(), twin.transform.fit_noise.get_extra_state()
    assert state["optimizer"]["state"][0]["step"] == twin_state["optimizer"]["state"][0]["step"] == 6


@pytest.mark.parametrize("kwargs, match", [
    ({"every": 0}, "every must be a positive int, got 0"),
    ({"every": 2.5}, "every must be a positive int, got 2.5"),
    ({"every": True}, "every must be a positive int, got True"),
    ({"lr": 0.0}, "lr must be a finite number > 0, got 0.0"),
    ({"lr": math.nan}, "lr must be a finite number > 0, got nan"),
    ({"lr": -1}, "lr must be a finite number > 0, got -1"),
    ({"lr": True}, "lr must be a finite number > 0, got True"),
    ({"lr": math.inf}, "lr must be a finite number > 0, got inf"),
    ({"betas": (0.9, True)}, r"betas must be two numbers in \[0, 1\), got \(0.9, True\)"),
    ({"betas": (1.0, 0.9)}, r"betas must be two numbers in \[0, 1\), got \(1.0, 0.9\)"),
    ({"betas": (0.9,)}, r"betas must be two numbers in \[0, 1\), got \(0.9,\)"),
])
def test_bad_settings_are_refused_naming_the_value(kwargs, match):
    with pytest.raises(ValueError, match=match):
        OnlineNoiseFit(**kwargs)


def test_bad_uses_are_refused():
    with pytest.raises(ValueError, match="fit_noise must be a torchpf.fit.OnlineNoiseFit or None, got str"):
        ParticleFilterTransform(fit_noise="yes")
    for guess in (0, True, math.inf, math.nan, "2"):
        with pytest.raises(ValueError, match=f"^guess must be a finite number > 0, got {guess!r}$"):
            learnable_observation(GridNavEnv().state_space_model(), guess=guess)
    with pytest.raises(ValueError, match="no learnable parameter"):  # the env's own model has fixed scales
        TransformedEnv(GridNavEnv(batch_size=[2]), ParticleFilterTransform(num_particles=10,
                                                                           fit_noise=OnlineNoiseFit())).reset()


def rollout_sums(**kwargs) -> dict:
    grid = GridNavEnv(batch_size=[12], seed=5)
    env = TransformedEnv(grid, ParticleFilterTransform(num_particles=40, seed=6, **kwargs))
    g = torch.Generator().manual_seed(7)
    _, outs, _ = drive(env, 40, g)
    roll = torch.stack(outs)
    keys = ("observation", ("next", "observation"), ("next", "pf", "ess"), ("next", "pf", "log_evidence"),
            ("next", "pf", "_particles"), ("next", "done"))
    return {k: roll[k].double().sum().item() for k in keys}, roll


# Sums over the run above, with the transform as it was before the option existed (same machine, bit for bit).
BEFORE = {"observation": 3302.8812056640163, ("next", "observation"): 3289.9717228086665,
          ("next", "pf", "ess"): 8376.0840934515, ("next", "pf", "log_evidence"): 13602.82209610939,
          ("next", "pf", "_particles"): 131545.14305840648, ("next", "done"): 21.0}


def test_option_off_computes_what_the_transform_computed_before():
    sums, off = rollout_sums(fit_noise=None)
    for key, expected in BEFORE.items():
        assert sums[key] == pytest.approx(expected, rel=1e-6, abs=0), key
    assert ("next", "pf", "noise_scales") not in off.keys(True)
    # On, before its first optimiser step, the filter's outputs are those of the option off, bit for bit
    # (the fit draws nothing and the filter's step is untouched).
    grid = GridNavEnv(batch_size=[12], seed=5)
    model = learnable_observation(grid.state_space_model())
    env = TransformedEnv(grid, ParticleFilterTransform(model, num_particles=40, seed=6,
                                                       fit_noise=OnlineNoiseFit(every=1000)))
    _, on, _ = drive(env, 40, torch.Generator().manual_seed(7))
    on = torch.stack(on)
    for key in ("observation", ("next", "observation"), ("next", "pf", "_particles"), ("next", "pf", "_log_weights"),
                ("next", "pf", "log_evidence"), ("next", "pf", "ess")):
        assert torch.equal(on[key], off[key]), key


def test_docstring_example_runs():
    import doctest

    import torchpf.fit

    assert doctest.testmod(torchpf.fit, raise_on_error=False).failed == 0


# -- the optimiser step, by hand -----------------------------------------------------------------------------
def _linear_model(obs_sigma=(0.5, 2.0)):
    """A 2-D random walk seen directly: the score of log sigma_j is ``sum_i w_i ((z_j - s_ij)^2 / sigma_j^2 - 1)``.
    Its process sigma is learnable too, and gets no gradient from a reading."""
    from torchpf.models import GaussianPrior, LinearGaussianDynamics, LinearGaussianObservation, StateSpaceModel

    return StateSpaceModel(GaussianPrior([0.0, 0.0], 1.0), LinearGaussianDynamics(2, 0.3, learnable=True),
                           LinearGaussianObservation(2, list(obs_sigma), learnable=True))


def _step_states(gen, rows=3, particles=4, collapsed=()):
    from torchpf import FilterState

    particles_ = torch.randn(rows, particles, 2, generator=gen)
    log_w = torch.log_softmax(torch.randn(rows, particles, generator=gen), -1)
    before = FilterState(particles_, log_w, torch.zeros(rows), torch.zeros(rows, dtype=torch.long))
    collapses = torch.zeros(rows, dtype=torch.long)
    collapses[list(collapsed)] = 1
    after = FilterState(particles_, log_w, torch.zeros(rows), collapses)
    return before, after, torch.randn(rows, 2, generator=gen) * 2


def _score(after, z, sigma, rows):
    w = after.log_weights.exp()[rows]  # [R, N]
    r2 = (z[rows, None, :] - after.particles[rows]) ** 2 / sigma**2  # [R, N, 2]
    return (w[..., None] * (r2 - 1)).sum(dim=(0, 1))  # d/d log sigma, summed over the rows


def test_the_optimiser_ascends_the_mean_per_row_score_of_each_window_and_starts_the_next_afresh():
    model = _linear_model()
    fit = OnlineNoiseFit(every=2, lr=0.1, betas=(0.5, 0.6))
    obs_log, proc_log = model.observation.scale.log, model.dynamics.scale.log
    proc_before = proc_log.detach().clone()
    seen = []

    def hook(opt, args, kwargs):
        seen.append((opt.param_groups[0]["lr"], opt.param_groups[0]["betas"],
                     [None if p.grad is None else p.grad.clone() for p in opt.param_groups[0]["params"]]))

    handle = register_optimizer_step_pre_hook(hook)
    try:
        gen = torch.Generator().manual_seed(0)
        sigma = model.observation.scale().detach().clone()
        # window 1: 3 rows, row 1 collapses (adds nothing), then 4 rows: 2 + 4 rows counted
        b1, a1, z1 = _step_states(gen, collapsed=(1,))
        b2, a2, z2 = _step_states(gen, rows=4)
        z1[1] = float("nan")  # the collapsed row's reading is NaN: it must not reach the sums
        fit.update(model, b1, a1, z1)
        assert (fit.updates, fit._pending, fit._count) == (0, 1, 2)
        fit.update(model, b2, a2, z2)
        expected = -(_score(a1, z1, sigma, [0, 2]) + _score(a2, z2, sigma, slice(None))) / 6
        assert len(seen) == 1 and seen[0][:2] == (0.1, (0.5, 0.6))
        assert seen[0][2][0] is None  # the process sigma: no gradient from a reading, left as it is
        torch.testing.assert_close(seen[0][2][1], expected, rtol=1e-5, atol=1e-6)
        # Adam's first step moves each log sigma by lr * sign(gradient), against the gradient
        torch.testing.assert_close(obs_log.detach(), sigma.log() - 0.1 * expected.sign(), rtol=0, atol=1e-6)
        assert torch.equal(proc_log.detach(), proc_before)
        assert obs_log.grad is None and proc_log.grad is None  # nothing left for a user's own backward
        assert (fit.updates, fit._pending, fit._count, fit._sums) == (1, 0, 0, [None, None])
        # window 2 starts from nothing: its gradient is its own rows' mean (3 + 3 rows)
        sigma = model.observation.scale().detach().clone()
        b3, a3, z3 = _step_states(gen)
        b4, a4, z4 = _step_states(gen)
        fit.update(model, b3, a3, z3)
        fit.update(model, b4, a4, z4)
        expected = -(_score(a3, z3, sigma, slice(None)) + _score(a4, z4, sigma, slice(None))) / 6
        assert len(seen) == 2
        torch.testing.assert_close(seen[1][2][1], expected, rtol=1e-5, atol=1e-6)
        assert fit.updates == 2
    finally:
        handle.remove()


def test_the_online_fit_defaults():
    fit = OnlineNoiseFit()
    assert (fit.every, fit.lr, fit.betas) == (10, 0.02, (0.9, 0.999))
    assert (fit.updates, fit.skipped) == (0, 0)
    assert fit.extra_repr() == "every=10, lr=0.02, betas=(0.9, 0.999)"
    model = _linear_model()
    assert learnable_observation(_linear_model(), guess=1.0) is not None
    fresh = learnable_observation(model)  # the default guess keeps the scales
    assert fresh is model and torch.allclose(model.observation.scale(), torch.tensor([0.5, 2.0]))


def test_a_model_with_no_learnable_scale_is_refused_with_the_whole_message():
    from torch import nn

    fit = OnlineNoiseFit()
    with pytest.raises(ValueError, match=r"^fit_noise: the model has no learnable parameter; pass the transform "
                                         r"model= with learnable=True noise scales \(e.g. "
                                         r"torchpf.fit.learnable_observation\(model\)\)$"):
        fit.check(GridNavEnv().state_space_model())
    assert fit.scale_vector(GridNavEnv().state_space_model()).shape == (0,)

    class NoScale(nn.Module):
        observation = nn.Identity()

    with pytest.raises(ValueError, match="^Identity has no noise scale to make learnable$"):
        learnable_observation(NoScale())


def test_betas_of_zero_are_accepted_and_reach_adam():
    model = _linear_model()
    fit = OnlineNoiseFit(every=1, lr=0.1, betas=(0, 0.0))
    assert fit.betas == (0.0, 0.0)
    fit.update(model, *_step_states(torch.Generator().manual_seed(1)))
    assert fit.updates == 1 and fit.get_extra_state()["optimizer"]["param_groups"][0]["betas"] == (0.0, 0.0)


def test_windows_with_no_row_or_one_row_counted():
    model = _linear_model()
    sigma = model.observation.scale().detach().clone()
    fit = OnlineNoiseFit(every=1)
    gen = torch.Generator().manual_seed(2)
    # every row collapsed: the window's gradient is a sum of zeros over no row; no optimiser step, scales kept
    fit.update(model, *_step_states(gen, collapsed=(0, 1, 2)))
    assert (fit.updates, fit._count) == (0, 0) and torch.equal(model.observation.scale().detach(), sigma)
    # one row counted: a step
    fit.update(model, *_step_states(gen, rows=1))
    assert fit.updates == 1 and not torch.equal(model.observation.scale().detach(), sigma)
    assert torch.isfinite(model.observation.scale()).all()


def test_each_non_finite_step_counts_one_skip():
    model = _linear_model()
    fit = OnlineNoiseFit(every=10)
    gen = torch.Generator().manual_seed(3)
    for _ in range(3):
        before, after, z = _step_states(gen)
        fit.update(model, before, after._replace(particles=torch.full_like(after.particles, float("nan"))), z)
    assert (fit.skipped, fit._pending, fit._count, fit.updates) == (3, 3, 0, 0)


def test_several_filters_per_env_weight_each_filters_rows_by_its_own_collapse():
    # [2 envs, 3 filters]: the (0, 1) filter collapsed and adds nothing; the sum is the other five's
    model = _linear_model()
    fit = OnlineNoiseFit(every=100)
    before, after, z = _step_states(torch.Generator().manual_seed(4), rows=6)
    shaped = [type(before)(*(t.reshape(2, 3, *t.shape[1:]) for t in state)) for state in (before, after)]
    collapses = torch.zeros(2, 3, dtype=torch.long)
    collapses[0, 1] = 1
    fit.update(model, shaped[0], shaped[1]._replace(collapses=collapses), z.reshape(2, 3, 2))
    sigma = model.observation.scale().detach()
    assert fit._count == 5
    torch.testing.assert_close(fit._sums[1], _score(after, z, sigma, [0, 2, 3, 4, 5]), rtol=1e-5, atol=1e-6)


def test_a_new_model_takes_the_optimiser_state_on_and_the_same_model_keeps_its_optimiser():
    first, second = _linear_model(), _linear_model()
    fit = OnlineNoiseFit(every=1, lr=0.1)
    gen = torch.Generator().manual_seed(5)
    fit.update(first, *_step_states(gen))
    fit.update(first, *_step_states(gen))
    assert fit._bind(first)[1] is fit._bind(first)[1]  # bound once
    moved = first.observation.scale.log.detach().clone()
    fit.update(second, *_step_states(gen))  # e.g. the transform's model replaced by a copy: the fit goes on
    state = fit.get_extra_state()["optimizer"]["state"]
    assert state[1]["step"] == 3  # Adam's third step, its moments carried from the first model
    assert torch.equal(first.observation.scale.log.detach(), moved)  # the old model is left alone
    assert not torch.equal(second.observation.scale.log.detach(), _linear_model().observation.scale.log.detach())
    assert fit._bind(second)[0][1] is second.observation.scale.log


def test_the_state_of_an_unbound_fit_round_trips_before_any_model():
    fit = OnlineNoiseFit(every=1, lr=0.1)
    assert fit.get_extra_state() == {"updates": 0, "skipped": 0, "pending": 0, "count": 0, "sums": [],
                                     "optimizer": None}
    used = OnlineNoiseFit(every=1, lr=0.1)
    model = _linear_model()
    used.update(model, *_step_states(torch.Generator().manual_seed(6)))
    saved = used.get_extra_state()
    fresh = OnlineNoiseFit(every=1, lr=0.1)
    fresh.set_extra_state(saved)  # no model yet: the optimiser's state waits for one
    assert fresh.get_extra_state()["optimizer"] == saved["optimizer"] and fresh.updates == 1
    fresh.update(_linear_model(), *_step_states(torch.Generator().manual_seed(7)))
    assert fresh.get_extra_state()["optimizer"]["state"][1]["step"] == 2

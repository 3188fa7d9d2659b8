"""Online noise fitting in the particle-filter transform (torchpf.fit.OnlineNoiseFit): the fitted sensor
sigmas move from a wrong guess to the truth on the grid env, partial resets leave the fit alone, a
state_dict round trip resumes it exactly, bad arguments are refused, and with the option off the transform
computes what it always did."""

from __future__ import annotations

import io
import math

import pytest
import torch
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
    ({"betas": (1.0, 0.9)}, r"betas must be two numbers in \[0, 1\), got \(1.0, 0.9\)"),
    ({"betas": (0.9,)}, r"betas must be two numbers in \[0, 1\), got \(0.9,\)"),
])
def test_bad_settings_are_refused_naming_the_value(kwargs, match):
    with pytest.raises(ValueError, match=match):
        OnlineNoiseFit(**kwargs)


def test_bad_uses_are_refused():
    with pytest.raises(ValueError, match="fit_noise must be a torchpf.fit.OnlineNoiseFit or None, got str"):
        ParticleFilterTransform(fit_noise="yes")
    with pytest.raises(ValueError, match="guess must be a finite number > 0, got 0"):
        learnable_observation(GridNavEnv().state_space_model(), guess=0)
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

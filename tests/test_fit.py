"""Fitting noise scales by gradient ascent on the particle filter's log-evidence (torchpf.fit)."""

from __future__ import annotations

import pytest
import torch

from torchpf import fit_noise


def test_fit_noise_recovers_the_observation_noise_within_ten_percent(random_walk, simulate):
    true_sigma = 0.05
    # 40 steps of 64 tracks (2560 readings). N = 256 keeps the small-N bias of log Z_hat (it favours
    # larger sigmas: ~+15 % at N = 64, ~+5 % at N = 256) inside the tolerance.
    _, obs = simulate(40, 64, torch.Generator().manual_seed(0), obs_sigma=true_sigma)
    model = random_walk(obs_sigma=0.08, learnable_obs=True)  # 60 % too large to start
    history = fit_noise(model, obs, num_particles=256, iterations=20, lr=0.05,
                        generator=torch.Generator().manual_seed(1))
    fitted = float(model.observation.scale().detach())
    assert abs(fitted / true_sigma - 1) < 0.10, fitted
    assert history[-1] > history[0]


def test_fit_noise_rejects_bad_input(random_walk, simulate):
    _, obs = simulate(5, 2, torch.Generator().manual_seed(2))
    with pytest.raises(ValueError, match="learnable"):
        fit_noise(random_walk(), obs, iterations=1)
    with pytest.raises(ValueError, match="0"):
        fit_noise(random_walk(learnable_obs=True), obs, iterations=0)
    with pytest.raises(ValueError, match=r"\(5,\)"):
        fit_noise(random_walk(learnable_obs=True), obs[:, 0, 0], iterations=1)

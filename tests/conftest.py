"""Shared fixtures for the torchpf tests: the 2-D linear-Gaussian random walk used as the Kalman
oracle (process 0.07, Cartesian observation 0.05) and a simulator for it."""

from __future__ import annotations

import pytest
import torch

from torchpf.models import (
    GaussianPrior,
    LinearGaussianDynamics,
    LinearGaussianObservation,
    RangeBearingObservation,
    StateSpaceModel,
)

# The suite is many small tensor ops: one intra-op thread is faster for them on 2 cores, and it
# keeps the run steady when anything else shares the machine (2 threads then slowed ops 5-100x here).
torch.set_num_threads(1)

PROCESS_SIGMA = 0.07
OBS_SIGMA = 0.05


def build_random_walk(process_sigma=PROCESS_SIGMA, obs_sigma=OBS_SIGMA, prior_sigma=PROCESS_SIGMA,
                      learnable_obs=False, dtype=torch.float32):
    """The 2-D random walk ``s' = s + w``, ``z = s + v``, prior ``N(0, prior_sigma^2 I)``."""
    model = StateSpaceModel(
        GaussianPrior(torch.zeros(2), prior_sigma),
        LinearGaussianDynamics(2, process_sigma),
        LinearGaussianObservation(2, obs_sigma, learnable=learnable_obs),
    )
    return model.to(dtype)


def simulate_random_walk(steps, batch, generator, process_sigma=PROCESS_SIGMA, obs_sigma=OBS_SIGMA,
                         prior_sigma=PROCESS_SIGMA, dtype=torch.float32):
    """``(states [T, B, 2], observations [T, B, 2])`` drawn from :func:`build_random_walk`'s model."""
    x = prior_sigma * torch.randn(batch, 2, generator=generator, dtype=dtype)
    xs, zs = [], []
    for t in range(steps):
        if t:
            x = x + process_sigma * torch.randn(batch, 2, generator=generator, dtype=dtype)
        xs.append(x)
        zs.append(x + obs_sigma * torch.randn(batch, 2, generator=generator, dtype=dtype))
    return torch.stack(xs), torch.stack(zs)


def simulate_radar_track(steps, batch, generator, start=(6.0, 6.0)):
    """``(model, states [T, B, 2], readings [T, B, 2])``: a 2-D random walk from ``start`` (process 0.07)
    seen by the range-bearing radar at the origin (range 0.07, bearing 0.05 rad)."""
    start = torch.tensor(start)
    model = StateSpaceModel(GaussianPrior(start, PROCESS_SIGMA), LinearGaussianDynamics(2, PROCESS_SIGMA),
                            RangeBearingObservation(0.07, 0.05))
    x = start + PROCESS_SIGMA * torch.randn(batch, 2, generator=generator)
    xs, zs = [], []
    for t in range(steps):
        if t:
            x = x + PROCESS_SIGMA * torch.randn(batch, 2, generator=generator)
        xs.append(x)
        zs.append(model.observation.sample(x, generator=generator))
    return model, torch.stack(xs), torch.stack(zs)


@pytest.fixture
def random_walk():
    return build_random_walk


@pytest.fixture
def simulate():
    return simulate_random_walk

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


@pytest.fixture(scope="module")
def track_cache_in_tmp(tmp_path_factory):
    """The PNG maps a test module builds are cached in a fresh folder of its own, never in the user's cache
    (a module takes it with ``pytestmark = pytest.mark.usefixtures("track_cache_in_tmp")``)."""
    import envs.tracks as tracks

    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(tracks._cfg()["map"], "cache_dir", str(tmp_path_factory.mktemp("track-cache")))
        yield


@pytest.fixture
def random_walk():
    return build_random_walk


@pytest.fixture
def simulate():
    return simulate_random_walk


# ---- CUDA -------------------------------------------------------------------------------------------
# A test that has a CUDA case takes ``@pytest.mark.parametrize("device", DEVICES)``: the "cpu" case runs the same
# code with device="cpu" passed explicitly; the "cuda" case (marked ``cuda``) runs where a GPU exists and is
# skipped elsewhere. The end of the run says which happened.
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)]
_CUDA_TWINS = pytest.StashKey[dict]()


def pytest_configure(config):
    config.addinivalue_line("markers", "cuda: needs a CUDA device (skipped without one); see DEVICES in conftest.py")


def pytest_collection_modifyitems(config, items):
    """Skip the ``cuda`` tests without a GPU, and pair each with its ``device="cpu"`` twin (same test, same other
    parameters) for the summary."""
    def key(item, device):
        params = getattr(getattr(item, "callspec", None), "params", {})
        return item.module.__name__, item.originalname, device, tuple(
            sorted((k, repr(v)) for k, v in params.items() if k != "device"))

    by_key = {key(item, getattr(getattr(item, "callspec", None), "params", {}).get("device")): item.nodeid
              for item in items}
    twins = {item.nodeid: by_key.get(key(item, "cpu")) for item in items if item.get_closest_marker("cuda")}
    config.stash[_CUDA_TWINS] = twins
    if twins and not torch.cuda.is_available():
        skip = pytest.mark.skip(reason="no CUDA device (its device='cpu' case runs the same code)")
        for item in items:
            if item.nodeid in twins:
                item.add_marker(skip)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    twins = config.stash.get(_CUDA_TWINS, {})
    if not twins:
        return
    outcome = {}
    for name in ("failed", "error", "passed", "skipped"):  # a failure in any phase is the test's outcome
        for report in terminalreporter.stats.get(name, []):
            if getattr(report, "nodeid", None) is not None:
                outcome.setdefault(report.nodeid, name)
    twins = {n: t for n, t in twins.items() if n in outcome}  # those deselected (-k, -m) are not counted
    if not twins:
        return
    if torch.cuda.is_available():
        failed = sum(outcome[n] in ("failed", "error") for n in twins)
        line = f"CUDA: {len(twins)} tests ran on {torch.cuda.get_device_name()} ({failed} failed)"
    else:
        cpu = [outcome.get(t, "not run") if t is not None else "missing" for t in twins.values()]
        line = f"CUDA: no GPU, {len(twins)} CUDA tests skipped; "
        if all(o == "passed" for o in cpu):
            line += f"their code paths ran on device='cpu' ({len(cpu)} cpu cases passed)"
        else:
            counts = {o: cpu.count(o) for o in ("passed", "failed", "error", "skipped", "not run", "missing")}
            line += "their cpu cases: " + ", ".join(f"{n} {o}" for o, n in counts.items() if n)
    terminalreporter.write_line(line)

"""Particle-filter throughput: torchpf against a vectorised NumPy filter, the pfilter package and the
``torch.randn`` floor, all measured in this process (issue 2 "Benchmark"; SPEC "Speed baselines").

Task: B independent 2-D random walks (process sigma 0.07, Cartesian observation sigma 0.05), N = 500
particles, float32. One *particle-update* is one particle propagated, weighted and (when the row's
ESS < N/2) resampled, plus that step's weighted-mean estimate. Every filter uses systematic
resampling triggered by ESS < N/2.

* torchpf: :class:`torchpf.ParticleFilter` at B = 256 and B = 1024 (``--compile`` for torch.compile).
* numpy: the paper's way made fair: NumPy vectorised over ``[B, N, D]`` (log-weights, ESS trigger,
  systematic resampling of the rows that need it through one flat ``searchsorted``).
* pfilter: ``pfilter.ParticleFilter`` (0.2.5) with its systematic resampler, one filter per track in a
  Python loop (the usual per-track way), on a smaller B and reported per particle-update.
* randn floor: ``torch.randn`` normals per second / D: the noise every filter must draw.

Run::

    python -m benchmarks.filter            # the table (~1 minute on 2 cores)
    python -m benchmarks.filter --quick    # a smoke run (seconds)
    python -m benchmarks.filter --device cuda --steps 100
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from torchpf import ParticleFilter
from torchpf.models import GaussianPrior, LinearGaussianDynamics, LinearGaussianObservation, StateSpaceModel

PROCESS_SIGMA = 0.07
OBS_SIGMA = 0.05
STATE_DIM = 2
TARGET_M_PER_S = 80.0  # issue 2: >= 80 M particle-updates/s at B = 1024 on the 2-core machine
TARGET_VS_PFILTER = 50.0
TARGET_VS_FLOOR = 0.5


def simulate(steps: int, batch: int, seed: int = 0) -> np.ndarray:
    """Observations ``[T, B, 2]`` (float32) of ``batch`` random walks."""
    rng = np.random.default_rng(seed)
    x = PROCESS_SIGMA * rng.standard_normal((batch, STATE_DIM))
    obs = np.empty((steps, batch, STATE_DIM), dtype=np.float32)
    for t in range(steps):
        if t:
            x = x + PROCESS_SIGMA * rng.standard_normal((batch, STATE_DIM))
        obs[t] = x + OBS_SIGMA * rng.standard_normal((batch, STATE_DIM))
    return obs


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def _best(times: list[float]) -> float:
    return min(times)


# ----------------------------------------------------------------------------------------------
def bench_torchpf(obs: np.ndarray, n: int, device: str, compile_: bool, repeats: int) -> float:
    """Particle-updates per second of torchpf (step + estimate per step)."""
    model = StateSpaceModel(GaussianPrior(torch.zeros(STATE_DIM), PROCESS_SIGMA),
                            LinearGaussianDynamics(STATE_DIM, PROCESS_SIGMA),
                            LinearGaussianObservation(STATE_DIM, OBS_SIGMA)).to(device)
    pf = ParticleFilter(model, num_particles=n, compile=compile_)
    z = torch.as_tensor(obs, device=device)
    steps, batch = z.shape[0] - 1, z.shape[1]
    gen = torch.Generator(device=device).manual_seed(0)
    times = []
    with torch.no_grad():
        for _ in range(repeats + 1):  # the first pass warms up (allocator, compile)
            state = pf.init((batch,), observation=z[0], generator=gen)
            _sync(device)
            t0 = time.perf_counter()
            for t in range(1, steps + 1):
                state = pf.step(state, z[t], generator=gen)
                estimate = pf.estimate(state)
            _sync(device)
            times.append(time.perf_counter() - t0)
    assert torch.isfinite(estimate).all()
    return batch * n * steps / _best(times[1:])


def _numpy_filter(obs: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """The vectorised NumPy bootstrap filter over ``[B, N, D]``; returns the estimates ``[T, B, D]``."""
    steps, batch, d = obs.shape
    f32 = np.float32
    particles = (PROCESS_SIGMA * rng.standard_normal((batch, n, d), dtype=f32)).astype(f32)
    log_w = np.full((batch, n), -np.log(n), dtype=f32)
    inv_two_var = f32(0.5 / OBS_SIGMA**2)
    row = np.arange(batch)[:, None]
    slots = np.arange(n)
    estimates = np.empty((steps, batch, d), dtype=f32)
    for t in range(steps):
        if t:
            # resample the rows whose ESS fell below N/2 (systematic, one flat searchsorted)
            w = np.exp(log_w)
            need = np.nonzero(1.0 / np.sum(w * w, axis=1) < 0.5 * n)[0]
            if need.size:
                cdf = np.cumsum(w[need].astype(np.float64), axis=1)
                cdf /= cdf[:, -1:]
                cdf[:, -1] = 1.0
                offs = np.arange(need.size)[:, None]
                points = (slots + rng.random((need.size, 1))) / n + offs
                idx = np.searchsorted((cdf + offs).ravel(), points.ravel(), side="right")
                idx = np.minimum(idx.reshape(need.size, n) - offs * n, n - 1)
                particles[need] = particles[need[:, None], idx]
                log_w[need] = -np.log(n)
            particles += PROCESS_SIGMA * rng.standard_normal((batch, n, d), dtype=f32)
        resid = particles - obs[t][:, None, :]
        log_w = log_w - inv_two_var * np.sum(resid * resid, axis=-1)
        m = log_w.max(axis=1, keepdims=True)
        log_w = log_w - (m + np.log(np.sum(np.exp(log_w - m), axis=1, keepdims=True)))
        w = np.exp(log_w)
        estimates[t] = np.einsum("bn,bnd->bd", w, particles)
    del row
    return estimates


def bench_numpy(obs: np.ndarray, n: int, repeats: int) -> float:
    times = []
    for r in range(repeats):
        rng = np.random.default_rng(r)
        t0 = time.perf_counter()
        est = _numpy_filter(obs, n, rng)
        times.append(time.perf_counter() - t0)
    assert np.isfinite(est).all()
    return obs.shape[1] * n * (obs.shape[0] - 1) / _best(times)


def bench_pfilter(obs: np.ndarray, n: int, repeats: int) -> float | None:
    try:
        import pfilter
    except ImportError:
        return None
    steps, batch, d = obs.shape
    times = []
    for r in range(repeats):
        np.random.seed(r)  # noqa: NPY002 (pfilter draws its noise from NumPy's global generator)
        filters = [
            pfilter.ParticleFilter(
                prior_fn=lambda k: PROCESS_SIGMA * np.random.standard_normal((k, d)),  # noqa: NPY002
                observe_fn=lambda x: x,
                n_particles=n,
                noise_fn=lambda x: pfilter.gaussian_noise(x, sigmas=[PROCESS_SIGMA] * d),
                weight_fn=lambda x, y: pfilter.squared_error(x, y, sigma=OBS_SIGMA),
                resample_fn=pfilter.systematic_resample,
                n_eff_threshold=0.5,
            )
            for _ in range(batch)
        ]
        t0 = time.perf_counter()
        for t in range(1, steps):
            for b, f in enumerate(filters):  # the per-track loop is the baseline being measured
                f.update(obs[t, b])
                _ = f.mean_state
        times.append(time.perf_counter() - t0)
    return batch * n * (steps - 1) / _best(times)


def bench_randn_floor(batch: int, n: int, device: str, repeats: int) -> float:
    """2-D particle-updates per second if drawing the process noise were the only cost."""
    gen = torch.Generator(device=device).manual_seed(0)
    out = []
    for _ in range(repeats + 1):
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(20):
            torch.randn((batch, STATE_DIM, n), generator=gen, device=device)
        _sync(device)
        out.append((time.perf_counter() - t0) / 20)
    return batch * n / _best(out[1:])


# ----------------------------------------------------------------------------------------------
def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=50, help="filter steps per timed run (default 50)")
    parser.add_argument("--particles", type=int, default=500)
    parser.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    parser.add_argument("--compile", action="store_true", help="torch.compile the filter (opt-in)")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats; the best is reported")
    parser.add_argument("--pfilter-tracks", type=int, default=16, help="B for the pfilter loop")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (default: torch's own; 1 is steadier on a loaded machine)")
    parser.add_argument("--quick", action="store_true", help="tiny smoke run")
    args = parser.parse_args(argv)
    if args.threads is not None:
        if args.threads <= 0:
            parser.error(f"--threads must be positive, got {args.threads}")
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is available")
    if args.steps <= 0 or args.particles <= 0 or args.repeats <= 0:
        parser.error("--steps, --particles and --repeats must be positive")
    batches = (256, 1024)
    steps, repeats, pf_tracks, numpy_batches = args.steps, args.repeats, args.pfilter_tracks, (256, 1024)
    if args.quick:
        batches, steps, repeats, pf_tracks, numpy_batches = (16, 64), 4, 1, 2, (16,)
    n = args.particles
    print(f"torchpf filter benchmark: N={n}, D={STATE_DIM}, {steps} steps, best of {repeats}, "
          f"device={args.device}, torch threads={torch.get_num_threads()}, compile={args.compile}")
    obs = {b: simulate(steps + 1, b, seed=b) for b in set(batches) | set(numpy_batches) | {pf_tracks}}
    rows = []
    results = {}
    for b in batches:
        t0 = time.perf_counter()
        results[("torchpf", b)] = bench_torchpf(obs[b], n, args.device, args.compile, repeats)
        rows.append((f"torchpf float32 B={b}", results[("torchpf", b)], time.perf_counter() - t0))
    for b in numpy_batches:
        t0 = time.perf_counter()
        results[("numpy", b)] = bench_numpy(obs[b], n, repeats)
        rows.append((f"numpy vectorised B={b}", results[("numpy", b)], time.perf_counter() - t0))
    t0 = time.perf_counter()
    results["pfilter"] = bench_pfilter(obs[pf_tracks], n, max(1, repeats - 1))
    if results["pfilter"] is not None:
        rows.append((f"pfilter loop B={pf_tracks}", results["pfilter"], time.perf_counter() - t0))
    t0 = time.perf_counter()
    results["floor"] = bench_randn_floor(batches[-1], n, args.device, repeats)
    rows.append((f"torch.randn floor B={batches[-1]}", results["floor"], time.perf_counter() - t0))

    top = results[("torchpf", batches[-1])]
    print(f"\n{'implementation':28s} {'M particle-updates/s':>21s} {'torchpf B=' + str(batches[-1]) + ' / this':>20s}")
    for name, rate, _ in rows:
        print(f"{name:28s} {rate / 1e6:21.1f} {top / rate:20.2f}x")
    print("\ntargets (issue 2, 2-core CPU):")
    checks = [(f">= {TARGET_M_PER_S:.0f} M/s at B={batches[-1]}", top / 1e6, TARGET_M_PER_S)]
    if results["pfilter"] is not None:
        checks.append((f">= {TARGET_VS_PFILTER:.0f}x pfilter", top / results["pfilter"], TARGET_VS_PFILTER))
    checks.append((">= half the randn floor", top / results["floor"], TARGET_VS_FLOOR))
    for name, value, target in checks:
        print(f"  {name:28s} {value:10.2f}   {'met' if value >= target else 'NOT met'}")
    print("(timings on a shared machine are noisy; the best of the repeats is reported)")
    return results


if __name__ == "__main__":
    main()

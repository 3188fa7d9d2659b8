"""Particle-filter throughput against its targets and baselines, all measured in this process.

Tasks (N = 500 particles, float32, systematic resampling when ESS < N/2; one *particle-update* is one
particle propagated, weighted and, when its row needs it, resampled, plus that step's weighted mean):

* linear: B independent 2-D random walks (process sigma 0.07), Cartesian readings (sigma 0.05);
* radar: the grid env's own model (``GridNavEnv.state_space_model()``: range-bearing radar, the
  actions' displacements as controls).

Rows: :class:`torchpf.ParticleFilter` at B = 256, 1024 (both tasks) and 65536 (linear); the paper's way,
one :class:`benchmarks.baselines.NumpyParticleFilter` per track in a Python loop; NumPy vectorised over
``[B, N, D]``; the ``pfilter`` package if installed; the ``torch.randn`` floor (the noise every filter
draws). Targets: >= 80 M particle-updates/s (linear) and >= 60 M (radar) at B = 1024; per particle,
B = 65536 no slower than B = 1024. A missed target is followed by its ceiling: the step's parts, each
timed alone, against the time per step the target allows.

Run::

    python -m benchmarks.filter               # the table (about a minute on 2 cores)
    python -m benchmarks.filter --quick       # a smoke run (seconds)
    python -m benchmarks.filter --threads 2 --device cuda
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import torch

from benchmarks.baselines import NumpyParticleFilter
from envs.grid import GridNavEnv
from torchpf import ParticleFilter, resampling
from torchpf.models import GaussianPrior, LinearGaussianDynamics, LinearGaussianObservation, StateSpaceModel

PROCESS_SIGMA = 0.07
OBS_SIGMA = 0.05
STATE_DIM = 2
TARGETS = {"linear": 80.0, "radar": 60.0}  # M particle-updates/s at B = 1024


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def _best_time(fn, repeats: int, device: str, warmup: int = 1) -> float:
    """The best of ``repeats`` timings of ``fn()`` in seconds (after ``warmup`` untimed calls)."""
    for _ in range(warmup):
        fn()
    best = math.inf
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return best


# ----------------------------------------------------------------------------------------------
class Task:
    """A model with simulated observations ``[T, B, 2]`` and controls ``[T, B, 2]`` (or ``None``)."""

    def __init__(self, kind: str, steps: int, batch: int, device: str, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.kind = kind
        if kind == "linear":
            self.model = StateSpaceModel(GaussianPrior(torch.zeros(STATE_DIM), PROCESS_SIGMA),
                                         LinearGaussianDynamics(STATE_DIM, PROCESS_SIGMA),
                                         LinearGaussianObservation(STATE_DIM, OBS_SIGMA))
            controls = None
        else:
            self.model = GridNavEnv(batch_size=[1]).state_space_model()
            actions = torch.randint(self.model.displacements.shape[0], (steps, batch), generator=g)
            controls = self.model.displacements[actions]
        x = self.model.prior.sample((batch,), generator=g)
        obs = []
        for t in range(steps):
            if t:
                x = x + (0.0 if controls is None else controls[t]) + PROCESS_SIGMA * torch.randn(x.shape, generator=g)
            obs.append(self.model.observation.sample(x, generator=g))
        self.model = self.model.to(device)
        self.observations = torch.stack(obs).to(device)
        self.controls = None if controls is None else controls.to(device)
        self.start = self.model.prior.mean.cpu().numpy()

    def numpy_filter(self, n: int, rng: np.random.Generator) -> NumpyParticleFilter:
        obs = self.model.observation
        if self.kind == "linear":
            return NumpyParticleFilter(n, self.start, PROCESS_SIGMA, rng, obs_sigma=OBS_SIGMA)
        sigma = obs.scale().cpu().tolist()
        return NumpyParticleFilter(n, self.start, PROCESS_SIGMA, rng, range_sigma=sigma[0], bearing_sigma=sigma[1],
                                   site=obs.site.cpu().numpy())


def torchpf_rate(task: Task, n: int, device: str, compile_: bool, repeats: int) -> float:
    """Particle-updates per second of ``ParticleFilter.step`` + ``estimate`` over the task's sequence."""
    pf = ParticleFilter(task.model, num_particles=n, compile=compile_)
    z, u = task.observations, task.controls
    steps, batch = z.shape[0] - 1, z.shape[1]

    def run():
        gen = torch.Generator(device=device).manual_seed(0)
        state = pf.init((batch,), observation=z[0], generator=gen)
        for t in range(1, steps + 1):
            state = pf.step(state, z[t], None if u is None else u[t], generator=gen)
            estimate = pf.estimate(state)
        assert torch.isfinite(estimate).all()

    with torch.no_grad():
        return batch * n * steps / _best_time(run, repeats, device)


def numpy_loop_rate(task: Task, n: int, repeats: int) -> float:
    """The paper's way: one NumPy filter per track, a Python loop over tracks."""
    z = task.observations.cpu().double().numpy()
    u = None if task.controls is None else task.controls.cpu().double().numpy()
    steps, batch = z.shape[0] - 1, z.shape[1]

    def run():
        rng = np.random.default_rng(0)
        filters = [task.numpy_filter(n, rng) for _ in range(batch)]
        for b, f in enumerate(filters):
            f.reset(z[0, b])
        zero = np.zeros(2)
        for t in range(1, steps + 1):
            for b, f in enumerate(filters):  # the per-track loop is the baseline being measured
                f.step(zero if u is None else u[t, b], z[t, b])

    return batch * n * steps / _best_time(run, repeats, "cpu", warmup=0)


def numpy_vectorised_rate(task: Task, n: int, repeats: int) -> float:
    """NumPy vectorised over ``[B, N, D]`` (linear task): log-weights, ESS trigger, systematic resampling
    of the rows that need it through one flat ``searchsorted``."""
    obs = task.observations.cpu().numpy()
    steps, batch, d = obs.shape
    f32 = np.float32
    inv_two_var = f32(0.5 / OBS_SIGMA**2)
    slots = np.arange(n)

    def run():
        rng = np.random.default_rng(0)
        particles = (PROCESS_SIGMA * rng.standard_normal((batch, n, d), dtype=f32)).astype(f32)
        log_w = np.full((batch, n), -np.log(n), dtype=f32)
        for t in range(steps):
            if t:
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
            np.einsum("bn,bnd->bd", np.exp(log_w), particles)

    return batch * n * (steps - 1) / _best_time(run, repeats, "cpu", warmup=0)


def pfilter_rate(task: Task, n: int, repeats: int) -> float | None:
    """``pfilter.ParticleFilter`` (0.2.5), one per track in a Python loop (linear task), if installed."""
    try:
        import pfilter
    except ImportError:
        return None
    obs = task.observations.cpu().numpy()
    steps, batch, d = obs.shape

    def run():
        np.random.seed(0)  # noqa: NPY002 (pfilter draws its noise from NumPy's global generator)
        filters = [pfilter.ParticleFilter(
            prior_fn=lambda k: PROCESS_SIGMA * np.random.standard_normal((k, d)),  # noqa: NPY002
            observe_fn=lambda x: x, n_particles=n,
            noise_fn=lambda x: pfilter.gaussian_noise(x, sigmas=[PROCESS_SIGMA] * d),
            weight_fn=lambda x, y: pfilter.squared_error(x, y, sigma=OBS_SIGMA),
            resample_fn=pfilter.systematic_resample, n_eff_threshold=0.5) for _ in range(batch)]
        for t in range(1, steps):
            for b, f in enumerate(filters):
                f.update(obs[t, b])
                _ = f.mean_state

    return batch * n * (steps - 1) / _best_time(run, max(1, repeats - 1), "cpu", warmup=0)


def randn_floor_rate(batch: int, n: int, device: str, repeats: int) -> float:
    """2-D particle-updates per second if drawing the process noise were the only cost."""
    gen = torch.Generator(device=device).manual_seed(0)
    return batch * n / _best_time(lambda: torch.randn((batch, STATE_DIM, n), generator=gen, device=device),
                                  repeats * 5, device)


# ----------------------------------------------------------------------------------------------
def step_parts(task: Task, n: int, device: str, repeats: int) -> dict[str, float]:
    """Seconds of each part of one step at the task's batch, every row resampled, each timed alone."""
    pf = ParticleFilter(task.model, num_particles=n)
    z, u = task.observations, task.controls
    batch = z.shape[1]
    gen = torch.Generator(device=device).manual_seed(0)
    with torch.no_grad():
        state = pf.init((batch,), observation=z[0], generator=gen)
        state = pf.step(state, z[1], None if u is None else u[1], generator=gen)
        control = None if u is None else u[2]
        scheme = resampling.get_from_weights(pf.resampling)
        ancestors = scheme(state.weights, gen)
        cloud = state.particles.transpose(-1, -2)
        moved = task.model.propagate(state.particles, control, generator=gen)
        ll = task.model.log_likelihood(z[2], moved)

        def weigh():
            lw = state.log_weights + ll
            lw = lw - torch.logsumexp(lw, -1, keepdim=True)
            w = resampling.linear_weights(lw)
            resampling.ess_from_weights(w)
            (w.unsqueeze(-2) @ moved).squeeze(-2) / w.sum(-1, keepdim=True)

        def t(fn):
            return _best_time(fn, repeats * 3, device)

        return {
            "noise (torch.randn)": t(lambda: torch.randn((batch, STATE_DIM, n), generator=gen, device=device)),
            "rest of the prediction": max(0.0, t(lambda: task.model.propagate(state.particles, control, generator=gen))
                                          - t(lambda: torch.randn((batch, STATE_DIM, n), generator=gen,
                                                                  device=device))),
            "resampling: ancestors": t(lambda: scheme(state.weights, gen)),
            "resampling: gather": t(lambda: cloud.gather(-1, ancestors.unsqueeze(-2).expand_as(cloud))),
            "likelihood (the model's)": t(lambda: task.model.log_likelihood(z[2], moved)),
            "normalise, ESS, estimate": t(weigh),
        }


def print_ceiling(name: str, rate: float, target: float, parts: dict[str, float], batch: int, n: int) -> None:
    budget = batch * n / (target * 1e6)
    total = sum(parts.values())
    print(f"  ceiling of '{name}': {target:.0f} M/s at B={batch} allows {budget * 1e3:.2f} ms per step; "
          f"measured {batch * n / rate * 1e3:.2f} ms. Its parts, each timed alone:")
    for part, seconds in parts.items():
        print(f"    {part:28s} {seconds * 1e3:7.2f} ms")
    print(f"    {'sum of the parts':28s} {total * 1e3:7.2f} ms -> at most {batch * n / total / 1e6:.1f} M/s "
          f"without removing work (the noise alone: {batch * n / parts['noise (torch.randn)'] / 1e6:.0f} M/s)")


def first_touch_cost(batch: int, n: int, device: str) -> tuple[float, float]:
    """Seconds to write a fresh state's tensors (``[B, N, D + 2]`` float32) into new memory, and into
    memory already mapped: the difference is the page faults every step's fresh state pays."""
    numel = batch * n * (STATE_DIM + 2)
    keep = torch.empty(numel, device=device)

    def fresh():
        torch.empty(numel, device=device).fill_(1.0)

    return _best_time(fresh, 3, device), _best_time(lambda: keep.fill_(1.0), 3, device)


# ----------------------------------------------------------------------------------------------
def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=30, help="filter steps per timed run (default 30)")
    parser.add_argument("--particles", type=int, default=500)
    parser.add_argument("--big-batch", type=int, default=65536, help="the large batch of the scaling target")
    parser.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    parser.add_argument("--compile", action="store_true", help="torch.compile the filter's weighting (opt-in)")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats; the best is reported")
    parser.add_argument("--loop-tracks", type=int, default=16, help="tracks of the per-track loop baselines")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (default: torch's own, which OMP_NUM_THREADS sets)")
    parser.add_argument("--quick", action="store_true", help="tiny smoke run")
    args = parser.parse_args(argv)
    if args.threads is not None:
        if args.threads <= 0:
            parser.error(f"--threads must be positive, got {args.threads}")
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is available")
    if min(args.steps, args.particles, args.repeats, args.loop_tracks, args.big_batch) <= 0:
        parser.error("--steps, --particles, --repeats, --loop-tracks and --big-batch must be positive")
    n, steps, repeats, loop_tracks, big = args.particles, args.steps, args.repeats, args.loop_tracks, args.big_batch
    batches, big_steps = (256, 1024), 3
    if args.quick:
        batches, steps, repeats, loop_tracks, big, big_steps = (16, 64), 4, 1, 2, 256, 2
    ref = batches[-1]
    load = os.getloadavg()
    print(f"torchpf filter benchmark: N={n}, D={STATE_DIM}, {steps} steps, best of {repeats}, device={args.device}, "
          f"torch threads={torch.get_num_threads()}, compile={args.compile}, load average {load[0]:.2f}")

    rates, rows = {}, []
    for kind in ("linear", "radar"):
        for b in batches:
            rates[kind, b] = torchpf_rate(Task(kind, steps + 1, b, args.device), n, args.device, args.compile, repeats)
            rows.append((f"torchpf {kind} B={b}", rates[kind, b]))
        rates[kind, "loop"] = numpy_loop_rate(Task(kind, steps + 1, loop_tracks, "cpu"), n, repeats)
        rows.append((f"NumPy, one filter per track ({kind})", rates[kind, "loop"]))
    rates["big"] = torchpf_rate(Task("linear", big_steps + 1, big, args.device), n, args.device, args.compile, 1)
    rows.append((f"torchpf linear B={big}", rates["big"]))
    rates["vectorised"] = numpy_vectorised_rate(Task("linear", steps + 1, ref, "cpu"), n, repeats)
    rows.append((f"NumPy vectorised [B, N, D] B={ref}", rates["vectorised"]))
    pfilter = pfilter_rate(Task("linear", steps + 1, loop_tracks, "cpu"), n, repeats)
    if pfilter is not None:
        rows.append((f"pfilter, one per track B={loop_tracks}", pfilter))
    rates["floor"] = randn_floor_rate(ref, n, args.device, repeats)
    rows.append((f"torch.randn floor B={ref}", rates["floor"]))

    top = rates["linear", ref]
    print(f"\n{'implementation':40s} {'M particle-updates/s':>21s} {f'torchpf linear B={ref} / this':>29s}")
    for name, rate in rows:
        print(f"{name:40s} {rate / 1e6:21.1f} {top / rate:28.2f}x")

    print("\ntargets (each beside its baseline, the paper's way: one NumPy filter per track, measured above):")
    missed = []
    for kind, target in TARGETS.items():
        rate, base = rates[kind, ref] / 1e6, rates[kind, "loop"] / 1e6
        met = rate >= target
        print(f"  {kind} B={ref}: {rate:6.1f} M/s, target >= {target:.0f}: {'met' if met else 'NOT met'} "
              f"(NumPy per track {base:.1f} M/s, {rate / base:.1f}x)")
        if not met:
            missed.append(kind)
    scale = rates["big"] / rates["linear", ref]
    print(f"  per particle at B={big} vs B={ref}: {scale:.2f}, target >= 1.00: {'met' if scale >= 1.0 else 'NOT met'} "
          f"({rates['big'] / 1e6:.1f} against {rates['linear', ref] / 1e6:.1f} M/s)")

    for kind in missed:
        parts = step_parts(Task(kind, 4, ref, args.device), n, args.device, repeats)
        print_ceiling(f"{kind} B={ref}", rates[kind, ref], TARGETS[kind], parts, ref, n)
    if scale < 1.0:
        fresh, mapped = first_touch_cost(big, n, args.device)
        per_step = big * n / rates["big"]
        print(f"  ceiling of the scaling target: a step at B={big} returns a new state of "
              f"{big * n * 16 / 2**20:.0f} MiB (particles, log-weights, weights); writing it into fresh memory takes "
              f"{fresh * 1e3:.0f} ms against {mapped * 1e3:.0f} ms into memory already mapped: "
              f"{(fresh - mapped) * 1e3:.0f} ms of page faults per step, {(fresh - mapped) / per_step:.0%} of the "
              f"{per_step * 1e3:.0f} ms step")
    load = os.getloadavg()
    print(f"(load average at the end {load[0]:.2f}; timings on a shared machine are noisy: the best repeat is "
          "reported)")
    return rates


if __name__ == "__main__":
    main()

"""Grid env throughput: alone, with the particle-filter transform, with the Kalman transform, against
the paper's way (one NumPy filter per env, a Python loop over envs), all in one process.

    python -m benchmarks.env [--batch 1024] [--particles 500] [--steps 100] [--loop-envs 8] [--device cpu]

Printed: env-steps/s for each, the transform's cost over a bare ``ParticleFilter.step`` of the same
shape (target: at most 1.1x), and the per-env-step speed-up over the NumPy loop (target: >= 50x; when
missed, the ceiling that batching alone allows).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch
from torchrl.envs import TransformedEnv

from benchmarks.baselines import NumpyParticleFilter
from envs.grid import GridNavEnv
from torchpf import KalmanFilterTransform, ParticleFilter, ParticleFilterTransform

TARGET_OVERHEAD = 1.10  # the transform's cost over the env alone, in bare filter steps
TARGET_SPEEDUP = 50.0  # against the NumPy per-env loop, per env-step


def _time(fn, steps: int, warmup: int = 5) -> float:
    """Seconds per call of ``fn`` (after ``warmup`` calls)."""
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    return (time.perf_counter() - t0) / steps


def torchrl_step_time(env, steps: int) -> float:
    gen = torch.Generator().manual_seed(0)
    n_act = env.action_spec.space.n
    state = {"td": env.reset()}

    def one():
        td = state["td"]
        td.set("action", torch.randint(n_act, td.batch_size, generator=gen, device=env.device))
        _, state["td"] = env.step_and_maybe_reset(td)

    return _time(one, steps)


def bare_filter_step_time(env: GridNavEnv, num_particles: int, steps: int) -> float:
    """A ``ParticleFilter.step`` + estimate of the env's model, with no TorchRL around it, on readings of
    a simulated random walk under the same dynamics and sensor (no domain walls, no resets)."""
    model = env.state_space_model()
    pf = ParticleFilter(model, num_particles=num_particles)
    gen = torch.Generator(device=env.device).manual_seed(0)
    B = env.batch_size
    truth = model.prior.sample(B, generator=gen)
    state = {"s": pf.init(B, observation=model.observation.sample(truth, generator=gen), generator=gen),
             "x": truth}

    def one():
        action = torch.randint(env.num_actions, B, generator=gen, device=env.device)
        control = model.displacements[action]
        state["x"] = model.dynamics.sample(state["x"], control, generator=gen)
        z = model.observation.sample(state["x"], generator=gen)
        state["s"] = pf.step(state["s"], z, control, generator=gen)
        pf.estimate(state["s"])

    return _time(one, steps)


class NumpyLoopGrid:
    """The paper's way: one env and one NumPy particle filter per episode, a Python loop over envs.

    Each filter is :class:`benchmarks.baselines.NumpyParticleFilter` (vectorised over its particles, the
    fair version of the paper's code) on the radar model.
    """

    def __init__(self, env: GridNavEnv, num_envs: int, num_particles: int, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.num_envs = num_envs
        self.disp = env.displacements.cpu().numpy().astype(np.float64)
        self.start = env.start.cpu().numpy().astype(np.float64)
        self.sp, self.sr, self.sb = env.process_sigma, env.range_sigma, env.bearing_sigma
        self.site = env.radar_site.cpu().numpy().astype(np.float64)
        self.lo, self.hi = env.lo, env.hi
        self.filters = [NumpyParticleFilter(num_particles, self.start, self.sp, self.rng, range_sigma=self.sr,
                                            bearing_sigma=self.sb, site=self.site) for _ in range(num_envs)]
        self.pos = [self._start(b) for b in range(num_envs)]

    def _reading(self, pos: np.ndarray) -> np.ndarray:
        d = pos - self.site
        return np.array([np.hypot(*d) + self.sr * self.rng.standard_normal(),
                         math.atan2(d[1], d[0]) + self.sb * self.rng.standard_normal()])

    def _start(self, b: int) -> np.ndarray:
        pos = self.start + self.sp * self.rng.standard_normal(2)
        self.filters[b].reset(self._reading(pos))
        return pos

    def step(self) -> None:
        for b in range(self.num_envs):
            a = int(self.rng.integers(len(self.disp)))
            pos = self.pos[b] + self.disp[a] + self.sp * self.rng.standard_normal(2)
            self.filters[b].step(self.disp[a], self._reading(pos))
            outside = np.any(pos < self.lo) or np.any(pos > self.hi)
            self.pos[b] = self._start(b) if outside else pos  # episode over: restart env and filter


def numpy_seconds_per_particle(loop: NumpyLoopGrid, num_particles: int, reps: int = 10) -> float:
    """Seconds per particle of one NumPy filter step with ``num_particles`` particles (overhead amortised)."""
    f = NumpyParticleFilter(num_particles, loop.start, loop.sp, loop.rng, range_sigma=loop.sr,
                            bearing_sigma=loop.sb, site=loop.site)
    z = loop._reading(loop.start)
    f.reset(z)
    t0 = time.perf_counter()
    for _ in range(reps):
        f.step(np.zeros(2), z)
    return (time.perf_counter() - t0) / reps / num_particles


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=1024, help="parallel envs B for the batched runs")
    ap.add_argument("--particles", type=int, default=500, help="particles per env")
    ap.add_argument("--steps", type=int, default=100, help="timed steps per batched measurement")
    ap.add_argument("--loop-envs", type=int, default=8, help="envs in the NumPy per-env loop baseline")
    ap.add_argument("--loop-steps", type=int, default=20, help="timed steps of the NumPy loop")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    if min(args.batch, args.particles, args.steps, args.loop_envs, args.loop_steps) <= 0:
        raise SystemExit("--batch, --particles, --steps, --loop-envs and --loop-steps must be positive")

    B, N = args.batch, args.particles
    base = GridNavEnv(batch_size=[B], device=args.device, seed=0)
    t_env = torchrl_step_time(base, args.steps)
    t_pf = torchrl_step_time(TransformedEnv(GridNavEnv(batch_size=[B], device=args.device, seed=0),
                                            ParticleFilterTransform(num_particles=N, seed=0)), args.steps)
    t_kf = torchrl_step_time(TransformedEnv(GridNavEnv(batch_size=[B], device=args.device, seed=0),
                                            KalmanFilterTransform()), args.steps)
    t_filter = bare_filter_step_time(GridNavEnv(batch_size=[B], device=args.device, seed=0), N, args.steps)
    loop = NumpyLoopGrid(base, args.loop_envs, N)
    t_loop = _time(loop.step, args.loop_steps, warmup=2) / args.loop_envs  # seconds per env-step

    rows = [("grid env alone", B / t_env), (f"+ ParticleFilterTransform(N={N})", B / t_pf),
            ("+ KalmanFilterTransform (EKF, radar)", B / t_kf),
            (f"NumPy loop, one PF per env (N={N}, {args.loop_envs} envs)", 1.0 / t_loop)]
    print(f"grid env, radar model, B={B}, device={args.device}, torch threads={torch.get_num_threads()}")
    print(f"{'configuration':58s} {'env-steps/s':>14s}")
    for name, rate in rows:
        print(f"{name:58s} {rate:14,.0f}")
    overhead = (t_pf - t_env) / t_filter
    speedup = (B / t_pf) / (1.0 / t_loop)
    print(f"\nbare ParticleFilter.step + estimate at B={B}, N={N}: {t_filter * 1e3:.2f} ms "
          f"({B * N / t_filter / 1e6:.1f} M particle-updates/s)")
    print(f"PF transform cost over the env alone: {(t_pf - t_env) * 1e3:.2f} ms/step = {overhead:.2f}x the bare "
          f"filter step, target <= {TARGET_OVERHEAD:.2f}: {'met' if overhead <= TARGET_OVERHEAD else 'NOT met'}")
    print(f"PF transform vs the NumPy per-env loop, per env-step: {speedup:.0f}x, target >= {TARGET_SPEEDUP:.0f}x: "
          f"{'met' if speedup >= TARGET_SPEEDUP else 'NOT met'}")
    if speedup < TARGET_SPEEDUP:
        per_particle = numpy_seconds_per_particle(loop, 256 * N)
        ceiling = t_loop / (N * per_particle)
        print(f"  ceiling: the loop takes {t_loop * 1e6:.0f} us per env-step, of which NumPy's own arithmetic is "
              f"{per_particle * 1e9:.1f} ns/particle x {N} = {N * per_particle * 1e6:.0f} us (timed at {256 * N} "
              f"particles, where call overhead vanishes): batching alone can win at most {ceiling:.1f}x; the rest "
              f"must come from torch being faster per particle (here {t_pf / (B * N) * 1e9:.1f} ns/particle-step)")
    return {"env": B / t_env, "pf": B / t_pf, "kf": B / t_kf, "loop": 1.0 / t_loop, "overhead": overhead,
            "speedup": speedup}


if __name__ == "__main__":
    main()

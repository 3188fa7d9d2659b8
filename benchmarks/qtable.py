"""Speed of the batched Q-learning trainer against the paper's way, and the paper's run against its target.

    python -m benchmarks.qtable                       # pf and none, radar model, 500 particles; then the paper run
    python -m benchmarks.qtable --filters pf --batched-episodes 5000 --sequential-episodes 40 --no-paper

The batched side is :func:`trainers.qtable.main` itself (``num_envs`` episodes at once, the TorchRL env
with the filter transform). The baseline is the paper's loop made fair: one episode at a time, one env
in NumPy, one NumPy particle filter vectorised over its particles (no Python loop over particles), the
same Q-table update one transition at a time. Both run with epsilon fixed at 1 (the start of a run:
random actions), so their episodes have the same length distribution and episodes/s compare directly.

Besides the ratio it prints the ceiling batching can reach with the same arithmetic: the baseline's
time per step divided by the time NumPy spends per particle on the same filter step at a large particle
count (where call overhead vanishes) times the particle count. A ratio above that ceiling would need
faster arithmetic, not more batching (a 50x target may lie above it).

Last, the paper's run itself (``python -m trainers.qtable --filter F`` with its defaults: 30 000 episodes)
for each arm: its training seconds (``train_time_s``) against the target of at most 12 s per arm; for a missed
target, its ceiling: the particle updates the run made against the filter's throughput in this run.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time

import numpy as np

from benchmarks.baselines import NumpyParticleFilter
from envs.grid import GridNavEnv
from trainers import qtable

PAPER_TARGET_S = 12.0  # seconds of training per arm of the paper's run


class NumpyGrid:
    """One grid env in NumPy, the same rules as :class:`envs.grid.GridNavEnv` (radar model)."""

    def __init__(self, env: GridNavEnv, rng: np.random.Generator):
        self.rng = rng
        self.start = env.start.numpy().astype(np.float64)
        self.disp = env.displacements.numpy().astype(np.float64)
        self.nodes = env.nodes.numpy().astype(np.float64)
        self.half = env.target_size / 2
        self.lo, self.hi = env.lo, env.hi
        self.r = env.rewards
        self.idle_steps, self.max_steps = env.idle_steps, env.max_steps
        self.sp, self.sr, self.sb = env.process_sigma, env.range_sigma, env.bearing_sigma

    def observe(self):
        rng = self.rng
        rb = np.array([math.hypot(*self.pos) + self.sr * rng.standard_normal(),
                       math.atan2(self.pos[1], self.pos[0]) + self.sb * rng.standard_normal()])
        return rb, rb[0] * np.array([math.cos(rb[1]), math.sin(rb[1])])

    def reset(self):
        self.pos = self.start + self.sp * self.rng.standard_normal(2)
        self.target, self.idle, self.steps = 0, 0, 0
        return self.observe()

    def step(self, a: int):
        r, last = self.r, len(self.nodes) - 1
        pos = self.pos + self.disp[a] + self.sp * self.rng.standard_normal(2)
        self.steps += 1
        outside = bool((pos < self.lo).any() or (pos > self.hi).any())
        final = not outside and bool((np.abs(pos - self.nodes[last]) <= self.half).all())
        hit = not outside and not final and bool((np.abs(pos - self.nodes[self.target]) <= self.half).all())
        self.target = min(self.target + 1, last) if hit else self.target
        self.idle = 0 if hit else self.idle + 1
        idle_pen = self.idle >= self.idle_steps and not outside and not final
        self.idle = 0 if idle_pen else self.idle
        reward = 0.0
        if hit:
            reward = r["hit_numerator"] / (np.linalg.norm(pos - self.nodes[self.target]) + r["hit_offset"])
        if idle_pen:
            reward = r["idle_factor"] * np.linalg.norm(pos - self.nodes[last])
        if final:
            reward = r["final"]
        if outside:
            reward = r["out_of_domain"]
        self.pos = pos
        terminated = outside or final
        return reward, terminated, (not terminated) and self.steps >= self.max_steps


def sequential(cfg: dict, episodes: int, use_pf: bool, seed: int = 0) -> tuple[float, int]:
    """The paper's way: ``episodes`` episodes one at a time; returns (seconds, env steps)."""
    rng = np.random.default_rng(seed)
    env = NumpyGrid(GridNavEnv(batch_size=[1], **cfg["env"]), rng)
    pf = NumpyParticleFilter(cfg["num_particles"], env.start, env.sp, rng, range_sigma=env.sr, bearing_sigma=env.sb)
    g, lo, hi = cfg["grid_points"], env.lo, env.hi
    q = np.zeros((g, g, len(env.disp)))
    alpha, gamma, steps = cfg["alpha"], cfg["gamma"], 0

    def cell(x):
        c = np.clip(np.round((x - lo) * (g - 1) / (hi - lo)).astype(int), 0, g - 1)
        return c[0], c[1]

    t0 = time.perf_counter()
    for _ in range(episodes):
        radar, naive = env.reset()
        s = cell(pf.reset(radar) if use_pf else naive)
        while True:
            a = int(rng.integers(len(env.disp))) if rng.random() < cfg["epsilon_start"] else int(q[s].argmax())
            r, term, trunc = env.step(a)
            radar, naive = env.observe()
            s2 = cell(pf.step(env.disp[a], radar) if use_pf else naive)
            q[s][a] += alpha * (r + (0.0 if term else gamma * q[s2].max()) - q[s][a])
            s, steps = s2, steps + 1
            if term or trunc:
                break
    return time.perf_counter() - t0, steps


def per_particle_cost(n_big: int, cfg: dict) -> float:
    """Seconds per particle of one NumPy filter step at ``n_big`` particles (call overhead amortised)."""
    rng = np.random.default_rng(1)
    env = NumpyGrid(GridNavEnv(batch_size=[1], **cfg["env"]), rng)
    env.reset()
    pf = NumpyParticleFilter(n_big, env.start, env.sp, rng, range_sigma=env.sr, bearing_sigma=env.sb)
    radar, _ = env.observe()
    pf.reset(radar)
    t0, reps = time.perf_counter(), 20
    for _ in range(reps):
        pf.step(env.disp[0] * 0, radar)
    return (time.perf_counter() - t0) / reps / n_big


def main(argv=None):
    d = qtable.training_defaults()
    p = argparse.ArgumentParser(prog="python -m benchmarks.qtable", description=__doc__.split("\n\n")[0])
    p.add_argument("--filters", nargs="+", choices=("none", "pf"), default=["pf", "none"])
    p.add_argument("--batched-episodes", type=int, default=3000, help="episodes of the batched trainer")
    p.add_argument("--sequential-episodes", type=int, default=30, help="episodes of the sequential baseline")
    p.add_argument("--num-envs", type=int, default=d["num_envs"])
    p.add_argument("--num-particles", type=int, default=d["num_particles"])
    p.add_argument("--threads", type=int, default=d["threads"])
    p.add_argument("--no-paper", dest="paper", action="store_false", help="skip the paper's run of each arm")
    args = p.parse_args(argv)
    print(f"grid Q-learning, radar model, {args.num_particles} particles, epsilon fixed at 1 (random actions); "
          f"batched: {args.batched_episodes} episodes x {args.num_envs} envs at once; sequential NumPy: "
          f"{args.sequential_episodes} episodes")
    for flt in args.filters:
        cfg = {**d, "filter": flt, "episodes": args.batched_episodes, "num_envs": args.num_envs,
               "num_particles": args.num_particles, "epsilon_start": 1.0, "epsilon_end": 1.0, "eval_episodes": 10,
               "threads": args.threads, "checkpoint_every": 10**9}
        with tempfile.TemporaryDirectory() as tmp:
            m = qtable.main(["--filter", flt, "--episodes", str(args.batched_episodes), "--num-envs",
                             str(args.num_envs), "--num-particles", str(args.num_particles), "--epsilon-start", "1",
                             "--epsilon-end", "1",
                             "--eval-episodes", "10", "--threads", str(args.threads), "--checkpoint-every", str(10**9),
                             "--no-figures", "--quiet", "--out", tmp])
        b_eps, b_sps = m["episodes_per_s"], m["env_steps_per_s"]
        secs, steps = sequential(cfg, args.sequential_episodes, flt == "pf")
        s_eps, s_sps = args.sequential_episodes / secs, steps / secs
        line = (f"{flt:>4}: batched {b_eps:8.0f} ep/s ({b_sps:9.0f} env-steps/s) | sequential {s_eps:7.1f} ep/s "
                f"({s_sps:7.0f} env-steps/s) | ratio {b_eps / s_eps:6.1f}x episodes/s, {b_sps / s_sps:6.1f}x steps/s")
        if flt == "pf":
            c = per_particle_cost(args.num_particles * 256, cfg)
            ceiling = (1.0 / s_sps) / (args.num_particles * c)
            line += (f"\n      ceiling: sequential {1e6 / s_sps:.0f} us/step vs NumPy's own arithmetic "
                     f"{1e9 * c:.1f} ns/particle x {args.num_particles} = {1e6 * args.num_particles * c:.0f} us "
                     f"-> at most {ceiling:.1f}x from batching alone; batched torch reaches "
                     f"{1e9 / (b_sps * args.num_particles):.1f} ns/particle-step "
                     f"({b_sps * args.num_particles / 1e6:.1f} M particle-updates/s)")
        print(line, flush=True)
    if args.paper:
        paper_runs(args.threads)


def paper_runs(threads: int) -> None:
    """The paper's run of each arm (the trainer's defaults): training seconds against the target."""
    print(f"\nthe paper's run (python -m trainers.qtable --filter F, defaults), --threads {threads}: training "
          f"seconds per arm, target <= {PAPER_TARGET_S:g} s")
    for flt in ("none", "kf", "pf"):
        with tempfile.TemporaryDirectory() as tmp:
            m = qtable.main(["--filter", flt, "--threads", str(threads), "--no-figures", "--quiet", "--out", tmp])
        t = m["train_time_s"]
        line = (f"{flt:>4}: {t:6.1f} s of training (CPU {m['train_cpu_time_s']:6.1f} s), greedy success "
                f"{100 * m['eval']['success_rate']:.2f} %   target <= {PAPER_TARGET_S:g} s: "
                f"{'met' if t <= PAPER_TARGET_S else 'NOT met'}")
        if flt == "pf" and t > PAPER_TARGET_S:
            n = qtable.training_defaults()["num_particles"]
            updates = m["env_steps"] * n
            line += (f"\n      ceiling: {m['env_steps']:,} env-steps x {n} particles = {updates / 1e6:.0f} M particle "
                     f"updates; {PAPER_TARGET_S:g} s needs {updates / PAPER_TARGET_S / 1e6:.0f} M/s, this run made "
                     f"{updates / t / 1e6:.0f} M/s (filter and env together)")
        print(line, flush=True)


if __name__ == "__main__":
    main()

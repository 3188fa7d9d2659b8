"""Seconds per NEAT generation: the batched evaluator of trainers/neat.py against neat-python's own
per-genome ``FeedForwardNetwork.activate`` driving one car at a time.

Both sides evaluate the SAME genomes on the same track and physics (``envs.car.CarEnv``, 500 steps at
most, the paper's 5 radars): the baseline steps a batch-1 ``CarEnv`` once per genome, as a user
replacing the tutorial's loop would; ours runs the whole population in one ``CarEnv`` of batch
``P * K``. The genomes come from a few evolved generations (so cars drive for a while instead of
crashing at once); mean episode length is printed next to the times. Then a population of 1000.

The paper's run itself (``--parts paper``): its evolution time after start-up (the trainer's ``wall_s``) with
the per-radar filter (target: at most 6 s) and the pose filter (``--pf-model pose``, target: at most 20 s),
beside the same run without a filter; a missed target prints its ceiling: the run's batched env steps (its history's
``env_steps``) and the time per step the target allows.

Last, many seeds in one batch: the paper's NEAT run (``--filter pf --generations 20 --episodes-per-genome 1
--angle-noise 20 --distance-noise 50``) for one seed and for ten seeds side by side (``--seeds 1 ... 10``),
each a fresh ``python -m trainers.neat`` process with one thread; target: ten seeds in at most 3x the wall
time of one. The machine's load average is printed beside it (other jobs on the cores slow both runs).

    python -m benchmarks.neat                 # default, about 2 minutes on 2 cores, then the seeds part
    python -m benchmarks.neat --filter pf     # with the per-radar particle filter on both sides
    python -m benchmarks.neat --parts paper   # the paper run with each filter model (minutes with the pose filter)
    python -m benchmarks.neat --parts seeds   # only the seeds part (the paper run: minutes)
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import neat
import torch
from torchrl.envs.utils import step_mdp

import configs
from envs.car_arms import car_env
from trainers import neat_batch as nb
from trainers.neat_state import load_config

PAPER_RUN = ["--filter", "pf", "--generations", "20", "--episodes-per-genome", "1", "--angle-noise", "20",
             "--distance-noise", "50"]
SEEDS_TARGET = 3.0  # ten seeds side by side in at most this many times the wall time of one
PAPER_TARGETS = {"radar": 6.0, "pose": 20.0}  # seconds of evolution of the paper run, per filter model


def arm_env(arm, noise, max_steps):
    """The evaluator's factory of ``arm``'s env at ``noise`` (deg, px), for any batch of cars."""
    return functools.partial(car_env, arm, angle_noise=noise[0], distance_noise=noise[1], max_steps=max_steps)


def baseline_generation(genomes, config, filter_name, noise, max_steps, seed) -> tuple[float, torch.Tensor]:
    """neat-python's way: one genome at a time, ``activate`` per step, a batch-1 env."""
    scale = configs.load("car")["radar"]["input_scale"]
    env = car_env(filter_name, 1, angle_noise=noise[0], distance_noise=noise[1], max_steps=max_steps)
    returns = torch.zeros(len(genomes), dtype=torch.float64)
    lengths = torch.zeros(len(genomes), dtype=torch.long)
    start = time.perf_counter()
    for p, (_, genome) in enumerate(genomes):
        net = neat.nn.FeedForwardNetwork.create(genome, config)
        nb.seed_env(env, seed + p)
        td = env.reset()
        for _ in range(max_steps):
            outputs = net.activate((td["observation"][0] / scale).tolist())
            action = max(range(len(outputs)), key=outputs.__getitem__)
            td["action"] = torch.tensor([action]).reshape(env.action_spec.shape)
            td = env.step(td)
            returns[p] += float(td["next", "reward"])
            lengths[p] += 1
            if bool(td["next", "done"]):
                break
            td = step_mdp(td)
    return time.perf_counter() - start, returns, lengths


def step_seconds(batch, filter_name, noise, max_steps, steps=100) -> float:
    """Seconds per ``env.step`` + ``step_mdp`` of a batch-``batch`` env (random actions)."""
    env = car_env(filter_name, batch, angle_noise=noise[0], distance_noise=noise[1], max_steps=max_steps)
    nb.seed_env(env, 0)
    td = env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        td["action"] = torch.randint(0, 4, env.action_spec.shape)
        td = step_mdp(env.step(td))
    return (time.perf_counter() - start) / steps


def batched_generation(genomes, config, filter_name, noise, episodes, max_steps, seed, dtype=torch.float64):
    scale = configs.load("car")["radar"]["input_scale"]
    evaluator = nb.Evaluator(arm_env(filter_name, noise, max_steps), episodes, max_steps, scale, dtype=dtype)
    evaluator.env(len(genomes) * episodes)  # build the env outside the timing (done once per run)
    start = time.perf_counter()
    [(returns, _)] = evaluator.returns([[g for _, g in genomes]], config, [seed])
    return time.perf_counter() - start, returns


def evolved_population(pop_size, generations, filter_name, noise, max_steps, seed):
    config = load_config()
    config.pop_size = pop_size
    torch.manual_seed(seed)
    population = neat.Population(config, seed=seed)
    scale = configs.load("car")["radar"]["input_scale"]
    evaluator = nb.Evaluator(arm_env(filter_name, noise, max_steps), 1, max_steps, scale)

    def fitness(genomes, config):
        [(returns, _)] = evaluator.returns([[g for _, g in genomes]], config, [int(torch.randint(2**31 - 1, ()))])
        for (_, genome), r in zip(genomes, returns.mean(1).tolist()):
            genome.fitness = r

    if generations:
        population.run(fitness, generations)
    return list(population.population.items()), config


def timed_run(flags: list[str], out: Path) -> dict:
    """``python -m trainers.neat`` in a fresh process with one thread: its wall and CPU seconds, and the
    evolution's own wall time (``wall_s`` of its metrics, the same for every seed of a run side by side)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "trainers.neat", *PAPER_RUN, *flags, "--threads", "1", "--quiet",
                    "--out", str(out)], check=True, env=os.environ | {"OMP_NUM_THREADS": "1"},
                   cwd=Path(__file__).resolve().parents[1])
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    metrics = [json.loads(p.read_text()) for p in sorted(out.rglob("metrics.json"))]
    history = json.loads(sorted(out.rglob("history.json"))[0].read_text())
    return {"wall": wall, "cpu": after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime,
            "evolution": metrics[0]["wall_s"], "runs": len(metrics),
            "env_steps": sum(row.get("env_steps", 0) for row in history)}


def paper_part() -> None:
    """The paper's NEAT run without a filter and with each filter model: evolution seconds against the targets."""
    print(f"\nthe paper's NEAT run ({' '.join(PAPER_RUN)}), one thread, evolution seconds after start-up; "
          f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    flags = {"none": ["--filter", "none"], "radar": ["--pf-model", "radar"], "pose": ["--pf-model", "pose"]}
    with tempfile.TemporaryDirectory() as tmp:
        runs = {name: timed_run(f, Path(tmp) / name) for name, f in flags.items()}
    print(f"{'':<24} {'wall s':>9} {'CPU s':>9} {'evolution s':>12}")
    for name, r in runs.items():
        line = f"{name:<24} {r['wall']:9.1f} {r['cpu']:9.1f} {r['evolution']:12.1f}"
        target = PAPER_TARGETS.get(name)
        if target is not None:
            line += f"   target <= {target:g} s: {'met' if r['evolution'] <= target else 'NOT met'}"
        print(line, flush=True)
        if target is not None and r["evolution"] > target:
            per_step = r["evolution"] / r["env_steps"]
            print(f"    ceiling: the run stepped its 30 cars {r['env_steps']:,} times ({per_step * 1e3:.2f} ms a step, "
                  f"neat-python's own work included); {target:g} s allows {target / r['env_steps'] * 1e3:.2f} ms a "
                  f"step, {per_step * r['env_steps'] / target:.1f}x fewer ops or cheaper ones", flush=True)
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


def seeds_part(num_seeds: int) -> None:
    """The paper's NEAT run for one seed, then for ``num_seeds`` side by side; the ratio against the target."""
    seeds = [str(k) for k in range(1, num_seeds + 1)]
    print(f"\nthe paper's NEAT run ({' '.join(PAPER_RUN)}), one thread; load average before: "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as tmp:
        one = timed_run(["--seed", "1"], Path(tmp) / "one")
        many = timed_run(["--seeds", *seeds], Path(tmp) / "many")
    assert many["runs"] == num_seeds
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{'':<34} {'wall s':>9} {'CPU s':>9} {'evolution s':>12}")
    print(f"{'--seed 1':<34} {one['wall']:9.1f} {one['cpu']:9.1f} {one['evolution']:12.1f}")
    print(f"{f'--seeds 1 ... {num_seeds} (side by side)':<34} {many['wall']:9.1f} {many['cpu']:9.1f} "
          f"{many['evolution']:12.1f}")
    ratio = many["wall"] / one["wall"]
    print(f"ratio, {num_seeds} seeds / 1: wall {ratio:.2f}x, CPU {many['cpu'] / one['cpu']:.2f}x, evolution "
          f"{many['evolution'] / one['evolution']:.2f}x; {num_seeds} runs one after the other: {num_seeds}x")
    print(f"target: {num_seeds} seeds in at most {SEEDS_TARGET:g}x the wall time of one: "
          f"{'met' if ratio <= SEEDS_TARGET else 'not met'} ({ratio:.2f}x)")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.neat", description=__doc__.split("\n\n")[0])
    p.add_argument("--filter", choices=["none", "pf"], default="none")
    p.add_argument("--angle-noise", type=float, default=20.0)
    p.add_argument("--distance-noise", type=float, default=50.0)
    p.add_argument("--evolve", type=int, default=10, help="generations evolved before timing")
    p.add_argument("--big-pop", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads for both sides (0: torch's default)")
    p.add_argument("--parts", nargs="+", choices=["generation", "paper", "seeds"],
                   default=["generation", "paper", "seeds"],
                   help="generation: one generation against neat-python's loop; paper: the paper's run with each "
                        "filter model; seeds: many seeds in one batch")
    p.add_argument("--num-seeds", type=int, default=10, help="seeds side by side in the seeds part")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if "generation" in args.parts:
        generation_part(args)
    if "paper" in args.parts:
        paper_part()
    if "seeds" in args.parts:
        seeds_part(args.num_seeds)


def generation_part(args) -> None:
    """One generation of 30 evolved genomes against neat-python's loop; then a population of ``--big-pop``."""
    noise = (args.angle_noise, args.distance_noise)
    max_steps = configs.load("car")["car"]["max_steps"]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; filter {args.filter}, "
          f"noise {noise[0]:g} deg / {noise[1]:g} px, {max_steps} steps at most")

    genomes, config = evolved_population(30, args.evolve, args.filter, noise, max_steps, args.seed)
    t_base, r_base, lengths = baseline_generation(genomes, config, args.filter, noise, max_steps, args.seed)
    t_ours, r_ours = batched_generation(genomes, config, args.filter, noise, 1, max_steps, args.seed)
    t_ours3, _ = batched_generation(genomes, config, args.filter, noise, 3, max_steps, args.seed)
    print(f"pop 30 (after {args.evolve} generations), mean return: baseline {r_base.mean():.0f}, "
          f"batched {r_ours.mean():.0f} (different noise draws)")
    t1, t30 = step_seconds(1, args.filter, noise, max_steps), step_seconds(30, args.filter, noise, max_steps)
    print(f"baseline episodes: {int(lengths.sum())} car-steps in all, the longest {int(lengths.max())} steps "
          f"(the batched env steps until its last car is done: about the longest)")
    print(f"one env step: {t1 * 1e3:.2f} ms at batch 1, {t30 * 1e3:.2f} ms at batch 30; so the ratio is at most "
          f"about {int(lengths.sum())} x {t1 * 1e3:.2f} / ({int(lengths.max())} x {t30 * 1e3:.2f}) = "
          f"{lengths.sum() * t1 / (lengths.max() * t30):.1f}x here, and 30 x {t1 / t30:.2f} = {30 * t1 / t30:.1f}x "
          "if every car lived equally long")
    print(f"{'evaluator':<44} {'s / generation':>15} {'ratio':>8}")
    print(f"{'neat-python activate, one car at a time':<44} {t_base:15.3f} {1.0:8.1f}")
    print(f"{'batched, 1 episode per genome':<44} {t_ours:15.3f} {t_base / t_ours:8.1f}")
    print(f"{'batched, 3 episodes per genome (90 cars)':<44} {t_ours3:15.3f} {3 * t_base / t_ours3:8.1f}"
          "   (ratio per episode)")

    # a big population of drivers: the evolved 30, copied and mutated once each
    big = []
    for i in range(args.big_pop):
        g = copy.deepcopy(genomes[i % len(genomes)][1])
        g.key = i + 1
        g.mutate(config.genome_config)
        big.append((g.key, g))
    t_big, r_big = batched_generation(big, config, args.filter, noise, 1, max_steps, args.seed)
    print(f"pop {args.big_pop} (mutated copies of the 30), batched, 1 episode per genome: {t_big:.2f} s / generation "
          f"(mean return {r_big.mean():.0f}); baseline estimate {t_base / 30 * args.big_pop:.0f} s")


if __name__ == "__main__":
    main()

"""Seconds per NEAT generation: the batched evaluator of trainers/neat.py against neat-python's own
per-genome ``FeedForwardNetwork.activate`` driving one car at a time (issue 6, SPEC "Speed baselines").

Both sides evaluate the SAME genomes on the same track and physics (``envs.car.CarEnv``, 500 steps at
most, the paper's 5 radars): the baseline steps a batch-1 ``CarEnv`` once per genome, as a user
replacing the tutorial's loop would; ours runs the whole population in one ``CarEnv`` of batch
``P * K``. The genomes come from a few evolved generations (so cars drive for a while instead of
crashing at once); mean episode length is printed next to the times. Then a population of 1000.

    python -m benchmarks.neat                 # default, under ~2 minutes on 2 cores
    python -m benchmarks.neat --filter pf     # with the per-radar particle filter on both sides
"""

from __future__ import annotations

import argparse
import copy
import time

import neat
import torch

import configs
from trainers import neat as tn


def baseline_generation(genomes, config, filter_name, noise, max_steps, seed) -> tuple[float, torch.Tensor]:
    """neat-python's way: one genome at a time, ``activate`` per step, a batch-1 env."""
    scale = configs.load("car")["radar"]["input_scale"]
    env = tn.make_env(1, filter_name, "default", noise[0], noise[1], max_steps, "radar", "cpu")
    from torchrl.envs.utils import step_mdp

    returns = torch.zeros(len(genomes), dtype=torch.float64)
    lengths = torch.zeros(len(genomes), dtype=torch.long)
    start = time.perf_counter()
    for p, (_, genome) in enumerate(genomes):
        net = neat.nn.FeedForwardNetwork.create(genome, config)
        tn.seed_env(env, seed + p)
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
    from torchrl.envs.utils import step_mdp

    env = tn.make_env(batch, filter_name, "default", noise[0], noise[1], max_steps, "radar", "cpu")
    tn.seed_env(env, 0)
    td = env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        td["action"] = torch.randint(0, 4, env.action_spec.shape)
        td = step_mdp(env.step(td))
    return (time.perf_counter() - start) / steps


def batched_generation(genomes, config, filter_name, noise, episodes, max_steps, seed, dtype=torch.float64):
    scale = configs.load("car")["radar"]["input_scale"]
    evaluator = tn.PopulationEvaluator(filter_name, "default", noise[0], noise[1], episodes, max_steps, scale,
                                       dtype=dtype)
    evaluator.env(len(genomes) * episodes)  # build the env outside the timing (done once per run)
    start = time.perf_counter()
    returns, _ = evaluator.returns(genomes, config, seed)
    return time.perf_counter() - start, returns


def evolved_population(pop_size, generations, filter_name, noise, max_steps, seed):
    config, _ = tn.load_config()
    config.pop_size = pop_size
    torch.manual_seed(seed)
    population = neat.Population(config, seed=seed)
    scale = configs.load("car")["radar"]["input_scale"]
    evaluator = tn.PopulationEvaluator(filter_name, "default", noise[0], noise[1], 1, max_steps, scale)
    if generations:
        population.run(evaluator, generations)
    return list(population.population.items()), config


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.neat", description=__doc__.split("\n\n")[0])
    p.add_argument("--filter", choices=["none", "pf"], default="none")
    p.add_argument("--angle-noise", type=float, default=20.0)
    p.add_argument("--distance-noise", type=float, default=50.0)
    p.add_argument("--evolve", type=int, default=10, help="generations evolved before timing")
    p.add_argument("--big-pop", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads for both sides (0: torch's default)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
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

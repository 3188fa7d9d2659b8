"""NEAT's populations, of one seed or of several side by side, evaluated in ONE batched car env.

:class:`Evaluator` compiles the genomes of every seed into one
:class:`~trainers.feed_forward.BatchedFeedForwardNetwork` and drives them in one ``envs.car.CarEnv`` of
``seeds x genomes x episodes`` cars (raw, or through a ``ParticleFilterTransform``). The cars of one seed
are a block of consecutive rows. Each seed draws its own env seed per evaluation, as a run of that seed
alone does, and its block of cars is given its own noise: with one seed, ``env.set_seed(s)`` and the
filter's generator seeded with ``s + 1``; with several, one ``torch.Generator`` per block for the env and
for the filter (``torchpf.BlockGenerators``), so that each block draws exactly what an env of that block
alone draws: each seed's run is the run of that seed alone, bit for bit (on CPU; on CUDA too as long as
the filter of a seed alone does not split its step into chunks, which it does only past about 3,500 cars).

:class:`SeedRun` is one seed's run (its directory, population, history and own RNGs; :class:`GenerationLog`
writes its history and checkpoints) and :func:`evolve` runs the seeds' neat-python populations side by side,
one batched evaluation per generation.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path

import neat
import torch

import torchpf
from trainers import neat_state, rundir
from trainers.feed_forward import BatchedFeedForwardNetwork
from trainers.neat_state import ini_text, load_config
from trainers.rundir import RunDir, RunError

MUTABLE = ("generations",)  # the config key a resumed run may change (to be extended)
CHECKPOINT_SCHEMA = rundir.Record({
    "population": rundir.MapOf(rundir.Anything()),  # neat_state.restore_population checks the rest
    "history": rundir.ListOf(rundir.Record(
        {"generation": rundir.Int(0), "best": rundir.Float(), "mean": rundir.Float(), "std": rundir.Float(0),
         "species": rundir.Int(0), "best_genome": rundir.Int(), "best_nodes": rundir.Int(0),
         "best_connections": rundir.Int(0), "seconds": rundir.Float(0), "env_steps": rundir.Int(0)},
        optional=("env_steps",))),
    "rng": rundir.rng_spec(("evaluator",))}, name="a checkpoint of python -m trainers.neat")
"""What one seed's checkpoint holds (see :class:`GenerationLog`)."""


def seed_env(env, seed: int) -> None:
    """Seed the env's noise with ``seed`` and the particle filter's own generator, if any, with ``seed + 1``."""
    from torchpf.transforms import seed_filters

    env.set_seed(int(seed))
    seed_filters(env, int(seed) + 1)


def seed_blocks(env, seeds: list[int], sizes: list[int]) -> None:
    """Seed block ``k`` of ``sizes[k]`` consecutive cars of ``env`` as :func:`seed_env` seeds an env of that
    block alone with ``seeds[k]``."""
    from torchpf.transforms import ParticleFilterTransform

    if len(seeds) == 1:
        return seed_env(env, seeds[0])
    device = env.device if env.device is not None else torch.device("cpu")
    base = env.base_env if hasattr(env, "base_env") else env

    def generators(offset):
        return torchpf.BlockGenerators([torch.Generator(device=device).manual_seed(int(s) + offset) for s in seeds],
                                       sizes)

    base.generator = generators(0)
    for t in env.modules():
        if isinstance(t, ParticleFilterTransform):
            t.generator = generators(1)


@torch.no_grad()
def rollout(policy, env, num_policies, episodes, input_scale, max_steps, record_pose=False):
    """Drive ``num_policies x episodes`` cars at once in ``env`` (batch ``P * K``) until all are done.

    ``policy(inputs [P, K, 5]) -> outputs [P, K, 4]``; the action is the argmax. Returns the episode
    returns ``[P, K]`` (float64), each car's episode length ``[P * K]`` (steps up to and including its
    last) and, if ``record_pose``, the poses ``[T + 1, P * K, 4]`` (a car that is done stays where it stopped).
    """
    from torchrl.envs.utils import step_mdp

    batch = num_policies * episodes
    td = env.reset()
    returns = torch.zeros(batch, dtype=torch.float64, device=env.device)
    lengths = torch.zeros(batch, dtype=torch.long, device=env.device)
    alive = torch.ones(batch, dtype=torch.bool, device=env.device)
    poses = [td["pose"].reshape(batch, -1).clone()] if record_pose else None
    for _ in range(max_steps):
        inputs = td["observation"].reshape(num_policies, episodes, -1) / input_scale
        td["action"] = policy(inputs).argmax(-1).reshape(env.action_spec.shape)
        td = env.step(td)
        reward = td["next", "reward"].reshape(batch).to(torch.float64)
        returns += torch.where(alive, reward, torch.zeros_like(reward))  # a car counts until it is done
        lengths += alive
        if record_pose:
            poses.append(torch.where(alive.unsqueeze(-1), td["next", "pose"].reshape(batch, -1), poses[-1]))
        alive &= ~td["next", "done"].reshape(batch)
        if not alive.any():
            break
        td = step_mdp(td)
    return returns.view(num_policies, episodes), lengths, (torch.stack(poses) if record_pose else None)


class Evaluator:
    """The genomes of one or more seeds driven side by side in one batched env (one env per batch size, kept).

    ``make_env(batch_size)`` builds that env: a ``CarEnv``, raw or with the transform of the arm evaluated
    (``envs.car_arms.car_env`` with everything but the batch size bound).
    """

    def __init__(self, make_env, episodes, max_steps, input_scale, device="cpu", dtype=torch.float64):
        self.make_env = make_env  # batch size -> the env (raw, or with the arm's transform)
        self.env_steps = []  # per seed of the last rollout: the steps of its longest episode (a run alone's steps)
        self.episodes, self.max_steps, self.input_scale = episodes, max_steps, input_scale
        self.device, self.dtype = device, dtype
        self._envs = {}

    def env(self, batch_size):
        if batch_size not in self._envs:
            self._envs[batch_size] = self.make_env(batch_size)
        return self._envs[batch_size]

    def returns(self, groups, config, seeds, episodes=None, record_pose=False) -> list[tuple]:
        """Per seed ``k``: the returns ``[P_k, K]`` of its genomes ``groups[k]`` (genome objects), its block of
        cars seeded by ``seeds[k]``, and, if ``record_pose``, its cars' poses ``[T_k + 1, P_k * K, 4]`` up to
        the last step of its longest episode (else ``None``)."""
        episodes = episodes or self.episodes
        genomes = [g for group in groups for g in group]
        sizes = [len(group) * episodes for group in groups]
        net = BatchedFeedForwardNetwork.create(genomes, config, device=self.device, dtype=self.dtype)
        env = self.env(len(genomes) * episodes)
        seed_blocks(env, seeds, sizes)
        returns, lengths, poses = rollout(net, env, len(genomes), episodes, self.input_scale, self.max_steps,
                                          record_pose)
        out, row, self.env_steps = [], 0, []
        for group, size in zip(groups, sizes):
            block = slice(row, row + size)
            self.env_steps.append(int(lengths[block].max()))
            mine = None if poses is None else poses[: int(lengths[block].max()) + 1, block]
            out.append((returns.view(-1)[block].view(len(group), episodes), mine))
            row += size
        return out


class SeedRun:
    """One seed's run: its directory, neat-python population and history, and its own random state.

    ``rng`` draws each generation's env seed; ``rng_state`` holds torch's, NumPy's and Python's global RNG
    states as this seed left them: neat-python draws from Python's, so :meth:`own_rng` puts this seed's in
    place around its neat code (runs of several seeds side by side then draw as each seed alone does).
    """

    def __init__(self, run: RunDir, seed: int, population, history: list, rng_state: dict, quiet: bool,
                 label: str = ""):
        self.run, self.seed, self.population, self.history, self.rng_state = run, seed, population, history, rng_state
        self.rng = torch.Generator().manual_seed(seed)
        self.first_generation, self.generations_run, self.solved, self.started = population.generation, 0, False, 0.0
        self.env_steps = 0
        self.label = label  # the prefix of its lines on stdout
        population.add_reporter(GenerationLog(self, quiet))

    @classmethod
    def start(cls, path: Path, cfg: dict, neat_file: Path, overwrite: bool, quiet: bool, label: str) -> SeedRun:
        """A new run of the seed ``cfg["seed"]`` in ``path`` (``cfg``: the run's config, ``neat`` its ini sections)."""
        run = RunDir.start(path, cfg, overwrite=overwrite)
        rundir.atomic_write_text(run.file("neat.ini"), ini_text(cfg["neat"]))
        config = load_config(neat_file)  # one per seed: it carries the node ids and innovations
        config.pop_size = cfg["pop_size"] or config.pop_size
        outside = rundir.capture_rng()
        rundir.seed_everything(cfg["seed"])
        population = neat.Population(config, seed=cfg["seed"])
        state = rundir.capture_rng()
        rundir.restore_rng(outside)
        return cls(run, cfg["seed"], population, [], state, quiet, label)

    @classmethod
    def resume(cls, run: RunDir, cfg: dict, quiet: bool, label: str) -> SeedRun:
        """The run in ``run`` as its latest valid checkpoint left it (one that does not fit
        :data:`CHECKPOINT_SCHEMA`, or whose population does not restore under the run's neat-python config,
        falls back to the previous one)."""
        rundir.atomic_write_text(run.file("neat.ini"), ini_text(cfg["neat"]))
        config = load_config(run.file("neat.ini"))
        config.pop_size = cfg["pop_size"] or config.pop_size
        state = run.load_checkpoint(mutable=MUTABLE, schema=CHECKPOINT_SCHEMA,
                                    check=lambda s: neat_state.restore_population(s["population"], config))
        try:
            population = neat_state.restore_population(state["population"], config)
            resumed = cls(run, cfg["seed"], population, list(state["history"]), state["rng"], quiet, label)
            resumed.rng.set_state(state["rng"]["generators"]["evaluator"])
            with resumed.own_rng():  # a malformed RNG state fails here, not in the middle of the run
                pass
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise RunError(f"{run.file(rundir.CHECKPOINT)}: {type(e).__name__}: {e}") from None
        return resumed

    def draw_seed(self) -> int:
        return int(torch.randint(0, 2**31 - 1, (), generator=self.rng))

    @contextmanager
    def own_rng(self):
        outside = rundir.capture_rng()
        rundir.restore_rng(self.rng_state)
        try:
            yield
        finally:
            self.rng_state = rundir.capture_rng()
            rundir.restore_rng(outside)


class GenerationLog(neat.reporting.BaseReporter):
    """Each generation of one seed: a row into its history, a line on stdout, then a checkpoint of its whole state."""

    def __init__(self, seed_run: SeedRun, quiet: bool):
        self.seed_run, self.quiet = seed_run, quiet

    def start_generation(self, generation):
        self.generation = generation

    def post_evaluate(self, config, population, species, best_genome):
        fitness = torch.tensor([g.fitness for g in population.values()], dtype=torch.float64)
        self.row = {"generation": self.generation, "best": float(fitness.max()), "mean": float(fitness.mean()),
                    "std": float(fitness.std(unbiased=False)), "species": len(species.species),
                    "best_genome": best_genome.key, "best_nodes": len(best_genome.nodes),
                    "best_connections": sum(c.enabled for c in best_genome.connections.values())}

    def end_generation(self, config, population, species_set):
        s = self.seed_run
        r = self.row | {"seconds": time.perf_counter() - s.started, "env_steps": s.env_steps}
        s.history.append(r)
        if not self.quiet:
            print(f"{s.label}gen {r['generation']:3d}  best {r['best']:9.1f}  mean {r['mean']:9.1f}  species "
                  f"{r['species']:2d}  {r['seconds']:6.2f} s", flush=True)
        state = neat_state.population_state(s.population, self.generation + 1)
        s.run.save_checkpoint({"population": state, "history": s.history,
                               "rng": rundir.capture_rng({"evaluator": s.rng})})  # this seed's: inside own_rng


def evolve(runs, evaluator: Evaluator, generations: int) -> None:
    """Evolve every seed's population up to ``generations``, all of them evaluated in one batch per generation.

    ``runs`` are :class:`SeedRun`: each has its population (and neat config), ``draw_seed()``
    and ``own_rng()`` (its global RNG states, which neat-python's reproduction draws from). A generation is
    neat-python's own ``Population.run(fitness, 1)``, with the fitness computed beforehand for all seeds at
    once; a seed whose population reaches neat's fitness threshold stops there, as ``run`` does.
    """
    while active := [r for r in runs if not r.solved and r.population.generation < generations]:
        start = time.perf_counter()
        groups = [list(r.population.population.items()) for r in active]
        seeds = [r.draw_seed() for r in active]
        results = evaluator.returns([[g for _, g in group] for group in groups], active[0].population.config,
                                    seeds)
        for r, group, (returns, _), steps in zip(active, groups, results, evaluator.env_steps):
            fitness = dict(zip([gid for gid, _ in group], returns.mean(1).tolist()))
            r.started, r.generations_run, r.env_steps = start, r.generations_run + 1, steps
            generation = r.population.generation
            with r.own_rng():
                r.population.run(lambda genomes, _config, fitness=fitness: _assign(genomes, fitness), 1)
            r.solved = r.population.generation == generation  # neat stopped before reproducing


def _assign(genomes, fitness: dict) -> None:
    for gid, genome in genomes:
        genome.fitness = float(fitness[gid])

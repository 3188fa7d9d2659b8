"""Tests of the NEAT trainer: the batched networks against neat-python, the config checks, the species
guard, the population as data, short runs on the car (improvement, the run directory, exact resume that
really starts from the checkpoint), checkpoints that are data, edited or broken run files, one-line CLI
errors, the sweep driver, and several seeds side by side in one batched env (each seed's run equal to its
run alone, also across kill and resume). Also: one writer per run directory, Ctrl-C's one line (a real
SIGINT), malformed config.json files, another trainer's directory, checkpoints of the wrong structure, and
runs too big for the memory, each refused in one line before anything is written."""

from __future__ import annotations

import configparser
import functools
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import neat
import numpy as np
import pytest
import torch
from neat.genes import DefaultConnectionGene, DefaultNodeGene
from neat.graphs import feed_forward_layers

import configs
from envs.car_arms import car_env
from tests.cli_exit import dead_pid, deny_writes, expect_one_line_exit, lock_held_elsewhere, snapshot
from trainers import cli, experiments
from trainers import feed_forward as ff
from trainers import neat as tn
from trainers import neat_batch as nb
from trainers import neat_state as ns
from trainers.rundir import load_tensors, read_json

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--max-steps", "30", "--pop-size", "8", "--episodes-per-genome", "2", "--retest-episodes", "2",
         "--angle-noise", "5", "--distance-noise", "10", "--quiet", "--no-plots"]
TINY = [*SMALL, "--seed", "4"]
TIMING = {"wall_s", "seconds_per_generation", "first_generation", "generations_run"}
# no noise anywhere and no filter: nothing random in the env, so runs side by side are exact on any torchpf
NOISELESS = ["--angle-noise", "0", "--distance-noise", "0", "--retest-angle-noise", "0", "--retest-distance-noise", "0"]

# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------


def write_config(tmp_path, name="neat.ini", drop=(), **overrides):
    """A copy of configs/neat.ini with ``section__key=value`` overrides and ``(section, key)`` drops."""
    parser = configparser.ConfigParser()
    parser.read(configs.path("neat.ini"))
    for key, value in overrides.items():
        section, option = key.split("__")
        parser[section][option] = str(value)
    for section, option in drop:
        parser.remove_option(section, option)
    path = tmp_path / name
    with open(path, "w") as f:
        parser.write(f)
    return path


def all_functions_config(tmp_path, pop_size=40):
    """The paper's config with every built-in activation and aggregation, mutating between them."""
    path = write_config(
        tmp_path,
        "all.ini",
        NEAT__pop_size=pop_size,
        DefaultGenome__activation_options=" ".join(ff.ACTIVATIONS),
        DefaultGenome__activation_mutate_rate=0.4,
        DefaultGenome__aggregation_options=" ".join(ff.AGGREGATIONS),
        DefaultGenome__aggregation_mutate_rate=0.4,
        DefaultGenome__enabled_mutate_rate=0.2,
        DefaultGenome__response_mutate_rate=0.3,
        DefaultGenome__response_mutate_power=0.3,
        DefaultGenome__node_add_prob=0.4,
        DefaultGenome__node_delete_prob=0.05,
    )
    config = ns.load_config(path)
    return config


def neat_outputs(genome, config, x):
    """neat-python's own FeedForwardNetwork on every row of ``x [B, I]`` -> ``[B, O]`` float64."""
    net = neat.nn.FeedForwardNetwork.create(genome, config)
    return torch.tensor([net.activate(row) for row in x.tolist()], dtype=torch.float64)


def random_fitness(genomes, config):
    for _, g in genomes:
        g.fitness = random.random()


def assert_matches_neat(genomes, config, x, atol, dtype=torch.float64):
    net = ff.BatchedFeedForwardNetwork.create(genomes, config, dtype=dtype)
    out = net(x.to(dtype)).to(torch.float64)
    assert out.shape == (len(genomes), x.shape[1], config.genome_config.num_outputs)
    for p, g in enumerate(genomes):
        ref = neat_outputs(g, config, x[p])
        scale = ref.abs().clamp(min=1.0)  # relative beyond 1: exp, cube and inv reach large values
        err = ((out[p] - ref).abs() / scale).max().item()
        functions = [(n.activation, n.aggregation) for n in g.nodes.values()]
        assert err <= atol, f"genome {g.key}: error {err} (nodes {functions})"


# ------------------------------------------------------------------------------------------------
# batched networks = neat-python
# ------------------------------------------------------------------------------------------------


def test_batched_equals_neat_on_evolved_genomes(tmp_path):
    config = all_functions_config(tmp_path)
    population = neat.Population(config, seed=3)
    population.run(random_fitness, 20)
    genomes = list(population.population.values())
    hidden = sum(len(g.nodes) - config.genome_config.num_outputs for g in genomes)
    disabled = sum(not c.enabled for g in genomes for c in g.connections.values())
    activations = {n.activation for g in genomes for n in g.nodes.values()}
    aggregations = {n.aggregation for g in genomes for n in g.nodes.values()}
    depth = max(len(feed_forward_layers(config.genome_config.input_keys, config.genome_config.output_keys,
                                           [c.key for c in g.connections.values() if c.enabled])[0])
                for g in genomes)
    assert hidden > 30 and disabled > 10 and len(activations) > 12 and len(aggregations) == 7 and depth >= 3
    gen = torch.Generator().manual_seed(0)
    x = 2.0 * torch.randn(len(genomes), 6, 5, generator=gen, dtype=torch.float64)
    assert_matches_neat(genomes, config, x, atol=1e-9)
    assert_matches_neat(genomes, config, x, atol=1e-4, dtype=torch.float32)


def test_batched_equals_neat_on_paper_config_float32():
    config = ns.load_config()
    population = neat.Population(config, seed=5)
    population.run(random_fitness, 8)
    genomes = list(population.population.values())
    gen = torch.Generator().manual_seed(1)
    x = 300.0 * torch.rand(len(genomes), 4, 5, generator=gen, dtype=torch.float64) / 30.0
    assert_matches_neat(genomes, config, x, atol=1e-9)
    assert_matches_neat(genomes, config, x, atol=1e-4, dtype=torch.float32)


def _node(config, key, activation="tanh", aggregation="sum", bias=0.0, response=1.0):
    n = DefaultNodeGene(key)
    n.init_attributes(config.genome_config)
    n.activation, n.aggregation, n.bias, n.response = activation, aggregation, bias, response
    return n


def _hand_built_genomes(config):
    """Edge cases: bias neurons, dangling and unreachable nodes, disabled links, empty aggregations,
    ties of maxabs, even/odd medians, outputs feeding outputs, deep chains."""
    innovation = iter(range(1, 10_000))
    genomes = []

    def genome(key, nodes, links):
        g = neat.DefaultGenome(key)
        for n in nodes:
            g.nodes[n.key] = n
        for (a, b), w, enabled in links:
            c = DefaultConnectionGene((a, b), innovation=next(innovation))
            c.weight, c.enabled = w, enabled
            g.connections[(a, b)] = c
        genomes.append(g)

    outs = [0, 1, 2, 3]
    # 1: every output with no input at all (bias neurons), one per aggregation kind
    genome(1, [_node(config, 0, "sigmoid", "product", 0.3), _node(config, 1, "relu", "max", -0.2),
               _node(config, 2, "exp", "median", 0.5), _node(config, 3, "identity", "mean", 0.7)], [])
    # 2: hidden bias neuron feeding two outputs; dangling hidden node (inputs, no way out); disabled link
    genome(2, [_node(config, o, "tanh", "sum", 0.1 * o) for o in outs]
           + [_node(config, 10, "sin", "sum", 0.4), _node(config, 11, "tanh", "sum", 1.0)],
           [((10, 0), 0.8, True), ((10, 1), -1.1, True), ((-1, 11), 2.0, True), ((-2, 0), 0.5, False),
            ((-3, 2), 0.7, True), ((-4, 3), -0.3, False), ((-5, 3), 0.9, True)])
    # 3: maxabs ties (+w and -w on one input), even and odd medians, product of three, min
    genome(3, [_node(config, 0, "identity", "maxabs"), _node(config, 1, "identity", "median"),
               _node(config, 2, "identity", "median"), _node(config, 3, "identity", "product")],
           [((-1, 0), 1.5, True), ((-2, 0), -1.5, True), ((-2, 1), 1.0, True), ((-3, 1), 2.0, True),
            ((-4, 1), -1.0, True), ((-5, 1), 0.5, True), ((-1, 2), 1.0, True), ((-2, 2), 1.0, True),
            ((-3, 2), 3.0, True), ((-1, 3), 0.5, True), ((-2, 3), -2.0, True), ((-3, 3), 1.5, True)])
    # 4: a deep chain -1 -> 20 -> 21 -> 22 -> 0, an output feeding another output, mixed functions
    genome(4, [_node(config, 0, "gauss", "min", 0.1), _node(config, 1, "hat", "sum", -0.1, 0.5),
               _node(config, 2, "inv", "sum"), _node(config, 3, "log", "max"),
               _node(config, 20, "softplus", "sum", 0.2), _node(config, 21, "selu", "mean", -0.3),
               _node(config, 22, "elu", "maxabs", 0.0, -1.5)],
           [((-1, 20), 1.2, True), ((-2, 20), -0.4, True), ((20, 21), 0.9, True), ((-3, 21), 0.3, True),
            ((21, 22), 1.1, True), ((22, 0), 0.7, True), ((-4, 0), -0.2, True), ((0, 1), 2.0, True),
            ((-5, 2), 1.0, True), ((0, 3), 1.0, True), ((1, 3), -1.0, True), ((22, 3), 0.4, True)])
    # 5: a hidden node whose only input link is disabled (becomes a bias neuron); lelu, cube, square,
    #    clamped, abs; a hidden node feeding nothing required (not evaluated by neat either)
    genome(5, [_node(config, 0, "lelu", "sum"), _node(config, 1, "cube", "sum", 0.2),
               _node(config, 2, "square", "product"), _node(config, 3, "clamped", "sum", 0.0, 3.0),
               _node(config, 30, "abs", "sum", -0.6), _node(config, 31, "tanh", "sum")],
           [((-1, 30), 1.0, False), ((30, 0), 1.0, True), ((30, 1), -0.5, True), ((-2, 1), 0.25, True),
            ((-3, 2), 1.0, True), ((-4, 2), 1.0, True), ((-5, 3), 1.0, True), ((30, 31), 1.0, True)])
    return genomes


def test_batched_equals_neat_on_hand_built_edge_cases(tmp_path):
    config = all_functions_config(tmp_path)
    genomes = _hand_built_genomes(config)
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(len(genomes), 5, 5, generator=gen, dtype=torch.float64)
    x[:, 0] = 0.0  # exact zeros: inv(0), relu/elu at 0, maxabs ties at 0
    x[:, 1] = torch.tensor([1.0, 2.0, -1.0, 0.5, 3.0])  # maxabs tie +1.5/-1.5 style inputs
    assert_matches_neat(genomes, config, x, atol=1e-9)
    # the bias-neuron genome gives the same outputs for every input
    out = ff.BatchedFeedForwardNetwork.create(genomes, config)(x)
    assert torch.allclose(out[0], out[0, :1].expand_as(out[0]))


def test_batched_network_rejects_unsupported_functions_and_bad_inputs(tmp_path):
    config = all_functions_config(tmp_path)
    genome = _hand_built_genomes(config)[1]
    config.genome_config.add_activation("wiggle", lambda z: z + 1.0)
    genome.nodes[10].activation = "wiggle"
    with pytest.raises(ValueError, match="activation 'wiggle'"):
        ff.BatchedFeedForwardNetwork.create([genome], config)
    genome.nodes[10].activation = "tanh"
    config.genome_config.aggregation_function_defs.add("sum", lambda xs: sum(xs) + 1.0)  # a custom 'sum'
    with pytest.raises(ValueError, match="aggregation 'sum'"):
        ff.BatchedFeedForwardNetwork.create([genome], config)

    config = ns.load_config()
    population = neat.Population(config, seed=0)
    net = ff.BatchedFeedForwardNetwork.create(list(population.population.items()), config)
    with pytest.raises(ValueError, match=r"inputs must have shape \[P=30, B, I=5\]"):
        net(torch.zeros(30, 2, 4))
    with pytest.raises(ValueError, match="no genomes"):
        ff.BatchedFeedForwardNetwork.create([], config)


# ------------------------------------------------------------------------------------------------
# config checks and the species guard
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"drop": [("DefaultGenome", "weight_mutate_rate")]}, "weight_mutate_rate"),
        ({"DefaultGenome__num_inputs": 4}, "num_inputs = 4, expected 5"),
        ({"DefaultGenome__num_outputs": 3}, "num_outputs = 3, expected 4"),
        ({"NEAT__seed": 7}, "seed = 7"),
        ({"drop": [("DefaultGenome", "single_structural_mutation")]}, "single_structural_mutation"),
        ({"DefaultGenome__feed_forward": "False"}, "feed_forward"),
    ],
)
def test_bad_config_gives_clear_error(tmp_path, kwargs, match):
    path = write_config(tmp_path, **kwargs)
    with pytest.raises(ValueError, match=match):
        ns.load_config(path)


def test_species_guard_keeps_pop30_elitism3_alive(tmp_path):
    # compatibility threshold 0: every genome founds its own species, far beyond 30 // 3 = 10
    path = write_config(tmp_path, DefaultSpeciesSet__compatibility_threshold=0.0)
    config = ns.load_config(path)
    config.species_set_type = neat.DefaultSpeciesSet  # neat-python as shipped: crashes
    with pytest.raises(RuntimeError, match="Configuration conflict"):
        neat.Population(config, seed=0).run(random_fitness, 3)
    config = ns.load_config(path)  # guarded
    population = neat.Population(config, seed=0)
    population.run(random_fitness, 6)
    assert len(population.population) == 30
    assert 1 <= len(population.species.species) <= 10
    members = [gid for s in population.species.species.values() for gid in s.members]
    assert sorted(members) == sorted(population.population)  # every genome in exactly one species
    assert all(population.species.get_species_id(g) == sid for sid, s in population.species.species.items()
               for g in s.members)


def test_species_guard_changes_nothing_when_species_fit():
    runs = []
    for species_type in (neat.DefaultSpeciesSet, ns.BoundedSpeciesSet):
        config = ns.load_config()  # fresh: the genome config carries the node id counter
        config.species_set_type = species_type
        population = neat.Population(config, seed=11)
        population.run(random_fitness, 5)
        runs.append({k: {gid for gid in s.members} for k, s in population.species.species.items()})
    assert runs[0] == runs[1]




def test_paper_values_in_config():
    config = ns.load_config()
    gc, rc = config.genome_config, config.reproduction_config
    assert (gc.num_inputs, gc.num_outputs, config.pop_size) == (5, 4, 30)
    assert gc.activation_default == "tanh" and rc.elitism == 3 and rc.survival_threshold == 0.2
    assert (gc.conn_add_prob, gc.conn_delete_prob, gc.node_add_prob, gc.node_delete_prob) == (0.5, 0.5, 0.2, 0.2)
    assert config.species_set_config.compatibility_threshold == 2.0
    assert gc.weight_mutate_rate == 0.8 and gc.bias_mutate_rate == 0.7
    assert gc.single_structural_mutation is False and gc.initial_connection == "full"
    assert config.seed is None and config.species_set_type is ns.BoundedSpeciesSet
    settings = configs.load("neat")
    assert (settings["generations"], settings["max_generations"]) == (20, 40)
    parser = configparser.ConfigParser()
    parser.read(configs.path("neat.ini"))  # neat-python's five sections, nothing else
    assert set(parser.sections()) == {"NEAT", "DefaultGenome", "DefaultSpeciesSet", "DefaultStagnation",
                                      "DefaultReproduction"}


# ------------------------------------------------------------------------------------------------
# the population as data
# ------------------------------------------------------------------------------------------------


def test_population_state_is_data_and_continues_exactly(tmp_path):
    config = all_functions_config(tmp_path, pop_size=30)  # hidden nodes, every function, new species often
    population = neat.Population(config, seed=7)
    population.run(random_fitness, 6)
    ns.population_state(population, population.generation)  # reading the counters must not consume ids
    state = ns.population_state(population, population.generation)
    as_json = json.loads(json.dumps(state, allow_nan=False))
    torch.save(state, tmp_path / "state.pt")
    assert torch.load(tmp_path / "state.pt", weights_only=True) == as_json
    rng = random.getstate()
    population.run(random_fitness, 5)  # the original, continued

    restored = ns.restore_population(as_json, all_functions_config(tmp_path, pop_size=30))
    rep = next(iter(restored.species.species.values())).representative
    assert restored.population[rep.key] is rep  # shared objects stay shared
    assert population.population[population.best_genome.key] is population.best_genome  # an elite: re-evaluated
    assert restored.population[restored.best_genome.key] is restored.best_genome
    random.setstate(rng)
    restored.run(random_fitness, 5)
    assert ns.population_state(restored, 11) == ns.population_state(population, 11)
    assert restored.best_genome.key == population.best_genome.key
    assert len(state["species"]) >= 2 and state["counters"]["node"] is not None


def test_population_state_refuses_other_data():
    config = ns.load_config()
    with pytest.raises(ValueError, match="not a NEAT population state"):
        ns.restore_population({"format": "something else"}, config)
    state = ns.population_state(neat.Population(config, seed=0), 0)
    del state["genomes"][0]["nodes"]
    with pytest.raises(ValueError, match="not a valid NEAT population state"):
        ns.restore_population(state, ns.load_config())


# ------------------------------------------------------------------------------------------------
# training runs on the car (short: few steps, small populations)
# ------------------------------------------------------------------------------------------------


def run(tmp_path, name, *extra) -> dict:
    return tn.main(["--out", str(tmp_path / name), *TINY, *extra])


def strip(metrics):
    return {k: v for k, v in metrics.items() if k not in TIMING}


def history(out):
    return [{k: v for k, v in row.items() if k != "seconds"} for row in read_json(out / "history.json")]


def one_line_exit(capsys, argv) -> str:
    return expect_one_line_exit(capsys, tn.main, "python -m trainers.neat", argv)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished 2-generation run (so it holds checkpoint.pt and checkpoint.prev.pt); copy it before changing it."""
    out = tmp_path_factory.mktemp("neat") / "base"
    metrics = tn.main(["--out", str(out), *TINY, "--generations", "2"])
    return out, metrics


def copy_run(finished_run, tmp_path) -> Path:
    import shutil

    return Path(shutil.copytree(finished_run[0], tmp_path / "run"))


def test_short_run_improves_best_fitness_and_writes_its_files(tmp_path):
    metrics = tn.main(["--out", str(tmp_path / "run"), "--generations", "5", "--max-steps", "50", "--pop-size", "16",
                       "--episodes-per-genome", "1", "--retest-episodes", "2", "--seed", "1", "--quiet"])
    best = metrics["best_per_generation"]
    assert len(best) == metrics["generations"] == 5 and best[-1] > best[0]
    out = tmp_path / "run"
    for name in ("config.json", "neat.ini", "checkpoint.pt", "checkpoint.prev.pt", "history.json", "winner.json",
                 "winner_trajectory.npy", "metrics.json", "fitness.png", "trajectory.png"):
        assert (out / name).is_file(), name
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no temporary files left
    assert read_json(out / "metrics.json") == metrics
    trained, higher = metrics["retest"]["trained"], metrics["retest"]["higher"]
    assert (trained["angle_noise"], higher["angle_noise"], higher["distance_noise"]) == (0, 30, 75)
    assert trained["episodes"] == higher["episodes"] == 2 and trained["returns"] != higher["returns"]
    trajectory = np.load(out / "winner_trajectory.npy", allow_pickle=False)
    start = configs.load("car")["car"]["start"]
    assert trajectory.shape == (metrics["trajectory_steps"] + 1, 2) and trajectory.dtype == np.float64
    assert np.allclose(trajectory[0], start) and np.abs(trajectory[-1] - trajectory[0]).sum() > 0
    # the winner saved as data computes what neat-python computes, and is the run's best genome
    config = ns.load_config(out / "neat.ini")
    winner = ns.genome_from_data(read_json(out / "winner.json")["genome"], config)
    assert (winner.key, winner.fitness) == (metrics["winner"]["key"], metrics["winner"]["fitness"]) == (
        metrics["winner"]["key"], max(best))
    x = torch.rand(1, 7, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 10
    assert_matches_neat([winner], config, x, atol=1e-12)
    assert load_tensors(out / "checkpoint.pt")["population"]["generation"] == 5


def test_kill_and_resume_equals_uninterrupted_and_starts_from_the_checkpoint(tmp_path, monkeypatch):
    full = run(tmp_path, "full", "--generations", "4", "--filter", "pf")  # the filter's draws must repeat too
    real, calls = nb.Evaluator.returns, []

    def killed_in_generation_2(self, groups, *args, **kwargs):
        calls.append([len(group) for group in groups])
        if len(calls) == 3:
            raise KeyboardInterrupt  # the process dies while generation 2 is evaluated
        return real(self, groups, *args, **kwargs)

    monkeypatch.setattr(nb.Evaluator, "returns", killed_in_generation_2)
    with pytest.raises(cli.Interrupted) as info:  # a KeyboardInterrupt still, carrying its one line
        run(tmp_path, "part", "--generations", "4", "--filter", "pf")
    monkeypatch.undo()
    assert str(tmp_path / "part" / "checkpoint.pt") in str(info.value)
    assert f"python -m trainers.neat --resume {tmp_path / 'part'}" in str(info.value)
    stale = tmp_path / "part" / f".checkpoint.pt.{dead_pid()}.tmp"  # a write the kill cut short
    stale.write_bytes(b"half a checkpoint")
    random.seed(99), torch.manual_seed(99)  # as in a new process: the global RNGs are elsewhere
    part = tmp_path / "part"
    assert not (part / "metrics.json").exists()
    assert load_tensors(part / "checkpoint.pt")["population"]["generation"] == 2
    resumed = tn.main(["--resume", str(part), "--quiet", "--no-plots"])
    assert not stale.exists()
    # the resumed run evaluated generations 2 and 3 only, and ends exactly where the uninterrupted one does
    assert (resumed["first_generation"], resumed["generations_run"]) == (2, 2)
    assert (full["first_generation"], full["generations_run"]) == (0, 4) and calls == [[8]] * 3  # --pop-size 8
    assert strip(resumed) == strip(full)
    assert history(part) == history(tmp_path / "full")
    assert read_json(part / "winner.json") == read_json(tmp_path / "full" / "winner.json")
    assert np.array_equal(np.load(part / "winner_trajectory.npy"), np.load(tmp_path / "full" / "winner_trajectory.npy"))
    pop = [load_tensors(d / "checkpoint.pt")["population"] for d in (part, tmp_path / "full")]
    assert pop[0] == pop[1]


def test_resume_with_more_generations_extends_the_run(tmp_path, finished_run, monkeypatch, capsys):
    out = copy_run(finished_run, tmp_path)

    def killed(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(nb.Evaluator, "returns", killed)
    with pytest.raises(KeyboardInterrupt):  # killed while extending: no longer a finished run
        tn.main(["--resume", str(out), "--generations", "3", "--quiet", "--no-plots"])
    monkeypatch.undo()
    assert not experiments.RunDir(out).finished()
    extended = tn.main(["--resume", str(out), "--quiet", "--no-plots"])
    assert (extended["first_generation"], extended["generations_run"], extended["generations"]) == (2, 1, 3)
    assert history(out)[:2] == [{k: v for k, v in r.items() if k != "seconds"}
                                for r in read_json(finished_run[0] / "history.json")]
    assert read_json(out / "config.json")["generations"] == 3
    before = (out / "metrics.json").read_bytes()
    assert "--generations 2" in one_line_exit(capsys, ["--resume", str(out), "--generations", "2"])
    assert (out / "metrics.json").read_bytes() == before and read_json(out / "config.json")["generations"] == 3
    full = run(tmp_path, "full", "--generations", "3")
    assert strip(extended) == strip(full)


def test_other_pf_model_and_track_reach_the_env_also_from_a_config_file(tmp_path):
    (tmp_path / "pose.yaml").write_text("filter: pf\npf_model: pose\ntrack: oval\ngenerations: 1\n")
    metrics = run(tmp_path, "pose", "--config", str(tmp_path / "pose.yaml"), "--pop-size", "4", "--max-steps", "8")
    cfg = read_json(tmp_path / "pose" / "config.json")
    assert (cfg["filter"], cfg["pf_model"], cfg["track"]) == ("pf", "pose", "oval")
    env = car_env("pose", 2, track="oval", angle_noise=5.0, distance_noise=10.0, max_steps=8)
    assert type(env.transform.model).__name__ == "PoseFilterModel" and env.base_env.track.name == "oval"
    assert metrics["generations"] == 1 and np.isfinite(metrics["best"])


# ------------------------------------------------------------------------------------------------
# runs that cannot be turned against their user, or lost
# ------------------------------------------------------------------------------------------------


class _Payload:
    """Unpickling this writes a file: what a crafted checkpoint would do."""

    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (open, (self.target, "w"))


def test_crafted_pickle_checkpoint_is_refused_and_runs_nothing(tmp_path, finished_run, capsys):
    out = copy_run(finished_run, tmp_path)
    target = tmp_path / "pwned"
    for name in ("checkpoint.pt", "checkpoint.prev.pt"):
        state = load_tensors(out / name)
        state["population"]["genomes"][0] = _Payload(str(target))
        torch.save(state, out / name)  # a full pickle, as a crafted file would be
    line = one_line_exit(capsys, ["--resume", str(out)])
    assert "refused" in line and "checkpoint" in line and not target.exists()
    assert not any(w in line for w in ("weights_only", "can still be loaded", "trust"))  # no advice to load it


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage"])
def test_broken_checkpoint_falls_back_to_the_previous_one_or_names_the_file(tmp_path, finished_run, capsys, damage):
    out = copy_run(finished_run, tmp_path)
    data = (out / "checkpoint.pt").read_bytes()
    broken = {"empty": b"", "truncated": data[: len(data) // 2], "garbage": os.urandom(500)}[damage]
    (out / "checkpoint.pt").write_bytes(broken)
    (out / "metrics.json").unlink()
    if damage == "truncated":  # checkpoint.prev.pt is intact: resume from it (generation 1), and say so
        metrics = tn.main(["--resume", str(out), "--quiet", "--no-plots"])
        err = capsys.readouterr().err
        assert "checkpoint.pt" in err and "previous checkpoint" in err and len(err.strip().splitlines()) == 1
        assert (metrics["first_generation"], metrics["generations_run"]) == (1, 1)
        assert strip(metrics) == strip(finished_run[1])
    else:
        (out / "checkpoint.prev.pt").unlink()
        line = one_line_exit(capsys, ["--resume", str(out)])
        assert str(out / "checkpoint.pt") in line


@pytest.mark.parametrize("name, damage", [("config.json", b""), ("config.json", b'{"filter": "no'),
                                          ("config.json", b"\x00\xff garbage")])
def test_broken_config_file_is_one_line_naming_it(tmp_path, finished_run, capsys, name, damage):
    out = copy_run(finished_run, tmp_path)
    (out / name).write_bytes(damage)
    assert str(out / name) in one_line_exit(capsys, ["--resume", str(out)])


def test_broken_metrics_marks_the_run_unfinished_and_resume_rewrites_it(tmp_path, finished_run):
    out = copy_run(finished_run, tmp_path)
    (out / "metrics.json").write_text('{"best": 1')
    assert not experiments.RunDir(out).finished()
    metrics = tn.main(["--resume", str(out), "--quiet", "--no-plots"])
    assert metrics["generations_run"] == 0 and strip(metrics) == strip(finished_run[1])
    assert read_json(out / "metrics.json") == metrics


@pytest.mark.parametrize("key, value, match", [("filter", "pf", "'filter'"), ("seed", 5, "'seed'"),
                                               ("generations", "many", "'generations'"),
                                               ("angle_noise", [1], "'angle_noise'")])
def test_edited_config_is_refused_naming_the_key(tmp_path, finished_run, capsys, key, value, match):
    out = copy_run(finished_run, tmp_path)
    cfg = read_json(out / "config.json")
    (out / "config.json").write_text(json.dumps(cfg | {key: value}))
    assert match in one_line_exit(capsys, ["--resume", str(out)])


def test_resume_refuses_a_flag_that_changes_the_experiment(tmp_path, finished_run, capsys):
    out = copy_run(finished_run, tmp_path)
    line = one_line_exit(capsys, ["--resume", str(out), "--filter", "pf"])
    assert "--filter 'pf'" in line and "config.json" in line


@pytest.mark.parametrize("flags, match", [
    (["--device", "cuda"], "--device"), (["--device", "tpu"], "--device"), (["--threads", "-1"], "--threads"),
    (["--seed", "-1"], "--seed"), (["--seed", str(2**31)], "--seed"), (["--generations", "41"], "--generations"),
    (["--generations", "0"], "--generations"), (["--pop-size", "1"], "--pop-size"), (["--filter", "ukf"], "--filter"),
    (["--angle-noise", "nan"], "--angle-noise"), (["--track", "nosuch"], "track"),
    (["--neat-config", "missing.ini"], "missing.ini"),
    (["--seeds", "3", "1", "3"], "--seeds 3 1 3: seed 3 appears twice"),
    (["--seeds", "1", "-1"], "--seeds"), (["--seeds", str(2**31)], "--seeds"), (["--seeds"], "--seeds"),
    (["--seed", "1", "--seeds", "2", "3"], "--seeds: not allowed with argument --seed"),
])
def test_bad_cli_value_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, flags, match):
    out = tmp_path / "run"
    assert match in one_line_exit(capsys, ["--out", str(out), *flags])
    assert not out.exists()


def test_bad_out_and_config_files_are_one_line(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert "--out" in one_line_exit(capsys, ["--out", str(a_file)])
    assert "--out" in one_line_exit(capsys, ["--out", str(a_file / "sub")])  # cannot be created
    broken = tmp_path / "broken.yaml"
    broken.write_text("generations: [1, 2\n")
    assert "--config" in one_line_exit(capsys, ["--config", str(broken), "--out", str(tmp_path / "r")])
    broken.write_text("generation: 3\n")
    assert "'generation'" in one_line_exit(capsys, ["--config", str(broken), "--out", str(tmp_path / "r")])
    broken.write_text("generations: 0\n")
    assert "'generations' holds 0" in one_line_exit(capsys, ["--config", str(broken), "--out", str(tmp_path / "r")])
    broken.write_text("dtype: float16\n")
    assert "'dtype' holds \"float16\"" in one_line_exit(capsys, ["--config", str(broken), "--out", str(tmp_path / "r")])
    ini = tmp_path / "broken.ini"
    ini.write_text("[NEAT]\npop_size = thirty\n")
    assert "bad NEAT config" in one_line_exit(capsys, ["--neat-config", str(ini), "--out", str(tmp_path / "r")])
    wrong = ["--neat-config", str(write_config(tmp_path, DefaultGenome__num_inputs=6)), "--out", str(tmp_path / "r")]
    assert "num_inputs = 6, expected 5" in one_line_exit(capsys, wrong)
    assert not (tmp_path / "r").exists()


def test_new_run_into_another_runs_directory_is_refused_unless_overwrite(tmp_path, finished_run, capsys):
    out = copy_run(finished_run, tmp_path)
    before = (out / "metrics.json").read_bytes()
    assert "--overwrite" in one_line_exit(capsys, ["--out", str(out), *TINY, "--generations", "1"])
    assert (out / "metrics.json").read_bytes() == before
    metrics = tn.main(["--out", str(out), *TINY, "--generations", "1", "--overwrite"])
    assert metrics["generations"] == 1 and read_json(out / "config.json")["generations"] == 1


def test_a_run_directory_another_process_holds_is_refused_and_nothing_is_written(tmp_path, finished_run, capsys):
    out = copy_run(finished_run, tmp_path)
    before = snapshot(out)
    with lock_held_elsewhere(out) as holder:  # the run is still going, in another process
        assert f"pid {holder.pid}" in one_line_exit(capsys, ["--resume", str(out), "--generations", "3"])
        assert f"pid {holder.pid}" in one_line_exit(capsys, ["--out", str(out), *TINY, "--generations", "1",
                                                             "--overwrite"])
        assert snapshot(out) == before
    seeds = tmp_path / "seeds"
    for held in (seeds, seeds / "seed-2"):  # a run of several seeds: their directory and each seed's
        with lock_held_elsewhere(held) as holder:
            line = one_line_exit(capsys, ["--out", str(seeds), *SMALL, "--seeds", "1", "2", "--generations", "1"])
            assert f"pid {holder.pid}" in line and str(held) in line
        assert snapshot(seeds) == {}


@pytest.mark.parametrize("wrong", ["a list", "no population", "history of other rows", "rng of another run"])
def test_a_loadable_checkpoint_of_the_wrong_structure_falls_back_to_the_previous(tmp_path, finished_run, capsys,
                                                                                  wrong):
    out = copy_run(finished_run, tmp_path)
    state = load_tensors(out / "checkpoint.pt")
    rng = {**state["rng"], "generators": {}}
    bad = {"a list": [1, 2], "no population": {**state, "population": {"format": "something else"}},
           "history of other rows": {**state, "history": [{"best": "high"}]},
           "rng of another run": {**state, "rng": rng}}[wrong]
    torch.save(bad, out / "checkpoint.pt")  # a valid torch file, but not a checkpoint of this run
    (out / "metrics.json").unlink()
    metrics = tn.main(["--resume", str(out), "--quiet", "--no-plots"])
    err = capsys.readouterr().err
    assert "checkpoint.pt" in err and "previous checkpoint" in err and len(err.strip().splitlines()) == 1
    assert (metrics["first_generation"], metrics["generations_run"]) == (1, 1)
    assert strip(metrics) == strip(finished_run[1])


@pytest.mark.parametrize("key, value, match", [
    ("dtype", "float16", ["'dtype'", "float16"]),
    ("generations", None, ["'generations'", "missing"]),  # None: the key deleted
    ("pop_size", "8", ["'pop_size'", '"8"']),
    ("filter_map_shift", [0, "--seed=7"], ["'filter_map_shift[1]'", "--seed=7"]),
    ("neat", {"NEAT": {"pop_size": "8\n[DefaultGenome]\nnum_inputs = 6"}}, ["'neat.NEAT.pop_size'", "one-line"]),
    ("input_scale", 0, ["'input_scale'"]),
    ("pop_size", 2000000000, ["pop_size 2000000000", "memory"]),
])
def test_a_malformed_config_json_is_one_line_before_anything_runs(tmp_path, finished_run, capsys, key, value, match):
    out = copy_run(finished_run, tmp_path)
    cfg = read_json(out / "config.json")
    if value is None:
        del cfg[key]
    else:
        cfg[key] = value
    (out / "config.json").write_text(json.dumps(cfg))
    before = snapshot(out)
    line = one_line_exit(capsys, ["--resume", str(out)])
    assert "config.json" in line and all(w in line for w in match), line
    assert snapshot(out) == before


def test_another_trainers_run_directory_is_one_line(tmp_path, finished_run, capsys):
    from trainers import dqn, qtable

    out = copy_run(finished_run, tmp_path)
    before = snapshot(out)
    for trainer, prog in ((qtable, "python -m trainers.qtable"), (dqn, "python -m trainers.dqn")):
        line = expect_one_line_exit(capsys, trainer.main, prog, ["--resume", str(out)])
        assert f"not a config of {prog}" in line and "config.json" in line
    assert snapshot(out) == before


def test_a_read_only_run_directory_is_refused_before_evolving(tmp_path, finished_run, capsys, monkeypatch):
    out = copy_run(finished_run, tmp_path)
    deny_writes(monkeypatch, out)
    before = snapshot(out)
    line = one_line_exit(capsys, ["--resume", str(out), "--generations", "3"])
    assert str(out) in line and "read-only" in line and snapshot(out) == before


@pytest.mark.parametrize("flags, match", [
    (["--pop-size", "2000000000"], ["pop_size 2000000000", "memory"]),
    (["--episodes-per-genome", "2000000000"], ["episodes_per_genome 2000000000", "memory"]),
    (["--retest-episodes", "2000000000"], ["retest_episodes 2000000000", "memory"]),
    (["--threads", "10000"], ["--threads", "10000"]),
])
def test_a_run_that_cannot_fit_or_oversubscribes_the_machine_is_one_line(tmp_path, capsys, flags, match):
    line = one_line_exit(capsys, ["--out", str(tmp_path / "run"), *TINY, *flags])
    assert all(w in line for w in match), line
    assert not (tmp_path / "run").exists()


def test_config_file_values_are_values_not_command_line_words(tmp_path, capsys):
    (tmp_path / "c.yaml").write_text("filter_map_shift: [2, -3]\ngenerations: 1\ntrack: --seed=7\n")
    line = one_line_exit(capsys, ["--config", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "run"), *TINY])
    assert "--seed=7" in line and "track" in line  # the track's name, refused by the env, not a flag
    (tmp_path / "c.yaml").write_text("filter_map_shift: [2, -3]\ngenerations: 1\n")
    tn.main(["--config", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "run"), *TINY])
    assert read_json(tmp_path / "run" / "config.json")["filter_map_shift"] == [2, -3]


def test_ctrl_c_ends_a_run_with_one_line_naming_the_resume_command_exit_130(tmp_path):
    out = tmp_path / "run"
    argv = ["--out", str(out), "--max-steps", "300", "--pop-size", "30", "--episodes-per-genome", "3",
            "--generations", "40", "--quiet", "--no-plots"]
    proc = subprocess.Popen([sys.executable, "-m", "trainers.neat", *argv], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env=os.environ | {"OMP_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + 180
        while not (out / "checkpoint.pt").is_file():
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=180)
    finally:
        proc.kill()
        proc.wait()
    lines = err.strip().splitlines()
    assert proc.returncode == 130 and len(lines) == 1 and "Traceback" not in err, err
    assert str(out / "checkpoint.pt") in lines[0] and f"python -m trainers.neat --resume {out}" in lines[0]
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no lock or temporary file left behind


@pytest.mark.parametrize("flags", [["--threads", "-1"], ["--resume", "no/such/run"]])
def test_cli_errors_are_one_line_exit_2_in_a_subprocess(tmp_path, flags):
    proc = subprocess.run([sys.executable, "-m", "trainers.neat", *flags], cwd=tmp_path, capture_output=True,
                          text=True, env=os.environ | {"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("python -m trainers.neat: error: ") and flags[1] in proc.stderr
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------------------------------------
# the sweep driver
# ------------------------------------------------------------------------------------------------


def test_sweep_units_name_every_track_car_setting_level_and_arm_and_pass_the_car_flags(tmp_path):
    cars = {"deterministic": {}, "actuation": {"--heading-noise": 1.0, "--start-spread": 10.0}}
    units = experiments.neat_sweep_units(tmp_path, seeds=[3, 4], levels=[[20, 50]], filters=["dead-reckoning", "pose"],
                                         cars=cars, tracks=["default", "maps/drawn.png"])
    assert [u.out.name for u in units] == [
        "dead-reckoning-a20-d50", "pose-a20-d50", "dead-reckoning-a20-d50-actuation", "pose-a20-d50-actuation",
        "dead-reckoning-a20-d50-drawn", "pose-a20-d50-drawn", "dead-reckoning-a20-d50-actuation-drawn",
        "pose-a20-d50-actuation-drawn"]
    actuated = units[3]
    assert (actuated.meta["car"], actuated.meta["track"], actuated.meta["filter"]) == ("actuation", "default", "pose")
    argv = " ".join(actuated.argv)
    assert "--filter pf --pf-model pose" in argv and "--heading-noise 1.0 --start-spread 10.0" in argv
    assert "--seeds 3 4" in argv and "--track default" in argv and "--heading-noise" not in " ".join(units[1].argv)
    with pytest.raises(ValueError, match="'ukf'"):
        experiments.neat_sweep_units(tmp_path, filters=["ukf"])


def test_sweep_runs_every_arm_and_level_with_the_seeds_side_by_side_and_reuses_finished_units(tmp_path):
    out = tmp_path / "sweep"
    flags = ["--generations", "2", "--max-steps", "8", "--pop-size", "4", "--episodes-per-genome", "1",
             "--retest-episodes", "2"]
    arms = ["none", "pf", "pose"]

    def sweep():
        return experiments.neat_sweep(out, seeds=[0, 1], levels=[[5, 10]], filters=arms, flags=flags, progress=False,
                                      cars={"deterministic": {}}, tracks=["default"])

    summary = sweep()
    assert {u["status"] for u in summary["units"].values()} == {"done"} and len(summary["units"]) == 3
    assert [(r["level"], r["filter"], r["runs"], r["failed"]) for r in summary["table"]] == [
        ("5/10", arm, 2, 0) for arm in arms]
    row = summary["table"][0]
    metrics = [read_json(out / "none-a5-d10" / f"seed-{k}" / "metrics.json") for k in (0, 1)]
    assert row["retest_higher"]["mean"] == pytest.approx(sum(m["retest"]["higher"]["mean"] for m in metrics) / 2)
    assert row["higher_noise"] == [30, 75]
    for arm, model in (("pf", "radar"), ("pose", "pose")):
        config = read_json(out / f"{arm}-a5-d10" / "seed-1" / "config.json")
        assert (config["filter"], config["pf_model"], config["seed"]) == ("pf", model, 1)
    for name in ("sweep.json", "fitness-a5-d10.png", "retest.png"):
        assert (out / name).is_file(), name
    again = sweep()
    assert {u["status"] for u in again["units"].values()} == {"reused"} and again["table"] == summary["table"]
    # one seed's run lost its last file: the unit resumes the seeds' run from their checkpoints, which evolves
    # nothing again (only the winners' re-tests, which draw what they drew) and gives the same numbers
    runs = [out / "pf-a5-d10" / f"seed-{k}" for k in (0, 1)]
    before = [(history(run), read_json(run / "metrics.json")) for run in runs]
    (runs[1] / "metrics.json").unlink()
    resumed = sweep()
    assert resumed["units"]["neat/pf-a5-d10"]["status"] == "done" and resumed["table"] == summary["table"]
    for run, (hist, metrics) in zip(runs, before):
        again = read_json(run / "metrics.json")
        assert history(run) == hist and again["generations_run"] == 0
        assert {k: v for k, v in again.items() if k not in TIMING} == {
            k: v for k, v in metrics.items() if k not in TIMING}
    # a seed that never reached a checkpoint: --resume would fail on it, so the unit runs its seeds again
    for name in ("metrics.json", "checkpoint.pt", "checkpoint.prev.pt"):
        (runs[1] / name).unlink(missing_ok=True)
    restarted = sweep()
    assert restarted["units"]["neat/pf-a5-d10"]["status"] == "done" and restarted["table"] == summary["table"]
    last = (out / "pf-a5-d10" / "unit.log").read_text().split("$ python -m trainers.neat")[-1].splitlines()[0]
    assert "--overwrite" in last and "--resume" not in last
    assert [read_json(run / "metrics.json")["generations_run"] for run in runs] == [2, 2]


# ------------------------------------------------------------------------------------------------
# several seeds side by side in one batched env
# ------------------------------------------------------------------------------------------------


def same_run(a: Path, b: Path, ignore=("wall_s", "seconds_per_generation")) -> None:
    """``a`` and ``b`` hold the same run: the same files, equal but for the timings (and the metrics ``ignore``)."""
    for name in ("config.json", "neat.ini", "winner.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert history(a) == history(b)
    assert {k: v for k, v in read_json(a / "metrics.json").items() if k not in ignore} == {
        k: v for k, v in read_json(b / "metrics.json").items() if k not in ignore}
    assert np.array_equal(np.load(a / "winner_trajectory.npy"), np.load(b / "winner_trajectory.npy"))
    ca, cb = (load_tensors(d / "checkpoint.pt") for d in (a, b))
    assert ca["population"] == cb["population"] and ca["config"] == cb["config"]
    for key in ("torch", "python", "numpy", "generators"):  # every RNG state, each seed's own
        assert str(ca["rng"][key]) == str(cb["rng"][key]), key


def test_seeds_side_by_side_equal_their_runs_alone_even_killed_between_their_checkpoints(tmp_path, monkeypatch,
                                                                                        capsys):
    flags = [*SMALL, *NOISELESS, "--generations", "3"]
    metrics = tn.main(["--out", str(tmp_path / "multi"), *flags, "--seeds", "5", "4"])
    assert sorted(metrics) == [4, 5] and sorted(p.name for p in (tmp_path / "multi").iterdir()) == ["seed-4", "seed-5"]
    random.seed(99), torch.manual_seed(99)  # runs draw from their own RNGs, not from the process's
    for k in (4, 5):
        alone = tn.main(["--out", str(tmp_path / f"alone-{k}"), *flags, "--seed", str(k)])
        same_run(tmp_path / "multi" / f"seed-{k}", tmp_path / f"alone-{k}")
        assert strip(metrics[k]) == strip(alone) and metrics[k]["generations_run"] == 3
    assert history(tmp_path / "multi" / "seed-4") != history(tmp_path / "multi" / "seed-5")

    # killed after seed 4 saved generation 1 and before seed 5 did: the seeds resume one generation apart
    real, saved = experiments.RunDir.save_checkpoint, []

    def dies_in_the_fourth_save(self, state):
        if len(saved) == 3:
            raise KeyboardInterrupt
        saved.append(self.path.name)
        real(self, state)

    monkeypatch.setattr(experiments.RunDir, "save_checkpoint", dies_in_the_fourth_save)
    with pytest.raises(KeyboardInterrupt):
        tn.main(["--out", str(tmp_path / "part"), *flags, "--seeds", "4", "5"])
    monkeypatch.undo()
    assert saved == ["seed-4", "seed-5", "seed-4"]
    resumed = tn.main(["--resume", str(tmp_path / "part"), "--quiet", "--no-plots"])
    assert [(resumed[k]["first_generation"], resumed[k]["generations_run"]) for k in (4, 5)] == [(2, 1), (1, 2)]
    for k in (4, 5):
        same_run(tmp_path / "part" / f"seed-{k}", tmp_path / "multi" / f"seed-{k}", ignore=TIMING)

    # a resume keeps its seeds; --seed and --seeds belong to runs of one and of several seeds
    part = str(tmp_path / "part")
    assert "--seeds 4 6" in one_line_exit(capsys, ["--resume", part, "--seeds", "4", "6"])
    assert "--seed 9" in one_line_exit(capsys, ["--resume", part, "--seed", "9"])
    assert "--seeds" in one_line_exit(capsys, ["--resume", str(tmp_path / "alone-4"), "--seeds", "4"])
    assert "--overwrite" in one_line_exit(capsys, ["--out", part, *flags, "--seeds", "4", "7"])
    assert "one seed" in one_line_exit(capsys, ["--out", str(tmp_path / "alone-4"), *flags, "--seeds", "4", "7"])
    assert not (tmp_path / "part" / "seed-7").exists()
    cfg = read_json(tmp_path / "part" / "seed-5" / "config.json")
    (tmp_path / "part" / "seed-5" / "config.json").write_text(json.dumps(cfg | {"filter": "pf"}))
    assert "seed-5/config.json: key 'filter' differs" in one_line_exit(capsys, ["--resume", part])


def test_seeds_kill_and_resume_equals_uninterrupted_with_the_filter(tmp_path, monkeypatch):
    flags = [*SMALL, "--generations", "3", "--filter", "pf", "--seeds", "4", "5"]
    tn.main(["--out", str(tmp_path / "full"), *flags])
    real, calls = nb.Evaluator.returns, []

    def killed_in_generation_2(self, groups, *args, **kwargs):
        calls.append([len(group) for group in groups])
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(self, groups, *args, **kwargs)

    monkeypatch.setattr(nb.Evaluator, "returns", killed_in_generation_2)
    with pytest.raises(KeyboardInterrupt):
        tn.main(["--out", str(tmp_path / "part"), *flags])
    monkeypatch.undo()
    assert calls == [[8, 8]] * 3  # both seeds' populations in each evaluation
    random.seed(99), torch.manual_seed(99)
    resumed = tn.main(["--resume", str(tmp_path / "part"), "--quiet", "--no-plots"])
    for k in (4, 5):
        assert (resumed[k]["first_generation"], resumed[k]["generations_run"]) == (2, 1)
        same_run(tmp_path / "part" / f"seed-{k}", tmp_path / "full" / f"seed-{k}", ignore=TIMING)


def test_seeds_side_by_side_with_noise_and_the_filter_equal_their_runs_alone(tmp_path):
    flags = [*SMALL, "--generations", "3", "--filter", "pf", "--angle-noise", "20", "--distance-noise", "50"]
    tn.main(["--out", str(tmp_path / "multi"), *flags, "--seeds", "4", "5", "6"])
    for k in (4, 6):
        tn.main(["--out", str(tmp_path / f"alone-{k}"), *flags, "--seed", str(k)])
        same_run(tmp_path / "multi" / f"seed-{k}", tmp_path / f"alone-{k}")


@pytest.mark.parametrize("arm, pop", [("none", 16), ("pf", 16), ("pose", 6)])
def test_side_by_side_returns_and_poses_per_seed_equal_those_alone(arm, pop):
    """Each seed's block of cars has its own generators (``torchpf.BlockGenerators``) for the env's noise and the
    filter's draws, so its returns and trajectories side by side are bit for bit those of its cars alone; one
    stream for the whole batch (the first seed's) gives other draws, and other returns."""
    seeds, configs_ = [3, 4, 5], [ns.load_config() for _ in range(3)]
    for config in configs_:
        config.pop_size = pop
    groups = [list(neat.Population(config, seed=k).population.values()) for k, config in zip(seeds, configs_)]
    factory = functools.partial(car_env, arm, angle_noise=20.0, distance_noise=50.0, max_steps=40)
    evaluator = nb.Evaluator(factory, 2, 40, 30.0)
    side = evaluator.returns(groups, configs_[0], seeds, record_pose=True)
    for (returns, poses), group, config, k in zip(side, groups, configs_, seeds):
        [(alone, alone_poses)] = evaluator.returns([group], config, [k], record_pose=True)
        assert torch.equal(returns, alone) and torch.equal(poses, alone_poses)
    blocks = nb.seed_blocks
    try:  # the whole batch on the first seed's streams: the second seed's cars drive other noise
        nb.seed_blocks = lambda env, seeds_, sizes: nb.seed_env(env, seeds_[0])
        one_stream = evaluator.returns(groups, configs_[0], seeds, record_pose=True)
    finally:
        nb.seed_blocks = blocks
    assert not any(torch.equal(mixed[1], own[1]) for mixed, own in zip(one_stream[1:], side[1:]))


def test_the_learned_filter_needs_its_model_file_and_refuses_a_bad_one(tmp_path, capsys):
    out = tmp_path / "run"
    line = one_line_exit(capsys, ["--filter", "pf", "--pf-model", "learned", "--out", str(out), *TINY])
    assert "radar_model" in line and not out.exists()
    (tmp_path / "model.pt").write_bytes(b"not a model")
    line = one_line_exit(capsys, ["--filter", "pf", "--pf-model", "learned", "--radar-model",
                                  str(tmp_path / "model.pt"), "--out", str(out), *TINY])
    assert "model.pt" in line and not out.exists()


def test_spawn_counts_reach_the_population_where_neats_single_trimming_pass_gives_up():
    ours, theirs = object.__new__(ns.ExactSpawnReproduction), object.__new__(neat.DefaultReproduction)
    with pytest.raises(RuntimeError, match="Internal error adjusting spawn counts"):
        theirs._adjust_spawn_exact([8] * 5, 30, 3)  # five species of 8 for 30 need two passes
    assert ours._adjust_spawn_exact([8] * 5, 30, 3) == [6] * 5
    rng = random.Random(0)
    for _ in range(300):  # where neat's own pass suffices, the counts are neat's
        case, pop = [rng.randint(3, 14) for _ in range(rng.randint(1, 9))], rng.randint(27, 60)
        got = ours._adjust_spawn_exact(list(case), pop, 3)
        assert sum(got) == pop or len(case) * 3 > pop and got == case, (case, pop, got)
        assert min(got) >= 3
        try:
            assert got == theirs._adjust_spawn_exact(list(case), pop, 3)
        except RuntimeError:
            pass
    assert ns.load_config().reproduction_type is ns.ExactSpawnReproduction

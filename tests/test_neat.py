"""Tests of trainers/neat.py: the batched networks against neat-python, the config checks, the
species guard, and short training runs (improvement, resume = uninterrupted)."""

from __future__ import annotations

import configparser
import random

import neat
import pytest
import torch
from neat.genes import DefaultConnectionGene, DefaultNodeGene

import configs
from trainers import neat as tn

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
        DefaultGenome__activation_options=" ".join(tn.ACTIVATIONS),
        DefaultGenome__activation_mutate_rate=0.4,
        DefaultGenome__aggregation_options=" ".join(tn.AGGREGATIONS),
        DefaultGenome__aggregation_mutate_rate=0.4,
        DefaultGenome__enabled_mutate_rate=0.2,
        DefaultGenome__response_mutate_rate=0.3,
        DefaultGenome__response_mutate_power=0.3,
        DefaultGenome__node_add_prob=0.4,
        DefaultGenome__node_delete_prob=0.05,
    )
    config, _ = tn.load_config(path)
    return config


def neat_outputs(genome, config, x):
    """neat-python's own FeedForwardNetwork on every row of ``x [B, I]`` -> ``[B, O]`` float64."""
    net = neat.nn.FeedForwardNetwork.create(genome, config)
    return torch.tensor([net.activate(row) for row in x.tolist()], dtype=torch.float64)


def random_fitness(genomes, config):
    for _, g in genomes:
        g.fitness = random.random()


def assert_matches_neat(genomes, config, x, atol, dtype=torch.float64):
    net = tn.BatchedFeedForwardNetwork.create(genomes, config, dtype=dtype)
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
    depth = max(len(tn.feed_forward_layers(config.genome_config.input_keys, config.genome_config.output_keys,
                                           [c.key for c in g.connections.values() if c.enabled])[0])
                for g in genomes)
    assert hidden > 30 and disabled > 10 and len(activations) > 12 and len(aggregations) == 7 and depth >= 3
    gen = torch.Generator().manual_seed(0)
    x = 2.0 * torch.randn(len(genomes), 6, 5, generator=gen, dtype=torch.float64)
    assert_matches_neat(genomes, config, x, atol=1e-9)
    assert_matches_neat(genomes, config, x, atol=1e-4, dtype=torch.float32)


def test_batched_equals_neat_on_paper_config_float32():
    config, _ = tn.load_config()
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
    out = tn.BatchedFeedForwardNetwork.create(genomes, config)(x)
    assert torch.allclose(out[0], out[0, :1].expand_as(out[0]))


def test_batched_network_rejects_unsupported_functions_and_bad_inputs(tmp_path):
    config = all_functions_config(tmp_path)
    genome = _hand_built_genomes(config)[1]
    config.genome_config.add_activation("wiggle", lambda z: z + 1.0)
    genome.nodes[10].activation = "wiggle"
    with pytest.raises(ValueError, match="activation 'wiggle'"):
        tn.BatchedFeedForwardNetwork.create([genome], config)
    genome.nodes[10].activation = "tanh"
    config.genome_config.aggregation_function_defs.add("sum", lambda xs: sum(xs) + 1.0)  # a custom 'sum'
    with pytest.raises(ValueError, match="aggregation 'sum'"):
        tn.BatchedFeedForwardNetwork.create([genome], config)

    config, _ = tn.load_config()
    population = neat.Population(config, seed=0)
    net = tn.BatchedFeedForwardNetwork.create(list(population.population.items()), config)
    with pytest.raises(ValueError, match=r"inputs must have shape \[P=30, B, I=5\]"):
        net(torch.zeros(30, 2, 4))
    with pytest.raises(ValueError, match="no genomes"):
        tn.BatchedFeedForwardNetwork.create([], config)


# ------------------------------------------------------------------------------------------------
# config checks and the species guard
# ------------------------------------------------------------------------------------------------


def test_paper_values_in_config():
    config, settings = tn.load_config()
    gc, rc = config.genome_config, config.reproduction_config
    assert (gc.num_inputs, gc.num_outputs, config.pop_size) == (5, 4, 30)
    assert gc.activation_default == "tanh" and rc.elitism == 3 and rc.survival_threshold == 0.2
    assert (gc.conn_add_prob, gc.conn_delete_prob, gc.node_add_prob, gc.node_delete_prob) == (0.5, 0.5, 0.2, 0.2)
    assert config.species_set_config.compatibility_threshold == 2.0
    assert gc.single_structural_mutation is False and gc.initial_connection == "full"
    assert config.seed is None and settings["generations"] == 20
    assert config.species_set_type is tn.BoundedSpeciesSet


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
        tn.load_config(path)


def test_cli_bad_config_is_one_line_without_traceback(tmp_path, capsys):
    path = tmp_path / "broken.ini"
    path.write_text("[NEAT]\npop_size = thirty\n")
    assert tn.main(["--config", str(path), "--out", str(tmp_path / "run"), "--threads", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: bad NEAT config") and "\n" not in err and "Traceback" not in err
    assert tn.main(["--config", str(tmp_path / "missing.ini"), "--threads", "0"]) == 2
    assert "does not exist" in capsys.readouterr().err
    wrong = write_config(tmp_path, DefaultGenome__num_inputs=6)
    assert tn.main(["--config", str(wrong), "--threads", "0"]) == 2
    assert "num_inputs = 6, expected 5" in capsys.readouterr().err


def test_species_guard_keeps_pop30_elitism3_alive(tmp_path):
    # compatibility threshold 0: every genome founds its own species, far beyond 30 // 3 = 10
    path = write_config(tmp_path, DefaultSpeciesSet__compatibility_threshold=0.0)
    config, _ = tn.load_config(path)
    config.species_set_type = neat.DefaultSpeciesSet  # neat-python as shipped: crashes
    with pytest.raises(RuntimeError, match="Configuration conflict"):
        neat.Population(config, seed=0).run(random_fitness, 3)
    config, _ = tn.load_config(path)  # guarded
    population = neat.Population(config, seed=0)
    population.run(random_fitness, 6)
    assert len(population.population) == 30
    assert 1 <= len(population.species.species) <= 10
    members = [gid for s in population.species.species.values() for gid in s.members]
    assert sorted(members) == sorted(population.population)  # every genome in exactly one species


def test_species_guard_changes_nothing_when_species_fit():
    runs = []
    for species_type in (neat.DefaultSpeciesSet, tn.BoundedSpeciesSet):
        config, _ = tn.load_config()  # fresh: the genome config carries the node id counter
        config.species_set_type = species_type
        population = neat.Population(config, seed=11)
        population.run(random_fitness, 5)
        runs.append({k: {gid for gid in s.members} for k, s in population.species.species.items()})
    assert runs[0] == runs[1]


# ------------------------------------------------------------------------------------------------
# training runs on the car (short: few steps, small populations)
# ------------------------------------------------------------------------------------------------


def _run(tmp_path, name, *extra):
    args = tn.parse_args(["--out", str(tmp_path / name), "--no-plots", *extra])
    return tn.train(args)


def test_short_run_improves_best_fitness_and_saves_its_files(tmp_path):
    result = _run(tmp_path, "improve", "--generations", "5", "--max-steps", "50", "--pop-size", "16",
                  "--episodes-per-genome", "1", "--seed", "1")
    best = [r["best"] for r in result["history"]]
    assert len(best) == 5 and best[-1] > best[0]
    out = tmp_path / "improve"
    for name in ("stats.json", "stats.csv", "winner.pkl", "winner_network.json", "summary.json", "neat.ini"):
        assert (out / name).is_file(), name
    assert len(list((out / "checkpoints").glob("checkpoint-*.pkl.gz"))) == 5
    assert not list((out / "checkpoints").glob("*.tmp"))


def test_resume_equals_uninterrupted_run(tmp_path):
    common = ["--max-steps", "40", "--episodes-per-genome", "2", "--angle-noise", "5",
              "--distance-noise", "10", "--pop-size", "8", "--seed", "4"]
    full = _run(tmp_path, "full", *common, "--generations", "4")
    _run(tmp_path, "part", *common, "--generations", "2")
    resumed = tn.train(tn.parse_args(["--resume", str(tmp_path / "part"), "--generations", "4", "--no-plots"]))

    def strip(history):
        return [{k: v for k, v in row.items() if k != "seconds"} for row in history]

    assert strip(resumed["history"]) == strip(full["history"])
    assert str(resumed["winner"]) == str(full["winner"]) and resumed["winner"].fitness == full["winner"].fitness
    pop_full, _ = tn.restore_checkpoint(tmp_path / "full" / "checkpoints" / "checkpoint-4.pkl.gz")
    pop_resumed, _ = tn.restore_checkpoint(tmp_path / "part" / "checkpoints" / "checkpoint-4.pkl.gz")
    assert {k: str(g) for k, g in pop_full.population.items()} == {
        k: str(g) for k, g in pop_resumed.population.items()
    }

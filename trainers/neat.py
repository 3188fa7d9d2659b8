"""NEAT on the car task, the whole population evaluated as one batch (paper: NEAT section; SPEC
"trainers/neat", issue 6).

neat-python 2.0.0 does the evolution as it is (``Population``, speciation, reproduction,
stagnation, reporters); only the evaluation is ours. Each generation every genome is compiled into
tensors by :class:`BatchedFeedForwardNetwork` and the population drives at once in ONE batched
``envs.car.CarEnv`` of batch ``P * K`` (``K`` episodes per genome, each with its own noise draws),
raw or through ``TransformedEnv(env, ParticleFilterTransform())``. A genome's fitness is its mean
episode return.

Run::

    python -m trainers.neat --filter none --generations 20 --angle-noise 20 --distance-noise 50
    python -m trainers.neat --filter pf --out runs/neat-pf --seed 1
    python -m trainers.neat --resume runs/neat-pf            # continue from the last checkpoint
    python -m trainers.neat --sweep --out runs/neat-sweep     # the paper's noise sweep

Choices made here (SPEC is silent):
- The network is neat-python's ``FeedForwardNetwork`` computed batched: same layers (from
  ``neat.graphs.feed_forward_layers``), same activation clamps (neat's ``tanh`` is ``tanh(2.5 z)``).
- Pitfall 3 of neat-python 2.0 (more species than ``pop_size // max(elitism, min_species_size)``
  crashes reproduction) is guarded by :class:`BoundedSpeciesSet`, which merges the smallest species
  into its nearest neighbour until the species fit; it changes nothing when they already fit.
- Every generation the env (and the filter) are re-seeded from a seed drawn from the evaluator's own
  ``torch.Generator`` (seeded by ``--seed``); the checkpoint keeps its state with the torch and
  Python RNGs, so a resumed run draws exactly the noise an uninterrupted one does.
- Inputs are the 5 readings (raw, or the filter's estimates) divided by ``radar.input_scale`` of
  ``configs/car.yaml`` (the tutorial's 30 px); the action is the argmax of the 4 outputs.
- Trainer settings that are not neat-python's (generations, episodes per genome, sweep levels,
  re-test noise) live in the ``[trainer]`` section of ``configs/neat.ini``, which neat-python
  ignores; the task's numbers stay in ``configs/car.yaml``.
- ``--threads 1`` by default: the per-step tensors are small, and on a shared 2-core machine a
  second OpenMP thread made each filter step far slower (a 4.5k-element logsumexp: 28-44 ms with 2
  threads under load, 0.1 ms with 1).
"""

from __future__ import annotations

import argparse
import configparser
import csv
import gzip
import json
import math
import os
import pickle
import random
import sys
import time
from collections import defaultdict
from itertools import count
from pathlib import Path

import neat
import neat.activations as neat_act
import neat.aggregations as neat_agg
import torch
from neat.graphs import feed_forward_layers

import configs

# ----------------------------------------------------------------------------------------------
# Batched networks: neat-python's FeedForwardNetwork for P genomes at once
# ----------------------------------------------------------------------------------------------


def _clamp(z, lo, hi):
    return torch.clamp(z, lo, hi)


def _where_positive(z, neg):
    return torch.where(z > 0.0, z, neg)


# Each entry: neat-python's own function (to check the config maps the name to it) and the same
# maths on tensors, clamps included (see neat/activations.py).
ACTIVATIONS = {
    "sigmoid": (neat_act.sigmoid_activation, lambda z: 1.0 / (1.0 + torch.exp(-_clamp(5.0 * z, -60.0, 60.0)))),
    "tanh": (neat_act.tanh_activation, lambda z: torch.tanh(_clamp(2.5 * z, -60.0, 60.0))),
    "sin": (neat_act.sin_activation, lambda z: torch.sin(_clamp(5.0 * z, -60.0, 60.0))),
    "gauss": (neat_act.gauss_activation, lambda z: torch.exp(-5.0 * _clamp(z, -3.4, 3.4) ** 2)),
    "relu": (neat_act.relu_activation, lambda z: _where_positive(z, torch.zeros_like(z))),
    "elu": (neat_act.elu_activation, lambda z: _where_positive(z, torch.exp(torch.clamp(z, max=0.0)) - 1.0)),
    "lelu": (neat_act.lelu_activation, lambda z: _where_positive(z, 0.005 * z)),
    "selu": (
        neat_act.selu_activation,
        lambda z: torch.where(
            z > 0.0,
            1.0507009873554804934193349852946 * z,
            1.0507009873554804934193349852946
            * 1.6732632423543772848170429916717
            * (torch.exp(torch.clamp(z, max=0.0)) - 1.0),
        ),
    ),
    "softplus": (
        neat_act.softplus_activation,
        lambda z: 0.2 * torch.log(1.0 + torch.exp(_clamp(5.0 * z, -60.0, 60.0))),
    ),
    "identity": (neat_act.identity_activation, lambda z: z),
    "clamped": (neat_act.clamped_activation, lambda z: _clamp(z, -1.0, 1.0)),
    # 1/z, with neat-python's 0.0 where Python raises (z == 0, overflow to inf)
    "inv": (
        neat_act.inv_activation,
        lambda z: torch.where((z == 0.0) | torch.isinf(1.0 / z), torch.zeros_like(z), 1.0 / z),
    ),
    "log": (neat_act.log_activation, lambda z: torch.log(torch.clamp(z, min=1e-7))),
    "exp": (neat_act.exp_activation, lambda z: torch.exp(_clamp(z, -60.0, 60.0))),
    "abs": (neat_act.abs_activation, torch.abs),
    "hat": (neat_act.hat_activation, lambda z: torch.clamp(1.0 - torch.abs(z), min=0.0)),
    "square": (neat_act.square_activation, lambda z: z * z),
    "cube": (neat_act.cube_activation, lambda z: z * z * z),
}

AGGREGATIONS = {
    "sum": neat_agg.sum_aggregation,
    "product": neat_agg.product_aggregation,
    "max": neat_agg.max_aggregation,
    "min": neat_agg.min_aggregation,
    "maxabs": neat_agg.maxabs_aggregation,
    "median": neat_agg.median_aggregation,
    "mean": neat_agg.mean_aggregation,
}


def _reduce_padded(name, x, mask, count):
    """Aggregate padded link values ``x [n, D, B]`` (``mask [n, D]``, ``count [n]``) as neat does.

    neat-python gives 1.0 for the product of no inputs and 0.0 for every other empty aggregation.
    """
    m = mask.unsqueeze(-1)
    empty = (count == 0).unsqueeze(-1)
    zero = torch.zeros((), dtype=x.dtype, device=x.device)
    if name == "product":
        return torch.where(m, x, torch.ones_like(x)).prod(1)
    if name == "max":
        return torch.where(empty, zero, torch.where(m, x, -math.inf).amax(1))
    if name == "min":
        return torch.where(empty, zero, torch.where(m, x, math.inf).amin(1))
    if name == "maxabs":
        # Python's max(x, key=abs) keeps the first of equal |x|; argmax returns the first maximum too
        j = torch.where(m, x.abs(), -1.0).argmax(1, keepdim=True)
        return torch.where(empty, zero, x.gather(1, j).squeeze(1))
    if name == "mean":
        s = torch.where(m, x, zero).sum(1)
        return torch.where(empty, zero, s / count.clamp(min=1).unsqueeze(-1).to(x.dtype))
    if name == "median":
        # neat's median2: the middle value, or the mean of the two middle ones
        s = torch.where(m, x, math.inf).sort(1).values
        lo = ((count - 1).clamp(min=0) // 2).view(-1, 1, 1).expand(-1, 1, x.shape[-1])
        hi = (count // 2).clamp(max=x.shape[1] - 1).view(-1, 1, 1).expand(-1, 1, x.shape[-1])
        mid = (s.gather(1, lo) + s.gather(1, hi)).squeeze(1) / 2.0
        return torch.where(empty, zero, mid)
    raise ValueError(f"aggregation {name!r} has no batched reduction")  # unreachable: checked at compile


class BatchedFeedForwardNetwork:
    """neat-python's ``FeedForwardNetwork`` for P genomes at once: inputs ``[P, B, I]`` -> ``[P, B, O]``.

    ``create`` compiles the genomes once (a Python loop over genes, at compile time only). All P
    networks live in one value buffer ``[R, B]`` (rows: the ``P * I`` inputs, one constant-zero row,
    then every evaluated node, grouped by global layer, then by aggregation and activation so that
    each group is a contiguous slice). A call walks the layers: per layer, links are gathered from
    the buffer with one ``index_select``, aggregated (``index_add_`` for ``sum``; padded masked
    reductions for product, max, min, maxabs, mean, median), then ``act(bias + response * agg)`` is
    written back, with no Python loop over genomes.

    Example::

        >>> config, _ = load_config()
        >>> genomes = list(neat.Population(config, seed=0).population.values())
        >>> net = BatchedFeedForwardNetwork.create(genomes, config)
        >>> net(torch.zeros(len(genomes), 8, 5)).shape  # [P, B, O]
        torch.Size([30, 8, 4])
    """

    def __init__(self, num_genomes, num_inputs, num_outputs, num_rows, layers, output_rows, dtype, device):
        self.num_genomes = num_genomes
        self.num_inputs = num_inputs
        self.num_outputs = num_outputs
        self.num_rows = num_rows
        self.layers = layers
        self.output_rows = output_rows
        self.dtype = dtype
        self.device = torch.device(device)

    @staticmethod
    def create(genomes, config, device="cpu", dtype=torch.float64) -> BatchedFeedForwardNetwork:
        """Compile ``genomes`` (genome objects or ``(genome_id, genome)`` pairs) under ``config``."""
        gc = config.genome_config
        if not gc.feed_forward:
            raise ValueError("BatchedFeedForwardNetwork needs feed_forward = True in [DefaultGenome]")
        genomes = [g[1] if isinstance(g, tuple) else g for g in genomes]
        if not genomes:
            raise ValueError("BatchedFeedForwardNetwork.create got no genomes")
        input_keys, output_keys = list(gc.input_keys), list(gc.output_keys)
        num_in, num_out, num_genomes = len(input_keys), len(output_keys), len(genomes)

        # 1. neat-python's own layering and link selection, genome by genome (compile time).
        nets = []
        for g in genomes:
            connections = [cg.key for cg in g.connections.values() if cg.enabled]
            layers, required = feed_forward_layers(input_keys, output_keys, connections)
            sources = required | set(input_keys)
            links = defaultdict(list)
            for key in connections:  # the order neat sums in
                if key[0] in sources:
                    links[key[1]].append((key[0], g.connections[key].weight))
            for layer in layers:
                for node in layer:
                    _check_functions(g.nodes[node], gc)
            nets.append((layers, links))

        # 2. Rows: inputs, the zero row, then node rows by (layer, aggregation, activation).
        zero_row = num_genomes * num_in
        row_of = [{k: p * num_in + i for i, k in enumerate(input_keys)} for p in range(num_genomes)]
        depth = max((len(layers) for layers, _ in nets), default=0)
        next_row = zero_row + 1
        compiled_layers = []
        for d in range(depth):
            entries = []  # (aggregation, activation, p, node)
            for p, (layers, _) in enumerate(nets):
                if d < len(layers):
                    for node in sorted(layers[d]):
                        ng = genomes[p].nodes[node]
                        entries.append((ng.aggregation, ng.activation, p, node))
            entries.sort(key=lambda e: (e[0], e[1]))
            start = next_row
            for j, (_, _, p, node) in enumerate(entries):
                row_of[p][node] = start + j
            next_row = start + len(entries)
            compiled_layers.append(_compile_layer(entries, start, genomes, nets, row_of, zero_row, dtype, device))

        output_rows = torch.tensor(
            [[row_of[p].get(k, zero_row) for k in output_keys] for p in range(num_genomes)],
            dtype=torch.long,
            device=device,
        )
        return BatchedFeedForwardNetwork(
            num_genomes, num_in, num_out, next_row, compiled_layers, output_rows, dtype, device
        )

    def __call__(self, inputs: torch.Tensor) -> torch.Tensor:
        """Outputs ``[P, B, O]`` of every network for inputs ``[P, B, I]``."""
        if inputs.dim() != 3 or inputs.shape[0] != self.num_genomes or inputs.shape[2] != self.num_inputs:
            raise ValueError(
                f"inputs must have shape [P={self.num_genomes}, B, I={self.num_inputs}], "
                f"got {tuple(inputs.shape)}"
            )
        num_genomes, batch, _ = inputs.shape
        values = torch.empty(self.num_rows, batch, dtype=self.dtype, device=self.device)
        n_in = num_genomes * self.num_inputs
        values[:n_in] = inputs.to(self.device, self.dtype).permute(0, 2, 1).reshape(n_in, batch)
        values[n_in] = 0.0
        for layer in self.layers:
            agg = torch.zeros(layer["size"], batch, dtype=self.dtype, device=self.device)
            for group in layer["aggregations"]:
                a0, a1 = group["slice"]
                if group["name"] == "sum":
                    x = values.index_select(0, group["src"]) * group["weight"].unsqueeze(-1)
                    agg[a0:a1].index_add_(0, group["dst"], x)
                else:
                    x = values[group["src"]] * group["weight"].unsqueeze(-1)  # [n, D, B]
                    agg[a0:a1] = _reduce_padded(group["name"], x, group["mask"], group["count"])
            z = layer["bias"] + layer["response"] * agg
            start = layer["start"]
            for a0, a1, fn in layer["activations"]:
                values[start + a0 : start + a1] = fn(z[a0:a1])
        out = values.index_select(0, self.output_rows.reshape(-1))
        return out.view(num_genomes, self.num_outputs, batch).permute(0, 2, 1)


def _check_functions(node_gene, genome_config):
    """ValueError unless the node's activation and aggregation are neat-python's built-in ones."""
    act, agg = node_gene.activation, node_gene.aggregation
    act_fn = genome_config.activation_defs.functions.get(act)
    if act not in ACTIVATIONS or act_fn is not ACTIVATIONS[act][0]:
        raise ValueError(
            f"activation {act!r} of node {node_gene.key} is not supported by BatchedFeedForwardNetwork; "
            f"expected one of neat-python's built-ins {sorted(ACTIVATIONS)}"
        )
    agg_fn = genome_config.aggregation_function_defs.functions.get(agg)
    if agg not in AGGREGATIONS or agg_fn is not AGGREGATIONS[agg]:
        raise ValueError(
            f"aggregation {agg!r} of node {node_gene.key} is not supported by BatchedFeedForwardNetwork; "
            f"expected one of neat-python's built-ins {sorted(AGGREGATIONS)}"
        )


def _compile_layer(entries, start, genomes, nets, row_of, zero_row, dtype, device):
    """Tensors for one global layer: ``entries`` are sorted ``(aggregation, activation, p, node)``."""

    def tensor(data, dt):
        return torch.tensor(data, dtype=dt, device=device)

    layer = {"start": start, "size": len(entries), "aggregations": [], "activations": []}
    layer["bias"] = tensor([genomes[p].nodes[n].bias for _, _, p, n in entries], dtype).unsqueeze(-1)
    layer["response"] = tensor([genomes[p].nodes[n].response for _, _, p, n in entries], dtype).unsqueeze(-1)
    # contiguous runs of one aggregation, and of one activation
    for key_index, target in ((0, "aggregations"), (1, "activations")):
        j = 0
        while j < len(entries):
            k = j
            while k < len(entries) and entries[k][key_index] == entries[j][key_index]:
                k += 1
            if target == "activations":
                layer["activations"].append((j, k, ACTIVATIONS[entries[j][1]][1]))
            else:
                group = entries[j:k]
                links = [[(row_of[p][src], w) for src, w in nets[p][1][node]] for _, _, p, node in group]
                layer["aggregations"].append(_compile_group(entries[j][0], (j, k), links, zero_row, dtype, tensor))
            j = k
    return layer


def _compile_group(name, slice_, links, zero_row, dtype, tensor):
    group = {"name": name, "slice": slice_}
    if name == "sum":
        src = [r for node_links in links for r, _ in node_links]
        dst = [i for i, node_links in enumerate(links) for _ in node_links]
        weight = [w for node_links in links for _, w in node_links]
        group.update(src=tensor(src, torch.long), dst=tensor(dst, torch.long), weight=tensor(weight, dtype))
    else:
        width = max(1, max(len(node_links) for node_links in links))
        pad = [node_links + [(zero_row, 0.0)] * (width - len(node_links)) for node_links in links]
        group.update(
            src=tensor([[r for r, _ in row] for row in pad], torch.long),
            weight=tensor([[w for _, w in row] for row in pad], dtype),
            mask=tensor([[i < len(node_links) for i in range(width)] for node_links in links], torch.bool),
            count=tensor([len(node_links) for node_links in links], torch.long),
        )
    return group


def network_to_dict(genome, config) -> dict:
    """The network neat-python builds from ``genome`` (its evaluated nodes, layer by layer) as JSON data."""
    gc = config.genome_config
    connections = [cg.key for cg in genome.connections.values() if cg.enabled]
    layers, required = feed_forward_layers(gc.input_keys, gc.output_keys, connections)
    sources = required | set(gc.input_keys)
    nodes = []
    for depth, layer in enumerate(layers):
        for node in sorted(layer):
            ng = genome.nodes[node]
            nodes.append(
                {
                    "key": node,
                    "layer": depth,
                    "activation": ng.activation,
                    "aggregation": ng.aggregation,
                    "bias": ng.bias,
                    "response": ng.response,
                    "links": [
                        {"from": a, "weight": genome.connections[(a, b)].weight}
                        for a, b in connections
                        if b == node and a in sources
                    ],
                }
            )
    return {
        "genome_key": genome.key,
        "fitness": genome.fitness,
        "input_keys": list(gc.input_keys),
        "output_keys": list(gc.output_keys),
        "nodes": nodes,
        "formula": "v = activation(bias + response * aggregation(v_from * weight))",
    }


# ----------------------------------------------------------------------------------------------
# Config: neat-python's file, checked where it enters, plus the [trainer] section
# ----------------------------------------------------------------------------------------------


class BoundedSpeciesSet(neat.DefaultSpeciesSet):
    """``DefaultSpeciesSet`` that never makes more species than the population can hold.

    neat-python 2.0 gives every species at least ``max(min_species_size, elitism)`` offspring and
    raises ``RuntimeError`` in reproduction when ``num_species * that > pop_size`` (pitfall 3:
    population 30, elitism 3 and an 11th species). After neat's own speciation, while there are more
    than ``pop_size // max(min_species_size, elitism)`` species, the smallest one (the newest on a
    tie) joins the species whose representative is nearest to its own. When the species fit (the
    usual case), this is exactly ``DefaultSpeciesSet``.
    """

    def speciate(self, config, population, generation):
        super().speciate(config, population, generation)
        rc = config.reproduction_config
        limit = max(1, config.pop_size // max(rc.min_species_size, rc.elitism, 1))
        merged = 0
        while len(self.species) > limit:
            sid = min(self.species, key=lambda s: (len(self.species[s].members), -s))
            small = self.species.pop(sid)
            rep = small.representative
            into = min(
                self.species,
                key=lambda s: (rep.distance(self.species[s].representative, config.genome_config), s),
            )
            self.species[into].members.update(small.members)
            for gid in small.members:
                self.genome_to_species[gid] = into
            merged += 1
        if merged:
            self.reporters.info(f"BoundedSpeciesSet: merged {merged} species to keep {limit} at most")


def load_config(path=None) -> tuple[neat.Config, dict]:
    """neat-python config and the ``[trainer]`` settings of ``path`` (default ``configs/neat.ini``).

    Raises ``ValueError`` (one line) for a missing or broken file, a network whose inputs/outputs do
    not match the car (5 radars, 4 actions), or a neat-python 2.0 pitfall (a ``seed`` in ``[NEAT]``,
    ``single_structural_mutation`` left out, ``feed_forward = False``).
    """
    path = Path(path) if path is not None else configs.path("neat.ini")
    if not path.is_file():
        raise ValueError(f"NEAT config file {str(path)!r} does not exist")
    try:
        config = neat.Config(
            neat.DefaultGenome, neat.DefaultReproduction, neat.DefaultSpeciesSet, neat.DefaultStagnation, str(path)
        )
    except Exception as e:  # neat-python raises bare Exception/RuntimeError/NameError/KeyError
        message = " ".join(str(e).split()) or type(e).__name__
        raise ValueError(f"bad NEAT config {str(path)!r}: {message}") from e
    gc = config.genome_config
    car = configs.load("car")
    num_radars, num_actions = len(car["radar"]["angles_deg"]), len(car["actions"])
    if gc.num_inputs != num_radars:
        raise ValueError(f"NEAT config {str(path)!r}: num_inputs = {gc.num_inputs}, expected {num_radars} "
                         "(one per radar of configs/car.yaml)")
    if gc.num_outputs != num_actions:
        raise ValueError(f"NEAT config {str(path)!r}: num_outputs = {gc.num_outputs}, expected {num_actions} "
                         "(one per action of configs/car.yaml)")
    if not gc.feed_forward:
        raise ValueError(f"NEAT config {str(path)!r}: feed_forward = False, expected True")
    if not isinstance(gc.single_structural_mutation, bool):
        raise ValueError(f"NEAT config {str(path)!r}: write single_structural_mutation = True/False "
                         "explicitly (neat-python 2.0 reads a missing one as the truthy string 'false')")
    if getattr(config, "seed", None) is not None:
        raise ValueError(f"NEAT config {str(path)!r}: seed = {config.seed} in [NEAT] breaks exact resume; "
                         "remove it and pass --seed")
    config.species_set_type = BoundedSpeciesSet  # parsed from [DefaultSpeciesSet]; guards pitfall 3

    parser = configparser.ConfigParser()
    parser.read(path)
    if not parser.has_section("trainer"):
        raise ValueError(f"NEAT config {str(path)!r} has no [trainer] section")
    t = parser["trainer"]
    try:
        settings = {
            "task": t.get("task", "car"),
            "generations": t.getint("generations"),
            "max_generations": t.getint("max_generations"),
            "episodes_per_genome": t.getint("episodes_per_genome"),
            "sweep_noise_levels": [
                tuple(float(v) for v in level.split(":")) for level in t.get("sweep_noise_levels").split(",")
            ],
            "sweep_seeds": [int(s) for s in t.get("sweep_seeds").split(",")],
            "retest_angle_noise": t.getfloat("retest_angle_noise"),
            "retest_distance_noise": t.getfloat("retest_distance_noise"),
            "retest_episodes": t.getint("retest_episodes"),
        }
    except (TypeError, ValueError, AttributeError) as e:
        raise ValueError(f"NEAT config {str(path)!r}: bad or missing [trainer] value ({e})") from e
    if any(len(level) != 2 for level in settings["sweep_noise_levels"]):
        raise ValueError(f"NEAT config {str(path)!r}: sweep_noise_levels must be angle:distance pairs")
    return config, settings


# ----------------------------------------------------------------------------------------------
# The env and one batched rollout of the whole population
# ----------------------------------------------------------------------------------------------


def make_env(batch_size, filter_name, track, angle_noise, distance_noise, max_steps, pf_model, device):
    """``CarEnv`` of batch ``[batch_size]``, wrapped in a ``ParticleFilterTransform`` when ``filter_name == "pf"``."""
    from envs.car import CarEnv

    env = CarEnv(
        batch_size=[batch_size],
        track=track,
        angle_noise=angle_noise,
        distance_noise=distance_noise,
        max_steps=max_steps,
        device=device,
    )
    if filter_name == "pf":
        from torchrl.envs import TransformedEnv

        from torchpf.transforms import ParticleFilterTransform

        model = env.state_space_model(kind=pf_model)
        num_particles = getattr(model, "num_particles", configs.load("car")["filter"][pf_model]["num_particles"])
        env = TransformedEnv(env, ParticleFilterTransform(model=model, num_particles=num_particles))
    elif filter_name != "none":
        raise ValueError(f"filter must be 'none' or 'pf', got {filter_name!r}")
    return env


def seed_env(env, seed: int) -> None:
    """Seed the env's noise and, when present, the particle filter's own generator."""
    env.set_seed(int(seed))
    transform = getattr(env, "transform", None)
    if transform is not None and hasattr(transform, "set_seed"):
        transform.set_seed(int(seed) + 1)


@torch.no_grad()
def rollout(policy, env, num_policies, episodes, input_scale, max_steps, record_pose=False):
    """Drive ``num_policies x episodes`` cars at once in ``env`` (batch ``P * K``) until all are done.

    ``policy(inputs [P, K, 5]) -> outputs [P, K, 4]``; the action is the argmax. Returns the episode
    returns ``[P, K]`` (float64) and, if ``record_pose``, the poses ``[T + 1, P * K, 4]``.
    """
    from torchrl.envs.utils import step_mdp

    batch = num_policies * episodes
    td = env.reset()
    returns = torch.zeros(batch, dtype=torch.float64, device=env.device)
    alive = torch.ones(batch, dtype=torch.bool, device=env.device)
    poses = [td["pose"].clone()] if record_pose else None
    action_shape = env.action_spec.shape
    for _ in range(max_steps):
        inputs = td["observation"].reshape(num_policies, episodes, -1) / input_scale
        action = policy(inputs).argmax(-1).reshape(action_shape)
        td["action"] = action
        td = env.step(td)
        reward = td["next", "reward"].reshape(batch).to(torch.float64)
        returns += torch.where(alive, reward, torch.zeros_like(reward))  # a car counts until it is done
        if record_pose:  # a car that is done stays where it stopped
            poses.append(torch.where(alive.unsqueeze(-1), td["next", "pose"], poses[-1]))
        alive &= ~td["next", "done"].reshape(batch)
        if not alive.any():
            break
        td = step_mdp(td)
    return returns.view(num_policies, episodes), (torch.stack(poses) if record_pose else None)


class PopulationEvaluator:
    """neat-python's fitness function: the whole population as one batched rollout.

    Each call compiles the genomes with :class:`BatchedFeedForwardNetwork`, draws this generation's
    env seed from the evaluator's own ``torch.Generator`` ``rng`` (checkpointed, so a resumed run
    draws the same noise; the global torch RNG is not used because building an env consumes it),
    and sets every genome's fitness to its mean return over ``episodes`` episodes.
    """

    def __init__(self, filter_name, track, angle_noise, distance_noise, episodes, max_steps, input_scale,
                 pf_model="radar", device="cpu", dtype=torch.float64, seed=0):
        self.filter_name, self.track = filter_name, track
        self.angle_noise, self.distance_noise = angle_noise, distance_noise
        self.episodes, self.max_steps, self.input_scale = episodes, max_steps, input_scale
        self.pf_model, self.device, self.dtype = pf_model, device, dtype
        self._envs = {}
        self.rng = torch.Generator().manual_seed(int(seed))

    def env(self, batch_size):
        if batch_size not in self._envs:
            self._envs[batch_size] = make_env(batch_size, self.filter_name, self.track, self.angle_noise,
                                              self.distance_noise, self.max_steps, self.pf_model, self.device)
        return self._envs[batch_size]

    def returns(self, genomes, config, seed, episodes=None, record_pose=False):
        """Returns ``[P, K]`` of ``genomes`` (and poses if asked), with the env seeded by ``seed``."""
        episodes = episodes or self.episodes
        net = BatchedFeedForwardNetwork.create(genomes, config, device=self.device, dtype=self.dtype)
        env = self.env(len(genomes) * episodes)
        seed_env(env, seed)
        return rollout(net, env, len(genomes), episodes, self.input_scale, self.max_steps, record_pose)

    def __call__(self, genomes, config):
        seed = int(torch.randint(0, 2**31 - 1, (), generator=self.rng).item())
        returns, _ = self.returns(genomes, config, seed)
        for (_, genome), fitness in zip(genomes, returns.mean(1).tolist()):
            genome.fitness = float(fitness)


# ----------------------------------------------------------------------------------------------
# Reporting and checkpoints (neat-python reporters)
# ----------------------------------------------------------------------------------------------


class GenerationLog(neat.reporting.BaseReporter):
    """One line per generation (best, mean, species, seconds) and a row of stats into ``history``."""

    def __init__(self, history: list, label: str = ""):
        self.history, self.label = history, label

    def start_generation(self, generation):
        self.generation, self.start = generation, time.perf_counter()

    def post_evaluate(self, config, population, species, best_genome):
        fitness = torch.tensor([g.fitness for g in population.values()], dtype=torch.float64)
        self.row = {
            "generation": self.generation,
            "best": float(fitness.max()),
            "mean": float(fitness.mean()),
            "std": float(fitness.std(unbiased=False)),
            "species": len(species.species),
            "best_genome": best_genome.key,
            "best_nodes": len(best_genome.nodes),
            "best_connections": sum(c.enabled for c in best_genome.connections.values()),
        }

    def end_generation(self, config, population, species_set):
        self.row["seconds"] = time.perf_counter() - self.start
        self.history.append(self.row)
        r = self.row
        print(f"{self.label}gen {r['generation']:3d}  best {r['best']:9.1f}  mean {r['mean']:9.1f}  "
              f"species {r['species']:2d}  {r['seconds']:6.2f} s", flush=True)


def _peek_count(counter):
    """The next value of an ``itertools.count`` without consuming it: ``(value, fresh counter)``."""
    value = next(counter)
    return value, count(value)


class Checkpoint(neat.reporting.BaseReporter):
    """After every generation, write neat-python's checkpoint data plus the torch RNG state atomically.

    File ``<dir>/checkpoint-<N>.pkl.gz``, N = the next generation to evaluate (neat's convention), a
    gzip pickle of a dict: neat's ``generation, config, population, species_set, random_state`` and
    ``torch_rng_state``, ``evaluator_rng_state`` (the generator the env seeds are drawn from),
    ``best_genome``, ``next_genome_id``, ``history``. Written to a temporary
    file, then ``os.replace``d. Load only checkpoints you trust (pickle).

    neat-python 2.0's ``__getstate__`` of the genome config and of the species set consume one value
    of their live id counters at every pickle; they are put back here so that a run that checkpoints
    draws the same ids as one resumed from its checkpoint.
    """

    def __init__(self, directory, population: neat.Population, history: list, rng: torch.Generator):
        self.directory, self.population, self.history, self.rng = Path(directory), population, history, rng
        self.directory.mkdir(parents=True, exist_ok=True)

    def start_generation(self, generation):
        self.generation = generation

    def end_generation(self, config, population, species_set):
        gc = config.genome_config
        node_next = None
        if gc.node_indexer is not None:
            node_next, gc.node_indexer = _peek_count(gc.node_indexer)
        species_next, species_set.indexer = _peek_count(species_set.indexer)
        genome_next, self.population.reproduction.genome_indexer = _peek_count(
            self.population.reproduction.genome_indexer
        )
        data = {
            "generation": self.generation + 1,
            "config": config,
            "population": population,
            "species_set": species_set,
            "random_state": random.getstate(),
            "torch_rng_state": torch.get_rng_state(),
            "evaluator_rng_state": self.rng.get_state(),
            "best_genome": self.population.best_genome,
            "next_genome_id": genome_next,
            "history": self.history,
        }
        reporters, species_set.reporters = species_set.reporters, None  # live objects; restore re-attaches
        blob = pickle.dumps(data, protocol=pickle.HIGHEST_PROTOCOL)
        species_set.reporters = reporters
        if node_next is not None:
            gc.node_indexer = count(node_next)
        species_set.indexer = count(species_next)
        path = self.directory / f"checkpoint-{self.generation + 1}.pkl.gz"
        tmp = path.with_name(path.name + ".tmp")
        with gzip.open(tmp, "wb", compresslevel=5) as f:
            f.write(blob)
        os.replace(tmp, path)


def latest_checkpoint(directory) -> Path:
    found = sorted(Path(directory).glob("checkpoint-*.pkl.gz"), key=lambda p: int(p.name.split("-")[1].split(".")[0]))
    if not found:
        raise ValueError(f"no checkpoint-*.pkl.gz in {str(directory)!r} to resume from")
    return found[-1]


def restore_checkpoint(path) -> tuple[neat.Population, dict]:
    """A ``Population`` continuing exactly where :class:`Checkpoint` left it, and the checkpoint's data
    (``history``, ``evaluator_rng_state``, ...). Restores Python's and torch's global RNG states."""
    with gzip.open(path, "rb") as f:
        data = pickle.load(f)
    config = data["config"]
    tracker = getattr(config.genome_config, "innovation_tracker", None)
    population = neat.Population(config, (data["population"], data["species_set"], data["generation"]))
    if tracker is not None:  # as neat.Checkpointer.restore_checkpoint does
        population.reproduction.innovation_tracker = tracker
        config.genome_config.innovation_tracker = tracker
    population.reproduction.genome_indexer = count(data["next_genome_id"])
    population.best_genome = data["best_genome"]
    random.setstate(data["random_state"])
    torch.set_rng_state(data["torch_rng_state"])
    return population, data


# ----------------------------------------------------------------------------------------------
# Saving a run: stats, winner, figures
# ----------------------------------------------------------------------------------------------


def save_stats(history, out: Path) -> None:
    with open(out / "stats.json", "w") as f:
        json.dump(history, f, indent=1)
    if history:
        with open(out / "stats.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(history[0]))
            writer.writeheader()
            writer.writerows(history)


def plot_fitness(curves: dict, path, title: str = "") -> None:
    """Mean and best fitness per generation (the paper's NEAT figures).

    ``curves`` maps a label (``"none"``, ``"pf"``) to a list of stats histories (one per seed): each
    seed is a thin line, their mean a thick one of the same colour.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True)
    for i, (label, histories) in enumerate(curves.items()):
        color = f"C{i}"
        for ax, key in zip(axes, ("mean", "best")):
            length = min(len(h) for h in histories)
            values = torch.tensor([[r[key] for r in h[:length]] for h in histories], dtype=torch.float64)
            gens = [r["generation"] for r in histories[0][:length]]
            if len(histories) > 1:
                for row in values:
                    ax.plot(gens, row.tolist(), color=color, lw=0.6, alpha=0.4)
            ax.plot(gens, values.mean(0).tolist(), color=color, lw=2.0,
                    label=f"{label} (mean of {len(histories)} seeds)" if len(histories) > 1 else label)
    for ax, name in zip(axes, ("mean fitness of the population", "best fitness")):
        ax.set_xlabel("generation")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        ax.legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_winner_trajectory(evaluator, winner, config, seed, path) -> float:
    """Draw the winner's drive (one episode at the training noise) on the track; returns its return."""
    from envs.car import plot_track

    returns, poses = evaluator.returns([winner], config, seed, episodes=1, record_pose=True)
    env = evaluator.env(1)
    base = getattr(env, "base_env", env)
    plot_track(base.track, trajectories=[poses[:, 0, :2].cpu()], path=path,
               title=f"winner (genome {winner.key}), return {float(returns[0, 0]):.0f}")
    return float(returns[0, 0])


# ----------------------------------------------------------------------------------------------
# One training run
# ----------------------------------------------------------------------------------------------


_DTYPES = {"float64": torch.float64, "float32": torch.float32}


def train(args) -> dict:
    """Evolve car controllers as ``args`` says; writes the run's files to ``args.out``; returns a summary."""
    out = Path(args.out)
    if args.resume:
        population, saved = restore_checkpoint(latest_checkpoint(Path(args.resume) / "checkpoints"))
        config, history = population.config, list(saved["history"])
        _, settings = load_config(args.config)
    else:
        config, settings = load_config(args.config)
        if args.pop_size is not None:
            if args.pop_size < 2:
                raise ValueError(f"--pop-size must be >= 2, got {args.pop_size}")
            config.pop_size = args.pop_size
        random.seed(args.seed)
        torch.manual_seed(args.seed)
        population = neat.Population(config, seed=args.seed)
        history = []
    generations = args.generations if args.generations is not None else settings["generations"]
    if not 1 <= generations <= settings["max_generations"]:
        raise ValueError(f"--generations must be in 1..{settings['max_generations']} ([trainer] max_generations, "
                         f"the paper's upper bound), got {generations}")
    episodes = args.episodes_per_genome if args.episodes_per_genome is not None else settings["episodes_per_genome"]
    if episodes < 1:
        raise ValueError(f"--episodes-per-genome must be >= 1, got {episodes}")
    car = configs.load("car")
    max_steps = args.max_steps if args.max_steps is not None else car["car"]["max_steps"]
    out.mkdir(parents=True, exist_ok=True)
    if not args.resume:  # a fresh run in a used directory: its old checkpoints would mislead --resume
        for stale in (out / "checkpoints").glob("checkpoint-*.pkl.gz"):
            stale.unlink()
    with open(out / "args.json", "w") as f:
        json.dump(vars(args) | {"generations": generations, "episodes_per_genome": episodes,
                                "max_steps": max_steps}, f, indent=1)
    config.save(str(out / "neat.ini"))

    evaluator = PopulationEvaluator(
        args.filter, args.track, args.angle_noise, args.distance_noise, episodes, max_steps,
        car["radar"]["input_scale"], pf_model=args.pf_model, device=args.device, dtype=_DTYPES[args.dtype],
        seed=args.seed,
    )
    if args.resume:
        evaluator.rng.set_state(saved["evaluator_rng_state"])
    label = args.label if getattr(args, "label", None) else ""
    population.add_reporter(GenerationLog(history, label=label))
    population.add_reporter(Checkpoint(out / "checkpoints", population, history, evaluator.rng))
    remaining = generations - population.generation
    start = time.perf_counter()
    evaluator.env(config.pop_size * episodes)  # build the env (and the track's fields) once, timed apart
    setup = time.perf_counter() - start
    start = time.perf_counter()
    if remaining > 0:
        population.run(evaluator, remaining)  # neat-python's loop; evaluator = one batched rollout
    wall = time.perf_counter() - start

    winner = population.best_genome
    save_stats(history, out)
    with open(out / "winner.pkl", "wb") as f:
        pickle.dump(winner, f)
    with open(out / "winner_network.json", "w") as f:
        json.dump(network_to_dict(winner, config), f, indent=1)
    if not args.no_plots:
        plot_fitness({args.filter: [history]}, out / "fitness.png",
                     title=f"NEAT, filter {args.filter}, noise {args.angle_noise} deg / {args.distance_noise} px")
        plot_winner_trajectory(evaluator, winner, config, args.seed, out / "trajectory.png")
    summary = {
        "generations": len(history),
        "wall_seconds": wall,
        "setup_seconds": setup,
        "best": history[-1]["best"] if history else None,
        "mean": history[-1]["mean"] if history else None,
        "winner_fitness": winner.fitness if winner is not None else None,
        "out": str(out),
    }
    with open(out / "summary.json", "w") as f:
        json.dump(summary, f, indent=1)
    return summary | {"winner": winner, "config": config, "history": history, "evaluator": evaluator}


# ----------------------------------------------------------------------------------------------
# The sweep: noise levels x {none, pf} x seeds, winners re-tested at higher noise
# ----------------------------------------------------------------------------------------------


def sweep(args) -> list[dict]:
    """Train at every ``(angle, distance)`` level of the config, with and without the filter, over the
    seeds; re-test each winner (``retest_episodes`` episodes) at the training noise and at the higher
    re-test noise, under the filter setting it was trained with. Writes ``sweep.md``, ``sweep.json``
    and one fitness figure per level into ``args.out``."""
    _, settings = load_config(args.config)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    levels = settings["sweep_noise_levels"]
    if args.seeds is not None:
        seeds = args.seeds
    else:
        seeds = [args.seed] if args.single_seed else settings["sweep_seeds"]
    car = configs.load("car")
    rows = []
    for angle, distance in levels:
        curves = {}
        for filter_name in ("none", "pf"):
            for seed in seeds:
                run_args = argparse.Namespace(**vars(args))
                run_args.filter, run_args.seed = filter_name, seed
                run_args.angle_noise, run_args.distance_noise = angle, distance
                run_args.out = str(out / f"{filter_name}-a{angle:g}-d{distance:g}-s{seed}")
                run_args.resume, run_args.label = None, f"[{filter_name} {angle:g}/{distance:g} s{seed}] "
                result = train(run_args)
                curves.setdefault(filter_name, []).append(result["history"])
                retest = {}
                for name, (a, d) in {"trained": (angle, distance),
                                     "higher": (settings["retest_angle_noise"],
                                                settings["retest_distance_noise"])}.items():
                    ev = PopulationEvaluator(filter_name, args.track, a, d, settings["retest_episodes"],
                                             result["evaluator"].max_steps, car["radar"]["input_scale"],
                                             pf_model=args.pf_model, device=args.device,
                                             dtype=_DTYPES[args.dtype])
                    returns, _ = ev.returns([result["winner"]], result["config"], seed + 12345)
                    retest[name] = float(returns.mean())
                rows.append({"angle_noise": angle, "distance_noise": distance, "filter": filter_name,
                             "seed": seed, "best": result["best"], "mean": result["mean"],
                             "wall_seconds": result["wall_seconds"], "retest_trained": retest["trained"],
                             "retest_higher": retest["higher"]})
        plot_fitness(curves, out / f"fitness-a{angle:g}-d{distance:g}.png",
                     title=f"NEAT with and without the filter, noise {angle:g} deg / {distance:g} px")
    with open(out / "sweep.json", "w") as f:
        json.dump(rows, f, indent=1)
    write_sweep_table(rows, settings, out / "sweep.md")
    return rows


def write_sweep_table(rows, settings, path) -> None:
    def stat(values):
        t = torch.tensor(values, dtype=torch.float64)
        return f"{t.mean():.0f} ± {t.std(unbiased=False):.0f}" if len(values) > 1 else f"{t.mean():.0f}"

    groups = defaultdict(list)
    for r in rows:
        groups[(r["angle_noise"], r["distance_noise"], r["filter"])].append(r)
    higher = f"{settings['retest_angle_noise']:g} deg / {settings['retest_distance_noise']:g} px"
    lines = [
        "| noise (deg / px) | filter | seeds | best at last gen | mean at last gen | winner re-test, "
        f"trained noise | winner re-test, {higher} | s per run |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for (a, d, f), rs in groups.items():
        lines.append(
            f"| {a:g} / {d:g} | {f} | {len(rs)} | {stat([r['best'] for r in rs])} | {stat([r['mean'] for r in rs])} "
            f"| {stat([r['retest_trained'] for r in rs])} | {stat([r['retest_higher'] for r in rs])} "
            f"| {stat([r['wall_seconds'] for r in rs])} |"
        )
    Path(path).write_text("\n".join(lines) + "\n\nValues: mean ± std over seeds (population std).\n")


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m trainers.neat", description=__doc__.split("\n\n")[0])
    p.add_argument("--filter", choices=["none", "pf"], default="none")
    p.add_argument("--pf-model", choices=["radar", "pose"], default="radar",
                   help="the filter's state-space model (CarEnv.state_space_model kind)")
    p.add_argument("--generations", type=int, default=None, help="default: [trainer] generations")
    p.add_argument("--angle-noise", type=float, default=None, help="deg; default configs/car.yaml")
    p.add_argument("--distance-noise", type=float, default=None, help="px; default configs/car.yaml")
    p.add_argument("--episodes-per-genome", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=None, help="default configs/car.yaml")
    p.add_argument("--track", default="default", help="built-in track name or PNG path")
    p.add_argument("--pop-size", type=int, default=None, help="overrides [NEAT] pop_size")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (0: torch's default). The per-step tensors are small: on a shared "
                        "2-core machine a second OpenMP thread made a filter step ~100x slower, not faster")
    p.add_argument("--dtype", choices=sorted(_DTYPES), default="float64", help="of the batched networks")
    p.add_argument("--config", default=None, help="neat-python config file (default configs/neat.ini)")
    p.add_argument("--out", default=None, help="run directory (default runs/neat-<filter>-s<seed>)")
    p.add_argument("--resume", default=None, help="run directory to continue from its last checkpoint")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--sweep", action="store_true", help="the noise sweep of [trainer] sweep_noise_levels")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="sweep seeds (default [trainer])")
    p.add_argument("--single-seed", action="store_true", help="sweep with --seed only")
    args = p.parse_args(argv)
    if args.resume:  # continue with the run's own settings; --generations may extend it
        saved = Path(args.resume) / "args.json"
        if not saved.is_file():
            raise ValueError(f"--resume {args.resume!r}: no args.json there (not a run directory)")
        with open(saved) as f:
            old = json.load(f)
        generations = args.generations
        args = argparse.Namespace(**(vars(args) | {k: v for k, v in old.items() if k not in {"resume", "out"}}))
        args.generations = generations if generations is not None else old["generations"]
        args.out = args.out or args.resume
    noise = configs.load("car")["noise"]
    args.angle_noise = noise["angle_noise"] if args.angle_noise is None else args.angle_noise
    args.distance_noise = noise["distance_noise"] if args.distance_noise is None else args.distance_noise
    if args.out is None:
        args.out = "runs/neat-sweep" if args.sweep else f"runs/neat-{args.filter}-s{args.seed}"
    return args


def main(argv=None) -> int:
    try:
        args = parse_args(argv)
        if args.threads:  # a process-wide setting: the CLI's, not train()'s
            torch.set_num_threads(args.threads)
        if args.sweep:
            rows = sweep(args)
            print(Path(args.out, "sweep.md").read_text())
            return 0 if rows else 1
        summary = train(args)
    except ValueError as e:  # bad input: one line, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"done: {summary['generations']} generations in {summary['wall_seconds']:.1f} s "
          f"(+ {summary['setup_seconds']:.1f} s building the env), "
          f"best {summary['best']:.1f}, mean {summary['mean']:.1f}; files in {summary['out']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

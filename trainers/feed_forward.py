"""neat-python's feed-forward network computed for a whole population at once (paper: NEAT section).

:class:`BatchedFeedForwardNetwork` gives, for P genomes, exactly what ``neat.nn.FeedForwardNetwork``
gives for each: the same layers and links (from ``neat.graphs.feed_forward_layers``), the same node
formula ``v = act(bias + response * agg(v_i * w_i))`` and the same clamps inside the activations
(neat's ``tanh`` is ``tanh(2.5 z)``, its ``sigmoid`` is ``1 / (1 + exp(-5 z))``).
"""

from __future__ import annotations

import itertools
import math
from collections import defaultdict

import neat.activations as neat_act
import neat.aggregations as neat_agg
import torch
from neat.graphs import feed_forward_layers


def _clamp(z, lo, hi):
    return torch.clamp(z, lo, hi)


def _where_positive(z, neg):
    return torch.where(z > 0.0, z, neg)


_SELU_SCALE, _SELU_ALPHA = 1.0507009873554804934193349852946, 1.6732632423543772848170429916717

# Each entry: neat-python's own function (to check the config maps the name to it) and the same
# maths on tensors, clamps included.
ACTIVATIONS = {
    "sigmoid": (neat_act.sigmoid_activation, lambda z: 1.0 / (1.0 + torch.exp(-_clamp(5.0 * z, -60.0, 60.0)))),
    "tanh": (neat_act.tanh_activation, lambda z: torch.tanh(_clamp(2.5 * z, -60.0, 60.0))),
    "sin": (neat_act.sin_activation, lambda z: torch.sin(_clamp(5.0 * z, -60.0, 60.0))),
    "gauss": (neat_act.gauss_activation, lambda z: torch.exp(-5.0 * _clamp(z, -3.4, 3.4) ** 2)),
    "relu": (neat_act.relu_activation, lambda z: _where_positive(z, torch.zeros_like(z))),
    "elu": (neat_act.elu_activation, lambda z: _where_positive(z, torch.exp(torch.clamp(z, max=0.0)) - 1.0)),
    "lelu": (neat_act.lelu_activation, lambda z: _where_positive(z, 0.005 * z)),
    "selu": (neat_act.selu_activation, lambda z: torch.where(
        z > 0.0, _SELU_SCALE * z, _SELU_SCALE * _SELU_ALPHA * (torch.exp(torch.clamp(z, max=0.0)) - 1.0))),
    "softplus": (neat_act.softplus_activation,
                 lambda z: 0.2 * torch.log(1.0 + torch.exp(_clamp(5.0 * z, -60.0, 60.0)))),
    "identity": (neat_act.identity_activation, lambda z: z),
    "clamped": (neat_act.clamped_activation, lambda z: _clamp(z, -1.0, 1.0)),
    # 1/z, with neat-python's 0.0 where Python raises (z == 0, overflow to inf)
    "inv": (neat_act.inv_activation,
            lambda z: torch.where((z == 0.0) | torch.isinf(1.0 / z), torch.zeros_like(z), 1.0 / z)),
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

        >>> import neat, configs
        >>> config = neat.Config(neat.DefaultGenome, neat.DefaultReproduction, neat.DefaultSpeciesSet,
        ...                      neat.DefaultStagnation, str(configs.path("neat.ini")))
        >>> genomes = list(neat.Population(config, seed=0).population.values())
        >>> net = BatchedFeedForwardNetwork.create(genomes, config)
        >>> net(torch.zeros(len(genomes), 8, 5)).shape  # [P, B, O]
        torch.Size([30, 8, 4])
    """

    def __init__(self, num_genomes, num_inputs, num_outputs, num_rows, layers, output_rows, dtype, device):
        self.num_genomes, self.num_inputs, self.num_outputs = num_genomes, num_inputs, num_outputs
        self.num_rows, self.layers, self.output_rows = num_rows, layers, output_rows
        self.dtype, self.device = dtype, torch.device(device)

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
            for j, (_, _, p, node) in enumerate(entries):
                row_of[p][node] = next_row + j
            compiled_layers.append(_compile_layer(entries, next_row, genomes, nets, row_of, zero_row, dtype, device))
            next_row += len(entries)

        output_rows = torch.tensor([[row_of[p].get(k, zero_row) for k in output_keys] for p in range(num_genomes)],
                                   dtype=torch.long, device=device)
        return BatchedFeedForwardNetwork(num_genomes, num_in, num_out, next_row, compiled_layers, output_rows,
                                         dtype, device)

    def __call__(self, inputs: torch.Tensor) -> torch.Tensor:
        """Outputs ``[P, B, O]`` of every network for inputs ``[P, B, I]``."""
        if inputs.dim() != 3 or inputs.shape[0] != self.num_genomes or inputs.shape[2] != self.num_inputs:
            raise ValueError(f"inputs must have shape [P={self.num_genomes}, B, I={self.num_inputs}], "
                             f"got {tuple(inputs.shape)}")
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
    if act not in ACTIVATIONS or genome_config.activation_defs.functions.get(act) is not ACTIVATIONS[act][0]:
        raise ValueError(f"activation {act!r} of node {node_gene.key} is not supported by "
                         f"BatchedFeedForwardNetwork; expected one of neat-python's built-ins {sorted(ACTIVATIONS)}")
    if agg not in AGGREGATIONS or genome_config.aggregation_function_defs.functions.get(agg) is not AGGREGATIONS[agg]:
        raise ValueError(f"aggregation {agg!r} of node {node_gene.key} is not supported by "
                         f"BatchedFeedForwardNetwork; expected one of neat-python's built-ins {sorted(AGGREGATIONS)}")


def _runs(entries, index):
    """``(start, stop, value)`` of each run of equal ``entry[index]`` in ``entries``."""
    start = 0
    for value, run in itertools.groupby(entries, key=lambda e: e[index]):
        stop = start + len(list(run))
        yield start, stop, value
        start = stop


def _compile_layer(entries, start, genomes, nets, row_of, zero_row, dtype, device):
    """Tensors for one global layer: ``entries`` are sorted ``(aggregation, activation, p, node)``."""

    def tensor(data, dt):
        return torch.tensor(data, dtype=dt, device=device)

    layer = {"start": start, "size": len(entries), "aggregations": [], "activations": []}
    layer["bias"] = tensor([genomes[p].nodes[n].bias for _, _, p, n in entries], dtype).unsqueeze(-1)
    layer["response"] = tensor([genomes[p].nodes[n].response for _, _, p, n in entries], dtype).unsqueeze(-1)
    for a0, a1, name in _runs(entries, 0):
        links = [[(row_of[p][src], w) for src, w in nets[p][1][node]] for _, _, p, node in entries[a0:a1]]
        layer["aggregations"].append(_compile_group(name, (a0, a1), links, zero_row, dtype, tensor))
    layer["activations"] = [(a0, a1, ACTIVATIONS[name][1]) for a0, a1, name in _runs(entries, 1)]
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
            links = [{"from": a, "weight": genome.connections[(a, b)].weight}
                     for a, b in connections if b == node and a in sources]
            nodes.append({"key": node, "layer": depth, "activation": ng.activation, "aggregation": ng.aggregation,
                          "bias": ng.bias, "response": ng.response, "links": links})
    return {"genome_key": genome.key, "fitness": genome.fitness, "input_keys": list(gc.input_keys),
            "output_keys": list(gc.output_keys), "nodes": nodes,
            "formula": "v = activation(bias + response * aggregation(v_from * weight))"}

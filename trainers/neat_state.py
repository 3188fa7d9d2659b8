"""neat-python's side of the NEAT trainer, as data: the config file checked where it enters and kept as
sections, the species guard, and the population as plain data for checkpoints and saved winners.

:func:`population_state` turns a ``neat.Population`` into nested dicts and lists of ints, floats,
strings, booleans and ``None`` (what ``torch.load(weights_only=True)`` and JSON accept), and
:func:`restore_population` builds the same population back under a config, so that a resumed run
evolves exactly as an uninterrupted one. Kept: every genome (nodes and connections in their order,
gene attributes, innovation numbers, fitness), which objects are shared (an elite is at once a member,
a species representative and perhaps the best genome, and re-evaluating it updates all of them), the
species (representatives, members, fitness history, stagnation counters), ``genome_to_species``, the
ancestry, and the id counters: the next genome id, node id and species id, and the innovation tracker
(its global counter and this generation's innovations). The counters are read without being consumed.
"""

from __future__ import annotations

import configparser
import io
from itertools import count
from pathlib import Path

import neat
from neat.innovation import InnovationTracker
from neat.species import Species

import configs

FORMAT = "neat-population"
VERSION = 1


class BoundedSpeciesSet(neat.DefaultSpeciesSet):
    """``DefaultSpeciesSet`` that never makes more species than the population can hold.

    After neat's own speciation, while there are more than ``pop_size // max(min_species_size, elitism)``
    species, the smallest one (the newest on a tie) joins the species whose representative is nearest
    to its own. When the species fit (the usual case), this is exactly ``DefaultSpeciesSet``.
    """

    def speciate(self, config, population, generation):
        super().speciate(config, population, generation)
        rc = config.reproduction_config
        limit = max(1, config.pop_size // max(rc.min_species_size, rc.elitism, 1))
        merged = 0
        while len(self.species) > limit:
            small = self.species.pop(min(self.species, key=lambda s: (len(self.species[s].members), -s)))
            rep = small.representative
            into = min(self.species, key=lambda s: (rep.distance(self.species[s].representative,
                                                                  config.genome_config), s))
            self.species[into].members.update(small.members)
            for gid in small.members:
                self.genome_to_species[gid] = into
            merged += 1
        if merged:
            self.reporters.info(f"BoundedSpeciesSet: merged {merged} species to keep {limit} at most")


class ExactSpawnReproduction(neat.DefaultReproduction):
    """``DefaultReproduction`` whose spawn counts always add up to the population size.

    neat-python 2.0 trims too many offspring one per species per pass, from the largest down, but gives up after
    a single pass ("Internal error adjusting spawn counts"), though more passes would reach the population size
    while every species keeps ``min_species_size`` (five species of 8 for a population of 30 need two passes).
    This goes on while a pass trims anything; where neat's one pass suffices the counts are neat's own.
    """

    def _adjust_spawn_exact(self, spawn_amounts, pop_size, min_species_size):
        if sum(spawn_amounts) <= pop_size:
            return super()._adjust_spawn_exact(spawn_amounts, pop_size, min_species_size)
        if len(spawn_amounts) * min_species_size > pop_size:  # neat's own message for what cannot be met
            return super()._adjust_spawn_exact(spawn_amounts, pop_size, min_species_size)
        spawn = list(spawn_amounts)
        order = sorted(range(len(spawn)), key=lambda k: spawn[k], reverse=True)  # neat's order: largest first
        remaining = sum(spawn) - pop_size
        while remaining > 0:
            for k in order:
                if remaining > 0 and spawn[k] > min_species_size:
                    spawn[k] -= 1
                    remaining -= 1
        return spawn


def read_ini(path) -> dict:
    """The sections of a neat-python config file as ``{section: {key: text}}``."""
    parser = configparser.ConfigParser()
    try:
        if not parser.read(path):
            raise ValueError(f"NEAT config file {str(path)!r} does not exist")
    except configparser.Error as e:
        raise ValueError(f"bad NEAT config {str(path)!r}: {' '.join(str(e).split())}") from None
    return {s: dict(parser[s]) for s in parser.sections()}


def ini_text(sections: dict) -> str:
    parser = configparser.ConfigParser()
    parser.read_dict(sections)
    text = io.StringIO()
    parser.write(text)
    return text.getvalue()


def load_config(path=None) -> neat.Config:
    """neat-python's config from ``path`` (default ``configs/neat.ini``), checked where it enters.

    ``ValueError`` (one line) for a missing or broken file, inputs/outputs that do not match the car
    (5 radars, 4 actions), or a neat-python 2.0 pitfall (a ``seed`` in ``[NEAT]``,
    ``single_structural_mutation`` left out, ``feed_forward = False``).
    """
    path = Path(path) if path is not None else configs.path("neat.ini")
    if not path.is_file():
        raise ValueError(f"NEAT config file {str(path)!r} does not exist")
    try:
        config = neat.Config(neat.DefaultGenome, neat.DefaultReproduction, neat.DefaultSpeciesSet,
                             neat.DefaultStagnation, str(path))
    except Exception as e:  # neat-python raises bare Exception/RuntimeError/NameError/KeyError
        raise ValueError(f"bad NEAT config {str(path)!r}: {' '.join(str(e).split()) or type(e).__name__}") from e
    gc, car = config.genome_config, configs.load("car")
    for name, got, want, what in (("num_inputs", gc.num_inputs, len(car["radar"]["angles_deg"]), "radar"),
                                  ("num_outputs", gc.num_outputs, len(car["actions"]), "action")):
        if got != want:
            raise ValueError(f"NEAT config {str(path)!r}: {name} = {got}, expected {want} (one per {what} of "
                             "configs/car.yaml)")
    if not gc.feed_forward:
        raise ValueError(f"NEAT config {str(path)!r}: feed_forward = False, expected True")
    if not isinstance(gc.single_structural_mutation, bool):
        raise ValueError(f"NEAT config {str(path)!r}: write single_structural_mutation = True/False explicitly "
                         "(neat-python 2.0 reads a missing one as the truthy string 'false')")
    if getattr(config, "seed", None) is not None:
        raise ValueError(f"NEAT config {str(path)!r}: seed = {config.seed} in [NEAT] breaks exact resume; "
                         "remove it and pass --seed")
    config.species_set_type = BoundedSpeciesSet  # its settings are [DefaultSpeciesSet]'s
    config.reproduction_type = ExactSpawnReproduction  # and these [DefaultReproduction]'s
    return config


def genome_to_data(genome) -> dict:
    """One genome as data: key, fitness, and its node and connection genes in dict order."""

    def gene(g):
        return {"key": list(g.key) if isinstance(g.key, tuple) else g.key,
                **({"innovation": g.innovation} if hasattr(g, "innovation") else {}),
                **{a.name: getattr(g, a.name) for a in g._gene_attributes}}

    return {"key": genome.key, "fitness": genome.fitness,
            "nodes": [gene(n) for n in genome.nodes.values()],
            "connections": [gene(c) for c in genome.connections.values()]}


def genome_from_data(data: dict, config):
    """The genome :func:`genome_to_data` described, built with ``config``'s genome and gene types."""
    gc = config.genome_config
    genome = config.genome_type(int(data["key"]))
    genome.fitness = None if data["fitness"] is None else float(data["fitness"])
    for kind, gene_type, target in (("nodes", gc.node_gene_type, genome.nodes),
                                    ("connections", gc.connection_gene_type, genome.connections)):
        for d in data[kind]:
            if kind == "nodes":
                g = gene_type(int(d["key"]))
            else:
                g = gene_type((int(d["key"][0]), int(d["key"][1])), innovation=int(d["innovation"]))
            for a in gene_type._gene_attributes:
                setattr(g, a.name, d[a.name])
            target[g.key] = g
    return genome


def _peek(counter) -> tuple[int, count]:
    """The next value of an ``itertools.count`` and a fresh counter that still yields it."""
    value = next(counter)
    return value, count(value)


def population_state(population: neat.Population, generation: int) -> dict:
    """``population`` as data; ``generation`` is the next generation it will evaluate."""
    pool, index = [], {}

    def ref(genome):
        if genome is None:
            return None
        if id(genome) not in index:
            index[id(genome)] = len(pool)
            pool.append(genome_to_data(genome))
        return index[id(genome)]

    reproduction, species_set, gc = population.reproduction, population.species, population.config.genome_config
    genome_next, reproduction.genome_indexer = _peek(reproduction.genome_indexer)
    species_next, species_set.indexer = _peek(species_set.indexer)
    node_next = None
    if gc.node_indexer is not None:
        node_next, gc.node_indexer = _peek(gc.node_indexer)
    tracker = reproduction.innovation_tracker
    return {
        "format": FORMAT, "version": VERSION, "generation": int(generation),
        "population": [ref(g) for g in population.population.values()],
        "species": [{"key": s.key, "created": s.created, "last_improved": s.last_improved,
                     "representative": ref(s.representative), "members": [ref(m) for m in s.members.values()],
                     "fitness": s.fitness, "adjusted_fitness": s.adjusted_fitness,
                     "fitness_history": list(s.fitness_history)} for s in species_set.species.values()],
        "genome_to_species": [[g, s] for g, s in species_set.genome_to_species.items()],
        "best_genome": ref(population.best_genome),
        "ancestors": [[g, list(parents)] for g, parents in reproduction.ancestors.items()],
        "counters": {"genome": genome_next, "species": species_next, "node": node_next,
                     "innovation": tracker.global_counter,
                     "generation_innovations": [[a, b, kind, n]
                                                for (a, b, kind), n in tracker.generation_innovations.items()]},
        "genomes": pool,
    }


def restore_population(state: dict, config) -> neat.Population:
    """The ``neat.Population`` that :func:`population_state` saved, under ``config`` (the run's own).

    Raises ``ValueError`` when ``state`` is not such data.
    """
    if not isinstance(state, dict) or state.get("format") != FORMAT or state.get("version") != VERSION:
        raise ValueError(f"not a NEAT population state (expected format {FORMAT!r} version {VERSION})")
    try:
        pool = [genome_from_data(d, config) for d in state["genomes"]]
        population = {pool[i].key: pool[i] for i in state["population"]}
        species_set = config.species_set_type(config.species_set_config, None)
        for d in state["species"]:
            s = Species(int(d["key"]), int(d["created"]))
            s.last_improved, s.fitness, s.adjusted_fitness = d["last_improved"], d["fitness"], d["adjusted_fitness"]
            s.fitness_history = list(d["fitness_history"])
            s.representative = pool[d["representative"]]
            s.members = {pool[i].key: pool[i] for i in d["members"]}
            species_set.species[s.key] = s
        species_set.genome_to_species = {int(g): int(s) for g, s in state["genome_to_species"]}
        c = state["counters"]
        species_set.indexer = count(int(c["species"]))
        restored = neat.Population(config, (population, species_set, int(state["generation"])))
        restored.reproduction.genome_indexer = count(int(c["genome"]))
        restored.reproduction.ancestors = {int(g): tuple(parents) for g, parents in state["ancestors"]}
        tracker = InnovationTracker(int(c["innovation"]))
        tracker.generation_innovations = {(a, b, kind): int(n) for a, b, kind, n in c["generation_innovations"]}
        restored.reproduction.innovation_tracker = config.genome_config.innovation_tracker = tracker
        config.genome_config.node_indexer = None if c["node"] is None else count(int(c["node"]))
        best = state["best_genome"]
        restored.best_genome = None if best is None else pool[best]
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise ValueError(f"not a valid NEAT population state ({type(exc).__name__}: {exc})") from None
    return restored

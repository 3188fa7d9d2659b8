"""Tabular Q-learning on the grid task, with or without a filter (paper Sec. "Q-learning").

Run it::

    python -m trainers.qtable --filter pf                   # the paper's run: 30 000 episodes, 500 particles
    python -m trainers.qtable --filter none --obs-model cartesian --obs-sigma 0.5
    python -m trainers.qtable --resume runs/qtable-pf-0     # continue an interrupted run
    python -m trainers.qtable --filter pf --seeds 1 2 3 --out runs/qtable-pf   # runs/qtable-pf/seed-1/ ... seed-3/
    python -m trainers.qtable --filter pf --fit-noise --noise-guess 2   # the sensor's noise not known: fitted online

Defaults: ``configs/qtable.yaml`` over ``configs/grid.yaml``; ``--config FILE`` replaces any of its keys. The
agent's state is its position estimate (``observation``: the raw measurement, or the (extended) Kalman or
particle estimate with ``kf``/``pf``) snapped to the nearest of 51 x 51 grid points, with ``--node-index``
also the next node. Rewards and success come from the true state. Choices where the paper is silent:

* ``num_envs`` episodes at once, a finished row reset at once (``env.step_and_maybe_reset``; the filter
  re-initialises that row only). The run stops at the step where ``episodes`` episodes have finished (the
  extra ones of that step, in env order, and unfinished ones are dropped).
* ``epsilon = epsilon_start * (epsilon_end / epsilon_start) ** (finished / episodes)``; greedy ties break to
  the lowest action.
* :func:`q_update` is synchronous: every TD error of a step comes from the table before it,
  ``delta = r + gamma * max_a' Q(s', a') * (not terminated) - Q(s, a)`` (truncation bootstraps), and an entry
  hit by ``k`` transitions moves by ``alpha`` x the mean of their errors: the step size is ``alpha`` at any
  batch size.
* Metrics: mean, variance (``ddof=0``) and CV = std / |mean| of the episode reward in the first and last
  thirds, raw and of the ``window``-episode sliding mean (a sliding value belongs to the phase of its last
  episode; ``cv_meaningful: false`` when the mean cannot be told from zero); the greedy policy's success
  over ``eval_episodes`` fresh noisy episodes (Wilson interval), a random policy's beside it.
* An agent that does not know its sensor's noise: ``--noise-guess G`` starts the particle filter from G x the
  true sensor sigmas, and ``--fit-noise`` fits them online from the filter's own readings
  (:class:`torchpf.fit.OnlineNoiseFit`, an Adam step on the evidence gradient every ``fit_every`` steps). The
  greedy evaluation's filter uses the final scales, fixed. ``noise_fit.json`` holds the scales after each fit
  step, ``metrics.json`` the final ones and their ratio to the truth.
* Checkpoints hold the Q-table, counters, logs, every RNG state and the carried tensordict (the env's episode
  state, the filter's clouds): ``--resume`` continues bit for bit.
* Threads: ``threads: 0`` (the default) shares torch's default thread count evenly among the trainers' runs
  on the machine and re-counts them as they come and go (:class:`CoreShare`); a run alone keeps torch's
  default; ``--threads`` is at most the machine's CPU count. ``--seeds`` runs its seeds one after another
  here, or ``--workers`` at once on a local Ray with one thread each; the seeds do not share a batched env
  (each seed's noise would need its own generator inside one batch, and the particle filter at this batch is
  throughput-bound: more rows cost proportionally more).

Run directory (default ``runs/qtable-<filter>-<seed>``): ``config.json``, ``checkpoint.pt``, ``episodes.pt``
(return, success, length per episode), ``q_table.pt``, ``eval.json`` (with the greedy policy's first path),
``noise_fit.json`` (with ``--fit-noise``), figures, and ``metrics.json`` last. Before anything is written, the
config (flags, ``--config``, or the ``config.json`` resumed) is checked against :func:`config_schema` and the
memory the run needs against the machine's (:func:`memory_needed`); the run then holds its directory's lock
(one writer) until ``metrics.json`` is written. Ctrl-C ends it with one line naming the last checkpoint and
the ``--resume`` command, exit code 130.
"""

from __future__ import annotations

import argparse
import copy
import math
import shutil
import sys
import time

import numpy as np
import torch
import yaml
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

import configs
from envs.grid import OBS_MODELS
from torchpf import ParticleFilterTransform
from torchpf.fit import OnlineNoiseFit, learnable_observation
from trainers import cli
from trainers.cli import fail
from trainers.evaluate import FILTERS, base_env, evaluate, make_grid_env
from trainers.rundir import (
    CONFIG,
    METRICS,
    Anything,
    Bool,
    CoreShare,
    Float,
    Int,
    MapOf,
    OneOf,
    Record,
    RunDir,
    RunError,
    Str,
    Tensor,
    atomic_write_text,
    capture_rng,
    config_diff,
    json_ready,
    restore_rng,
    rng_spec,
    seed_everything,
    validate,
)
from trainers.stats import phase_stats, sliding_mean

PROG = "python -m trainers.qtable"
ENV_KEYS = ("obs_model", "obs_sigma", "range_sigma", "bearing_sigma", "process_sigma", "require_all_nodes")
NOT_TRAINING = ("task", "plots", "compare", "sweep", "paper")
LOGS = {"returns": torch.float64, "successes": torch.bool, "lengths": torch.long}  # per finished episode


def training_defaults() -> dict:
    """The keys of one run (what ``config.json`` holds) at their defaults: ``configs/qtable.yaml`` with its
    ``env`` block resolved against the task config it names."""
    cfg = configs.load("qtable")
    task = configs.load(cfg["task"])
    cfg["env"] = {k: task[k] if cfg["env"].get(k) is None else cfg["env"][k] for k in ENV_KEYS}
    return {k: v for k, v in cfg.items() if k not in NOT_TRAINING}


def config_schema() -> Record:
    """What a run's config holds: every key of :func:`training_defaults`, its type and range. ``config.json``
    must hold all of them; a ``--config`` file any of them."""
    n, positive = cli.SEED_MAX, Float(0, lo_open=True)
    return Record({
        "env": Record({"obs_model": OneOf(*OBS_MODELS), "obs_sigma": positive, "range_sigma": positive,
                       "bearing_sigma": positive, "process_sigma": positive, "require_all_nodes": Bool()}),
        "filter": OneOf(*FILTERS), "episodes": Int(1, n), "num_particles": Int(1, n), "num_envs": Int(1, n),
        "noise_guess": positive, "fit_noise": Bool(), "fit_every": Int(1, n), "fit_lr": positive,
        "alpha": Float(0, 1, lo_open=True), "gamma": Float(0, 1), "epsilon_start": Float(0, 1, lo_open=True),
        "epsilon_end": Float(0, 1, lo_open=True), "grid_points": Int(2, n), "node_index": Bool(), "seed": Int(0, n),
        "device": Str(check=cli.check_device, expected="a torch device"), "threads": Int(0, cli.max_threads()),
        "eval_episodes": Int(1, n), "eval_seed_offset": Int(0, n), "checkpoint_every": Int(1, n),
        "log_every": Int(1, n), "window": Int(1, n), "cv_zero_tol": Float(0), "confidence": Float(0, 1, True, True),
        "figures": Bool()}, name="a config of python -m trainers.qtable")


def build_parser(d: dict) -> argparse.ArgumentParser:
    """Every flag, its default taken from ``d`` (a run's config)."""
    p = cli.OneLineParser(prog=PROG, description="Tabular Q-learning on the grid task with or without a filter.")

    def add(flag: str, help: str, **kw) -> None:
        key = flag[2:].replace("-", "_")
        p.add_argument(flag, default=d["env"][key] if key in ENV_KEYS else d[key], help=help, **kw)

    flag_on = argparse.BooleanOptionalAction
    p.add_argument("--config", type=cli.yaml_file, metavar="FILE", help="YAML file replacing configs/qtable.yaml keys")
    add("--filter", "the agent's state: raw measurement, particle or (extended) Kalman estimate", choices=FILTERS)
    add("--episodes", "finished training episodes", type=cli.positive_int)
    add("--num-envs", "episodes run at once", type=cli.positive_int)
    add("--num-particles", "particles per env (pf)", type=cli.positive_int)
    add("--obs-model", "sensor: range-bearing radar at the origin, or cartesian z = s + noise", choices=OBS_MODELS)
    add("--obs-sigma", "Cartesian observation noise", type=cli.positive_float)
    add("--range-sigma", "radar range noise", type=cli.positive_float)
    add("--bearing-sigma", "radar bearing noise, rad", type=cli.positive_float)
    add("--process-sigma", "motion noise per step", type=cli.positive_float)
    add("--require-all-nodes", "success needs every node hit in order first (use with --node-index)", action=flag_on)
    add("--node-index", "add the next-node index to the table's state: Q [51, 51, K, A]", action=flag_on)
    add("--noise-guess", "the particle filter starts from this x the true sensor sigmas (pf)", type=cli.positive_float)
    add("--fit-noise", "fit the particle filter's sensor sigmas online from its own readings (pf)", action=flag_on)
    add("--fit-every", "filter steps per online noise-fit step (--fit-noise)", type=cli.positive_int)
    add("--fit-lr", "Adam learning rate of the online noise fit, on the log-sigmas (--fit-noise)",
        type=cli.positive_float)
    add("--alpha", "learning rate", type=cli.positive_float)
    add("--gamma", "discount", type=cli.unit_float)
    add("--epsilon-start", "exploration rate at the start", type=cli.unit_float)
    add("--epsilon-end", "exploration rate at the end (exponential decay)", type=cli.unit_float)
    add("--eval-episodes", "fresh noisy greedy episodes for the final success rate", type=cli.positive_int)
    add("--checkpoint-every", "episodes between checkpoints", type=cli.positive_int)
    add("--log-every", "episodes between progress lines", type=cli.positive_int)
    add("--figures", "draw the run's figures at the end", action=flag_on)
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=cli.seed_int, default=d["seed"], help="seed of every generator")
    seeds.add_argument("--seeds", type=cli.seed_int, nargs="+", metavar="K", default=None,
                       help="one run per seed, each in OUT/seed-<k>/ exactly as --seed k writes it alone")
    p.add_argument("--workers", type=cli.non_negative_int, default=0,
                   help="with --seeds: runs at once on a local Ray, one thread each (0: one after another here)")
    add("--threads", "torch CPU threads, at most the machine's CPU count (0: an even share of torch's default "
                     "among the trainers' runs on the machine, re-counted while it runs)", type=cli.thread_count)
    add("--device", "torch device", type=cli.device_arg)
    p.add_argument("--out", help="run directory (default runs/qtable-<filter>-<seed>, or runs/qtable-<filter>-seeds)")
    p.add_argument("--overwrite", action="store_true", help="replace the run already in --out")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR with its saved config (flags ignored)")
    p.add_argument("--stop-after", type=cli.positive_int, metavar="EPISODES",
                   help="stop at the first checkpoint at or after this many episodes, as if interrupted")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def parse_args(argv: list[str]) -> tuple[argparse.Namespace, dict]:
    """The flags, and the run's config: defaults, then ``--config`` (checked against :func:`config_schema`; its
    ``null`` env values keep the task's), then the flags given."""
    d = training_defaults()
    pre = cli.OneLineParser(prog=PROG, add_help=False)
    pre.add_argument("--config", type=cli.yaml_file)
    given = pre.parse_known_args(argv)[0].config
    if given is not None:
        given = {k: v for k, v in given.items() if k not in NOT_TRAINING}
        if given.get("env") is None:
            given.pop("env", None)
        elif isinstance(given["env"], dict):
            given["env"] = {k: v for k, v in given["env"].items() if v is not None}
        try:
            validate(given, config_schema(), "--config", partial=True)
        except RunError as exc:
            fail(PROG, exc)
        d = {**d, **{k: v for k, v in given.items() if k in d}, "env": {**d["env"], **(given.get("env") or {})}}
    args = build_parser(d).parse_args(argv)
    return args, {k: getattr(args, k, v) for k, v in d.items()} | {"env": {k: getattr(args, k) for k in ENV_KEYS}}


def check_config(c: dict, copies: int = 1, where: str | None = None) -> dict:
    """``ValueError`` (``RunError``) naming a value a run cannot use, before anything is written: the schema's
    types and ranges (values from ``--config`` or a resumed run skip the flags' checks), the rules between
    keys, the memory ``copies`` such runs at once need (:func:`memory_needed`), and the env's and the
    filter's own checks; ``where`` (the file the config came from) starts each message. Returns what a
    checkpoint of the run must match: ``{"q_shape": ...}``."""
    validate(c, config_schema(), where or "the run's config")
    try:
        if not c["epsilon_end"] <= c["epsilon_start"]:
            raise ValueError(f"epsilon_end must be in (0, epsilon_start], got {c['epsilon_end']!r}")
        if noise_unknown(c) and c["filter"] != "pf":
            raise ValueError(f"noise_guess and fit_noise need filter pf, got filter {c['filter']!r}")
        grid = make_grid_env(c["env"], "none", 1, 0)  # the env's checks; its nodes and actions size the Q-table
        shape = (c["grid_points"],) * 2 + ((grid.num_nodes,) if c["node_index"] else ()) + (grid.num_actions,)
        cli.check_memory({k: copies * v for k, v in memory_needed(c, shape).items()})
        if noise_unknown(c):
            OnlineNoiseFit(every=c["fit_every"], lr=c["fit_lr"])  # its checks of fit_every and fit_lr
        make_grid_env(c["env"], c["filter"], 1, 0, c["num_particles"])  # the filter's checks
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}" if where else str(exc)) from None
    return {"q_shape": shape}


PARTICLE_BYTES = 64  # a floor per particle in the filter's step: a 2-D float32 state x 8 (measured: ~116 bytes)
ENV_BYTES = 256  # a floor per env row (its state, observation, reward, flags; measured: 310 raw, 1,150 with kf)
LOG_BYTES = 96  # a floor per finished episode in the logs (three Python numbers in lists)


def memory_needed(c: dict, q_shape: tuple[int, ...]) -> dict[str, float]:
    """A floor of the memory a run holds, by what it comes from: the training env (``num_envs`` rows, each with
    ``num_particles`` particles under ``pf``), the evaluation envs (``eval_episodes`` rows, greedy and random),
    the Q-table and the episode logs. Each name quotes the counts, as :func:`trainers.cli.check_memory` says it."""
    particles = c["num_particles"] if c["filter"] == "pf" else 0
    row = f"({ENV_BYTES} bytes" + (f" + num_particles {particles} x {PARTICLE_BYTES} bytes)" if particles else ")")
    per_row = ENV_BYTES + particles * PARTICLE_BYTES
    return {f"the training env: num_envs {c['num_envs']} x {row}": c["num_envs"] * per_row,
            f"the evaluation envs: eval_episodes {c['eval_episodes']} x {row} + the random policy's":
                c["eval_episodes"] * (per_row + ENV_BYTES),
            f"the Q-table: grid_points {c['grid_points']} -> {list(q_shape)} x 8 bytes": 8 * math.prod(q_shape),
            f"the episode logs: episodes {c['episodes']} x {LOG_BYTES} bytes": c["episodes"] * LOG_BYTES}


def checkpoint_schema(c: dict, q_shape: tuple[int, ...]) -> Record:
    """What a checkpoint of this run holds (see ``train``'s ``checkpoint``), the sizes its config sets."""
    B = c["num_envs"]
    fields = {"q": Tensor(torch.float64, q_shape),
              "counters": Record({"finished": Int(0, c["episodes"]), "env_steps": Int(0), "wall_time": Float(0),
                                  "cpu_time": Float(0)}),
              "ret": Tensor(torch.float64, (B,)), "len": Tensor(torch.long, (B,)),
              "rng": rng_spec(("env", "agent") if c["filter"] == "none" else ("env", "filter", "agent")),
              "logs": Record({k: Tensor(dtype, (None,)) for k, dtype in LOGS.items()}),
              "carry": MapOf(Tensor(shape=None))}
    if c["fit_noise"]:
        fields["noise"] = Record({"model": MapOf(Tensor()), "fit": MapOf(Anything()), "log": Tensor(torch.float64)})
    return Record(fields, name="a checkpoint of python -m trainers.qtable")


METRICS_SCHEMA = Record({"episodes": Int(1), "eval": Record({"success_rate": Float(0, 1)}, extra=True)}, extra=True)
"""What is read back from a finished run's ``metrics.json`` (``--seeds`` reports each seed's greedy success)."""
RESUMABLE = ("threads",)  # a resume may change it in config.json: the thread count does not change the results


def check_checkpoint(c: dict, state: dict) -> None:
    """``ValueError`` when a checkpoint's parts disagree with each other (the logs and the episode counter) or
    its carried env state does not fit the run's batch."""
    finished = state["counters"]["finished"]
    for key, log in state["logs"].items():
        if log.numel() != finished:
            raise ValueError(f"logs.{key} holds {log.numel()} episodes, counters.finished says {finished}")
    TensorDict(dict(state["carry"]), batch_size=[c["num_envs"]]).unflatten_keys("/")


def noise_unknown(cfg: dict) -> bool:
    """Whether the filter starts from a guess of the sensor's noise (``noise_guess`` other than 1, or fitted)."""
    return bool(cfg.get("fit_noise", False)) or cfg.get("noise_guess", 1.0) != 1.0


def make_env(cfg: dict, num_envs: int, seed: int, device, model=None):
    """The run's env (:func:`make_grid_env`); when the noise is not known (:func:`noise_unknown`), its particle
    filter's model starts from ``noise_guess`` x the true sensor sigmas, fitted online with ``fit_noise``, or is
    ``model`` (a fitted one, fixed: the evaluation's filter)."""
    if not noise_unknown(cfg):
        return make_grid_env(cfg["env"], cfg["filter"], num_envs, seed, cfg["num_particles"], device)
    grid = make_grid_env(cfg["env"], "none", num_envs, seed, device=device)
    fit = None
    if model is None:
        model = learnable_observation(grid.state_space_model(), cfg["noise_guess"]).requires_grad_(cfg["fit_noise"])
        fit = OnlineNoiseFit(every=cfg["fit_every"], lr=cfg["fit_lr"]) if cfg["fit_noise"] else None
    return TransformedEnv(grid, ParticleFilterTransform(model, num_particles=cfg["num_particles"], seed=seed + 1,
                                                        fit_noise=fit))


def sensor_sigmas(model) -> dict[str, float]:
    """The sensor sigmas of a grid model by name (``range_sigma``, ``bearing_sigma`` or ``obs_sigma``)."""
    values = model.observation.scale().detach().reshape(-1).tolist()
    names = ("range_sigma", "bearing_sigma") if len(values) == 2 else ("obs_sigma",)
    return dict(zip(names, values))


def state_index(observation: torch.Tensor, target_index: torch.Tensor, grid, cfg: dict) -> torch.Tensor:
    """Flat state ``[B]`` into ``Q.view(-1, A)``: the estimate ``[B, 2]`` snapped to the nearest of ``grid_points``
    points per axis (clamped into the domain), times the next-node index ``[B]`` with ``node_index``."""
    g = cfg["grid_points"]
    cell = ((observation - grid.lo) * ((g - 1) / (grid.hi - grid.lo))).round().long().clamp(0, g - 1)
    flat = cell[:, 0] * g + cell[:, 1]
    return flat * grid.num_nodes + target_index.long() if cfg["node_index"] else flat


def q_update(q: torch.Tensor, s, a, r, s_next, terminated, alpha: float, gamma: float) -> torch.Tensor:
    """One synchronous batched Q-learning step on ``q [S, A]`` in place (see the module docstring); returns
    the TD errors ``[B]``. ``s, a, s_next [B]`` long, ``r [B]``, ``terminated [B]`` bool (no bootstrap)."""
    bootstrap = q[s_next].amax(-1) * (~terminated).to(q.dtype)
    delta = r.to(q.dtype) + gamma * bootstrap - q[s, a]
    flat = s * q.shape[1] + a
    _, inverse, counts = torch.unique(flat, return_inverse=True, return_counts=True)
    q.view(-1).index_put_((flat,), alpha * delta / counts[inverse].to(q.dtype), accumulate=True)
    return delta


def epsilon_at(cfg: dict, finished: int) -> float:
    """Exponential decay from ``epsilon_start`` to ``epsilon_end`` over the run's episodes."""
    return cfg["epsilon_start"] * (cfg["epsilon_end"] / cfg["epsilon_start"]) ** min(finished / cfg["episodes"], 1.0)


def phase_metrics(cfg: dict, returns: torch.Tensor, successes: torch.Tensor) -> dict:
    """Statistics of the first and last thirds of training, raw and of the sliding mean."""
    n, w = len(returns), cfg["window"]
    smooth = sliding_mean(returns.numpy(), w)
    ends = np.arange(len(smooth)) + w - 1  # the episode each sliding value ends at
    phases = {}
    for name, lo, hi in (("early", 0, n // 3), ("late", n - n // 3, n)):
        phases[name] = {"episodes": [lo, hi], "raw": phase_stats(returns[lo:hi].numpy(), cfg["cv_zero_tol"]),
                        "sliding_mean": phase_stats(smooth[(ends >= lo) & (ends < hi)], cfg["cv_zero_tol"],
                                                     window=w),
                        "train_success_rate": successes[lo:hi].double().mean().item() if hi > lo else None}
    return phases


def main(argv: list[str] | None = None) -> dict | None:
    """One run (or ``--seeds``: one per seed); its metrics, also in ``OUT/metrics.json`` (``None`` when
    ``--stop-after`` stopped it at a checkpoint)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args, cfg = parse_args(argv)
    if args.resume is not None and args.config is not None:
        fail(PROG, "--config cannot be given with --resume (a resumed run keeps its config.json)")
    if args.seeds is not None:
        return run_seeds(args, cfg, argv)
    if args.workers:
        fail(PROG, "--workers needs --seeds (it is how many of the seeds' runs go at once)")
    # 1. Everything checked before anything is written: the config (the one resumed, too), the memory it
    #    needs, and that its directory can be written.
    try:
        if args.resume is not None:
            run, cfg = RunDir.resume(args.resume, config_schema())
        sizes = check_config(cfg, where=None if args.resume is None else str(run.file(CONFIG)))
        out = run.path if args.resume is not None else cli.writable_dir(
            args.out or f"runs/qtable-{cfg['filter']}-{cfg['seed']}", PROG)
    except (RunError, ValueError) as exc:
        fail(PROG, exc)
    # 2. One writer from here until metrics.json: a fresh run's config.json, or the checkpoint resumed.
    with cli.hold(PROG, out):
        try:
            if args.resume is None:
                run, ckpt = RunDir.start(out, cfg, overwrite=args.overwrite), None
            else:
                ckpt = run.load_checkpoint(map_location=cfg["device"], mutable=RESUMABLE,
                                           schema=checkpoint_schema(cfg, sizes["q_shape"]),
                                           check=lambda state: check_checkpoint(cfg, state))
        except RunError as exc:
            fail(PROG, exc)
        share = CoreShare(cfg["threads"])
        try:
            return train(cfg, run, ckpt, share, progress=not args.quiet, stop_after=args.stop_after)
        except KeyboardInterrupt:
            raise cli.interrupted(PROG, run.path) from None
        finally:
            share.close()


def run_seeds(args: argparse.Namespace, cfg: dict, argv: list[str]) -> dict[int, dict]:
    """``--seeds K1 K2 ...``: one run per seed in ``OUT/seed-<k>/``, each exactly the run ``--seed k`` writes
    alone (the shared config in ``OUT/config.yaml``), one after another in this process or ``--workers`` at
    once (:func:`trainers.experiments.run_units`: finished runs are kept, interrupted ones resumed; a run of
    another config is replaced only with ``--overwrite``). ``OUT`` is locked while they run (each seed's run
    locks its own directory too). Returns ``{seed: metrics}``."""
    from trainers.experiments import Unit, run_units

    if args.resume is not None:
        fail(PROG, "--seeds cannot be given with --resume (run the --seeds command again: it resumes its runs)")
    seeds = cli.distinct_seeds(args.seeds, PROG)
    try:
        check_config(cfg, copies=max(1, min(args.workers, len(seeds))))
    except ValueError as exc:
        fail(PROG, exc)
    out = cli.writable_dir(args.out or f"runs/qtable-{cfg['filter']}-seeds", PROG)
    with cli.hold(PROG, out):
        units, replaced = [], []
        for k in seeds:
            unit_dir = out / f"seed-{k}"
            run = RunDir(unit_dir)
            if run.file(CONFIG).exists():
                try:
                    differ = config_diff(run.read_json(CONFIG), {**cfg, "seed": k})
                except RunError:
                    differ = ["config.json"]
                if not differ and run.finished() and not run.finished(METRICS_SCHEMA):  # finish it again
                    print(f"warning: {run.file(METRICS)} is no metrics of a qtable run; it is written again from "
                          "the run's last checkpoint", file=sys.stderr)
                    run.file(METRICS).unlink()
                if args.overwrite or differ:
                    if not args.overwrite:
                        fail(PROG, f"{unit_dir}: holds a run of another config ({differ[0]} differs); pass "
                                   "--overwrite to replace it")
                    replaced.append(unit_dir)
            argv_k = ["--config", str(out / "config.yaml"), "--seed", str(k), *(["--quiet"] if args.quiet else []),
                      *(["--stop-after", str(args.stop_after)] if args.stop_after else [])]
            units.append(Unit(f"seed-{k}", "qtable", argv_k, unit_dir, {"seed": k}))
        with cli.hold(PROG, *replaced):  # none of them is being written by another process
            for unit_dir in replaced:
                shutil.rmtree(unit_dir)
        atomic_write_text(out / "config.yaml", yaml.safe_dump({k: v for k, v in cfg.items() if k != "seed"},
                                                              sort_keys=False))
        try:
            results = run_units(units, workers=args.workers, progress=not args.quiet)
        except KeyboardInterrupt:
            again = [w for w in argv if w != "--overwrite"]  # it would replace the runs it resumes
            raise cli.interrupted(PROG, out, resume=again) from None
    failed = [f"seed-{u.meta['seed']}: {results[u.name]['error']}" for u in units
              if results[u.name]["status"] == "failed"]
    if failed:
        fail(PROG, f"{len(failed)} of {len(units)} runs failed ({'; '.join(failed)}); see OUT/seed-<k>/unit.log")
    metrics = {u.meta["seed"]: results[u.name]["metrics"] for u in units}
    if not args.quiet:
        for k, m in metrics.items():
            if m is not None:
                print(f"[qtable {cfg['filter']} seeds] seed {k}: greedy success {100 * m['eval']['success_rate']:.2f}% "
                      f"in {out / f'seed-{k}'}", flush=True)
    return metrics


def train(cfg: dict, run: RunDir, ckpt: dict | None, share: CoreShare, progress: bool = True,
          stop_after: int | None = None) -> dict | None:
    """The run itself (see the module docstring): train from ``ckpt`` (or afresh), evaluate, write the run's
    files; ``None`` when stopped at a checkpoint by ``stop_after``."""
    # ---- seeding, threads, env
    seed, B, device = cfg["seed"], cfg["num_envs"], torch.device(cfg["device"])
    seed_everything(seed)
    env = make_env(cfg, B, seed, device)
    grid = base_env(env)
    fit = getattr(getattr(env, "transform", None), "fit_noise", None)  # the online noise fit, if any
    true = sensor_sigmas(grid.state_space_model())
    # [fit steps, finished episodes, *sigmas]: the guess, then the scales after each fit step
    noise_log = [] if fit is None else [[0, 0, *sensor_sigmas(env.transform.model).values()]]
    agent_gen = torch.Generator(device=device).manual_seed(seed + 2)
    td = env.reset()  # also creates the filter's generator
    gens = {"env": grid.generator, "filter": getattr(getattr(env, "transform", None), "generator", None),
            "agent": agent_gen}
    shape = (cfg["grid_points"],) * 2 + ((grid.num_nodes,) if cfg["node_index"] else ()) + (grid.num_actions,)
    q = torch.zeros(shape, dtype=torch.float64, device=device)
    counters = {"finished": 0, "env_steps": 0, "wall_time": 0.0, "cpu_time": 0.0}
    logs: dict[str, list] = {k: [] for k in LOGS}
    ret, length = torch.zeros(B, dtype=torch.float64, device=device), torch.zeros(B, dtype=torch.long, device=device)
    if ckpt is not None:  # every state the fresh start drew is overwritten by the checkpoint's
        restore_rng(ckpt["rng"], gens)
        q, counters, ret, length = ckpt["q"], dict(ckpt["counters"]), ckpt["ret"], ckpt["len"]
        logs = {k: v.tolist() for k, v in ckpt["logs"].items()}
        td = TensorDict(dict(ckpt["carry"]), batch_size=grid.batch_size, device=device).unflatten_keys("/")
        if fit is not None:
            env.transform.model.load_state_dict(ckpt["noise"]["model"])
            fit.load_state_dict(ckpt["noise"]["fit"])
            noise_log = ckpt["noise"]["log"].tolist()

    def checkpoint():
        counters["wall_time"] = wall_before + time.perf_counter() - start
        counters["cpu_time"] = cpu_before + time.process_time() - cpu_start
        run.save_checkpoint({"q": q, "counters": counters, "ret": ret, "len": length, "rng": capture_rng(gens),
                             "logs": {k: torch.tensor(v, dtype=LOGS[k]) for k, v in logs.items()},
                             "carry": dict(td.flatten_keys("/").items()),
                             **({} if fit is None else {"noise": {
                                 "model": env.transform.model.state_dict(), "fit": fit.state_dict(),
                                 "log": torch.tensor(noise_log, dtype=torch.float64).reshape(-1, 2 + len(true))}})})

    # ---- the loop: act epsilon-greedily, step (auto-resetting finished rows), update, log
    q_flat, A, total, label = q.view(-1, q.shape[-1]), q.shape[-1], cfg["episodes"], f"qtable {cfg['filter']} s{seed}"
    every = cfg["checkpoint_every"]
    next_ckpt = (counters["finished"] // every + 1) * every
    next_log = (counters["finished"] // cfg["log_every"] + 1) * cfg["log_every"]
    wall_before, cpu_before = counters["wall_time"], counters["cpu_time"]
    start, cpu_start = time.perf_counter(), time.process_time()
    with torch.no_grad():
        while counters["finished"] < total:
            share.poll()
            s = state_index(td["observation"], td["target_index"], grid, cfg)
            eps = epsilon_at(cfg, counters["finished"])
            explore = torch.rand(B, generator=agent_gen, device=device) < eps
            a = torch.where(explore, torch.randint(A, (B,), generator=agent_gen, device=device), q_flat[s].argmax(-1))
            td["action"] = a
            stepped, td_next = env.step_and_maybe_reset(td)
            nxt = stepped["next"]
            r = nxt["reward"].squeeze(-1)
            s_next = state_index(nxt["observation"], nxt["target_index"], grid, cfg)
            q_update(q_flat, s, a, r, s_next, nxt["terminated"].squeeze(-1), cfg["alpha"], cfg["gamma"])
            ret, length, counters["env_steps"] = ret + r, length + 1, counters["env_steps"] + B
            done = nxt["done"].squeeze(-1)
            if bool(done.any()):
                rows = done.nonzero().squeeze(-1)[: total - counters["finished"]]
                logs["returns"] += ret[rows].tolist()
                logs["successes"] += nxt["success"].squeeze(-1)[rows].tolist()
                logs["lengths"] += length[rows].tolist()
                counters["finished"] += rows.numel()
                ret, length = ret.masked_fill(done, 0.0), length.masked_fill(done, 0)
            td = td_next
            if fit is not None and fit.updates > noise_log[-1][0]:
                noise_log.append([fit.updates, counters["finished"], *sensor_sigmas(env.transform.model).values()])
            if progress and counters["finished"] >= next_log:
                rate = counters["finished"] / max(wall_before + time.perf_counter() - start, 1e-9)
                recent = slice(-cfg["log_every"], None)
                print(f"[{label}] episodes {counters['finished']}/{total}  eps {eps:.2g}  {rate:.0f} ep/s  "
                      f"mean reward (last {cfg['log_every']}) {sum(logs['returns'][recent]) / cfg['log_every']:.1f}"
                      f"  success {100 * sum(logs['successes'][recent]) / cfg['log_every']:.1f}%", flush=True)
                next_log += cfg["log_every"]
            if next_ckpt <= counters["finished"] < total:
                next_ckpt = (counters["finished"] // every + 1) * every
                checkpoint()
                if stop_after is not None and counters["finished"] >= stop_after:
                    if progress:
                        print(f"[{label}] stopped after {counters['finished']} episodes; continue with --resume "
                              f"{run.path}", flush=True)
                    return None
    checkpoint()

    # ---- save, evaluate, metrics
    episodes = {k: torch.tensor(v, dtype=LOGS[k]) for k, v in logs.items()}
    run.save_tensors("episodes.pt", episodes)
    run.save_tensors("q_table.pt", q.cpu())
    eval_start, n_eval, eval_seed = time.perf_counter(), cfg["eval_episodes"], seed + cfg["eval_seed_offset"]
    fitted = copy.deepcopy(env.transform.model).requires_grad_(False) if noise_unknown(cfg) else None
    greedy = evaluate(make_env(cfg, n_eval, eval_seed, device, fitted),
                      lambda t: q_flat[state_index(t["observation"], t["target_index"], grid, cfg)].argmax(-1),
                      cfg["confidence"])
    rand_gen = torch.Generator(device=device).manual_seed(eval_seed + 2)
    rand = evaluate(make_grid_env(cfg["env"], "none", n_eval, eval_seed, device=device),
                    lambda t: torch.randint(A, (n_eval,), generator=rand_gen, device=device), cfg["confidence"])
    run.write_json("eval.json", {"greedy": greedy, "random": rand})
    train_time = counters["wall_time"]
    noise = None
    if fitted is not None:
        final = sensor_sigmas(fitted)
        noise = {"fitted": bool(cfg["fit_noise"]), "guess": cfg["noise_guess"], "true": true, "final": final,
                 "ratio": {k: final[k] / true[k] for k in true},
                 "updates": 0 if fit is None else fit.updates, "skipped": 0 if fit is None else fit.skipped}
        if fit is not None:
            run.write_json("noise_fit.json", {**noise, "columns": ["fit_steps", "episodes", *true], "log": noise_log})
    metrics = json_ready({
        "filter": cfg["filter"], "seed": seed, "episodes": len(logs["returns"]), "window": cfg["window"],
        "phases": phase_metrics(cfg, episodes["returns"], episodes["successes"]),
        "train_success_rate": episodes["successes"].double().mean().item(),
        "eval": {k: v for k, v in greedy.items() if k != "path"},
        "random_policy": {k: v for k, v in rand.items() if k != "path"},
        "train_time_s": train_time, "train_cpu_time_s": counters["cpu_time"],
        "eval_time_s": time.perf_counter() - eval_start, "episodes_per_s": total / max(train_time, 1e-9),
        "env_steps": counters["env_steps"], "env_steps_per_s": counters["env_steps"] / max(train_time, 1e-9),
        **({} if noise is None else {"noise": noise})})
    if cfg["figures"]:
        from trainers import plots

        plots.qtable_run_figures(run.path)
    run.write_json("metrics.json", metrics)
    if progress:
        e = metrics["eval"]
        cv = " ".join(f"{ph} {metrics['phases'][ph][kind]['cv'] or float('nan'):.3g} ({kind.replace('_', ' ')})"
                      for ph in ("early", "late") for kind in ("raw", "sliding_mean"))
        print(f"[{label}] done: {total} episodes in {train_time:.1f} s (CPU {counters['cpu_time']:.1f} s); greedy "
              f"success {100 * e['success_rate']:.2f}% [{100 * e['ci95'][0]:.2f}, {100 * e['ci95'][1]:.2f}] over "
              f"{e['episodes']} episodes (random {100 * rand['success_rate']:.2f}%); reward CV {cv}", flush=True)
        if noise is not None:
            print(f"[{label}] sensor sigmas {'fitted' if noise['fitted'] else 'guessed'} / true: "
                  + ", ".join(f"{k} {v:.3f}" for k, v in noise["ratio"].items()), flush=True)
    return metrics


if __name__ == "__main__":
    cli.entry(main, PROG)

"""Tabular Q-learning on the grid task, with or without a filter (paper Sec. Q-learning; SPEC "trainers/qtable").

Run it::

    python -m trainers.qtable --filter pf                       # the paper's run: 30 000 episodes, 500 particles
    python -m trainers.qtable --filter none --obs-model cartesian --obs-sigma 0.5
    python -m trainers.qtable --resume runs/qtable-pf-0         # continue an interrupted run
    python -m trainers.qtable compare --filters none pf kf --seeds 3 --out runs/compare
    python -m trainers.qtable sweep --seeds 2 --out runs/sweep  # success rate against noise

One file, read top to bottom (CleanRL-style): arguments, seeding, env set-up, the loop, metrics,
saving; then the ``compare`` and ``sweep`` commands and the figures. Defaults: ``configs/qtable.yaml``
(which names its task config, ``configs/grid.yaml``).

The agent's state is its estimate of its position (``observation``: the raw measurement with
``--filter none``, the Kalman/EKF estimate with ``kf``, the particle estimate with ``pf``, written there
by :class:`torchpf.KalmanFilterTransform`/:class:`torchpf.ParticleFilterTransform`) snapped to the
nearest of the 51 x 51 grid points over the domain (spacing 0.24); ``--node-index`` adds the next node
(``target_index``) to the state. Rewards and success come from the env's true state.

Choices where the paper is silent (all config values):

* Batching: ``num_envs`` episodes run at once in one batched env; a finished episode's row is reset at
  once (``env.step_and_maybe_reset``: a partial reset through the ``_reset`` mask, the filter
  re-initialises only those rows). Every finished episode counts toward ``episodes``; the run stops at the step where
  the count is reached, the episodes that finished in that step beyond the count and the unfinished
  ones are dropped (env order decides which finished episodes are kept).
* Epsilon: ``eps = epsilon_start * (epsilon_end / epsilon_start) ** (finished / episodes)``, exponential
  in the count of finished episodes, the same for every env at a step (1.0 -> 1e-5 over the run).
  Greedy ties break to the lowest action index.
* The batched update (:func:`q_update`) is synchronous: every TD error of a step is computed from the
  table before the step, ``delta = r + gamma * max_a' Q(s', a') * (not terminated) - Q(s, a)``
  (truncation at 100 steps bootstraps; leaving the domain and the final square do not), and an entry
  hit by ``k`` transitions in the same step moves by ``alpha`` x the MEAN of their ``k`` TD errors
  (one scatter with accumulate, each error divided by its entry's count). The mean keeps the step size
  ``alpha`` whatever the batch size: ``k`` identical transitions make one sequential update, not ``k``.
* Metrics (``metrics.json``): mean, variance (population, ``ddof=0``) and CV = std / |mean| of the
  episode reward in the early (first third) and late (last third) phases, of the raw rewards and of the
  50-episode sliding mean (a sliding value belongs to the phase of its window's last episode); a CV is
  flagged ``cv_meaningful: false`` when |mean| is below ``cv_zero_tol`` standard errors of the mean
  (a mean indistinguishable from zero). The success rate is that of the trained greedy policy
  (epsilon 0, the same filter) over ``eval_episodes`` fresh noisy episodes, with a 95 % Wilson interval;
  a random policy's success rate is given beside it (measured without a filter: a random policy
  ignores what it observes).
* Exact resume: a checkpoint (every ``checkpoint_every`` episodes, written to a temporary file and
  moved over with ``os.replace``) holds the Q-table, the counters, the episode logs, every generator's
  state (env, filter, agent, torch, numpy), the env's internal buffers and the whole carried tensordict
  (filter clouds included), so ``--resume`` continues bit for bit: same Q-table, same metrics. It
  holds tensors, ints, floats, strings, lists and dicts only (loads with ``weights_only=True``).

Run directory (``--out``, default ``runs/qtable-<filter>-<seed>``): ``config.json`` (the resolved
config), ``returns.npy``/``successes.npy``/``lengths.npy`` (per training episode), ``q_table.pt``,
``checkpoint.pt``, ``metrics.json``, and the figures ``learning_curve.png``, ``late_phase.png``,
``path.png``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

import configs
from envs.grid import OBS_MODELS, GridNavEnv
from trainers.cli import OneLineParser, non_negative_int, positive_float, positive_int, unit_float, writable_dir

FILTERS = ("none", "pf", "kf")
ENV_KEYS = ("obs_model", "obs_sigma", "range_sigma", "bearing_sigma", "process_sigma", "require_all_nodes")
CHECKPOINT_VERSION = 1
PROG = "python -m trainers.qtable"
LOG_DTYPES = {"returns": torch.float64, "successes": torch.bool, "lengths": torch.int64}


# ==============================================================================================
# Configuration and command line
# ==============================================================================================
def default_config() -> dict:
    """``configs/qtable.yaml`` with its ``env`` block resolved against the task config it names."""
    cfg = configs.load("qtable")
    task = configs.load(cfg["task"])
    cfg["env"] = {k: (task[k] if cfg["env"].get(k) is None else cfg["env"][k]) for k in ENV_KEYS}
    cfg["out"] = None
    return cfg


def _add_training_args(p: argparse.ArgumentParser, d: dict, with_filter: bool = True) -> None:
    """The flags shared by a single run, ``compare`` and ``sweep`` (defaults shown from the config)."""
    e = d["env"]
    if with_filter:
        p.add_argument("--filter", choices=FILTERS, default=d["filter"],
                       help=f"the agent's state: raw measurement (none), particle filter (pf) or "
                            f"(extended) Kalman filter (kf) estimate (default {d['filter']})")
    p.add_argument("--episodes", type=positive_int, default=d["episodes"],
                   help=f"finished training episodes (default {d['episodes']})")
    p.add_argument("--num-envs", type=positive_int, default=d["num_envs"],
                   help=f"episodes run at once in the batched env (default {d['num_envs']})")
    p.add_argument("--num-particles", type=positive_int, default=d["num_particles"],
                   help=f"particles per env with --filter pf (default {d['num_particles']})")
    p.add_argument("--obs-model", choices=OBS_MODELS, default=e["obs_model"],
                   help=f"sensor: radar (range-bearing from the origin) or cartesian (z = s + noise) "
                        f"(default {e['obs_model']})")
    p.add_argument("--obs-sigma", type=positive_float, default=e["obs_sigma"],
                   help=f"Cartesian observation noise std (default {e['obs_sigma']})")
    p.add_argument("--range-sigma", type=positive_float, default=e["range_sigma"],
                   help=f"radar range noise std (default {e['range_sigma']})")
    p.add_argument("--bearing-sigma", type=positive_float, default=e["bearing_sigma"],
                   help=f"radar bearing noise std in rad (default {e['bearing_sigma']})")
    p.add_argument("--process-sigma", type=positive_float, default=e["process_sigma"],
                   help=f"motion noise std per step (default {e['process_sigma']})")
    p.add_argument("--require-all-nodes", action=argparse.BooleanOptionalAction, default=e["require_all_nodes"],
                   help="success needs every node hit in order first (use with --node-index)")
    p.add_argument("--node-index", action=argparse.BooleanOptionalAction, default=d["node_index"],
                   help="add the next-node index to the table's state: Q [51, 51, K, A]")
    p.add_argument("--alpha", type=positive_float, default=d["alpha"],
                   help=f"learning rate (default {d['alpha']})")
    p.add_argument("--gamma", type=unit_float, default=d["gamma"], help=f"discount (default {d['gamma']})")
    p.add_argument("--epsilon-start", type=unit_float, default=d["epsilon_start"],
                   help=f"exploration rate at the first episode (default {d['epsilon_start']})")
    p.add_argument("--epsilon-end", type=unit_float, default=d["epsilon_end"],
                   help=f"exploration rate reached at the last episode, exponential decay (default "
                        f"{d['epsilon_end']})")
    p.add_argument("--eval-episodes", type=positive_int, default=d["eval_episodes"],
                   help=f"fresh noisy greedy episodes for the final success rate (default {d['eval_episodes']})")
    p.add_argument("--checkpoint-every", type=positive_int, default=d["checkpoint_every"],
                   help=f"episodes between checkpoints (default {d['checkpoint_every']})")
    p.add_argument("--log-every", type=positive_int, default=d["log_every"],
                   help=f"episodes between progress lines (default {d['log_every']})")
    p.add_argument("--threads", type=non_negative_int, metavar="N", default=d["threads"],
                   help=f"torch CPU threads, 0 for torch's default of one per core (default {d['threads']}; "
                        "on a machine shared with other jobs 1 is steadier)")
    p.add_argument("--device", default=d["device"], help=f"torch device, cpu or cuda (default {d['device']})")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def build_parser() -> argparse.ArgumentParser:
    d = default_config()
    p = OneLineParser(prog="python -m trainers.qtable",
                description="Tabular Q-learning on the grid task with --filter none | pf | kf (paper Sec. "
                            "Q-learning). Sub-commands: 'compare' (the arms side by side, tables and figures) "
                            "and 'sweep' (success rate against noise); see 'python -m trainers.qtable compare "
                            "--help'.")
    _add_training_args(p, d)
    p.add_argument("--seed", type=int, default=d["seed"], help=f"seed of every generator (default {d['seed']})")
    p.add_argument("--out", default=None, help="run directory (default runs/qtable-<filter>-<seed>)")
    p.add_argument("--resume", metavar="DIR", default=None,
                   help="continue the run in DIR from its last checkpoint, with its saved config (the other "
                        "training flags are ignored)")
    p.add_argument("--stop-after", type=positive_int, default=None, metavar="EPISODES",
                   help="stop at the first checkpoint at or after this many episodes, as if interrupted "
                        "(for testing --resume)")
    return p


def config_from_args(args: argparse.Namespace, base: dict | None = None) -> dict:
    """The resolved config of one run from parsed flags."""
    cfg = copy.deepcopy(default_config() if base is None else base)
    for key in ("filter", "episodes", "num_envs", "num_particles", "node_index", "alpha", "gamma",
                "epsilon_start", "epsilon_end", "eval_episodes", "checkpoint_every", "log_every", "device",
                "seed", "threads"):
        if hasattr(args, key):
            cfg[key] = getattr(args, key)
    for key in ENV_KEYS:
        cfg["env"][key] = getattr(args, key)
    return cfg


def check_config(cfg: dict) -> None:
    """Raise ``ValueError`` naming a bad value (the CLI turns it into a one-line exit)."""
    if cfg["filter"] not in FILTERS:
        raise ValueError(f"filter must be one of {FILTERS}, got {cfg['filter']!r}")
    for key in ("episodes", "num_envs", "num_particles", "eval_episodes", "checkpoint_every", "grid_points"):
        if not isinstance(cfg[key], int) or cfg[key] <= 0:
            raise ValueError(f"{key} must be a positive int, got {cfg[key]!r}")
    if not 0 < cfg["alpha"] <= 1 or not 0 <= cfg["gamma"] <= 1:
        raise ValueError(f"alpha must be in (0, 1] and gamma in [0, 1], got {cfg['alpha']!r}, {cfg['gamma']!r}")
    if not 0 < cfg["epsilon_end"] <= cfg["epsilon_start"] <= 1:
        raise ValueError(f"need 0 < epsilon_end <= epsilon_start <= 1, got {cfg['epsilon_start']!r}, "
                         f"{cfg['epsilon_end']!r}")
    try:
        device = torch.device(cfg["device"])
    except RuntimeError:
        raise ValueError(f"device must be a torch device such as cpu or cuda, got {cfg['device']!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {cfg['device']!r} asked for but CUDA is not available")


# ==============================================================================================
# Env set-up
# ==============================================================================================
def make_env(cfg: dict, num_envs: int, seed: int):
    """``GridNavEnv(batch_size=[num_envs])``, wrapped in the filter transform of ``cfg["filter"]``."""
    from torchrl.envs import TransformedEnv

    from torchpf import KalmanFilterTransform, ParticleFilterTransform

    base = GridNavEnv(batch_size=[num_envs], device=cfg["device"], seed=seed, **cfg["env"])
    if cfg["filter"] == "none":
        return base
    if cfg["filter"] == "pf":
        transform = ParticleFilterTransform(num_particles=cfg["num_particles"], seed=seed + 1)
    else:
        transform = KalmanFilterTransform(seed=seed + 1)
    return TransformedEnv(base, transform)


def _base(env) -> GridNavEnv:
    return getattr(env, "base_env", env)


def _filter_generator(env) -> torch.Generator | None:
    transform = getattr(env, "transform", None)
    return None if transform is None else transform._gen(_base(env).device)


def table_shape(cfg: dict, env) -> tuple[int, ...]:
    """``[51, 51, A]``, or ``[51, 51, K, A]`` with the node index."""
    g, base = cfg["grid_points"], _base(env)
    return (g, g, base.num_nodes, base.num_actions) if cfg["node_index"] else (g, g, base.num_actions)


def state_index(observation, target_index, env, cfg) -> torch.Tensor:
    """Flat state index ``[B]`` into ``Q.view(-1, A)``: the estimate ``[B, 2]`` snapped to the nearest of
    ``grid_points`` points per axis (clamped into the domain), times the node index if used."""
    base, g = _base(env), cfg["grid_points"]
    cell = ((observation - base.lo) * ((g - 1) / (base.hi - base.lo))).round().long().clamp(0, g - 1)
    flat = cell[:, 0] * g + cell[:, 1]
    return flat * base.num_nodes + target_index.long() if cfg["node_index"] else flat


# ==============================================================================================
# The update
# ==============================================================================================
def q_update(q: torch.Tensor, s, a, r, s_next, terminated, alpha: float, gamma: float) -> torch.Tensor:
    """One synchronous batched Q-learning step on ``q [S, A]`` in place; returns the TD errors ``[B]``.

    ``s, a, s_next [B]`` long, ``r [B]``, ``terminated [B]`` bool (no bootstrap). Every TD error is
    computed from ``q`` before the step; an entry hit by ``k`` transitions moves by ``alpha`` x the mean of
    their ``k`` errors (one ``index_put_`` with accumulate, each error divided by its entry's count).
    """
    num_actions = q.shape[1]
    bootstrap = q[s_next].amax(-1) * (~terminated).to(q.dtype)
    delta = r.to(q.dtype) + gamma * bootstrap - q[s, a]
    flat = s * num_actions + a
    _, inverse, counts = torch.unique(flat, return_inverse=True, return_counts=True)
    q.view(-1).index_put_((flat,), alpha * delta / counts[inverse].to(q.dtype), accumulate=True)
    return delta


def epsilon_at(cfg: dict, finished: int) -> float:
    """Exponential decay from ``epsilon_start`` to ``epsilon_end`` over the run's episodes."""
    frac = min(finished / cfg["episodes"], 1.0)
    return cfg["epsilon_start"] * (cfg["epsilon_end"] / cfg["epsilon_start"]) ** frac


# ==============================================================================================
# Checkpoints (exact resume)
# ==============================================================================================
def _numpy_state() -> dict:
    # nothing here draws from numpy's global generator; its state is saved so user code that does resumes too
    name, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002
    return {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached": float(cached)}


def _set_numpy_state(s: dict) -> None:
    np.random.set_state((s["name"], s["keys"].numpy().astype(np.uint32), s["pos"], s["has_gauss"],  # noqa: NPY002
                         s["cached"]))


def save_checkpoint(path: Path, state: dict) -> None:
    """``torch.save`` to a temporary file, then ``os.replace``: a crash never leaves a corrupt checkpoint."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def _capture(env, carry, q, counters: dict, logs: dict, running: dict, agent_gen) -> dict:
    base = _base(env)
    rng = {"env": base._gen.get_state(), "agent": agent_gen.get_state(), "torch": torch.get_rng_state(),
           "numpy": _numpy_state()}
    fgen = _filter_generator(env)
    if fgen is not None:
        rng["filter"] = fgen.get_state()
    return {"version": CHECKPOINT_VERSION, "q": q.clone(), "counters": dict(counters),
            "logs": {k: torch.tensor(v, dtype=LOG_DTYPES[k]) for k, v in logs.items()},
            "running": {k: v.clone() for k, v in running.items()}, "rng": rng,
            # GridNavEnv keeps its episode state in these buffers (no public get/set API yet)
            "env_state": {"pos": base._pos.clone(), "target": base._target.clone(), "idle": base._idle.clone(),
                          "steps": base._steps.clone()},
            "carry": {k: v.clone() for k, v in carry.flatten_keys("/").items()}}


def _restore(ckpt: dict, env, agent_gen):
    base = _base(env)
    base._gen.set_state(ckpt["rng"]["env"])
    agent_gen.set_state(ckpt["rng"]["agent"])
    torch.set_rng_state(ckpt["rng"]["torch"])
    _set_numpy_state(ckpt["rng"]["numpy"])
    if "filter" in ckpt["rng"]:
        _filter_generator(env).set_state(ckpt["rng"]["filter"])
    es = ckpt["env_state"]
    base._pos, base._target, base._idle, base._steps = (es["pos"].clone(), es["target"].clone(),
                                                        es["idle"].clone(), es["steps"].clone())
    carry = TensorDict(dict(ckpt["carry"]), batch_size=base.batch_size, device=base.device).unflatten_keys("/")
    logs = {k: v.tolist() for k, v in ckpt["logs"].items()}
    return ckpt["q"].clone(), carry, dict(ckpt["counters"]), logs, {k: v.clone() for k, v in ckpt["running"].items()}


# ==============================================================================================
# Training
# ==============================================================================================
def train(cfg: dict, out: Path, resume: bool = False, stop_after: int | None = None,
          progress: bool = True) -> dict | None:
    """Train one arm into ``out``; returns the metrics (``None`` if stopped by ``stop_after``)."""
    # ---- seeding and env set-up
    seed, B, device = int(cfg["seed"]), int(cfg["num_envs"]), torch.device(cfg["device"])
    if int(cfg["threads"]) > 0:
        torch.set_num_threads(int(cfg["threads"]))
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002
    env = make_env(cfg, B, seed)
    agent_gen = torch.Generator(device=device)
    agent_gen.manual_seed(seed + 2)
    q = torch.zeros(table_shape(cfg, env), dtype=torch.float64, device=device)
    num_actions = q.shape[-1]
    counters = {"finished": 0, "steps": 0, "env_steps": 0, "next_checkpoint": cfg["checkpoint_every"],
                "wall_time": 0.0, "cpu_time": 0.0}
    logs: dict[str, list] = {"returns": [], "successes": [], "lengths": []}
    running = {"ret": torch.zeros(B, dtype=torch.float64, device=device),
               "len": torch.zeros(B, dtype=torch.long, device=device)}
    ckpt_path = out / "checkpoint.pt"
    if resume:
        ckpt = torch.load(ckpt_path, weights_only=True, map_location=device)
        if ckpt.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"checkpoint {ckpt_path} has version {ckpt.get('version')!r}, expected "
                             f"{CHECKPOINT_VERSION}")
        env.reset()  # builds the filter; every state it drew is then overwritten by the checkpoint
        q, td, counters, logs, running = _restore(ckpt, env, agent_gen)
    else:
        td = env.reset()
    q_flat = q.view(-1, num_actions)
    total, label = cfg["episodes"], f"qtable {cfg['filter']} s{seed}"
    start, next_log = time.perf_counter(), (counters["finished"] // cfg["log_every"] + 1) * cfg["log_every"]
    wall_before, cpu_before, cpu_start = counters["wall_time"], counters["cpu_time"], time.process_time()

    # ---- the loop: act, step (auto-resetting finished rows), update, log
    with torch.no_grad():
        while counters["finished"] < total:
            s = state_index(td["observation"], td["target_index"], env, cfg)
            eps = epsilon_at(cfg, counters["finished"])
            explore = torch.rand(B, generator=agent_gen, device=device) < eps
            random_a = torch.randint(num_actions, (B,), generator=agent_gen, device=device)
            a = torch.where(explore, random_a, q_flat[s].argmax(-1))
            td["action"] = a
            stepped, td_next = env.step_and_maybe_reset(td)
            nxt = stepped["next"]
            r = nxt["reward"].squeeze(-1)
            s_next = state_index(nxt["observation"], nxt["target_index"], env, cfg)
            q_update(q_flat, s, a, r, s_next, nxt["terminated"].squeeze(-1), cfg["alpha"], cfg["gamma"])

            running["ret"] += r
            running["len"] += 1
            done = nxt["done"].squeeze(-1)
            counters["steps"] += 1
            counters["env_steps"] += B
            if bool(done.any()):
                rows = done.nonzero().squeeze(-1)
                keep = min(rows.numel(), total - counters["finished"])
                rows = rows[:keep]
                logs["returns"] += running["ret"][rows].tolist()
                logs["successes"] += nxt["success"].squeeze(-1)[rows].tolist()
                logs["lengths"] += running["len"][rows].tolist()
                counters["finished"] += keep
                running["ret"] = torch.where(done, torch.zeros_like(running["ret"]), running["ret"])
                running["len"] = torch.where(done, torch.zeros_like(running["len"]), running["len"])
            td = td_next

            if progress and counters["finished"] >= next_log:
                elapsed = wall_before + time.perf_counter() - start
                recent = slice(-cfg["log_every"], None)
                print(f"[{label}] episodes {counters['finished']}/{total}  eps {eps:.2g}  "
                      f"{counters['finished'] / max(elapsed, 1e-9):.0f} ep/s  "
                      f"mean reward (last {cfg['log_every']}) {np.mean(logs['returns'][recent]):.1f}  "
                      f"success (last {cfg['log_every']}) {100 * np.mean(logs['successes'][recent]):.1f}%  "
                      f"so far {100 * np.mean(logs['successes']):.1f}%", flush=True)
                next_log += cfg["log_every"]
            if counters["finished"] >= counters["next_checkpoint"] and counters["finished"] < total:
                while counters["next_checkpoint"] <= counters["finished"]:
                    counters["next_checkpoint"] += cfg["checkpoint_every"]
                counters["wall_time"] = wall_before + time.perf_counter() - start
                counters["cpu_time"] = cpu_before + time.process_time() - cpu_start
                save_checkpoint(ckpt_path, _capture(env, td, q, counters, logs, running, agent_gen))
                if stop_after is not None and counters["finished"] >= stop_after:
                    if progress:
                        print(f"[{label}] stopped after {counters['finished']} episodes; "
                              f"continue with --resume {out}", flush=True)
                    return None
    train_time = wall_before + time.perf_counter() - start
    counters["wall_time"] = train_time
    counters["cpu_time"] = cpu_before + time.process_time() - cpu_start
    save_checkpoint(ckpt_path, _capture(env, td, q, counters, logs, running, agent_gen))

    # ---- saving and evaluation
    returns = np.asarray(logs["returns"], dtype=np.float64)
    successes = np.asarray(logs["successes"], dtype=bool)
    np.save(out / "returns.npy", returns)
    np.save(out / "successes.npy", successes)
    np.save(out / "lengths.npy", np.asarray(logs["lengths"], dtype=np.int64))
    torch.save(q.cpu(), out / "q_table.pt")
    eval_start = time.perf_counter()
    greedy = evaluate(cfg, q, policy="greedy")
    rand = evaluate({**cfg, "filter": "none"}, q, policy="random")
    metrics = compute_metrics(cfg, returns, successes, greedy, rand)
    metrics.update(train_time_s=train_time, train_cpu_time_s=counters["cpu_time"],
                   eval_time_s=time.perf_counter() - eval_start,
                   episodes_per_s=len(returns) / max(train_time, 1e-9),
                   env_steps=counters["env_steps"], env_steps_per_s=counters["env_steps"] / max(train_time, 1e-9))
    with open(out / "metrics.json", "w") as f:
        json.dump(metrics, f)
    plot_learning_curves({cfg["filter"]: [metrics]}, out / "learning_curve.png")
    plot_late_phase({cfg["filter"]: [metrics]}, out / "late_phase.png", cfg)
    plot_paths({cfg["filter"]: metrics}, _base(env), out / "path.png")
    if progress:
        print(summary_line(label, metrics), flush=True)
    return metrics


# ==============================================================================================
# Evaluation and metrics
# ==============================================================================================
def evaluate(cfg: dict, q: torch.Tensor, policy: str = "greedy", episodes: int | None = None) -> dict:
    """Run ``episodes`` fresh noisy episodes at once (no resets) with epsilon 0 (``greedy``) or uniform
    random actions; returns success rate, Wilson interval, mean return and the first episode's path."""
    n = int(cfg["eval_episodes"] if episodes is None else episodes)
    seed = int(cfg["seed"]) + int(cfg["eval_seed_offset"])
    env = make_env(cfg, n, seed)
    gen = torch.Generator(device=q.device)
    gen.manual_seed(seed + 2)
    q_flat = q.reshape(-1, q.shape[-1])
    base = _base(env)
    finished = torch.zeros(n, dtype=torch.bool, device=q.device)
    success = torch.zeros_like(finished)
    ret = torch.zeros(n, dtype=torch.float64, device=q.device)
    path_true, path_est = [], []
    with torch.no_grad():
        td = env.reset()
        path_true.append(td["true_state"][0].tolist())
        path_est.append(td["observation"][0].tolist())
        for _ in range(base.max_steps):
            if policy == "greedy":
                a = q_flat[state_index(td["observation"], td["target_index"], env, cfg)].argmax(-1)
            else:
                a = torch.randint(q.shape[-1], (n,), generator=gen, device=q.device)
            td["action"] = a
            nxt = env.step(td)["next"]
            live = ~finished
            ret += torch.where(live, nxt["reward"].squeeze(-1).double(), torch.zeros_like(ret))
            success |= live & nxt["success"].squeeze(-1)
            if bool(live[0]):
                path_true.append(nxt["true_state"][0].tolist())
                path_est.append(nxt["observation"][0].tolist())
            finished |= nxt["done"].squeeze(-1)
            if bool(finished.all()):
                break
            td = nxt
    k = int(success.sum())
    lo, hi = wilson_interval(k, n, cfg["ci_z"])
    return {"policy": policy, "filter": cfg["filter"], "episodes": n, "successes": k, "success_rate": k / n,
            "ci95": [lo, hi], "mean_return": float(ret.mean()), "path_true": path_true, "path_estimate": path_est,
            "path_success": bool(success[0])}


def wilson_interval(k: int, n: int, z: float) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n``."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def sliding_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of each run of ``window`` consecutive values: ``[len(x) - window + 1]`` (empty if too short)."""
    if len(x) < window:
        return np.zeros(0)
    c = np.concatenate([[0.0], np.cumsum(x, dtype=np.float64)])
    return (c[window:] - c[:-window]) / window


def phase_stats(x: np.ndarray, zero_tol: float) -> dict:
    """Mean, variance (ddof=0), std, CV = std / |mean| and whether that CV means anything."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"n": 0, "mean": float("nan"), "variance": float("nan"), "std": float("nan"), "cv": float("nan"),
                "cv_meaningful": False, "min": float("nan"), "max": float("nan")}
    mean, std = float(x.mean()), float(x.std())
    meaningful = abs(mean) >= zero_tol * std / math.sqrt(x.size) and abs(mean) > 0
    return {"n": int(x.size), "mean": mean, "variance": std**2, "std": std,
            "cv": std / abs(mean) if mean != 0 else float("inf"), "cv_meaningful": bool(meaningful),
            "min": float(x.min()), "max": float(x.max())}


def compute_metrics(cfg: dict, returns: np.ndarray, successes: np.ndarray, greedy: dict, rand: dict) -> dict:
    """Everything ``metrics.json`` holds (see the module docstring)."""
    n, w = len(returns), cfg["window"]
    third = n // 3
    smooth = sliding_mean(returns, w)
    ends = np.arange(len(smooth)) + w - 1  # the episode each sliding value ends at
    phases = {}
    for name, lo, hi in (("early", 0, third), ("late", n - third, n)):
        phases[name] = {"episodes": [lo, hi],
                        "raw": phase_stats(returns[lo:hi], cfg["cv_zero_tol"]),
                        "sliding_mean": phase_stats(smooth[(ends >= lo) & (ends < hi)], cfg["cv_zero_tol"]),
                        "train_success_rate": float(successes[lo:hi].mean()) if hi > lo else float("nan")}
    return {"filter": cfg["filter"], "seed": cfg["seed"], "episodes": n, "window": w, "phases": phases,
            "sliding_mean": [round(float(v), 3) for v in smooth],
            "train_success_rate": float(successes.mean()),
            "eval": {k: v for k, v in greedy.items() if not k.startswith("path")},
            "random_policy": {k: v for k, v in rand.items() if not k.startswith("path")},
            "greedy_path": {"true": greedy["path_true"], "estimate": greedy["path_estimate"],
                            "success": greedy["path_success"]},
            "config": cfg}


def summary_line(label: str, m: dict) -> str:
    e, ph = m["eval"], m["phases"]
    return (f"[{label}] done: {m['episodes']} episodes in {m['train_time_s']:.1f} s "
            f"(CPU {m['train_cpu_time_s']:.1f} s; {m['episodes_per_s']:.0f} ep/s, "
            f"{m['env_steps_per_s']:.0f} env-steps/s); greedy success {100 * e['success_rate']:.2f}% "
            f"[{100 * e['ci95'][0]:.2f}, {100 * e['ci95'][1]:.2f}] over {e['episodes']} episodes "
            f"(random policy {100 * m['random_policy']['success_rate']:.2f}%); reward CV early "
            f"{ph['early']['raw']['cv']:.3g} (sliding {ph['early']['sliding_mean']['cv']:.3g}), late "
            f"{ph['late']['raw']['cv']:.3g} (sliding {ph['late']['sliding_mean']['cv']:.3g})")


# ==============================================================================================
# Figures (drawn from saved metrics)
# ==============================================================================================
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


LABELS = {"none": "no filter", "pf": "particle filter", "kf": "Kalman filter"}


def plot_learning_curves(arms: dict[str, list[dict]], path: Path) -> None:
    """Average reward (50-episode sliding mean) over training, one curve per arm (seed mean, seed range)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for arm, runs in arms.items():
        length = min(len(m["sliding_mean"]) for m in runs)
        if length == 0:
            continue
        curves = np.array([m["sliding_mean"][:length] for m in runs])
        x = np.arange(length) + runs[0]["window"]
        ax.plot(x, curves.mean(0), lw=1, label=f"{LABELS.get(arm, arm)} ({len(runs)} seed(s))")
        if len(runs) > 1:
            ax.fill_between(x, curves.min(0), curves.max(0), alpha=0.2)
    ax.set_xlabel("episode")
    ax.set_ylabel(f"average reward ({arms[next(iter(arms))][0]['window']}-episode sliding mean)")
    ax.set_title("Q-learning: average reward with and without filtering")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_late_phase(arms: dict[str, list[dict]], path: Path, cfg: dict) -> None:
    """Late phase: per block of episodes, the band between the lowest and highest sliding mean with the
    block mean (left), and the smoothed curve (right)."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5))
    for arm, runs in arms.items():
        m = runs[0]
        n, w = m["episodes"], m["window"]
        smooth = np.array(m["sliding_mean"])
        if smooth.size == 0:
            continue
        ends = np.arange(smooth.size) + w - 1
        late = smooth[ends >= n - n // 3]
        x0 = n - n // 3
        block = max(1, min(cfg["late_block"], late.size))
        nb = late.size // block
        if nb > 0:
            blocks = late[: nb * block].reshape(nb, block)
            xb = x0 + (np.arange(nb) + 0.5) * block
            (line,) = left.plot(xb, blocks.mean(1), lw=1.2, label=LABELS.get(arm, arm))
            left.fill_between(xb, blocks.min(1), blocks.max(1), color=line.get_color(), alpha=0.25)
        k = max(1, min(cfg["late_smooth"], late.size))
        smoothed = sliding_mean(late, k)
        right.plot(x0 + np.arange(smoothed.size) + k - 1, smoothed, lw=1.2, label=LABELS.get(arm, arm))
    left.set_title(f"late phase: block mean with lower/upper bounds ({cfg['late_block']}-episode blocks)")
    right.set_title(f"late phase: smoothed average reward ({cfg['late_smooth']}-episode window)")
    for ax in (left, right):
        ax.set_xlabel("episode")
        ax.set_ylabel("average reward")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_paths(arms: dict[str, dict], env: GridNavEnv, path: Path) -> None:
    """The trained greedy policy's first evaluation path (true positions; estimates dotted) per arm, over
    the wave path's nodes and target squares."""
    plt = _pyplot()
    from matplotlib.patches import Rectangle

    fig, axes = plt.subplots(1, len(arms), figsize=(5 * len(arms), 5), squeeze=False)
    nodes, half = env.nodes.cpu().numpy(), env.target_size / 2
    for ax, (arm, m) in zip(axes[0], arms.items()):
        for k, (x, y) in enumerate(nodes):
            last = k == len(nodes) - 1
            ax.add_patch(Rectangle((x - half, y - half), 2 * half, 2 * half, fill=False,
                                   ec="tab:red" if last else "tab:green", lw=1.5 if last else 1))
        ax.plot(nodes[:, 0], nodes[:, 1], ":", color="tab:green", lw=0.8)
        gp = m["greedy_path"]
        true, est = np.array(gp["true"]), np.array(gp["estimate"])
        ax.plot(true[:, 0], true[:, 1], "-o", ms=3, color="tab:blue", label="true path")
        ax.plot(est[:, 0], est[:, 1], ":x", ms=3, color="tab:orange", label="what the agent sees")
        ax.set_xlim(env.lo, env.hi)
        ax.set_ylim(env.lo, env.hi)
        ax.set_aspect("equal")
        ax.set_title(f"{LABELS.get(arm, arm)}: {'reached the target' if gp['success'] else 'failed'}")
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ==============================================================================================
# compare and sweep
# ==============================================================================================
def _run_or_reuse(cfg: dict, out: Path, progress: bool) -> dict:
    """Train into ``out`` unless it already holds metrics of exactly this config."""
    mfile = out / "metrics.json"
    if mfile.is_file():
        with open(mfile) as f:
            m = json.load(f)
        if m.get("config") == json.loads(json.dumps(cfg)):
            if progress:
                print(f"[reuse] {out}", flush=True)
            return m
    writable_dir(out, PROG)
    with open(out / "config.json", "w") as f:
        json.dump(cfg, f, indent=1)
    return train(cfg, out, progress=progress)


def _fmt(v: float) -> str:
    return "n/a" if v is None or not math.isfinite(v) else (f"{v:.3g}" if abs(v) < 1e4 else f"{v:.2e}")


def _cv(stats: dict) -> str:
    return _fmt(stats["cv"]) + ("" if stats["cv_meaningful"] else " (mean ~ 0)")


def comparison_table(arms: dict[str, list[dict]], paper: dict) -> str:
    """Markdown in the shape of the paper's Tables 1 and 2, measured arms next to the paper's rows."""
    head = ("| arm | seeds | early mean | early var | early CV | early CV (sliding) | late mean | late var | "
            "late CV | late CV (sliding) | greedy success (95% CI) | random policy |\n"
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n")
    rows = []
    for arm, runs in arms.items():
        def avg(path, runs=runs):
            vals = list(runs)
            for key in path:
                vals = [v[key] for v in vals]
            return float(np.mean(vals))

        cells = []
        for ph in ("early", "late"):
            raw = [m["phases"][ph]["raw"] for m in runs]
            sl = [m["phases"][ph]["sliding_mean"] for m in runs]
            ok = all(s["cv_meaningful"] for s in raw)
            ok_sl = all(s["cv_meaningful"] for s in sl)
            cells += [_fmt(avg(("phases", ph, "raw", "mean"))), _fmt(avg(("phases", ph, "raw", "variance"))),
                      _fmt(avg(("phases", ph, "raw", "cv"))) + ("" if ok else " (mean ~ 0)"),
                      _fmt(avg(("phases", ph, "sliding_mean", "cv"))) + ("" if ok_sl else " (mean ~ 0)")]
        succ = [m["eval"]["success_rate"] for m in runs]
        k, n = sum(m["eval"]["successes"] for m in runs), sum(m["eval"]["episodes"] for m in runs)
        lo, hi = wilson_interval(k, n, 1.959964)
        spread = f" ± {100 * np.std(succ):.1f} (seeds)" if len(runs) > 1 else ""
        rnd = np.mean([m["random_policy"]["success_rate"] for m in runs])
        rows.append(f"| {LABELS.get(arm, arm)} | {len(runs)} | " + " | ".join(cells) +
                    f" | {100 * np.mean(succ):.2f}%{spread} [{100 * lo:.1f}, {100 * hi:.1f}] | {100 * rnd:.2f}% |")
    for name, p in (("paper: with PF", paper["filtered"]), ("paper: without", paper["unfiltered"])):
        e, la = p["early"], p["late"]
        rows.append(f"| {name} | - | {_fmt(e['mean'])} | {_fmt(e['variance'])} | {e['cv']} | - | {_fmt(la['mean'])} | "
                    f"{_fmt(la['variance'])} | {la['cv']} | - | {100 * p['success_rate']:.2f}% | - |")
    return head + "\n".join(rows) + "\n"


def _group_parser(name: str, description: str) -> argparse.ArgumentParser:
    d = default_config()
    p = OneLineParser(prog=f"python -m trainers.qtable {name}", description=description)
    _add_training_args(p, d, with_filter=False)
    p.add_argument("--filters", nargs="+", choices=FILTERS, default=d[name]["filters"],
                   help=f"arms to run (default {' '.join(d[name]['filters'])})")
    p.add_argument("--seeds", type=positive_int, default=d[name]["seeds"],
                   help=f"seeds per arm: 0, 1, ... (default {d[name]['seeds']})")
    p.add_argument("--seed", type=int, default=d["seed"], help="first seed (default %(default)s)")
    p.add_argument("--out", default=f"runs/{name}", help="output directory (default %(default)s)")
    return p


def compare_main(argv) -> None:
    """``compare``: the arms side by side, ``compare.md`` and the paper's figures."""
    p = _group_parser("compare", "Train --filters side by side with --seeds seeds each (runs already in --out "
                                 "with the same config are reused), write compare.md (the paper's Tables 1-2 "
                                 "shape, next to the paper's numbers) and the figures learning_curves.png, "
                                 "late_phase.png, paths.png.")
    args = p.parse_args(argv)
    out = writable_dir(Path(args.out), PROG)
    arms: dict[str, list[dict]] = {}
    for arm in args.filters:
        for k in range(args.seeds):
            ns = argparse.Namespace(**{**vars(args), "filter": arm, "seed": args.seed + k})
            cfg = config_from_args(ns)
            cfg["out"] = str(out / f"{arm}-s{args.seed + k}")
            _check_or_exit(cfg)
            arms.setdefault(arm, []).append(_run_or_reuse(cfg, Path(cfg["out"]), not args.quiet))
    d = default_config()
    e = config_from_args(argparse.Namespace(**{**vars(args), "filter": args.filters[0]}))["env"]
    noise = (f"radar (range {e['range_sigma']}, bearing {e['bearing_sigma']} rad)" if e["obs_model"] == "radar"
             else f"Cartesian sigma {e['obs_sigma']}")
    text = (f"# Q-learning: with and without filtering\n\n{args.episodes} episodes, {noise}, "
            f"{args.num_particles} particles, {args.num_envs} envs at once, eval over {args.eval_episodes} fresh "
            f"greedy episodes per seed. Mean/variance/CV of the episode reward (early: first third, late: last "
            f"third); 'sliding' is the CV of the {d['window']}-episode sliding mean. The paper's absolute means "
            f"(~1e8) come from reward shaping it does not state: compare success rates, CVs and shapes. The "
            f"paper's text says the unfiltered CV is higher in both phases, its own table shows 0.60 (none) "
            f"against 0.69 (filtered) early.\n\n" + comparison_table(arms, d["paper"]))
    (out / "compare.md").write_text(text)
    plot_learning_curves(arms, out / "learning_curves.png")
    plot_late_phase(arms, out / "late_phase.png", d)
    plot_paths({arm: runs[0] for arm, runs in arms.items()},
               GridNavEnv(batch_size=[1], **arms[args.filters[0]][0]["config"]["env"]), out / "paths.png")
    print(text)


def sweep_main(argv) -> None:
    """``sweep``: success rate against noise (Cartesian sigmas and the radar model) for each filter."""
    p = _group_parser("sweep", "Train every --filters arm at Cartesian obs sigma 0.07, 0.25, 0.5, 1.0 and under "
                               "the radar model, --seeds seeds each (runs already in --out with the same config "
                               "are reused); write sweep.md and sweep.png (greedy success rate against noise).")
    args = p.parse_args(argv)
    d = default_config()
    out = writable_dir(Path(args.out), PROG)
    levels = [("cartesian", s) for s in d["sweep"]["cartesian_sigmas"]] + ([("radar", None)] if d["sweep"]["radar"]
                                                                             else [])
    results: dict[tuple, dict[str, list[dict]]] = {}
    for model, sigma in levels:
        for arm in args.filters:
            for k in range(args.seeds):
                ns = argparse.Namespace(**{**vars(args), "filter": arm, "seed": args.seed + k, "obs_model": model,
                                           "obs_sigma": sigma if sigma is not None else args.obs_sigma})
                cfg = config_from_args(ns)
                tag = f"cart{sigma}" if model == "cartesian" else "radar"
                cfg["out"] = str(out / f"{tag}-{arm}-s{args.seed + k}")
                _check_or_exit(cfg)
                results.setdefault((model, sigma), {}).setdefault(arm, []).append(
                    _run_or_reuse(cfg, Path(cfg["out"]), not args.quiet))
    names = [f"Cartesian {s}" if m == "cartesian" else f"radar ({args.range_sigma}, {args.bearing_sigma} rad)"
             for m, s in levels]
    lines = ["| noise | " + " | ".join(LABELS[a] for a in args.filters) + " |",
             "| --- | " + " | ".join("---" for _ in args.filters) + " |"]
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    x = np.arange(len(levels))
    for j, arm in enumerate(args.filters):
        means = [100 * np.mean([m["eval"]["success_rate"] for m in results[lv][arm]]) for lv in levels]
        errs = [100 * np.std([m["eval"]["success_rate"] for m in results[lv][arm]]) for lv in levels]
        ax.errorbar(x + (j - 1) * 0.06, means, yerr=errs, marker="o", capsize=3, label=LABELS[arm])
    for i, lv in enumerate(levels):
        cells = []
        for arm in args.filters:
            s = [100 * m["eval"]["success_rate"] for m in results[lv][arm]]
            cells.append(f"{np.mean(s):.1f}%" + (f" ± {np.std(s):.1f}" if len(s) > 1 else ""))
        lines.append(f"| {names[i]} | " + " | ".join(cells) + " |")
    ax.set_xticks(x, names, rotation=15)
    ax.set_ylabel("greedy success rate (%)")
    ax.set_ylim(0, 102)
    ax.set_title(f"Q-learning success against observation noise ({args.episodes} episodes, {args.seeds} seed(s))")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "sweep.png", dpi=110)
    plt.close(fig)
    text = (f"# Q-learning: greedy success rate against noise\n\n{args.episodes} episodes per run, "
            f"{args.num_particles} particles, {args.seeds} seed(s) (mean ± std over seeds), "
            f"{args.eval_episodes} evaluation episodes per run.\n\n" + "\n".join(lines) + "\n")
    (out / "sweep.md").write_text(text)
    print(text)


def _check_or_exit(cfg: dict) -> None:
    try:
        check_config(cfg)
    except ValueError as exc:
        raise SystemExit(f"python -m trainers.qtable: error: {exc}") from None


# ==============================================================================================
# main
# ==============================================================================================
def main(argv: list[str] | None = None) -> dict | None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "compare":
        return compare_main(argv[1:])
    if argv and argv[0] == "sweep":
        return sweep_main(argv[1:])
    args = build_parser().parse_args(argv)
    if args.resume is not None:
        out = Path(args.resume)
        if not (out / "config.json").is_file() or not (out / "checkpoint.pt").is_file():
            raise SystemExit(f"python -m trainers.qtable: error: --resume {args.resume!r} holds no config.json and "
                             "checkpoint.pt")
        with open(out / "config.json") as f:
            cfg = json.load(f)
        _check_or_exit(cfg)
        return train(cfg, writable_dir(out, PROG), resume=True, stop_after=args.stop_after, progress=not args.quiet)
    cfg = config_from_args(args)
    out = Path(args.out or f"runs/qtable-{cfg['filter']}-{cfg['seed']}")
    cfg["out"] = str(out)
    _check_or_exit(cfg)
    writable_dir(out, PROG)
    try:
        make_env(cfg, 1, 0)  # constructor checks of the env and the filter (bad values fail here, once)
    except ValueError as exc:
        raise SystemExit(f"python -m trainers.qtable: error: {exc}") from None
    with open(out / "config.json", "w") as f:
        json.dump(cfg, f, indent=1)
    return train(cfg, out, stop_after=args.stop_after, progress=not args.quiet)


if __name__ == "__main__":
    main()

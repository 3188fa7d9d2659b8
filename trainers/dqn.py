"""DQN from TorchRL's own parts, the filter in the env's transform stack (SPEC "trainers/dqn", issue 7).

The extension beyond the paper: the proof that the filter plugs into a stock TorchRL pipeline with
nothing custom between the env and the loss. One file, read top to bottom (CleanRL style):

    env        TransformedEnv(GridNavEnv(batch_size=[B], one_hot_actions=True),   (or CarEnv)
                   Compose(ParticleFilterTransform() | KalmanFilterTransform() | nothing,
                           InitTracker(), RewardSum(), RewardScaling(), ObservationNorm(), ...,
                           CatTensors(-> "agent_input")))
    policy     QValueActor(MLP) on "agent_input", then EGreedyModule (epsilon annealed linearly)
    collector  torchrl.collectors.Collector(env, policy, frames_per_batch=, total_frames=)
    buffer     TensorDictReplayBuffer(LazyTensorStorage(buffer_size)), uniform sampling
    loss       DQNLoss(actor, double_dqn=True, delay_value=True), SoftUpdate targets, Adam

Run::

    python -m trainers.dqn --filter pf                       # grid, 500-particle PF (configs/dqn.yaml)
    python -m trainers.dqn --filter none --total-frames 50000 --out runs/dqn-none --seed 1
    python -m trainers.dqn --filter kf --obs-model cartesian --obs-sigma 0.5
    python -m trainers.dqn --env car --filter pf --angle-noise 10 --distance-noise 25
    python -m trainers.dqn --resume runs/dqn-none --total-frames 100000   # continue a run
    python -m trainers.dqn compare --filter none kf pf --seeds 2 --out runs/dqn-compare
    python -m trainers.dqn --help                            # every flag (each is a configs/dqn.yaml key)

Choices made here (SPEC is silent; each is a config value):
- Agent input ("agent_input"): the (filtered) ``observation`` scaled by the domain to [-1, 1]
  (grid) or the 5 radar readings divided by the radar's max length (car), built by TorchRL's
  ``ObservationNorm``/``CatTensors``. On the grid, ``target_input`` adds the next node's index over
  the number of nodes (a scalar in [0, 1]: the Q-table's "next-node index" option; the guiding
  reward depends on it, so without it the state is not Markov). The filters only change what
  ``observation`` holds: the estimate, with the raw reading moved to ``measurement``.
- Rewards: ``RewardScaling`` multiplies the reward seen by the loss by ``reward_scale`` (grid:
  1e-3, so -50 000 .. +8 000 becomes -50 .. +8); ``RewardSum`` sits before it, so the logged
  episode returns are in the env's own units.
- No ``StepCounter``: both envs truncate their own episodes (``max_steps`` of the task config).
  Torch runs on ``num_threads: 1`` by default: the nets are small and, on a shared 2-core machine,
  two intra-op threads were measured 2-10x slower than one.
- Filter state never reaches the buffer: the collector drops keys starting with ``_`` (the
  cloud ``("pf", "_particles")``, the Kalman ``("kf", "_mean")``/``("kf", "_cov")``); the public
  diagnostics (ESS, log-evidence, collapses) are a few floats per frame and are kept.
- Evaluation: the greedy actor (``ExplorationType.DETERMINISTIC``) drives one batched env of
  ``eval_episodes`` noisy episodes, seeded with ``eval_seed`` (every evaluation of a run sees the
  same draws); the first episode of each row counts (its length is at most the env's step limit).
  Success: the env's ``success`` key (grid: reached the final square); an env without one (car)
  counts a success when the episode ends by truncation (survived the whole episode, no crash).
  ``obs_rmse`` is the agent's position error against ``true_state`` where the env has one.
- Checkpoints (``checkpoint.pt``, written to a temporary file then ``os.replace``-d): the actor,
  the loss module (online and target networks), the optimiser, epsilon, the replay buffer's
  contents (``checkpoint_replay: false`` leaves them out: a resume then refills the buffer with
  ``init_random_frames`` of random actions), frame and iteration counters, torch / numpy / Python
  RNG states, and the metrics so far. ``--resume DIR`` rebuilds everything from ``DIR/config.json``
  (flags given with it override, e.g. a larger ``--total-frames``) and continues the frame count.
  Episodes in flight when the checkpoint was written are not resumed: the resumed collector starts
  fresh episodes, with the env and the filter re-seeded from ``(seed, frames)``.
- Outputs in the run directory: ``config.json``, ``metrics.json`` + ``metrics.csv`` (one row per
  iteration; evaluation columns filled on evaluation iterations), ``policy.pt`` (the actor's
  ``state_dict``; :func:`load_policy` rebuilds it), ``checkpoint.pt``, ``eval.json`` (the final
  greedy evaluation), ``returns.png`` and ``success.png``.
- ``compare`` runs every filter for ``--seeds`` consecutive seeds into ``OUT/<filter>-seed<k>``
  and writes ``OUT/compare.md`` (a markdown table) and ``OUT/compare.png``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import (
    CatTensors,
    Compose,
    DTypeCastTransform,
    ExplorationType,
    InitTracker,
    ObservationNorm,
    RewardScaling,
    RewardSum,
    TransformedEnv,
    UnsqueezeTransform,
    set_exploration_type,
)
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate

import configs
from torchpf import KalmanFilterTransform, ParticleFilterTransform

TASKS = ("grid", "car")
FILTERS = ("none", "kf", "pf")
ACTIVATIONS = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "elu": torch.nn.ELU}
LOSSES = ("l2", "l1", "smooth_l1")
RESAMPLING = ("systematic", "stratified", "multinomial", "residual")
TASK_KEYS = ("num_particles", "reward_scale", "target_input")  # null: from cfg["tasks"][task]
AGENT_INPUT = "agent_input"
METRIC_COLUMNS = ("iteration", "frames", "fps", "collect_fps", "loss", "episodes", "train_return",
                  "train_success", "eps", "time_collect", "time_update", "wall", "eval_success",
                  "eval_return", "eval_obs_rmse")


# ---------------------------------------------------------------------------------------------------
# configuration: configs/dqn.yaml, every key a flag
# ---------------------------------------------------------------------------------------------------
def _bool(text: str) -> bool:
    if text.lower() in {"1", "true", "yes", "on"}:
        return True
    if text.lower() in {"0", "false", "no", "off"}:
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _none_or(kind):
    def convert(text: str):
        return None if text.lower() in {"null", "none"} else kind(text)
    convert.__name__ = kind.__name__
    return convert


# key -> (type, nargs, help). Every key of configs/dqn.yaml but `tasks` (checked in load_config).
FLAGS = {
    "task": (str, None, "task config naming the env: grid | car (alias: --env)"),
    "filter": (str, None, "state estimate the agent sees: none (raw measurement) | kf (Kalman/EKF, grid only) | pf"),
    "seed": (int, None, "seed of torch, numpy, Python, the env and the filter"),
    "device": (str, None, "cpu | cuda | cuda:N: env, filter, networks and replay buffer"),
    "num_threads": (int, None, "torch CPU threads (0: torch's default); 1 is fastest on a shared machine"),
    "out": (str, None, "run directory"),
    "num_envs": (int, None, "parallel episodes in the one batched env"),
    "total_frames": (int, None, "env steps to collect over all envs (a resume continues up to this)"),
    "frames_per_batch": (int, None, "frames per collector iteration (a multiple of --num-envs)"),
    "init_random_frames": (int, None, "frames of uniformly random actions before learning starts"),
    "eps_init": (float, None, "initial epsilon of EGreedyModule"),
    "eps_end": (float, None, "final epsilon"),
    "eps_frames": (int, None, "frames over which epsilon anneals linearly"),
    "buffer_size": (int, None, "replay buffer capacity, frames"),
    "batch_size": (int, None, "frames per gradient step"),
    "updates_per_batch": (int, None, "gradient steps per collector iteration"),
    "checkpoint_replay": (_bool, None, "true: store the replay buffer in checkpoints; false: a resume refills it"),
    "hidden": (int, "+", "MLP hidden widths, e.g. --hidden 128 128"),
    "activation": (str, None, "MLP activation: relu | tanh | elu"),
    "lr": (float, None, "Adam learning rate"),
    "gamma": (float, None, "discount"),
    "loss_function": (str, None, "DQNLoss loss: l2 | l1 | smooth_l1"),
    "tau": (float, None, "SoftUpdate rate per gradient step: target <- (1 - tau) target + tau online"),
    "max_grad_norm": (float, None, "gradient-norm clip (0 disables)"),
    "num_particles": (_none_or(int), None, "particles per filter (null: the task's default)"),
    "resampling": (str, None, "PF resampling: systematic | stratified | multinomial | residual"),
    "ess_threshold": (float, None, "PF resamples when ESS < this x N (0..1]"),
    "obs_model": (_none_or(str), None, "grid sensor: radar | cartesian (null: configs/grid.yaml)"),
    "obs_sigma": (_none_or(float), None, "grid cartesian observation noise (null: configs/grid.yaml)"),
    "range_sigma": (_none_or(float), None, "grid radar range noise (null: configs/grid.yaml)"),
    "bearing_sigma": (_none_or(float), None, "grid radar bearing noise, rad (null: configs/grid.yaml)"),
    "process_sigma": (_none_or(float), None, "grid process noise (null: configs/grid.yaml)"),
    "angle_noise": (_none_or(float), None, "car radar direction noise, deg (null: tasks.car.angle_noise)"),
    "distance_noise": (_none_or(float), None, "car radar distance noise, px (null: tasks.car.distance_noise)"),
    "car_filter": (str, None, "car PF: radar (one PF per radar) | pose (Monte Carlo localisation)"),
    "reward_scale": (_none_or(float), None, "reward fed to the loss = reward x this (null: the task's default)"),
    "target_input": (_none_or(_bool), None, "grid: add the next node's index to the agent input (null: task default)"),
    "log_every": (int, None, "iterations between progress lines"),
    "eval_every": (int, None, "frames between greedy evaluations during training (0: only at the end)"),
    "eval_episodes": (int, None, "noisy episodes of the final greedy evaluation"),
    "eval_episodes_during": (int, None, "noisy episodes of each evaluation during training"),
    "eval_seed": (int, None, "seed of the evaluation env and filter"),
    "checkpoint_every": (int, None, "frames between checkpoints (one more at the end)"),
}


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (``trainers.dqn: error: ...``), no usage dump, exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def load_config(path: str | None = None) -> dict:
    """``configs/dqn.yaml`` (or the YAML at ``path``); raises ValueError on an unknown or missing key."""
    cfg = configs.load("dqn" if path is None else path)
    unknown = set(cfg) - set(FLAGS) - {"tasks"}
    missing = set(FLAGS) - set(cfg)
    if unknown or missing:
        raise ValueError(f"config {path or 'dqn'}: unknown keys {sorted(unknown)}, missing keys {sorted(missing)}")
    return cfg


def _add_flags(parser: argparse.ArgumentParser, skip=()) -> None:
    defaults = load_config()
    parser.add_argument("--config", default=None, help="YAML config replacing configs/dqn.yaml")
    parser.add_argument("--resume", default=None, metavar="DIR",
                        help="continue the run in DIR (its config.json; flags given here override it)")
    for key, (kind, nargs, text) in FLAGS.items():
        if key in skip:
            continue
        names = [f"--{key.replace('_', '-')}"] + (["--env"] if key == "task" else [])
        shown = " ".join(map(str, defaults[key])) if isinstance(defaults[key], list) else defaults[key]
        parser.add_argument(*names, dest=key, type=kind, nargs=nargs, default=None,
                            help=f"{text} [configs/dqn.yaml: {shown}]")


def parse_args(argv=None) -> tuple[str, dict, dict]:
    """``(command, config, extra)``: command ``train`` or ``compare``; ``extra`` holds compare's options."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = "compare" if argv[:1] == ["compare"] else "train"
    if command == "compare":
        argv = argv[1:]
        parser = _Parser(prog="trainers.dqn compare",
                         description="Train every filter for several seeds; write OUT/compare.md and compare.png.")
        _add_flags(parser, skip=("filter",))
        parser.add_argument("--filter", dest="filters", nargs="+", default=None,
                            help="filters to compare (default: none kf pf on the grid, none pf on the car)")
        parser.add_argument("--seeds", type=int, default=2, help="seeds per filter: --seed, --seed + 1, ...")
    else:
        parser = _Parser(prog="trainers.dqn", description=__doc__.split("\n\n")[0] +
                         " Every flag overrides the configs/dqn.yaml key of the same name.",
                         epilog="Subcommand: `python -m trainers.dqn compare --filter none kf pf --seeds 2 ...` "
                                "(see `compare --help`).")
        _add_flags(parser)
    args = vars(parser.parse_args(argv))
    extra = {k: args.pop(k) for k in ("filters", "seeds") if k in args}
    config_path, resume = args.pop("config"), args.pop("resume")
    if resume is not None:
        if command == "compare":
            raise ValueError("--resume is for one run, not for compare")
        cfg_file = Path(resume) / "config.json"
        if not cfg_file.is_file():
            raise ValueError(f"--resume {resume!r}: no config.json there (not a run directory of trainers.dqn)")
        cfg = json.loads(cfg_file.read_text())
        cfg["out"] = str(resume)
    else:
        cfg = load_config(config_path)
    cfg.update({k: v for k, v in args.items() if v is not None})
    cfg["resume"] = resume is not None
    return command, cfg, extra


def resolve(cfg: dict) -> dict:
    """Fill the ``[task]`` keys from ``cfg["tasks"][task]`` and check every value (ValueError)."""
    cfg = dict(cfg)
    if cfg["task"] not in TASKS:
        raise ValueError(f"task (--env) must be one of {TASKS}, got {cfg['task']!r}")
    task_defaults = cfg["tasks"][cfg["task"]]
    for key in TASK_KEYS + (("angle_noise", "distance_noise") if cfg["task"] == "car" else ()):
        if cfg[key] is None:
            cfg[key] = task_defaults.get(key)
    if cfg["task"] == "car" and cfg["num_particles"] is None:
        cfg["num_particles"] = configs.load("car")["filter"][cfg["car_filter"]]["num_particles"]
    choices = {"filter": FILTERS, "activation": tuple(ACTIVATIONS), "loss_function": LOSSES,
               "resampling": RESAMPLING, "car_filter": ("radar", "pose"), "obs_model": (None, "radar", "cartesian")}
    for key, allowed in choices.items():
        if cfg[key] not in allowed:
            raise ValueError(f"{key} has no value {cfg[key]!r}; expected one of {[a for a in allowed if a]}")
    if cfg["task"] == "car" and cfg["filter"] == "kf":
        raise ValueError("--filter kf is not available for the car env (its radar readings have no "
                         "linear-Gaussian model); use --filter none or pf")
    positive_int = ("num_envs", "total_frames", "frames_per_batch", "buffer_size", "batch_size", "eps_frames",
                    "log_every", "eval_episodes", "eval_episodes_during", "checkpoint_every", "num_particles")
    for key in positive_int:
        if not isinstance(cfg[key], int) or cfg[key] <= 0:
            raise ValueError(f"{key} must be an integer > 0, got {cfg[key]!r}")
    for key in ("init_random_frames", "updates_per_batch", "eval_every", "num_threads"):
        if not isinstance(cfg[key], int) or cfg[key] < 0:
            raise ValueError(f"{key} must be an integer >= 0, got {cfg[key]!r}")
    if cfg["frames_per_batch"] % cfg["num_envs"]:
        raise ValueError(f"frames_per_batch ({cfg['frames_per_batch']}) must be a multiple of num_envs "
                         f"({cfg['num_envs']})")
    for key, lo, hi in (("lr", 0, math.inf), ("gamma", 0, 1), ("tau", 0, 1), ("eps_init", 0, 1), ("eps_end", 0, 1),
                        ("ess_threshold", 0, 1), ("reward_scale", 0, math.inf)):
        v = cfg[key]
        if not isinstance(v, (int, float)) or not (lo < v <= hi if key != "eps_end" else lo <= v <= hi):
            raise ValueError(f"{key} must be a number in ({lo}, {hi}], got {v!r}")
    if not isinstance(cfg["max_grad_norm"], (int, float)) or cfg["max_grad_norm"] < 0:
        raise ValueError(f"max_grad_norm must be >= 0, got {cfg['max_grad_norm']!r}")
    if not cfg["hidden"] or any(not isinstance(h, int) or h <= 0 for h in cfg["hidden"]):
        raise ValueError(f"hidden must be a list of widths > 0, got {cfg['hidden']!r}")
    try:
        device = torch.device(cfg["device"])
    except (RuntimeError, TypeError):
        device = None
    if device is None or device.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be cpu, cuda or cuda:N, got {cfg['device']!r}")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {cfg['device']!r} requested but torch.cuda.is_available() is False")
    return cfg


# ---------------------------------------------------------------------------------------------------
# env and networks
# ---------------------------------------------------------------------------------------------------
def make_base_env(cfg: dict, num_envs: int):
    """The task's batched env (``GridNavEnv`` or ``CarEnv``), noise overrides from ``cfg``."""
    device = torch.device(cfg["device"])
    if cfg["task"] == "grid":
        from envs.grid import GridNavEnv
        noise = {k: cfg[k] for k in ("obs_model", "obs_sigma", "range_sigma", "bearing_sigma", "process_sigma")
                 if cfg[k] is not None}
        return GridNavEnv(batch_size=[num_envs], one_hot_actions=True, device=device, **noise)
    try:
        from envs.car import CarEnv
    except ImportError as err:
        raise ValueError(f"--env car needs envs/car.py (CarEnv), which does not import: {err}") from err
    return CarEnv(batch_size=[num_envs], angle_noise=cfg["angle_noise"], distance_noise=cfg["distance_noise"],
                  device=device)


def _car_model(base, kind: str):
    """The car env's state-space model for ``car_filter`` (``radar`` or ``pose``), if it offers a choice."""
    import inspect
    params = inspect.signature(base.state_space_model).parameters
    for name in ("kind", "filter", "model"):
        if name in params:
            return base.state_space_model(**{name: kind})
    if kind != "radar":
        raise ValueError(f"car_filter {kind!r}: CarEnv.state_space_model() offers only its default model")
    return base.state_space_model()


def make_env(cfg: dict, num_envs: int, seed: int) -> TransformedEnv:
    """``TransformedEnv(base, Compose(filter?, InitTracker, RewardSum, RewardScaling, input transforms))``.

    The agent's input is ``"agent_input"``: the (filtered) observation scaled to about [-1, 1] (grid:
    by the domain) or [0, 1] (car: by the radar's max length), plus the grid's next-node index over
    the number of nodes when ``target_input`` is set.
    """
    base = make_base_env(cfg, num_envs)
    transforms = []
    if cfg["filter"] == "pf":
        model = _car_model(base, cfg["car_filter"]) if cfg["task"] == "car" else None
        transforms.append(ParticleFilterTransform(model, num_particles=cfg["num_particles"],
                                                  resampling=cfg["resampling"], ess_threshold=cfg["ess_threshold"],
                                                  seed=seed + 1))
    elif cfg["filter"] == "kf":
        transforms.append(KalmanFilterTransform(seed=seed + 1))
    transforms += [InitTracker(), RewardSum(), RewardScaling(loc=0.0, scale=float(cfg["reward_scale"]))]
    if cfg["task"] == "grid":
        lo, hi = map(float, base.config["domain"])
        transforms.append(ObservationNorm(loc=(lo + hi) / 2, scale=(hi - lo) / 2, standard_normal=True,
                                          in_keys=["observation"], out_keys=["observation_scaled"]))
    else:
        max_length = float(configs.load("car")["radar"]["max_length"])
        transforms.append(ObservationNorm(loc=0.0, scale=max_length, standard_normal=True,
                                          in_keys=["observation"], out_keys=["observation_scaled"]))
    parts = ["observation_scaled"]
    if cfg["task"] == "grid" and cfg["target_input"]:
        transforms += [DTypeCastTransform(torch.int64, torch.float32, in_keys=["target_index"],
                                          out_keys=["target_progress"]),
                       UnsqueezeTransform(-1, in_keys=["target_progress"]),
                       ObservationNorm(loc=0.0, scale=1.0 / base.num_nodes, in_keys=["target_progress"])]
        parts.append("target_progress")
    transforms.append(CatTensors(parts, out_key=AGENT_INPUT))
    env = TransformedEnv(base, Compose(*transforms))
    env.set_seed(seed)
    return env


def make_actor(cfg: dict, env: TransformedEnv) -> QValueActor:
    """``QValueActor(MLP)`` reading ``"agent_input"``, one Q-value per discrete action of ``env``."""
    spec = env.action_spec_unbatched  # one env's action: OneHot(24) (grid) or Categorical(4) (car)
    num_actions = int(spec.space.n)
    mlp = MLP(in_features=env.observation_spec[AGENT_INPUT].shape[-1], out_features=num_actions,
              num_cells=list(cfg["hidden"]), activation_class=ACTIVATIONS[cfg["activation"]],
              device=torch.device(cfg["device"]))
    return QValueActor(mlp, in_keys=[AGENT_INPUT], spec=spec)


def load_policy(run_dir: str | os.PathLike, device: str | None = None) -> tuple[QValueActor, dict]:
    """The trained greedy actor of a run (``policy.pt``) and the run's config; ``device`` overrides."""
    run_dir = Path(run_dir)
    cfg = json.loads((run_dir / "config.json").read_text())
    if device is not None:
        cfg["device"] = device
    cfg = resolve(cfg)
    env = make_env(cfg, 1, cfg["seed"])
    actor = make_actor(cfg, env)
    actor.load_state_dict(torch.load(run_dir / "policy.pt", map_location=cfg["device"], weights_only=True))
    env.close()
    return actor, cfg


# ---------------------------------------------------------------------------------------------------
# evaluation: the greedy policy over many noisy episodes, batched
# ---------------------------------------------------------------------------------------------------
def max_episode_steps(cfg: dict, env) -> int:
    base = env.base_env
    steps = getattr(base, "max_steps", None)
    if steps is None:
        task = configs.load(cfg["task"])
        steps = task["max_steps"] if "max_steps" in task else task["car"]["max_steps"]
    return int(steps)


@torch.no_grad()
def evaluate(env: TransformedEnv, actor, max_steps: int) -> dict:
    """First-episode success rate, mean return and position error of ``actor`` acting greedily.

    ``env`` is batched (one row per episode); it runs ``max_steps`` steps so every row finishes
    its first episode (later episodes of a row are ignored). The tensordicts are not stacked, so
    filter clouds never pile up in memory.
    """
    rows = env.batch_size.numel()
    device = env.device
    finished = torch.zeros(rows, dtype=torch.bool, device=device)
    success = torch.zeros(rows, dtype=torch.bool, device=device)
    returns = torch.zeros(rows, device=device)
    err_sum, err_count = torch.zeros((), device=device), 0
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        for _ in range(max_steps):
            td = actor(td)
            td, root = env.step_and_maybe_reset(td)
            nxt = td["next"]
            done = nxt["done"].reshape(rows)
            live = ~finished
            if "true_state" in nxt.keys():
                err = (nxt["observation"] - nxt["true_state"]).pow(2).sum(-1).reshape(rows)
                err_sum = err_sum + err[live].sum()
                err_count += int(live.sum())
            ended = done & live
            if "success" in nxt.keys():
                won = nxt["success"].reshape(rows)
            else:  # no success key (car): survived to the step limit
                won = nxt["truncated"].reshape(rows) & ~nxt["terminated"].reshape(rows)
            success = torch.where(ended, won, success)
            returns = torch.where(ended, nxt["episode_reward"].reshape(rows), returns)
            finished = finished | done
            td = root
            if bool(finished.all()):
                break
    return {"success_rate": float(success.float().mean()), "mean_return": float(returns.mean()),
            "std_return": float(returns.std()) if rows > 1 else 0.0, "episodes": rows,
            "unfinished": int((~finished).sum()),
            "obs_rmse": math.sqrt(float(err_sum) / err_count) if err_count else float("nan")}


# ---------------------------------------------------------------------------------------------------
# run directory: metrics, checkpoints (atomic), figures
# ---------------------------------------------------------------------------------------------------
def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _atomic_text(text: str, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_metrics(rows: list[dict], out: Path) -> None:
    _atomic_text(json.dumps(rows, indent=0), out / "metrics.json")
    tmp = out / "metrics.csv.tmp"
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=METRIC_COLUMNS)
        writer.writeheader()
        writer.writerows([{k: row.get(k, "") for k in METRIC_COLUMNS} for row in rows])
    os.replace(tmp, out / "metrics.csv")


def _series(rows, key):
    pts = [(r["frames"], r[key]) for r in rows if r.get(key) is not None and not
           (isinstance(r[key], float) and math.isnan(r[key]))]
    return np.array([p[0] for p in pts]), np.array([p[1] for p in pts], dtype=float)


def _smooth(y: np.ndarray, width: int) -> np.ndarray:
    if len(y) < width or width <= 1:
        return y
    kernel = np.ones(width) / width
    head = np.array([y[: i + 1].mean() for i in range(width - 1)])
    return np.concatenate([head, np.convolve(y, kernel, mode="valid")])


def plot_run(out: Path, title: str = "") -> None:
    """``returns.png`` (training and greedy returns) and ``success.png`` (greedy success) of a run."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = json.loads((out / "metrics.json").read_text())
    fig, ax = plt.subplots(figsize=(7, 4))
    x, y = _series(rows, "train_return")
    if len(x):
        ax.plot(x, y, color="tab:blue", alpha=0.25, lw=0.8, label="training episodes (per iteration)")
        ax.plot(x, _smooth(y, 20), color="tab:blue", label="training, 20-iteration mean")
    x, y = _series(rows, "eval_return")
    if len(x):
        ax.plot(x, y, "o-", color="tab:red", label="greedy evaluation")
    ax.set_xlabel("frames")
    ax.set_ylabel("episode return")
    ax.set_title(title or "DQN returns")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "returns.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    x, y = _series(rows, "train_success")
    if len(x):
        ax.plot(x, _smooth(y, 20), color="tab:blue", label="training (exploring), 20-iteration mean")
    x, y = _series(rows, "eval_success")
    if len(x):
        ax.plot(x, y, "o-", color="tab:red", label="greedy evaluation")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("frames")
    ax.set_ylabel("success rate")
    ax.set_title(title or "DQN success rate")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "success.png", dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------------
# training
# ---------------------------------------------------------------------------------------------------
def train(cfg: dict) -> dict:
    """Train one DQN as configured; returns the final evaluation (also in ``OUT/eval.json``)."""
    cfg = resolve(cfg)
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device(cfg["device"])
    ckpt_path = out / "checkpoint.pt"
    checkpoint = None
    if cfg["resume"]:
        if not ckpt_path.is_file():
            raise ValueError(f"--resume {str(out)!r}: no checkpoint.pt there")
        checkpoint = torch.load(ckpt_path, map_location=device, weights_only=False)
    saved_cfg = {k: v for k, v in cfg.items() if k != "resume"}
    _atomic_text(json.dumps(saved_cfg, indent=2), out / "config.json")

    # seeding
    if cfg["num_threads"] > 0:
        torch.set_num_threads(cfg["num_threads"])
    seed = int(cfg["seed"])
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 (third-party code may draw from numpy's global RNG)
    torch.manual_seed(seed)
    frames = checkpoint["frames"] if checkpoint else 0
    iteration = checkpoint["iteration"] if checkpoint else 0

    # env, policy, exploration
    env = make_env(cfg, cfg["num_envs"], seed + frames)
    actor = make_actor(cfg, env)
    explore = EGreedyModule(env.action_spec_unbatched, eps_init=float(cfg["eps_init"]), eps_end=float(cfg["eps_end"]),
                            annealing_num_steps=int(cfg["eps_frames"]), device=device)
    policy = TensorDictSequential(actor, explore)

    # loss, target network, optimiser
    loss_module = DQNLoss(actor, loss_function=cfg["loss_function"], delay_value=True, double_dqn=True,
                          action_space=env.action_spec_unbatched)
    loss_module.make_value_estimator(gamma=float(cfg["gamma"]))
    target_updater = SoftUpdate(loss_module, tau=float(cfg["tau"]))
    optim = torch.optim.Adam(loss_module.parameters(), lr=float(cfg["lr"]))

    # replay buffer (the collector already dropped the filter clouds: keys starting with "_")
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(int(cfg["buffer_size"]), device=device),
                                    batch_size=int(cfg["batch_size"]))
    rows: list[dict] = []
    if checkpoint:
        actor.load_state_dict(checkpoint["actor"])
        loss_module.load_state_dict(checkpoint["loss"])
        optim.load_state_dict(checkpoint["optim"])
        explore.load_state_dict(checkpoint["explore"])
        if checkpoint.get("replay") is not None:
            buffer.load_state_dict(checkpoint["replay"])
        rows = checkpoint["metrics"]
        torch.set_rng_state(checkpoint["rng"]["torch"].cpu())
        np.random.set_state(checkpoint["rng"]["numpy"])  # noqa: NPY002
        random.setstate(checkpoint["rng"]["python"])
        if device.type == "cuda" and checkpoint["rng"].get("cuda") is not None:
            torch.cuda.set_rng_state_all([s.cpu() for s in checkpoint["rng"]["cuda"]])
        print(f"resumed {out} at {frames:,} frames (iteration {iteration}, replay {len(buffer):,} frames)",
              flush=True)

    def save_checkpoint():
        state = {"frames": frames, "iteration": iteration, "actor": actor.state_dict(),
                 "loss": loss_module.state_dict(), "optim": optim.state_dict(), "explore": explore.state_dict(),
                 "replay": buffer.state_dict() if cfg["checkpoint_replay"] else None, "metrics": rows,
                 "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),  # noqa: NPY002
                         "python": random.getstate(),
                         "cuda": torch.cuda.get_rng_state_all() if device.type == "cuda" else None},
                 "config": saved_cfg}
        _atomic_save(state, ckpt_path)
        _atomic_save(actor.state_dict(), out / "policy.pt")
        write_metrics(rows, out)

    eval_env = make_env(cfg, cfg["eval_episodes_during"], cfg["eval_seed"])
    steps_limit = max_episode_steps(cfg, env)

    def run_eval(eval_env_):
        eval_env_.set_seed(cfg["eval_seed"])
        for t in eval_env_.transform:
            if isinstance(t, (ParticleFilterTransform, KalmanFilterTransform)):
                t.set_seed(cfg["eval_seed"] + 1)
        return evaluate(eval_env_, actor, steps_limit)

    remaining = cfg["total_frames"] - frames
    print(f"DQN {cfg['task']} filter={cfg['filter']} seed={seed} envs={cfg['num_envs']} device={device} "
          f"frames {frames:,}/{cfg['total_frames']:,} -> {out}", flush=True)
    next_eval = (frames // cfg["eval_every"] + 1) * cfg["eval_every"] if cfg["eval_every"] else math.inf
    next_ckpt = (frames // cfg["checkpoint_every"] + 1) * cfg["checkpoint_every"]
    start_wall = time.perf_counter() - (rows[-1]["wall"] if rows else 0.0)
    if remaining > 0:
        collector = Collector(env, policy, frames_per_batch=cfg["frames_per_batch"], total_frames=remaining,
                              init_random_frames=max(0, cfg["init_random_frames"] - len(buffer)),
                              device=device, storing_device=device)
        interval: list[dict] = []
        t_mark = time.perf_counter()
        for data in collector:
            t_collected = time.perf_counter()
            n = data.numel()
            frames += n
            iteration += 1
            buffer.extend(data.reshape(-1))
            explore.step(n)

            losses = []
            if len(buffer) >= max(cfg["batch_size"], cfg["init_random_frames"]):
                for _ in range(cfg["updates_per_batch"]):
                    batch = buffer.sample()
                    loss = loss_module(batch)["loss"]
                    optim.zero_grad()
                    loss.backward()
                    if cfg["max_grad_norm"] > 0:
                        torch.nn.utils.clip_grad_norm_(loss_module.parameters(), cfg["max_grad_norm"])
                    optim.step()
                    target_updater.step()
                    losses.append(loss.detach())
            t_updated = time.perf_counter()

            done = data["next", "done"].reshape(-1)
            ep_returns = data["next", "episode_reward"].reshape(-1)[done]
            ep_success = (data["next", "success"].reshape(-1)[done] if "success" in data["next"].keys()
                          else (data["next", "truncated"] & ~data["next", "terminated"]).reshape(-1)[done])
            row = {"iteration": iteration, "frames": frames,
                   "fps": n / (t_updated - t_mark), "collect_fps": n / (t_collected - t_mark),
                   "loss": float(torch.stack(losses).mean()) if losses else None,
                   "episodes": int(done.sum()),
                   "train_return": float(ep_returns.mean()) if len(ep_returns) else None,
                   "train_success": float(ep_success.float().mean()) if len(ep_success) else None,
                   "eps": float(explore.eps), "time_collect": t_collected - t_mark,
                   "time_update": t_updated - t_collected, "wall": t_updated - start_wall}
            if frames >= next_eval:
                result = run_eval(eval_env)
                row.update(eval_success=result["success_rate"], eval_return=result["mean_return"],
                           eval_obs_rmse=result["obs_rmse"])
                next_eval += cfg["eval_every"]
            rows.append(row)
            interval.append(row)

            if iteration % cfg["log_every"] == 0 or "eval_success" in row:
                secs = sum(r["time_collect"] + r["time_update"] for r in interval)
                eps_n = sum(r["episodes"] for r in interval)
                rets = [r["train_return"] * r["episodes"] for r in interval if r["train_return"] is not None]
                succ = [r["train_success"] * r["episodes"] for r in interval if r["train_success"] is not None]
                ls = [r["loss"] for r in interval if r["loss"] is not None]
                line = (f"frames {frames:>9,}/{cfg['total_frames']:,} | fps {len(interval) * n / secs:7.0f}"
                        f" | loss {np.mean(ls) if ls else float('nan'):8.4f}"
                        f" | return {sum(rets) / eps_n if eps_n else float('nan'):10.1f} (n={eps_n})"
                        f" | success {sum(succ) / eps_n if eps_n else float('nan'):5.3f} | eps {row['eps']:.3f}")
                if "eval_success" in row:
                    line += f" | greedy success {row['eval_success']:.3f} return {row['eval_return']:.1f}"
                print(line, flush=True)
                interval = []
            if frames >= next_ckpt:
                save_checkpoint()
                next_ckpt += cfg["checkpoint_every"]
            t_mark = time.perf_counter()
        collector.shutdown()
    save_checkpoint()
    eval_env.close()

    # the final greedy evaluation, over eval_episodes noisy episodes
    final_env = make_env(cfg, cfg["eval_episodes"], cfg["eval_seed"])
    result = run_eval(final_env)
    final_env.close()
    env.close()
    result.update(frames=frames, filter=cfg["filter"], task=cfg["task"], seed=seed,
                  train_fps=float(np.mean([r["fps"] for r in rows])) if rows else float("nan"),
                  wall_s=rows[-1]["wall"] if rows else 0.0)
    _atomic_text(json.dumps(result, indent=2), out / "eval.json")
    plot_run(out, title=f"DQN {cfg['task']}, filter {cfg['filter']}, seed {seed}")
    print(f"greedy policy over {result['episodes']} noisy episodes: success {result['success_rate']:.3f}, "
          f"return {result['mean_return']:.1f} +- {result['std_return']:.1f}, obs RMSE {result['obs_rmse']:.3f}"
          f" -> {out}", flush=True)
    return result


# ---------------------------------------------------------------------------------------------------
# compare: every filter over several seeds, a markdown table and a figure
# ---------------------------------------------------------------------------------------------------
def compare(cfg: dict, filters: list[str] | None, seeds: int) -> list[dict]:
    """Train each filter for ``seeds`` seeds into ``OUT/<filter>-seed<k>``; write compare.md/.png."""
    if filters is None:
        filters = ["none", "kf", "pf"] if cfg["task"] == "grid" else ["none", "pf"]
    if not isinstance(seeds, int) or seeds <= 0:
        raise ValueError(f"--seeds must be an integer > 0, got {seeds!r}")
    out = Path(cfg["out"])
    for filt in filters:  # check every arm before the first one trains
        resolve({**cfg, "filter": filt})
    results = []
    for filt in filters:
        for k in range(seeds):
            seed = int(cfg["seed"]) + k
            run_cfg = {**cfg, "filter": filt, "seed": seed, "out": str(out / f"{filt}-seed{seed}"), "resume": False}
            results.append(train(run_cfg))
    _write_comparison(results, filters, cfg, out)
    return results


def _write_comparison(results: list[dict], filters: list[str], cfg: dict, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = [f"# DQN on the {cfg['task']} task: none / kf / pf", "",
             f"{cfg['total_frames']:,} frames per run, {cfg['num_envs']} envs; greedy policy over "
             f"{cfg['eval_episodes']} noisy episodes; mean +- sd over seeds.", "",
             "| filter | seeds | greedy success | greedy return | obs RMSE | train fps | wall s |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    fig, (ax_curve, ax_bar) = plt.subplots(1, 2, figsize=(11, 4))
    for i, filt in enumerate(filters):
        runs = [r for r in results if r["filter"] == filt]
        s = np.array([r["success_rate"] for r in runs])
        ret = np.array([r["mean_return"] for r in runs])
        rmse = np.array([r["obs_rmse"] for r in runs])
        fps = np.array([r["train_fps"] for r in runs])
        wall = np.array([r["wall_s"] for r in runs])
        lines.append(f"| {filt} | {len(runs)} | {s.mean():.3f} +- {s.std():.3f} | {ret.mean():.1f} +- {ret.std():.1f}"
                     f" | {np.nanmean(rmse) if np.isfinite(rmse).any() else float('nan'):.3f} | {fps.mean():.0f}"
                     f" | {wall.mean():.1f} |")
        curves = []
        for r in runs:
            rows = json.loads((out / f"{filt}-seed{r['seed']}" / "metrics.json").read_text())
            curves.append(_series(rows, "eval_success"))
        if curves and all(len(c[0]) for c in curves):
            n = min(len(c[0]) for c in curves)
            x = curves[0][0][:n]
            ys = np.stack([c[1][:n] for c in curves])
            ax_curve.plot(x, ys.mean(0), "o-", label=filt, color=f"C{i}")
            ax_curve.fill_between(x, ys.min(0), ys.max(0), alpha=0.2, color=f"C{i}")
        ax_bar.bar(i, s.mean(), yerr=s.std() if len(s) > 1 else None, color=f"C{i}", capsize=4)
        ax_bar.scatter(np.full(len(s), i), s, color="k", s=12, zorder=3)
    ax_curve.set_xlabel("frames")
    ax_curve.set_ylabel("greedy success rate (during training)")
    ax_curve.set_ylim(-0.02, 1.02)
    if ax_curve.lines:
        ax_curve.legend()
    ax_bar.set_xticks(range(len(filters)), filters)
    ax_bar.set_ylabel(f"final greedy success ({cfg['eval_episodes']} episodes)")
    ax_bar.set_ylim(0, 1.02)
    fig.suptitle(f"DQN, {cfg['task']} task: filters over seeds")
    fig.tight_layout()
    fig.savefig(out / "compare.png", dpi=120)
    plt.close(fig)
    _atomic_text("\n".join(lines) + "\n", out / "compare.md")
    print("\n".join(lines), flush=True)


def main(argv=None) -> dict | list[dict]:
    """Command-line entry: ``train`` (default) or ``compare``; bad values exit with one line."""
    try:
        command, cfg, extra = parse_args(argv)
        resolve(cfg)
        if command == "compare":
            for filt in extra["filters"] or []:
                resolve({**cfg, "filter": filt})
            if extra["seeds"] <= 0:
                raise ValueError(f"--seeds must be an integer > 0, got {extra['seeds']}")
        make_base_env(resolve(cfg), 1).close()  # the env's own checks (noise values) fail here, not mid-run
    except ValueError as err:
        args = list(sys.argv[1:] if argv is None else argv)
        prog = "trainers.dqn compare" if args[:1] == ["compare"] else "trainers.dqn"
        sys.stderr.write(f"{prog}: error: {err}\n")
        raise SystemExit(2) from None
    if command == "compare":
        return compare(cfg, extra["filters"], extra["seeds"])
    return train(cfg)


if __name__ == "__main__":
    main()

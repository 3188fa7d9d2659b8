"""DQN from stock TorchRL parts, the filter in the env's transform stack: the project's extension.

    env        TransformedEnv(GridNavEnv | CarEnv, Compose(ParticleFilterTransform | KalmanFilterTransform | -,
                   InitTracker, RewardSum, RewardScaling, ObservationNorm, ..., CatTensors -> "agent_input"))
    policy     QValueActor(MLP), EGreedyModule;  Collector;  TensorDictReplayBuffer(LazyTensorStorage)
    loss       DQNLoss(double_dqn=True, delay_value=True), SoftUpdate, Adam

    python -m trainers.dqn --filter pf --out runs/dqn-pf        # every flag and its default: --help
    python -m trainers.dqn --task car --track oval --car-filter pose --out runs/dqn-car
    python -m trainers.dqn --resume runs/dqn-pf --total-frames 400000

The agent sees "agent_input": the (filtered) "observation" scaled to about [-1, 1] (grid: by the domain; car:
by the radar's max length), plus on the grid the next node's index over the number of nodes (the guiding
reward depends on it). The loss sees reward x reward_scale; returns are logged in the env's units. The
collector drops keys starting with "_", so filter clouds never reach the replay buffer.

Every checkpoint_every frames the collector ends, a checkpoint is written (networks, optimiser, epsilon,
replay contents, counters, history, every RNG state: tensors and plain values only) and a new collector
starts fresh episodes, the env and filter seeded from (seed, frames): a run killed at any moment and resumed
with --resume ends exactly as the uninterrupted run. The greedy evaluation runs one batched env of
eval_episodes noisy episodes (seeded with eval_seed; the first episode of each row counts; success: the
env's "success", or on the car reaching the step limit). The run directory holds config.json,
checkpoint.pt (and .prev.pt), history.json (a row per iteration), policy.pt (see load_policy), figures, and
metrics.json (what main returns; written last).

A config file (--config, or the config.json of a run resumed) is checked against CONFIG_SCHEMA, key by key, and
its values are used as values (never turned back into command-line words); the memory the run needs is checked
against the machine's (memory_needed) before anything is written; the run holds its directory's lock (one
writer) until metrics.json is written; Ctrl-C ends it with one line naming the last checkpoint and the
--resume command, exit code 130.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, ExplorationType, RewardSum, TransformedEnv, UnsqueezeTransform, set_exploration_type
from torchrl.envs.transforms import CatTensors, DTypeCastTransform, InitTracker, ObservationNorm, RewardScaling
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate

import configs
from envs.car import CarEnv
from envs.grid import GridNavEnv
from torchpf import KalmanFilterTransform, ParticleFilterTransform
from trainers import cli
from trainers.rundir import (
    CONFIG,
    Anything,
    CoreShare,
    Float,
    Int,
    ListOf,
    MapOf,
    Nullable,
    OneOf,
    Record,
    RunDir,
    RunError,
    Spec,
    capture_rng,
    restore_rng,
    rng_spec,
    seed_everything,
    validate,
)

PROG = "python -m trainers.dqn"
DEFAULTS = configs.load("dqn")
GROUPS = ("env", "collector", "buffer", "network", "loss", "optim", "logging")
SECTIONS = ("tasks", "compare")  # not flags
MUTABLE = ("total_frames", "out", "log_every", "figures", "threads")  # what a resume may change (not the results)
ACTIVATIONS = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "elu": torch.nn.ELU}
GRID_NOISE = ("obs_model", "obs_sigma", "range_sigma", "bearing_sigma", "process_sigma")
AGENT_INPUT = "agent_input"


CHOICES = {"task": ("grid", "car"), "filter": ("none", "kf", "pf"), "car_filter": ("radar", "pose"),
           "resampling": ("systematic", "stratified", "multinomial", "residual"), "activation": tuple(ACTIVATIONS),
           "obs_model": ("radar", "cartesian", None), "loss_function": ("l2", "l1", "smooth_l1")}
TYPES = {"seed": cli.seed_int, "eval_seed": cli.seed_int, "device": cli.device_arg, "threads": cli.thread_count,
         **dict.fromkeys(("num_envs", "num_particles", "total_frames", "frames_per_batch", "eps_frames", "buffer_size",
                          "batch_size", "hidden", "log_every", "eval_episodes", "eval_episodes_during",
                          "checkpoint_every"), cli.positive_int),
         **dict.fromkeys(("init_random_frames", "updates_per_batch", "eval_every"), cli.non_negative_int),
         **dict.fromkeys(("ess_threshold", "eps_init", "eps_end", "gamma", "tau"), cli.unit_float),
         **dict.fromkeys(("obs_sigma", "range_sigma", "bearing_sigma", "lr", "reward_scale"), cli.positive_float),
         **dict.fromkeys(("process_sigma", "angle_noise", "distance_noise", "max_grad_norm"), cli.non_negative_float)}
HELP: dict[str, str] = {}  # each key's comment in configs/dqn.yaml
for _key, _text in re.findall(r"^ *(\w+):[^#\n]*# *(.+)$", configs.path("dqn.yaml").read_text(), re.M):
    HELP.setdefault(_key, _text.replace("%", "%%"))


# ---------------------------------------------------------------------------------------------------
# configuration: configs/dqn.yaml, grouped; every key one flag
# ---------------------------------------------------------------------------------------------------
DEFAULTS_FLAT = {k: v for k, v in DEFAULTS.items() if k not in GROUPS + SECTIONS} | {
    k: v for g in GROUPS for k, v in DEFAULTS[g].items()}


def fail(message: str):
    cli.fail(PROG, message)


def _spec(key: str, default) -> Spec:
    """The schema of one key: what its flag accepts (its type or choices), as a value in a file."""
    return cli.value_spec(TYPES.get(key, str), default, CHOICES.get(key))


def _belongs(key: str) -> str:
    return next((f"it belongs under {g}:" for g in GROUPS if key in DEFAULTS[g]), "")


CONFIG_SCHEMA = Record(
    {k: _spec(k, v) for k, v in DEFAULTS.items() if k not in GROUPS + SECTIONS}
    | {g: Record({k: _spec(k, v) for k, v in DEFAULTS[g].items()}, hint=_belongs) for g in GROUPS}
    | {"tasks": Record({t: Record({"reward_scale": Float(0, lo_open=True)}) for t in DEFAULTS["tasks"]}),
       "compare": Record({"filters": ListOf(OneOf(*CHOICES["filter"]), min_len=1), "seeds": Int(1)})},
    name="a config of python -m trainers.dqn", hint=_belongs)
"""What a config holds (configs/dqn.yaml's keys, grouped): ``config.json`` all of it, a ``--config`` file any part."""


def flat(config: dict) -> dict:
    """A (partial, grouped) config's flag keys and values: ``{"num_envs": 8, ...}``."""
    return {k: v for k, v in config.items() if k not in GROUPS + SECTIONS} | {
        k: v for g in GROUPS for k, v in (config.get(g) or {}).items()}


def make_parser(prog: str = PROG) -> cli.OneLineParser:
    parser = cli.OneLineParser(prog=prog, description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=lambda path: (path, cli.yaml_file(path)), metavar="FILE",
                        help="YAML file of configs/dqn.yaml keys (grouped) to override")
    parser.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint; only "
                        "--total-frames, --log-every, --figures and --threads may differ from its config.json")
    parser.add_argument("--overwrite", action="store_true", help="start afresh even if --out holds another run")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    titled = {g: parser.add_argument_group(f"{g} (configs/dqn.yaml {g}:)") for g in GROUPS}
    groups = {k: titled[g] for g in GROUPS for k in DEFAULTS[g]}
    for key, value in DEFAULTS_FLAT.items():
        flag, kind, group = f"--{key.replace('_', '-')}", TYPES.get(key, str), groups.get(key, parser)
        if isinstance(value, bool):
            group.add_argument(flag, action=argparse.BooleanOptionalAction, default=value, help=HELP[key])
        else:
            group.add_argument(flag, default=value, help=HELP[key], nargs="+" if isinstance(value, list) else None,
                                type=kind if value is not None else lambda t, k=kind: None if t == "null" else k(t),
                                choices=CHOICES.get(key))
    return parser


def parse(argv: list[str]) -> tuple[argparse.Namespace, dict, RunDir | None]:
    """``(args, config, run)``: the settings, the config to save (grouped as configs/dqn.yaml) and, when resuming,
    the run. A config file's values (``--config``, or the resumed ``config.json``) are checked against
    :data:`CONFIG_SCHEMA` and become the flags' defaults as values; the flags given are parsed as words. Bad
    values, or a run that would not fit in memory, exit with one line (code 2) before anything is written."""
    first = make_parser().parse_args(argv)
    run, base, where = None, {}, "--config"
    try:
        if first.resume is not None:
            if first.config is not None:
                fail("--config cannot be given with --resume (a run keeps its config.json)")
            run, base = RunDir.resume(first.resume, CONFIG_SCHEMA)
            where = str(run.file(CONFIG))
        elif first.config is not None:
            where = f"--config {first.config[0]}"
            base = validate(first.config[1], CONFIG_SCHEMA, where, partial=True)
    except RunError as exc:
        fail(str(exc))
    stored = flat(base)
    parser = make_parser()
    parser.set_defaults(**stored)
    args = parser.parse_args(argv)
    if run is not None:
        args.out = first.resume
        changed = [k for k in DEFAULTS_FLAT if getattr(args, k) != stored[k] and k not in MUTABLE]
        if changed:
            fail(f"--{changed[0].replace('_', '-')} {getattr(args, changed[0])}: a resumed run keeps its config "
                 f"({stored[changed[0]]!r}); only --total-frames, --log-every, --figures and --threads may change")
    sections = {s: {**DEFAULTS[s], **base.get(s, {})} for s in SECTIONS}
    if args.reward_scale is None:
        args.reward_scale = sections["tasks"].get(args.task, {}).get("reward_scale")
        if not isinstance(args.reward_scale, (int, float)) or args.reward_scale <= 0:
            fail(f"{where}: tasks.{args.task}.reward_scale must be a number > 0, got {args.reward_scale!r}")
    if args.task == "car" and args.filter == "kf":
        fail("--filter kf: the car's radar readings have no linear-Gaussian model; use none or pf")
    if args.frames_per_batch % args.num_envs:
        fail(f"--frames-per-batch {args.frames_per_batch}: expected a multiple of --num-envs {args.num_envs}")
    try:
        cli.check_memory(memory_needed(args))
    except ValueError as exc:
        fail(f"{where}: {exc}" if run is not None else str(exc))
    given = vars(args)
    config = {k: {kk: given[kk] for kk in v} if k in GROUPS else given.get(k, v) for k, v in DEFAULTS.items()}
    return args, config | sections, run


def settings(config: dict, prog: str = PROG) -> argparse.Namespace:
    """The settings a saved run's ``config`` (checked against :data:`CONFIG_SCHEMA` by the caller) stands for."""
    parser = make_parser(prog)
    parser.set_defaults(**flat(config))
    return parser.parse_args([])


FRAME_BYTES = 150  # a floor per frame in the replay buffer (measured: 166 bytes raw on the grid to 460 on the car)
ENV_BYTES = 256  # a floor per env row
PARTICLE_BYTES = 64  # a floor per particle in the filter's step (measured: ~116 bytes for a 2-D state)


def memory_needed(args: argparse.Namespace) -> dict[str, float]:
    """A floor of the memory a run holds, by what it comes from, each named by its counts (see
    :func:`trainers.cli.check_memory`): the replay buffer, the envs (with their particle clouds), the networks
    with their target copy, gradients and Adam's two moments, and one batch of activations."""
    particles = (args.num_particles or 30) if args.filter == "pf" else 0  # 30: the car radar filter's, the fewest
    row = f"({ENV_BYTES} bytes" + (f" + num_particles {particles} x {PARTICLE_BYTES} bytes)" if particles else ")")
    per_row = ENV_BYTES + particles * PARTICLE_BYTES
    widths = [3, *args.hidden, 24]
    weights = sum(a * b + b for a, b in zip(widths, widths[1:]))
    return {f"the replay buffer: buffer_size {args.buffer_size} x {FRAME_BYTES} bytes": args.buffer_size * FRAME_BYTES,
            f"a collected batch: frames_per_batch {args.frames_per_batch} x {FRAME_BYTES} bytes":
                args.frames_per_batch * FRAME_BYTES,
            f"the training env: num_envs {args.num_envs} x {row}": args.num_envs * per_row,
            f"the evaluation envs: eval_episodes {args.eval_episodes} + eval_episodes_during "
            f"{args.eval_episodes_during} x {row}": (args.eval_episodes + args.eval_episodes_during) * per_row,
            f"the networks: hidden {list(args.hidden)} -> {weights} weights x 4 bytes x 5": weights * 20,
            f"a gradient step: batch_size {args.batch_size} x hidden {max(args.hidden)} x 4 bytes x 8":
                args.batch_size * max(args.hidden) * 32}


# ---------------------------------------------------------------------------------------------------
# env, networks, evaluation
# ---------------------------------------------------------------------------------------------------
def make_env(args: argparse.Namespace, num_envs: int, seed: int) -> TransformedEnv:
    """The task's batched env with its filter and TorchRL's transforms up to ``"agent_input"``, seeded."""
    if args.task == "grid":
        noise = {k: getattr(args, k) for k in GRID_NOISE if getattr(args, k) is not None}
        base = GridNavEnv(batch_size=[num_envs], one_hot_actions=True, device=args.device, **noise)
        loc, scale = (base.lo + base.hi) / 2, (base.hi - base.lo) / 2
    else:
        base = CarEnv(batch_size=[num_envs], track=args.track, angle_noise=args.angle_noise,
                      distance_noise=args.distance_noise, device=args.device)
        loc, scale = 0.0, base.max_length
    transforms = []
    if args.filter == "pf":
        model = base.state_space_model(kind=args.car_filter) if args.task == "car" else None
        transforms.append(ParticleFilterTransform(model, num_particles=args.num_particles, resampling=args.resampling,
                                                  ess_threshold=args.ess_threshold))
    elif args.filter == "kf":
        transforms.append(KalmanFilterTransform())
    transforms += [InitTracker(), RewardSum(), RewardScaling(loc=0.0, scale=args.reward_scale),
                   ObservationNorm(loc=loc, scale=scale, standard_normal=True, in_keys=["observation"],
                                   out_keys=["observation_scaled"])]
    parts = ["observation_scaled"]
    if args.task == "grid" and args.target_input:
        transforms += [DTypeCastTransform(torch.int64, torch.float32, in_keys=["target_index"],
                                          out_keys=["target_progress"]),
                       UnsqueezeTransform(-1, in_keys=["target_progress"]),
                       ObservationNorm(loc=0.0, scale=1.0 / base.num_nodes, in_keys=["target_progress"])]
        parts.append("target_progress")
    env = TransformedEnv(base, Compose(*transforms, CatTensors(parts, out_key=AGENT_INPUT)))
    seed_env(env, seed)
    return env


def seed_env(env: TransformedEnv, seed: int) -> None:
    """Seed the env's noise with ``seed`` and its filter's own generator with ``seed + 1``."""
    env.set_seed(seed)
    for t in env.transform:
        if isinstance(t, (ParticleFilterTransform, KalmanFilterTransform)):
            t.set_seed(seed + 1)


def make_actor(args: argparse.Namespace, env: TransformedEnv) -> QValueActor:
    """``QValueActor(MLP)`` on ``"agent_input"``, one Q-value per discrete action of ``env``."""
    spec = env.action_spec_unbatched  # OneHot(24) on the grid, Categorical(4) on the car
    mlp = MLP(in_features=env.observation_spec[AGENT_INPUT].shape[-1], out_features=int(spec.space.n),
              num_cells=list(args.hidden), activation_class=ACTIVATIONS[args.activation], device=args.device)
    return QValueActor(mlp, in_keys=[AGENT_INPUT], spec=spec)


def episode_success(nxt) -> torch.Tensor:
    """Per frame: the env's ``success`` or, without one (car), ended by the step limit rather than a crash."""
    won = nxt["success"] if "success" in nxt.keys() else nxt["truncated"] & ~nxt["terminated"]
    return won.reshape(-1)


@torch.no_grad()
def evaluate(env: TransformedEnv, actor: QValueActor, seed: int) -> dict:
    """The greedy actor over the first episode of every row of ``env`` (seeded with ``seed``), all rows at once."""
    seed_env(env, seed)
    rows = env.batch_size.numel()
    finished = torch.zeros(rows, dtype=torch.bool, device=env.device)
    success, returns = torch.zeros_like(finished), torch.zeros(rows, device=env.device)
    sq_err, count = torch.zeros((), device=env.device), 0
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        while not bool(finished.all()):  # both envs end every episode within their step limit
            td, root = env.step_and_maybe_reset(actor(td))
            nxt, live = td["next"], ~finished
            truth = nxt["true_state"] if "true_state" in nxt.keys() else nxt["true_radar"]
            sq_err += (nxt["observation"] - truth).pow(2).sum(-1).reshape(rows)[live].sum()
            count += int(live.sum())
            ended = nxt["done"].reshape(rows) & live
            success = torch.where(ended, episode_success(nxt), success)
            returns = torch.where(ended, nxt["episode_reward"].reshape(rows), returns)
            finished, td = finished | ended, root
    return {"episodes": rows, "successes": int(success.sum()), "success_rate": float(success.float().mean()),
            "mean_return": float(returns.mean()), "std_return": float(returns.std()) if rows > 1 else 0.0,
            "obs_rmse": math.sqrt(float(sq_err) / count)}


def load_policy(run_dir: str | Path) -> tuple[QValueActor, argparse.Namespace]:
    """The greedy actor a finished run saved (``policy.pt``) and the run's settings."""
    run = RunDir(run_dir)
    args = settings(run.read_json(CONFIG, CONFIG_SCHEMA), f"{PROG}: {run.file(CONFIG)}")
    env = make_env(args, 1, args.seed)
    actor = make_actor(args, env)
    actor.load_state_dict(run.load_tensors("policy.pt", map_location=args.device))
    env.close()
    return actor, args


def _mean(x: torch.Tensor) -> float | None:
    return float(x.float().mean()) if x.numel() else None


# ---------------------------------------------------------------------------------------------------
# training
# ---------------------------------------------------------------------------------------------------
RESUMABLE = tuple(f"{g}.{k}" for g in GROUPS for k in MUTABLE if k in DEFAULTS[g]) + tuple(
    k for k in MUTABLE if k in DEFAULTS)  # the dotted config keys a resume may change
CHECKPOINT_SCHEMA = Record({
    "actor": MapOf(Anything()), "loss": MapOf(Anything()), "explore": MapOf(Anything()),
    "optim": Record({"state": MapOf(Anything(), key_type=int), "param_groups": ListOf(MapOf(Anything()))}),
    "frames": Int(0), "iteration": Int(0), "history": ListOf(MapOf(Anything())), "rng": rng_spec(),
    "replay": Nullable(MapOf(Anything()))}, name="a checkpoint of python -m trainers.dqn")
"""What a checkpoint holds (see ``train``); :func:`check_checkpoint` matches it against the run's networks."""


def make_learner(args: argparse.Namespace, env: TransformedEnv) -> dict:
    """The run's learning parts, fresh: ``actor`` (QValueActor), ``explore`` (EGreedyModule), ``policy`` (both),
    ``loss`` (DQNLoss with its target network), ``target`` (SoftUpdate), ``optim`` (Adam), ``buffer`` (replay)."""
    actor = make_actor(args, env)
    explore = EGreedyModule(env.action_spec_unbatched, eps_init=args.eps_init, eps_end=args.eps_end,
                            annealing_num_steps=args.eps_frames, device=torch.device(args.device))
    loss_module = DQNLoss(actor, loss_function=args.loss_function, delay_value=True, double_dqn=True,
                          action_space=env.action_spec_unbatched)
    loss_module.make_value_estimator(gamma=args.gamma)
    return {"actor": actor, "explore": explore, "policy": TensorDictSequential(actor, explore), "loss": loss_module,
            "target": SoftUpdate(loss_module, tau=args.tau), "optim": torch.optim.Adam(loss_module.parameters(),
                                                                                       lr=args.lr),
            "buffer": TensorDictReplayBuffer(storage=LazyTensorStorage(args.buffer_size, device="cpu"),
                                             batch_size=args.batch_size)}


SAVED = ("actor", "loss", "optim", "explore")  # the parts whose state_dict a checkpoint holds


def check_checkpoint(state: dict, learner: dict) -> None:
    """``ValueError`` when a checkpoint does not fit the run: its networks' tensors (names and shapes) or its
    optimiser's parameter groups differ from the run's fresh ones, or its history from its counters."""
    for name in ("actor", "loss", "explore"):
        want = {k: tuple(v.shape) for k, v in learner[name].state_dict().items() if isinstance(v, torch.Tensor)}
        got = {k: tuple(v.shape) for k, v in state[name].items() if isinstance(v, torch.Tensor)}
        if want != got:
            key = next(iter(sorted(set(want) ^ set(got)) or [k for k in want if want[k] != got[k]]))
            raise ValueError(f"{name}.{key} is {list(got[key]) if key in got else 'missing'}, the run's network "
                             f"has {list(want[key]) if key in want else 'no such tensor'}")
    groups = [len(g["params"]) for g in learner["optim"].state_dict()["param_groups"]]
    if [len(g.get("params", ())) for g in state["optim"]["param_groups"]] != groups:
        raise ValueError("optim holds other parameter groups than the run's optimiser")
    history = state["history"]
    if len(history) != state["iteration"] or (history and (history[-1].get("frames") != state["frames"] or not
                                                           isinstance(history[-1].get("wall"), (int, float)))):
        raise ValueError(f"history has {len(history)} rows for iteration {state['iteration']}")


def main(argv: list[str] | None = None) -> dict:
    """Train (or resume) one DQN run; returns its metrics, also written to ``OUT/metrics.json``."""
    # 1. Everything checked before anything is written: flags, config files, memory (parse), then the envs.
    args, config, run = parse(sys.argv[1:] if argv is None else list(argv))
    log = (lambda text: None) if args.quiet else (lambda text: print(text, flush=True))
    seed_everything(args.seed)
    try:  # the envs' own checks (noise values, a track file) fail here, before anything is written
        env = make_env(args, args.num_envs, args.seed)
        eval_env = make_env(args, args.eval_episodes_during, args.eval_seed)
    except (ValueError, OSError) as exc:
        fail(str(exc))
    out = cli.writable_dir(args.out, PROG) if run is None else run.path
    # 2. One writer from here until metrics.json: a fresh run's config.json, or the checkpoint resumed.
    with cli.hold(PROG, out):
        learner = make_learner(args, env)
        state = None
        try:
            if run is None:
                run = RunDir.start(out, config, overwrite=args.overwrite)
            else:
                state = run.load_checkpoint("cpu", mutable=RESUMABLE, schema=CHECKPOINT_SCHEMA,
                                            check=lambda s: check_checkpoint(s, learner))
                if config != run.read_json(CONFIG):
                    run.write_json(CONFIG, config)  # a longer run, a moved directory
        except RunError as exc:
            fail(str(exc))
        share = CoreShare(args.threads)
        try:
            return train(args, run, env, eval_env, learner, state, share, log)
        except KeyboardInterrupt:
            raise cli.interrupted(PROG, run.path) from None
        finally:
            share.close()


def train(args: argparse.Namespace, run: RunDir, env: TransformedEnv, eval_env: TransformedEnv, learner: dict,
          state: dict | None, share: CoreShare, log) -> dict:
    """The run itself (see the module docstring): from ``state`` (a checkpoint) or afresh, collect and learn,
    checkpoint, evaluate, write the run's files; returns the metrics."""
    device = torch.device(args.device)
    actor, explore, loss_module, optim, buffer = (learner[k] for k in ("actor", "explore", "loss", "optim", "buffer"))
    modules = {name: learner[name] for name in SAVED}
    frames, iteration, history = 0, 0, []
    if state is not None:
        for name, module in modules.items():
            module.load_state_dict(state[name])
        if state["replay"] is not None:
            buffer.load_state_dict(state["replay"])
        frames, iteration, history = state["frames"], state["iteration"], state["history"]
        restore_rng(state["rng"])
        log(f"resumed {run.path} at frame {frames:,} (iteration {iteration}, replay {len(buffer):,} frames)")

    batches = math.ceil(args.total_frames / args.frames_per_batch)
    per_checkpoint = math.ceil(args.checkpoint_every / args.frames_per_batch)
    log(f"DQN {args.task} filter={args.filter} seed={args.seed} envs={args.num_envs} device={device} "
        f"frames {frames:,}/{batches * args.frames_per_batch:,} -> {run.path}")
    start = time.perf_counter() - (history[-1]["wall"] if history else 0.0)
    while iteration < batches:  # one collector per checkpoint interval, each starting fresh episodes
        seed_env(env, args.seed + frames)
        segment = min(per_checkpoint - iteration % per_checkpoint, batches - iteration) * args.frames_per_batch
        collector = Collector(env, learner["policy"], frames_per_batch=args.frames_per_batch, total_frames=segment,
                              init_random_frames=max(0, args.init_random_frames - frames), device=device,
                              storing_device=device)
        mark = time.perf_counter()
        for data in collector:
            share.poll()
            frames += data.numel()
            iteration += 1
            buffer.extend(data.reshape(-1))
            explore.step(data.numel())
            losses = []
            if len(buffer) >= max(args.batch_size, args.init_random_frames):
                for _ in range(args.updates_per_batch):
                    loss = loss_module(buffer.sample().to(device))["loss"]
                    optim.zero_grad()
                    loss.backward()
                    if args.max_grad_norm > 0:
                        torch.nn.utils.clip_grad_norm_(loss_module.parameters(), args.max_grad_norm)
                    optim.step()
                    learner["target"].step()
                    losses.append(loss.detach())
            done = data["next", "done"].reshape(-1)
            row = {"iteration": iteration, "frames": frames, "eps": float(explore.eps),
                   "loss": float(torch.stack(losses).mean()) if losses else None, "episodes": int(done.sum()),
                   "train_return": _mean(data["next", "episode_reward"].reshape(-1)[done]),
                   "train_success": _mean(episode_success(data["next"])[done]),
                   "fps": data.numel() / (time.perf_counter() - mark), "wall": time.perf_counter() - start}
            if row["loss"] is not None and not math.isfinite(row["loss"]):
                raise RuntimeError(f"the DQN loss is {row['loss']} at frame {frames:,}: lower --lr or --reward-scale")
            if args.eval_every and frames // args.eval_every > (frames - data.numel()) // args.eval_every:
                result = evaluate(eval_env, actor, args.eval_seed)
                row |= {"eval_success": result["success_rate"], "eval_return": result["mean_return"],
                        "eval_obs_rmse": result["obs_rmse"]}
            history.append(row)
            if iteration % args.log_every == 0 or "eval_success" in row:
                log(" | ".join(f"{k} {v:,.4g}" for k, v in row.items() if v is not None and k != "wall"))
            mark = time.perf_counter()
        collector.shutdown(close_env=False)
        run.save_checkpoint({name: module.state_dict() for name, module in modules.items()} | {
            "frames": frames, "iteration": iteration, "history": history, "rng": capture_rng(),
            "replay": buffer.state_dict() if args.checkpoint_replay else None})
        run.write_json("history.json", history)
    env.close()
    eval_env.close()

    final_env = make_env(args, args.eval_episodes, args.eval_seed)
    metrics = evaluate(final_env, actor, args.eval_seed)
    final_env.close()
    wall = history[-1]["wall"]
    metrics |= {"task": args.task, "filter": args.filter, "seed": args.seed, "frames": frames,
                "iterations": iteration, "train_fps": frames / wall, "wall_s": wall}
    run.save_tensors("policy.pt", actor.state_dict())
    if args.figures:
        from trainers.plots import dqn_run_figures
        dqn_run_figures(run.path)
    run.write_json("metrics.json", metrics)
    log(f"greedy policy over {metrics['episodes']} noisy episodes: success {metrics['success_rate']:.3f}, "
        f"return {metrics['mean_return']:.1f}, obs RMSE {metrics['obs_rmse']:.3f} -> {run.path}")
    return metrics


if __name__ == "__main__":
    cli.entry(main, PROG)

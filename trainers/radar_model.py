"""Learn the car's per-radar prediction from recorded drives, through the differentiable particle filter.

    python -m trainers.radar_model --out runs/radar-model
    python -m trainers.radar_model --out runs/radar-model-error --objective error --epochs 4
    python -m trainers.radar_model --out /tmp/radar-model --drives 8 --steps 60 --epochs 1   # a smoke run

The paper's filter on the car task is one particle filter per radar whose prediction
(:class:`envs.car_models.LocalWallDynamics`) is hand-written geometry. Here the prediction is
:class:`envs.car_models.LearnedWallDynamics`: that geometry plus a small net's bounded correction, with a learned
process sigma per radar on straight and on turning steps, fitted by gradient through the filter itself. Read top
to bottom:

1. record drives on the task's track at the given noise: the scripted centering driver (reading the true radar,
   as ``trainers.filter_study`` does: every centering car drives one trajectory, with its own noise) and a
   weaving driver (the same driver, a random turn instead on ``weave_turn_prob`` of the steps and a target
   speed of its own per car), so turns, wall approaches and crashes are covered; held-out drives of both from
   other seeds;
2. train: the per-radar particle filter (``ParticleFilter(gradient=stop_gradient | soft)``, the model's 30
   particles and optimal proposal) runs over windows of the training drives, many cars at once: ``burn_in``
   steps without gradient from a cloud drawn around the window's first reading, then ``window`` steps whose
   objective is the log-evidence of the readings (``evidence``, maximised) or the estimate's squared error
   against ``true_radar`` (``error``, minimised), over the readings of live cars; Adam on the net and the log
   sigmas, the gradient norm clipped. The training objective over every training window at offset 0 is
   measured before and after (``probe_loss_before``, ``probe_loss_after``) with common random numbers;
3. evaluate on the held-out drives, each filtered offline from its first reading to its end with one filter
   seed for both models: RMSE against ``true_radar`` per radar and by phase (``trainers.filter_study``'s
   :func:`~trainers.filter_study.classify_phases`: turning, approaching a wall, straight) for the raw readings,
   the hand-written per-radar PF and the learned one, per driver and pooled, with the log-evidence per reading
   of both filters.

Into ``--out``: ``config.json`` (first), ``model.pt`` (the learned dynamics' state dict only: tensors, read back
with :func:`envs.car_models.load_learned_dynamics`), ``rmse_by_phase.png`` and ``metrics.json`` (every number,
last). A run is minutes: there is no resume; ``--overwrite`` replaces a run in ``--out``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

import configs
from envs.car import LEFT, RIGHT, CarEnv, centering_policy
from envs.car_models import LearnedRadarFilterModel, RadarFilterModel
from torchpf.filter import ParticleFilter
from trainers import cli, plots
from trainers.cli import fail
from trainers.filter_study import PHASES, RADARS, classify_phases, error_stats, record_drive
from trainers.rundir import CONFIG, RunDir, RunError, check_types, save_tensors, seed_everything

PROG = "python -m trainers.radar_model"
NOT_FLAGS = ("task",)
OBJECTIVES = ("evidence", "error")
GRADIENTS = ("stop_gradient", "soft")
DRIVERS = ("centering", "weaving")
ESTIMATORS = ("raw", "hand-written", "learned")
MODEL_FILE, FIGURE_FILE = "model.pt", "rmse_by_phase.png"


# ----------------------------------------------------------------------------------------------
# Flags and config
# ----------------------------------------------------------------------------------------------
def defaults() -> dict:
    """A run's config at its defaults: ``configs/radar_model.yaml``."""
    return configs.load("radar_model")


def build_parser(d: dict) -> argparse.ArgumentParser:
    """Every flag, its default taken from ``d``."""
    p = cli.OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])

    def add(flag: str, help: str, **kw) -> None:
        p.add_argument(flag, default=d[flag[2:].replace("-", "_")], help=help, **kw)

    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--overwrite", action="store_true", help="replace the run already in --out")
    p.add_argument("--config", type=cli.yaml_file, metavar="FILE",
                   help="YAML file replacing configs/radar_model.yaml keys")
    add("--seed", "seed of every generator of the run", type=cli.seed_int)
    add("--track", "a built-in track name or a PNG map")
    add("--angle-noise", "deg, ray-angle noise of the drives", type=cli.non_negative_float)
    add("--distance-noise", "px, distance noise of the drives", type=cli.non_negative_float)
    add("--drives", "training drives of each driver (centering, weaving)", type=cli.positive_int)
    add("--steps", "steps per drive at most", type=cli.positive_int)
    add("--heldout-drives", "held-out drives of each driver", type=cli.positive_int)
    add("--heldout-seed-offset", "the held-out drives' seeds are --seed plus this", type=cli.positive_int)
    add("--weave-turn-prob", "share of the weaving driver's steps that are a random turn", type=cli.unit_float)
    add("--weave-min-speed", "px, lowest target speed of a weaving car", type=cli.positive_float)
    add("--weave-max-speed", "px, highest target speed of a weaving car", type=cli.positive_float)
    add("--objective", "maximise the readings' log-evidence or minimise the estimate's squared error",
        choices=OBJECTIVES)
    add("--gradient", "the filter's resampling gradient", choices=GRADIENTS)
    add("--window", "steps per training window that count in the objective", type=cli.positive_int)
    add("--burn-in", "steps filtered before each window without gradient", type=cli.non_negative_int)
    add("--batch-windows", "windows per Adam step", type=cli.positive_int)
    add("--epochs", "passes over the training windows", type=cli.positive_int)
    add("--lr", "Adam's learning rate", type=cli.positive_float)
    add("--grad-clip", "max gradient norm per step", type=cli.positive_float)
    add("--hidden", "units per hidden layer of the net", type=cli.positive_int)
    add("--max-correction", "px, bound of the net's correction", type=cli.positive_float)
    add("--wall-px", "approach phase: true front reading below this and closing", type=cli.positive_float)
    add("--threads", "torch CPU threads", type=cli.positive_int)
    add("--figures", "draw rmse_by_phase.png", action=argparse.BooleanOptionalAction)
    return p


def parse_args(argv: list[str]) -> tuple[argparse.Namespace, dict]:
    """The flags and the run's config: defaults, then ``--config``, then the flags given."""
    d = defaults()
    pre = cli.OneLineParser(prog=PROG, add_help=False)
    pre.add_argument("--config", type=cli.yaml_file)
    given = pre.parse_known_args(argv)[0].config
    if given is not None:
        unknown = sorted(set(given) - set(d))
        if unknown:
            fail(PROG, f"--config: unknown key {unknown[0]!r} (expected keys of configs/radar_model.yaml)")
        try:
            check_types(given, d, "--config")
        except RunError as exc:
            fail(PROG, exc)
        d = {**d, **given}
    args = build_parser(d).parse_args(argv)
    return args, {k: v if k in NOT_FLAGS else getattr(args, k) for k, v in d.items()}


def check_config(c: dict) -> None:
    """``ValueError`` naming a value the run cannot use (``--config`` values skip the flags' own checks)."""
    for key in ("drives", "steps", "heldout_drives", "heldout_seed_offset", "window", "batch_windows", "epochs",
                "hidden", "threads"):
        if isinstance(c[key], bool) or not isinstance(c[key], int) or c[key] < 1:
            raise ValueError(f"{key} must be a positive integer, got {c[key]!r}")
    if isinstance(c["burn_in"], bool) or not isinstance(c["burn_in"], int) or c["burn_in"] < 0:
        raise ValueError(f"burn_in must be an integer >= 0, got {c['burn_in']!r}")
    if c["objective"] not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {c['objective']!r}")
    if c["gradient"] not in GRADIENTS:
        raise ValueError(f"gradient must be one of {GRADIENTS}, got {c['gradient']!r}")
    car = configs.load(c["task"])["car"]
    if not car["min_speed"] <= c["weave_min_speed"] <= c["weave_max_speed"] <= car["max_speed"]:
        raise ValueError(f"the weaving speeds must satisfy {car['min_speed']} <= weave_min_speed "
                         f"({c['weave_min_speed']}) <= weave_max_speed ({c['weave_max_speed']}) <= {car['max_speed']}")
    if c["burn_in"] + c["window"] > c["steps"]:
        raise ValueError(f"burn_in + window ({c['burn_in']} + {c['window']}) must not exceed steps ({c['steps']})")
    for key in ("lr", "grad_clip", "max_correction", "wall_px"):
        if not (isinstance(c[key], (int, float)) and math.isfinite(c[key]) and c[key] > 0):
            raise ValueError(f"{key} must be a finite number > 0, got {c[key]!r}")
    if not 0.0 <= c["weave_turn_prob"] <= 1.0:
        raise ValueError(f"weave_turn_prob must be in [0, 1], got {c['weave_turn_prob']!r}")


# ----------------------------------------------------------------------------------------------
# 1. Drives
# ----------------------------------------------------------------------------------------------
def make_env(cfg: dict, cars: int, seed: int) -> CarEnv:
    """``cars`` cars on the run's track at its noise, ``env.generator`` seeded by ``seed``."""
    return CarEnv(batch_size=[cars], track=cfg["track"], angle_noise=cfg["angle_noise"],
                  distance_noise=cfg["distance_noise"], max_steps=cfg["steps"], seed=seed)


def weaving_driver(cars: int, seed: int, turn_prob: float, min_speed: float, max_speed: float):
    """The centering driver with its own target speed per car (uniform in ``[min_speed, max_speed]``), turning
    left or right at random instead on ``turn_prob`` of the steps; its draws come from a generator of ``seed``."""
    gen = torch.Generator().manual_seed(seed)
    target = min_speed + (max_speed - min_speed) * torch.rand(cars, generator=gen)

    def policy(td):
        action = centering_policy(td, target_speed=target)
        turn = torch.rand(cars, generator=gen) < turn_prob
        side = torch.where(torch.rand(cars, generator=gen) < 0.5, LEFT, RIGHT)
        return torch.where(turn, side, action).long()

    return policy


def _pad(drive: dict, steps: int) -> dict:
    """``drive`` lengthened to ``steps`` actions (a drive stops early when every car is done): the last row
    repeated, its readings invalid."""
    extra = steps - drive["action"].shape[0]
    if extra == 0:
        return drive
    out = {k: torch.cat([v, v[-1:].expand(extra, *v.shape[1:])]) for k, v in drive.items() if k != "returns"}
    out["valid"][-extra:] = False
    out["returns"] = drive["returns"]
    return out


def record(cfg: dict, cars: int, seed: int) -> dict:
    """``cars`` drives of each driver (centering: env seed ``seed``; weaving: ``seed + 1``, its turns ``seed + 2``),
    as one batch of ``2 * cars`` drives: :func:`trainers.filter_study.record_drive`'s keys (``raw``, ``true``
    ``[T+1, B, 5]``, ``speed``, ``valid`` ``[T+1, B]``, ``action`` ``[T, B]``) plus the filter's ``control``
    ``[T, B, 5, 2]`` of each step and the ``driver`` index ``[B]``."""
    drives = [record_drive(make_env(cfg, cars, seed), centering_policy, cfg["steps"]),
              record_drive(make_env(cfg, cars, seed + 1),
                           weaving_driver(cars, seed + 2, cfg["weave_turn_prob"], cfg["weave_min_speed"],
                                          cfg["weave_max_speed"]), cfg["steps"])]
    steps = max(d["action"].shape[0] for d in drives)
    drives = [_pad(d, steps) for d in drives]
    drive = {k: torch.cat([d[k] for d in drives], dim=0 if k == "returns" else 1) for k in drives[0]}
    model = RadarFilterModel(make_env(cfg, 1, seed))
    t, b = drive["action"].shape
    drive["control"] = model.control(TensorDict(action=drive["action"], speed=drive["speed"][:-1].unsqueeze(-1),
                                                batch_size=[t, b]))
    drive["driver"] = torch.arange(len(DRIVERS)).repeat_interleave(cars)
    return drive


# ----------------------------------------------------------------------------------------------
# 2. Training: the filter over windows of the drives
# ----------------------------------------------------------------------------------------------
def window_starts(valid: torch.Tensor, length: int, burn_in: int, offset: int, stride: int) -> torch.Tensor:
    """``[W, 2]`` (first reading, drive) of the windows of ``length`` steps starting at ``offset``, ``offset +
    stride``, ... that fit in the drives and have at least one live reading after the burn-in."""
    t0 = torch.arange(offset, valid.shape[0] - length, stride)
    if t0.numel() == 0:
        return torch.zeros(0, 2, dtype=torch.long)
    t, b = torch.meshgrid(t0, torch.arange(valid.shape[1]), indexing="ij")
    keep = valid[t + burn_in + 1, b]
    return torch.stack([t[keep], b[keep]], -1)


def window_batch(drive: dict, starts: torch.Tensor, length: int) -> dict:
    """The windows at ``starts [W, 2]``: ``raw`` and ``true`` ``[L+1, W, 5, 1]``, ``valid [L+1, W]`` and
    ``control [L, W, 5, 2]``, time first."""
    rows = starts[:, 0] + torch.arange(length + 1).unsqueeze(-1)        # [L+1, W]
    cars = starts[:, 1].expand_as(rows)
    return {"raw": drive["raw"][rows, cars].unsqueeze(-1), "true": drive["true"][rows, cars].unsqueeze(-1),
            "valid": drive["valid"][rows, cars], "control": drive["control"][rows[:-1], cars[:-1]]}


def run_filter(pf: ParticleFilter, batch: dict, burn_in: int, generator: torch.Generator):
    """Filter the windows of ``batch``: a cloud around the first reading, ``burn_in`` steps without gradient,
    then the rest. Returns the per-step log-evidence increments ``[S, W, 5]`` and estimates ``[S, W, 5, 1]`` of
    those last ``S`` steps."""
    raw, control = batch["raw"], batch["control"]
    with torch.no_grad():
        state = pf.init(raw.shape[1:3], observation=raw[0], generator=generator)
        for t in range(burn_in):
            state = pf.step(state, raw[t + 1], control[t], generator=generator)
    increments, estimates = [], []
    for t in range(burn_in, control.shape[0]):
        before = state.log_evidence
        state = pf.step(state, raw[t + 1], control[t], generator=generator)
        increments.append(state.log_evidence - before)
        estimates.append(pf.estimate(state))
    return torch.stack(increments), torch.stack(estimates)


def objective(cfg: dict, pf: ParticleFilter, batch: dict, generator: torch.Generator) -> tuple[torch.Tensor, int]:
    """The loss of one batch of windows summed over its live readings, and their count: the negative
    log-evidence (nats, ``evidence``) or the squared error of the estimate against the true reading (px^2,
    ``error``). The loss per reading is the ratio."""
    increments, estimates = run_filter(pf, batch, cfg["burn_in"], generator)
    live = batch["valid"][cfg["burn_in"] + 1:].unsqueeze(-1).to(increments.dtype)     # [S, W, 1]
    count = int(live.sum()) * increments.shape[-1]
    if cfg["objective"] == "evidence":
        return -(increments * live).sum(), count
    true = batch["true"][cfg["burn_in"] + 1:]
    return ((estimates - true).square().squeeze(-1) * live).sum(), count


def train(cfg: dict, model: LearnedRadarFilterModel, drive: dict, log=print) -> dict:
    """Fit ``model.dynamics`` on the windows of ``drive`` (see the module docstring); returns the history."""
    length, stride = cfg["burn_in"] + cfg["window"], cfg["window"]
    pf = ParticleFilter(model, num_particles=model.num_particles, gradient=cfg["gradient"])
    params = [p for p in model.dynamics.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg["lr"])
    gen = torch.Generator().manual_seed(cfg["seed"] + 3)       # the windows' order and the filter's draws
    probe = window_starts(drive["valid"], length, cfg["burn_in"], 0, stride)
    if probe.shape[0] == 0:
        raise ValueError(f"no training window of {length} steps fits the drives ({drive['action'].shape[0]} steps)")

    # the objective before and after training, over every window at offset 0, by a filter that resamples at
    # every step with the same draws both times: it draws the same numbers whatever the model (common random
    # numbers; unless a row collapses and is re-seeded), so the difference is the model's, not the draws' (pf
    # resamples only where the ESS is low, and one changed decision would shift every draw after it)
    probe_pf = ParticleFilter(model, num_particles=model.num_particles, ess_threshold=1.0)

    def probe_loss() -> float:
        draws, total, count = torch.Generator().manual_seed(cfg["seed"] + 4), 0.0, 0
        with torch.no_grad():
            for chunk in probe.split(cfg["batch_windows"]):
                loss, n = objective(cfg, probe_pf, window_batch(drive, chunk, length), draws)
                total, count = total + float(loss), count + n
        return total / count

    history = {"probe_loss_before": probe_loss(), "epochs": []}
    log(f"training on {drive['raw'].shape[1]} drives: objective {cfg['objective']}, probe loss "
        f"{history['probe_loss_before']:.4f}")
    start = time.perf_counter()
    for epoch in range(1, cfg["epochs"] + 1):
        offset = int(torch.randint(stride, (), generator=gen))
        starts = window_starts(drive["valid"], length, cfg["burn_in"], offset, stride)
        starts = starts[torch.randperm(starts.shape[0], generator=gen)]
        losses, norms = [], []
        for chunk in starts.split(cfg["batch_windows"]):
            opt.zero_grad()
            total, count = objective(cfg, pf, window_batch(drive, chunk, length), gen)
            loss = total / count
            if not torch.isfinite(loss):
                raise ValueError(f"the {cfg['objective']} objective became {float(loss)} at epoch {epoch}")
            loss.backward()
            norms.append(float(torch.nn.utils.clip_grad_norm_(params, cfg["grad_clip"])))
            opt.step()
            losses.append(float(loss.detach()))
        row = {"epoch": epoch, "loss": sum(losses) / len(losses), "windows": int(starts.shape[0]),
               "steps": len(losses), "grad_norm": sum(norms) / len(norms), "seconds": time.perf_counter() - start}
        history["epochs"].append(row)
        log(f"epoch {epoch}/{cfg['epochs']}: loss {row['loss']:.4f} over {row['windows']} windows, "
            f"grad norm {row['grad_norm']:.3g}, {row['seconds']:.1f} s")
    history["probe_loss_after"] = probe_loss()
    history["seconds"] = time.perf_counter() - start
    log(f"probe loss {history['probe_loss_before']:.4f} -> {history['probe_loss_after']:.4f}")
    return history


# ----------------------------------------------------------------------------------------------
# 3. Evaluation on held-out drives
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def filter_offline(model, drive: dict, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The per-radar PF of ``model`` over whole recorded drives, from each first reading, its generator seeded
    by ``seed`` (the draws of :func:`trainers.filter_study.filter_drive` for the same seed). Returns the
    estimates ``[T+1, B, 5]``, the log-evidence increments ``[T+1, B, 5]`` (0 at the first reading) and the
    collapses ``[B, 5]``."""
    pf = ParticleFilter(model, num_particles=model.num_particles)
    gen = torch.Generator().manual_seed(int(seed))
    raw = drive["raw"].unsqueeze(-1)
    state = pf.init(raw.shape[1:3], observation=raw[0], generator=gen)
    estimates, increments = [pf.estimate(state)[..., 0]], [torch.zeros_like(state.log_evidence)]
    for t in range(drive["action"].shape[0]):
        before = state.log_evidence
        state = pf.step(state, raw[t + 1], drive["control"][t], generator=gen)
        estimates.append(pf.estimate(state)[..., 0])
        increments.append(state.log_evidence - before)
    return torch.stack(estimates), torch.stack(increments), state.collapses


def evaluate(cfg: dict, models: dict, drive: dict, seed: int) -> dict:
    """RMSE per radar and by phase (:func:`trainers.filter_study.error_stats`) of the raw readings and of each
    model's filter on ``drive``, pooled and per driver; each filter's log-evidence per live reading."""
    phases = classify_phases(drive["action"], drive["true"], cfg["wall_px"])
    estimates, evidence, collapses = {"raw": drive["raw"]}, {}, {}
    for name, model in models.items():
        estimates[name], inc, col = filter_offline(model, drive, seed)
        live = drive["valid"] & (phases >= 0)
        evidence[name] = float(inc[live].double().mean())
        collapses[name] = int(col.sum())
    out = {"readings": int((drive["valid"] & (phases >= 0)).sum()),
           "phase_share": {p: float((phases[drive["valid"] & (phases >= 0)] == i).double().mean())
                           for i, p in enumerate(PHASES)},
           "rmse": {n: error_stats(e, drive["true"], drive["valid"], phases, PHASES) for n, e in estimates.items()},
           "log_evidence_per_reading": evidence, "collapses": collapses, "by_driver": {}}
    for i, driver in enumerate(DRIVERS):
        cars = drive["driver"] == i
        valid = drive["valid"] & cars
        out["by_driver"][driver] = {
            "cars": int(cars.sum()), "readings": int((valid & (phases >= 0)).sum()),
            "rmse": {n: error_stats(e, drive["true"], valid, phases, PHASES) for n, e in estimates.items()}}
    return out


def table(result: dict) -> str:
    """The held-out RMSE (px) per radar (all phases) and by phase (RMS over the radars), as text."""
    rmse = result["rmse"]
    lines = [f"{'':14}" + "".join(f"{'radar ' + r:>11}" for r in RADARS) + "".join(f"{p:>10}" for p in
                                                                                    (*PHASES, "all"))]
    for name in rmse:
        per_radar = "".join(f"{v:11.1f}" for v in rmse[name]["all"]["rmse"])
        by_phase = "".join(f"{rmse[name][p]['rmse_mean']:10.1f}" if rmse[name][p]["rmse_mean"] is not None
                           else f"{'n/a':>10}" for p in (*PHASES, "all"))
        lines.append(f"{name:14}{per_radar}{by_phase}")
    return "\n".join(lines)


def figure(result: dict, path: Path) -> None:
    """Two panels: the held-out RMSE by phase (RMS over the radars) and per radar, for each estimator."""
    plt = plots.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    names = list(result["rmse"])
    width = 0.8 / len(names)
    groups = {"by phase": (*PHASES, "all"), "per radar (all phases)": RADARS}
    for ax, (title, labels) in zip(axes, groups.items()):
        for k, name in enumerate(names):
            r = result["rmse"][name]
            values = ([r[p]["rmse_mean"] or 0.0 for p in labels] if title == "by phase" else r["all"]["rmse"])
            ax.bar([i + (k - (len(names) - 1) / 2) * width for i in range(len(labels))], values, width, label=name)
        ax.set_xticks(range(len(labels)), labels if title == "by phase" else [f"{a} deg" for a in labels])
        ax.set_ylabel("RMSE against the true radar (px)")
        ax.set_title(f"held-out drives, {title}")
        ax.set_ylim(0, 1.2 * ax.get_ylim()[1])  # room for the legend above the bars
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(loc="upper center", ncol=len(names))
    plots.save_figure(fig, path)


# ----------------------------------------------------------------------------------------------
# The command
# ----------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    args, cfg = parse_args(argv)
    try:
        check_config(cfg)
        CarEnv(track=cfg["track"])  # the track's own checks, before anything is written
    except ValueError as exc:
        fail(PROG, exc)
    torch.set_num_threads(cfg["threads"])
    if args.out.is_dir() and any(args.out.iterdir()) and not args.overwrite:  # this trainer has no --resume
        what = "a run" if (args.out / CONFIG).exists() else "other files"
        fail(PROG, f"{args.out}: already holds {what}; pass --overwrite to replace it")
    try:
        run = RunDir.start(args.out, cfg, overwrite=args.overwrite)
    except (RunError, OSError) as exc:
        fail(PROG, exc)
    seed_everything(cfg["seed"])
    timings, start = {}, time.perf_counter()

    # 1. drives
    drives = {"train": record(cfg, cfg["drives"], cfg["seed"]),
              "heldout": record(cfg, cfg["heldout_drives"], cfg["seed"] + cfg["heldout_seed_offset"])}
    timings["record"] = time.perf_counter() - start
    for split, d in drives.items():
        print(f"{split}: {d['raw'].shape[1]} drives, {int(d['valid'][1:].sum())} live readings per radar, "
              f"{d['action'].shape[0]} steps at most")

    # 2. training
    env = make_env(cfg, 1, cfg["seed"])
    model = LearnedRadarFilterModel(env, hidden=cfg["hidden"], max_correction=cfg["max_correction"])
    try:
        history = train(cfg, model, drives["train"])
    except ValueError as exc:
        fail(PROG, exc)
    save_tensors(run.file(MODEL_FILE), model.dynamics.state_dict())

    # 3. evaluation
    t = time.perf_counter()
    models = {"hand-written": RadarFilterModel(env), "learned": model}
    heldout = evaluate(cfg, models, drives["heldout"], cfg["seed"] + cfg["heldout_seed_offset"] + 3)
    timings["evaluate"] = time.perf_counter() - t
    timings["train"] = history["seconds"]
    print(f"held-out RMSE (px), {heldout['readings']} readings per radar:\n{table(heldout)}")
    print("log-evidence per reading: " + ", ".join(f"{n} {v:.4f}" for n, v in
                                                   heldout["log_evidence_per_reading"].items()))
    if cfg["figures"]:
        figure(heldout, run.file(FIGURE_FILE))
    sigma = model.dynamics.log_sigma.detach().exp()
    hand = models["hand-written"].dynamics
    metrics = {
        "command": f"{PROG} {' '.join(argv)}",
        "train": {**history, "drives": drives["train"]["raw"].shape[1],
                  "live_readings": int(drives["train"]["valid"][1:].sum())},
        "heldout": heldout,
        "process_sigma": {"learned": {"straight": sigma[0].tolist(), "turning": sigma[1].tolist()},
                          "hand-written": {"straight": hand.process_sigma.tolist(),
                                           "turning": torch.hypot(hand.process_sigma, hand.turn_sigma).tolist()}},
        "seconds": {**timings, "total": time.perf_counter() - start},
        "threads": torch.get_num_threads(),
    }
    run.write_json("metrics.json", metrics)
    print(f"run written to {run.path}")
    return metrics


if __name__ == "__main__":
    main()

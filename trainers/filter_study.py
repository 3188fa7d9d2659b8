"""Why the per-radar particle filter lowers NEAT's fitness on the car task: a study that measures it.

    python -m trainers.filter_study --out runs/filter-study --seeds 10 11 12 13 14 15 16 17 18 19 --workers 2
    python -m trainers.filter_study --out /tmp/filter-study --quick      # a small smoke run

A *source* is what the net gets as its 5 inputs: the raw readings (``none``), the per-radar particle
filter of ``envs.car`` (``radar``), the pose filter (``pose``), the per-radar Kalman filter under the same
turn-aware prediction (``kf``), and two variants defined here: ``rw``, the per-radar particle filter with
a no-drift prediction (each reading a random walk whose step scale was measured from true readings, and
grows with the speed), and ``radar-ess``, the per-radar filter's estimate only where that radar's ESS is
at least half its particles (the raw reading elsewhere). The study measures, at the training noise:

1. accuracy against ``true_radar`` by driving phase: *turning* (in a bend: a net turn of 20 deg or more over
   the last 3 actions, so that weaving left-right counts as straight), *approach* (not turning, the true front
   reading below ``--wall-px`` and closing), *straight* (the rest), and by steps since the last bend (the
   lag): RMSE and bias (mean signed error) per radar, the share of the MSE that is bias, the lag-1
   autocorrelation of the error (white noise: 0) and the slope of the estimate on the true reading (1: the
   input follows the road). On drives of the scripted centering driver (which reads
   the true radar, so every source sees one trajectory) and on the NEAT winners' own drives; every source
   is filtered offline from the same raw readings and controls, with the in-loop filter's seed;
2. the inputs the net sees (reading / ``radar.input_scale``): mean, std, share at the max range and outside
   ``[0, max]``; and the centering driver steering from each source instead of the truth (closed loop);
3. the winners evolved with each source re-tested with the raw input, the per-radar filter and their own
   source, at the training noise and at the trainer's higher re-test noise;
4. NEAT itself (``trainers.neat``, one run per arm and seed): best and mean fitness per generation, each arm
   against ``none`` and against ``radar``, paired by seed (a seed gives every arm the same initial population),
   with ``trainers.stats.difference`` and ``verdict``.

Into ``--out``: ``study.json`` (every number), ``STUDY.md`` (the summary tables), ``study_*.png``, and the NEAT
runs under ``runs/<arm>-s<seed>`` (units of ``trainers.experiments.run_units``: a rerun reuses finished runs,
and more ``--seeds`` add runs). The variant arms run ``trainers.neat`` with their source in its env.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, Transform, TransformedEnv
from torchrl.envs.utils import step_mdp

import configs
from envs.car import LEFT, RIGHT, CarEnv, centering_policy
from envs.car_models import LocalWallDynamics
from trainers import cli, plots, stats
from trainers.experiments import Unit, run_units
from trainers.rundir import RunDir, RunError, read_json, write_json

PROG = "python -m trainers.filter_study"
UNIT_COMMAND = "neat-unit"   # argv[0] of a variant arm's NEAT run (see neat_unit)
SOURCE_FILE = "source.json"  # a variant run's source, beside the trainer's files
PHASES = ("straight", "turning", "approach")
STRAIGHT, TURNING, APPROACH = range(3)
NO_PHASE = -1                # the reset reading: no action led to it
FRONT = 2                    # index of the 0 deg radar
RADARS = ("-90", "-45", "0", "45", "90")
MAX_LAG = 5                  # steps since the last turn, the last bin holding MAX_LAG and more
TURN_WINDOW, TURN_MIN = 3, 2  # "in a bend": a net turn of 2 x 10 deg or more over the last 3 actions
CALIBRATION_SEED = 2024      # the noise-free drive that sets the random-walk prediction's step scale


# ----------------------------------------------------------------------------------------------
# Sources: what the net gets as input
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Source:
    name: str
    label: str
    filter: str = "none"             # none | pf | kf
    model: str = "radar"             # radar | pose | random_walk
    ess_gate: float | None = None    # raw reading where ESS < ess_gate * N
    process_scale: float = 1.0       # times the per-radar prediction's process noise
    raw_radars: tuple[int, ...] = ()  # radars (indices) that pass the raw reading, not the estimate
    trainer_flags: tuple[str, ...] | None = None  # the arms trainers.neat runs as they are


SOURCES = {s.name: s for s in (
    Source("none", "raw readings", trainer_flags=("--filter", "none")),
    Source("radar", "per-radar PF", "pf", trainer_flags=("--filter", "pf", "--pf-model", "radar")),
    Source("pose", "pose PF", "pf", "pose", trainer_flags=("--filter", "pf", "--pf-model", "pose")),
    Source("kf", "per-radar KF", "kf"),
    Source("rw", "per-radar PF, no-drift prediction", "pf", "random_walk"),
    Source("radar-ess", "per-radar PF where ESS >= N/2", "pf", ess_gate=0.5),
    Source("rw-sides", "no-drift PF on the -90/90 radars, raw elsewhere", "pf", "random_walk", raw_radars=(1, 2, 3)),
)}
DEFAULT_ARMS = ("none", "radar", "pose", "kf", "rw", "rw-sides", "radar-ess")


class RandomWalkDynamics(LocalWallDynamics):
    """A no-drift prediction of each reading: ``d' = d`` (clamped to ``[0, max_length]``) plus
    ``N(0, (v / reference_speed)^2 sigma^2)``, ``sigma`` per radar, ``straight_sigma`` or ``turning_sigma``
    by the step's turn, ``v`` the step's speed. Particles ``[*B, 5, N, 1]`` or Kalman means ``[*B, 5, 1]``."""

    def __init__(self, angles, max_length, straight_sigma, turning_sigma, reference_speed: float):
        straight = torch.as_tensor(straight_sigma, dtype=torch.float32)
        extra = (torch.as_tensor(turning_sigma, dtype=torch.float32).square() - straight.square()).clamp_min(0).sqrt()
        super().__init__(angles, max_length, straight, extra)
        if not reference_speed > 0:
            raise ValueError(f"reference_speed must be > 0, got {reference_speed!r}")
        self.reference_speed = float(reference_speed)

    def covariance(self, control):
        scale = (control[..., 1:2] / self.reference_speed).square()
        return super().covariance(control) * scale.unsqueeze(-1)

    def _intersect(self, d, control):
        return d.clamp(0.0, self.max_length), torch.ones_like(d)


_CALIBRATION: dict[str, dict] = {}


@torch.no_grad()
def step_change_scale(track, steps: int = 300, cars: int = 32) -> dict:
    """RMS per-step change of the true readings under the centering driver on ``track`` (noise-free, fixed
    seed), per radar, on straight and turning steps, with the drive's mean speed: the scale of
    :class:`RandomWalkDynamics`. Cached per track name."""
    env = CarEnv(batch_size=[cars], track=track, seed=CALIBRATION_SEED)
    if env.track.name in _CALIBRATION:
        return _CALIBRATION[env.track.name]
    drive = record_drive(env, centering_policy, steps)
    true, valid = drive["true"], drive["valid"]
    turning = (drive["action"] == LEFT) | (drive["action"] == RIGHT)
    both = valid[1:] & valid[:-1]
    change = true[1:] - true[:-1]
    out = {"reference_speed": float(drive["speed"][valid].mean())}
    for name, mask in (("straight", both & ~turning), ("turning", both & turning)):
        out[name] = change[mask].square().mean(0).sqrt().clamp_min(1.0).tolist()
    _CALIBRATION[env.track.name] = out
    return out


def build_model(source: Source, env: CarEnv):
    """The state-space model of ``source`` on ``env`` (its noise sets the likelihood's scale)."""
    if source.model == "pose":
        return env.state_space_model("pose")
    model = env.state_space_model("radar")
    if source.model == "random_walk":
        scale, d = step_change_scale(env.track), model.dynamics
        model.dynamics = RandomWalkDynamics(d.angles, d.max_length, scale["straight"], scale["turning"],
                                            scale["reference_speed"])
    elif source.model != "radar":
        raise ValueError(f"source {source.name!r}: model must be radar, pose or random_walk, got {source.model!r}")
    if source.process_scale != 1.0:
        model.dynamics.process_sigma.mul_(source.process_scale)
        model.dynamics.turn_sigma.mul_(source.process_scale)
    return model


def build_filter(source: Source, model):
    from torchpf.filter import ParticleFilter
    from torchpf.kalman import KalmanFilter

    return KalmanFilter(model) if source.filter == "kf" else ParticleFilter(model, num_particles=model.num_particles)


def raw_mask(source: Source, estimate: torch.Tensor, ess: torch.Tensor | None, num_particles: int):
    """Where ``source`` gives the raw reading instead of its filter's ``estimate [*B, 5]`` (``None``: nowhere):
    its ``raw_radars``, and each radar whose ``ess`` is below ``ess_gate * num_particles``."""
    mask = None
    if source.raw_radars:
        mask = torch.zeros(estimate.shape[-1], dtype=torch.bool, device=estimate.device)
        mask[list(source.raw_radars)] = True
        mask = mask.expand(estimate.shape)
    if source.ess_gate is not None:
        low = ess < source.ess_gate * num_particles
        mask = low if mask is None else mask | low
    return mask


class PassRaw(Transform):
    """After a per-radar filter: the raw reading (``measurement``) in place of the estimate where
    :func:`raw_mask` says so."""

    def __init__(self, source: Source, num_particles: int = 1, prefix: str = "pf"):
        super().__init__(in_keys=["observation", "measurement"], out_keys=["observation"])
        self.source, self.num_particles, self.prefix = source, int(num_particles), prefix

    def _gate(self, td: TensorDictBase) -> TensorDictBase:
        estimate = td.get("observation")
        mask = raw_mask(self.source, estimate, td.get((self.prefix, "ess"), None), self.num_particles)
        return td.set("observation", torch.where(mask, td.get("measurement"), estimate))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._gate(next_tensordict)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._gate(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._gate(tensordict_reset)


def source_env(source: Source, batch: int, angle_noise: float = 0.0, distance_noise: float = 0.0, **car_kwargs):
    """A ``CarEnv`` of ``batch`` cars (``car_kwargs``: its other constructor arguments) whose ``observation`` is
    ``source``'s (the raw reading under ``measurement``)."""
    from torchpf.transforms import KalmanFilterTransform, ParticleFilterTransform

    env = CarEnv(batch_size=[batch], angle_noise=angle_noise, distance_noise=distance_noise, **car_kwargs)
    if source.filter == "none":
        return env
    model = build_model(source, env)
    if source.filter == "kf":
        transform = KalmanFilterTransform(model=model)
    else:
        transform = ParticleFilterTransform(model=model, num_particles=model.num_particles)
    if source.ess_gate is not None or source.raw_radars:
        transform = Compose(transform, PassRaw(source, model.num_particles, transform.prefix))
    return TransformedEnv(env, transform)


# ----------------------------------------------------------------------------------------------
# Drives, offline filtering, phases and error statistics
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def record_drive(env, policy, steps: int) -> dict[str, torch.Tensor]:
    """Drive ``env`` with ``policy(td) -> actions [B]`` for at most ``steps`` steps (until every car is done).

    Returns ``raw``, ``input`` (the observation the policy saw), ``true`` ``[T+1, B, 5]``, ``speed``
    ``[T+1, B]``, ``action`` ``[T, B]``, ``valid`` ``[T+1, B]`` (the reading belongs to a live car: up to and
    including the step that ended its episode) and ``returns`` ``[B]`` (reward summed while alive).
    """
    td = env.reset()
    raw_key = "measurement" if "measurement" in td.keys() else "observation"
    rows: dict[str, list] = {"raw": [], "input": [], "true": [], "speed": []}
    actions, dones = [], []

    def push(t):
        rows["raw"].append(t[raw_key].clone())
        rows["input"].append(t["observation"].clone())
        rows["true"].append(t["true_radar"].clone())
        rows["speed"].append(t["speed"][..., 0].clone())

    push(td)
    returns = torch.zeros(env.batch_size, dtype=torch.float64)
    alive = torch.ones(env.batch_size, dtype=torch.bool)
    for _ in range(steps):
        td["action"] = policy(td)
        actions.append(td["action"].clone())
        td = env.step(td)
        returns += torch.where(alive, td["next", "reward"][..., 0].double(), 0.0)
        done = td["next", "done"][..., 0]
        dones.append(done.clone())
        alive &= ~done
        td = step_mdp(td)
        push(td)
        if not alive.any():
            break
    out = {k: torch.stack(v) for k, v in rows.items()}
    out["action"] = torch.stack(actions)
    ended = torch.stack(dones).cumsum(0) > 0
    valid = torch.ones(out["true"].shape[:-1], dtype=torch.bool)
    valid[2:] = ~ended[:-1]
    out["valid"], out["returns"] = valid, returns
    return out


@torch.no_grad()
def filter_drive(source: Source, env: CarEnv, drive: dict, seed: int) -> torch.Tensor:
    """``source``'s input ``[T+1, B, 5]`` on a recorded ``drive``: the filter run offline from the drive's raw
    readings and controls, its generator seeded by ``seed`` (what the env's own filter seeded so would give)."""
    raw = drive["raw"]
    if source.filter == "none":
        return raw
    model = build_model(source, env)
    flt = build_filter(source, model)
    gen = torch.Generator().manual_seed(int(seed))
    batch = raw.shape[1]
    state = flt.init(torch.Size([batch]) + model.batch_shape,
                     observation=model.measurement(TensorDict(observation=raw[0], batch_size=[batch])), generator=gen)
    out = [_filter_output(source, model, flt, state, raw[0])]
    for t in range(drive["action"].shape[0]):
        control = model.control(TensorDict(action=drive["action"][t], speed=drive["speed"][t].unsqueeze(-1),
                                           batch_size=[batch]))
        z = model.measurement(TensorDict(observation=raw[t + 1], batch_size=[batch]))
        state = flt.step(state, z, control, generator=gen)
        out.append(_filter_output(source, model, flt, state, raw[t + 1]))
    return torch.stack(out)


def _filter_output(source: Source, model, flt, state, raw: torch.Tensor) -> torch.Tensor:
    estimate = model.output(flt.estimate(state)).to(raw.dtype)
    if source.ess_gate is not None or source.raw_radars:
        ess = flt.ess(state) if source.ess_gate is not None else None
        estimate = torch.where(raw_mask(source, estimate, ess, getattr(flt, "num_particles", 1)), raw, estimate)
    return estimate


def net_turning(action: torch.Tensor, window: int = TURN_WINDOW, min_turns: int = TURN_MIN) -> torch.Tensor:
    """``[T, B]``: the car is in a bend after action ``t``: its heading changed by at least ``min_turns`` turn
    steps (10 deg each) over the last ``window`` actions, net of left-right alternation (NEAT's winners weave:
    they turn on most steps while driving straight on average)."""
    sign = (action == LEFT).long() - (action == RIGHT).long()
    total = torch.cat([torch.zeros_like(sign[:1]), sign.cumsum(0)])
    start = (torch.arange(1, action.shape[0] + 1) - window).clamp_min(0)
    return (total[1:] - total[start]).abs() >= min_turns


def classify_phases(action: torch.Tensor, true: torch.Tensor, wall_px: float) -> torch.Tensor:
    """The driving phase ``[T+1, B]`` of each reading ``true [T+1, B, 5]`` after the actions ``[T, B]``:
    ``TURNING`` (:func:`net_turning`: in a bend), ``APPROACH`` (not turning; the true front reading is below
    ``wall_px`` and shorter than the step before), ``STRAIGHT`` (the rest); ``NO_PHASE`` for the reset reading."""
    if action.shape[0] + 1 != true.shape[0] or action.shape[1:] != true.shape[1:-1]:
        raise ValueError(f"action {tuple(action.shape)} must be [T, B] for readings {tuple(true.shape)} [T+1, B, 5]")
    front = true[..., FRONT]
    closing = (front[1:] < wall_px) & (front[1:] < front[:-1])
    phases = torch.full(true.shape[:-1], NO_PHASE, dtype=torch.long)
    phases[1:] = torch.where(net_turning(action), TURNING, torch.where(closing, APPROACH, STRAIGHT))
    return phases


def steps_since_turn(action: torch.Tensor, max_lag: int = MAX_LAG) -> torch.Tensor:
    """``[T+1, B]``: steps since the car was last in a bend (:func:`net_turning`; 0: it is), clipped at
    ``max_lag``; ``NO_PHASE`` for the reset reading and before the first bend."""
    t = torch.arange(1, action.shape[0] + 1).unsqueeze(-1).expand_as(action)
    last = torch.where(net_turning(action), t, torch.full_like(t, -1)).cummax(0).values
    lag = torch.where(last >= 0, (t - last).clamp_max(max_lag), torch.full_like(t, NO_PHASE))
    return torch.cat([torch.full_like(lag[:1], NO_PHASE), lag])


def _num(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def finite(obj):
    """``obj`` with every NaN or infinite float replaced by ``None`` (JSON has no such numbers)."""
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    return None if isinstance(obj, float) and not math.isfinite(obj) else obj


def error_stats(estimate: torch.Tensor, true: torch.Tensor, valid: torch.Tensor, groups: torch.Tensor,
                names) -> dict:
    """Error ``estimate - true`` (``[T+1, B, 5]``) over the ``valid`` readings of each group (``groups [T+1, B]``
    holds an index into ``names``; others are skipped), and over them all under ``"all"``: per radar ``rmse``,
    ``bias`` (mean error), ``std``; ``rmse_mean`` (the RMS over the 5 radars), ``bias_share`` (sum of bias^2
    over sum of MSE: 0 for zero-mean noise, 1 for a constant offset) and ``n`` readings. ``"all"`` also has the
    lag-1 ``autocorrelation`` of the error (consecutive valid readings) and the ``slope`` of the estimate on
    the true reading, per radar."""
    err = (estimate - true).double()

    def summary(mask):
        e = err[mask]
        if e.shape[0] == 0:
            return {"n": 0, "rmse": None, "bias": None, "std": None, "rmse_mean": None, "bias_share": None}
        mse, bias = e.square().mean(0), e.mean(0)
        return {"n": int(e.shape[0]), "rmse": mse.sqrt().tolist(), "bias": bias.tolist(),
                "std": e.std(0, unbiased=False).tolist(), "rmse_mean": float(mse.mean().sqrt()),
                "bias_share": _num(float(bias.square().sum() / mse.sum()))}

    out = {name: summary(valid & (groups == g)) for g, name in enumerate(names)}
    in_any = valid & (groups >= 0)
    out["all"] = summary(in_any)
    pair = in_any[1:] & in_any[:-1]
    a, b = err[:-1][pair], err[1:][pair]
    x, y = true.double()[in_any], estimate.double()[in_any]
    if a.shape[0] > 1:
        a, b = a - a.mean(0), b - b.mean(0)
        out["all"]["autocorrelation"] = [_num(v) for v in ((a * b).mean(0) / (a.std(0, unbiased=False)
                                                          * b.std(0, unbiased=False))).tolist()]
        cx = x - x.mean(0)
        out["all"]["slope"] = [_num(v) for v in ((cx * (y - y.mean(0))).mean(0) / cx.square().mean(0)).tolist()]
    return out


def accuracy(drive: dict, estimate: torch.Tensor, wall_px: float) -> dict:
    """:func:`error_stats` by phase and by steps since the last turn for one source's ``estimate`` on ``drive``."""
    phases = classify_phases(drive["action"], drive["true"], wall_px)
    lag = steps_since_turn(drive["action"])
    return {"phase": error_stats(estimate, drive["true"], drive["valid"], phases, PHASES),
            "lag": error_stats(estimate, drive["true"], drive["valid"], lag, [str(k) for k in range(MAX_LAG + 1)]),
            "phase_share": {p: float((phases[drive["valid"] & (phases >= 0)] == i).float().mean())
                            for i, p in enumerate(PHASES)}}


def input_stats(values: torch.Tensor, valid: torch.Tensor, scale: float, max_length: float) -> dict:
    """What the net sees, ``values / scale`` over the ``valid`` readings: per radar mean and std; shares of
    readings at the max range (within 0.5 px), above it and below 0."""
    v = values[valid].double()
    x = v / scale
    return {"mean": x.mean(0).tolist(), "std": x.std(0, unbiased=False).tolist(),
            "at_max": ((v - max_length).abs() <= 0.5).double().mean(0).tolist(),
            "above_max": (v > max_length + 0.5).double().mean(0).tolist(),
            "below_zero": (v < 0).double().mean(0).tolist(), "n": int(v.shape[0])}


# ----------------------------------------------------------------------------------------------
# NEAT: units, the variant arms' entry point, winners
# ----------------------------------------------------------------------------------------------
def neat_flags(settings: dict, seed: int) -> list[str]:
    return ["--generations", str(settings["generations"]), "--episodes-per-genome", str(settings["episodes"]),
            "--angle-noise", f"{settings['angle_noise']:g}", "--distance-noise", f"{settings['distance_noise']:g}",
            "--seed", str(seed), "--threads", "1", "--quiet", "--no-plots"]


def neat_units(out: Path, arms, seeds, settings: dict) -> list[Unit]:
    """One NEAT run per arm and seed, ``out/runs/<arm>-s<seed>``: ``trainers.neat`` itself for the arms it
    has, this module's ``neat-unit`` (``trainers.neat`` with the source in its env) for the variants."""
    units = []
    for s in seeds:
        for arm in arms:
            source, flags = SOURCES[arm], neat_flags(settings, s)
            if source.trainer_flags is not None:
                trainer, argv = "neat", [*source.trainer_flags, *flags]
            else:
                trainer, argv = "trainers.filter_study", [UNIT_COMMAND, "--source", arm, "--filter", "pf", *flags]
            units.append(Unit(f"neat/{arm}-s{s}", trainer, argv, out / "runs" / f"{arm}-s{s}", {"arm": arm, "seed": s}))
    return units


def neat_unit(argv: list[str]) -> dict:
    """``neat-unit --source NAME <trainers.neat flags>``, or ``--resume DIR`` of such a run: ``trainers.neat``
    with ``NAME``'s input (recorded in ``DIR/source.json``)."""
    import trainers.neat as neat_trainer

    if argv[0] == UNIT_COMMAND:
        if len(argv) < 3 or argv[1] != "--source" or argv[2] not in SOURCES or "--out" not in argv:
            cli.fail(PROG, f"{UNIT_COMMAND}: expected --source one of {sorted(SOURCES)}, then trainers.neat flags "
                           f"with --out; got {argv[1:4]}")
        name, rest = argv[2], argv[3:]
        out = Path(rest[rest.index("--out") + 1])
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / SOURCE_FILE, {"source": name})
    else:
        path = Path(argv[1]) / SOURCE_FILE
        try:
            name, rest = read_json(path)["source"], argv
        except (RunError, KeyError, TypeError) as exc:
            cli.fail(PROG, f"{path}: not a study run's source record ({type(exc).__name__}: {exc})")
        if name not in SOURCES:
            cli.fail(PROG, f"{path}: source {name!r} is not one of {sorted(SOURCES)}")
    source = SOURCES[name]
    return neat_trainer.main(rest, make_env=lambda _arm, batch_size, **car: source_env(source, batch_size, **car))


def load_winners(units: list[Unit]):
    """``(config, [(unit, genome)])`` of the finished units (the neat-python config of the first)."""
    from trainers.neat_state import genome_from_data, load_config

    config, winners = None, []
    for u in units:
        run = RunDir(u.out)
        if not run.finished():
            continue
        if config is None:
            config = load_config(run.file("neat.ini"))
        winners.append((u, genome_from_data(run.read_json("winner.json")["genome"], config)))
    return config, winners


def winner_policy(genomes, config, episodes: int, scale: float):
    """``policy(td) -> actions [P * K]`` of ``genomes`` driving ``episodes`` cars each (as ``trainers.neat``)."""
    from trainers.feed_forward import BatchedFeedForwardNetwork

    net = BatchedFeedForwardNetwork.create(genomes, config)
    p = len(genomes)
    return lambda td: net(td["observation"].reshape(p, episodes, -1) / scale).argmax(-1).reshape(-1)


# ----------------------------------------------------------------------------------------------
# The study's parts
# ----------------------------------------------------------------------------------------------
def part_scripted(cfg: dict, sources: list[str]) -> dict:
    """Parts 1-2 on the centering driver: accuracy and inputs of every source on one set of drives; then the
    driver steering from each source (closed loop), and from the true readings with a synthetic error of the
    per-radar PF's own size (per radar RMSE and bias from the accuracy above): white noise, persistent AR(1)
    noise, the PF's bias alone, and a pure delay."""
    a, d = cfg["angle_noise"], cfg["distance_noise"]
    env = CarEnv(batch_size=[cfg["cars"]], angle_noise=a, distance_noise=d, seed=cfg["drive_seed"])
    drive = record_drive(env, centering_policy, cfg["steps"])
    out = {"cars": cfg["cars"], "steps": int(drive["action"].shape[0]), "accuracy": {}, "inputs": {},
           "closed_loop": {}, "closed_loop_synthetic": {}}
    for name in sources:
        est = filter_drive(SOURCES[name], env, drive, cfg["drive_seed"] + 1)
        out["accuracy"][name] = accuracy(drive, est, cfg["wall_px"])
        out["inputs"][name] = input_stats(est, drive["valid"], cfg["input_scale"], env.max_length)
    out["inputs"]["true"] = input_stats(drive["true"], drive["valid"], cfg["input_scale"], env.max_length)
    out["calibration"] = step_change_scale(env.track)

    def closed_loop(cenv, policy):
        _seed(cenv, cfg["drive_seed"])
        loop = record_drive(cenv, policy, env.max_steps)
        steps = loop["valid"].sum(0).double() - 1
        return {"return": stats.mean_ci(loop["returns"].tolist()),
                "crashed": float((steps < env.max_steps).double().mean()), "steps": float(steps.mean())}

    for name in sources:
        out["closed_loop"][name] = closed_loop(source_env(SOURCES[name], cfg["cars"], a, d),
                                               lambda td: centering_policy(td, key="observation"))
    pf = out["accuracy"]["radar"]["phase"]["all"]
    sigma, bias = torch.tensor(pf["rmse"]), torch.tensor(pf["bias"])
    out["synthetic_scale"] = {"rmse": pf["rmse"], "bias": pf["bias"]}
    for kind, value in SYNTHETIC:
        out["closed_loop_synthetic"][f"{kind} {value:g}" if kind in ("AR(1)", "delay") else kind] = closed_loop(
            CarEnv(batch_size=[cfg["cars"]], angle_noise=a, distance_noise=d),
            synthetic_driver(kind, value, sigma, bias, cfg["drive_seed"]))
    return out


SYNTHETIC = (("true", 0), ("white", 0), ("AR(1)", 0.5), ("AR(1)", 0.8), ("AR(1)", 0.9), ("bias", 0),
             ("delay", 1), ("delay", 2), ("delay", 3))


def synthetic_driver(kind: str, value: float, sigma: torch.Tensor, bias: torch.Tensor, seed: int):
    """The centering driver reading the true radar plus a synthetic error: ``true`` none; ``white``
    ``N(0, sigma^2)`` each step; ``AR(1)`` the same marginal noise with lag-1 correlation ``value``; ``bias`` the
    constant ``bias``; ``delay`` the true readings of ``value`` steps before (per radar ``sigma``, ``bias`` ``[5]``)."""
    gen = torch.Generator().manual_seed(seed)
    state: dict = {"error": None, "history": []}

    def policy(td):
        true = td["true_radar"]
        if kind == "white":
            x = true + sigma * torch.randn(true.shape, generator=gen)
        elif kind == "AR(1)":
            w = sigma * torch.randn(true.shape, generator=gen)
            e = state["error"]
            state["error"] = w if e is None else value * e + math.sqrt(1 - value**2) * w
            x = true + state["error"]
        elif kind == "bias":
            x = true + bias
        elif kind == "delay":
            state["history"].append(true.clone())
            x = state["history"][max(0, len(state["history"]) - 1 - int(value))]
        else:
            x = true
        return centering_policy(td.set("synthetic", x), key="synthetic")

    return policy


def _seed(env, seed: int) -> None:
    from trainers.neat_batch import seed_env

    seed_env(env, seed)


def part_winners(cfg: dict, units: list[Unit], sources: list[str]) -> dict:
    """Parts 1-2 on the winners' own drives: each arm's winners drive with their own source; every source is
    then filtered offline on those drives. ``online_gap``: the largest difference between the input the
    winners saw and the offline replay of their source (0 when the replay is faithful)."""
    a, d = cfg["angle_noise"], cfg["distance_noise"]
    config, winners = load_winners(units)
    out = {}
    for arm in dict.fromkeys(u.meta["arm"] for u, _ in winners):
        genomes = [g for u, g in winners if u.meta["arm"] == arm]
        k = cfg["winner_episodes"]
        env = source_env(SOURCES[arm], len(genomes) * k, a, d)
        _seed(env, cfg["drive_seed"])
        base = _base(env)
        drive = record_drive(env, winner_policy(genomes, config, k, cfg["input_scale"]), base.max_steps)
        row = {"winners": len(genomes), "episodes": k, "return": stats.mean_ci(drive["returns"].tolist()),
               "steps": float(drive["valid"].sum(0).double().mean() - 1), "accuracy": {}}
        replay = filter_drive(SOURCES[arm], base, drive, cfg["drive_seed"] + 1)
        row["online_gap"] = float((replay - drive["input"])[drive["valid"]].abs().max())
        for name in sources:
            est = replay if name == arm else filter_drive(SOURCES[name], base, drive, cfg["drive_seed"] + 1)
            row["accuracy"][name] = accuracy(drive, est, cfg["wall_px"])
        row["inputs"] = input_stats(drive["input"], drive["valid"], cfg["input_scale"], base.max_length)
        row["inputs_true"] = input_stats(drive["true"], drive["valid"], cfg["input_scale"], base.max_length)
        out[arm] = row
    return out


def part_crosstest(cfg: dict, units: list[Unit]) -> dict:
    """Part 3: every arm's winners with the raw input, the per-radar filter and their own source, at the
    training and the higher noise; per (noise, arm, test source) each seed's mean return over the episodes.
    ``differences``: own source - raw and radar - raw per arm, and arm - none on each input, paired by seed."""
    from trainers.feed_forward import BatchedFeedForwardNetwork
    from trainers.neat_batch import rollout

    config, winners = load_winners(units)
    arms = list(dict.fromkeys(u.meta["arm"] for u, _ in winners))
    k, scale = cfg["crosstest_episodes"], cfg["input_scale"]
    out = {"episodes": k, "levels": {}}
    for level, (a, d) in (("trained", (cfg["angle_noise"], cfg["distance_noise"])),
                          ("higher", (cfg["retest_angle_noise"], cfg["retest_distance_noise"]))):
        table: dict = {arm: {} for arm in arms}
        for test in dict.fromkeys(["none", "radar", *arms]):
            chosen = [(u, g) for u, g in winners if test in ("none", "radar", u.meta["arm"])]
            env = source_env(SOURCES[test], len(chosen) * k, a, d)
            _seed(env, cfg["crosstest_seed"])
            net = BatchedFeedForwardNetwork.create([g for _, g in chosen], config)
            returns = rollout(net, env, len(chosen), k, scale, _base(env).max_steps)[0]
            for (u, _), r in zip(chosen, returns.mean(1).tolist()):
                table[u.meta["arm"]].setdefault(test, {})[str(u.meta["seed"])] = r
        out["levels"][level] = {"noise": [a, d], "returns": table, "differences": _crosstest_differences(table)}
    return out


def _base(env) -> CarEnv:
    return env.base_env if isinstance(env, TransformedEnv) else env


def paired(a: dict, b: dict) -> dict:
    """:func:`trainers.stats.difference` of ``a - b`` over the seeds both hold (``{seed: value}``), with its
    verdict on "a is higher"."""
    seeds = [s for s in a if s in b]
    diff = stats.difference([a[s] for s in seeds], [b[s] for s in seeds], paired=True)
    return diff | stats.verdict(diff) | {"seeds": seeds}


def _crosstest_differences(table: dict) -> dict:
    out = {}
    for arm, by_test in table.items():
        if arm != "none" and arm in by_test:
            out[f"{arm} winners: own input - raw"] = paired(by_test[arm], by_test["none"])
        if arm != "radar" and "radar" in by_test:
            out[f"{arm} winners: per-radar PF - raw"] = paired(by_test["radar"], by_test["none"])
        if arm != "none" and "none" in table:
            out[f"{arm} - none winners, raw input"] = paired(by_test["none"], table["none"]["none"])
            out[f"{arm} - none winners, each on its own input"] = paired(by_test.get(arm, by_test["none"]),
                                                                          table["none"]["none"])
    return out


def part_selection(cfg: dict, units: list[Unit], sources: list[str]) -> dict:
    """How well one episode ranks genomes (NEAT's selection signal): populations evaluated twice with
    independent noise, one episode per genome as in training; per seed the Pearson and Spearman correlation
    of the two fitnesses and the mean fitness. ``initial``: each seed's initial population (the same genomes
    in every arm) under every source; ``final``: each arm's last population (its checkpoint) under its own
    source. ``differences``: each source's Spearman correlation - the raw input's, paired by seed."""
    import neat
    from scipy import stats as st

    from trainers import rundir
    from trainers.feed_forward import BatchedFeedForwardNetwork
    from trainers.neat_batch import rollout
    from trainers.neat_state import load_config, restore_population

    a, d, scale = cfg["angle_noise"], cfg["distance_noise"], cfg["input_scale"]

    def evaluate(source: str, populations: dict) -> dict:
        keys = list(populations)
        genomes = [g for k in keys for g in populations[k][1]]
        net = BatchedFeedForwardNetwork.create(genomes, populations[keys[0]][0])
        env = source_env(SOURCES[source], len(genomes), a, d)
        fitness = []
        for draw in range(2):
            _seed(env, cfg["selection_seed"] + draw)
            fitness.append(rollout(net, env, len(genomes), 1, scale, _base(env).max_steps)[0][:, 0].numpy())
        out, row = {}, 0
        for k in keys:
            n = len(populations[k][1])
            f0, f1 = fitness[0][row:row + n], fitness[1][row:row + n]
            row += n
            out[k] = {"pearson": float(np.corrcoef(f0, f1)[0, 1]), "spearman": float(st.spearmanr(f0, f1).statistic),
                      "mean": float((f0.mean() + f1.mean()) / 2)}
        return out

    def summarise(per_seed: dict) -> dict:
        return {m: stats.mean_ci([v[m] for v in per_seed.values()]) for m in ("pearson", "spearman", "mean")} | {
            "per_seed": per_seed}

    initial = {}
    outside = rundir.capture_rng()
    for s in cfg["seeds"]:
        config = load_config(configs.path("neat.ini"))
        rundir.seed_everything(s)
        initial[str(s)] = (config, list(neat.Population(config, seed=s).population.values()))
    rundir.restore_rng(outside)
    out: dict = {"initial": {}, "final": {}, "differences": {}}
    for source in sources:
        out["initial"][source] = summarise(evaluate(source, initial))
    for source in sources:
        if source != "none":
            out["differences"][f"initial population: {source} - none (Spearman)"] = paired(
                {k: v["spearman"] for k, v in out["initial"][source]["per_seed"].items()},
                {k: v["spearman"] for k, v in out["initial"]["none"]["per_seed"].items()})
    for arm in dict.fromkeys(u.meta["arm"] for u in units):
        finals = {}
        for u in units:
            run = RunDir(u.out)
            if u.meta["arm"] == arm and run.finished() and run.has_checkpoint():
                config = load_config(run.file("neat.ini"))
                state = run.load_checkpoint(mutable=("generations",))
                finals[str(u.meta["seed"])] = (config, list(restore_population(state["population"], config)
                                                            .population.values()))
        if finals:
            out["final"][arm] = summarise(evaluate(arm, finals))
    return out


NEAT_METRICS = {
    "mean fitness, average over generations": lambda m: float(np.mean(m["mean_per_generation"])),
    "mean fitness, last generation": lambda m: m["mean"],
    "best fitness, last generation": lambda m: m["best"],
    "best fitness, average over generations": lambda m: float(np.mean(m["best_per_generation"])),
    "mean fitness, generation 0 (same genomes)": lambda m: m["mean_per_generation"][0],
    "winner re-test, training noise": lambda m: m["retest"]["trained"]["mean"],
    "winner re-test, higher noise": lambda m: m["retest"]["higher"]["mean"],
}


def part_neat(units: list[Unit], results: dict) -> dict:
    """Part 4: per arm and metric the mean over seeds with its interval, and the paired differences against
    ``none`` and against ``radar`` with their verdicts."""
    values: dict = {}
    curves: dict = {}
    for u in units:
        if results.get(u.name, {}).get("status") == "failed" or not RunDir(u.out).finished():
            continue
        m = RunDir(u.out).read_json("metrics.json")
        arm, seed = u.meta["arm"], str(u.meta["seed"])
        for key, f in NEAT_METRICS.items():
            values.setdefault(arm, {}).setdefault(key, {})[seed] = float(f(m))
        curves.setdefault(arm, {})[seed] = {"mean": m["mean_per_generation"], "best": m["best_per_generation"],
                                            "wall_s": m["wall_s"]}
    out = {"arms": {}, "against_none": {}, "against_radar": {}, "failed": sorted(
        n for n, r in results.items() if r.get("status") == "failed")}
    for arm, by_metric in values.items():
        out["arms"][arm] = {k: stats.mean_ci(list(vals.values())) | {"values": vals} for k, vals in by_metric.items()}
        for ref in ("none", "radar"):
            if arm != ref and ref in values:
                out[f"against_{ref}"][arm] = {k: paired(vals, values[ref][k]) for k, vals in by_metric.items()}
    out["curves"] = curves
    return out


# ----------------------------------------------------------------------------------------------
# Figures and the summary
# ----------------------------------------------------------------------------------------------
def _colors(names):
    plt = plots.pyplot()
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    return {n: cycle[i % len(cycle)] for i, n in enumerate(names)}


def _accuracy_panels(study: dict) -> list[tuple[str, dict]]:
    """``(title, accuracy)`` of the scripted drive and of one arm's winners' drives (the radar arm's if run)."""
    panels = [("centering driver", study["scripted"]["accuracy"])] if "scripted" in study else []
    if study.get("winners"):
        arm = "radar" if "radar" in study["winners"] else next(iter(study["winners"]))
        panels.append((f"{arm} winners' drives", study["winners"][arm]["accuracy"]))
    return panels


def figure_accuracy(study: dict, path: Path) -> None:
    """RMSE by phase (5-radar RMS) and bias per radar, every source, on the scripted and the winners' drives."""
    plt = plots.pyplot()
    panels = _accuracy_panels(study)
    if not panels:
        return
    fig, axes = plt.subplots(2, len(panels), figsize=(6.5 * len(panels), 7.5), squeeze=False)
    for j, (title, acc) in enumerate(panels):
        names = list(acc)
        colors = _colors(names)
        width = 0.8 / len(names)
        for i, n in enumerate(names):
            ys = [acc[n]["phase"][p]["rmse_mean"] or 0.0 for p in (*PHASES, "all")]
            axes[0, j].bar(np.arange(4) + (i - (len(names) - 1) / 2) * width, ys, width, label=SOURCES[n].label,
                           color=colors[n])
            bias = acc[n]["phase"]["all"]["bias"] or [0.0] * 5
            axes[1, j].bar(np.arange(5) + (i - (len(names) - 1) / 2) * width, bias, width, color=colors[n])
        shares = acc[names[0]]["phase_share"]
        axes[0, j].set_xticks(range(4), [f"{p}\n({100 * shares[p]:.0f} %)" for p in PHASES] + ["all"])
        axes[0, j].set_ylabel("RMSE against the true reading (px, RMS over radars)")
        axes[0, j].set_title(title)
        axes[1, j].set_xticks(range(5), [f"{r} deg" for r in RADARS])
        axes[1, j].axhline(0, color="k", lw=0.8)
        axes[1, j].set_ylabel("bias: mean signed error (px)")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3, axis="y")
    axes[0, -1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    save_figure(fig, path)


def figure_lag(study: dict, path: Path) -> None:
    """RMSE (5-radar RMS) against steps since the last turn, every source, scripted and winners' drives."""
    plt = plots.pyplot()
    panels = _accuracy_panels(study)
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
    for ax, (title, acc) in zip(axes[0], panels):
        for n, a in acc.items():
            xs = [k for k in range(MAX_LAG + 1) if a["lag"][str(k)]["rmse_mean"] is not None]
            ax.plot(xs, [a["lag"][str(k)]["rmse_mean"] for k in xs], marker="o", label=SOURCES[n].label)
        ax.set_xticks(range(MAX_LAG + 1), [*map(str, range(MAX_LAG)), f"{MAX_LAG}+"])
        ax.set_xlabel("steps since the last bend (0: in one)")
        ax.set_ylabel("RMSE (px, RMS over radars)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    save_figure(fig, path)


def figure_inputs(study: dict, path: Path) -> None:
    """Mean +- std of each radar's net input (reading / input_scale) per source on the centering driver's
    drives, and each arm's own input on its winners' drives."""
    plt = plots.pyplot()
    panels = [("centering driver", study["scripted"]["inputs"])] if "scripted" in study else []
    if study.get("winners"):
        panels.append(("winners' own input on their drives",
                       {arm: row["inputs"] for arm, row in study["winners"].items()}
                       | {"true": next(iter(study["winners"].values()))["inputs_true"]}))
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4), squeeze=False)
    for ax, (title, inputs) in zip(axes[0], panels):
        names = list(inputs)
        width = 0.8 / len(names)
        for i, n in enumerate(names):
            ax.bar(np.arange(5) + (i - (len(names) - 1) / 2) * width, inputs[n]["mean"], width,
                   yerr=inputs[n]["std"], capsize=2, label=SOURCES[n].label if n in SOURCES else "true reading")
        ax.set_xticks(range(5), [f"{r} deg" for r in RADARS])
        ax.set_ylabel("net input: reading / input_scale (mean +- std)")
        ax.set_title(title)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7)
    save_figure(fig, path)


def figure_closed_loop(study: dict, path: Path) -> None:
    """Steps survived (of the episode's maximum) by the centering driver steering from each source, and from
    the true readings plus a synthetic error of the per-radar PF's size."""
    plt = plots.pyplot()
    sc = study["scripted"]
    rows = [(SOURCES[n].label, r) for n, r in sc["closed_loop"].items()]
    rows += [(f"true + {n}" if n != "true" else "true readings", r) for n, r in sc["closed_loop_synthetic"].items()]
    fig, ax = plt.subplots(figsize=(9, 0.35 * len(rows) + 1.2))
    y = np.arange(len(rows))[::-1]
    colors = ["tab:blue"] * len(sc["closed_loop"]) + ["tab:gray"] * len(sc["closed_loop_synthetic"])
    ax.barh(y, [r["steps"] for _, r in rows], color=colors)
    ax.set_yticks(y, [name for name, _ in rows], fontsize=8)
    ax.set_xlabel(f"mean steps before a crash (episode: at most {study['config']['max_steps']})")
    ax.set_title("centering driver steering from each input (blue), or from true + synthetic error (gray)",
                 fontsize=10)
    ax.grid(alpha=0.3, axis="x")
    save_figure(fig, path)


def figure_crosstest(study: dict, path: Path) -> None:
    """Winners' mean return per arm (groups) and test input (bars), at the training and the higher noise."""
    plt = plots.pyplot()
    levels = study["crosstest"]["levels"]
    fig, axes = plt.subplots(1, len(levels), figsize=(7 * len(levels), 4.5), squeeze=False, sharey=True)
    for ax, (level, row) in zip(axes[0], levels.items()):
        arms = list(row["returns"])
        tests = list(dict.fromkeys(["none", "radar", "own"]))
        width = 0.8 / len(tests)
        for i, test in enumerate(tests):
            means, errs = [], []
            for arm in arms:
                vals = list(row["returns"][arm].get(arm if test == "own" else test, {}).values())
                ci = stats.mean_ci(vals) if vals else {"mean": float("nan"), "lo": float("nan")}
                means.append(ci["mean"])
                errs.append(ci["mean"] - ci["lo"] if math.isfinite(ci.get("lo", float("nan"))) else 0.0)
            label = {"none": "raw input", "radar": "per-radar PF input", "own": "the arm's own input"}[test]
            ax.bar(np.arange(len(arms)) + (i - (len(tests) - 1) / 2) * width, means, width, yerr=errs, capsize=2,
                   label=label)
        ax.set_xticks(range(len(arms)), [f"{a} winners" for a in arms], rotation=20)
        ax.set_title(f"{level} noise: {row['noise'][0]:g} deg / {row['noise'][1]:g} px")
        ax.grid(alpha=0.3, axis="y")
    axes[0, 0].set_ylabel("mean return over seeds (95 % interval)")
    axes[0, 0].legend(fontsize=8)
    save_figure(fig, path)


def figure_fitness(study: dict, path: Path) -> None:
    """Mean and best fitness per generation, mean over seeds with the 95 % interval, per arm."""
    plt = plots.pyplot()
    curves = study["neat"]["curves"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharex=True)
    for arm, by_seed in curves.items():
        for ax, key in zip(axes, ("mean", "best")):
            ys = np.array([c[key] for c in by_seed.values()], dtype=np.float64)
            x = np.arange(ys.shape[1])
            ci = [stats.mean_ci(col) for col in ys.T]
            (line,) = ax.plot(x, [c["mean"] for c in ci], label=f"{SOURCES[arm].label} ({ys.shape[0]} seeds)")
            if ys.shape[0] > 1:
                ax.fill_between(x, [c["lo"] for c in ci], [c["hi"] for c in ci], color=line.get_color(), alpha=0.15)
    for ax, name in zip(axes, ("mean fitness of the population", "best fitness")):
        ax.set_xlabel("generation")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    save_figure(fig, path)


def save_figure(fig, path: Path) -> None:
    plots.save_figure(fig, path)


def _f(x, digits: int = 0) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:,.{digits}f}"


def summary_markdown(study: dict) -> str:
    """The summary tables of ``study`` (what ``STUDY.md`` holds)."""
    cfg = study["config"]
    lines = ["# Per-radar filter and NEAT: measured", "",
             f"Noise {cfg['angle_noise']:g} deg / {cfg['distance_noise']:g} px; phases: turning (a net turn of "
             f"{10 * TURN_MIN} deg or more over the last {TURN_WINDOW} actions), approach (not turning, true front < "
             f"{cfg['wall_px']:g} px and closing), straight (the rest).", ""]

    def accuracy_table(title, acc):
        lines.extend([f"## Accuracy against the true radar: {title}", "",
                      "| source | " + " | ".join(f"RMSE {p}" for p in (*PHASES, "all")) +
                      " | bias share | bias per radar (-90 .. 90 deg) | error autocorr. (lag 1) | slope on truth |",
                      "|" + " --- |" * 9])
        for n, a in acc.items():
            ph, al = a["phase"], a["phase"]["all"]
            lines.append(f"| {n} | " + " | ".join(_f(ph[p]["rmse_mean"], 1) for p in (*PHASES, "all")) +
                         f" | {_f(al['bias_share'], 2)} | {' '.join(_f(b, 0) for b in al['bias'] or [])} | "
                         f"{' '.join(_f(c, 2) for c in al.get('autocorrelation') or [])} | "
                         f"{' '.join(_f(c, 2) for c in al.get('slope') or [])} |")
        lines.extend(["", "Bias (mean signed error, px) per radar -90 .. 90 deg, by phase:", "",
                      "| source | " + " | ".join(PHASES) + " |", "|" + " --- |" * (len(PHASES) + 1)])
        for n, a in acc.items():
            lines.append(f"| {n} | " + " | ".join(" ".join(_f(b, 0) for b in a["phase"][p]["bias"] or []) or "n/a"
                                                  for p in PHASES) + " |")
        first = next(iter(acc.values()))
        lines.extend(["", "Share of readings by phase: " + ", ".join(
            f"{p} {100 * first['phase_share'][p]:.0f} %" for p in PHASES) + ".", "",
            "RMSE by steps since the car was last in a bend (0 = in one):", "",
            "| source | " + " | ".join([*map(str, range(MAX_LAG)), f"{MAX_LAG}+"]) + " |",
            "|" + " --- |" * (MAX_LAG + 2)])
        for n, a in acc.items():
            lines.append(f"| {n} | " + " | ".join(_f(a["lag"][str(k)]["rmse_mean"], 1) for k in range(MAX_LAG + 1))
                         + " |")
        lines.append("")

    def inputs_table(title, inputs):
        lines.extend([f"## Net inputs (reading / {cfg['input_scale']:g}): {title}", "",
                      "| source | mean per radar | std per radar | at max range | above max | below 0 |",
                      "|" + " --- |" * 6])
        for n, s in inputs.items():
            lines.append(f"| {n} | {' '.join(_f(v, 2) for v in s['mean'])} | {' '.join(_f(v, 2) for v in s['std'])}"
                         f" | {' '.join(_f(100 * v, 0) for v in s['at_max'])} % | "
                         f"{' '.join(_f(100 * v, 0) for v in s['above_max'])} % | "
                         f"{' '.join(_f(100 * v, 0) for v in s['below_zero'])} % |")
        lines.append("")

    if "scripted" in study:
        sc = study["scripted"]
        accuracy_table(f"centering driver ({sc['cars']} cars, {sc['steps']} steps)", sc["accuracy"])
        inputs_table("centering driver", sc["inputs"])
        lines.extend(["## Closed loop: the centering driver steering from each source", "",
                      "| source | return (95 % CI) | crashed | steps |", "| --- | --- | --- | --- |"])
        rows = list(sc["closed_loop"].items()) + [(f"true radar + {n}" if n != "true" else "true radar", r)
                                                  for n, r in sc.get("closed_loop_synthetic", {}).items()]
        for n, r in rows:
            ci = r["return"]
            lines.append(f"| {n} | {_f(ci['mean'])} [{_f(ci['lo'])}, {_f(ci['hi'])}] | {100 * r['crashed']:.0f} % | "
                         f"{r['steps']:.0f} |")
        if "synthetic_scale" in sc:
            lines.extend(["", "Synthetic errors (rows 'true radar + ...') have the per-radar PF's own size on this "
                          f"drive: RMSE {' '.join(_f(v) for v in sc['synthetic_scale']['rmse'])} px, bias "
                          f"{' '.join(_f(v) for v in sc['synthetic_scale']['bias'])} px (radars -90 .. 90 deg)."])
        lines.append("")
    for arm, row in (study.get("winners") or {}).items():
        accuracy_table(f"{arm} winners' own drives ({row['winners']} winners x {row['episodes']} episodes, "
                       f"return {_f(row['return']['mean'])}, replay gap {row['online_gap']:.2g} px)", row["accuracy"])
    if study.get("winners"):
        inputs_table("each arm's own input on its winners' drives",
                     {arm: row["inputs"] for arm, row in study["winners"].items()})

    if "crosstest" in study:
        ct = study["crosstest"]
        for level, row in ct["levels"].items():
            lines.extend([f"## Winners re-tested ({level} noise {row['noise'][0]:g} deg / {row['noise'][1]:g} px, "
                          f"{ct['episodes']} episodes per winner)", "",
                          "| winners of | raw input | per-radar PF input | own input |", "| --- | --- | --- | --- |"])
            for arm, by_test in row["returns"].items():
                cells = [stats.mean_ci(list(by_test[t].values()))["mean"] if t in by_test else None
                         for t in ("none", "radar", arm)]
                lines.append(f"| {arm} | " + " | ".join(_f(c) for c in cells) + " |")
            lines.extend(["", "| paired by seed | difference | 95 % CI | p | d_z | verdict (first is higher) | seeds |",
                          "| --- | --- | --- | --- | --- | --- | --- |"])
            for name, dd in row["differences"].items():
                lines.append(_diff_row(name, dd))
            lines.append("")

    if "selection" in study:
        sel = study["selection"]
        lines.extend(["## Selection signal: one episode's fitness, evaluated twice with independent noise", "",
                      "| population | source | Pearson r | Spearman rho (95 % CI) | mean fitness | seeds |",
                      "| --- | --- | --- | --- | --- | --- |"])
        for which, title in (("initial", "initial (same genomes)"), ("final", "final, own source")):
            for n, r in sel[which].items():
                sp = r["spearman"]
                lines.append(f"| {title} | {n} | {_f(r['pearson']['mean'], 2)} | {_f(sp['mean'], 2)} "
                             f"[{_f(sp['lo'], 2)}, {_f(sp['hi'], 2)}] | {_f(r['mean']['mean'])} | {sp['n']} |")
        lines.extend(["", "| paired by seed | difference | 95 % CI | p | d_z | verdict (first is higher) | seeds |",
                      "| --- | --- | --- | --- | --- | --- | --- |"])
        for name, dd in sel["differences"].items():
            lines.append(_diff_row(name, dd, 2))
        lines.append("")

    if "neat" in study:
        nt = study["neat"]
        lines.extend([f"## NEAT ({cfg['generations']} generations, {cfg['episodes']} episode per genome)", "",
                      "| arm | " + " | ".join(NEAT_METRICS) + " |", "|" + " --- |" * (len(NEAT_METRICS) + 1)])
        for arm, by_metric in nt["arms"].items():
            cells = [f"{_f(m['mean'])} [{_f(m['lo'])}, {_f(m['hi'])}]" for m in (by_metric[k] for k in NEAT_METRICS)]
            lines.append(f"| {arm} (n={by_metric[next(iter(NEAT_METRICS))]['n']}) | " + " | ".join(cells) + " |")
        for ref in ("none", "radar"):
            lines.extend(["", f"Paired differences, arm - {ref} (verdict on \"the arm is higher\"):", "",
                          "| arm: metric | difference | 95 % CI | p | d_z | verdict | seeds |",
                          "| --- | --- | --- | --- | --- | --- | --- |"])
            for arm, by_metric in nt[f"against_{ref}"].items():
                for k, dd in by_metric.items():
                    lines.append(_diff_row(f"{arm}: {k}", dd))
        if nt["failed"]:
            lines.extend(["", f"Failed units: {', '.join(nt['failed'])}"])
    lines.extend(["", f"Command: `{study['command']}`", ""])
    return "\n".join(lines)


def _diff_row(name: str, d: dict, digits: int = 0) -> str:
    decide = f" (~{d['seeds_to_decide']} seeds to decide)" if d.get("seeds_to_decide") else ""
    return (f"| {name} | {_f(d['diff'], digits)} | [{_f(d['lo'], digits)}, {_f(d['hi'], digits)}] | {_f(d['p'], 4)} | "
            f"{_f(d['effect_size'], 2)} | {d['verdict']}{decide} | {len(d['seeds'])} |")


# ----------------------------------------------------------------------------------------------
# The command
# ----------------------------------------------------------------------------------------------
PARTS = ("scripted", "neat", "winners", "crosstest", "selection")


def build_parser() -> cli.OneLineParser:
    neat_cfg = configs.load("neat")
    p = cli.OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="directory of the study's files and its NEAT runs")
    p.add_argument("--seeds", type=cli.seed_int, nargs="+", default=None,
                   help="NEAT seeds (default 10..19; quick: 10 11)")
    p.add_argument("--arms", nargs="+", choices=sorted(SOURCES), default=None,
                   help=f"NEAT arms (default {' '.join(DEFAULT_ARMS)}; quick: none radar rw)")
    p.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS), help="what to (re)compute")
    p.add_argument("--workers", type=cli.non_negative_int, default=2,
                   help="Ray workers for the NEAT runs (0: in-process)")
    p.add_argument("--address", default=None, help="a Ray cluster (auto or ray://HOST:PORT) instead of a local Ray")
    p.add_argument("--generations", type=cli.positive_int, default=20)
    p.add_argument("--episodes-per-genome", type=cli.positive_int, default=1)
    p.add_argument("--angle-noise", type=cli.non_negative_float, default=20.0, help="deg, training noise")
    p.add_argument("--distance-noise", type=cli.non_negative_float, default=50.0, help="px, training noise")
    p.add_argument("--wall-px", type=cli.positive_float, default=150.0, help="approach phase: true front reading below")
    p.add_argument("--cars", type=cli.positive_int, default=64, help="centering-driver cars")
    p.add_argument("--steps", type=cli.positive_int, default=300, help="centering-driver steps")
    p.add_argument("--winner-episodes", type=cli.positive_int, default=4, help="drives per winner for accuracy")
    p.add_argument("--crosstest-episodes", type=cli.positive_int, default=20, help="re-test episodes per winner")
    p.add_argument("--quick", action="store_true", help="2 seeds, 3 arms, 3 generations, small drives: a smoke run")
    p.add_argument("--no-figures", action="store_true")
    p.set_defaults(retest=(float(neat_cfg["retest_angle_noise"]), float(neat_cfg["retest_distance_noise"])))
    return p


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == [UNIT_COMMAND] or (argv[:1] == ["--resume"] and len(argv) > 1
                                      and (Path(argv[1]) / SOURCE_FILE).is_file()):
        return neat_unit(argv)
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    out = cli.writable_dir(args.out, PROG)
    quick = args.quick
    seeds = args.seeds or ([10, 11] if quick else list(range(10, 20)))
    arms = args.arms or (["none", "radar", "rw"] if quick else list(DEFAULT_ARMS))
    cfg = {"angle_noise": args.angle_noise, "distance_noise": args.distance_noise, "wall_px": args.wall_px,
           "generations": 3 if quick else args.generations, "episodes": args.episodes_per_genome,
           "cars": 8 if quick else args.cars, "steps": 60 if quick else args.steps,
           "winner_episodes": 1 if quick else args.winner_episodes,
           "crosstest_episodes": 2 if quick else args.crosstest_episodes,
           "retest_angle_noise": args.retest[0], "retest_distance_noise": args.retest[1],
           "input_scale": float(configs.load("car")["radar"]["input_scale"]), "drive_seed": 1, "crosstest_seed": 7,
           "selection_seed": 11, "max_steps": int(configs.load("car")["car"]["max_steps"]),
           "seeds": seeds, "arms": arms}
    try:
        study = read_json(out / "study.json") if (out / "study.json").is_file() else {}
    except RunError as e:
        cli.fail(PROG, e)
    study |= {"config": cfg, "command": f"{PROG} {' '.join(argv)}"}
    sources = list(dict.fromkeys([*arms, *SOURCES]))
    units = neat_units(out, arms, seeds, cfg)
    if "scripted" in args.parts:
        study["scripted"] = part_scripted(cfg, sources)
        write_json(out / "study.json", finite(study))
    if "neat" in args.parts:
        results = run_units(units, workers=args.workers, address=args.address)
        study["neat"] = part_neat(units, results)
        write_json(out / "study.json", finite(study))
    if "winners" in args.parts:
        study["winners"] = part_winners(cfg, units, sources)
        write_json(out / "study.json", finite(study))
    if "crosstest" in args.parts:
        study["crosstest"] = part_crosstest(cfg, units)
        write_json(out / "study.json", finite(study))
    if "selection" in args.parts:
        study["selection"] = part_selection(cfg, units, sources)
        write_json(out / "study.json", finite(study))
    (out / "STUDY.md").write_text(summary_markdown(study))
    if not args.no_figures:
        figure_accuracy(study, out / "study_accuracy.png")
        figure_lag(study, out / "study_lag.png")
        figure_inputs(study, out / "study_inputs.png")
        if "scripted" in study:
            figure_closed_loop(study, out / "study_closed_loop.png")
        if "crosstest" in study:
            figure_crosstest(study, out / "study_crosstest.png")
        if study.get("neat", {}).get("curves"):
            figure_fitness(study, out / "study_fitness.png")
    print(f"study written to {out}/study.json, {out}/STUDY.md")
    return study


if __name__ == "__main__":
    main()

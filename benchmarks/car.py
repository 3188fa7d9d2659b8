"""Car env speed: aten ops per step and car-steps/s of :class:`envs.car.CarEnv`, against the previous step.

``python -m benchmarks.car`` prints, for the paper's noise (20 deg, 50 px) and the centring driver on the
noisy readings (crashed cars are reset):

* aten ops per ``env.step`` at B = 30 (the paper's population), counted with ``torch.profiler``: every op
  it records, nested ones included, and in brackets the ops called from Python; mean over ``--op-steps``
  steps. Targets: at most 300 for the env, at most 300 more with the per-radar particle filter
  (``ParticleFilterTransform``, 5 x 30 particles per car);
* car-steps/s at B = 1024 (targets: at least 500k without a filter, 250k with the per-radar filter), and at
  B = 30 and with the pose filter (MCL) for the record.

The baseline is the previous step, kept below (:class:`PreviousCarEnv`: the same results, bit for bit, the
way they were computed before: a ray cast that compacts the marching rays every jump, one op per quantity).
Previous and current envs alternate in one process, ``--pairs`` runs of ``--steps`` steps each; a ratio is
the median of the paired ratios, a rate the median of the runs. Times are this process's CPU time
(``time.process_time``): on a shared machine other jobs then count less than in wall time (shown too);
the load average is printed. A target missed prints the arithmetic of its ceiling.

Also printed: the tutorial's way (one car at a time, Python floats, a 1 px march per radar) as a reference.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

from envs.car import (
    FASTER,
    LEFT,
    NUM_ACTIONS,
    RIGHT,
    SLOWER,
    STATE_KEYS,
    CarEnv,
    action_index,
    centering_policy,
)
from envs.car_models import LocalWallDynamics, PoseFilterModel, RadarFilterModel, RayCastObservation
from envs.grid import read_state
from envs.tracks import _STEP_MARGIN, _cfg
from torchpf.models import wrap_angle
from torchpf.transforms import ParticleFilterTransform

NOISE = {"angle_noise": 20.0, "distance_noise": 50.0}
OPS_TARGET, PF_OPS_TARGET = 300, 300
RATE_TARGETS = {(1024, None): 500_000, (1024, "radar"): 250_000}


# ----------------------------------------------------------------------------------------------
# The previous step (the baseline): same results, computed the way they were before
# ----------------------------------------------------------------------------------------------
def previous_cast(track, x: Tensor, y: Tensor, angle: Tensor, max_length: float) -> Tensor:
    """Sphere tracing that drops finished rays after each of 10 jumps, then tests 32 lengths at a time."""
    x, y, angle = torch.broadcast_tensors(x, y, angle)
    shape = x.shape
    flat_field = track.field.reshape(-1)
    ox, oy, a = x.reshape(-1), y.reshape(-1), angle.reshape(-1)
    dx, dy = a.cos(), -a.sin()
    length = torch.zeros_like(ox)
    out = torch.empty_like(ox)
    ids = torch.arange(ox.numel(), device=ox.device)
    wp, hp = track.width + 1, track.height + 1

    def depth(lengths, ox, oy, dx, dy):
        ix = ((ox + lengths * dx).floor() + 1.0).clamp_(0, wp)
        iy = ((oy + lengths * dy).floor() + 1.0).clamp_(0, hp)
        return flat_field[(iy * (wp + 1) + ix).long()]

    for _ in range(10):
        d = depth(length, ox, oy, dx, dy)
        go = (d > 0) & (length < max_length)
        step = (d - _STEP_MARGIN).floor().clamp_min_(1.0)
        length = torch.where(go, (length + step).clamp_max_(max_length), length)
        n_go = int(go.sum())
        if n_go < 0.5 * go.numel():
            stop = ~go
            out[ids[stop]] = length[stop]
            ids, ox, oy, dx, dy, length = ids[go], ox[go], oy[go], dx[go], dy[go], length[go]
        if n_go == 0:
            break
    offsets = torch.arange(32, device=ox.device, dtype=ox.dtype)
    while ids.numel():
        cand = (length.unsqueeze(-1) + offsets).clamp_max_(max_length)
        hit = (depth(cand, ox[:, None], oy[:, None], dx[:, None], dy[:, None]) == 0) | (cand >= max_length)
        first = torch.where(hit.any(-1), hit.float().argmax(-1), hit.new_full(hit.shape[:1], -1, dtype=torch.long))
        done = first >= 0
        out[ids[done]] = cand[done, first[done]]
        keep = ~done
        ids, ox, oy, dx, dy = ids[keep], ox[keep], oy[keep], dx[keep], dy[keep]
        length = length[keep] + 32
    return out.reshape(shape)


class PreviousCarEnv(CarEnv):
    """:class:`CarEnv` with the previous step (the benchmark's baseline)."""

    def _previous_readings(self, x, y, h):
        if self.angle_noise > 0:
            a = h.unsqueeze(-1) + self.radar_angles
            a_noisy = a + math.radians(self.angle_noise) * torch.randn(a.shape, generator=self.generator)
            both = previous_cast(self.track, x.unsqueeze(-1), y.unsqueeze(-1), torch.cat([a, a_noisy], -1),
                                 self.max_length)
            true, noisy = both[..., :5], both[..., 5:]
        else:
            true = noisy = previous_cast(self.track, x.unsqueeze(-1), y.unsqueeze(-1),
                                         h.unsqueeze(-1) + self.radar_angles, self.max_length)
        if self.distance_noise > 0:
            noisy = noisy + self.distance_noise * torch.randn(noisy.shape, generator=self.generator)
        return noisy, true

    def _previous_output(self, x, y, h, v, progress, best, distance, checkpoints, steps):
        observation, true = self._previous_readings(x, y, h)
        laps = torch.div(progress, self.track.length, rounding_mode="floor").long()
        return TensorDict({
            "observation": observation, "true_radar": true, "pose": torch.stack([x, y, torch.rad2deg(h), v], -1),
            "speed": v.unsqueeze(-1), "progress": progress.unsqueeze(-1), "best_progress": best.unsqueeze(-1),
            "distance": distance, "checkpoints": checkpoints.unsqueeze(-1), "laps": laps.unsqueeze(-1),
            "episode_steps": steps}, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict=None, **kwargs):
        shape = self.batch_size

        def full(value, dtype=torch.float32, trailing=()):
            return torch.full((*shape, *trailing), value, dtype=dtype)

        heading = math.radians((self.start_heading + 180.0) % 360.0 - 180.0)
        out = self._previous_output(full(self.start[0]), full(self.start[1]), full(heading), full(self.start_speed),
                                    full(0.0), full(0.0), full(0.0, trailing=(1,)), full(0, torch.int64),
                                    full(0, torch.int64, (1,)))
        false = full(False, torch.bool, (1,))
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict):
        pose, progress, best, distance, checkpoints, steps = read_state(self, tensordict, STATE_KEYS)
        shape = self.batch_size
        a = action_index(tensordict.get("action"), len(shape)).reshape(shape)
        if bool(((a < 0) | (a >= NUM_ACTIONS)).any()):
            raise ValueError(f"actions must be indices in 0..{NUM_ACTIONS - 1}")
        x, y, heading_deg, v = pose.unbind(-1)
        turn = torch.where(a == LEFT, self.turn, torch.where(a == RIGHT, -self.turn, 0.0))
        dv = torch.where(a == SLOWER, -self.speed_step, torch.where(a == FASTER, self.speed_step, 0.0))
        h = wrap_angle(torch.deg2rad(heading_deg) + turn)
        v = (v + dv).clamp(self.min_speed, self.max_speed)
        x = x + v * h.cos()
        y = y - v * h.sin()
        crashed = self._crashed(x, y, h)
        length = self.track.length
        progress = progress[..., 0]
        arc = self.track.arc_at(x, y)
        ds = torch.remainder(arc - (self._start_arc + progress) + length / 2.0, length) - length / 2.0
        ds = torch.where(torch.isfinite(arc), ds, torch.zeros_like(ds))
        progress = progress + ds
        best = torch.maximum(best[..., 0], progress)
        spacing = self.track.checkpoint_spacing
        passed = (torch.floor((self._start_arc + best) / spacing) - math.floor(self._start_arc / spacing)).long()
        reward = ds + self.checkpoint_bonus * (passed - checkpoints[..., 0]).float()
        steps = steps + 1
        out = self._previous_output(x, y, h, v, progress, best, distance + v.unsqueeze(-1), passed, steps)
        terminated = crashed.unsqueeze(-1)
        truncated = (steps >= self.max_steps) & ~terminated
        out.update({"reward": reward.unsqueeze(-1), "terminated": terminated, "truncated": truncated,
                    "done": terminated | truncated})
        return out

    def state_space_model(self, kind: str = "radar"):
        return {"radar": PreviousRadarFilterModel, "pose": PreviousPoseFilterModel}[kind](self)


def _previous_car_control(self, tensordict) -> Tensor:
    a = action_index(tensordict.get("action"), tensordict.batch_dims)
    speed = tensordict.get("speed")[..., 0]
    a = a.reshape(speed.shape)
    turn = torch.where(a == LEFT, self.turn, torch.where(a == RIGHT, -self.turn, 0.0))
    dv = torch.where(a == SLOWER, -self.speed_step, torch.where(a == FASTER, self.speed_step, 0.0))
    v = (speed + dv).clamp(self.min_speed, self.max_speed)
    return torch.stack([turn.to(speed.dtype), v], -1)


class PreviousLocalWallDynamics(LocalWallDynamics):
    def covariance(self, control):
        turning = (control[..., 0:1] != 0).to(self.process_sigma.dtype)
        var = self.process_sigma.square()[:, None] + turning * self.turn_sigma.square()[:, None]
        return var.unsqueeze(-1)

    def _intersect(self, d, control, slope=False):
        alpha = self.angles.to(d.dtype)
        m = d.mean(-1)
        hx, hy = m * alpha.cos(), m * alpha.sin()
        tx = torch.stack([hx[..., 1] - hx[..., 0], hx[..., 1] - hx[..., 0], -alpha[2].sin().expand_as(hx[..., 2]),
                          hx[..., 4] - hx[..., 3], hx[..., 4] - hx[..., 3]], -1)
        ty = torch.stack([hy[..., 1] - hy[..., 0], hy[..., 1] - hy[..., 0], alpha[2].cos().expand_as(hy[..., 2]),
                          hy[..., 4] - hy[..., 3], hy[..., 4] - hy[..., 3]], -1)
        far = (m >= self.max_length - 1.0)
        pair_far = torch.stack([far[..., 0] | far[..., 1]] * 2 + [far[..., 2]] + [far[..., 3] | far[..., 4]] * 2, -1)
        degenerate = (tx.square() + ty.square() < 1.0) | pair_far
        tx = torch.where(degenerate, -alpha.sin(), tx)
        ty = torch.where(degenerate, alpha.cos(), ty)
        turn, v = control[..., 0:1], control[..., 1:2]
        ox, oy = v * turn.cos(), v * turn.sin()
        rx, ry = (alpha.unsqueeze(-1) + turn).cos(), (alpha.unsqueeze(-1) + turn).sin()
        px, py = d * alpha.cos().unsqueeze(-1), d * alpha.sin().unsqueeze(-1)
        tx, ty = tx.unsqueeze(-1), ty.unsqueeze(-1)
        den = rx * ty - ry * tx
        num = (px - ox) * ty - (py - oy) * tx
        ok = den.abs() > 1e-3 * (tx.square() + ty.square()).sqrt()
        safe_den = torch.where(ok, den, torch.ones_like(den))
        s = torch.where(ok, num / safe_den, torch.full_like(d, self.max_length))
        s = torch.where(s < 0, torch.full_like(s, self.max_length), s)
        return s.clamp(0.0, self.max_length), None


class PreviousRadarFilterModel(RadarFilterModel):
    car_control = _previous_car_control

    def __init__(self, env):
        super().__init__(env)
        dyn = self.dynamics
        self.dynamics = PreviousLocalWallDynamics(dyn.angles, dyn.max_length, dyn.process_sigma, dyn.turn_sigma)


class _PreviousRayCast(RayCastObservation):
    def predict(self, particles):
        a = particles[..., 2:3] + self.angles.to(particles.device, particles.dtype)
        return previous_cast(self.track, particles[..., 0:1], particles[..., 1:2], a, self.max_length)


class PreviousPoseFilterModel(PoseFilterModel):
    car_control = _previous_car_control

    def __init__(self, env):
        super().__init__(env)
        obs = self.observation
        self.observation = _PreviousRayCast(env, obs.sigma, obs.outlier)


# ----------------------------------------------------------------------------------------------
# Measurements
# ----------------------------------------------------------------------------------------------
def make(cls, batch: int, kind: str | None):
    env = cls(batch_size=[batch], seed=0, **NOISE)
    if kind is None:
        return env
    model = env.state_space_model(kind)
    return TransformedEnv(env, ParticleFilterTransform(model=model, num_particles=model.num_particles, seed=0))


def drive(env, td, steps: int):
    for _ in range(steps):
        td["action"] = centering_policy(td, "observation")
        _, td = env.step_and_maybe_reset(td)
    return td


def ops_per_step(env, steps: int) -> tuple[float, float]:
    """Mean aten ops per ``env.step`` (every op the profiler records; those called from Python)."""
    from torch.profiler import ProfilerActivity, profile

    td = drive(env, env.reset(), 3)
    nested = top = 0
    for _ in range(steps):
        td["action"] = centering_policy(td, "observation")
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            out = env.step(td)
        events = [e for e in prof.events() if e.name.startswith("aten::")]
        nested += len(events)
        top += sum(1 for e in events if e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::"))
        td = env.maybe_reset(step_mdp(out))
    return nested / steps, top / steps


def filter_ops(env, steps: int) -> tuple[float, float]:
    """Mean aten ops of the filter's step (``ParticleFilter.step``) inside the transform's step, and of the
    car's prediction (``LocalWallDynamics.sample``) inside that."""
    from torch.profiler import ProfilerActivity, profile

    def mean_ops(obj, name: str) -> float:
        real, counts = getattr(obj, name), []

        def counted(*args, **kwargs):
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                out = real(*args, **kwargs)
            counts.append(sum(1 for e in prof.events() if e.name.startswith("aten::")))
            return out

        setattr(obj, name, counted)  # an instance attribute over the method, for this run only
        try:
            drive(env, env.reset(), steps)
        finally:
            delattr(obj, name)
        return statistics.mean(counts)

    return mean_ops(env.transform.filter, "step"), mean_ops(env.transform.model.dynamics, "sample")


def timed(env, td, steps: int) -> tuple[float, float, object]:
    c0, w0 = time.process_time(), time.perf_counter()
    td = drive(env, td, steps)
    return time.process_time() - c0, time.perf_counter() - w0, td


def paired_rates(batch: int, kind: str | None, steps: int, pairs: int) -> dict:
    envs = [make(PreviousCarEnv, batch, kind), make(CarEnv, batch, kind)]
    tds = [drive(env, env.reset(), 2) for env in envs]
    cpu, wall = ([], []), ([], [])
    for _ in range(pairs):
        for i, env in enumerate(envs):
            c, w, tds[i] = timed(env, tds[i], steps)
            cpu[i].append(batch * steps / c)
            wall[i].append(batch * steps / w)
    return {"previous": statistics.median(cpu[0]), "now": statistics.median(cpu[1]),
            "ratio": statistics.median(n / p for p, n in zip(*cpu)),
            "wall_previous": statistics.median(wall[0]), "wall_now": statistics.median(wall[1])}


def cast_share(batch: int, steps: int) -> float:
    """CPU seconds per step of the ray cast alone (the car's 10 rays, its centre and corners) at ``batch``."""
    env = make(CarEnv, batch, None)
    td = drive(env, env.reset(), 2)
    track, real, spent = env.track, env.track.probe, []

    def probe(*args, **kwargs):
        t0 = time.process_time()
        out = real(*args, **kwargs)
        spent.append(time.process_time() - t0)
        return out

    track.probe = probe
    try:
        drive(env, td, steps)
    finally:
        del track.probe
    return statistics.median(spent)


def reference_rate(cars: int, steps: int) -> float:
    """The tutorial's loop: one car, Python floats, a 1 px ray march per radar per step."""
    cfg = _cfg()
    env = CarEnv(batch_size=[1])  # only for its track and numbers
    border = env.track.border.numpy()
    h, w = border.shape
    angles = [math.radians(a) for a in cfg["radar"]["angles_deg"]]
    max_len = int(cfg["radar"]["max_length"])
    car = cfg["car"]
    half_diag = car["size"] / 2 * math.sqrt(2)
    target = car["start_speed"]
    rng = __import__("random").Random(0)

    def off(px, py):
        return not (0 <= px < w and 0 <= py < h) or border[py, px]

    def radar(x, y, a):
        length = 0
        while length < max_len and not off(math.floor(x + length * math.cos(a)),
                                           math.floor(y - length * math.sin(a))):
            length += 1
        return length

    t0 = time.process_time()
    for _ in range(cars):
        x, y, hd, v = env.start[0], env.start[1], math.radians(env.start_heading), float(car["start_speed"])
        r = [radar(x, y, hd + a) for a in angles]
        for _ in range(steps):
            noisy = [d + rng.gauss(0.0, 25.0) for d in r]  # the noise the batched runs also draw
            left, right = r[3] + r[4], r[0] + r[1]
            if abs(left - right) < 0.15 * (left + right):
                act = FASTER if v <= target else SLOWER
            else:
                act = LEFT if left > right else RIGHT
            del noisy
            hd += math.radians(car["turn_deg"]) * (act == LEFT) - math.radians(car["turn_deg"]) * (act == RIGHT)
            v = min(max(v + car["speed_step"] * ((act == FASTER) - (act == SLOWER)), car["min_speed"]),
                    car["max_speed"])
            x, y = x + v * math.cos(hd), y - v * math.sin(hd)
            crashed = any(off(math.floor(x + half_diag * math.cos(hd + c)),
                              math.floor(y - half_diag * math.sin(hd + c)))
                          for c in (math.pi / 4, 3 * math.pi / 4, 5 * math.pi / 4, 7 * math.pi / 4))
            r = [radar(x, y, hd + a) for a in angles]
            if crashed:
                x, y, hd, v = env.start[0], env.start[1], math.radians(env.start_heading), float(car["start_speed"])
    return cars * steps / (time.process_time() - t0)


def verdict(ok: bool) -> str:
    return "met" if ok else "NOT MET"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20, help="steps per timed run")
    ap.add_argument("--pairs", type=int, default=5, help="alternating previous/current runs per row")
    ap.add_argument("--op-steps", type=int, default=20, help="steps the op counts average over")
    ap.add_argument("--ref-cars", type=int, default=1)
    ap.add_argument("--ref-steps", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on a shared 2-core machine 2 threads oversubscribe)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), load average "
          f"{' '.join(f'{v:.1f}' for v in os.getloadavg())}; noise {NOISE['angle_noise']:g} deg, "
          f"{NOISE['distance_noise']:g} px; track building ...", flush=True)
    t0 = time.perf_counter()
    CarEnv(batch_size=[1])
    print(f"default track built in {time.perf_counter() - t0:.1f} s")

    print(f"\naten ops per env.step at B=30 (all recorded by torch.profiler; called from Python in brackets), "
          f"mean of {args.op_steps} steps")
    counts = {}
    for kind in (None, "radar"):
        for name, cls in (("previous", PreviousCarEnv), ("now", CarEnv)):
            counts[name, kind] = ops_per_step(make(cls, 30, kind), args.op_steps)
    env_ops, pf_ops = counts["now", None], counts["now", "radar"]
    print(f"  CarEnv             previous {counts['previous', None][0]:6.0f} ({counts['previous', None][1]:4.0f})   "
          f"now {env_ops[0]:5.0f} ({env_ops[1]:3.0f})   target <= {OPS_TARGET}: {verdict(env_ops[0] <= OPS_TARGET)}")
    extra_prev = [p - q for p, q in zip(counts["previous", "radar"], counts["previous", None])]
    extra, extra_top = pf_ops[0] - env_ops[0], pf_ops[1] - env_ops[1]
    print(f"  + per-radar PF     previous {extra_prev[0]:+6.0f} ({extra_prev[1]:+4.0f})   now {extra:+5.0f} "
          f"({extra_top:+3.0f})   target <= +{PF_OPS_TARGET}: {verdict(extra <= PF_OPS_TARGET)}")
    if extra > PF_OPS_TARGET:
        step_ops, dynamics_ops = filter_ops(make(CarEnv, 30, "radar"), args.op_steps)
        core = step_ops - dynamics_ops
        print(f"    ceiling: {core:.0f} of them are the filter's own step (torchpf ParticleFilter.step less the car's "
              f"prediction, {dynamics_ops:.0f}), {extra - step_ops:.0f} the transform and the car's control, "
              f"measurement and output hooks: with the filter's step as it is the floor is {core:.0f} + the car's "
              f"{extra - core:.0f}")

    print(f"\ncar-steps/s (CPU time; wall in brackets), median of {args.pairs} alternating runs of {args.steps} steps")
    rows = [(1024, None), (1024, "radar"), (30, None), (30, "radar"), (30, "pose")]
    for batch, kind in rows:
        r = paired_rates(batch, kind, args.steps if batch > 30 or kind != "pose" else max(1, args.steps // 2),
                         args.pairs)
        label = {None: "no filter", "radar": "per-radar PF 5x30", "pose": "pose PF (MCL)"}[kind]
        line = (f"  B={batch:5d} {label:18s} previous {r['previous']:10,.0f} ({r['wall_previous']:9,.0f})   "
                f"now {r['now']:10,.0f} ({r['wall_now']:9,.0f})   x{r['ratio']:.2f}")
        target = RATE_TARGETS.get((batch, kind))
        if target is not None:
            line += f"   target >= {target:,}: {verdict(r['now'] >= target)}"
        print(line, flush=True)
        if target is not None and r["now"] < target:
            per_step = batch / r["now"]
            cast = cast_share(batch, args.steps)
            print(f"    ceiling: a step takes {per_step * 1e3:.2f} ms of CPU, {cast * 1e3:.2f} ms of it the ray cast "
                  f"({batch * 10} rays, {batch * 5} footprint points); the cast alone allows "
                  f"{batch / cast:,.0f} car-steps/s, {target:,} needs {batch / target * 1e3:.2f} ms per step")

    ref = reference_rate(args.ref_cars, args.ref_steps)
    print(f"\nreference (tutorial's way, 1 car at a time, Python 1 px march): {ref:,.0f} car-steps/s")


if __name__ == "__main__":
    main()

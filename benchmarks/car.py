"""Car env speed (SPEC.md "envs/car", issue 5): batched car-steps/s against the tutorial's way.

``python -m benchmarks.car`` prints car-steps per second of :class:`envs.car.CarEnv` at B = 30 and
B = 1024, without a filter, with the paper's per-radar filters (5 x 30 particles per car, through
``ParticleFilterTransform``) and with the pose filter (MCL, at B = 30), next to a reference written
the tutorial's way: one car at a time, Python floats for the physics and a pure-Python
pixel-by-pixel ray march on the same raster. Every run drives the same scripted controller
(:func:`envs.car.centering_policy` logic) on the default track; crashed cars are reset.
The ratio is per car-step (target >= 100x at B = 1024). Timings on a shared machine are noisy.

Options: ``--steps`` (batched steps per run), ``--ref-cars``, ``--ref-steps``, ``--threads``.
"""

from __future__ import annotations

import argparse
import math
import time

import torch
from torchrl.envs import TransformedEnv

from envs.car import FASTER, LEFT, RIGHT, SLOWER, CarEnv, centering_policy
from envs.tracks import _cfg
from torchpf.transforms import ParticleFilterTransform


def batched_rate(batch: int, steps: int, kind: str | None) -> float:
    env = CarEnv(batch_size=[batch], angle_noise=10.0, distance_noise=25.0)
    if kind is not None:
        model = env.state_space_model(kind)
        env = TransformedEnv(env, ParticleFilterTransform(model=model, num_particles=model.num_particles, seed=0))
    env.set_seed(0)
    td = env.reset()
    key = "true_radar"
    for _ in range(3):  # warm-up
        td["action"] = centering_policy(td, key)
        _, td = env.step_and_maybe_reset(td)
    t0 = time.perf_counter()
    for _ in range(steps):
        td["action"] = centering_policy(td, key)
        _, td = env.step_and_maybe_reset(td)
    return batch * steps / (time.perf_counter() - t0)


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

    t0 = time.perf_counter()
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
    return cars * steps / (time.perf_counter() - t0)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--ref-cars", type=int, default=3)
    ap.add_argument("--ref-steps", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on a shared 2-core machine 2 threads oversubscribe)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; track building ...", flush=True)
    t0 = time.perf_counter()
    CarEnv(batch_size=[1])
    print(f"default track built in {time.perf_counter() - t0:.1f} s")
    ref = reference_rate(args.ref_cars, args.ref_steps)
    print(f"reference (tutorial's way, 1 car at a time, Python 1 px march): {ref:,.0f} car-steps/s")
    rows = [(30, None), (1024, None), (30, "radar"), (1024, "radar"), (30, "pose")]
    for batch, kind in rows:
        rate = batched_rate(batch, args.steps, kind)
        label = {None: "no filter", "radar": "per-radar PF 5x30", "pose": "pose PF (MCL)"}[kind]
        print(f"B={batch:5d} {label:18s} {rate:12,.0f} car-steps/s   x{rate / ref:8.1f} vs reference", flush=True)


if __name__ == "__main__":
    main()

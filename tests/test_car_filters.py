"""The car's filters by their numbers: the turn-aware per-radar prediction (envs.car_models.LocalWallDynamics through
RadarFilterModel) against readings computed by hand from straight-wall geometry, and the RMSE of the per-radar
particle and Kalman filters and of the pose filter against the raw readings, with stated margins on fixed seeds.

Geometry in the car's frame: x ahead, y to the left; the radars look at -90, -45, 0, 45, 90 deg (negative: right).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from envs.car import FASTER, LEFT, RIGHT, SLOWER, CarEnv, centering_policy
from envs.tracks import Track
from torchpf import KalmanFilter, ParticleFilter

ANGLES = [-90.0, -45.0, 0.0, 45.0, 90.0]
MAX = 300.0  # the radars' range (configs/car.yaml)


def ray_to_walls(origin, heading_deg, walls, max_length=MAX):
    """The 5 readings from ``origin`` (x, y) at ``heading_deg``: per ray the distance to the nearest wall ahead
    of it, ``max_length`` if none is within range. ``walls``: ``("y", c)`` is the line y = c, ``("x", c)`` x = c."""
    out = []
    for alpha in ANGLES:
        theta = math.radians(heading_deg + alpha)
        d, hits = (math.cos(theta), math.sin(theta)), [max_length]
        for axis, c in walls:
            k = 0 if axis == "x" else 1
            if abs(d[k]) > 1e-12 and (c - origin[k]) / d[k] > 0:
                hits.append((c - origin[k]) / d[k])
        out.append(min(hits))
    return out


@functools.cache
def room(width=700, height=220, start=(400.0, 110.0)) -> Track:
    """A walled rectangle: the car starts 100 px from each side wall, 290 px from the end wall, heading at it."""
    y, x = np.mgrid[0:height, 0:width]
    border = (x < 10) | (x >= width - 10) | (y < 10) | (y >= height - 10)
    pts = [(30, 30), (width - 30, 30), (width - 30, height - 30), (30, height - 30)]
    return Track(border, pts, start, 0.0, name="room")


def predict(readings, action, speed=20.0, particles=4):
    """The radar model's predicted readings ``[5]`` after ``action`` from ``readings`` (the state of every
    particle of the 5 filters), through the model's own control (turn, new speed) and dynamics; the particle
    and Kalman (mean) paths must agree."""
    model = CarEnv(track=room()).state_space_model("radar")  # the prediction reads no map
    td = TensorDict({"action": torch.tensor([action]), "speed": torch.tensor([[speed]])}, batch_size=[1])
    control = model.control(td).double()                                       # [1, 5, 2]
    means = torch.tensor(readings, dtype=torch.float64).reshape(1, 5, 1)
    cloud = model.dynamics.mean(means.unsqueeze(-2).expand(1, 5, particles, 1), control)
    kalman = model.dynamics.mean(means, control)
    torch.testing.assert_close(cloud, kalman.unsqueeze(-2).expand_as(cloud), rtol=0, atol=1e-9)
    return kalman.reshape(5).tolist(), control[0, 0].tolist()


# A dead-end corridor: walls 60 px to the left, 80 px to the right, 200 px ahead (every ray hits one).
CORRIDOR = [("y", 60.0), ("y", -80.0), ("x", 200.0)]


def test_driving_straight_at_a_flat_wall_end_of_a_corridor():
    before = ray_to_walls((0.0, 0.0), 0.0, CORRIDOR)
    assert before == pytest.approx([80.0, 80 * math.sqrt(2), 200.0, 60 * math.sqrt(2), 60.0])
    # FASTER: 22 px straight ahead; the side walls slide by, the end wall comes 22 px closer
    got, (turn, v) = predict(before, FASTER)
    assert (turn, v) == (0.0, 22.0)
    after = ray_to_walls((22.0, 0.0), 0.0, CORRIDOR)
    assert after[2] == pytest.approx(178.0) and after[0] == pytest.approx(80.0)
    assert got == pytest.approx(after, abs=1e-3)
    got, (_, v) = predict(before, SLOWER)
    assert v == 18.0 and got == pytest.approx(ray_to_walls((18.0, 0.0), 0.0, CORRIDOR), abs=1e-3)


def test_driving_straight_at_a_lone_flat_wall():
    # Only a wall 200 px ahead: the side rays see nothing (max range) and keep seeing nothing, the front ray
    # comes 20 px closer. (The diagonals, whose pair has no wall to span, take a wall facing them: an
    # approximation that the end wall's orientation does not satisfy, so they are not compared here.)
    wall = [("x", 200.0)]
    before = ray_to_walls((0.0, 0.0), 0.0, wall)
    assert before == pytest.approx([MAX, 200 * math.sqrt(2), 200.0, 200 * math.sqrt(2), MAX])
    got, (turn, v) = predict(before, FASTER, speed=18.0)
    assert (turn, v) == (0.0, 20.0)
    after = ray_to_walls((20.0, 0.0), 0.0, wall)
    assert [got[i] for i in (0, 2, 4)] == pytest.approx([after[i] for i in (0, 2, 4)], abs=1e-3)
    assert got[2] == pytest.approx(180.0, abs=1e-3)


@pytest.mark.parametrize("action, turn_deg", [(LEFT, 10.0), (RIGHT, -10.0)], ids=["left", "right"])
def test_turning_ten_degrees_between_straight_walls(action, turn_deg):
    # Turn, then move 20 px along the new heading; each ray is intersected with the wall its pair spans
    # (right: -90/-45, left: 45/90) or, for the front ray, with the wall facing it.
    before = ray_to_walls((0.0, 0.0), 0.0, CORRIDOR)
    got, (turn, v) = predict(before, action)
    assert turn == pytest.approx(math.radians(turn_deg), abs=1e-7) and v == 20.0
    t = math.radians(turn_deg)
    origin = (20.0 * math.cos(t), 20.0 * math.sin(t))
    after = ray_to_walls(origin, turn_deg, CORRIDOR)
    # by hand: the side walls at y = 60 and y = -80 seen from the new origin along the turned rays
    oy = origin[1]
    by_hand = [(80 + oy) / math.sin(math.radians(90 - turn_deg)), (80 + oy) / math.sin(math.radians(45 - turn_deg)),
               (200 - origin[0]) / math.cos(t), (60 - oy) / math.sin(math.radians(45 + turn_deg)),
               (60 - oy) / math.sin(math.radians(90 + turn_deg))]
    assert after == pytest.approx(by_hand, rel=1e-12)
    assert got == pytest.approx(after, abs=1e-3)
    # a turn moves the side and diagonal readings by several px: the straight-line prediction would miss
    straight, _ = predict(before, FASTER, speed=18.0)
    assert max(abs(a - b) for a, b in zip(straight, after)) > 5.0


@pytest.mark.parametrize("action", [LEFT, RIGHT, FASTER], ids=["left", "right", "straight"])
def test_prediction_matches_the_env_in_a_walled_room(action):
    # The same geometry through the env's own physics and ray casting (whole-pixel readings): from the start,
    # 100 px from each side wall and 290 px from the end wall, one step of each kind.
    env = CarEnv(batch_size=[1], track=room())
    td = env.reset()
    before = td["true_radar"][0].tolist()
    assert before == pytest.approx([100.0, 100 * math.sqrt(2), 290.0, 100 * math.sqrt(2), 100.0], abs=1.5)
    nxt = env.step(td.set("action", torch.tensor([action])))["next"]
    got, _ = predict(before, action)
    assert got == pytest.approx(nxt["true_radar"][0].tolist(), abs=1.5)


# ---- RMSE against the raw readings ---------------------------------------------------------------
def rmse(kind, filt, track="default", angle_noise=10.0, distance_noise=25.0, cars=16, steps=100, seed=0,
         policy=None):
    """``(raw, filtered)`` RMSE (px, every radar) and ``(raw, filtered)`` of the front radar alone, against
    ``true_radar``, of the env's readings and of ``filt`` ("pf" or "kf") on ``env.state_space_model(kind)``."""
    env = CarEnv(batch_size=[cars], track=track, angle_noise=angle_noise, distance_noise=distance_noise, seed=seed)
    model = env.state_space_model(kind)
    gen = {} if filt == "kf" else {"generator": torch.Generator().manual_seed(seed)}
    f = KalmanFilter(model) if filt == "kf" else ParticleFilter(model, num_particles=model.num_particles)
    td = env.reset()
    state = f.init((cars, *model.batch_shape), observation=model.measurement(td), **gen)
    raw, est = [], []
    for t in range(steps):
        td["action"] = centering_policy(td) if policy is None else policy(t, cars)
        nxt = env.step(td)["next"]
        assert not nxt["done"].any()
        state = f.step(state, model.measurement(nxt), model.control(td), **gen)
        est.append(model.output(f.estimate(state)) - nxt["true_radar"])
        raw.append(nxt["observation"] - nxt["true_radar"])
        td = nxt
    raw, est = torch.stack(raw), torch.stack(est)

    def r(x):
        return x.pow(2).mean().sqrt().item()

    return (r(raw), r(est)), (r(raw[..., 2]), r(est[..., 2]))


# Margins: the measured ratio (seed 0) plus headroom for another platform's round-off; see each case.
@pytest.mark.parametrize("kind, filt, cars, steps, margin", [
    ("radar", "pf", 16, 100, 0.82),   # measured 0.765 (seeds 0-2: 0.748-0.768)
    ("radar", "kf", 16, 100, 0.80),   # measured 0.739 (0.724-0.739)
    ("pose", "pf", 4, 60, 0.50),      # measured 0.409 (0.359-0.409)
])
def test_car_filters_beat_raw_readings_by_a_margin_on_the_default_track(kind, filt, cars, steps, margin):
    (raw, filtered), _ = rmse(kind, filt, cars=cars, steps=steps)
    assert filtered <= margin * raw, (raw, filtered, filtered / raw)


def _straight(t, cars):
    return torch.full((cars,), FASTER if t % 2 == 0 else SLOWER)  # 22, 20, 22, ... px per step, no turn


@pytest.mark.parametrize("filt", ["pf", "kf"])
def test_per_radar_filters_follow_the_motion_driving_at_a_wall(filt):
    # 11 steps from 290 px to 58 px of the end wall: the front reading falls 20-22 px a step. A filter without
    # the motion model lags it (front RMSE ~1.6-2.3 x raw); with it the front ray is measured at 0.55 (PF) and
    # 0.53 (KF) x raw, every radar together at 0.60 and 0.58.
    (raw, filtered), (raw_front, front) = rmse("radar", filt, track=room(), angle_noise=0.0, steps=11,
                                               policy=_straight)
    assert front <= 0.7 * raw_front, (raw_front, front, front / raw_front)
    assert filtered <= 0.7 * raw, (raw, filtered, filtered / raw)


# ---- exact readings and collapses ------------------------------------------------------------------
def per_radar_rmse(angle_noise, distance_noise, cars=16, steps=150, seed=0) -> torch.Tensor:
    """The per-radar particle filter's RMSE ``[5]`` (px) against ``true_radar`` on the centering driver's drive."""
    env = CarEnv(batch_size=[cars], angle_noise=angle_noise, distance_noise=distance_noise, seed=seed)
    model = env.state_space_model("radar")
    gen = torch.Generator().manual_seed(seed)
    f = ParticleFilter(model, num_particles=model.num_particles)
    td = env.reset()
    state = f.init((cars, 5), observation=model.measurement(td), generator=gen)
    alive, errors = torch.ones(cars, dtype=torch.bool), []
    for _ in range(steps):
        td["action"] = centering_policy(td)
        nxt = env.step(td)["next"]
        state = f.step(state, model.measurement(nxt), model.control(td), generator=gen)
        errors.append((model.output(f.estimate(state)) - nxt["true_radar"])[alive])
        alive &= ~nxt["done"][..., 0]
        td = nxt
    return torch.cat(errors).square().mean(0).sqrt()


def test_per_radar_filter_returns_exact_readings_on_every_radar():
    # measured [0.51, 0.44, 0.44, 0.44, 0.49] px (16 cars, 150 steps); the bootstrap filter's was [0.5, 28, 8, 30, 1]
    assert (per_radar_rmse(0.0, 0.0) < 2.0).all()


def test_per_radar_filter_keeps_a_finite_reading_its_prediction_misses_by_far():
    env = CarEnv(batch_size=[2], seed=0)
    model = env.state_space_model("radar")
    f = ParticleFilter(model, num_particles=model.num_particles)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    state = f.init((2, 5), observation=model.measurement(td), generator=gen)
    td["action"] = torch.tensor([FASTER, FASTER])
    reading = td["observation"].clone()
    reading[0] = torch.tensor([250.0, 5.0, 290.0, 10.0, 280.0])  # every radar hundreds of px off its prediction
    state = f.step(state, reading.unsqueeze(-1), model.control(td), generator=gen)
    assert (model.output(f.estimate(state))[0] - reading[0]).abs().max() < 5.0

"""Tests of envs.car: physics, radars, checkpoints, partial resets, specs, and the radar/pose filters."""

from __future__ import annotations

import math

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from envs.car import FASTER, LEFT, RIGHT, SLOWER, CarEnv, CenteringPolicy, centering_policy, plot_track
from envs.tracks import Track
from tests.test_tracks import box_track
from torchpf import ParticleFilter
from torchpf.transforms import ParticleFilterTransform


def drive(env, actions):
    td = env.reset()
    outs = []
    for a in actions:
        td["action"] = torch.full((env.num_cars,), a, dtype=torch.long)
        td = env.step(td)["next"]
        outs.append(td)
    return outs


def test_specs_default_track():
    env = CarEnv(batch_size=[3], angle_noise=5.0, distance_noise=10.0)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape == (3, 5) and td["observation"].dtype == torch.float32
    assert td["pose"][0].tolist() == [830.0, 920.0, 0.0, 20.0]


def test_straight_into_wall_crashes_on_the_right_step():
    # box walls at x = 190; car corners reach x + 20; x_t = 55 + 20 t -> first corner on x >= 190 at t = 6
    env = CarEnv(batch_size=[2], track=box_track(start=(55.0, 60.0)), max_speed=20)
    outs = drive(env, [FASTER] * 8)
    done = [bool(o["terminated"].all()) for o in outs[:6]]
    assert done == [False] * 5 + [True]
    assert outs[5]["pose"][0, 0].item() == pytest.approx(175.0)


def test_turning_and_speed_limits():
    track = Track(_box(1200), [(100, 100), (1100, 100), (1100, 1100), (100, 1100)], (300.0, 600.0))
    env = CarEnv(batch_size=[1], track=track)
    outs = drive(env, [LEFT] * 3 + [RIGHT] * 6)
    headings = [o["pose"][0, 2].item() for o in outs]
    assert headings[2] == pytest.approx(30.0, abs=1e-4) and headings[-1] == pytest.approx(-30.0, abs=1e-4)
    outs = drive(env, [SLOWER] * 6 + [FASTER] * 16)
    speeds = [o["speed"].item() for o in outs]
    assert speeds[:6] == [18, 16, 14, 12, 12, 12]
    assert max(speeds) == env.max_speed == speeds[-1]
    assert speeds[6:20] == [14 + 2 * i for i in range(14)]


def _box(n):
    b = torch.zeros(n, n, dtype=torch.bool)
    b[:10], b[-10:], b[:, :10], b[:, -10:] = True, True, True, True
    return b


def test_action_formats_agree():
    env = CarEnv(batch_size=[4])
    a = torch.tensor([LEFT, RIGHT, SLOWER, FASTER])
    poses = []
    for act in (a, a.unsqueeze(-1), torch.nn.functional.one_hot(a, 4)):
        td = env.reset()
        td["action"] = act
        poses.append(env.step(td)["next", "pose"])
    assert torch.equal(poses[0], poses[1]) and torch.equal(poses[0], poses[2])
    td = env.reset()
    td["action"] = torch.tensor([0, 1, 2, 7])
    with pytest.raises(ValueError, match="0..3"):
        env.step(td)


def test_checkpoints_and_return_over_a_lap():
    env = CarEnv(batch_size=[2])
    td = env.reset()
    total = torch.zeros(2)
    for _ in range(300):
        td["action"] = centering_policy(td)
        out = env.step(td)
        total += out["next", "reward"].squeeze(-1)
        td = out["next"]
        assert not td["done"].any()
    k = len(env.track.checkpoints)
    assert (td["progress"] > env.track.length).all()
    assert (td["laps"] == 1).all()
    assert (td["checkpoints"] >= k).all()
    expected = td["progress"].squeeze(-1) + env.checkpoint_bonus * td["checkpoints"].squeeze(-1)
    assert torch.allclose(total, expected, rtol=1e-4)


def test_partial_reset_leaves_other_cars_untouched():
    env, ref = CarEnv(batch_size=[4], distance_noise=5.0), CarEnv(batch_size=[4], distance_noise=5.0)
    before = drive(env, [LEFT, FASTER, RIGHT])[-1]
    drive(ref, [LEFT, FASTER, RIGHT])
    mask = torch.tensor([[True], [False], [True], [False]])
    after = env.reset(before.clone().set("_reset", mask))
    for key in ("pose", "progress", "distance", "true_radar"):
        assert torch.equal(after[key][1::2], before[key][1::2]), key
    assert after["pose"][0].tolist() == [830.0, 920.0, 0.0, 20.0]
    assert after["distance"][::2].eq(0).all()
    # the cars that did not reset carry on exactly as in an env that never reset
    after["action"] = torch.full((4,), FASTER)
    got = env.step(after)["next"]
    want = ref.step(before.clone().set("action", torch.full((4,), FASTER)))["next"]
    for key in ("pose", "progress", "distance", "checkpoints"):
        assert torch.equal(got[key][1::2], want[key][1::2]), key


def test_seeded_rollouts_are_deterministic():
    env = CarEnv(batch_size=[3], angle_noise=10.0, distance_noise=25.0)
    runs = []
    for _ in range(2):
        env.set_seed(7)
        # a fixed policy: rollout's random actions come from the global RNG, not the env's generator
        td = env.rollout(10, policy=CenteringPolicy(), break_when_any_done=False)
        runs.append(td["next", "observation"])
    assert torch.equal(runs[0], runs[1])


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="batch_size"):
        CarEnv(batch_size=[2, 3])
    with pytest.raises(ValueError, match="angle_noise"):
        CarEnv(batch_size=[1], angle_noise=-1)
    with pytest.raises(ValueError, match="distance_noise"):
        CarEnv(batch_size=[1], distance_noise="x")
    with pytest.raises(ValueError, match="track"):
        CarEnv(batch_size=[1], track="nope")
    with pytest.raises(ValueError, match="off the road"):
        CarEnv(batch_size=[1], start=(5.0, 5.0))
    with pytest.raises(ValueError, match="footprint"):
        CarEnv(batch_size=[1], track=box_track(start=(15.0, 60.0)))
    with pytest.raises(ValueError, match="max_steps"):
        CarEnv(batch_size=[1], max_steps=0)
    with pytest.raises(ValueError, match="kind"):
        CarEnv(batch_size=[1]).state_space_model("foo")


def filter_rmse(angle_noise, distance_noise, kind, cars=16, steps=100, seed=0):
    """RMSE (px) vs true_radar of the raw readings and of a filter driven by the env's outputs."""
    env = CarEnv(batch_size=[cars], angle_noise=angle_noise, distance_noise=distance_noise)
    env.set_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = env.state_space_model(kind)
    pf = ParticleFilter(model, num_particles=model.num_particles)
    td = env.reset()
    state = pf.init((cars, *model.batch_shape), observation=model.measurement(td), generator=gen)
    raw, est = [], []
    for _ in range(steps):
        td["action"] = centering_policy(td)
        nxt = env.step(td)["next"]
        state = pf.step(state, model.measurement(nxt), model.control(td), generator=gen)
        est.append(model.output(pf.estimate(state)) - nxt["true_radar"])
        raw.append(nxt["observation"] - nxt["true_radar"])
        assert not nxt["done"].any()
        td = nxt
    return torch.stack(raw).pow(2).mean().sqrt().item(), torch.stack(est).pow(2).mean().sqrt().item()


@pytest.mark.parametrize("angle_noise,kind,cars,steps", [(0.0, "radar", 16, 100), (10.0, "radar", 16, 100),
                                                       (10.0, "pose", 4, 60)])
def test_filters_lower_radar_rmse(angle_noise, kind, cars, steps):
    raw, filtered = filter_rmse(angle_noise, 25.0, kind, cars=cars, steps=steps)
    assert filtered < raw, (raw, filtered)


def test_transform_on_car_env_lowers_rmse():
    env = TransformedEnv(CarEnv(batch_size=[8], angle_noise=10.0, distance_noise=25.0),
                         ParticleFilterTransform(num_particles=30, seed=0))
    check_env_specs(env)
    env.set_seed(0)
    td = env.rollout(80, policy=CenteringPolicy(), break_when_any_done=False)
    nxt = td["next"]
    raw = (nxt["measurement"] - nxt["true_radar"]).pow(2).mean().sqrt()
    est = (nxt["observation"] - nxt["true_radar"]).pow(2).mean().sqrt()
    assert est < raw
    assert nxt["pf", "ess"].shape == (8, 80, 5)


def test_plot_track(tmp_path):
    env = CarEnv(batch_size=[2])
    td = env.rollout(20, policy=CenteringPolicy())
    path = plot_track(env.track, td["next", "pose"], tmp_path / "track.png")
    assert path.is_file() and path.stat().st_size > 1000
    assert math.isfinite(env.track.length)

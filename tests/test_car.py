"""Tests of envs.car: physics, radars, checkpoints, partial resets, specs in any batch shape, state in the
tensordict, and the radar/pose filters (particle and per-radar Kalman)."""

from __future__ import annotations

import doctest
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

import envs.car
from envs.car import (
    FASTER,
    LEFT,
    RIGHT,
    SLOWER,
    STATE_KEYS,
    CarEnv,
    CenteringPolicy,
    centering_policy,
    plot_track,
)
from envs.car_models import LocalWallDynamics
from envs.tracks import Track
from tests.test_tracks import box_track
from torchpf import KalmanFilter, KalmanFilterTransform, ParticleFilter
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


@pytest.mark.parametrize("batch, shape", [([], ()), (4, (4,)), ([2, 3], (2, 3))])
def test_any_batch_size(batch, shape):
    env = CarEnv(batch_size=batch, angle_noise=5.0, distance_noise=10.0, seed=0)
    assert env.batch_size == shape and env.observation_spec["observation"].shape == (*shape, 5)
    assert set(env.state_spec.keys()) == set(STATE_KEYS)
    check_env_specs(env)
    check_env_specs(env, break_when_any_done="both")
    td = env.rollout(30, policy=CenteringPolicy(), break_when_any_done=False)
    assert td["next", "pose"].shape == (*shape, 30, 4) and td["next", "episode_steps"][..., -1, 0].eq(30).all()
    assert CarEnv().batch_size == ()  # unbatched by default, as TorchRL's envs


def test_step_continues_from_the_state_in_the_tensordict():
    env = CarEnv(batch_size=[2], angle_noise=5.0, distance_noise=10.0, seed=1)
    td = env.rollout(40, policy=CenteringPolicy(), break_when_any_done=False)[..., -1]["next"].clone()
    td["action"] = torch.tensor([LEFT, FASTER])
    gen = env.generator.get_state()
    first = env.step(td.clone())["next"]
    env.rollout(5)  # the env object moves on; the state in td does not
    env.generator.set_state(gen)
    again = env.step(td.clone())["next"]
    for key in (*STATE_KEYS, "observation", "reward", "laps"):
        assert torch.equal(first[key], again[key]), key
    assert torch.equal(first["episode_steps"], td["episode_steps"] + 1)
    # the step moved the cars from the pose in td: turn (car 0 left), speed up (car 1), then move
    x, y, h, v = td["pose"].unbind(-1)
    h = torch.deg2rad(h) + torch.tensor([env.turn, 0.0])
    v = (v + torch.tensor([0.0, env.speed_step])).clamp(env.min_speed, env.max_speed)
    torch.testing.assert_close(first["pose"][:, :2], torch.stack([x + v * h.cos(), y - v * h.sin()], -1))
    torch.testing.assert_close(first["pose"][:, 3], v)
    with pytest.raises(KeyError, match="episode state"):
        env.step(TensorDict({"action": torch.zeros(2, dtype=torch.long)}, batch_size=[2]))


def test_public_generator_and_seed():
    a, b = CarEnv(batch_size=[2], distance_noise=10.0, seed=4), CarEnv(batch_size=[2], distance_noise=10.0)
    assert isinstance(a.generator, torch.Generator)
    b.set_seed(4)
    assert torch.equal(a.reset()["observation"], b.reset()["observation"])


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
        CarEnv(batch_size=[2, 0])
    with pytest.raises(ValueError, match="batch_size"):
        CarEnv(batch_size="x")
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


def _rmse(td, key):
    return (td["next", key] - td["next", "true_radar"]).pow(2).mean().sqrt().item()


def test_kalman_transform_on_car_is_the_per_radar_baseline():
    # measured (16 cars, 100 steps, seeds 0-2, centring driver), RMSE px raw / per-radar PF(30) / per-radar KF:
    # 0 deg 25 px: 25.0 / 21.6 / 18.2; 10 deg 25 px: 50.4 / 38.3 / 37.0; 20 deg 50 px: 79.8 / 59.4 / 62.4
    res = {}
    for kind in ("pf", "kf"):
        t = ParticleFilterTransform(seed=0) if kind == "pf" else KalmanFilterTransform()
        env = TransformedEnv(CarEnv(batch_size=[8], angle_noise=10.0, distance_noise=25.0, seed=0), t)
        check_env_specs(env)
        td = env.rollout(80, policy=CenteringPolicy(), break_when_any_done=False)
        res[kind], res["raw"] = _rmse(td, "observation"), _rmse(td, "measurement")
    assert td["next", "kf", "log_evidence"].shape == (8, 80, 5) and td["next", "kf", "_mean"].shape == (8, 80, 5, 1)
    assert torch.isfinite(td["next", "observation"]).all() and td["next", "kf", "collapses"].sum() == 0
    assert res["kf"] < 0.85 * res["raw"] and res["pf"] < 0.85 * res["raw"], res
    assert abs(res["kf"] - res["pf"]) < 0.15 * res["raw"], res  # the same prediction, two filters


def test_kalman_transform_refuses_the_pose_model_in_one_line():
    model = CarEnv(batch_size=[2]).state_space_model("pose")
    with pytest.raises(ValueError, match="cannot run PoseFilterModel") as err:
        KalmanFilterTransform(model)
    assert "\n" not in str(err.value)


def test_car_kalman_filter_starts_from_the_particle_filters_prior():
    # the per-radar prior is N(first reading, sigma^2); one update with that reading halves the variance
    model = CarEnv(batch_size=[3], distance_noise=25.0).state_space_model()
    z = 300.0 * torch.rand(3, 5, 1, generator=torch.Generator().manual_seed(0))
    state = KalmanFilter(model).init((3, 5), observation=z)
    sigma2 = float(model.observation.scale()) ** 2
    torch.testing.assert_close(state.mean, z)
    torch.testing.assert_close(state.cov[..., 0, 0], torch.full((3, 5), sigma2 / 2))
    pf = ParticleFilter(model, num_particles=20_000)
    cloud = pf.init((3, 5), observation=z, generator=torch.Generator().manual_seed(1))
    assert (pf.covariance(cloud)[..., 0, 0] / (sigma2 / 2) - 1).abs().max() < 0.1


def test_local_wall_jacobian_is_the_slope_of_the_prediction():
    env = CarEnv(batch_size=[6], distance_noise=10.0, seed=0)
    dyn = env.state_space_model().dynamics
    assert isinstance(dyn, LocalWallDynamics)
    g = torch.Generator().manual_seed(0)
    mean = (40.0 + 200.0 * torch.rand(6, 5, 1, generator=g, dtype=torch.float64))
    control = torch.stack([torch.tensor([0.17, -0.17, 0.0, 0.17, 0.0, -0.17]), torch.full((6,), 20.0)], -1)
    control = control.double().unsqueeze(-2).expand(6, 5, 2)
    jac = dyn.jacobian(mean, control)
    assert jac.shape == (6, 5, 1, 1)
    # the walls come from the means; move each reading alone by +-h with the walls held fixed
    _, slope = dyn._intersect(mean, control, slope=True)
    h = 1e-3
    bump = torch.zeros(6, 5, 3, dtype=torch.float64)
    bump[..., 1], bump[..., 2] = h, -h
    # particles [6, 5, 3]: the mean (fixes the walls: the particles average to it) and two bumped copies
    s, _ = dyn._intersect(mean + bump, control)
    fd = (s[..., 1] - s[..., 2]) / (2 * h)
    torch.testing.assert_close(slope.squeeze(-1), fd, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(jac[..., 0, 0], slope.squeeze(-1))
    assert (jac != 0).any() and dyn.covariance(control).shape == (6, 5, 1, 1)


def test_docstring_examples():
    assert doctest.testmod(envs.car, raise_on_error=False).failed == 0


def test_plot_track(tmp_path):
    env = CarEnv(batch_size=[2])
    td = env.rollout(20, policy=CenteringPolicy())
    path = plot_track(env.track, td["next", "pose"], tmp_path / "track.png")
    assert path.is_file() and path.stat().st_size > 1000
    assert math.isfinite(env.track.length)


# ----------------------------------------------------------------------------------------------
# The car differing from any filter's model: actuation noise, a random start, a filter map of its own
# ----------------------------------------------------------------------------------------------
KNOBS_AT_ZERO = dict(heading_noise=0.0, speed_noise=0.0, start_spread=0.0, start_heading_spread=0.0,
                     filter_map_shift=(0, 0), filter_map_blur=0.0)
PATTERN = [FASTER, LEFT, LEFT, RIGHT, SLOWER, RIGHT, FASTER, LEFT, RIGHT, RIGHT]


def _wrapped_deg(d):
    return torch.remainder(d + 180.0, 360.0) - 180.0


def test_every_knob_at_zero_gives_todays_rollout_bit_for_bit():
    runs, states = [], []
    for kwargs in ({}, KNOBS_AT_ZERO):
        env = CarEnv(batch_size=[2, 3], angle_noise=10.0, distance_noise=25.0, max_steps=20, seed=3, **kwargs)
        assert set(env.state_spec.keys()) == set(STATE_KEYS) and env.filter_track is env.track
        runs.append(env.rollout(45, policy=CenteringPolicy("observation"), break_when_any_done=False))
        states.append(env.generator.get_state())
    assert set(runs[0].keys(True, True)) == set(runs[1].keys(True, True))
    for key in runs[0].keys(True, True):
        assert torch.equal(runs[0][key], runs[1][key]), key
    assert torch.equal(states[0], states[1])  # no extra random draws either
    # without readings' noise nothing at all is drawn: a knob at 0 draws nothing
    env = CarEnv(batch_size=[4], max_steps=20, seed=3, **KNOBS_AT_ZERO)
    state = env.generator.get_state()
    env.rollout(45, policy=CenteringPolicy(), break_when_any_done=False)
    assert torch.equal(env.generator.get_state(), state)


def test_heading_noise_changes_the_path_not_the_commanded_speed_or_actions():
    clean, noisy = CarEnv(batch_size=[32], seed=0), CarEnv(batch_size=[32], heading_noise=2.0, seed=0)
    a, b = drive(clean, PATTERN * 2), drive(noisy, PATTERN * 2)
    for x, y in zip(a, b):
        assert torch.equal(x["speed"], y["speed"]) and torch.equal(x["pose"][:, 3], y["pose"][:, 3])
    assert (b[-1]["pose"][:, :2] - a[-1]["pose"][:, :2]).norm(dim=-1).min() > 0.1
    # the true heading is the commanded turns plus N(0, 2 deg) per step, summed (it accumulates)
    turn = torch.tensor([{LEFT: 10.0, RIGHT: -10.0}.get(act, 0.0) for act in PATTERN * 2])
    h = torch.stack([o["pose"][:, 2] for o in b])                                 # [T, B]
    steps = _wrapped_deg(torch.diff(h, dim=0, prepend=torch.zeros(1, 32)) - turn[:, None])
    assert 1.6 < steps.std().item() < 2.4 and steps.mean().abs() < 0.3
    drift = _wrapped_deg(h[-1] - torch.stack([o["pose"][:, 2] for o in a])[-1])
    assert 0.6 * 2.0 * 20 ** 0.5 < drift.std() < 1.4 * 2.0 * 20 ** 0.5


def test_speed_key_is_the_commanded_speed_while_distance_is_the_slipped_one():
    clean, slip = CarEnv(batch_size=[32], seed=0), CarEnv(batch_size=[32], speed_noise=4.0, seed=0)
    a, b = drive(clean, PATTERN), drive(slip, PATTERN)
    prev = slip.reset()
    moved = []
    for x, y in zip(a, b):
        assert torch.equal(x["speed"], y["speed"]) and torch.equal(y["pose"][:, 3:], y["speed"])
        moved.append(y["distance"] - prev["distance"])
        # the car moved along its heading by the slipped distance, not by its speed
        torch.testing.assert_close((y["pose"][:, :2] - prev["pose"][:, :2]).norm(dim=-1, keepdim=True), moved[-1],
                                   atol=1e-3, rtol=1e-4)
        prev = y
    slips = torch.stack(moved) - torch.stack([o["speed"] for o in b])
    assert (torch.stack(moved) >= 0).all() and 3.2 < slips.std().item() < 4.8
    assert (b[-1]["distance"] - torch.stack([o["speed"] for o in b]).sum(0)).abs().min() > 1e-3
    assert torch.equal(a[-1]["distance"], torch.stack([o["speed"] for o in a]).sum(0))


def _footprint_clear(env, pose):
    x, y, h = pose[..., 0], pose[..., 1], pose[..., 2].deg2rad()
    return ~env._crashed(x, y, h) & ~env.track.is_border(x, y)


def test_random_start_spreads_cars_about_the_nominal_start_off_the_border():
    env = CarEnv(batch_size=[512], start_spread=8.0, start_heading_spread=4.0, seed=0)
    assert (env.start, env.start_heading, env.start_spread, env.start_heading_spread) == ((830.0, 920.0), 0.0, 8.0, 4.0)
    assert set(env.state_spec.keys()) == set(STATE_KEYS) | {"start_arc"}
    check_env_specs(env)
    first, second = env.reset()["pose"], env.reset()["pose"]
    assert not torch.equal(first, second)  # a new draw at every reset
    for pose, (nx, ny) in ((first, env.start), (second, env.start)):
        assert pose[:, 0].unique().numel() == 512 and pose[:, 2].unique().numel() > 500
        assert _footprint_clear(env, pose).all() and (pose[:, 3] == env.start_speed).all()
        for column, centre, sigma in ((0, nx, 8.0), (1, ny, 8.0), (2, 0.0, 4.0)):
            v = pose[:, column]
            assert 0.85 * sigma < v.std() < 1.15 * sigma and abs(v.mean() - centre) < 0.2 * sigma, column
    # only the heading spread: x and y stay the nominal ones
    pose = CarEnv(batch_size=[64], start_heading_spread=4.0, seed=0).reset()["pose"]
    assert (pose[:, :2] == torch.tensor(env.start)).all() and pose[:, 2].std() > 2.0
    pose = CarEnv(batch_size=[4], start_spread=0.0, start_heading_spread=0.0).reset()["pose"]
    assert (pose == torch.tensor([830.0, 920.0, 0.0, 20.0])).all()


def test_random_start_redraws_starts_whose_footprint_touches_the_border():
    # a 100 px high road: the car's centre must stay within about 30 px of y = 60, the spread is 25 px
    env = CarEnv(batch_size=[400], track=box_track(width=400, start=(200.5, 60.5)), start_spread=25.0, seed=1)
    pose = env.reset()["pose"]
    assert _footprint_clear(env, pose).all()
    assert (pose[:, :2] != torch.tensor([200.5, 60.5])).any(-1).float().mean() > 0.95  # few fall back to nominal
    naive = torch.tensor([200.5, 60.5]) + 25.0 * torch.randn(400, 2, generator=torch.Generator().manual_seed(0))
    naive = torch.cat([naive, torch.zeros(400, 2)], -1)
    assert (~_footprint_clear(env, naive)).float().mean() > 0.2  # one draw per car would often touch a wall


def test_random_start_progress_starts_at_zero_for_every_car():
    env = CarEnv(batch_size=[64], start_spread=15.0, start_heading_spread=3.0, seed=2)
    td = env.reset()
    for key in ("progress", "best_progress", "distance", "checkpoints", "laps"):
        assert (td[key] == 0).all(), key
    torch.testing.assert_close(td["start_arc"].squeeze(-1), env.track.arc_at(td["pose"][:, 0], td["pose"][:, 1]))
    assert td["start_arc"].std() > 5.0  # the cars start at different arcs of the centre line
    td["action"] = torch.full((64,), FASTER)
    out = env.step(td)["next"]
    # one step of 22 px roughly along the road: progress is that (arc cells are 4 px), not the start's offset
    assert (out["progress"] - 22.0).abs().max() < 8.0
    assert torch.equal(out["reward"], out["progress"])
    # over a longer drive checkpoints fall at the same progress for every car (that of the nominal start)
    env = CarEnv(batch_size=[8], start_spread=15.0, start_heading_spread=3.0, seed=3)
    td = env.rollout(120, policy=CenteringPolicy(), break_when_any_done=False)["next"][:, -1]
    s, a0 = env.track.checkpoint_spacing, env._start_arc
    want = torch.floor((a0 + td["best_progress"]) / s) - math.floor(a0 / s)
    assert torch.equal(td["checkpoints"], want.long()) and (td["checkpoints"] >= 3).all()


def test_random_start_partial_reset_leaves_other_rows_untouched():
    env = CarEnv(batch_size=[4], start_spread=10.0, start_heading_spread=3.0, distance_noise=5.0, seed=4)
    before = drive(env, [LEFT, FASTER, RIGHT])[-1]
    mask = torch.tensor([[True], [False], [True], [False]])
    after = env.reset(before.clone().set("_reset", mask))
    for key in ("pose", "progress", "distance", "true_radar", "start_arc", "episode_steps"):
        assert torch.equal(after[key][1::2], before[key][1::2]), key
    assert (after["pose"][::2] != before["pose"][::2]).all() and after["distance"][::2].eq(0).all()
    assert (after["pose"][0, :2] != after["pose"][2, :2]).all()  # each reset row draws its own start
    assert _footprint_clear(env, after["pose"]).all()
    after["action"] = torch.full((4,), FASTER)
    nxt = env.step(after)["next"]
    assert torch.equal(nxt["start_arc"], after["start_arc"])  # the start arc is state, carried on


def test_actuation_and_start_noise_draw_per_block_of_cars():
    from torchpf.rng import BlockGenerators

    kwargs = dict(heading_noise=2.0, speed_noise=3.0, start_spread=6.0, start_heading_spread=2.0)
    both = CarEnv(batch_size=[5], **kwargs)
    both.generator = BlockGenerators([torch.Generator().manual_seed(s) for s in (1, 2)], [3, 2])
    alone = CarEnv(batch_size=[2], seed=2, **kwargs)
    for x, y in zip(drive(both, PATTERN), drive(alone, PATTERN)):
        assert torch.equal(x["pose"][3:], y["pose"]) and torch.equal(x["start_arc"][3:], y["start_arc"])


def test_filter_track_is_the_env_track_unless_shifted_or_blurred():
    for env in (CarEnv(batch_size=[2]), CarEnv(batch_size=[2], filter_map_shift=[0, 0], filter_map_blur=0)):
        assert env.filter_track is env.track and (env.filter_map_shift, env.filter_map_blur) == ((0, 0), 0.0)


def test_shifted_filter_map_border_is_the_env_border_shifted():
    env = CarEnv(batch_size=[2], filter_map_shift=(5, -3))
    ft, b = env.filter_track, env.track.border
    assert ft is env.filter_track and ft is not env.track and env.filter_map_shift == (5, -3)
    assert torch.equal(ft.border[:-3, 5:], b[3:, :-5])
    assert ft.border[:, :5].all() and ft.border[-3:].all()  # moved in from off the map: border
    assert (ft.start, ft.start_heading) == (env.track.start, env.track.start_heading)
    # the same centre line (resampled again by the Track: float round-off)
    torch.testing.assert_close(ft.centerline, env.track.centerline, atol=1e-3, rtol=0)
    assert ft.device == env.track.device
    assert ft.to("cpu").border.shape == b.shape
    # the radars on the filter map read what they read on the env's map from (x - dx, y - dy)
    x, y, a = torch.tensor(830.25), torch.tensor(920.5), torch.linspace(-math.pi, math.pi, 16, dtype=torch.float64)
    got = ft.cast(x.double(), y.double(), a)
    assert torch.equal(got, env.track.cast(x.double() - 5, y.double() + 3, a))
    assert not torch.equal(got, env.track.cast(x.double(), y.double(), a))


@pytest.mark.parametrize("track", ["default", "box"])
def test_blurred_filter_map_differs_from_the_env_map(track):
    track = box_track() if track == "box" else track
    env = CarEnv(batch_size=[2], track=track, filter_map_blur=4.0)
    ft, b = env.filter_track, env.track.border
    changed = ft.border != b
    assert changed.any() and changed.float().mean() < 0.01  # corners round, straight walls stay
    assert (ft.start, ft.start_heading) == (env.track.start, env.track.start_heading)
    if track != "default":  # the box's road corners round off: the border grows into them
        assert ft.border[10:14, 10:14].any() and not b[10:14, 10:14].any() and torch.equal(ft.border[40:80], b[40:80])


@pytest.mark.parametrize("kwargs, match", [
    (dict(heading_noise=-1.0), "heading_noise"), (dict(heading_noise=float("nan")), "heading_noise"),
    (dict(speed_noise="x"), "speed_noise"), (dict(speed_noise=float("inf")), "speed_noise"),
    (dict(start_spread=-0.1), "start_spread"), (dict(start_heading_spread=float("nan")), "start_heading_spread"),
    (dict(filter_map_blur=-2), "filter_map_blur"),
    (dict(filter_map_shift=(1, 2, 3)), "filter_map_shift .*2 values"), (dict(filter_map_shift=5), "filter_map_shift"),
    (dict(filter_map_shift=(1.5, 0)), "filter_map_shift .*whole"), (dict(filter_map_shift="12"), "filter_map_shift"),
    (dict(filter_map_shift=(float("nan"), 0)), "filter_map_shift"),
    (dict(filter_map_shift=(0, 5000)), "filter_map_shift .*start"),
])
def test_bad_mismatch_arguments_raise_naming_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match) as err:
        CarEnv(batch_size=[1], **kwargs)
    assert repr(next(iter(kwargs.values())))[:3] in str(err.value)


# ----------------------------------------------------------------------------------------------
# Pinned trajectories: fixed seeds, values recorded from the env before its step was rewritten for speed
# ----------------------------------------------------------------------------------------------
# (sum, weighted sum) in float64 of each key over a whole trajectory (weights 1 + (i + 1) % 97 over the
# flattened [T, *B, ...] values): a changed reading (1 px), reward, counter, filter output, or a pose
# coordinate moved by more than ~1e-3 px fails them; the tolerance (1e-10 relative) only absorbs the
# summation order of float64 sums. Recorded with torch 2.13 on an x86-64 CPU. The filters' outputs of
# radar_pf_b8 and pose_pf_b4 were recorded again when every row's weight update became log w + log p(z | s)
# (a step in which every row had just been resampled used to skip adding the uniform log w): those sums moved by
# float32 round-off (at most 4e-9 relative), the trajectories not at all.
PINNED = {
    "noisy_random_b30": {
        "pose": (4292506.634708969, 209853096.7422009), "observation": (241536.42589219473, 11920839.303108444),
        "true_radar": (258300.0, 12465003.0), "reward": (58744.65380859375, 2625412.940185547),
        "progress": (941398.7033691406, 45905879.44921875), "best_progress": (1003971.7072753906, 48976835.88378906),
        "checkpoints": (3169.0, 154570.0), "laps": (-30.0, -1484.0), "distance": (1162290.0, 56486390.0),
        "terminated": (1497.0, 72836.0), "truncated": (0.0, 0.0)},
    "centering_b8": {
        "pose": (871876.0328885602, 42356594.60543106), "observation": (287907.7825126648, 13996933.40425682),
        "true_radar": (283735.0, 13768226.0), "reward": (13382.24755859375, 671350.8173828125),
        "progress": (306090.2502441406, 15755997.186523438), "best_progress": (306090.2502441406, 15755997.186523438),
        "checkpoints": (970.0, 48035.0), "laps": (0.0, 0.0), "distance": (307020.0, 15801450.0),
        "terminated": (0.0, 0.0), "truncated": (0.0, 0.0)},
    "clean_2x3_resets": {
        "pose": (534530.8113555908, 25769286.242469788), "observation": (179364.0, 8638768.0),
        "true_radar": (179364.0, 8638768.0), "reward": (8878.86328125, 423177.67626953125),
        "progress": (86336.841796875, 4084942.7932128906), "best_progress": (86336.841796875, 4084942.7932128906),
        "checkpoints": (192.0, 9045.0), "laps": (0.0, 0.0), "distance": (81192.0, 3834766.0),
        "terminated": (0.0, 0.0), "truncated": (12.0, 507.0)},
    "png_angle_b6": {
        "pose": (331717.8973674774, 16007478.725175858), "observation": (45055.0, 2104146.0),
        "true_radar": (44925.0, 2099904.0), "reward": (3501.7330322265625, 194736.3491821289),
        "progress": (103522.673828125, 5326494.671142578), "best_progress": (110549.48596191406, 5682468.0783081055),
        "checkpoints": (303.0, 15662.0), "laps": (0.0, 0.0), "distance": (144280.0, 7363302.0),
        "terminated": (227.0, 11429.0), "truncated": (0.0, 0.0)},
    "box_b4": {
        "pose": (47704.00552558899, 2404502.7131299973), "observation": (7615.5138557273895, 317476.63044889085),
        "true_radar": (7944.0, 326603.0), "reward": (-240.0, -2868.0), "progress": (-9764.0, -439964.0),
        "best_progress": (5296.0, 230560.0), "checkpoints": (29.0, 1216.0), "laps": (-91.0, -3836.0),
        "distance": (33378.0, 1551872.0), "terminated": (98.0, 4774.0), "truncated": (0.0, 0.0)},
    "radar_pf_b8": {  # the per-radar filter on its optimal proposal, re-seeded where it collapses
        "pose": (700637.6827673442, 33841487.44202505), "observation": (235978.27593570948, 11433030.539961278),
        "true_radar": (200007.0, 9682280.0), "reward": (10158.673095703125, 497380.57080078125),
        "progress": (198105.21875, 9942874.280517578), "best_progress": (198105.21875, 9942874.280517578),
        "checkpoints": (589.0, 28223.0), "laps": (0.0, 0.0), "distance": (215890.0, 10810270.0),
        "terminated": (82.0, 4061.0), "truncated": (0.0, 0.0),
        "measurement": (211491.36509036645, 10262424.676774178), "pf/ess": (40160.753754258156, 1937884.7265378237),
        "pf/log_evidence": (-321594.9688014984, -15648475.132050514)},
    "pose_pf_b4": {
        "pose": (211557.36819458008, 10234635.347179413), "observation": (71454.0, 3415637.0),
        "true_radar": (71666.0, 3411940.0), "reward": (3379.546875, 164461.1533203125),
        "progress": (40700.853515625, 1891327.8618164062), "best_progress": (40700.853515625, 1891327.8618164062),
        "checkpoints": (104.0, 4700.0), "laps": (0.0, 0.0), "distance": (38754.0, 1800052.0),
        "terminated": (0.0, 0.0), "truncated": (0.0, 0.0),
        "measurement": (70916.11778450012, 3418809.6409397125), "pf/ess": (7270.564816474915, 306230.4882297516),
        "pf/log_evidence": (-50690.88451004028, -2338828.914691925)},
}


def _small_drawn_map(tmp_path) -> Track:
    import tests.drawn_maps as dm

    img, _ = dm.draw(dm.SMALL_SIZE, dm.SMALL, start=dm.SMALL_START, start_half=50, noise=3.0)
    return Track.from_png(dm.save(img, tmp_path / "small.png"), start=dm.SMALL_START[:2], start_heading=0.0,
                          cache_dir=False)


def pinned_trajectory(name: str, tmp_path) -> TensorDict:
    """The ``next`` tensordicts ``[T, *B]`` of one pinned configuration: random actions (cars that crash keep
    driving, off the road and off the map, as in a NEAT evaluation), the centring driver on the noisy or
    the filtered readings, a rollout with partial resets, a hand-drawn map, the filters."""
    policy, steps = "random", 60
    if name == "noisy_random_b30":
        env = CarEnv(batch_size=[30], angle_noise=20.0, distance_noise=50.0, seed=0)
    elif name == "centering_b8":
        env, policy = CarEnv(batch_size=[8], angle_noise=10.0, distance_noise=25.0, seed=1), "observation"
    elif name == "clean_2x3_resets":
        env = CarEnv(batch_size=[2, 3], max_steps=25, seed=2)
        return env.rollout(50, policy=CenteringPolicy(), break_when_any_done=False)["next"]
    elif name == "png_angle_b6":
        env, steps = CarEnv(batch_size=[6], track=_small_drawn_map(tmp_path), angle_noise=5.0, seed=3), 50
    elif name == "box_b4":
        env, steps = CarEnv(batch_size=[4], track=box_track(start=(55.0, 60.0)), distance_noise=10.0, seed=4), 30
    elif name == "radar_pf_b8":
        env = TransformedEnv(CarEnv(batch_size=[8], angle_noise=20.0, distance_noise=50.0, seed=5),
                             ParticleFilterTransform(seed=0))
        policy, steps = "observation", 50
    else:
        base = CarEnv(batch_size=[4], angle_noise=10.0, distance_noise=25.0, seed=6)
        model = base.state_space_model("pose")
        env = TransformedEnv(base, ParticleFilterTransform(model=model, num_particles=model.num_particles, seed=0))
        policy, steps = "observation", 30
    g = torch.Generator().manual_seed(123)
    td, out = env.reset(), []
    for _ in range(steps):
        td["action"] = (torch.randint(0, 4, env.batch_size, generator=g) if policy == "random"
                        else centering_policy(td, policy))
        td = env.step(td)
        out.append(td["next"].clone())
        td = step_mdp(td)
    return torch.stack(out)


@pytest.mark.parametrize("name", sorted(PINNED))
def test_pinned_trajectories(name, tmp_path):
    traj = pinned_trajectory(name, tmp_path)
    for key, (total, weighted) in PINNED[name].items():
        value = traj[tuple(key.split("/"))].double().reshape(-1)
        w = torch.arange(1, value.numel() + 1, dtype=torch.float64).remainder(97) + 1
        got = (float(value.sum()), float((value * w).sum()))
        assert got == pytest.approx((total, weighted), rel=1e-10, abs=1e-9), (name, key)


# ----------------------------------------------------------------------------------------------
# The ray cast's two ways (every length at once; sphere tracing with windows) against the pixel march
# ----------------------------------------------------------------------------------------------
def _rays(track: Track, n: int, dtype, seed: int):
    """``n`` rays: from road pixels, from anywhere around and off the map, from pixel corners, along the axes
    and diagonals (where float round-off meets pixel edges)."""
    g = torch.Generator().manual_seed(seed)
    road = (~track.border).nonzero()
    pick = road[torch.randint(len(road), (n,), generator=g)]
    x = pick[:, 1].to(dtype) + torch.rand(n, generator=g, dtype=dtype)
    y = pick[:, 0].to(dtype) + torch.rand(n, generator=g, dtype=dtype)
    a = (torch.rand(n, generator=g, dtype=dtype) * 2 - 1) * math.pi
    q = n // 4
    x[:q] = torch.rand(q, generator=g, dtype=dtype) * (track.width + 600) - 300
    y[:q] = torch.rand(q, generator=g, dtype=dtype) * (track.height + 600) - 300
    x[q:2 * q], y[q:2 * q] = x[q:2 * q].floor(), y[q:2 * q].floor()
    a[2 * q:3 * q] = (a[2 * q:3 * q] / (math.pi / 4)).round() * (math.pi / 4)
    return x, y, a


@pytest.mark.parametrize("max_length", [300.0, 41.5, 420.0])
def test_both_ways_of_casting_equal_the_pixel_march(max_length, monkeypatch):
    from tests.test_tracks import reference_march

    track = Track.builtin("paper")
    x, y, a = _rays(track, 160, torch.float64, seed=int(max_length))
    want = torch.tensor([reference_march(track, *v, max_length=max_length) for v in zip(x.tolist(), y.tolist(),
                                                                                        a.tolist())],
                        dtype=torch.float64).clamp_max(max_length)
    x32, y32, a32 = _rays(track, 3000, torch.float32, seed=1)
    got32 = {}
    for way, limit, window in (("dense", 10**9, 16), ("sphere", 0, 16), ("sphere, 1 px windows", 0, 1)):
        monkeypatch.setattr(Track, "dense_limit", limit)
        monkeypatch.setattr(Track, "window", window)
        assert torch.equal(track.cast(x, y, a, max_length), want), way
        got32[way] = track.cast(x32, y32, a32, max_length)
        assert got32[way].dtype == torch.float32 and got32[way].max() <= max_length
    assert torch.equal(got32["dense"], got32["sphere"]) and torch.equal(got32["dense"], got32["sphere, 1 px windows"])


def test_probe_is_the_border_test_progress_lookup_and_cast_at_once():
    track = Track.builtin("paper")
    x, y, a = _rays(track, 400, torch.float32, seed=2)
    g = torch.Generator().manual_seed(3)
    offsets = 30 * torch.randn(2, 400, 4, generator=g)
    points = torch.stack([x, y])[..., None] + torch.cat([torch.zeros(2, 400, 1), offsets], -1)   # [2, 400, 5]
    angles = a[:, None] + torch.tensor([-1.5, 0.0, 0.7])
    free, arc, lengths = track.probe(points, angles)
    assert torch.equal(free == 0, track.is_border(points[0], points[1]))
    torch.testing.assert_close(arc, track.arc_at(x, y), rtol=0, atol=0, equal_nan=True)
    assert torch.equal(lengths, track.cast(x[:, None], y[:, None], angles))

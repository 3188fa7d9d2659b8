"""envs.grid.GridNavEnv: specs, geometry, dynamics vs. its state-space model, exact rewards, errors."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import configs
from envs.grid import GridNavEnv, action_index, wave_path

CFG = configs.load("grid")


@pytest.mark.parametrize("obs_model", ["radar", "cartesian"])
@pytest.mark.parametrize("batch", [1, 7])
@pytest.mark.parametrize("one_hot", [False, True])
def test_check_env_specs(obs_model, batch, one_hot):
    env = GridNavEnv(batch_size=[batch], obs_model=obs_model, one_hot_actions=one_hot, seed=0)
    check_env_specs(env)
    check_env_specs(env, break_when_any_done="both")


def test_path_nodes_inside_domain_and_spaced():
    env = GridNavEnv(batch_size=[1])
    nodes = env.nodes
    half = env.target_size / 2
    assert torch.all(nodes >= CFG["domain"][0] + half - 1e-6) and torch.all(nodes <= CFG["domain"][1] - half + 1e-6)
    assert torch.allclose(nodes[0], torch.tensor([4.0, 4.0])) and torch.allclose(nodes[-1], torch.tensor([11.4, 11.4]))
    unclipped = wave_path(CFG["path"]["start"], CFG["path"]["end"], 2.0, 2, 1.1, (-100, 100), 0.8)
    gaps = (torch.tensor(unclipped[1:] - unclipped[:-1])).norm(dim=-1)
    assert gaps.max() < 1.15 and gaps.min() > 0.8  # chords of ~1.1 arc-length steps
    assert unclipped[:, 0].max() > 12.0 - 0.4  # the wave peak really needs clipping


def test_dynamics_match_state_space_model():
    env = GridNavEnv(batch_size=[5], obs_model="cartesian", seed=3)
    env.reset()
    model = env.state_space_model()
    action = torch.tensor([0, 5, 11, 17, 23])
    start = env._pos.clone()
    gen_state = env._gen.get_state()
    out = env.step(TensorDict({"action": action}, batch_size=[5]))
    g = torch.Generator().manual_seed(0)
    g.set_state(gen_state)
    control = model.control(TensorDict({"action": action}, batch_size=[5]))
    predicted = model.propagate(start.unsqueeze(1), control, generator=g).squeeze(1)
    torch.testing.assert_close(out["next", "true_state"], predicted)


def test_one_hot_and_index_actions_agree():
    a = torch.tensor([3, 0, 23])
    onehot = torch.nn.functional.one_hot(a, 24)
    assert torch.equal(action_index(onehot, 24, 1), a)
    assert torch.equal(action_index(a.unsqueeze(-1), 24, 1), a)
    with pytest.raises(ValueError, match="indices must lie"):
        action_index(torch.tensor([24]), 24, 1)


def _scripted_env(**kw):
    env = GridNavEnv(batch_size=[1], obs_model="cartesian", process_sigma=1e-9, seed=0, **kw)
    env.reset()
    return env


def _goto(env, target):
    """Teleport the (noise-free) agent next to ``target`` so that one action lands inside its square."""
    env._pos = torch.tensor([target], dtype=torch.float32) - env.displacements[0]  # action 0: +0.4 in x


def _step(env, action=0):
    return env.step(TensorDict({"action": torch.tensor([action])}, batch_size=[1]))["next"]


def test_reward_hit_idle_out_and_final():
    r = CFG["rewards"]
    env = _scripted_env()
    nodes = env.nodes
    # hit node 0 -> 100 / (d + 0.1), d = distance to node 1
    _goto(env, nodes[0].tolist())
    out = _step(env)
    d = (nodes[0] - nodes[1]).norm().item()
    assert out["reward"].item() == pytest.approx(r["hit_numerator"] / (d + r["hit_offset"]), rel=1e-5)
    assert out["target_index"].item() == 1 and not out["done"].item()
    # hit node 1
    _goto(env, nodes[1].tolist())
    out = _step(env)
    assert out["target_index"].item() == 2 and out["reward"].item() > 0
    # idle: two steps of 0, the third pays idle_factor * distance to the final target
    env._pos = torch.tensor([[1.0, 6.0]])
    rewards = []
    for _ in range(3):
        rewards.append(_step(env, action=2)["reward"].item())  # action 2: 90 deg, +0.4 in y
    assert rewards[:2] == [0.0, 0.0]
    expected = r["idle_factor"] * (torch.tensor([1.0, 7.2]) - nodes[-1]).norm().item()
    assert rewards[2] == pytest.approx(expected, rel=1e-5)
    # final square: +8000, terminated, success, even though nodes 2.. were skipped
    _goto(env, nodes[-1].tolist())
    out = _step(env)
    assert out["reward"].item() == r["final"]
    assert out["terminated"].item() and out["success"].item() and out["done"].item()
    # leaving the domain
    env = _scripted_env()
    env._pos = torch.tensor([[0.2, 5.0]])
    out = _step(env, action=4)  # 180 deg: x -> -0.2
    assert out["reward"].item() == r["out_of_domain"] and out["terminated"].item() and not out["success"].item()


def test_require_all_nodes_blocks_early_final():
    env = _scripted_env(require_all_nodes=True)
    _goto(env, env.nodes[-1].tolist())
    out = _step(env)
    assert not out["success"].item() and out["reward"].item() != CFG["rewards"]["final"]


def test_truncation_at_max_steps():
    env = GridNavEnv(batch_size=[2], obs_model="cartesian", max_steps=5, seed=0)
    td = env.reset()
    env._pos = torch.tensor([[6.0, 2.0], [6.0, 2.0]])
    for t in range(5):
        action = torch.tensor([2, 6]) if t % 2 == 0 else torch.tensor([6, 2])  # up/down: stay inside
        td = env.step(td.set("action", action))["next"]
    assert td["truncated"].all() and not td["terminated"].any() and td["done"].all()


def test_partial_reset_keeps_other_rows():
    env = GridNavEnv(batch_size=[4], seed=0)
    td = env.reset()
    td = env.step(td.set("action", torch.tensor([1, 1, 1, 1])))["next"]
    before = env._pos.clone(), env._target.clone(), env._steps.clone()
    env.reset(TensorDict({"_reset": torch.tensor([[True], [False], [True], [False]])}, batch_size=[4]))
    keep = torch.tensor([1, 3])
    assert torch.equal(env._pos[keep], before[0][keep]) and torch.equal(env._steps[keep], before[2][keep])
    assert torch.all(env._steps[torch.tensor([0, 2])] == 0)


def test_radar_observation_inverts_to_position():
    env = GridNavEnv(batch_size=[256], obs_model="radar", seed=0)
    td = env.reset()
    r, b = td["radar"].unbind(-1)
    assert torch.all(b >= -math.pi) and torch.all(b < math.pi)
    err = (td["observation"] - td["true_state"]).norm(dim=-1)
    # range 0.07, bearing 0.05 rad at ~4 from the site: ~0.2 typical error
    assert 0.1 < err.mean().item() < 0.4


@pytest.mark.parametrize("kwargs, match", [
    (dict(obs_sigma=-0.1), "obs_sigma"),
    (dict(process_sigma=0.0), "process_sigma"),
    (dict(bearing_sigma=float("nan")), "bearing_sigma"),
    (dict(obs_model="sonar"), "obs_model"),
    (dict(batch_size=[0]), "batch_size"),
    (dict(max_steps=0), "max_steps"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GridNavEnv(**({"batch_size": [2]} | kwargs))


def test_bad_config_values():
    cfg = configs.load("grid")
    with pytest.raises(ValueError, match="start"):
        GridNavEnv(batch_size=[1], config=cfg | {"start": [13.0, 2.0]})
    with pytest.raises(ValueError, match="speeds"):
        GridNavEnv(batch_size=[1], config=cfg | {"speeds": [0.0, 0.9]})

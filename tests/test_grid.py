"""envs.grid.GridNavEnv: specs in any batch shape, state in the tensordict, geometry, dynamics vs. its
state-space model, exact rewards, errors."""

import doctest
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import configs
import envs.grid
from envs.grid import STATE_KEYS, GridNavEnv, action_index, wave_path

CFG = configs.load("grid")


@pytest.mark.parametrize("obs_model", ["radar", "cartesian"])
@pytest.mark.parametrize("batch", [[], 4, [1], [7], [2, 3]])
@pytest.mark.parametrize("one_hot", [False, True])
def test_check_env_specs(obs_model, batch, one_hot):
    env = GridNavEnv(batch_size=batch, obs_model=obs_model, one_hot_actions=one_hot, seed=0)
    check_env_specs(env)
    check_env_specs(env, break_when_any_done="both")


@pytest.mark.parametrize("batch, shape", [([], ()), (4, (4,)), ([2, 3], (2, 3))])
def test_any_batch_size_and_unbatched_specs(batch, shape):
    env = GridNavEnv(batch_size=batch, seed=0)
    assert env.batch_size == shape
    assert env.observation_spec["observation"].shape == (*shape, 2)
    assert env.action_spec.shape == shape and env.reward_spec.shape == (*shape, 1)
    assert set(env.state_spec.keys()) == set(STATE_KEYS)
    td = env.rollout(120, break_when_any_done=False)
    assert td.shape == (*shape, 120)
    assert td["next", "episode_steps"].shape == (*shape, 120, 1) and td["next", "target_index"].shape == (*shape, 120)
    assert int(td["next", "episode_steps"].max()) <= env.max_steps and td["next", "done"].any()


def test_default_is_unbatched():
    assert GridNavEnv().batch_size == torch.Size([])


def test_step_continues_from_the_state_in_the_tensordict():
    env = GridNavEnv(batch_size=[3], obs_model="cartesian", seed=0)
    td = env.reset()
    td["action"] = torch.tensor([0, 6, 12])
    saved, gen = td.clone(), env.generator.get_state()
    first = env.step(td.clone())["next"]
    for _ in range(5):  # move the env on: an object with hidden state would now be elsewhere
        env.rollout(3)
    env.generator.set_state(gen)
    again = env.step(saved)["next"]
    for key in (*STATE_KEYS, "observation", "reward"):
        assert torch.equal(first[key], again[key]), key
    # the same state given to a second env object with the same generator state: the same step
    other = GridNavEnv(batch_size=[3], obs_model="cartesian")
    other.generator.set_state(gen)
    assert torch.equal(other.step(saved.clone())["next", "true_state"], first["true_state"])


def test_step_without_state_raises():
    env = GridNavEnv(batch_size=[2])
    with pytest.raises(KeyError, match="episode state"):
        env.step(TensorDict({"action": torch.zeros(2, dtype=torch.long)}, batch_size=[2]))


def test_seed_and_public_generator():
    a, b = GridNavEnv(batch_size=[4], seed=3), GridNavEnv(batch_size=[4], seed=3)
    assert isinstance(a.generator, torch.Generator)
    assert torch.equal(a.reset()["observation"], b.reset()["observation"])
    torch.manual_seed(0)
    c = GridNavEnv(batch_size=[4])  # unseeded: one draw of the global RNG
    torch.manual_seed(0)
    d = GridNavEnv(batch_size=[4])
    assert torch.equal(c.reset()["observation"], d.reset()["observation"])
    c.set_seed(3)
    assert torch.equal(c.reset()["observation"], GridNavEnv(batch_size=[4], seed=3).reset()["observation"])


def test_path_nodes_inside_domain_and_spaced():
    env = GridNavEnv()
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
    td = env.reset()
    model = env.state_space_model()
    td["action"] = torch.tensor([0, 5, 11, 17, 23])
    gen_state = env.generator.get_state()
    out = env.step(td.clone())
    g = torch.Generator().manual_seed(0)
    g.set_state(gen_state)
    control = model.control(td)
    predicted = model.propagate(td["true_state"].unsqueeze(1), control, generator=g).squeeze(1)
    torch.testing.assert_close(out["next", "true_state"], predicted)


def test_one_hot_and_index_actions_agree():
    a = torch.tensor([3, 0, 23])
    onehot = torch.nn.functional.one_hot(a, 24)
    assert torch.equal(action_index(onehot, 24, 1), a)
    assert torch.equal(action_index(a.unsqueeze(-1), 24, 1), a)
    assert torch.equal(action_index(torch.tensor(5), 24, 0), torch.tensor(5))  # unbatched
    with pytest.raises(ValueError, match="indices must lie"):
        action_index(torch.tensor([24]), 24, 1)


def _scripted_env(**kw):
    env = GridNavEnv(batch_size=[1], obs_model="cartesian", process_sigma=1e-9, seed=0, **kw)
    return env, env.reset()


def _at(td, pos):
    """``td`` with the (noise-free) agent teleported to ``pos``: the state lives in the tensordict."""
    td["true_state"] = torch.tensor([pos], dtype=torch.float32)
    return td


def _before(env, target):
    """The position from which action 0 (+0.4 in x) lands next to ``target``, inside its square."""
    return (torch.tensor(target) - env.displacements[0]).tolist()


def _step(env, td, action=0):
    return env.step(td.set("action", torch.tensor([action])))["next"]


def test_reward_hit_idle_out_and_final():
    r = CFG["rewards"]
    env, td = _scripted_env()
    nodes = env.nodes
    # hit node 0 -> 100 / (d + 0.1), d = distance to node 1
    out = _step(env, _at(td, _before(env, nodes[0].tolist())))
    d = (nodes[0] - nodes[1]).norm().item()
    assert out["reward"].item() == pytest.approx(r["hit_numerator"] / (d + r["hit_offset"]), rel=1e-5)
    assert out["target_index"].item() == 1 and not out["done"].item() and out["idle_steps"].item() == 0
    # hit node 1
    out = _step(env, _at(out, _before(env, nodes[1].tolist())))
    assert out["target_index"].item() == 2 and out["reward"].item() > 0
    # idle: two steps of 0, the third pays idle_factor * distance to the final target
    td = _at(out, [1.0, 6.0])
    rewards, idles = [], []
    for _ in range(3):
        td = _step(env, td, action=2)  # action 2: 90 deg, +0.4 in y
        rewards.append(td["reward"].item())
        idles.append(td["idle_steps"].item())
    assert rewards[:2] == [0.0, 0.0] and idles == [1, 2, 0]
    expected = r["idle_factor"] * (torch.tensor([1.0, 7.2]) - nodes[-1]).norm().item()
    assert rewards[2] == pytest.approx(expected, rel=1e-5)
    # final square: +8000, terminated, success, even though nodes 2.. were skipped
    out = _step(env, _at(td, _before(env, nodes[-1].tolist())))
    assert out["reward"].item() == r["final"]
    assert out["terminated"].item() and out["success"].item() and out["done"].item()
    # leaving the domain
    env, td = _scripted_env()
    out = _step(env, _at(td, [0.2, 5.0]), action=4)  # 180 deg: x -> -0.2
    assert out["reward"].item() == r["out_of_domain"] and out["terminated"].item() and not out["success"].item()


def test_require_all_nodes_blocks_early_final():
    env, td = _scripted_env(require_all_nodes=True)
    out = _step(env, _at(td, _before(env, env.nodes[-1].tolist())))
    assert not out["success"].item() and out["reward"].item() != CFG["rewards"]["final"]


def test_truncation_at_max_steps():
    env = GridNavEnv(batch_size=[2], obs_model="cartesian", max_steps=5, seed=0)
    td = env.reset()
    td["true_state"] = torch.tensor([[6.0, 2.0], [6.0, 2.0]])
    for t in range(5):
        action = torch.tensor([2, 6]) if t % 2 == 0 else torch.tensor([6, 2])  # up/down: stay inside
        td = env.step(td.set("action", action))["next"]
    assert td["truncated"].all() and not td["terminated"].any() and td["done"].all()
    assert td["episode_steps"].tolist() == [[5], [5]]


def test_partial_reset_keeps_other_rows():
    env = GridNavEnv(batch_size=[4], seed=0)
    td = env.reset()
    td = env.step(td.set("action", torch.tensor([1, 1, 1, 1])))["next"]
    before = td.clone()
    out = env.reset(td.set("_reset", torch.tensor([[True], [False], [True], [False]])))
    keep, fresh = torch.tensor([1, 3]), torch.tensor([0, 2])
    for key in (*STATE_KEYS, "observation", "radar"):
        assert torch.equal(out[key][keep], before[key][keep]), key
    assert torch.all(out["episode_steps"][fresh] == 0) and torch.all(before["episode_steps"][fresh] == 1)


def test_radar_observation_inverts_to_position():
    env = GridNavEnv(batch_size=[256], obs_model="radar", seed=0)
    td = env.reset()
    r, b = td["radar"].unbind(-1)
    assert torch.all(b >= -math.pi) and torch.all(b < math.pi)
    err = (td["observation"] - td["true_state"]).norm(dim=-1)
    # range 0.07, bearing 0.05 rad at ~4 from the site: ~0.2 typical error
    assert 0.1 < err.mean().item() < 0.4


def test_docstring_examples():
    assert doctest.testmod(envs.grid, raise_on_error=False).failed == 0


@pytest.mark.parametrize("kwargs, match", [
    (dict(obs_sigma=-0.1), "obs_sigma"),
    (dict(process_sigma=0.0), "process_sigma"),
    (dict(bearing_sigma=float("nan")), "bearing_sigma"),
    (dict(obs_model="sonar"), "obs_model"),
    (dict(batch_size=[0]), "batch_size"),
    (dict(batch_size=[2, -1]), "batch_size"),
    (dict(batch_size="four"), "batch_size"),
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

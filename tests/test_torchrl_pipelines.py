"""The grid env with the particle filter in TorchRL's own training pipelines, written in the shape of
TorchRL's DQN example (``sota-implementations/dqn``: ``make_env``, ``make_dqn_modules``, ``eval_model``
and the training loop) and of its PPO tutorial (``tutorials/sphinx-tutorials/coding_ppo.py``), each
run for a few batches.

What differs from those scripts, and why:

* the env: ``GymEnv(...)`` becomes the grid env with the filter. In the DQN example that is one line;
  in the PPO tutorial the filter is the first transform of the tutorial's ``Compose`` (so it reads
  raw readings, and ``ObservationNorm`` normalises its estimate), which makes ``ObservationNorm``
  ``env.transform[1]``;
* TorchRL 0.14 names: ``Collector`` (was ``SyncDataCollector``), ``set_exploration_type`` (was
  ``set_exploration_mode``), ``ClipPPOLoss(actor_network=, critic_network=, entropy_coeff=,
  critic_coeff=)``; ``SoftUpdate`` as the target update;
* ``DoubleToFloat()`` without ``in_keys``: the grid emits float32 (TorchRL refuses to convert a float32 key);
* the grid's actions are discrete, so the PPO policy head is a ``OneHotCategorical`` over one-hot
  actions (as TorchRL's Atari PPO) instead of the pendulum's ``TanhNormal``;
* sizes: a few small batches instead of the scripts' full runs.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Composite, LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    ExplorationType,
    ObservationNorm,
    RewardSum,
    StepCounter,
    TransformedEnv,
    set_exploration_type,
)
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MLP, EGreedyModule, OneHotCategorical, ProbabilisticActor, QValueActor, ValueOperator
from torchrl.objectives import ClipPPOLoss, DQNLoss, SoftUpdate
from torchrl.objectives.value import GAE

from envs.grid import GridNavEnv
from torchpf import ParticleFilterTransform


def _moves_like_the_grid(td) -> bool:
    """Every transition moved at most the fastest speed plus 6 sigma of process noise: no frame steps
    from a state other than its own (an env with hidden state would, after an evaluation rollout)."""
    step = (td["next", "true_state"] - td["true_state"]).norm(dim=-1)
    return bool((step <= 1.4 + 6 * 0.07 * 2**0.5).all())


def _no_private_keys(td) -> bool:
    return not any(any(part.startswith("_") for part in ((k,) if isinstance(k, str) else k))
                   for k in td.keys(True))


# ----------------------------------------------------------------------------------------------
# DQN, in the shape of sota-implementations/dqn (utils_cartpole.py + dqn_cartpole.py)
# ----------------------------------------------------------------------------------------------
def make_env(device="cpu"):
    env = TransformedEnv(GridNavEnv(one_hot_actions=True, device=device), ParticleFilterTransform(num_particles=64))
    env = TransformedEnv(env)
    env.append_transform(RewardSum())
    env.append_transform(StepCounter())
    return env


def make_dqn_modules(proof_environment, device):
    input_shape = proof_environment.observation_spec["observation"].shape
    env_specs = proof_environment.specs
    num_outputs = env_specs["input_spec", "full_action_spec", "action"].space.n
    action_spec = env_specs["input_spec", "full_action_spec", "action"]
    mlp = MLP(in_features=input_shape[-1], activation_class=nn.ReLU, out_features=num_outputs, num_cells=[120, 84],
              device=device)
    return QValueActor(module=mlp, spec=Composite(action=action_spec).to(device), in_keys=["observation"])


def make_dqn_model(device):
    proof_environment = make_env(device=device)
    qvalue_module = make_dqn_modules(proof_environment, device=device)
    del proof_environment
    return qvalue_module


def eval_model(actor, test_env, num_episodes=3):
    test_rewards = torch.zeros(num_episodes, dtype=torch.float32)
    for i in range(num_episodes):
        td_test = test_env.rollout(policy=actor, auto_reset=True, auto_cast_to_device=True,
                                   break_when_any_done=True, max_steps=10_000_000)
        reward = td_test["next", "episode_reward"][td_test["next", "done"]]
        test_rewards[i] = reward.sum()
    return test_rewards.mean()


def test_dqn_example_with_the_filter():
    torch.manual_seed(0)
    device = torch.device("cpu")
    frames_per_batch, total_frames, init_random_frames = 100, 500, 100
    num_updates, batch_size = 4, 32

    model = make_dqn_model(device)
    greedy_module = EGreedyModule(annealing_num_steps=400, eps_init=1.0, eps_end=0.05, spec=model.spec)
    model_explore = TensorDictSequential(model, greedy_module).to(device)
    collector = Collector(create_env_fn=make_env("cpu"), policy=model_explore, frames_per_batch=frames_per_batch,
                          total_frames=total_frames, device="cpu", storing_device="cpu", max_frames_per_traj=-1,
                          init_random_frames=init_random_frames)
    replay_buffer = TensorDictReplayBuffer(pin_memory=False, prefetch=2,
                                           storage=LazyTensorStorage(max_size=10_000, device="cpu"),
                                           batch_size=batch_size)
    loss_module = DQNLoss(value_network=model, loss_function="l2", delay_value=True)
    loss_module.make_value_estimator(gamma=0.99)
    loss_module = loss_module.to(device)
    target_net_updater = SoftUpdate(loss_module, eps=0.99)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=2.5e-4)
    test_env = make_env("cpu")

    collected_frames, q_losses, episode_rewards = 0, [], []
    for i, data in enumerate(collector):
        assert _no_private_keys(data) and data["next", "pf", "ess"].shape == (frames_per_batch, 1)
        assert _moves_like_the_grid(data)
        data = data.reshape(-1)
        current_frames = data.numel()
        replay_buffer.extend(data)
        collected_frames += current_frames
        greedy_module.step(current_frames)
        episode_rewards.append(data["next", "episode_reward"][data["next", "done"]])
        assert torch.isfinite(data["next", "observation"]).all()
        if collected_frames < init_random_frames:
            continue
        for _ in range(num_updates):
            sampled_tensordict = replay_buffer.sample(batch_size).to(device)
            loss_td = loss_module(sampled_tensordict)
            q_loss = loss_td["loss"]
            optimizer.zero_grad()
            q_loss.backward()
            optimizer.step()
            target_net_updater.step()
            q_losses.append(q_loss.detach())
        q_values = (data["action_value"] * data["action"]).sum().item() / frames_per_batch
        assert torch.isfinite(torch.tensor(q_values))
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            if i == 2 or collected_frames >= total_frames:
                model.eval()
                test_rewards = eval_model(model, test_env, num_episodes=2)
                model.train()
                assert torch.isfinite(test_rewards)
        collector.update_policy_weights_()
    collector.shutdown()
    test_env.close()

    assert collected_frames == total_frames and len(q_losses) == num_updates * total_frames // frames_per_batch
    assert all(torch.isfinite(q) for q in q_losses)
    assert sum(len(r) for r in episode_rewards) > 0  # episodes ended and RewardSum counted them
    sample = replay_buffer.sample(batch_size)
    assert ("pf", "ess") in sample.keys(True) and "measurement" in sample.keys() and _no_private_keys(sample)


# ----------------------------------------------------------------------------------------------
# PPO, in the shape of tutorials/sphinx-tutorials/coding_ppo.py
# ----------------------------------------------------------------------------------------------
def test_ppo_tutorial_with_the_filter_and_evaluation_rollouts():
    torch.manual_seed(0)
    device = "cpu"
    num_cells, lr, max_grad_norm = 32, 3e-4, 1.0
    frames_per_batch, total_frames = 200, 800
    sub_batch_size, num_epochs, clip_epsilon = 50, 2, 0.2
    gamma, lmbda, entropy_eps = 0.99, 0.95, 1e-4

    base_env = GridNavEnv(one_hot_actions=True, device=device)
    env = TransformedEnv(
        base_env,
        Compose(
            ParticleFilterTransform(num_particles=64),  # first: it filters the raw readings
            ObservationNorm(in_keys=["observation"]),  # normalises the filter's estimate
            DoubleToFloat(),  # the grid's observation is float32 already: no in_keys to convert
            StepCounter(),
        ),
    )
    env.transform[1].init_stats(num_iter=200, reduce_dim=0, cat_dim=0)
    assert env.transform[1].loc.shape == (2,)
    check_env_specs(env)
    rollout = env.rollout(3)
    assert rollout.batch_size[-1] <= 3

    actor_net = nn.Sequential(
        nn.LazyLinear(num_cells, device=device), nn.Tanh(),
        nn.LazyLinear(num_cells, device=device), nn.Tanh(),
        nn.LazyLinear(env.action_spec.shape[-1], device=device),
    )
    policy_module = TensorDictModule(actor_net, in_keys=["observation"], out_keys=["logits"])
    policy_module = ProbabilisticActor(module=policy_module, spec=env.action_spec, in_keys=["logits"],
                                       distribution_class=OneHotCategorical, return_log_prob=True)
    value_net = nn.Sequential(
        nn.LazyLinear(num_cells, device=device), nn.Tanh(),
        nn.LazyLinear(num_cells, device=device), nn.Tanh(),
        nn.LazyLinear(1, device=device),
    )
    value_module = ValueOperator(module=value_net, in_keys=["observation"])
    policy_module(env.reset())
    value_module(env.reset())

    collector = Collector(env, policy_module, frames_per_batch=frames_per_batch, total_frames=total_frames,
                          split_trajs=False, device=device)
    replay_buffer = ReplayBuffer(storage=LazyTensorStorage(frames_per_batch), sampler=SamplerWithoutReplacement())
    advantage_module = GAE(gamma=gamma, lmbda=lmbda, value_network=value_module, average_gae=True)
    loss_module = ClipPPOLoss(actor_network=policy_module, critic_network=value_module, clip_epsilon=clip_epsilon,
                              entropy_bonus=bool(entropy_eps), entropy_coeff=entropy_eps, critic_coeff=1.0,
                              loss_critic_type="smooth_l1")
    optim = torch.optim.Adam(loss_module.parameters(), lr)

    logs, previous, continued = {"reward": [], "eval reward (sum)": []}, None, 0
    for tensordict_data in collector:
        assert _no_private_keys(tensordict_data) and _moves_like_the_grid(tensordict_data)
        if previous is not None:
            # the evaluation rollout below ran on this same env: the collector's episode (env state and
            # filter) goes on where its last batch stopped, unless that episode had ended
            if not bool(previous[-1]["next", "done"]):
                for key in ("true_state", "target_index", "episode_steps", "measurement", ("pf", "log_evidence")):
                    assert torch.equal(tensordict_data[0][key], previous[-1]["next", key]), key
                continued += 1
        previous = tensordict_data
        for _ in range(num_epochs):
            with torch.no_grad():
                advantage_module(tensordict_data)
            data_view = tensordict_data.reshape(-1)
            replay_buffer.extend(data_view.cpu())
            for _ in range(frames_per_batch // sub_batch_size):
                subdata = replay_buffer.sample(sub_batch_size)
                loss_vals = loss_module(subdata.to(device))
                loss_value = loss_vals["loss_objective"] + loss_vals["loss_critic"] + loss_vals["loss_entropy"]
                assert torch.isfinite(loss_value)
                loss_value.backward()
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), max_grad_norm)
                optim.step()
                optim.zero_grad()
        logs["reward"].append(tensordict_data["next", "reward"].mean().item())
        # evaluate between batches, on the collector's env, as the tutorial does
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            eval_rollout = env.rollout(1000, policy_module)
            logs["eval reward (sum)"].append(eval_rollout["next", "reward"].sum().item())
            assert eval_rollout["step_count"].max().item() <= base_env.max_steps
            del eval_rollout
    collector.shutdown()
    assert len(logs["reward"]) == total_frames // frames_per_batch and continued >= 1
    assert all(torch.isfinite(torch.tensor(v)).all() for v in logs.values())

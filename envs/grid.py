"""Grid navigation along a wave path: the paper's Q-learning task.

An agent at ``s = (x, y)`` in ``[0, 12]^2`` moves ``s' = s + v (cos th, sin th) + eta`` with one of
8 headings x 3 speeds (24 discrete actions) and ``eta ~ N(0, sigma_p^2 I)``. It should visit, in
order, the nodes of a sinusoid from (4, 4) to (11.4, 11.4) (each a 0.8 x 0.8 target square); it
sees only a noisy measurement of its position:

* ``obs_model="radar"``: range and bearing from a radar site at the origin (range noise 0.07,
  bearing noise 0.05 rad); ``observation`` is the reading inverted to (x, y), ``radar`` the raw
  reading the filters' likelihood uses;
* ``obs_model="cartesian"``: ``z = s + eps``, ``eps ~ N(0, sigma_z^2 I)`` (linear-Gaussian).

Rewards (from the true state): entering the next node's square ``100 / (d + 0.1)`` with ``d`` the
distance to the node after it; leaving the domain ``-50 000`` (terminated); 3 steps without a hit
``-10 x`` the distance to the final target (the counter restarts); entering the final square
``+8000`` (terminated, a success). Truncated after 100 steps. All numbers: ``configs/grid.yaml``.

Choices where the paper is silent (documented here, configurable in the config):
* the final square counts as success whatever nodes were hit before (``require_all_nodes=False``);
  it pays only the final reward, not also the guiding reward;
* per step the checks run in the order: left the domain, reached the final square, hit the next
  node, idle counter;
* the start and the filters' prior are ``N(start, sigma_p^2 I)``.

Keys: ``observation`` (measured position, what an unfiltered agent uses), ``radar`` (radar model
only), ``true_state`` (for evaluation and plots only, not for the policy), ``target_index`` (the
next node), ``success``, ``idle_steps`` (steps since the last hit), ``episode_steps``.

The env is stateless in TorchRL's sense (as its pendulum tutorial): the episode state is the four
keys ``true_state`` ``[*B, 2]``, ``target_index`` ``[*B]``, ``idle_steps`` ``[*B, 1]`` and
``episode_steps`` ``[*B, 1]``, registered in both the observation and the state spec; ``step(td)``
continues from the state in ``td``, so a rollout, a collector and a checkpoint of the last
tensordict all carry it. The env object holds only its noise generator, ``env.generator`` (a
``torch.Generator`` seeded by ``seed=`` or :meth:`set_seed`; without either, by one draw of torch's
global RNG, so ``torch.manual_seed`` makes an unseeded env reproducible).

Any batch shape works: ``GridNavEnv()`` is one unbatched episode (TorchRL's convention),
``batch_size=4`` or ``[4]`` four, ``[2, 3]`` six.

Example::

    >>> from envs.grid import GridNavEnv
    >>> env = GridNavEnv(batch_size=[4], seed=0)
    >>> td = env.rollout(10, break_when_any_done=False)
    >>> td["next", "observation"].shape, td["next", "episode_steps"].shape
    (torch.Size([4, 10, 2]), torch.Size([4, 10, 1]))
    >>> GridNavEnv().reset()["true_state"].shape
    torch.Size([2])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

import configs
from torchpf import rng
from torchpf.models import (
    GaussianPrior,
    LinearGaussianDynamics,
    LinearGaussianObservation,
    RangeBearingObservation,
    StateSpaceModel,
    wrap_angle,
)

OBS_MODELS = ("radar", "cartesian")


def wave_path(start, end, amplitude: float, periods: float, spacing: float, domain, target_size: float,
              resolution: int = 4001) -> np.ndarray:
    """Nodes ``[K, 2]`` along the sinusoid, every ~``spacing`` of arc length, clipped into the domain.

    The curve is ``start + t (end - start) + amplitude sin(2 pi periods t) n``, ``n`` the unit normal
    of the diagonal, ``t`` in ``[0, 1]``; nodes are equally spaced in arc length (the count rounds
    ``length / spacing``) and clipped so every target square lies inside the domain.
    """
    start, end = np.asarray(start, float), np.asarray(end, float)
    direction = end - start
    normal = np.array([-direction[1], direction[0]]) / np.linalg.norm(direction)
    t = np.linspace(0.0, 1.0, resolution)
    curve = start + t[:, None] * direction + (amplitude * np.sin(2 * np.pi * periods * t))[:, None] * normal
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
    count = max(2, int(round(arc[-1] / spacing)) + 1)
    at = np.linspace(0.0, arc[-1], count)
    nodes = np.stack([np.interp(at, arc, curve[:, 0]), np.interp(at, arc, curve[:, 1])], axis=1)
    half = target_size / 2.0
    return np.clip(nodes, domain[0] + half, domain[1] - half)


class GridModel(StateSpaceModel):
    """The grid env's state-space model: ``s' = s + u + eta`` with ``u`` the action's displacement.

    ``control(td)`` maps the action (index ``[*B]``/``[*B, 1]`` or one-hot ``[*B, A]``) to ``u``.
    """

    def __init__(self, prior, dynamics, observation, observation_key, displacements: Tensor):
        super().__init__(prior, dynamics, observation, observation_key=observation_key)
        self.register_buffer("displacements", displacements)

    def control(self, tensordict) -> Tensor:
        action = action_index(tensordict.get("action"), self.displacements.shape[0], tensordict.batch_dims)
        return self.displacements[action]


def action_index(action: Tensor, num_actions: int, batch_dims: int) -> Tensor:
    """Action indices ``[*B]`` from an index ``[*B]``/``[*B, 1]`` or a one-hot ``[*B, num_actions]``.

    ``batch_dims`` (the length of ``*B``) tells the forms apart.
    """
    if action.dim() == batch_dims + 1 and action.shape[-1] == num_actions and num_actions > 1:
        idx = action.long().argmax(-1)
    elif action.dim() == batch_dims + 1 and action.shape[-1] == 1:
        idx = action.squeeze(-1).long()
    elif action.dim() == batch_dims:
        idx = action.long()
    else:
        raise ValueError(f"action of shape {tuple(action.shape)} is neither indices [*B] or [*B, 1] nor "
                         f"one-hot [*B, {num_actions}] for a batch of {batch_dims} dims")
    if (idx < 0).any() or (idx >= num_actions).any():
        raise ValueError(f"action indices must lie in [0, {num_actions}), got {idx.unique().tolist()[:8]}")
    return idx


STATE_KEYS = ("true_state", "target_index", "idle_steps", "episode_steps")


def as_batch_size(batch_size) -> torch.Size:
    """``[]``, an int ``B`` or a sequence of positive ints -> ``torch.Size``; ValueError otherwise."""
    if isinstance(batch_size, int) and not isinstance(batch_size, bool):
        batch_size = [batch_size]
    try:
        size = torch.Size(batch_size)
    except (TypeError, ValueError):
        raise ValueError(f"batch_size must be [], an int or a sequence of ints, got {batch_size!r}") from None
    if any(b <= 0 for b in size):
        raise ValueError(f"batch_size must have positive dims, got {list(size)}")
    return size


def read_state(env: EnvBase, tensordict: TensorDictBase, keys) -> list[Tensor]:
    """The episode-state entries ``keys`` of ``tensordict``; a KeyError naming the missing ones (a step
    without a reset)."""
    values = [tensordict.get(k, None) for k in keys]
    if any(v is None for v in values):
        missing = [k for k, v in zip(keys, values) if v is None]
        raise KeyError(f"{type(env).__name__}.step: the tensordict lacks the episode state {missing}; call "
                       "env.reset() and pass its output (with the action set) on")
    return values


class GridNavEnv(EnvBase):
    """Batched grid navigation (see the module docstring); every argument defaults to ``configs/grid.yaml``.

    Args:
        batch_size: the episodes' batch shape: ``[]`` (default, one episode), an int ``B``, ``[B]``, ``[B1, B2]``.
        obs_model: ``"radar"`` or ``"cartesian"``.
        obs_sigma, range_sigma, bearing_sigma, process_sigma: noise scales (> 0).
        radar_site: the radar's position.
        require_all_nodes: success needs every node hit in order first.
        one_hot_actions: a ``OneHot(24)`` action spec (for ``QValueActor``) instead of ``Categorical(24)``;
            either form of action is accepted by ``step`` whatever the spec.
        config: a dict (or config name) replacing ``configs/grid.yaml``.
        seed: seed of ``env.generator`` (``None``: one draw of torch's global RNG).
    """

    batch_locked = True

    def __init__(self, batch_size: Sequence[int] | int = (), obs_model: str | None = None,
                 obs_sigma: float | None = None, process_sigma: float | None = None,
                 range_sigma: float | None = None, bearing_sigma: float | None = None,
                 radar_site=None, require_all_nodes: bool | None = None, max_steps: int | None = None,
                 one_hot_actions: bool = False, config: dict | str | None = None,
                 device: str | torch.device = "cpu", seed: int | None = None):
        cfg = dict(configs.load("grid") if config is None else
                   (configs.load(config) if isinstance(config, str) else config))
        for key, value in dict(obs_model=obs_model, obs_sigma=obs_sigma, process_sigma=process_sigma,
                               range_sigma=range_sigma, bearing_sigma=bearing_sigma, radar_site=radar_site,
                               require_all_nodes=require_all_nodes, max_steps=max_steps).items():
            if value is not None:
                cfg[key] = value
        batch_size = as_batch_size(batch_size)
        super().__init__(batch_size=batch_size, device=device)
        self.config = cfg
        self._validate(cfg)
        self.obs_model = cfg["obs_model"]
        dev = self.device
        f32 = torch.float32

        self.lo, self.hi = map(float, cfg["domain"])
        self.start = torch.tensor(cfg["start"], dtype=f32, device=dev)
        headings = torch.arange(int(cfg["headings"]), dtype=f32) * (2 * math.pi / int(cfg["headings"]))
        speeds = torch.tensor(cfg["speeds"], dtype=f32)
        # action a = speed_index * headings + heading_index
        self.displacements = (speeds[:, None, None] * torch.stack([headings.cos(), headings.sin()], -1)
                              ).reshape(-1, 2).to(dev)
        self.num_actions = self.displacements.shape[0]
        p = cfg["path"]
        self.target_size = float(p["target_size"])
        self.nodes = torch.tensor(wave_path(p["start"], p["end"], p["amplitude"], p["periods"], p["node_spacing"],
                                            cfg["domain"], self.target_size), dtype=f32, device=dev)
        self.num_nodes = self.nodes.shape[0]
        self.rewards = {k: float(v) for k, v in cfg["rewards"].items()}
        self.idle_steps = int(cfg["rewards"]["idle_steps"])
        self.max_steps = int(cfg["max_steps"])
        self.require_all_nodes = bool(cfg["require_all_nodes"])
        self.process_sigma = float(cfg["process_sigma"])
        self.obs_sigma = float(cfg["obs_sigma"])
        self.range_sigma = float(cfg["range_sigma"])
        self.bearing_sigma = float(cfg["bearing_sigma"])
        self.radar_site = torch.tensor(cfg["radar_site"], dtype=f32, device=dev)
        self._model = self.state_space_model().to(dev)

        self.generator = torch.Generator(device=dev)
        self._set_seed(seed)

        shape = tuple(batch_size)
        pos_spec = Unbounded(shape=(*shape, 2), dtype=f32, device=dev)
        obs = {"observation": pos_spec.clone(), "true_state": pos_spec.clone(),
               "target_index": Bounded(low=0, high=self.num_nodes, shape=shape, dtype=torch.int64, device=dev),
               "idle_steps": Bounded(low=0, high=self.idle_steps, shape=(*shape, 1), dtype=torch.int64, device=dev),
               "episode_steps": Bounded(low=0, high=self.max_steps, shape=(*shape, 1), dtype=torch.int64,
                                        device=dev),
               "success": Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=dev)}
        if self.obs_model == "radar":
            obs["radar"] = pos_spec.clone()
        self.observation_spec = Composite(obs, shape=shape, device=dev)
        self.state_spec = Composite({k: obs[k].clone() for k in STATE_KEYS}, shape=shape, device=dev)
        self.action_spec = (OneHot(self.num_actions, shape=(*shape, self.num_actions), device=dev)
                            if one_hot_actions else Categorical(self.num_actions, shape=shape, device=dev))
        self.reward_spec = Unbounded(shape=(*shape, 1), dtype=f32, device=dev)
        done = Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(done=done.clone(), terminated=done.clone(), truncated=done.clone(),
                                   shape=shape, device=dev)

    # -- configuration --------------------------------------------------------------------------
    @staticmethod
    def _validate(cfg: dict) -> None:
        if cfg["obs_model"] not in OBS_MODELS:
            raise ValueError(f"obs_model must be one of {OBS_MODELS}, got {cfg['obs_model']!r}")
        for key in ("obs_sigma", "process_sigma", "range_sigma", "bearing_sigma"):
            v = cfg[key]
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{key} must be a finite number > 0, got {v!r}")
        lo, hi = cfg["domain"]
        if not lo < hi:
            raise ValueError(f"domain must be [lo, hi] with lo < hi, got {cfg['domain']!r}")
        sx, sy = cfg["start"]
        if not (lo <= sx <= hi and lo <= sy <= hi):
            raise ValueError(f"start {cfg['start']!r} lies outside the domain [{lo}, {hi}]^2")
        speeds = cfg["speeds"]
        if not speeds or any((not isinstance(v, (int, float))) or v <= 0 for v in speeds):
            raise ValueError(f"speeds must be a non-empty list of numbers > 0, got {speeds!r}")
        if int(cfg["headings"]) <= 0:
            raise ValueError(f"headings must be > 0, got {cfg['headings']!r}")
        if int(cfg["max_steps"]) <= 0:
            raise ValueError(f"max_steps must be > 0, got {cfg['max_steps']!r}")
        if float(cfg["path"]["target_size"]) <= 0 or float(cfg["path"]["node_spacing"]) <= 0:
            raise ValueError(f"path target_size and node_spacing must be > 0, got {cfg['path']!r}")

    def state_space_model(self) -> GridModel:
        """The :mod:`torchpf.models` model of exactly these dynamics, this sensor and this start."""
        prior = GaussianPrior(self.start.cpu(), self.process_sigma)
        dynamics = LinearGaussianDynamics(2, self.process_sigma)
        if self.obs_model == "radar":
            obs = RangeBearingObservation(self.range_sigma, self.bearing_sigma, self.radar_site.cpu())
            key = "radar"
        else:
            obs = LinearGaussianObservation(2, self.obs_sigma)
            key = "observation"
        return GridModel(prior, dynamics, obs, key, self.displacements.cpu()).to(self.device)

    # -- the env --------------------------------------------------------------------------------
    def _observe(self, pos: Tensor) -> dict[str, Tensor]:
        """Noisy readings of the true positions ``pos [*B, 2]`` (one draw from ``self.generator``)."""
        if self.obs_model == "radar":
            radar = self._model.observation.sample(pos, generator=self.generator)
            radar = torch.stack([radar[..., 0], wrap_angle(radar[..., 1])], -1)
            return {"observation": self._model.observation.invert(radar), "radar": radar}
        return {"observation": self._model.observation.sample(pos, generator=self.generator)}

    def _in_square(self, pos: Tensor, node_index: Tensor) -> Tensor:
        node = self.nodes[node_index.clamp(max=self.num_nodes - 1)]
        return ((pos - node).abs() <= self.target_size / 2).all(-1)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # Every row gets a fresh episode; on a partial reset (a "_reset" mask) TorchRL's reset keeps the
        # rows not masked from the tensordict passed in, so their state is never touched.
        shape, dev = self.batch_size, self.device
        pos = self._model.prior.sample(shape, generator=self.generator)
        count = torch.zeros((*shape, 1), dtype=torch.int64, device=dev)
        false = torch.zeros((*shape, 1), dtype=torch.bool, device=dev)
        return TensorDict({**self._observe(pos), "true_state": pos,
                           "target_index": torch.zeros(shape, dtype=torch.int64, device=dev),
                           "idle_steps": count, "episode_steps": count.clone(), "success": false,
                           "done": false.clone(), "terminated": false.clone(), "truncated": false.clone()},
                          batch_size=shape, device=dev)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        pos, target, idle, steps = read_state(self, tensordict, STATE_KEYS)
        r = self.rewards
        shape = self.batch_size
        idle, steps = idle.reshape(shape), steps + 1
        action = action_index(tensordict.get("action"), self.num_actions, len(shape))
        noise = rng.randn(pos.shape, self.generator, device=pos.device)
        pos = pos + self.displacements[action] + self.process_sigma * noise

        outside = ((pos < self.lo) | (pos > self.hi)).any(-1)
        last = self.num_nodes - 1
        final_reached = self._in_square(pos, torch.full_like(target, last))
        if self.require_all_nodes:
            final_reached = final_reached & (target == last)
        final_reached = final_reached & ~outside
        hit = self._in_square(pos, target) & ~outside & ~final_reached
        new_target = torch.where(hit, target + 1, target).clamp(max=last)
        idle = torch.where(hit, torch.zeros_like(idle), idle + 1)
        idle_penalty = (idle >= self.idle_steps) & ~outside & ~final_reached
        idle = torch.where(idle_penalty, torch.zeros_like(idle), idle)

        to_next, to_final = pos - self.nodes[new_target], pos - self.nodes[last]
        reward = torch.zeros_like(pos[..., 0])
        reward = torch.where(hit, r["hit_numerator"] / (torch.hypot(to_next[..., 0], to_next[..., 1])
                                                        + r["hit_offset"]), reward)
        reward = torch.where(idle_penalty, r["idle_factor"] * torch.hypot(to_final[..., 0], to_final[..., 1]),
                             reward)
        reward = torch.where(final_reached, r["final"], reward)
        reward = torch.where(outside, r["out_of_domain"], reward)

        terminated = (outside | final_reached).unsqueeze(-1)
        truncated = (steps >= self.max_steps) & ~terminated
        return TensorDict({**self._observe(pos), "true_state": pos, "target_index": new_target,
                           "idle_steps": idle.unsqueeze(-1), "episode_steps": steps,
                           "success": final_reached.unsqueeze(-1), "reward": reward.unsqueeze(-1),
                           "done": terminated | truncated, "terminated": terminated, "truncated": truncated},
                          batch_size=shape, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self.generator = rng.seeded(self.generator, seed)

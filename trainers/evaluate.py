"""The grid task's env set-up and its batched greedy evaluation, shared by the grid trainers.

:func:`make_grid_env` builds ``GridNavEnv`` with the filter a trainer's ``--filter`` names;
:func:`evaluate` runs one fresh episode in every row of such an env at once under a policy
(``td -> action [B]``), with no resets, and returns the success rate with its Wilson interval,
the mean return and the first row's path.

    >>> env = make_grid_env({"obs_model": "cartesian"}, "kf", num_envs=64, seed=0)
    >>> result = evaluate(env, lambda td: torch.zeros(64, dtype=torch.long))
    >>> sorted(result)[:3]
    ['ci95', 'episodes', 'mean_return']
"""

from __future__ import annotations

import torch

from envs.grid import GridNavEnv
from trainers.stats import wilson_interval

FILTERS = ("none", "pf", "kf")


def make_grid_env(env_config: dict, filter_name: str, num_envs: int, seed: int, num_particles: int = 500,
                  device: str | torch.device = "cpu"):
    """``GridNavEnv(batch_size=[num_envs], **env_config)`` seeded with ``seed``, wrapped in the filter named by
    ``filter_name``: ``none`` (the raw measurement), ``pf`` (:class:`torchpf.ParticleFilterTransform` with
    ``num_particles``) or ``kf`` (:class:`torchpf.KalmanFilterTransform`, extended under the radar model);
    the filter's own generator is seeded with ``seed + 1``."""
    if filter_name not in FILTERS:
        raise ValueError(f"filter must be one of {FILTERS}, got {filter_name!r}")
    base = GridNavEnv(batch_size=[num_envs], device=device, seed=seed, **env_config)
    if filter_name == "none":
        return base
    from torchrl.envs import TransformedEnv

    from torchpf import KalmanFilterTransform, ParticleFilterTransform

    transform = (ParticleFilterTransform(num_particles=num_particles, seed=seed + 1) if filter_name == "pf"
                 else KalmanFilterTransform(seed=seed + 1))
    return TransformedEnv(base, transform)


def base_env(env) -> GridNavEnv:
    """The ``GridNavEnv`` under an env built by :func:`make_grid_env`."""
    return getattr(env, "base_env", env)


@torch.no_grad()
def evaluate(env, policy, confidence: float = 0.95) -> dict:
    """One fresh episode per row of ``env`` (``[B]``) under ``policy(td) -> action [B]``, all rows at once.

    A row stops counting once its episode is done (the env's own truncation ends every episode). Returns
    ``episodes``, ``successes``, ``success_rate``, ``ci95`` (Wilson), ``mean_return`` and ``path``: the
    first row's true positions and what its agent saw (``observation``), with its outcome.
    """
    grid = base_env(env)
    n = int(grid.batch_size[0])
    finished = torch.zeros(n, dtype=torch.bool, device=grid.device)
    success = torch.zeros_like(finished)
    ret = torch.zeros(n, dtype=torch.float64, device=grid.device)
    td = env.reset()
    path_true, path_seen = [td["true_state"][0].tolist()], [td["observation"][0].tolist()]
    for _ in range(grid.max_steps):
        td["action"] = policy(td)
        nxt = env.step(td)["next"]
        live = ~finished
        ret += torch.where(live, nxt["reward"].squeeze(-1).double(), torch.zeros_like(ret))
        success |= live & nxt["success"].squeeze(-1)
        if bool(live[0]):
            path_true.append(nxt["true_state"][0].tolist())
            path_seen.append(nxt["observation"][0].tolist())
        finished |= nxt["done"].squeeze(-1)
        if bool(finished.all()):
            break
        td = nxt
    k = int(success.sum())
    lo, hi = wilson_interval(k, n, confidence)
    return {"episodes": n, "successes": k, "success_rate": k / n, "ci95": [lo, hi], "mean_return": float(ret.mean()),
            "path": {"true": path_true, "observation": path_seen, "success": bool(success[0])}}

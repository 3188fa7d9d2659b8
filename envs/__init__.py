"""TorchRL environments of the paper's two tasks, batched on tensors and headless.

* :class:`envs.grid.GridNavEnv` - grid navigation along a wave path (the Q-learning task).
* :class:`envs.car.CarEnv` - a car with five radars on a track (the NEAT task).

Each env has ``state_space_model()``: the :mod:`torchpf.models` model of its own dynamics and
sensor, which is all a filter learns about the env.
"""

from envs.grid import GridNavEnv

__all__ = ["GridNavEnv"]

try:  # the car env lands separately; the grid env must not depend on it
    from envs.car import CarEnv  # noqa: F401

    __all__.append("CarEnv")
except ImportError:  # pragma: no cover
    pass

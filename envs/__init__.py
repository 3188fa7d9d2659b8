"""TorchRL environments of the paper's two tasks, batched on tensors and headless.

* :class:`envs.grid.GridNavEnv` - grid navigation along a wave path (the Q-learning task).
* :class:`envs.car.CarEnv` - a car with five radars on a track (the NEAT task).

Each env has ``state_space_model()``: the :mod:`torchpf.models` model of its own dynamics and
sensor, which is all a filter learns about the env.
"""

from envs.car import CarEnv
from envs.grid import GridNavEnv
from envs.tracks import Track

__all__ = ["CarEnv", "GridNavEnv", "Track"]

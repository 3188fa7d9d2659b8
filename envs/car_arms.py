"""The car task's arms: what the agent reads as its 5 radar inputs, each a TorchRL env built by one factory.

An experiment on the car compares filters against the controls that tell filtering apart from the rest:

* ``none``: the raw noisy readings (what the paper's unfiltered agent sees);
* ``oracle``: the true readings (``true_radar``): the upper bound of any estimator;
* ``dead-reckoning``: the pose filter's knowledge without its measurement update
  (:class:`envs.car_models.DeadReckoningModel`): rays cast from the pose integrated from the start with
  the commanded controls. A pose filter's gain over ``none`` on a car that follows its own model exactly
  is this arm's gain;
* ``pf``: the paper's filter, one particle filter per radar (:class:`envs.car_models.RadarFilterModel`);
* ``pose``: Monte Carlo localisation on the filter's map (:class:`envs.car_models.PoseFilterModel`);
* ``kf``: the per-radar Kalman filter under the per-radar filter's prediction.

:func:`car_env` builds the env of an arm; every env it returns writes the agent's input to
``observation`` and, where that is not the raw reading, keeps the raw reading in ``measurement``::

    >>> from envs.car_arms import car_env
    >>> env = car_env("oracle", 4, distance_noise=25.0, seed=0)
    >>> td = env.rollout(3, break_when_any_done=False)
    >>> bool((td["next", "observation"] == td["next", "true_radar"]).all())
    True
"""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.envs import EnvBase, Transform, TransformedEnv

from envs.car import CarEnv
from envs.car_models import RadarFilterModel
from torchpf.transforms import KalmanFilterTransform, ParticleFilterTransform

ARMS = ("none", "oracle", "dead-reckoning", "pf", "pose", "kf")


class TrueReadings(Transform):
    """The true readings as the agent's input: ``observation`` <- ``true_radar``, the raw reading kept in
    ``measurement`` (as the filter transforms keep it)."""

    def __init__(self):
        super().__init__(in_keys=["true_radar"], out_keys=["observation"])

    def _true_readings(self, td: TensorDictBase) -> TensorDictBase:
        td.set("measurement", td.get("observation"))
        return td.set("observation", td.get("true_radar").clone())

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._true_readings(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._true_readings(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        observation_spec["measurement"] = observation_spec["observation"].clone()
        return observation_spec


def car_env(arm: str, batch_size, **car_kwargs) -> EnvBase:
    """A :class:`envs.car.CarEnv` of ``batch_size`` cars (``car_kwargs``: its constructor's) whose
    ``observation`` is ``arm``'s input (one of :data:`ARMS`)."""
    if arm not in ARMS:
        raise ValueError(f"arm must be one of {list(ARMS)}, got {arm!r}")
    env = CarEnv(batch_size=batch_size, **car_kwargs)
    if arm == "none":
        return env
    if arm == "oracle":
        return TransformedEnv(env, TrueReadings())
    if arm == "kf":
        return TransformedEnv(env, KalmanFilterTransform(model=RadarFilterModel(env)))
    model = env.state_space_model({"pf": "radar"}.get(arm, arm))
    return TransformedEnv(env, ParticleFilterTransform(model=model, num_particles=model.num_particles))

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
* ``kf``: the per-radar Kalman filter under the per-radar filter's prediction;
* ``learned``: the per-radar particle filter with a prediction learned from recorded drives through the
  differentiable filter (:class:`envs.car_models.LearnedRadarFilterModel`, trained by
  ``python -m trainers.radar_model``; ``radar_model=`` names its ``model.pt``).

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
from envs.car_models import LearnedRadarFilterModel, RadarFilterModel, load_learned_dynamics
from torchpf.transforms import KalmanFilterTransform, ParticleFilterTransform

ARMS = ("none", "oracle", "dead-reckoning", "pf", "pose", "kf", "learned")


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


def car_env(arm: str, batch_size, radar_model=None, **car_kwargs) -> EnvBase:
    """A :class:`envs.car.CarEnv` of ``batch_size`` cars (``car_kwargs``: its constructor's) whose
    ``observation`` is ``arm``'s input (one of :data:`ARMS`); ``radar_model``: the ``model.pt`` of the
    ``learned`` arm (read as data only)."""
    if arm not in ARMS:
        raise ValueError(f"arm must be one of {list(ARMS)}, got {arm!r}")
    if (arm == "learned") != (radar_model is not None):
        raise ValueError(f"radar_model= is the learned arm's model file, and that arm needs it; got arm {arm!r} "
                         f"with radar_model {radar_model!r}")
    state = None if radar_model is None else load_learned_dynamics(radar_model)  # a bad file fails before the env
    env = CarEnv(batch_size=batch_size, **car_kwargs)
    if arm == "learned":
        model = LearnedRadarFilterModel(env, state)
        return TransformedEnv(env, ParticleFilterTransform(model=model, num_particles=model.num_particles))
    if arm == "none":
        return env
    if arm == "oracle":
        return TransformedEnv(env, TrueReadings())
    if arm == "kf":
        return TransformedEnv(env, KalmanFilterTransform(model=RadarFilterModel(env)))
    model = env.state_space_model({"pf": "radar"}.get(arm, arm))
    return TransformedEnv(env, ParticleFilterTransform(model=model, num_particles=model.num_particles))

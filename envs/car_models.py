"""The car task's filter models: what ``envs.car.CarEnv.state_space_model`` returns.

Kept apart from the env, as a state-space model is kept apart from the filter that runs it: the env
simulates, these describe it to a filter, knowing only what the agent knows (the commanded controls,
the readings, the map and the start area).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from envs.car import CarEnv, action_index
from envs.tracks import _cfg, constant
from torchpf import rng
from torchpf.models import (
    AdditiveGaussianDynamics,
    GaussianPrior,
    LinearGaussianObservation,
    OptimalProposalModel,
    StateSpaceModel,
    wrap_angle,
)


def _observation_sigma(fcfg: dict, env: CarEnv) -> float:
    return math.sqrt(fcfg["sigma_floor"] ** 2 + env.distance_noise ** 2 + (fcfg["px_per_deg"] * env.angle_noise) ** 2)


class _CarControl(nn.Module):
    """Shared control hook: (turn rad, new speed) from the action and the pre-step ``speed``."""

    def _setup_control(self, env: CarEnv) -> None:
        self.turn, self.speed_step = env.turn, env.speed_step
        self.min_speed, self.max_speed = env.min_speed, env.max_speed
        self.register_buffer("_controls", env._controls.cpu().clone(), persistent=False)  # (turn, speed change)

    def car_control(self, tensordict) -> Tensor:
        action = tensordict.get("action")
        speed = tensordict.get("speed")                                          # [*B, 1]
        if action.dtype != torch.int64 or action.shape != speed.shape[:-1]:
            action = action_index(action, tensordict.batch_dims).reshape(speed.shape[:-1])
        control = self._controls.index_select(0, action.reshape(-1)).reshape(*speed.shape[:-1], 2)
        v = (speed + control[..., 1:]).clamp_(self.min_speed, self.max_speed)
        return torch.cat([control[..., :1], v], -1)


class ReadingPrior(nn.Module):
    """Particles around the first reading, ``N(z, sigma^2)`` (uniform on ``[0, max]`` without one). The
    particle filter also re-seeds a radar's cloud from it where a step collapses (``uses_observation``)."""

    uses_observation = True

    def __init__(self, sigma: float, max_length: float):
        super().__init__()
        self.sigma, self.max_length = float(sigma), float(max_length)
        self.state_dim = 1

    def sample(self, shape, generator=None, observation: Tensor | None = None) -> Tensor:
        if observation is None:
            return self.max_length * rng.rand((*shape, 1), generator)
        eps = rng.randn((*shape, 1), generator, device=observation.device, dtype=observation.dtype)
        return observation.unsqueeze(-2) + self.sigma * eps

    def moments(self, batch_shape, observation: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The same prior as a Gaussian for the Kalman filter: mean ``[*B, 1]``, covariance ``[*B, 1, 1]``
        (without a reading, the mean and variance of the uniform)."""
        if observation is None:
            mean, var = torch.full((*batch_shape, 1), self.max_length / 2.0), self.max_length ** 2 / 12.0
        else:
            mean, var = observation.clone(), self.sigma ** 2
        return mean, torch.full((*mean.shape, 1), var, dtype=mean.dtype, device=mean.device)


class LocalWallDynamics(nn.Module):
    """Turn-aware prediction of the 5 readings (see the module docstring): particles ``[*B, 5, N, 1]``,
    or the Kalman filter's means ``[*B, 5, 1]``.

    ``control [*B, 5, 2]`` = (turn rad, speed px) of the step. Noise per radar: ``N(0, process^2 +
    turn^2)`` with the turn term on turning steps only (``process_sigma``, ``turn_sigma``: ``[5]``).

    With the local walls fixed by the current estimates, each predicted reading is an affine function
    of the reading before (its hit point slides along the wall): :meth:`jacobian` is its slope, so the
    per-radar Kalman filter under this prediction is an exact 1-D Kalman filter for that step.
    """

    def __init__(self, angles: Tensor, max_length: float, process_sigma: float, turn_sigma: float):
        super().__init__()
        self.register_buffer("angles", angles.clone())
        self.max_length = float(max_length)
        n = angles.numel()
        if n != 5:
            raise ValueError(f"the local-wall prediction pairs the 5 radars (-90, -45, 0, 45, 90 deg), got {n} angles")
        self.register_buffer("process_sigma", torch.as_tensor(process_sigma, dtype=torch.float32).expand(n).clone())
        self.register_buffer("turn_sigma", torch.as_tensor(turn_sigma, dtype=torch.float32).expand(n).clone())
        self.state_dim = 1
        # which rays' hit points span each ray's wall: the right pair (0, 1), the left pair (3, 4); the front
        # ray (2) always takes the wall facing it
        self.register_buffer("_wall_from", torch.tensor([0, 0, 0, 3, 3]), persistent=False)
        self.register_buffer("_wall_to", torch.tensor([1, 1, 1, 4, 4]), persistent=False)
        self.register_buffer("_pair", torch.tensor([1, 0, 2, 4, 3]), persistent=False)
        self.register_buffer("_front", torch.tensor([False, False, True, False, False]), persistent=False)

    def mean(self, states: Tensor, control: Tensor) -> Tensor:
        particles = states.dim() > control.dim()                 # [*B, 5, N, 1], else the KF's [*B, 5, 1]
        s = self._intersect(states[..., 0] if particles else states, control)[0]
        return s.unsqueeze(-1) if particles else s

    def jacobian(self, mean: Tensor, control: Tensor) -> Tensor:
        """``d mean / d state`` at the Kalman filter's means ``[*B, 5, 1]``: ``[*B, 5, 1, 1]``."""
        return self._intersect(mean, control, slope=True)[1].unsqueeze(-1)

    def covariance(self, control: Tensor) -> Tensor:
        """Process noise variance ``[*B, 5, 1, 1]`` of the step ``control``."""
        turning = control[..., 0:1] != constant(0.0, control.dtype, control.device)      # [*B, 5, 1]
        process = (self.process_sigma * self.process_sigma)[:, None]
        var = torch.where(turning, process + (self.turn_sigma * self.turn_sigma)[:, None], process)
        return var.unsqueeze(-1)

    def _intersect(self, d: Tensor, control: Tensor, slope: bool = False) -> tuple[Tensor, Tensor | None]:
        """Predicted readings ``[*B, 5, N]`` of readings ``d [*B, 5, N]``, and (``slope=True``) their slopes
        in ``d``."""
        def k(value):  # Python numbers as tensors: the same arithmetic, fewer ops
            return constant(value, d.dtype, d.device)

        alpha = self.angles.to(d.dtype)                          # [5]
        cos_a, sin_a = alpha.cos(), alpha.sin()
        m = d.sum(-1) / k(float(d.shape[-1]))                    # [*B, 5]: the local map (d.mean(-1))
        hit = m.unsqueeze(-2) * torch.stack([cos_a, sin_a])      # [*B, 2, 5]: hit points of the means, car frame
        # wall direction per ray, (x, y) planes: from one hit point of its pair to the other
        t = hit.index_select(-1, self._wall_to) - hit.index_select(-1, self._wall_from)
        far = m >= k(self.max_length - 1.0)
        degenerate = ((t * t).sum(-2) < k(1.0)) | far | far.index_select(-1, self._pair) | self._front
        # a degenerate pair (and the front ray) takes a wall facing the ray
        t = torch.where(degenerate.unsqueeze(-2), torch.stack([sin_a.neg(), cos_a]), t).unsqueeze(-1)
        tx, ty = t.unbind(-3)                                    # [*B, 5, 1] each
        turn, v = control[..., 0:1], control[..., 1:2]           # [*B, 5, 1]
        ox, oy = v * turn.cos(), v * turn.sin()                  # new origin (turn, then move)
        ray = alpha.unsqueeze(-1) + turn
        rx, ry = ray.cos(), ray.sin()
        px, py = d * cos_a.unsqueeze(-1), d * sin_a.unsqueeze(-1)
        den = rx * ty - ry * tx
        num = (px - ox) * ty - (py - oy) * tx
        ok = den.abs() > k(1e-3) * (t * t).sum(-3).sqrt()
        safe_den = torch.where(ok, den, k(1.0))
        s = torch.where(ok, num / safe_den, k(self.max_length))
        ds = None
        if slope:  # beyond the wall's reach (behind the car, or past max_length) the reading is max_length: flat
            inside = ok & (s >= k(0.0)) & (s <= k(self.max_length)) & (d < k(self.max_length - 1.0))
            ds = torch.where(inside, (cos_a.unsqueeze(-1) * ty - sin_a.unsqueeze(-1) * tx) / safe_den, k(0.0))
        # behind the car the wall is out of sight; a ray that saw nothing within range keeps seeing nothing
        s = torch.where((s < k(0.0)) | (d >= k(self.max_length - 1.0)), k(self.max_length), s)
        return s.clamp_(0.0, self.max_length), ds

    def sample(self, particles: Tensor, control: Tensor, generator=None) -> Tensor:
        mean = self.mean(particles, control)
        sigma = self.covariance(control).to(mean.dtype).sqrt()                # [*B, 5, 1, 1]
        eps = rng.randn(mean.shape, generator, device=mean.device, dtype=mean.dtype)
        return mean + sigma * eps


class RadarFilterModel(OptimalProposalModel, _CarControl):
    """One filter per radar (model ``batch_shape (5,)``, D = 1): the paper's filter, turn-aware.

    Linear-Gaussian given the local walls (see :class:`LocalWallDynamics`), so the particle filter draws
    from the optimal proposal (:class:`torchpf.models.OptimalProposalModel`): each particle moves toward
    the reading by the gain ``Q / (Q + R)``, so exact readings pass through (at zero noise ``R`` is the
    small ``sigma_floor``) and a prediction that misses never throws a finite reading away.
    ``KalmanFilterTransform()`` runs the matching per-radar Kalman filter: the baseline for the
    per-radar particle filter.
    """

    def __init__(self, env: CarEnv):
        fcfg = _cfg()["filter"]["radar"]
        sigma = _observation_sigma(fcfg, env)
        OptimalProposalModel.__init__(
            self,
            prior=ReadingPrior(sigma, env.max_length),
            dynamics=LocalWallDynamics(env.radar_angles.cpu(), env.max_length, fcfg["process_sigma"],
                                       fcfg["turn_sigma"]),
            observation=LinearGaussianObservation(1, sigma),
            observation_key="observation", batch_shape=(5,))
        self._setup_control(env)
        self.num_particles = int(fcfg["num_particles"])

    def measurement(self, tensordict) -> Tensor:
        return tensordict.get("observation").unsqueeze(-1)

    def control(self, tensordict) -> Tensor:
        u = self.car_control(tensordict)                      # [*B, 2]
        return u.unsqueeze(-2).expand(*u.shape[:-1], 5, 2)

    def output(self, estimate: Tensor) -> Tensor:
        return estimate.squeeze(-1)


class RayCastObservation(nn.Module):
    """``log p(z | pose)``: the 5 readings against rays cast from each particle on the filter's map
    (``env.filter_track``), each ``(1 - w) N(z; ray, sigma^2) + w U(0, max_length)``."""

    def __init__(self, env: CarEnv, sigma: float, outlier_weight: float):
        super().__init__()
        self.track, self.angles, self.max_length = env.filter_track, env.radar_angles, env.max_length
        self.sigma, self.outlier = float(sigma), float(outlier_weight)
        if not 0.0 <= self.outlier < 1.0:
            raise ValueError(f"outlier_weight must be in [0, 1), got {outlier_weight!r}")
        self.obs_dim = 5

    def predict(self, particles: Tensor) -> Tensor:
        a = particles[..., 2:3] + self.angles.to(particles.device, particles.dtype)
        return self.track.cast(particles[..., 0:1], particles[..., 1:2], a, self.max_length)

    def log_likelihood(self, observation: Tensor, particles: Tensor) -> Tensor:
        r = (observation.unsqueeze(-2) - self.predict(particles)) / self.sigma
        log_g = -0.5 * r.square() - math.log(self.sigma * math.sqrt(2 * math.pi)) + math.log1p(-self.outlier)
        if self.outlier > 0:
            log_g = torch.logaddexp(log_g, torch.full_like(log_g, math.log(self.outlier / self.max_length)))
        return log_g.sum(-1)


def start_pose(env: CarEnv) -> list[float]:
    """The nominal start (x, y, heading rad): the mean of the pose filters' prior."""
    return [env.start[0], env.start[1], math.radians(env.start_heading)]


def start_prior_sigma(fcfg: dict, env: CarEnv) -> tuple[float, float]:
    """The pose prior's sigmas (px, deg): the configured ones and the env's start spread, in quadrature. The
    filter knows how widely the start varies (its stated width), never where this episode's car started."""
    return (math.hypot(fcfg["prior_sigma_xy"], env.start_spread),
            math.hypot(fcfg["prior_sigma_heading"], env.start_heading_spread))


class PoseFilterModel(StateSpaceModel, _CarControl):
    """Monte Carlo localisation over (x, y, heading rad) on the filter's map (D = 3): ``env.filter_track``,
    which is the env's own map unless the env was built with a differing one.

    The prior is centred on the nominal start with :func:`start_prior_sigma`; the particles move by the
    commanded controls (the agent's turn and speed, not the car's actuation noise) plus process noise.
    """

    def __init__(self, env: CarEnv):
        fcfg = _cfg()["filter"]["pose"]
        xy, heading = start_prior_sigma(fcfg, env)
        prior = GaussianPrior(start_pose(env), [xy, xy, math.radians(heading)])
        dynamics = AdditiveGaussianDynamics(self._move, 3, [fcfg["process_sigma_xy"], fcfg["process_sigma_xy"],
                                                            math.radians(fcfg["process_sigma_heading"])])
        observation = RayCastObservation(env, _observation_sigma(fcfg, env), fcfg["outlier_weight"])
        StateSpaceModel.__init__(self, prior, dynamics, observation, observation_key="observation")
        self._setup_control(env)
        self.num_particles = int(fcfg["num_particles"])

    @staticmethod
    def _move(p: Tensor, u: Tensor) -> Tensor:
        turn, v = u[..., None, 0], u[..., None, 1]
        h = wrap_angle(p[..., 2] + turn)
        return torch.stack([p[..., 0] + v * h.cos(), p[..., 1] - v * h.sin(), h], -1)

    def estimate(self, particles: Tensor, weights: Tensor) -> Tensor:
        xy = (weights.unsqueeze(-1) * particles[..., :2]).sum(-2)
        h = torch.atan2((weights * particles[..., 2].sin()).sum(-1), (weights * particles[..., 2].cos()).sum(-1))
        return torch.cat([xy, h.unsqueeze(-1)], -1)

    def control(self, tensordict) -> Tensor:
        return self.car_control(tensordict)

    def output(self, estimate: Tensor) -> Tensor:
        return self.observation.predict(estimate.unsqueeze(-2)).squeeze(-2)



class PointPrior(nn.Module):
    """``s_0 = mean``: every particle at one point (``[D]``)."""

    def __init__(self, mean):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.get_default_dtype()).reshape(-1))
        self.state_dim = self.mean.shape[0]

    def sample(self, shape, generator=None, observation: Tensor | None = None) -> Tensor:
        return self.mean.expand(*shape, self.state_dim).clone()


class KinematicDynamics(nn.Module):
    """``s' = f(s, u)`` with no noise: the car's kinematics driven by the commanded controls."""

    def __init__(self, f, state_dim: int):
        super().__init__()
        self.f, self.state_dim = f, int(state_dim)

    def mean(self, particles: Tensor, control: Tensor) -> Tensor:
        return self.f(particles, control)

    def sample(self, particles: Tensor, control: Tensor, generator=None) -> Tensor:
        return self.f(particles, control)


class Unobserved(nn.Module):
    """A likelihood that says nothing: ``log p(z | s) = 0`` for every state (the measurement update off)."""

    def __init__(self, obs_dim: int):
        super().__init__()
        self.obs_dim = int(obs_dim)

    def log_likelihood(self, observation: Tensor, particles: Tensor) -> Tensor:
        return particles.new_zeros(particles.shape[:-1])


class DeadReckoningModel(StateSpaceModel, _CarControl):
    """Dead reckoning: the pose filter's knowledge without its measurement update (one particle, D = 3).

    The pose starts at the prior's mean (the nominal start), moves by the commanded controls with the same
    kinematics as :class:`PoseFilterModel` and no noise, and is never weighted by the readings; the net
    gets the 5 rays cast from it on the filter's map. It is the trivial estimator with the pose filter's
    knowledge: on a deterministic car from the nominal start it returns the true rays exactly, so a gain
    of the pose filter over no filter there is dead reckoning's, not filtering's. Run it with one particle
    (``num_particles`` is 1).
    """

    def __init__(self, env: CarEnv):
        StateSpaceModel.__init__(self, PointPrior(start_pose(env)), KinematicDynamics(PoseFilterModel._move, 3),
                                 Unobserved(5), observation_key="observation")
        self.rays = RayCastObservation(env, 1.0, 0.0)
        self._setup_control(env)
        self.num_particles = 1

    def control(self, tensordict) -> Tensor:
        return self.car_control(tensordict)

    def output(self, estimate: Tensor) -> Tensor:
        return self.rays.predict(estimate.unsqueeze(-2)).squeeze(-2)


# ----------------------------------------------------------------------------------------------
# A learned per-radar prediction: the hand-written one plus a small residual fitted from recorded drives
# ----------------------------------------------------------------------------------------------
LEARNED_FEATURES = (*(f"map {a}" for a in ("-90", "-45", "0", "45", "90")), "own reading",
                    *(f"radar {a}" for a in ("-90", "-45", "0", "45", "90")), "turn", "speed")


def _learned_shapes(hidden: int) -> dict[str, tuple[int, ...]]:
    """The keys of :class:`LearnedWallDynamics`' state dict and their shapes, for ``hidden`` units per layer."""
    f = len(LEARNED_FEATURES)
    return {"log_sigma": (2, 5), "max_correction": (), "feature_scale": (3,),
            "inputs.weight": (hidden, f), "inputs.bias": (hidden,), "hidden.weight": (hidden, hidden),
            "hidden.bias": (hidden,), "output.weight": (1, hidden), "output.bias": (1,),
            "wall.angles": (5,), "wall.process_sigma": (5,), "wall.turn_sigma": (5,)}


def check_learned_state(state_dict, where: str) -> int:
    """The hidden width of a :class:`LearnedWallDynamics` state dict; ``ValueError`` (one line, starting with
    ``where``) naming what is wrong when it is not one: not a mapping of tensors, a key missing or unexpected,
    a shape, a dtype or a value that is not finite."""
    if not isinstance(state_dict, dict) or not all(isinstance(k, str) for k in state_dict):
        raise ValueError(f"{where}: expected a state dict (a mapping of names to tensors), "
                         f"got {type(state_dict).__name__}")
    weight = state_dict.get("inputs.weight")
    hidden = int(weight.shape[0]) if isinstance(weight, Tensor) and weight.dim() == 2 else 0
    expected = _learned_shapes(max(hidden, 1))
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    if missing or unexpected:
        parts = ([f"missing key {missing[0]!r}" + (f" and {len(missing) - 1} more" if len(missing) > 1 else "")]
                 if missing else [])
        if unexpected:
            parts.append(f"unexpected key {unexpected[0]!r}"
                         + (f" and {len(unexpected) - 1} more" if len(unexpected) > 1 else ""))
        raise ValueError(f"{where}: not a LearnedWallDynamics state dict ({', '.join(parts)})")
    for key, shape in expected.items():
        value = state_dict[key]
        if not isinstance(value, Tensor) or not value.is_floating_point():
            raise ValueError(f"{where}: {key!r} must be a floating-point tensor, got {type(value).__name__}"
                             + (f" of {value.dtype}" if isinstance(value, Tensor) else ""))
        if tuple(value.shape) != shape:
            raise ValueError(f"{where}: {key!r} has shape {tuple(value.shape)}, expected {shape} "
                             f"(hidden width {hidden or 'unknown'})")
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{where}: {key!r} holds NaN or infinite values")
    if hidden < 1:
        raise ValueError(f"{where}: 'inputs.weight' has no hidden units")
    if not float(state_dict["max_correction"]) > 0 or not bool((state_dict["feature_scale"] > 0).all()):
        raise ValueError(f"{where}: 'max_correction' and 'feature_scale' must be > 0")
    return hidden


def load_learned_dynamics(path) -> dict[str, Tensor]:
    """The state dict of a :class:`LearnedWallDynamics` saved at ``path`` (``torch.save(dyn.state_dict())``).

    Read only with ``torch.load(path, weights_only=True)``, which refuses anything but tensors and plain
    values (a pickled object never runs); the keys, shapes and values are checked
    (:func:`check_learned_state`). Every failure is a one-line ``ValueError`` naming the file and what is wrong.
    """
    import pickle
    import re
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        what = f"a pickled {found.group(1)}" if found else "not what torch.load(weights_only=True) reads"
        raise ValueError(f"{path}: refused, it holds more than tensors and plain values ({what})") from None
    except Exception as exc:  # garbage bytes fail inside the unpickler in many ways (IndexError, struct.error...)
        first = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{path}: not a readable torch file ({first})") from None
    check_learned_state(state, str(path))
    return dict(state)


class LearnedWallDynamics(nn.Module):
    """:class:`LocalWallDynamics`' prediction plus a learned residual, with learned process noise: the per-radar
    prediction fitted from recorded drives (``trainers.radar_model``) through the differentiable filter.

    Same interface as :class:`LocalWallDynamics`: particles ``[*B, 5, N, 1]`` or the Kalman filter's means
    ``[*B, 5, 1]``, ``control [*B, 5, 2]`` = (turn rad, new speed px).

    ``mean = clamp(wall + max_correction * tanh(mlp(x)), 0, max_length)``, where ``wall`` is the hand-written
    turn-aware prediction and ``mlp`` a 2-hidden-layer tanh net whose inputs ``x`` (:data:`LEARNED_FEATURES`)
    are, for each particle: the car's 5 current estimates (the local map: each radar's mean over its
    particles, as the hand-written prediction reads it) over the max range, the particle's own reading over
    the max range, the radar's one-hot index, the turn over one turn step and the speed over the max speed
    (``feature_scale`` = those three scales). The first layer is applied in parts (the map, index and
    control once per car and radar, the own reading per particle), which is that layer on the concatenated
    input. The output layer starts at zero, so an untrained model predicts exactly what
    :class:`LocalWallDynamics` does.

    Process noise: ``N(0, sigma^2)`` with ``sigma = exp(log_sigma[turning, radar])``, one learned value per
    radar on straight steps and one on turning steps, starting at the hand-written ``process_sigma`` and
    ``hypot(process_sigma, turn_sigma)``.

    :meth:`jacobian` is the hand-written prediction's slope plus the residual's derivative in the particle's
    own reading (autograd), both with the local walls held fixed, as :class:`LocalWallDynamics` defines its
    slope; so the per-radar Kalman filter can run this prediction too (an extended Kalman filter for it).

    The state dict (what ``model.pt`` holds): the net's weights, ``log_sigma [2, 5]``, ``max_correction``,
    ``feature_scale [3]`` and the hand-written prediction's buffers (``wall.*``).
    """

    def __init__(self, angles: Tensor, max_length: float, process_sigma, turn_sigma, turn_step: float,
                 max_speed: float, hidden: int = 32, max_correction: float = 30.0):
        super().__init__()
        if isinstance(hidden, bool) or not isinstance(hidden, int) or hidden < 1:
            raise ValueError(f"hidden must be a positive int, got {hidden!r}")
        if not (isinstance(max_correction, (int, float)) and math.isfinite(max_correction) and max_correction > 0):
            raise ValueError(f"max_correction must be a finite number of px > 0, got {max_correction!r}")
        if not (turn_step > 0 and max_speed > 0 and max_length > 0):
            raise ValueError(f"turn_step, max_speed and max_length must be > 0, got {turn_step!r}, {max_speed!r}, "
                             f"{max_length!r}")
        self.wall = LocalWallDynamics(angles, max_length, process_sigma, turn_sigma)
        self.max_length = float(max_length)
        self.state_dim = 1
        straight = self.wall.process_sigma.clone()
        turning = torch.hypot(straight, self.wall.turn_sigma)
        self.log_sigma = nn.Parameter(torch.stack([straight, turning]).log())      # [2, 5]: straight, turning
        self.register_buffer("max_correction", torch.tensor(float(max_correction)))
        self.register_buffer("feature_scale", torch.tensor([float(max_length), float(turn_step), float(max_speed)]))
        self.inputs = nn.Linear(len(LEARNED_FEATURES), hidden)
        self.hidden = nn.Linear(hidden, hidden)
        self.output = nn.Linear(hidden, 1)
        nn.init.zeros_(self.output.weight)
        nn.init.zeros_(self.output.bias)

    def residual(self, d: Tensor, local_map: Tensor, control: Tensor) -> Tensor:
        """The correction ``[*B, 5, N]`` (px) of readings ``d [*B, 5, N]`` given the local map ``[*B, 5]`` (the
        radars' mean readings) and ``control [*B, 5, 2]``."""
        w = self.inputs.weight.to(d.dtype)                                   # [H, 13]
        scale = self.feature_scale.to(d.dtype)
        per_car = (local_map / scale[0]) @ w[:, 0:5].mT                      # [*B, H]: the map
        per_radar = (per_car.unsqueeze(-2) + w[:, 6:11].mT                   # [*B, 5, H]: one-hot radar index
                     + (control[..., 0:1] / scale[1]) * w[:, 11] + (control[..., 1:2] / scale[2]) * w[:, 12]
                     + self.inputs.bias.to(d.dtype))
        h = torch.tanh(per_radar.unsqueeze(-2) + (d / scale[0]).unsqueeze(-1) * w[:, 5])   # [*B, 5, N, H]
        h = torch.tanh(nn.functional.linear(h, self.hidden.weight.to(d.dtype), self.hidden.bias.to(d.dtype)))
        out = nn.functional.linear(h, self.output.weight.to(d.dtype), self.output.bias.to(d.dtype)).squeeze(-1)
        return self.max_correction.to(d.dtype) * torch.tanh(out)

    def _predict(self, d: Tensor, control: Tensor) -> Tensor:
        """Predicted readings ``[*B, 5, N]`` of readings ``d [*B, 5, N]``."""
        wall = self.wall._intersect(d, control)[0]
        local_map = d.sum(-1) / float(d.shape[-1])                         # as LocalWallDynamics: d.mean(-1)
        return (wall + self.residual(d, local_map, control)).clamp(0.0, self.max_length)

    def mean(self, states: Tensor, control: Tensor) -> Tensor:
        particles = states.dim() > control.dim()                 # [*B, 5, N, 1], else the KF's [*B, 5, 1]
        s = self._predict(states[..., 0] if particles else states, control)
        return s.unsqueeze(-1) if particles else s

    def jacobian(self, mean: Tensor, control: Tensor) -> Tensor:
        """``d mean / d state`` at the Kalman filter's means ``[*B, 5, 1]``: ``[*B, 5, 1, 1]``, the local walls
        (and the net's map input) held fixed; zero where the clamp to ``[0, max_length]`` is active."""
        fixed = mean.detach()
        slope = self.wall.jacobian(fixed, control)[..., 0]               # [*B, 5, 1]
        with torch.enable_grad():
            own = fixed.clone().requires_grad_(True)
            r = self.residual(own, fixed[..., 0], control.detach())
            (dr,) = torch.autograd.grad(r.sum(), own)
        wall = self.wall._intersect(fixed, control)[0]
        inside = ((wall + r.detach()) > 0.0) & ((wall + r.detach()) < self.max_length)
        return torch.where(inside, slope + dr, torch.zeros_like(slope)).unsqueeze(-1)

    def covariance(self, control: Tensor) -> Tensor:
        """Process noise variance ``[*B, 5, 1, 1]`` of the step ``control``: the learned straight or turning
        sigma of each radar."""
        turning = control[..., 0:1] != constant(0.0, control.dtype, control.device)      # [*B, 5, 1]
        var = (2.0 * self.log_sigma).exp().to(control.dtype)                              # [2, 5]
        return torch.where(turning, var[1][:, None], var[0][:, None]).unsqueeze(-1)

    def sample(self, particles: Tensor, control: Tensor, generator=None) -> Tensor:
        mean = self.mean(particles, control)
        sigma = self.covariance(control).to(mean.dtype).sqrt()                # [*B, 5, 1, 1]
        eps = rng.randn(mean.shape, generator, device=mean.device, dtype=mean.dtype)
        return mean + sigma * eps


class LearnedRadarFilterModel(RadarFilterModel):
    """:class:`RadarFilterModel` (the same prior, sensor, optimal proposal, controls and 30 particles) with the
    learned prediction :class:`LearnedWallDynamics` in place of the hand-written one.

    ``state_dict``: a trained :class:`LearnedWallDynamics` state dict (as :func:`load_learned_dynamics` reads
    it); ``None``: an untrained one (zero residual, the hand-written noise), ``hidden`` units per layer, whose
    corrections are bounded by ``max_correction`` px. The radar angles must be this env's.
    """

    def __init__(self, env: CarEnv, state_dict: dict | None = None, hidden: int = 32, max_correction: float = 30.0):
        super().__init__(env)
        wall = self.dynamics
        if state_dict is not None:
            hidden = check_learned_state(state_dict, "LearnedRadarFilterModel state_dict")
            max_correction = float(state_dict["max_correction"])
        self.dynamics = LearnedWallDynamics(wall.angles, wall.max_length, wall.process_sigma, wall.turn_sigma,
                                            env.turn, env.max_speed, hidden, max_correction)
        if state_dict is not None:
            angles = state_dict["wall.angles"].to(wall.angles)
            if not torch.allclose(angles, wall.angles, atol=1e-6):
                raise ValueError(f"LearnedRadarFilterModel state_dict: trained for radar angles "
                                 f"{torch.rad2deg(angles).tolist()} deg, this env has "
                                 f"{torch.rad2deg(wall.angles).tolist()}")
            self.dynamics.load_state_dict(state_dict)

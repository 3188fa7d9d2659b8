"""The car-with-radars task (paper Sec. "Car Navigation (NEAT)", Appendix B).

A batch-locked TorchRL env: independent cars (any batch shape ``*B``: ``[]``, the default, is one
car) on one :class:`envs.tracks.Track`, stepped as tensors with no window. Per step each car
applies one of 4 actions (``0`` turn left 10 deg, ``1`` turn right 10 deg, ``2`` slow down
2 px/step (min 12), ``3`` speed up 2 (max from the config)),
moves ``speed`` px along its new heading, crashes (``terminated``) when any corner of its 40 x 40 px
square lies on a border pixel, and reads 5 radars at -90, -45, 0, 45, 90 deg (max 300 px) with
angle noise ``angle_noise`` (deg, on each ray's direction) and distance noise ``distance_noise``
(px, on each reading; readings are not clipped). Episodes end after ``max_steps`` (``truncated``).

Keys: ``observation`` ``[*B, 5]`` the noisy readings (what the net sees), ``true_radar`` ``[*B, 5]``,
``pose`` ``[*B, 4]`` = (x, y, heading deg, speed) (evaluation only), ``speed`` ``[*B, 1]`` (odometry
the filters may use), ``progress`` ``[*B, 1]`` px along the centre line since the start (laps
included, negative when driving backwards), ``best_progress`` ``[*B, 1]`` the furthest progress so
far, ``checkpoints`` ``[*B, 1]`` passed, ``laps`` ``[*B, 1]``, ``distance`` ``[*B, 1]`` px travelled,
``episode_steps`` ``[*B, 1]``. Reward = progress gained this step + ``checkpoint_bonus`` per new
checkpoint, so the episode return is the NEAT fitness of the paper's car task (it grows with laps
and speed and does not saturate). A checkpoint counts once, the first time the car's furthest
progress passes it.

State: the env is stateless in TorchRL's sense (as its pendulum tutorial). The episode state is
``pose``, ``progress``, ``best_progress``, ``distance``, ``checkpoints`` and ``episode_steps``,
registered in both the observation and the state spec; ``step(td)`` continues from the state in
``td``, so a rollout, a collector and a checkpoint of the last tensordict all carry it. The env
object holds only the track and its noise generator ``env.generator`` (seeded by ``seed=`` or
:meth:`set_seed`; without either, by one draw of torch's global RNG). A
:class:`torchpf.rng.BlockGenerators` there gives each block of cars its own generator.

Heading convention: image pixels (x right, y down); heading 0 points to +x, positive headings
turn left (counter-clockwise on screen); ``pose`` holds degrees wrapped to [-180, 180).

Actions: ``Categorical(4)`` indices ``[*B]`` or ``[*B, 1]``, or one-hot ``[*B, 4]`` (the argmax is used).

Filters (``env.state_space_model(kind=...)``, used by ``torchpf.ParticleFilterTransform``):

* ``"radar"`` (the paper's): 5 independent filters per car (model ``batch_shape (5,)``, state = one
  reading, 30 particles each). The prediction is turn-aware: each filter's particles are hit points
  on a local wall whose direction comes from the current estimates of the neighbouring ray on the
  same side (-90 with -45, 45 with 90; the front ray assumes a wall facing it); the car's known
  motion (turn, then ``speed`` px) is dead-reckoned and the new ray is intersected with that wall.
  Process noise is larger on turning steps. It needs no map and no pose.
* ``"pose"`` (beyond the paper): Monte Carlo localisation. Particles over (x, y, heading) start at
  the known start pose, move by the known controls, and are weighted by comparing the 5 readings
  with rays cast from each particle on the known map (Gaussian plus a uniform outlier component).
  The net then gets the 5 rays cast from the estimated pose. The car's motion is deterministic, so
  this filter's prediction is nearly exact: it can remove most of the noise.

Example::

    >>> from envs.car import CarEnv
    >>> env = CarEnv(batch_size=[8], angle_noise=10.0, distance_noise=25.0, seed=0)
    >>> td = env.rollout(20, break_when_any_done=False)
    >>> td["next", "observation"].shape, td["next", "reward"].shape
    (torch.Size([8, 20, 5]), torch.Size([8, 20, 1]))
    >>> from torchrl.envs import TransformedEnv
    >>> from torchpf import KalmanFilterTransform, ParticleFilterTransform
    >>> penv = TransformedEnv(CarEnv(batch_size=[8], distance_noise=25.0),
    ...                       ParticleFilterTransform(num_particles=30, seed=0))
    >>> td = penv.rollout(5, break_when_any_done=False)
    >>> td["next", "measurement"].shape, td["next", "pf", "ess"].shape
    (torch.Size([8, 5, 5]), torch.Size([8, 5, 5]))
    >>> kenv = TransformedEnv(CarEnv(distance_noise=25.0), KalmanFilterTransform())  # one car, 5 Kalman filters
    >>> kenv.rollout(5, break_when_any_done=False)["next", "kf", "log_evidence"].shape
    torch.Size([5, 5])
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs.grid import as_batch_size, read_state
from envs.tracks import Track, constant
from envs.tracks import _cfg as _track_cfg
from torchpf import rng
from torchpf.models import (
    AdditiveGaussianDynamics,
    GaussianPrior,
    LinearGaussianObservation,
    StateSpaceModel,
    wrap_angle,
)

NUM_ACTIONS = 4
LEFT, RIGHT, SLOWER, FASTER = range(NUM_ACTIONS)
STATE_KEYS = ("pose", "progress", "best_progress", "distance", "checkpoints", "episode_steps")


def _cfg() -> dict:
    return _track_cfg()


def _nonneg(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number >= 0, got {value!r}") from None
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return v


def resolve_track(track, start=None, start_heading=None) -> Track:
    """``"default"``, a built-in name, a :class:`Track` or a map image path -> a :class:`Track`.

    A map image is built with its progress measured from ``start`` / ``start_heading`` (the car's centre in
    px, deg; default the config's ``map.start``, the tutorial's), see :meth:`Track.from_png`; a built-in or
    a given :class:`Track` keeps its own, and the env measures progress from its own start on it.
    """
    if isinstance(track, Track):
        return track
    if isinstance(track, (str, Path)):
        name = str(track)
        cfg = _cfg()
        if name == "default":
            name = cfg["track"]["default"]
        if name in cfg["track"]["shapes"]:
            return Track.builtin(name)
        if Path(name).suffix.lower() == ".png" or Path(name).is_file():
            return Track.from_png(name, start=start, start_heading=start_heading)
        raise ValueError(f"track must be 'default', a built-in name {sorted(cfg['track']['shapes'])}, "
                         f"a Track or a PNG path; got {track!r}")
    raise ValueError(f"track must be 'default', a built-in name, a Track or a PNG path; got {track!r}")


def action_index(action: Tensor, batch_dims: int = 1) -> Tensor:
    """Action indices ``[*B]`` from indices ``[*B]`` / ``[*B, 1]`` or a one-hot ``[*B, 4]`` (argmax);
    ``batch_dims`` (the length of ``*B``) tells the forms apart."""
    if action.dim() == batch_dims + 1 and action.shape[-1] == NUM_ACTIONS:
        return action.argmax(-1)
    if action.dim() == batch_dims + 1 and action.shape[-1] == 1:
        action = action.squeeze(-1)
    if action.dim() != batch_dims:
        raise ValueError(f"action of shape {tuple(action.shape)} is neither indices [*B] or [*B, 1] nor one-hot "
                         f"[*B, {NUM_ACTIONS}] for a batch of {batch_dims} dims")
    a = action.long()
    if action.is_floating_point() and bool((a != action).any()):
        raise ValueError("action must hold integer indices in 0..3 or a one-hot [*B, 4]")
    return a


class CarEnv(EnvBase):
    """``B`` cars with 5 noisy radars on a track; see the module docstring.

    Args:
        batch_size: the cars' batch shape: ``[]`` (default, one car), an int ``B``, ``[B]``, ``[B1, B2]``.
        track: ``"default"`` (the config's, ``"paper"``), a built-in name, a :class:`Track` or a PNG path.
        start: (x, y) px of the car's centre (default: the track's start), must be on the road.
        start_heading: deg (default: the track's).
        angle_noise: sigma_theta in deg on each ray's direction.
        distance_noise: sigma_d in px on each reading.
        max_speed, max_steps: default from ``configs/car.yaml``.
        device: where the tensors live.
        seed: seed of ``env.generator`` (``None``: one draw of torch's global RNG).
    """

    batch_locked = True

    def __init__(self, batch_size: Sequence[int] | int = (), track="default", start=None, start_heading=None,
                 angle_noise: float | None = None, distance_noise: float | None = None,
                 max_speed: float | None = None, max_steps: int | None = None, device=None,
                 seed: int | None = None):
        cfg = _cfg()
        bs = as_batch_size(batch_size)
        super().__init__(batch_size=bs, device=device)
        self.num_cars = bs.numel()
        dev = self.device if self.device is not None else torch.device("cpu")
        self._dev = dev

        self.track = resolve_track(track, start, start_heading).to(dev)
        car = cfg["car"]
        sx, sy = self.track.start if start is None else start
        self.start = self.track._check_start((sx, sy))
        self.start_heading = float(self.track.start_heading if start_heading is None else start_heading)
        if not math.isfinite(self.start_heading):
            raise ValueError(f"start_heading must be a finite number of degrees, got {start_heading!r}")
        self.angle_noise = _nonneg("angle_noise", cfg["noise"]["angle_noise"] if angle_noise is None else angle_noise)
        self.distance_noise = _nonneg("distance_noise",
                                      cfg["noise"]["distance_noise"] if distance_noise is None else distance_noise)
        self.car_size = float(car["size"])
        self.start_speed = float(car["start_speed"])
        self.min_speed = float(car["min_speed"])
        self.max_speed = _nonneg("max_speed", car["max_speed"] if max_speed is None else max_speed)
        if not self.min_speed <= self.start_speed <= self.max_speed:
            raise ValueError(f"max_speed must be >= the start speed {self.start_speed} (min {self.min_speed}), "
                             f"got {self.max_speed}")
        self.speed_step = float(car["speed_step"])
        self.turn = math.radians(float(car["turn_deg"]))
        max_steps = car["max_steps"] if max_steps is None else max_steps
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps <= 0:
            raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
        self.max_steps = max_steps
        self.radar_angles = torch.tensor(cfg["radar"]["angles_deg"], dtype=torch.float32, device=dev).deg2rad()
        self.max_length = float(cfg["radar"]["max_length"])
        self.checkpoint_bonus = float(cfg["reward"]["checkpoint_bonus"])
        corner = torch.tensor([45.0, 135.0, 225.0, 315.0], device=dev).deg2rad()
        self._corner_angles = corner
        self._corner_radius = self.car_size / 2.0 * math.sqrt(2.0)
        # the step's lookup tables: (turn rad, speed change px) of each action; the heading (deg -> rad) and
        # speed columns' scale; the car's centre and four corners as (angle from the heading, radius)
        turn32 = torch.tensor(self.turn, dtype=torch.float32).item()
        self._controls = torch.tensor([[turn32, 0.0], [-turn32, 0.0], [0.0, -self.speed_step],
                                       [0.0, self.speed_step]], dtype=torch.float32, device=dev)
        self._heading_speed_scale = torch.tensor([math.pi / 180.0, 1.0], dtype=torch.float32, device=dev)
        self._footprint_angles = torch.cat([corner.new_zeros(1), corner])
        radius = torch.tensor(self._corner_radius, dtype=torch.float32).item()
        self._footprint_radius = torch.tensor([0.0] + [radius] * 4, dtype=torch.float32, device=dev)

        x0 = torch.tensor([self.start[0]], device=dev)
        y0 = torch.tensor([self.start[1]], device=dev)
        h0 = torch.tensor([math.radians(self.start_heading)], device=dev)
        if bool(self._crashed(x0, y0, h0).any()):
            raise ValueError(f"the car's {self.car_size:.0f} px footprint at start {self.start} heading "
                             f"{self.start_heading} deg overlaps the border of track {self.track.name!r}")
        arc0 = self.track.arc_at(x0, y0)
        self._start_arc = float(arc0) if torch.isfinite(arc0).all() else 0.0

        self.generator = torch.Generator(device=dev)
        self._set_seed(seed)
        self._make_specs()

    # -- specs -----------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        b, dev = tuple(self.batch_size), self._dev
        f32 = torch.float32
        self.observation_spec = Composite(
            observation=Unbounded((*b, 5), dtype=f32, device=dev),
            true_radar=Unbounded((*b, 5), dtype=f32, device=dev),
            pose=Unbounded((*b, 4), dtype=f32, device=dev),
            speed=Unbounded((*b, 1), dtype=f32, device=dev),
            progress=Unbounded((*b, 1), dtype=f32, device=dev),
            best_progress=Unbounded((*b, 1), dtype=f32, device=dev),
            distance=Unbounded((*b, 1), dtype=f32, device=dev),
            checkpoints=Unbounded((*b, 1), dtype=torch.int64, device=dev),
            laps=Unbounded((*b, 1), dtype=torch.int64, device=dev),
            episode_steps=Bounded(0, self.max_steps, (*b, 1), dtype=torch.int64, device=dev),
            shape=b, device=dev)
        self.state_spec = Composite({k: self.observation_spec[k].clone() for k in STATE_KEYS}, shape=b, device=dev)
        self.action_spec = Categorical(NUM_ACTIONS, shape=b, dtype=torch.int64, device=dev)
        self.reward_spec = Unbounded((*b, 1), dtype=f32, device=dev)
        self.full_done_spec = Composite(
            done=Categorical(2, (*b, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, (*b, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, (*b, 1), dtype=torch.bool, device=dev),
            shape=b, device=dev)

    # -- physics ---------------------------------------------------------------------------------
    def _crashed(self, x: Tensor, y: Tensor, h: Tensor) -> Tensor:
        a = h.unsqueeze(-1) + self._corner_angles
        cx = x.unsqueeze(-1) + self._corner_radius * a.cos()
        cy = y.unsqueeze(-1) - self._corner_radius * a.sin()
        return self.track.is_border(cx, cy).any(-1)

    def cast(self, x: Tensor, y: Tensor, heading: Tensor, angle_noise: float = 0.0) -> Tensor:
        """The 5 radar distances ``[*S, 5]`` for poses ``[*S]`` (heading in rad), rays perturbed by
        ``N(0, angle_noise deg)`` each when ``angle_noise > 0`` (drawn from ``self.generator``)."""
        a = heading.unsqueeze(-1) + self.radar_angles
        if angle_noise > 0:
            a = a + math.radians(angle_noise) * rng.randn(a.shape, self.generator, device=a.device)
        return self.track.cast(x.unsqueeze(-1), y.unsqueeze(-1), a, self.max_length)

    def _ray_angles(self, h: Tensor) -> Tensor:
        """The radars' directions ``[*B, 5]`` at headings ``h [*B]`` (rad), then, with angle noise, the
        perturbed ones (``[*B, 10]``: the true and the noisy rays are cast together)."""
        a = h.unsqueeze(-1) + self.radar_angles
        if self.angle_noise > 0:
            noise = rng.randn(a.shape, self.generator, device=a.device)
            a = torch.cat([a, a + noise.mul_(constant(math.radians(self.angle_noise), a.dtype, a.device))], -1)
        return a

    def _readings(self, lengths: Tensor) -> tuple[Tensor, Tensor]:
        """(noisy, true) readings ``[*B, 5]`` from the cast of :meth:`_ray_angles`."""
        true = lengths[..., :5]
        noisy = lengths[..., 5:] if self.angle_noise > 0 else true
        if self.distance_noise > 0:
            noise = rng.randn(noisy.shape, self.generator, device=noisy.device)
            noisy = noisy + noise.mul_(constant(self.distance_noise, noisy.dtype, noisy.device))
        return noisy, true

    def _output(self, pose: Tensor, speed: Tensor, lengths: Tensor, progress: Tensor, best: Tensor,
                distance: Tensor, checkpoints: Tensor, steps: Tensor) -> TensorDict:
        """The observation tensordict: ``pose [*B, 4]`` (heading in deg), the cast of :meth:`_ray_angles` and
        ``speed`` and the counters (``[*B, 1]``)."""
        observation, true = self._readings(lengths)
        laps = torch.div(progress, constant(self.track.length, progress.dtype, progress.device),
                         rounding_mode="floor").long()
        return TensorDict({
            "observation": observation, "true_radar": true, "pose": pose, "speed": speed,
            "progress": progress, "best_progress": best, "distance": distance, "checkpoints": checkpoints,
            "laps": laps, "episode_steps": steps,
        }, batch_size=self.batch_size, device=self.device)

    # -- EnvBase hooks ---------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # Every row gets a fresh episode; on a partial reset (a "_reset" mask) TorchRL's reset keeps the
        # rows not masked from the tensordict passed in, so their state is never touched.
        shape, dev = self.batch_size, self._dev

        def full(value, dtype=torch.float32):
            return torch.full((*shape, 1), value, dtype=dtype, device=dev)

        heading = math.radians((self.start_heading + 180.0) % 360.0 - 180.0)
        pose = torch.tensor([self.start[0], self.start[1], 0.0, self.start_speed], dtype=torch.float32, device=dev)
        pose[2] = torch.rad2deg(torch.tensor(heading, dtype=torch.float32))
        pose = pose.expand(*shape, 4).clone()
        x, y = pose[..., 0], pose[..., 1]
        speed = pose[..., 3:].clone()
        lengths = self.track.cast(x.unsqueeze(-1), y.unsqueeze(-1), self._ray_angles(torch.full_like(x, heading)),
                                  self.max_length)
        zero = full(0.0)
        out = self._output(pose, speed, lengths, zero, zero.clone(), zero.clone(), full(0, torch.int64),
                           full(0, torch.int64))
        false = full(False, torch.bool)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        pose, progress, best, distance, checkpoints, steps = read_state(self, tensordict, STATE_KEYS)
        shape = self.batch_size
        action = tensordict.get("action")
        if action.dtype != torch.int64 or action.shape != shape:
            action = action_index(action, len(shape)).to(self._dev).reshape(shape)
        try:
            control = self._controls.index_select(0, action.reshape(-1))      # (turn, speed change)
        except IndexError:
            raise ValueError(f"actions must be indices in 0..{NUM_ACTIONS - 1}, "
                             f"got {action.unique().tolist()}") from None
        # turn, then move: heading wrapped to [-pi, pi), speed clamped, then `speed` px along the heading
        heading_speed = pose[..., 2:] * self._heading_speed_scale + control.reshape(*shape, 2)

        def k(value, like=heading_speed):  # Python numbers as tensors: the same arithmetic, fewer ops
            return constant(value, like.dtype, like.device)

        h = torch.remainder(heading_speed[..., 0] + k(math.pi), k(2.0 * math.pi)) - k(math.pi)  # wrap_angle
        v = heading_speed[..., 1:].clamp_(self.min_speed, self.max_speed)          # [*B, 1]
        # cos and -sin of the heading (column 0) and of the four corners' directions, as (x, y) planes
        a = h.unsqueeze(-1) + self._footprint_angles
        trig = torch.stack([a.cos(), a.sin().neg_()])                           # [2, *B, 5]
        centre = pose[..., :2].movedim(-1, 0) + v.squeeze(-1) * trig[..., 0]   # [2, *B]
        points = centre.unsqueeze(-1) + self._footprint_radius * trig          # centre and corners
        free, arc, lengths = self.track.probe(points, self._ray_angles(h), self.max_length)
        terminated = (free[..., 1:] == 0).any(-1, keepdim=True)                # a corner on the border

        # progress: the signed arc gained since the last on-road position (whose arc is the start's arc
        # plus the progress so far, modulo a lap); nothing is gained off the road (arc NaN)
        half = k(self.track.length / 2.0)
        ds = torch.remainder(arc.unsqueeze(-1) - (k(self._start_arc) + progress) + half, k(self.track.length)) - half
        ds = ds.nan_to_num_(nan=0.0)
        progress = progress + ds
        best = torch.maximum(best, progress)
        spacing = self.track.checkpoint_spacing
        passed = (torch.floor((k(self._start_arc) + best) / k(spacing))
                  - k(float(math.floor(self._start_arc / spacing)))).long()
        reward = ds + k(self.checkpoint_bonus) * (passed - checkpoints).float()

        steps = steps + k(1, steps)
        pose = torch.cat([centre.movedim(0, -1), (h * k(180.0 / math.pi)).unsqueeze(-1), v], -1)  # rad2deg
        out = self._output(pose, v, lengths, progress, best, distance + v, passed, steps)
        truncated = (steps >= k(self.max_steps, steps)) & ~terminated
        out.update({"reward": reward, "terminated": terminated, "truncated": truncated,
                    "done": terminated | truncated})
        return out

    def _set_seed(self, seed: int | None) -> None:
        self.generator = rng.seeded(self.generator, seed)

    # -- filters ---------------------------------------------------------------------------------
    def state_space_model(self, kind: str = "radar") -> StateSpaceModel:
        """The filter's model: ``"radar"`` (one PF per radar, the paper's) or ``"pose"`` (MCL).

        Sizes and noise scales come from ``configs/car.yaml`` (``filter``) and this env's noise.
        ``model.num_particles`` is the configured particle count (pass it to the filter/transform).
        """
        if kind == "radar":
            return RadarFilterModel(self)
        if kind == "pose":
            return PoseFilterModel(self)
        raise ValueError(f"kind must be 'radar' or 'pose', got {kind!r}")


# ----------------------------------------------------------------------------------------------
# Filter models
# ----------------------------------------------------------------------------------------------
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
    """Particles around the first reading, ``N(z, sigma^2)`` (uniform on ``[0, max]`` without one)."""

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
            inside = ok & (s >= k(0.0)) & (s <= k(self.max_length))
            ds = torch.where(inside, (cos_a.unsqueeze(-1) * ty - sin_a.unsqueeze(-1) * tx) / safe_den, k(0.0))
        s = torch.where(s < k(0.0), k(self.max_length), s)
        return s.clamp_(0.0, self.max_length), ds

    def sample(self, particles: Tensor, control: Tensor, generator=None) -> Tensor:
        mean = self.mean(particles, control)
        sigma = self.covariance(control).to(mean.dtype).sqrt()                # [*B, 5, 1, 1]
        eps = rng.randn(mean.shape, generator, device=mean.device, dtype=mean.dtype)
        return mean + sigma * eps


class RadarFilterModel(StateSpaceModel, _CarControl):
    """One filter per radar (model ``batch_shape (5,)``, D = 1): the paper's filter, turn-aware.

    Linear-Gaussian given the local walls (see :class:`LocalWallDynamics`), so
    ``KalmanFilterTransform()`` runs the matching per-radar Kalman filter: the baseline for the
    per-radar particle filter.
    """

    def __init__(self, env: CarEnv):
        fcfg = _cfg()["filter"]["radar"]
        sigma = _observation_sigma(fcfg, env)
        StateSpaceModel.__init__(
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
    """``log p(z | pose)``: the 5 readings against rays cast from each particle on the known map,
    each ``(1 - w) N(z; ray, sigma^2) + w U(0, max_length)``."""

    def __init__(self, env: CarEnv, sigma: float, outlier_weight: float):
        super().__init__()
        self.track, self.angles, self.max_length = env.track, env.radar_angles, env.max_length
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


class PoseFilterModel(StateSpaceModel, _CarControl):
    """Monte Carlo localisation over (x, y, heading rad) on the known map (D = 3)."""

    def __init__(self, env: CarEnv):
        fcfg = _cfg()["filter"]["pose"]
        mean = [env.start[0], env.start[1], math.radians(env.start_heading)]
        prior = GaussianPrior(mean, [fcfg["prior_sigma_xy"], fcfg["prior_sigma_xy"],
                                     math.radians(fcfg["prior_sigma_heading"])])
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


# ----------------------------------------------------------------------------------------------
# A scripted driver (tests, benchmarks, filter evaluation) and drawing
# ----------------------------------------------------------------------------------------------
def centering_policy(td: TensorDictBase, key: str = "true_radar", target_speed: float | None = None) -> Tensor:
    """A hand-written driver: steer toward the side with more room, hold ``target_speed``.

    Reads ``key`` (default the true radar: it is a driver for producing trajectories, not an agent).
    Returns action indices ``[B]``.
    """
    r = td.get(key)
    target = _cfg()["car"]["start_speed"] if target_speed is None else target_speed
    left, right = r[..., 3] + r[..., 4], r[..., 0] + r[..., 1]
    bias = left - right
    speed = td.get("speed")[..., 0]
    straight = bias.abs() < 0.15 * (left + right)
    # no action keeps the speed: on straights alternate between target and target + 2
    hold = torch.where(speed <= target, FASTER, SLOWER)
    return torch.where(straight, hold, torch.where(bias > 0, LEFT, RIGHT)).long()


class CenteringPolicy(TensorDictModuleBase):
    """:func:`centering_policy` as a TensorDict module (``env.rollout(T, policy=CenteringPolicy())``)."""

    def __init__(self, key: str = "true_radar", target_speed: float | None = None):
        super().__init__()
        self.key, self.target_speed = key, target_speed
        self.in_keys, self.out_keys = [key, "speed"], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set("action", centering_policy(tensordict, self.key, self.target_speed))


def plot_track(track: Track, trajectories=None, path="track.png", title: str | None = None,
               labels: Sequence[str] | None = None) -> Path:
    """Draw ``track`` (road, progress field, checkpoints, start, the car and its radars there) and car
    ``trajectories`` to a picture; see :func:`envs.render.draw_track`. Returns the path.

    ``trajectories``: a tensor/array ``[B, T, >=2]`` or ``[T, >=2]`` of (x, y, ...) (e.g. the
    ``pose`` key of a rollout), or a list of ``[T, >=2]`` arrays.
    """
    from envs.render import draw_track

    return draw_track(track, path, trajectories=trajectories, title=title, labels=labels)


if __name__ == "__main__":  # python -m envs.car --track PATH --render out.png [--winner FILE]
    from envs.render import main

    raise SystemExit(main())

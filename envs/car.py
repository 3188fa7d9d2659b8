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
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs.grid import as_batch_size, read_state
from envs.tracks import Track, constant
from envs.tracks import _cfg as _track_cfg
from torchpf import rng
from torchpf.models import (
    StateSpaceModel,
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
        from envs.car_models import PoseFilterModel, RadarFilterModel

        if kind == "radar":
            return RadarFilterModel(self)
        if kind == "pose":
            return PoseFilterModel(self)
        raise ValueError(f"kind must be 'radar' or 'pose', got {kind!r}")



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

"""The car-with-radars task (paper Sec. "Car Navigation (NEAT)", Appendix B).

A batch-locked TorchRL env: independent cars (any batch shape ``*B``: ``[]``, the default, is one
car) on one :class:`envs.tracks.Track`, stepped as tensors with no window. Per step each car
applies one of 4 actions (``0`` turn left 10 deg, ``1`` turn right 10 deg, ``2`` slow down
2 px/step (min 12), ``3`` speed up 2 (max from the config)),
moves ``speed`` px along its new heading, crashes (``terminated``) when any corner of its 40 x 40 px
square lies on a border pixel, and reads 5 radars at -90, -45, 0, 45, 90 deg (max 300 px) with
angle noise ``angle_noise`` (deg, on each ray's direction) and distance noise ``distance_noise``
(px, on each reading; readings are not clipped). Episodes end after ``max_steps`` (``truncated``).

The car and a filter's model of it: with the paper's settings the car is deterministic (fixed start, exact
actuation), so a filter that predicts with these kinematics from the known start is a perfect model of it. Six
knobs (``configs/car.yaml``: ``actuation``, ``random_start``, ``filter_map``; all 0 by default, and at 0 they
add no random draw and no op, so every trajectory stays bit for bit the paper setting's) make the car differ:

* ``heading_noise`` (deg): after the commanded turn the heading gets ``N(0, heading_noise^2)`` per car per step;
  it accumulates in the true pose.
* ``speed_noise`` (px): the car moves ``max(0, speed + N(0, speed_noise^2))`` px this step, a slip; the speed
  state stays the commanded one.
* ``start_spread`` (px, x and y) / ``start_heading_spread`` (deg): at every reset each car starts at the nominal
  start (``env.start``, ``env.start_heading``) plus Gaussian noise of these sigmas. ``random_start.candidates``
  draws per car are made at once and each car takes its first draw whose footprint (centre and corners) is clear
  of the border, or the nominal start when none is (so a large spread is slightly narrower than stated near
  walls). A filter's prior should have these widths (``env.start_spread``, ``env.start_heading_spread``).
* ``filter_map_shift`` ((dx, dy) whole px) / ``filter_map_blur`` (px): ``env.filter_track``, the map a map-based
  filter should use, is then the env's border moved and/or blurred (``env.track`` itself when both are 0).

Per step the draws from ``env.generator`` come in this order: heading noise, speed noise, ray-angle noise,
distance noise; at a reset: the start draws, then the readings' noise.

Keys: ``observation`` ``[*B, 5]`` the noisy readings (what the net sees), ``true_radar`` ``[*B, 5]``,
``pose`` ``[*B, 4]`` = (x, y, heading deg, speed) (evaluation only; the speed column is the commanded
speed), ``speed`` ``[*B, 1]`` the commanded speed (the start speed plus the commanded changes, clamped
to [min, max]: odometry the filters may use, the agent's own knowledge, never the true displacement
under ``speed_noise``), ``progress`` ``[*B, 1]`` px along the centre line since the start (laps
included, negative when driving backwards), ``best_progress`` ``[*B, 1]`` the furthest progress so
far, ``checkpoints`` ``[*B, 1]`` passed, ``laps`` ``[*B, 1]``, ``distance`` ``[*B, 1]`` px actually
travelled (the sum of the speeds unless ``speed_noise`` slips them), ``episode_steps`` ``[*B, 1]``.
With a random start (``start_spread`` or ``start_heading_spread`` > 0) there is one more key,
``start_arc`` ``[*B, 1]``: the arc (px along the centre line, in ``[0, lap)``) of each car's own start,
from which its progress is measured, so progress, laps and checkpoints start at 0 for every car and the
first step pays only the progress that step made (measured from the nominal start, a car drawn a few px
ahead or behind would be paid or charged its offset). Checkpoints fall at the same progress for every
car, that of a lap from the nominal start: a car is not paid for a lucky start.

Reward = progress gained this step + ``checkpoint_bonus`` per new
checkpoint, so the episode return is the NEAT fitness of the paper's car task (it grows with laps
and speed and does not saturate). A checkpoint counts once, the first time the car's furthest
progress passes it.

State: the env is stateless in TorchRL's sense (as its pendulum tutorial). The episode state is
``pose``, ``progress``, ``best_progress``, ``distance``, ``checkpoints`` and ``episode_steps``
(``STATE_KEYS``, and ``start_arc`` with a random start), registered in both the
observation and the state spec; ``step(td)`` continues from the state in
``td``, so a rollout, a collector and a checkpoint of the last tensordict all carry it. The env
object holds only the track and its noise generator ``env.generator`` (seeded by ``seed=`` or
:meth:`set_seed`; without either, by one draw of torch's global RNG). A
:class:`torchpf.rng.BlockGenerators` there gives each block of cars its own generator.

Heading convention: image pixels (x right, y down); heading 0 points to +x, positive headings
turn left (counter-clockwise on screen); ``pose`` holds degrees wrapped to [-180, 180).

Actions: ``Categorical(4)`` indices ``[*B]`` or ``[*B, 1]``, or one-hot ``[*B, 4]`` (the argmax is used).

Filters (``env.state_space_model(kind=...)``, used by ``torchpf.ParticleFilterTransform``; the models are in
:mod:`envs.car_models`, and :mod:`envs.car_arms` builds each arm's env with its controls):

* ``"radar"`` (the paper's): 5 independent filters per car (model ``batch_shape (5,)``, state = one
  reading, 30 particles each). The prediction is turn-aware: each filter's particles are hit points
  on a local wall whose direction comes from the current estimates of the neighbouring ray on the
  same side (-90 with -45, 45 with 90; the front ray assumes a wall facing it); the car's commanded
  motion (turn, then ``speed`` px) is dead-reckoned and the new ray is intersected with that wall.
  Process noise is larger on turning steps. It draws from the optimal proposal, so exact readings
  pass through. It needs no map and no pose.
* ``"pose"`` (beyond the paper): Monte Carlo localisation. Particles over (x, y, heading) start around
  the nominal start (the prior's width covers the start spread), move by the commanded controls, and
  are weighted by comparing the 5 readings with rays cast from each particle on the filter's map
  (Gaussian plus a uniform outlier component). The net then gets the 5 rays cast from the estimated
  pose.
* ``"dead-reckoning"``: the pose filter without its measurement update, one pose integrated from the
  nominal start with the commanded controls. With the knobs above at 0 the car follows this model
  exactly, so dead reckoning returns the true rays: a pose filter's gain there is dead reckoning's,
  and filtering shows only against it, on a car with actuation noise or a random start.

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

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs import maps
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
START_ARC_KEY = "start_arc"  # one more state key with a random start: each car's arc at its start (px)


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


def _shift(name: str, value) -> tuple[int, int]:
    """A ``(dx, dy)`` pair of whole px (ints, or floats with integer values)."""
    try:
        if isinstance(value, (str, bytes)):
            raise TypeError
        parts = [float(v) for v in value]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (dx, dy) pair of whole px, got {value!r}") from None
    if len(parts) != 2:
        raise ValueError(f"{name} must be a (dx, dy) pair of whole px (2 values), got {len(parts)}: {value!r}")
    if not all(math.isfinite(p) and p == math.floor(p) for p in parts):
        raise ValueError(f"{name} must hold two finite whole numbers of px, got {value!r}")
    return int(parts[0]), int(parts[1])


def resolve_track(track, start=None, start_heading=None) -> Track:
    """``"default"``, a built-in name, a shipped map's name (:mod:`envs.maps`: ``"tutorial"``), a :class:`Track`
    or a map image path -> a :class:`Track`.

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
        if name in maps.NAMES:
            return Track.from_png(maps.path(name), start=start, start_heading=start_heading)
        if Path(name).suffix.lower() == ".png" or Path(name).is_file():
            return Track.from_png(name, start=start, start_heading=start_heading)
        raise ValueError(f"track must be 'default', a built-in name {sorted(cfg['track']['shapes'])}, a shipped "
                         f"map {list(maps.NAMES)}, a Track or a PNG path; got {track!r}")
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
        heading_noise: deg, sigma of the heading's per-step noise after the commanded turn.
        speed_noise: px, sigma of the per-step slip of the distance moved (the commanded speed is kept).
        start_spread: px, sigma of each reset's start x and y about the nominal start.
        start_heading_spread: deg, sigma of each reset's start heading about the nominal one.
        filter_map_shift: (dx, dy) whole px, the shift of :attr:`filter_track`'s border from the env's.
        filter_map_blur: px, sigma of the Gaussian blur of :attr:`filter_track`'s border.

    The last six (the car's deviations from any filter's model, module docstring) default to
    ``configs/car.yaml`` (``actuation``, ``random_start``, ``filter_map``), all 0 there.
    """

    batch_locked = True

    def __init__(self, batch_size: Sequence[int] | int = (), track="default", start=None, start_heading=None,
                 angle_noise: float | None = None, distance_noise: float | None = None,
                 max_speed: float | None = None, max_steps: int | None = None, device=None,
                 seed: int | None = None, heading_noise: float | None = None, speed_noise: float | None = None,
                 start_spread: float | None = None, start_heading_spread: float | None = None,
                 filter_map_shift: Sequence[int] | None = None, filter_map_blur: float | None = None):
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
        self._mismatch(cfg, heading_noise, speed_noise, start_spread, start_heading_spread, filter_map_shift,
                       filter_map_blur)

        self.generator = torch.Generator(device=dev)
        self._set_seed(seed)
        self._make_specs()

    def _mismatch(self, cfg: dict, heading_noise, speed_noise, start_spread, start_heading_spread,
                  filter_map_shift, filter_map_blur) -> None:
        """The knobs by which the car differs from any filter's model (module docstring), checked."""
        act, start, fmap = cfg["actuation"], cfg["random_start"], cfg["filter_map"]

        def knob(name, value, default):
            return _nonneg(name, default if value is None else value)

        self.heading_noise = knob("heading_noise", heading_noise, act["heading_noise"])
        self.speed_noise = knob("speed_noise", speed_noise, act["speed_noise"])
        self.start_spread = knob("start_spread", start_spread, start["start_spread"])
        self.start_heading_spread = knob("start_heading_spread", start_heading_spread, start["start_heading_spread"])
        self.filter_map_shift = _shift("filter_map_shift", fmap["shift"] if filter_map_shift is None
                                       else filter_map_shift)
        self.filter_map_blur = knob("filter_map_blur", filter_map_blur, fmap["blur"])
        dev = self._dev
        self._random_start = self.start_spread > 0 or self.start_heading_spread > 0
        self._episode_keys = STATE_KEYS + (START_ARC_KEY,) if self._random_start else STATE_KEYS
        if self._random_start:
            candidates = start["candidates"]
            if isinstance(candidates, bool) or not isinstance(candidates, int) or candidates <= 0:
                raise ValueError(f"random_start.candidates in configs/car.yaml must be a positive int, "
                                 f"got {candidates!r}")
            self._start_candidates = candidates
            # the nominal start (x, y, heading rad wrapped to [-pi, pi)) and which of its columns are drawn
            heading = math.radians((self.start_heading + 180.0) % 360.0 - 180.0)
            self._start_pose = torch.tensor([self.start[0], self.start[1], heading], dtype=torch.float32, device=dev)
            cols, scale = [], []
            if self.start_spread > 0:
                cols, scale = [0, 1], [self.start_spread] * 2
            if self.start_heading_spread > 0:
                cols, scale = cols + [2], scale + [math.radians(self.start_heading_spread)]
            self._start_columns = torch.tensor(cols, device=dev)
            self._start_scale = torch.tensor(scale, dtype=torch.float32, device=dev)
        dx, dy = self.filter_map_shift
        if dx or dy:  # the start must stay on the shifted map's road (a cheap check here; the map is built lazily)
            sx, sy = int(self.start[0]) - dx, int(self.start[1]) - dy
            inside = 0 <= sx < self.track.width and 0 <= sy < self.track.height
            if not inside or bool(self.track.border[sy, sx]):
                raise ValueError(f"filter_map_shift {filter_map_shift!r} moves the filter map's border onto the start "
                                 f"{self.start}: the start must stay on the road of the filter's map")
        self._filter_track = self.track if (dx, dy) == (0, 0) and self.filter_map_blur == 0 else None

    @property
    def filter_track(self) -> Track:
        """The :class:`Track` a map-based filter should use: :attr:`track` itself unless ``filter_map_shift`` or
        ``filter_map_blur`` is set; then the env track's border raster moved by ``(dx, dy)`` px (pixels moved in
        from off the map are border) and/or blurred (a Gaussian blur of the 0/1 occupancy with sigma
        ``filter_map_blur`` px, off the map counting as border, re-thresholded at 0.5: corners round off, thin
        walls move or vanish), with the same start, start heading, centre line and checkpoint spacing. Built on
        first use, then kept; on the env's device."""
        if self._filter_track is None:
            self._filter_track = self._build_filter_track()
        return self._filter_track

    def _build_filter_track(self) -> Track:
        from scipy import ndimage

        track, (dx, dy), blur = self.track, self.filter_map_shift, self.filter_map_blur
        border = track.border.cpu().numpy()
        if dx or dy:
            h, w = border.shape
            moved = np.ones_like(border)
            moved[max(dy, 0): h + min(dy, 0), max(dx, 0): w + min(dx, 0)] = \
                border[max(-dy, 0): h + min(-dy, 0), max(-dx, 0): w + min(-dx, 0)]
            border = moved
        if blur > 0:
            border = ndimage.gaussian_filter(border.astype(np.float32), blur, mode="constant", cval=1.0) > 0.5
        name = f"{track.name}, filter map shifted ({dx}, {dy}) px, blurred {blur:g} px"
        return Track(border, track.centerline.cpu().numpy(), track.start, track.start_heading, name=name,
                     checkpoint_spacing=track.checkpoint_spacing).to(self._dev)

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
        if self._random_start:
            self.observation_spec[START_ARC_KEY] = Unbounded((*b, 1), dtype=f32, device=dev)
        self.state_spec = Composite({k: self.observation_spec[k].clone() for k in self._episode_keys}, shape=b,
                                    device=dev)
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
                distance: Tensor, checkpoints: Tensor, steps: Tensor, start_arc: Tensor | None = None) -> TensorDict:
        """The observation tensordict: ``pose [*B, 4]`` (heading in deg), the cast of :meth:`_ray_angles` and
        ``speed`` and the counters (``[*B, 1]``); with a random start also ``start_arc [*B, 1]``."""
        observation, true = self._readings(lengths)
        laps = torch.div(progress, constant(self.track.length, progress.dtype, progress.device),
                         rounding_mode="floor").long()
        out = {
            "observation": observation, "true_radar": true, "pose": pose, "speed": speed,
            "progress": progress, "best_progress": best, "distance": distance, "checkpoints": checkpoints,
            "laps": laps, "episode_steps": steps,
        }
        if start_arc is not None:
            out[START_ARC_KEY] = start_arc
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _random_start_poses(self, shape: torch.Size) -> Tensor:
        """Start poses ``[*B, 3]`` (x, y px, heading rad): the nominal start plus Gaussian noise (x and y
        ``start_spread`` px, heading ``start_heading_spread`` deg), only the columns whose spread is > 0 drawn.
        ``random_start.candidates`` draws per car at once; each car takes its first draw whose footprint (centre
        and four corners) is clear of the border, or the nominal start when none is."""
        k, dev = self._start_candidates, self._dev
        noise = rng.randn((*shape, k, self._start_columns.numel()), self.generator, device=dev)
        offsets = noise.new_zeros((*shape, k, 3)).index_copy_(-1, self._start_columns, noise.mul_(self._start_scale))
        cand = self._start_pose + offsets                                        # [*B, K, 3]
        if self.start_heading_spread > 0:
            pi = constant(math.pi, cand.dtype, dev)
            cand[..., 2] = torch.remainder(cand[..., 2] + pi, 2.0 * pi) - pi
        x, y, h = cand.unbind(-1)
        a = h.unsqueeze(-1) + self._footprint_angles
        blocked = self.track.is_border(x.unsqueeze(-1) + self._footprint_radius * a.cos(),
                                       y.unsqueeze(-1) - self._footprint_radius * a.sin()).any(-1)   # [*B, K]
        first = (~blocked).to(torch.uint8).argmax(-1)                            # the first free draw (0: none)
        pose = cand.gather(-2, first[..., None, None].expand(*shape, 1, 3)).squeeze(-2)
        return torch.where(blocked.all(-1, keepdim=True), self._start_pose, pose)

    # -- EnvBase hooks ---------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # Every row gets a fresh episode; on a partial reset (a "_reset" mask) TorchRL's reset keeps the
        # rows not masked from the tensordict passed in, so their state is never touched.
        shape, dev = self.batch_size, self._dev

        def full(value, dtype=torch.float32):
            return torch.full((*shape, 1), value, dtype=dtype, device=dev)

        start_arc = None
        if self._random_start:  # each car from its own start; progress is measured from its arc there
            x, y, h = self._random_start_poses(shape).unbind(-1)
            pose = torch.stack([x, y, torch.rad2deg(h), torch.full_like(x, self.start_speed)], -1)
            arc = self.track.arc_at(x, y)  # a centre off the progress field (NaN) counts from the nominal arc
            start_arc = torch.where(torch.isfinite(arc), arc, torch.full_like(arc, self._start_arc)).unsqueeze(-1)
        else:
            h = math.radians((self.start_heading + 180.0) % 360.0 - 180.0)
            pose = torch.tensor([self.start[0], self.start[1], 0.0, self.start_speed], dtype=torch.float32,
                                device=dev)
            pose[2] = torch.rad2deg(torch.tensor(h, dtype=torch.float32))
            pose = pose.expand(*shape, 4).clone()
            x, y = pose[..., 0], pose[..., 1]
            h = torch.full_like(x, h)
        speed = pose[..., 3:].clone()
        lengths = self.track.cast(x.unsqueeze(-1), y.unsqueeze(-1), self._ray_angles(h), self.max_length)
        zero = full(0.0)
        out = self._output(pose, speed, lengths, zero, zero.clone(), zero.clone(), full(0, torch.int64),
                           full(0, torch.int64), start_arc)
        false = full(False, torch.bool)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = read_state(self, tensordict, self._episode_keys)
        pose, progress, best, distance, checkpoints, steps = state[:6]
        start_arc = state[6] if self._random_start else None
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

        h = heading_speed[..., 0]
        if self.heading_noise > 0:  # the car turns a little more or less than commanded
            h = h + rng.randn(shape, self.generator, device=h.device).mul_(k(math.radians(self.heading_noise)))
        h = torch.remainder(h + k(math.pi), k(2.0 * math.pi)) - k(math.pi)  # wrap_angle
        v = heading_speed[..., 1:].clamp_(self.min_speed, self.max_speed)          # [*B, 1], the commanded speed
        move = v                                                                   # the px actually moved
        if self.speed_noise > 0:  # a slip: the distance moved is not the speed commanded
            move = (v + rng.randn(v.shape, self.generator, device=v.device).mul_(k(self.speed_noise))).clamp_min_(0.0)
        # cos and -sin of the heading (column 0) and of the four corners' directions, as (x, y) planes
        a = h.unsqueeze(-1) + self._footprint_angles
        trig = torch.stack([a.cos(), a.sin().neg_()])                           # [2, *B, 5]
        centre = pose[..., :2].movedim(-1, 0) + move.squeeze(-1) * trig[..., 0]   # [2, *B]
        points = centre.unsqueeze(-1) + self._footprint_radius * trig          # centre and corners
        free, arc, lengths = self.track.probe(points, self._ray_angles(h), self.max_length)
        terminated = (free[..., 1:] == 0).any(-1, keepdim=True)                # a corner on the border

        # progress: the signed arc gained since the last on-road position (whose arc is the start's arc
        # plus the progress so far, modulo a lap); nothing is gained off the road (arc NaN). Checkpoints fall at
        # the same progress for every car: that of a lap from the nominal start.
        half = k(self.track.length / 2.0)
        arc0 = k(self._start_arc) if start_arc is None else start_arc
        ds = torch.remainder(arc.unsqueeze(-1) - (arc0 + progress) + half, k(self.track.length)) - half
        ds = ds.nan_to_num_(nan=0.0)
        progress = progress + ds
        best = torch.maximum(best, progress)
        spacing = self.track.checkpoint_spacing
        passed = (torch.floor((k(self._start_arc) + best) / k(spacing))
                  - k(float(math.floor(self._start_arc / spacing)))).long()
        reward = ds + k(self.checkpoint_bonus) * (passed - checkpoints).float()

        steps = steps + k(1, steps)
        pose = torch.cat([centre.movedim(0, -1), (h * k(180.0 / math.pi)).unsqueeze(-1), v], -1)  # rad2deg
        out = self._output(pose, v, lengths, progress, best, distance + move, passed, steps, start_arc)
        truncated = (steps >= k(self.max_steps, steps)) & ~terminated
        out.update({"reward": reward, "terminated": terminated, "truncated": truncated,
                    "done": terminated | truncated})
        return out

    def _set_seed(self, seed: int | None) -> None:
        self.generator = rng.seeded(self.generator, seed)

    # -- filters ---------------------------------------------------------------------------------
    def state_space_model(self, kind: str = "radar") -> StateSpaceModel:
        """The filter's model: ``"radar"`` (one PF per radar, the paper's), ``"pose"`` (MCL) or
        ``"dead-reckoning"`` (the pose model without its measurement update, one particle).

        Sizes and noise scales come from ``configs/car.yaml`` (``filter``) and this env's noise.
        ``model.num_particles`` is the configured particle count (pass it to the filter/transform).
        """
        from envs.car_models import DeadReckoningModel, PoseFilterModel, RadarFilterModel

        models = {"radar": RadarFilterModel, "pose": PoseFilterModel, "dead-reckoning": DeadReckoningModel}
        if kind not in models:
            raise ValueError(f"kind must be one of {list(models)}, got {kind!r}")
        return models[kind](self)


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

"""Race tracks for the car task: occupancy rasters, progress along the road, checkpoints, fast ray casting.

Implements the map of the car task (paper Appendix B.1: a map where a border colour marks off-track).
A :class:`Track` holds

* ``border`` ``[H, W]`` bool: True where the pixel is off-track (border); everything outside the
  raster counts as border too;
* ``field`` ``[H + 2, W + 2]``: the Euclidean distance from each pixel centre to the nearest border
  pixel centre (capped at ``distance_cap``), computed once on the raster padded with a border ring;
* ``arc_field`` ``[H / c, W / c]``: the progress (px along the road, in ``[0, length)``) of each cell of
  ``c = arc_cell`` px, NaN off the road, so progress is one lookup per car per step; ``length`` is a lap;
* ``centerline`` ``[M, 2]`` (x, y) px points along the road in driving order with their progress ``arc``
  ``[M]``, and ``checkpoints`` ``[K, 2]`` spaced evenly along the lap (progress ``checkpoint_arc`` ``[K]``);
* ``start`` (x, y) (the car's centre) and ``start_heading`` (deg) on the road.

Coordinates are image pixels: x is the column, y the row (down); heading 0 points to +x and
positive headings turn counter-clockwise on screen (the tutorial's convention).

Progress comes from one of two sources.

* Given a centre line (``centerline=`` points in driving order; the built-in tracks have theirs):
  the arc length of the centre-line sample nearest each cell.
* Without one (PNG maps by default): the geodesic distance along the road from the start line. The
  road is cut along the line across it ``track.progress_cut`` px behind the start (``start_line``, from
  wall to wall), and shortest paths on cells of ``track.progress_cell`` px (Dijkstra, 16 neighbour
  directions, never cutting a wall's corner) give each cell its distance ``a`` from the front of the cut
  and ``b`` from its back. Progress is ``length * a / (a + b)``, ``length`` the shortest lap (the
  smallest ``a + b``): the geodesic distance itself on the shortest lap, growing in the driving direction
  everywhere, 0 just ahead of the start line and ``length`` just behind it, so a car's progress keeps
  growing over laps (the env counts the laps). A road with a dead-end branch is fine.

Ray casting (:meth:`Track.cast`) returns what the tutorial's pixel-by-pixel march returns (length 0, 1,
2, ... until the pixel at ``floor(origin + L dir)`` is border, or ``max_length``), for every ray at once.
A cast of few rays (the car env's own, at a population's batch size) tests every integer length of every
ray in one pass. A large cast sphere-traces: at length ``L`` the ray's pixel has border distance ``D``, so
no border pixel can be met before ``L + D - sqrt(2)``; the ray jumps by ``max(1, floor(D - sqrt 2))``
(a per-pixel step table), then, near walls where that creeps, tests a window of lengths per jump; the
rays still marching are compacted as they finish. Every length skipped is one the march would have
passed too, so all ways return the same distance (tests compare them). The step table is padded by more
than a ray's reach, so a ray never needs clamping to the map; a ray from off the map returns 0.

Built-in tracks (``Track.builtin(name, seed=None, width=None)``, names in ``configs/car.yaml``) are
polar curves with a few harmonics, placed so the start lies on the centre line heading along it and
scaled about the start to fit the map; the default ``"paper"`` has tight turns. A seed jitters the
harmonics' phases.

PNG maps (:meth:`Track.from_png`, any image file Pillow reads) are drawn the tutorial's way: off-track
in the border colour (white), the road any other colour, so a painted start line is road. A pixel is
border when each of its channels is within ``map.border_tolerance`` of the border colour (anti-aliased
edges and JPEG noise); transparent pixels count as the border colour. The start is the car's centre:
the tutorial stores its sprite's top-left corner, so its default ``(830, 920)`` with a 60 px sprite is
the centre ``(860, 950)``, this loader's default (``map.start``). A map that is not one closed road
raises a one-line ValueError naming the file and what was found; so does a map of more than
``map.max_pixels`` pixels, refused from the file's header before its pixels are decoded (a small file can
hold a huge image, and building a map takes up to about 200 bytes of memory per pixel).

The built track is cached on disk (``map.cache_dir``) under a hash of the file's bytes and of every
setting it depends on, as plain arrays (``.npz``, read without pickle). An entry is trusted only after
checks: the content hash stored in it at save, and the shapes, dtypes and value ranges the track needs
(a border raster of the map's size, a distance field that is zero exactly on it, finite progress in
``[0, length]``, ...); an entry that fails them, or cannot be read, is deleted (with a warning) and the
track rebuilt. The folder is kept under ``map.cache_max_bytes``: using an entry touches its mtime, and
every save deletes the least recently used entries over the cap, and temporary files that a killed
writer left behind.

Example::

    >>> from envs.tracks import Track
    >>> track = Track.builtin("paper")
    >>> track.border.shape, round(track.length) > 3000
    (torch.Size([2080, 2000]), True)
    >>> import torch
    >>> track.cast(torch.tensor([830.0]), torch.tensor([920.0]), torch.tensor([0.0])).shape
    torch.Size([1])
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
import os
import re
import secrets
import struct
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage, sparse
from scipy.sparse import csgraph
from torch import Tensor

import configs

SQRT2 = math.sqrt(2.0)
_STEP_MARGIN = SQRT2 + 1e-4  # the sphere-tracing bound D - sqrt(2), with a hair of float slack
_RAY_SLACK = 2  # px the padded step table reaches beyond max_length (no ray looks further)
CACHE_VERSION = 2  # bump when what a cache entry holds, or how it is built, changes


@functools.lru_cache(maxsize=1)
def _cfg() -> dict:
    """``configs/car.yaml``, parsed once (treat as read-only)."""
    return configs.load("car")


# ----------------------------------------------------------------------------------------------
# Raster helpers
# ----------------------------------------------------------------------------------------------
def distance_to(mask: Tensor, cap: float) -> Tensor:
    """Distance (px) from each pixel centre of ``mask [H, W]`` to the nearest True pixel centre,
    capped at ``cap`` (float32 ``[H, W]``, on ``mask``'s device). Exact: scipy's Euclidean distance
    transform (linear time in the pixels)."""
    m = mask.detach().bool().cpu().numpy()
    if not m.any():
        return torch.full(m.shape, float(cap), device=mask.device)
    d = ndimage.distance_transform_edt(~m)
    return torch.from_numpy(np.minimum(d, float(cap)).astype(np.float32)).to(mask.device)


def border_distance_field(border: Tensor, cap: float) -> Tensor:
    """:func:`distance_to` the border of ``border [H, W]`` padded with a ring of border pixels
    (off-map is border): ``[H + 2, W + 2]`` float32."""
    return distance_to(torch.nn.functional.pad(border.bool(), (1, 1, 1, 1), value=True), cap)


def _resample_closed(points: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a closed polyline ``[M, 2]`` at (nearly) uniform arc length ``spacing``."""
    closed = np.vstack([points, points[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    n = max(8, int(round(total / spacing)))
    t = np.linspace(0.0, total, n, endpoint=False)
    return np.stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])], axis=1)


def _arc(points: np.ndarray) -> tuple[np.ndarray, float]:
    seg = np.linalg.norm(np.diff(np.vstack([points, points[:1]]), axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)[:-1]]), float(seg.sum())


def _nearest_arc(samples: np.ndarray, arc: np.ndarray, radius: float, height: int, width: int,
                 chunk: int = 4_000_000) -> tuple[Tensor, Tensor]:
    """For every pixel within ``radius`` of a sample: squared distance to the nearest sample and
    that sample's arc length (``inf`` / NaN elsewhere). Stamps a disc per sample, batched."""
    r = float(radius)
    ri = int(math.ceil(r)) + 1
    oy, ox = torch.meshgrid(torch.arange(-ri, ri + 1), torch.arange(-ri, ri + 1), indexing="ij")
    keep = ox**2 + oy**2 <= (ri + 1) ** 2
    ox, oy = ox[keep].float(), oy[keep].float()
    pts = torch.as_tensor(samples, dtype=torch.float32)
    arcs = torch.as_tensor(arc, dtype=torch.float32)
    d2min = torch.full((height * width,), float("inf"))
    arc_field = torch.full((height * width,), float("nan"))
    per = max(1, chunk // ox.numel())
    for first in range(0, len(pts), per):  # chunks bound the memory; each chunk is one batched op
        p = pts[first: first + per]
        px = p[:, :1].floor() + ox
        py = p[:, 1:].floor() + oy
        d2 = (px + 0.5 - p[:, :1]) ** 2 + (py + 0.5 - p[:, 1:]) ** 2
        ok = (d2 <= r * r) & (px >= 0) & (px < width) & (py >= 0) & (py < height)
        flat = (py * width + px)[ok].long()
        d2k = d2[ok]
        a = arcs[first: first + per, None].expand_as(d2)[ok]
        before = d2min.clone()
        d2min.scatter_reduce_(0, flat, d2k, reduce="amin")
        win = (d2k <= d2min[flat]) & (d2k < before[flat])
        arc_field[flat[win]] = a[win]
    return d2min.reshape(height, width), arc_field.reshape(height, width)


@functools.lru_cache(maxsize=256)
def constant(value, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``value`` as a 0-dim tensor of ``dtype``: an op with it computes what the op with the Python number
    computes (torch converts the number to the tensor's dtype), without converting it again on every call.
    Shared: never write into it."""
    return torch.tensor(value, dtype=dtype, device=device)


@functools.lru_cache(maxsize=32)
def _window(width: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    return torch.arange(width, dtype=dtype, device=device)


@functools.lru_cache(maxsize=8)
def _dense_lengths(lengths: int, max_length: float, dtype: torch.dtype, device: torch.device):
    """``(0 .. lengths as dtype, uint8 255 .. 255 0, 0 .. lengths - 1 then max_length)``: the lengths a dense
    cast tests, one past the last, a mask that puts a border there, and the distance each index returns."""
    length = torch.arange(lengths + 1, dtype=dtype, device=device)
    stop = torch.full((lengths + 1,), 255, dtype=torch.uint8, device=device)
    stop[-1] = 0
    values = length.clone()
    values[-1] = max_length
    return length, stop, values


# ----------------------------------------------------------------------------------------------
# The track
# ----------------------------------------------------------------------------------------------
class Track:
    """An occupancy raster with progress along the road, checkpoints, a start pose and a distance field.

    Args:
        border: ``[H, W]`` bool (True = off-track), tensor or array.
        centerline: ``[M, 2]`` (x, y) points of the closed centre line in driving order (resampled
            every ``sample_spacing`` px and rolled to start at the point nearest ``start``), or ``None``:
            progress is then the geodesic distance along the road from the start line (module
            docstring), and the map must be one closed road the start's footprint fits on.
        start: (x, y) px of the car's centre; must be a road pixel.
        start_heading: deg.
        name: a label.
        checkpoint_spacing: px of progress between checkpoints (default from the config).
        arc_radius: with a centre line, how far from it progress is defined (default: the widest road).
        source: the file the raster came from, named in errors.
    """

    # speed knobs of the ray cast (see the module docstring); the results do not depend on them
    dense_limit = 2**17     # casts of at most this many (ray, length) pairs test every length at once
    sphere_jumps = 6        # plain sphere-tracing jumps before the windows
    window = 16             # integer lengths tested per jump after that
    window_budget = 2**14   # ... or more, up to this many (ray, length) pairs per jump
    compact_below = 0.75    # drop the finished rays once fewer than this fraction are still marching

    def __init__(self, border, centerline, start, start_heading: float = 0.0, name: str = "track",
                 checkpoint_spacing: float | None = None, arc_radius: float | None = None,
                 source: str | None = None):
        cfg = _cfg()
        self.name = name
        self.label = f"map {source!r}" if source is not None else f"track {name!r}"
        border = torch.as_tensor(np.asarray(border) if not isinstance(border, Tensor) else border)
        if border.dim() != 2 or min(border.shape) < 2:
            raise ValueError(f"{self.label}: the border must be a 2-D [H, W] raster, got shape {tuple(border.shape)}")
        self.border = border.bool().cpu().contiguous()
        self.height, self.width = self.border.shape
        if not bool((~self.border).any()):
            raise ValueError(f"{self.label} has no road pixels (every pixel is border)")
        self.start = self._check_start(start)
        self.start_heading = _heading(start_heading)
        self.distance_cap = float(cfg["map"]["distance_cap"])
        self.field = border_distance_field(self.border, self.distance_cap)
        self._build_ray_table()
        self.start_line = None
        if centerline is None:
            self._check_pose()
            self.arc_cell = int(cfg["track"]["progress_cell"])
            arc_field, self.length, pts, arc, line = _geodesic_progress(
                self.border.numpy(), self.field.numpy(), self.start, self.start_heading, self.label)
            self.arc_field = torch.as_tensor(arc_field)
            self.start_line = torch.as_tensor(line, dtype=torch.float32)
        else:
            pts = _resample_closed(_points(centerline, "centerline"), float(cfg["track"]["sample_spacing"]))
            pts = np.roll(pts, -int(np.argmin(((pts - np.asarray(self.start)) ** 2).sum(1))), axis=0)
            arc, self.length = _arc(pts)
            # progress lookup on a coarse grid of `arc_cell` px cells (one lookup per car per step)
            cell = self.arc_cell = int(cfg["track"]["arc_cell"])
            road_halfwidth = float(self.field[1:-1, 1:-1].max())
            # a road width around the centre line: covers corners that a drawn centre line cuts
            radius = (2.0 * road_halfwidth + 2.0) if arc_radius is None else float(arc_radius)
            hc, wc = -(-self.height // cell), -(-self.width // cell)
            sub = max(1, int(round(cell / float(cfg["track"]["sample_spacing"]))))
            _, self.arc_field = _nearest_arc(pts[::sub] / cell, arc[::sub], radius / cell + SQRT2, hc, wc)
        self.centerline = torch.as_tensor(pts, dtype=torch.float32)
        self.arc = torch.as_tensor(arc, dtype=torch.float32)
        self._build_arc_table()

        step = float(cfg["track"]["checkpoint_spacing"] if checkpoint_spacing is None else checkpoint_spacing)
        if not step > 0:
            raise ValueError(f"checkpoint_spacing must be > 0 px, got {checkpoint_spacing!r}")
        k = max(1, int(round(self.length / step)))
        self.checkpoint_spacing = self.length / k
        self.checkpoint_arc = torch.arange(k, dtype=torch.float32) * self.checkpoint_spacing
        idx = np.searchsorted(np.asarray(arc), self.checkpoint_arc.numpy(), side="right") - 1
        self.checkpoints = self.centerline[torch.as_tensor(idx.clip(0, len(pts) - 1))]

    # -- validation ------------------------------------------------------------------------------
    def _check_start(self, start) -> tuple[float, float]:
        x, y = _pair(start, "start")
        if not (0 <= x < self.width and 0 <= y < self.height):
            raise ValueError(f"{self.label}: start {start!r} lies outside the {self.width} x {self.height} map; "
                             "pass start=(x, y), the car's centre, on the road")
        if bool(self.border[int(y), int(x)]):
            raise ValueError(f"{self.label}: the start {start!r} is off the road (no road there: a border pixel); "
                             "pass start=(x, y), the car's centre, on the road")
        return x, y

    def _check_pose(self) -> None:
        """The car's footprint at the start is on the road, and one step ahead is not a wall."""
        car = _cfg()["car"]
        size, step = float(car["size"]), float(car["start_speed"])
        x0, y0 = (torch.tensor([v], dtype=torch.float64) for v in self.start)
        h0 = math.radians(self.start_heading)
        corners = torch.tensor([45.0, 135.0, 225.0, 315.0], dtype=torch.float64).deg2rad() + h0
        cx, cy = x0 + size / 2 * SQRT2 * corners.cos(), y0 - size / 2 * SQRT2 * corners.sin()
        hit = self.is_border(cx, cy)
        pose = f"start {self.start} heading {self.start_heading:g} deg"
        if bool(hit.any()):
            i = int(hit.nonzero()[0])
            raise ValueError(f"{self.label}: the car's {size:.0f} px footprint at the {pose} overlaps the border "
                             f"(corner ({float(cx[i]):.0f}, {float(cy[i]):.0f})); move the start onto the road")
        need = size / 2 + step
        ahead = float(self.cast(x0, y0, torch.tensor([h0], dtype=torch.float64), max_length=need + 1))
        if ahead < need:
            raise ValueError(f"{self.label}: the {pose} faces a wall {ahead:.0f} px ahead, closer than one step "
                             f"({step:.0f} px) beyond the car's front ({size / 2:.0f} px); give start_heading along "
                             "the road")

    # -- queries (batched) -------------------------------------------------------------------------
    def to(self, device) -> Track:
        """A shallow copy whose tensors live on ``device``."""
        out = object.__new__(Track)
        out.__dict__.update(self.__dict__)
        for k, v in self.__dict__.items():
            if isinstance(v, Tensor):
                setattr(out, k, v.to(device))
        return out

    @property
    def device(self) -> torch.device:
        return self.field.device

    def _padded_index(self, x: Tensor, y: Tensor) -> Tensor:
        ix = (x.floor() + 1).clamp(0, self.width + 1).long()
        iy = (y.floor() + 1).clamp(0, self.height + 1).long()
        return iy * (self.width + 2) + ix

    def is_border(self, x: Tensor, y: Tensor) -> Tensor:
        """True where the pixel holding ``(x, y)`` (any shape) is border or off the map."""
        return self.field.reshape(-1)[self._padded_index(x, y)] == 0

    def arc_at(self, x: Tensor, y: Tensor) -> Tensor:
        """Arc length (px) of the centre-line point nearest ``(x, y)``; NaN off the road / off the map."""
        hc, wc = self.arc_field.shape
        ix, iy = (x / self.arc_cell).floor().long(), (y / self.arc_cell).floor().long()
        inside = (x >= 0) & (x < self.width) & (y >= 0) & (y < self.height)
        flat = iy.clamp(0, hc - 1) * wc + ix.clamp(0, wc - 1)
        val = self.arc_field.reshape(-1)[flat]
        return torch.where(inside, val, torch.full_like(val, float("nan")))

    # -- lookup tables of the ray cast and of the car env's step ------------------------------------
    def _build_ray_table(self, reach: float | None = None) -> None:
        """The sphere-tracing step of every pixel, ``0`` on border pixels (uint8), padded with border by more
        than ``reach`` px (default: the radars' max length): pixel ``(i, j)`` (column, row; each ``>= -pad``)
        is element ``i + j * row + origin``."""
        reach = float(_cfg()["radar"]["max_length"] if reach is None else reach)
        pad = int(math.ceil(reach)) + _RAY_SLACK
        step = torch.where(self.field > 0, (self.field - _STEP_MARGIN).floor().clamp_(1.0, 255.0),
                           torch.zeros_like(self.field)).to(torch.uint8)
        table = torch.nn.functional.pad(step, (pad - 1,) * 4, value=0)  # the field has a 1 px ring already
        row = self.width + 2 * pad
        self._ray_steps, self._ray_row, self._ray_origin = table.reshape(-1), row, pad * row + pad

    def _build_arc_table(self) -> None:
        """``arc_at`` of every pixel (float32, NaN off the road and on a 1 px ring round the map): pixel
        ``(i, j)`` (each ``>= -1``) is element ``i + j * (W + 2) + W + 3``."""
        cell = self.arc_cell
        rows = torch.arange(self.height).div(cell, rounding_mode="floor").clamp_max(self.arc_field.shape[0] - 1)
        cols = torch.arange(self.width).div(cell, rounding_mode="floor").clamp_max(self.arc_field.shape[1] - 1)
        arc = self.arc_field.to(torch.float32)[rows[:, None], cols[None, :]]
        self._arc_pixels = torch.nn.functional.pad(arc, (1, 1, 1, 1), value=float("nan")).reshape(-1)

    def _ray_table(self, max_length: float) -> Tensor:
        """The step table, padded for rays of ``max_length`` px."""
        if math.ceil(max_length) + _RAY_SLACK > (self._ray_row - self.width) // 2:
            device = self._ray_steps.device
            self._build_ray_table(max_length)
            self._ray_steps = self._ray_steps.to(device)
        return self._ray_steps

    @staticmethod
    def _lookup(table: Tensor, cells: Tensor, row: int, origin: int) -> Tensor:
        """``table`` at pixels ``cells [2, *S]`` (floored (x, y) planes, float): ``[*S]``.

        The flat index is formed in ``cells``' float dtype, exact below ``2**24`` (float32) elements."""
        x, y = cells.unbind(0)
        if cells.dtype == torch.float32 and table.numel() >= 2**24:
            x, y = x.long(), y.long()
        flat = torch.add(x, y, alpha=row).add_(constant(origin, x.dtype, x.device))
        return table.index_select(0, flat.reshape(-1).int() if flat.is_floating_point() else flat.reshape(-1)
                                  ).reshape(flat.shape)

    def probe(self, points: Tensor, angles: Tensor, max_length: float | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """What a car senses at once: the step table at ``points [2, *S, K]`` ((x, y) planes; point 0 of
        each row is the car's centre), the ``arc_at`` of each centre ``[*S]`` and the :meth:`cast`
        distances ``[*S, R]`` of rays from the centre at ``angles [*S, R]`` (radians).

        Returns ``(free [*S, K] uint8: 0 where the point's pixel is border or off the map, arc, distances)``.
        """
        max_length = float(_cfg()["radar"]["max_length"] if max_length is None else max_length)
        steps = self._ray_table(max_length)
        # off the map every point is on the border ring: its pixel is border, as it is beyond the ring
        pts = points.clamp(*self._map_box(points))
        cells = pts.floor()
        free = self._lookup(steps, cells, self._ray_row, self._ray_origin)
        arc = self._lookup(self._arc_pixels, cells[:, ..., 0], self.width + 2, self.width + 3)
        direction = torch.stack([angles.cos(), angles.sin().neg_()])
        lengths = self._march(pts[:, ..., :1], direction, max_length, free[..., :1])
        return free, arc, lengths

    def _map_box(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """``[-1, W] x [-1, H]`` as (low, high) ``[2, 1, ...]`` for ``like [2, ...]``: the map and its ring."""
        box = torch.tensor([[-1.0, -1.0], [float(self.width), float(self.height)]], dtype=like.dtype,
                           device=like.device).reshape(2, 2, *[1] * (like.dim() - 1))
        return box[0], box[1]

    def cast(self, x: Tensor, y: Tensor, angle: Tensor, max_length: float | None = None) -> Tensor:
        """Integer distance (px, as ``x``'s float dtype) to the first border pixel along each ray.

        ``x``, ``y``, ``angle`` (radians, 0 = +x, counter-clockwise on screen) broadcast to any shape;
        every ray is traced at once. Equals the pixel-by-pixel march described in the module docstring.
        """
        max_length = float(_cfg()["radar"]["max_length"] if max_length is None else max_length)
        x, y, angle = torch.broadcast_tensors(x, y, angle)
        shape = x.shape
        origin = torch.stack([x.reshape(-1), y.reshape(-1)])
        origin = origin.clamp_(*self._map_box(origin))
        a = angle.reshape(-1)
        direction = torch.stack([a.cos(), a.sin().neg_()])
        return self._march(origin, direction, max_length).reshape(shape)

    def _march(self, origin: Tensor, direction: Tensor, max_length: float, first: Tensor | None = None) -> Tensor:
        """Distances ``[*S]`` of rays from ``origin [2, *S]`` (clamped to ``[-1, W] x [-1, H]``, broadcast)
        along unit ``direction [2, *S]``. ``first``: the step table at the origins, if known."""
        steps = self._ray_table(max_length)
        shape = torch.broadcast_shapes(origin.shape, direction.shape)[1:]
        lengths = math.ceil(max_length)  # the integer lengths a march tests: 0 .. lengths - 1
        if shape.numel() * (lengths + 1) <= self.dense_limit:
            return self._march_dense(origin, direction, max_length, lengths, steps)
        o = origin.expand(2, *shape).reshape(2, -1)
        d = direction.expand(2, *shape).reshape(2, -1)
        start = None if first is None else first.expand(shape).reshape(-1)
        return self._march_sphere(o, d, max_length, start, steps).reshape(shape)

    def _march_dense(self, origin, direction, max_length, lengths, steps) -> Tensor:
        """Every integer length ``0 .. lengths - 1`` of every ray tested at once; the first border pixel wins."""
        length, stop, values = _dense_lengths(lengths, max_length, origin.dtype, origin.device)
        cells = torch.mul(direction.unsqueeze(-1), length).add_(origin.unsqueeze(-1)).floor_()
        free = self._lookup(steps, cells, self._ray_row, self._ray_origin)
        return values.take(torch.minimum(free, stop).argmin(-1))

    def _march_sphere(self, o, d, max_length, start, steps) -> Tensor:
        """Sphere tracing of rays ``[R]``, then windows of lengths where it creeps; finished rays drop out."""
        n, row, origin = o.shape[1], self._ray_row, self._ray_origin
        length = (torch.zeros(n, dtype=o.dtype, device=o.device) if start is None
                  else start.to(o.dtype).clamp_max_(max_length))
        rays = torch.cat([o, d])                                 # [4, R]: origins and directions, dropped together
        out = torch.empty_like(length)
        ids = None  # the rays still marching, once some have been dropped
        inf = constant(math.inf, o.dtype, o.device)
        jumps = 0
        while True:
            o, d = rays[:2], rays[2:]
            if jumps < self.sphere_jumps:  # one length per jump
                free = self._lookup(steps, torch.mul(d, length).add_(o).floor_(), row, origin)
                length = (length + free).clamp_max_(max_length)  # a ray never looks past max_length
                going = (free != 0) & (length < max_length)
            else:  # a window of lengths per jump; it advances past the furthest length it proved free
                # wider windows as fewer rays remain: the few grazing rays then finish in a jump or two
                width = min(max(self.window, 1 << max(1, self.window_budget // length.numel()).bit_length() - 1),
                            math.ceil(max_length) + 1)
                # [width, rays]: the reductions run across rays, along contiguous memory
                cand = (_window(width, o.dtype, o.device).unsqueeze(-1) + length).clamp_max_(max_length)
                free = self._lookup(steps, torch.mul(d.unsqueeze(-2), cand).add_(o.unsqueeze(-2)).floor_(), row,
                                    origin)
                hit = torch.where(free == 0, cand, inf).amin(0)
                length = torch.minimum((cand + free).amax(0), hit).clamp_max_(max_length)
                going = (length < hit) & (length < max_length)
            jumps += 1
            count = int(going.sum())
            if count > self.compact_below * going.numel():
                continue  # finished rays stay where they are: their lookups repeat the same pixel
            if ids is None:
                out.copy_(length)
            else:
                out.index_copy_(0, ids, length)
            if count == 0:
                return out
            keep = going.nonzero().squeeze(-1)
            ids = keep if ids is None else ids.index_select(0, keep)
            rays, length = rays.index_select(1, keep), length.index_select(0, keep)

    # -- constructors ------------------------------------------------------------------------------
    @classmethod
    def builtin(cls, name: str = "paper", seed: int | None = None, width: float | None = None) -> Track:
        """A procedural closed track by name (see ``configs/car.yaml``: ``track.shapes``).

        ``seed`` jitters the harmonics' phases (``None``: the canonical shape); ``width`` overrides the
        road width (px). Results are cached: the same arguments return the same object.
        """
        shapes = _cfg()["track"]["shapes"]
        if name not in shapes:
            raise ValueError(f"unknown built-in track {name!r}; available: {sorted(shapes)}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise ValueError(f"seed must be an int or None, got {seed!r}")
        if width is not None and not (isinstance(width, (int, float)) and 40 < float(width) < 1000):
            raise ValueError(f"width must be a number of px in (40, 1000) (the car is 40 px), got {width!r}")
        return _builtin_cached(name, seed, None if width is None else float(width))

    @classmethod
    def from_png(cls, path, border_color=None, start=None, start_heading=None, centerline=None,
                 name: str | None = None, tolerance: int | None = None, cache_dir=None,
                 max_pixels: int | None = None) -> Track:
        """Load a hand-drawn map (PNG or any image Pillow reads; see the module docstring).

        ``border_color`` / ``tolerance`` default to ``map.border_color`` / ``map.border_tolerance``;
        ``start`` (the car's centre, px) / ``start_heading`` (deg) to ``map.start`` / ``map.start_heading``,
        the tutorial's start. ``centerline`` (points in driving order) is optional: without it progress is
        the geodesic distance along the road from the start line. ``cache_dir`` overrides ``map.cache_dir``
        (``False``: no disk cache); ``max_pixels`` overrides ``map.max_pixels``, the largest width x height
        built (checked from the file's header, before its pixels are decoded or the cache is read). Raises a
        one-line ValueError naming the file for a file that is not a readable image, an empty one, one over
        the pixel limit, no road at the start, the start's footprint on the border, a start facing a wall
        closer than one step, two separate roads, or a road that does not close into a loop. A cache entry
        that fails its checks is never an error: it is deleted and the track rebuilt.
        """
        mcfg = _cfg()["map"]
        color = _color(mcfg["border_color"] if border_color is None else border_color)
        tol = _tolerance(mcfg["border_tolerance"] if tolerance is None else tolerance)
        start = _pair(mcfg["start"] if start is None else start, "start")
        heading = _heading(mcfg["start_heading"] if start_heading is None else start_heading)
        line = None if centerline is None else _points(centerline, "centerline")
        limit = _max_pixels(mcfg["max_pixels"] if max_pixels is None else max_pixels)
        path = Path(path)
        label = f"map {str(path)!r}"
        if not path.is_file():
            raise ValueError(f"{label} is not a file")
        data = path.read_bytes()
        if not data:
            raise ValueError(f"{label} is an empty file (0 bytes), not an image")
        size = _image_size(data, label, limit)  # before anything is decoded, built or read from the cache
        key = _cache_key(data, color, tol, start, heading, line)
        entry = _cache_entry(mcfg["cache_dir"] if cache_dir is None else cache_dir, path, key)
        cap = _cache_cap(mcfg["cache_max_bytes"]) if entry is not None else None
        track = _cache_load(cls, entry, key, size, start, heading) if entry is not None else None
        if track is None:
            border = _border_mask(data, label, color, tol, limit)
            track = cls(border, line, start, heading, source=str(path))
            if entry is not None:
                _cache_save(track, entry, key, cap)
        track.name, track.label = name or path.stem, label
        return track

    def to_png(self, path) -> Path:
        """Save the raster as a PNG map (border colour / road colour of the config); returns the path."""
        import matplotlib.image as mpimg

        cfg = _cfg()
        img = np.empty((self.height, self.width, 3), dtype=np.uint8)
        img[:] = np.asarray(cfg["map"]["road_color"], dtype=np.uint8)
        img[self.border.cpu().numpy()] = np.asarray(cfg["map"]["border_color"], dtype=np.uint8)
        path = Path(path)
        mpimg.imsave(path, img)
        return path

    def __repr__(self) -> str:
        return (f"Track({self.name!r}, {self.width} x {self.height} px, lap {self.length:.0f} px, "
                f"{len(self.checkpoints)} checkpoints, start {self.start}, heading {self.start_heading})")


# ----------------------------------------------------------------------------------------------
# Checked arguments
# ----------------------------------------------------------------------------------------------
def _pair(value, name: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an (x, y) pair of px, got {value!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x, y


def _heading(value) -> float:
    try:
        h = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"start_heading must be a number of degrees, got {value!r}") from None
    if not math.isfinite(h):
        raise ValueError(f"start_heading must be finite, got {value!r}")
    return h


def _points(value, name: str) -> np.ndarray:
    pts = np.asarray(value, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3 or not np.all(np.isfinite(pts)):
        raise ValueError(f"{name} must be [M >= 3, 2] finite (x, y) points, got shape {pts.shape}")
    return pts


def _color(value, name: str = "border_color") -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape not in {(3,), (4,)} or not np.all(np.isfinite(arr)) or (
            arr.min() < 0 or arr.max() > 255 or np.any(arr != np.round(arr))):
        raise ValueError(f"{name} must be an (R, G, B) triple of ints in 0..255, got {value!r}")
    return arr[:3].astype(np.int64)


def _tolerance(value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value <= 255:
        raise ValueError(f"tolerance must be an int in 0..255 (per colour channel), got {value!r}")
    return int(value)


def _max_pixels(value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 4:
        raise ValueError(f"max_pixels (map.max_pixels) must be an int number of pixels >= 4, got {value!r}")
    return int(value)


def _cache_cap(value) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"map.cache_max_bytes must be an int number of bytes >= 0, or null for no cap, got {value!r}")
    return int(value)


# ----------------------------------------------------------------------------------------------
# Reading a map
# ----------------------------------------------------------------------------------------------
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _too_big(label: str, size: tuple[int, int] | None, limit: int, pixels: int | None = None) -> ValueError:
    """The one-line error of a map of ``size = (width, height)`` (or, where Pillow gave only that, ``pixels``)
    over the pixel limit: what it is, the limit, what building it would take and how to allow it."""
    n = size[0] * size[1] if size is not None else pixels
    what = (f"is {size[0]} x {size[1]} px = {n / 1e6:.1f} M px" if size is not None else
            f"has {n} px = {n / 1e6:.1f} M px (Pillow's count: it gives no width x height for so many)")
    return ValueError(f"{label} {what}, over the limit of {limit} px ({limit / 1e6:.1f} M; "
                      f"building a map takes up to about 200 bytes of memory per pixel, {n * 200 / 2**30:.0f} GiB "
                      "here); raise map.max_pixels in configs/car.yaml, or pass max_pixels=, to build it anyway")


def _open_image(data: bytes, label: str, limit: int):
    """The image file ``data`` opened lazily by Pillow (only its header is read), refused when it has more
    than ``limit`` pixels. Pillow's own decompression-bomb warning is silenced, as this limit is the check:
    a map within it builds; over Pillow's hard limit (twice ``PIL.Image.MAX_IMAGE_PIXELS``) Pillow refuses
    the file before giving its size, and that is reported as over this limit, or as Pillow's when this
    limit was raised past it."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(data))
    except Image.DecompressionBombError as err:
        found = re.search(r"\((\d+) pixels\)", str(err))
        pixels = int(found.group(1)) if found else None
        if pixels is None or pixels > limit:
            raise _too_big(label, None, limit, pixels) from None
        raise ValueError(f"{label} is within map.max_pixels ({limit} px) but over Pillow's decompression-bomb "
                         f"limit ({err}); raise PIL.Image.MAX_IMAGE_PIXELS as well") from None
    except Exception as err:  # Pillow raises many types for a file it cannot read
        raise ValueError(f"{label} is not a readable image ({type(err).__name__}: {err})") from None
    if im.size[0] * im.size[1] > limit:
        im.close()
        raise _too_big(label, im.size, limit)
    return im


def _image_size(data: bytes, label: str, limit: int) -> tuple[int, int]:
    """``(width, height)`` of the image file ``data`` from its header, without decoding a pixel; a
    one-line ValueError when it has more than ``limit`` pixels. A PNG's size is read straight from its
    first chunk (IHDR), so no image library sees an oversized PNG at all; other formats go through
    :func:`_open_image`."""
    if data[:8] == _PNG_SIGNATURE and data[12:16] == b"IHDR" and len(data) >= 24:
        size = struct.unpack(">II", data[16:24])
        if size[0] * size[1] > limit:
            raise _too_big(label, size, limit)
        return size
    with _open_image(data, label, limit) as im:
        return im.size


def _border_mask(data: bytes, label: str, color: np.ndarray, tolerance: int, max_pixels: int | None = None
                 ) -> np.ndarray:
    """``[H, W]`` bool: the pixels of the image file ``data`` within ``tolerance`` of ``color`` in every
    channel, transparent pixels blended onto ``color`` first. An image of more than ``max_pixels``
    (default ``map.max_pixels``) pixels is refused before it is decoded."""
    limit = _max_pixels(_cfg()["map"]["max_pixels"] if max_pixels is None else max_pixels)
    _image_size(data, label, limit)  # a PNG's header is checked before Pillow reads it
    im = _open_image(data, label, limit)
    try:
        with im:
            alpha = im.mode in {"RGBA", "LA", "PA", "La", "RGBa"} or "transparency" in im.info
            img = np.asarray(im.convert("RGBA" if alpha else "RGB"))
    except Exception as err:  # Pillow raises many types for a file it cannot decode
        raise ValueError(f"{label} is not a readable image ({type(err).__name__}: {err})") from None
    if img.ndim != 3 or min(img.shape[:2]) < 2:
        raise ValueError(f"{label} is an empty image ({img.shape[1] if img.ndim > 1 else 0} x {img.shape[0]} px)")
    rgb = img[..., :3]
    if img.shape[2] == 4 and bool((img[..., 3] < 255).any()):
        a = img[..., 3:].astype(np.float32) / 255.0
        rgb = np.round(rgb * a + color.astype(np.float32) * (1.0 - a)).astype(np.uint8)
    lo, hi = np.clip(color - tolerance, 0, 255), np.clip(color + tolerance, 0, 255)
    border = np.ones(rgb.shape[:2], dtype=bool)
    for c in range(3):  # channel by channel on uint8: no [H, W, 3] temporaries
        border &= (rgb[..., c] >= lo[c]) & (rgb[..., c] <= hi[c])
    if border.all():
        raise ValueError(f"{label} has no road: every pixel is within {tolerance} of the border colour "
                         f"{tuple(int(c) for c in color)}")
    return border


# ----------------------------------------------------------------------------------------------
# Progress without a centre line: geodesic distance along the road from the start line
# ----------------------------------------------------------------------------------------------
# neighbour offsets (row, col), one of each +-pair: 8-connectivity and the 8 knight moves
_MOVES = ((0, 1), (1, 0), (1, 1), (1, -1), (1, 2), (2, 1), (1, -2), (2, -1))


def _moves_through(di: int, dj: int) -> list[tuple[int, int]]:
    """The cells a straight move from a cell centre to the cell ``(di, dj)`` away crosses on its way."""
    if max(abs(di), abs(dj)) == 1:
        return [(di, 0), (0, dj)] if di and dj else []
    si, sj = int(np.sign(di)), int(np.sign(dj))
    return [(si, 0), (si, sj)] if abs(di) == 2 else [(0, sj), (si, sj)]


def geodesic_distance(passable: np.ndarray, sources: list[tuple[np.ndarray, np.ndarray]], cell: float) -> np.ndarray:
    """Shortest-path distances ``[S, h, w]`` (``cell`` px per cell, ``inf`` where unreachable) over the
    ``passable [h, w]`` cells from each source set ``(flat cell indices, their starting distances)``.

    A move goes to one of 16 neighbours (8-connectivity and knight moves, so lengths are within 3 % of
    Euclidean in every direction) and only through passable cells, so a path never cuts a wall's corner.
    """
    h, w = passable.shape
    flat = np.flatnonzero(passable)
    n, pw = len(flat), w + 4
    ok_pad = np.pad(passable, 2, constant_values=False).reshape(-1)
    index = np.full(ok_pad.shape, -1, dtype=np.int64)
    here = (flat // w + 2) * pw + flat % w + 2  # each passable cell in the padded grid, in node order
    index[here] = np.arange(n)
    # the graph in CSR form, row by row in node order (no sorting): up to 16 moves out of each cell
    moves = [(s * di, s * dj) for di, dj in _MOVES for s in (1, -1)]
    nbr, valid = np.empty((n, len(moves)), dtype=np.int64), np.empty((n, len(moves)), dtype=bool)
    for k, (di, dj) in enumerate(moves):
        nbr[:, k] = index[here + di * pw + dj]
        valid[:, k] = nbr[:, k] >= 0
        for ci, cj in _moves_through(di, dj):
            valid[:, k] &= ok_pad[here + ci * pw + cj]
    length = np.broadcast_to(np.array([cell * math.hypot(di, dj) for di, dj in moves]), nbr.shape)
    counts = [valid.sum(1)] + [np.array([len(c)]) for c, _ in sources]
    indices = [nbr[valid]] + [index[(np.asarray(c) // w + 2) * pw + np.asarray(c) % w + 2] for c, _ in sources]
    weights = [length[valid]] + [np.asarray(d, dtype=float) for _, d in sources]
    m = n + len(sources)  # one virtual node per source set, with edges out to its cells only
    indptr = np.concatenate([[0], np.cumsum(np.concatenate(counts))])
    graph = sparse.csr_matrix((np.concatenate(weights), np.concatenate(indices), indptr), shape=(m, m))
    dist = csgraph.dijkstra(graph, directed=True, indices=np.arange(n, m))
    out = np.full((len(sources), h * w), np.inf)
    out[:, flat] = dist[:, :n]
    return out.reshape(len(sources), h, w)


def _cells(mask: np.ndarray, cell: int, reduce) -> np.ndarray:
    """``reduce`` (``np.all`` / ``np.any``) of ``mask [H, W]`` over cells of ``cell`` px (padded with False)."""
    h, w = mask.shape
    hc, wc = -(-h // cell), -(-w // cell)
    m = np.pad(mask, ((0, hc * cell - h), (0, wc * cell - w)), constant_values=False)
    return reduce(m.reshape(hc, cell, wc, cell), axis=(1, 3))


def _geodesic_progress(border: np.ndarray, field: np.ndarray, start, heading: float, label: str):
    """Progress along the road from the start line (module docstring).

    ``border [H, W]``, ``field [H + 2, W + 2]`` (:func:`border_distance_field`). Returns ``(arc_field
    [h, w] float32 on cells, NaN off the start's road, lap length, points [M, 2] along the road in driving
    order, their progress [M], start line [2, 2])``. Raises a ValueError starting with ``label`` for two
    separate roads, a start heading across the road, or a road that is not a closed loop.
    """
    cfg = _cfg()
    cell = int(cfg["track"]["progress_cell"])
    car = float(cfg["car"]["size"])
    car_area = car ** 2
    h, w = border.shape
    sx, sy = start
    road = ~border

    # one road: any other piece of road bigger than the car is a mistake in the drawing
    eight = np.ones((3, 3), dtype=bool)
    labels, _ = ndimage.label(road, structure=eight)
    areas = np.bincount(labels.ravel())
    own = labels[int(sy), int(sx)]
    areas[0] = 0
    others = np.flatnonzero(areas >= car_area)
    others = others[others != own]
    if len(others):
        k = others[np.argmax(areas[others])]
        ys, xs = np.nonzero(labels == k)
        raise ValueError(f"{label} has {len(others) + 1} separate roads: the start's ({areas[own]} px) and one of "
                         f"{areas[k]} px around ({xs.mean():.0f}, {ys.mean():.0f}); join them, or paint the other "
                         "in the border colour")
    mine = labels == own

    # the start line: across the road through q, a little behind the start, from wall to wall. Border
    # islands inside the road that are smaller than the car (specks) do not stop it.
    blabels, _ = ndimage.label(border, structure=eight)
    extent = [max(r.stop - r.start, c.stop - c.start) for r, c in ndimage.find_objects(blabels)]
    speck = np.concatenate([[False], np.asarray(extent) < car])
    speck[np.unique(np.concatenate([blabels[0], blabels[-1], blabels[:, 0], blabels[:, -1]]))] = False
    solid = border & ~speck[blabels]
    a = math.radians(heading)
    u = np.array([math.cos(a), -math.sin(a)])     # driving direction
    nrm = np.array([-u[1], u[0]])                  # across the road
    q = np.array([sx, sy]) - float(cfg["track"]["progress_cut"]) * u
    t = np.arange(0.0, float(h + w))

    def wall(direction):  # distance from q to the first solid pixel (or the map's edge) along `direction`
        p = q + t[:, None] * direction
        ix, iy = np.floor(p[:, 0]).astype(int), np.floor(p[:, 1]).astype(int)
        off = (ix < 0) | (ix >= w) | (iy < 0) | (iy >= h)
        hit = off | solid[iy.clip(0, h - 1), ix.clip(0, w - 1)]
        return float(t[int(np.argmax(hit))])

    left, right = wall(-nrm), wall(nrm)
    ends = np.stack([q - left * nrm, q + right * nrm])
    across_t = np.arange(-left, right + 1.0)
    p = q + across_t[:, None] * nrm
    depth = field[np.floor(p[:, 1]).astype(int).clip(-1, h) + 1, np.floor(p[:, 0]).astype(int).clip(-1, w) + 1]
    if left + right > 6.0 * max(float(depth.max()), 1.0):
        raise ValueError(f"{label}: start_heading {heading:g} deg runs across the road, not along it (the line "
                         f"across the road through the start is {left + right:.0f} px long on a road about "
                         f"{2 * depth.max():.0f} px wide); give start_heading along the road")

    # pixels of the cut: within 1 px of the start line, 2 px into the walls at both ends
    x0, x1 = (int(np.clip(f(ends[:, 0]) + d, 0, w)) for f, d in ((np.min, -4), (np.max, 5)))
    y0, y1 = (int(np.clip(f(ends[:, 1]) + d, 0, h)) for f, d in ((np.min, -4), (np.max, 5)))
    yy, xx = np.mgrid[y0:y1, x0:x1] + 0.5
    along_px = (xx - q[0]) * u[0] + (yy - q[1]) * u[1]
    across_px = (xx - q[0]) * nrm[0] + (yy - q[1]) * nrm[1]
    cut = np.zeros_like(border)
    cut[y0:y1, x0:x1] = (np.abs(along_px) <= 1.0) & (across_px >= -left - 2.0) & (across_px <= right + 2.0)

    passable = _cells(road & ~cut, cell, np.all)
    hc, wc = passable.shape
    cy, cx = (np.mgrid[0:hc, 0:wc] + 0.5) * cell
    along = (cx - q[0]) * u[0] + (cy - q[1]) * u[1]
    across = (cx - q[0]) * nrm[0] + (cy - q[1]) * nrm[1]
    on_line = (across >= -left) & (across <= right) & (np.abs(along) <= 3.0 * cell)
    front = np.flatnonzero(passable & on_line & (along > 0))
    back = np.flatnonzero(passable & on_line & (along < 0))
    ahead, behind = geodesic_distance(passable, [(front, along.reshape(-1)[front]),
                                                 (back, -along.reshape(-1)[back])], cell)
    total = ahead + behind
    if not np.isfinite(total).any():
        def reach(d):
            if not np.isfinite(d).any():
                return "0 px"
            i, j = np.unravel_index(np.argmax(np.where(np.isfinite(d), d, -1.0)), d.shape)
            return f"{d[i, j]:.0f} px to an end near ({(j + 0.5) * cell:.0f}, {(i + 0.5) * cell:.0f})"
        raise ValueError(f"{label} is not a closed loop: from the start line at ({sx:.0f}, {sy:.0f}) the road runs "
                         f"{reach(ahead)} ahead and {reach(behind)} back, and never comes round to the start "
                         "line again; draw a road that closes on itself")
    length = float(total[np.isfinite(total)].min())
    with np.errstate(invalid="ignore", divide="ignore"):
        progress = np.where(np.isfinite(total), length * ahead / total, np.nan)

    # road cells the shortest paths did not cover (next to walls, on the cut) take their nearest cell's value
    known = np.isfinite(progress)
    _, (ni, nj) = ndimage.distance_transform_edt(~known, return_indices=True)
    arc_field = np.where(_cells(mine, cell, np.any), progress[ni, nj], np.nan).astype(np.float32)

    # points along the road for drawing and checkpoints: the deepest cell of each band of progress, among
    # cells whose shortest lap is not much longer than the road's (this keeps them out of dead-end branches)
    ci, cj = np.nonzero(known)
    deep = field[(ci * cell + cell // 2).clip(0, h - 1) + 1, (cj * cell + cell // 2).clip(0, w - 1) + 1]
    keep = total[ci, cj] <= length + 4.0 * float(deep.max())
    ci, cj, deep = ci[keep], cj[keep], deep[keep]
    band = np.floor(progress[ci, cj] / (2 * cell)).astype(np.int64)
    order = np.lexsort((-deep, band))
    first = order[np.unique(band[order], return_index=True)[1]]
    points = np.stack([(cj[first] + 0.5) * cell, (ci[first] + 0.5) * cell], axis=1)
    return arc_field, length, points, progress[ci[first], cj[first]], ends


# ----------------------------------------------------------------------------------------------
# The disk cache of built maps
# ----------------------------------------------------------------------------------------------
_ARRAYS = ("field", "arc_field", "centerline", "arc", "checkpoint_arc", "checkpoints")
_SCALARS = ("length", "checkpoint_spacing", "arc_cell", "distance_cap", "start_heading")
_ENTRY_FILES = frozenset(_ARRAYS + _SCALARS + ("key", "border", "shape", "start", "start_line", "digest"))
_NOT_IN_KEY = ("cache_dir", "cache_max_bytes", "max_pixels")  # map settings that do not change a built track
_ENTRY_NAME = re.compile(r".+-[0-9a-f]{32}\.npz")  # the names _cache_entry gives: the only files evicted
_TEMP_NAME = re.compile(r"\..+-[0-9a-f]{32}\.npz\.\d+(-[0-9a-f]{8})?\.tmp")  # the names _cache_save writes first
STALE_TEMP_S = 3600.0  # s: a temporary entry file older than this was left by a killed writer; a save deletes it


def _cache_key(data: bytes, color, tolerance, start, heading, centerline) -> str:
    """A hash of the file's bytes and of everything the built track depends on."""
    cfg = _cfg()
    settings = {"version": CACHE_VERSION, "color": [int(c) for c in color], "tolerance": tolerance,
                "start": list(start), "heading": heading,
                "centerline": None if centerline is None else hashlib.sha256(centerline.tobytes()).hexdigest(),
                "map": {k: v for k, v in cfg["map"].items() if k not in _NOT_IN_KEY},
                "track": {k: v for k, v in cfg["track"].items() if k != "shapes"}, "car": cfg["car"]}
    digest = hashlib.sha256(data)
    digest.update(json.dumps(settings, sort_keys=True, default=str).encode())
    return digest.hexdigest()


def _cache_entry(cache_dir, path: Path, key: str) -> Path | None:
    if cache_dir is None or cache_dir is False:
        return None
    return Path(os.path.expanduser(str(cache_dir))) / f"{path.stem}-{key[:32]}.npz"


def _digest(arrays: dict) -> str:
    """sha256 over every array's name, dtype, shape and bytes, by name: stored in an entry when it is saved
    and recomputed when it is loaded, so an array changed, cut short or swapped since is caught."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        digest.update(a.reshape(-1).view(np.uint8))
    return digest.hexdigest()


def _cache_save(track: Track, entry: Path, key: str, cap: int | None = None) -> None:
    """Write ``track`` to ``entry`` atomically (a temporary file, then ``os.replace``) with its content hash,
    then tidy the folder (:func:`_cache_tidy`, ``cap`` bytes). A folder that cannot be written is a warning."""
    arrays = {k: getattr(track, k).numpy() for k in _ARRAYS}
    arrays.update({k: np.asarray(getattr(track, k)) for k in _SCALARS})
    arrays.update(key=np.asarray(key), border=np.packbits(track.border.numpy(), axis=None),
                  shape=np.asarray(track.border.shape), start=np.asarray(track.start),
                  start_line=np.asarray(np.zeros((0, 2)) if track.start_line is None else track.start_line.numpy()))
    arrays["digest"] = np.asarray(_digest(arrays))
    tmp = entry.with_name(f".{entry.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")  # unique per writer
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, entry)  # atomic: a reader never sees half an entry
    except OSError as err:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        warnings.warn(f"could not write the track cache entry {str(entry)!r} ({err}); "
                      "set map.cache_dir to a writable folder or null", stacklevel=3)
        return
    _cache_tidy(entry.parent, cap)


def _cache_tidy(folder: Path, cap: int | None) -> None:
    """Delete the temporary files of writers killed more than ``STALE_TEMP_S`` ago, then the least recently
    used entries (oldest mtime first; loading an entry touches it) until the entries total at most ``cap``
    bytes (``None``: no cap). Only files named as this module names them are deleted, never another file of
    the folder; one that another process deletes meanwhile is skipped."""
    try:
        listing = list(os.scandir(folder))
    except OSError:
        return
    now = time.time()
    entries = []
    for item in listing:
        try:
            if not item.is_file(follow_symlinks=False):
                continue
            if _TEMP_NAME.fullmatch(item.name):
                if now - item.stat(follow_symlinks=False).st_mtime > STALE_TEMP_S:
                    os.unlink(item.path)
            elif _ENTRY_NAME.fullmatch(item.name):
                st = item.stat(follow_symlinks=False)
                entries.append((st.st_mtime_ns, item.name, st.st_size))
        except OSError:  # gone meanwhile (another process tidied the folder), or not ours to delete
            continue
    if cap is None:
        return
    total = sum(size for _, _, size in entries)
    for _, name, size in sorted(entries):
        if total <= cap:
            break
        try:
            os.unlink(folder / name)
        except FileNotFoundError:  # another process evicted it first
            pass
        except OSError:
            continue
        total -= size


def _cache_load(cls, entry: Path, key: str, size: tuple[int, int], start, heading) -> Track | None:
    """The cached track of the ``size = (width, height)`` map, verified (:func:`_read_entry`), or ``None``:
    when there is no entry, or the entry cannot be read or fails a check. Such an entry is never trusted:
    it is deleted (with a warning) and the caller rebuilds the track. Using an entry touches its mtime, so
    the cache evicts the least recently used first."""
    try:
        f = open(entry, "rb")
    except OSError:  # none (or not readable: the save that follows warns if it cannot replace it either)
        return None
    with f:
        seen = os.fstat(f.fileno())
        try:
            track = _read_entry(cls, f, key, size, start, heading)
        except Exception as err:  # truncated, corrupt, poisoned or foreign: rebuild it (it is only a cache)
            problem = " ".join(f"{type(err).__name__}: {err}".split())
            track = None
    if track is None:
        _discard(entry, seen)
        warnings.warn(f"the track cache entry {str(entry)!r} failed its checks ({problem}); deleted it, rebuilding "
                      "the map", RuntimeWarning, stacklevel=3)
        return None
    try:
        os.utime(entry)
    except OSError:
        pass
    return track


def _discard(entry: Path, seen: os.stat_result) -> None:
    """Delete ``entry`` if it is still the file that was read (another process may have replaced it with a
    good one meanwhile), and nothing if it is gone."""
    try:
        now = os.stat(entry)
        if (now.st_ino, now.st_dev) == (seen.st_ino, seen.st_dev):
            os.unlink(entry)
    except OSError:
        pass


class _BadEntry(ValueError):
    """A cache entry that a track built from its file with its settings could not hold."""


def _need(ok, what: str) -> None:
    if not ok:
        raise _BadEntry(what)


def _in_range(a: np.ndarray, low: float, high: float) -> bool:
    """``a`` is empty or finite within ``[low, high]``, with float32 rounding of ``high`` allowed."""
    return a.size == 0 or bool(np.isfinite(a).all() and a.min() >= low and a.max() <= high * (1 + 1e-6))


def _read_entry(cls, f, key: str, size: tuple[int, int], start, heading) -> Track:
    """The track in the open entry file ``f``, after checking everything it holds against what a track of
    the ``(width, height)`` map built with these settings holds: the content hash stored at save (which
    catches any change since), the key, and the shapes, dtypes and value ranges the track needs (which
    catch a hash-consistent entry that a faulty writer made). Raises on the first failure."""
    cfg = _cfg()
    w, h = size
    with np.load(f, allow_pickle=False) as z:
        _need(set(z.files) == _ENTRY_FILES, f"it holds {sorted(z.files)}")
        # what reading it allocates, from the zip's directory before any array is read (an entry is ~5 B/px)
        stored = sum(info.file_size for info in z.zip.infolist())
        _need(stored <= 16 * (h + 2) * (w + 2) + 2**20, f"it unpacks to {stored} bytes, too many for the map")
        a = {k: z[k] for k in z.files}
    _need(a["key"].shape == () and str(a["key"]) == key, "it holds another key")
    digest = a.pop("digest")
    _need(digest.shape == () and str(digest) == _digest(a), "its content hash does not match its arrays")

    for k in _SCALARS:
        _need(a[k].shape == () and a[k].dtype.kind in "fiu", f"{k} is not a number")
    sc = {k: a[k].item() for k in _SCALARS}
    shape = a["shape"]
    _need(shape.dtype.kind in "iu" and shape.tolist() == [h, w], f"it is for a map of shape {shape.tolist()}, "
          f"the file is {w} x {h} px")
    packed = a["border"]
    _need(packed.dtype == np.uint8 and packed.shape == (-(-h * w // 8),), "border is not the packed H x W raster")
    border = np.unpackbits(packed, count=h * w).reshape(h, w).astype(bool)
    _need(not border.all(), "border has no road")
    cap = float(cfg["map"]["distance_cap"])
    _need(sc["distance_cap"] == cap, "distance_cap differs from the config's")
    length = sc["length"]
    _need(math.isfinite(length) and length > 0, f"length {length} is not a positive number")
    field = a["field"]
    _need(field.dtype == np.float32 and field.shape == (h + 2, w + 2), "field is not float32 [H + 2, W + 2]")
    _need(_in_range(field, 0.0, cap), f"field is not finite within [0, {cap:g}]")
    _need(np.array_equal(field == 0, np.pad(border, 1, constant_values=True)), "field is not 0 exactly on the border")
    cell = sc["arc_cell"]
    _need(isinstance(cell, int) and cell in (int(cfg["track"]["progress_cell"]), int(cfg["track"]["arc_cell"])),
          f"arc_cell {cell!r} is not the config's")
    arc_field = a["arc_field"]
    _need(arc_field.dtype == np.float32 and arc_field.shape == (-(-h // cell), -(-w // cell)),
          "arc_field is not float32 on the map's cells")
    known = arc_field[~np.isnan(arc_field)]
    _need(known.size and _in_range(known, 0.0, length), "arc_field is not NaN or within [0, length]")
    pts, arc = a["centerline"], a["arc"]
    _need(pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1:] == (2,) and len(pts) and np.isfinite(pts).all(),
          "centerline is not finite float32 [M, 2]")
    _need(arc.dtype == np.float32 and arc.shape == (len(pts),) and _in_range(arc, 0.0, length),
          "arc is not float32 [M] within [0, length]")
    points, along = a["checkpoints"], a["checkpoint_arc"]
    _need(points.dtype == np.float32 and points.ndim == 2 and points.shape[1:] == (2,) and len(points)
          and np.isfinite(points).all(), "checkpoints are not finite float32 [K, 2]")
    _need(along.dtype == np.float32 and along.shape == (len(points),) and _in_range(along, 0.0, length),
          "checkpoint_arc is not float32 [K] within [0, length]")
    _need(math.isclose(sc["checkpoint_spacing"] * len(points), length, rel_tol=1e-9),
          "checkpoint_spacing times the checkpoints is not the lap")
    _need(a["start"].shape == (2,) and tuple(a["start"].tolist()) == tuple(start) and sc["start_heading"] == heading,
          "its start differs from the one asked for")
    line = a["start_line"]
    _need(line.dtype.kind == "f" and line.shape in {(0, 2), (2, 2)} and np.isfinite(line).all(),
          "start_line is not finite [2, 2] or empty")

    track = object.__new__(cls)
    track.border = torch.from_numpy(border)
    track.height, track.width = h, w
    for k in _ARRAYS:
        setattr(track, k, torch.from_numpy(a[k]))
    for k in _SCALARS:
        setattr(track, k, sc[k])
    track.start = tuple(float(v) for v in a["start"])
    track.start_line = torch.from_numpy(line) if len(line) else None
    track._build_ray_table()  # the ray table is never stored: it is derived from the checked field
    track._build_arc_table()
    return track


# ----------------------------------------------------------------------------------------------
# Built-in procedural tracks
# ----------------------------------------------------------------------------------------------
def _place(curve: np.ndarray, start: np.ndarray, heading: float, halfwidth: float, width: int, height: int,
           margin: float) -> np.ndarray:
    """Rigidly move (and if needed shrink about the start) a closed curve so that some point of it sits
    on ``start`` with its tangent along ``heading``, choosing the point that needs the least shrinking."""
    want = np.array([math.cos(heading), -math.sin(heading)])
    best, best_scale = None, -1.0
    lo = np.array([margin + halfwidth, margin + halfwidth])
    hi = np.array([width - 1 - margin - halfwidth, height - 1 - margin - halfwidth])
    for direction in (1, -1):
        c = curve[::direction]
        tang = np.roll(c, -1, axis=0) - np.roll(c, 1, axis=0)
        for i in range(0, len(c), max(1, len(c) // 360)):
            t = tang[i] / np.linalg.norm(tang[i])
            cos, sin = float(t @ want), float(t[0] * want[1] - t[1] * want[0])
            rot = np.array([[cos, -sin], [sin, cos]])
            q = (c - c[i]) @ rot.T  # offsets from the start, tangent now along `want`
            with np.errstate(divide="ignore", invalid="ignore"):
                up = np.where(q > 0, (hi - start) / q, np.inf)
                down = np.where(q < 0, (lo - start) / q, np.inf)
            scale = float(min(up.min(), down.min(), 1.0))
            if scale > best_scale:
                best_scale, best = scale, start + scale * q
    if best_scale <= 0.2:
        raise ValueError("the track cannot be placed through the start inside the map")
    return best


@functools.lru_cache(maxsize=16)
def _builtin_cached(name: str, seed: int | None, width: float | None) -> Track:
    cfg = _cfg()
    shape = cfg["track"]["shapes"][name]
    road = float(shape["width"] if width is None else width)
    phi = np.linspace(0.0, 2.0 * math.pi, 4096, endpoint=False)
    rng = np.random.default_rng(seed) if seed is not None else None
    r = np.ones_like(phi)
    for k, a, p in shape["harmonics"]:
        if rng is not None:
            p = p + rng.normal(0.0, cfg["track"]["phase_jitter"])
        r += a * np.cos(k * phi + p)
    r *= float(shape["radius"])
    curve = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    w, h = int(cfg["map"]["width"]), int(cfg["map"]["height"])
    start = np.asarray(cfg["car"]["start"], dtype=float)
    placed = _place(curve, start, math.radians(cfg["car"]["start_heading"]), road / 2.0, w, h,
                    float(cfg["track"]["margin"]))
    samples = _resample_closed(placed, float(cfg["track"]["sample_spacing"]))
    seeds = torch.zeros(h, w, dtype=torch.bool)
    ix = torch.as_tensor(samples[:, 0]).floor().long().clamp(0, w - 1)
    iy = torch.as_tensor(samples[:, 1]).floor().long().clamp(0, h - 1)
    seeds[iy, ix] = True
    border = distance_to(seeds, road / 2.0 + 1.0) > road / 2.0
    label = name if seed is None else f"{name}-{seed}"
    return Track(border, samples, start, cfg["car"]["start_heading"], name=label, arc_radius=road / 2.0 + 2.0)

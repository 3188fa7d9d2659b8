"""Race tracks for the car task: occupancy rasters, centre lines, checkpoints, fast ray casting.

Implements the map of SPEC.md "envs/car" (paper Appendix B.1: a 2000 x 2080 px map where a border
colour marks off-track). A :class:`Track` holds

* ``border`` ``[H, W]`` bool: True where the pixel is off-track (border); everything outside the
  raster counts as border too;
* ``centerline`` ``[M, 2]`` (x, y) px, a closed polyline sampled every ``sample_spacing`` px, whose
  first point is the one nearest the start, and ``arc`` ``[M]`` its cumulative length (lap ``length``);
* ``checkpoints`` ``[K, 2]`` spaced evenly along the centre line (``checkpoint_arc`` ``[K]``);
* ``start`` (x, y) and ``start_heading`` (deg) on the road;
* ``field`` ``[H + 2, W + 2]``: the Euclidean distance from each pixel centre to the nearest border
  pixel centre (capped at ``distance_cap``), computed once on the raster padded with a border ring;
* ``arc_field`` ``[H / c, W / c]``: the arc length of the centre-line sample nearest each cell of
  ``c = arc_cell`` px (NaN far from the centre line), so progress along the track is one lookup per car.

Coordinates are image pixels: x is the column, y the row (down); heading 0 points to +x and
positive headings turn counter-clockwise on screen (the tutorial's convention).

Ray casting (:meth:`Track.cast`) is sphere tracing on integer ray lengths: at length ``L`` the ray's
pixel has border distance ``D``, so no border pixel can be met before ``L + D - sqrt(2)``; the ray
jumps by ``max(1, floor(D - sqrt 2))``. Every length it skips is one the tutorial's pixel-by-pixel
march (length 0, 1, 2, ... until the pixel at ``floor(origin + L dir)`` is border, or ``max_length``)
would have passed too, so both return the same integer distance (tests compare them).

Built-in tracks (``Track.builtin(name, seed=None, width=None)``, names in ``configs/car.yaml``) are
polar curves with a few harmonics, placed so the start lies on the centre line heading along it and
scaled about the start to fit the map; the default ``"paper"`` has tight turns. A seed jitters the
harmonics' phases. PNG maps (``Track.from_png``) take their centre line from the caller
(``centerline=`` points, in driving order) or, by default, derive it by following the ridge of the
distance field from the start in the start heading until the loop closes (a ValueError asks for
``centerline=`` when it does not).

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
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

import configs

SQRT2 = math.sqrt(2.0)
_STEP_MARGIN = SQRT2 + 1e-4  # the sphere-tracing bound D - sqrt(2), with a hair of float slack


@functools.lru_cache(maxsize=1)
def _cfg() -> dict:
    """``configs/car.yaml``, parsed once (treat as read-only)."""
    return configs.load("car")


# ----------------------------------------------------------------------------------------------
# Raster helpers
# ----------------------------------------------------------------------------------------------
def distance_to(mask: Tensor, cap: float) -> Tensor:
    """Distance (px) from each pixel centre of ``mask [H, W]`` to the nearest True pixel centre,
    capped at ``cap`` (float32 ``[H, W]``). Exact below the cap: an exact distance per column (by
    cumulative max/min of indices), then a windowed minimum over the ``2 cap + 1`` columns that can
    hold the nearest one."""
    h, w = mask.shape
    c = int(math.ceil(cap))
    rows = torch.arange(h, dtype=torch.float32, device=mask.device).unsqueeze(1).expand(h, w)
    big = torch.tensor(1e9, device=mask.device)
    prev = torch.where(mask, rows, -big).cummax(0).values
    nxt = torch.where(mask, rows, big).flip(0).cummin(0).values.flip(0)
    g2 = (torch.minimum(rows - prev, nxt - rows).clamp_max(c + 1) ** 2).T.contiguous()  # [W, H]
    gp = torch.nn.functional.pad(g2, (0, 0, c, c), value=float("inf"))
    d2, tmp = g2.clone(), torch.empty_like(g2)
    for o in range(-c, c + 1):  # 2c + 1 whole-raster ops on contiguous row blocks, no pixel loop
        if o:
            torch.add(gp[c + o: c + o + w], float(o * o), out=tmp)
            torch.minimum(d2, tmp, out=d2)
    d2 = d2.T
    return d2.sqrt().clamp_max(float(cap)).contiguous()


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


def _color(value, name: str = "border_color") -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape not in {(3,), (4,)} or not np.all(np.isfinite(arr)) or (
            arr.min() < 0 or arr.max() > 255 or np.any(arr != np.round(arr))):
        raise ValueError(f"{name} must be an (R, G, B) triple of ints in 0..255, got {value!r}")
    return arr[:3].astype(np.int64)


# ----------------------------------------------------------------------------------------------
# The track
# ----------------------------------------------------------------------------------------------
class Track:
    """An occupancy raster with a centre line, checkpoints, a start pose and a distance field.

    Args:
        border: ``[H, W]`` bool (True = off-track), tensor or array.
        centerline: ``[M, 2]`` (x, y) points of the closed centre line in driving order (resampled
            every ``sample_spacing`` px and rolled to start at the point nearest ``start``).
        start: (x, y) px of the car's centre; must be a road pixel.
        start_heading: deg.
        name: a label.
        checkpoint_spacing: px of centre line between checkpoints (default from the config).
        arc_radius: how far from the centre line progress is defined (default: the widest road).
    """

    sphere_iterations = 10  # sphere-tracing jumps before the dense tail (a speed knob, not a result)
    dense_chunk = 32        # integer lengths tested at once per remaining ray in the tail

    def __init__(self, border, centerline, start, start_heading: float = 0.0, name: str = "track",
                 checkpoint_spacing: float | None = None, arc_radius: float | None = None):
        cfg = _cfg()
        border = torch.as_tensor(np.asarray(border) if not isinstance(border, Tensor) else border)
        if border.dim() != 2 or min(border.shape) < 2:
            raise ValueError(f"border must be a 2-D [H, W] raster, got shape {tuple(border.shape)}")
        self.border = border.bool().cpu().contiguous()
        self.height, self.width = self.border.shape
        if not bool((~self.border).any()):
            raise ValueError(f"track {name!r} has no road pixels (every pixel is border)")
        self.name = name
        self.start = self._check_start(start, name)
        try:
            self.start_heading = float(start_heading)
        except (TypeError, ValueError):
            raise ValueError(f"start_heading must be a number of degrees, got {start_heading!r}") from None
        if not math.isfinite(self.start_heading):
            raise ValueError(f"start_heading must be finite, got {start_heading!r}")
        self.distance_cap = float(cfg["map"]["distance_cap"])
        self.field = border_distance_field(self.border, self.distance_cap)

        spacing = float(cfg["track"]["sample_spacing"])
        pts = np.asarray(centerline, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3 or not np.all(np.isfinite(pts)):
            raise ValueError(f"centerline must be [M >= 3, 2] finite (x, y) points, got shape {pts.shape}")
        pts = _resample_closed(pts, spacing)
        first = int(np.argmin(((pts - np.asarray(self.start)) ** 2).sum(1)))
        pts = np.roll(pts, -first, axis=0)
        self.centerline = torch.as_tensor(pts, dtype=torch.float32)
        arc, self.length = _arc(pts)
        self.arc = torch.as_tensor(arc, dtype=torch.float32)

        # progress lookup on a coarse grid of `arc_cell` px cells (one lookup per car per step)
        cell = int(cfg["track"]["arc_cell"])
        road_halfwidth = float(self.field[1:-1, 1:-1].max())
        # a road width around the centre line: covers corners that a traced centre line cuts
        radius = (2.0 * road_halfwidth + 2.0) if arc_radius is None else float(arc_radius)
        self.arc_cell = cell
        hc, wc = -(-self.height // cell), -(-self.width // cell)
        sub = max(1, int(round(cell / spacing)))
        _, self.arc_field = _nearest_arc(pts[::sub] / cell, arc[::sub], radius / cell + SQRT2,
                                         hc, wc)

        step = float(cfg["track"]["checkpoint_spacing"] if checkpoint_spacing is None else checkpoint_spacing)
        if not step > 0:
            raise ValueError(f"checkpoint_spacing must be > 0 px, got {checkpoint_spacing!r}")
        k = max(1, int(round(self.length / step)))
        self.checkpoint_spacing = self.length / k
        self.checkpoint_arc = torch.arange(k, dtype=torch.float32) * self.checkpoint_spacing
        idx = np.searchsorted(arc, self.checkpoint_arc.numpy(), side="right") - 1
        self.checkpoints = self.centerline[torch.as_tensor(idx.clip(0, len(pts) - 1))]

    # -- validation ------------------------------------------------------------------------------
    def _check_start(self, start, name) -> tuple[float, float]:
        try:
            x, y = (float(v) for v in start)
        except (TypeError, ValueError):
            raise ValueError(f"start must be an (x, y) pair of px, got {start!r}") from None
        if not (0 <= x < self.width and 0 <= y < self.height):
            raise ValueError(f"start {start!r} lies outside the {self.width} x {self.height} map {name!r}")
        if bool(self.border[int(y), int(x)]):
            raise ValueError(f"start {start!r} is off the road (a border pixel) of map {name!r}; "
                             "pass start=(x, y) on the road")
        return x, y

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

    def cast(self, x: Tensor, y: Tensor, angle: Tensor, max_length: float | None = None) -> Tensor:
        """Integer distance (px, as ``x``'s float dtype) to the first border pixel along each ray.

        ``x``, ``y``, ``angle`` (radians, 0 = +x, counter-clockwise on screen) broadcast to any shape;
        every ray is traced at once. Equals the pixel-by-pixel march described in the module docstring.
        """
        max_length = float(_cfg()["radar"]["max_length"] if max_length is None else max_length)
        x, y, angle = torch.broadcast_tensors(x, y, angle)
        shape = x.shape
        flat_field = self.field.reshape(-1)
        ox, oy, a = x.reshape(-1), y.reshape(-1), angle.reshape(-1)
        dx, dy = a.cos(), -a.sin()
        length = torch.zeros_like(ox)
        out = torch.empty_like(ox)
        ids = torch.arange(ox.numel(), device=ox.device)
        wp, hp = self.width + 1, self.height + 1

        def depth(lengths, ox, oy, dx, dy):
            ix = ((ox + lengths * dx).floor() + 1.0).clamp_(0, wp)
            iy = ((oy + lengths * dy).floor() + 1.0).clamp_(0, hp)
            return flat_field[(iy * (wp + 1) + ix).long()]

        for _ in range(self.sphere_iterations):
            d = depth(length, ox, oy, dx, dy)
            go = (d > 0) & (length < max_length)
            step = (d - _STEP_MARGIN).floor().clamp_min_(1.0)
            length = torch.where(go, (length + step).clamp_max_(max_length), length)
            n_go = int(go.sum())
            if n_go < 0.5 * go.numel():  # compact to the rays still marching: most stop in a few jumps
                stop = ~go
                out[ids[stop]] = length[stop]
                ids, ox, oy, dx, dy, length = ids[go], ox[go], oy[go], dx[go], dy[go], length[go]
            if n_go == 0:
                break
        # the tail (rays grazing a wall, where sphere tracing creeps 1 px per jump): test the next
        # `dense` integer lengths of every remaining ray at once, exactly as the 1 px march would
        offsets = torch.arange(self.dense_chunk, device=ox.device, dtype=ox.dtype)
        while ids.numel():
            cand = (length.unsqueeze(-1) + offsets).clamp_max_(max_length)
            hit = (depth(cand, ox[:, None], oy[:, None], dx[:, None], dy[:, None]) == 0) | (cand >= max_length)
            first = torch.where(hit.any(-1), hit.float().argmax(-1), hit.new_full(hit.shape[:1], -1, dtype=torch.long))
            done = first >= 0
            out[ids[done]] = cand[done, first[done]]
            keep = ~done
            ids, ox, oy, dx, dy = ids[keep], ox[keep], oy[keep], dx[keep], dy[keep]
            length = length[keep] + self.dense_chunk
        return out.reshape(shape)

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
    def from_png(cls, path, border_color=(255, 255, 255), start=None, start_heading=None,
                 centerline=None, name: str | None = None) -> Track:
        """Load a tutorial-style map: pixels of ``border_color`` are off-track, all others road.

        ``start`` / ``start_heading`` default to the car's start in the config; ``centerline``
        (points in driving order) defaults to the ridge of the distance field traced from the start.
        Raises ValueError for a file that is not an image, a bad colour, no road, a start off the road.
        """
        cfg = _cfg()
        color = _color(border_color)
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"map {str(path)!r} is not a file")
        import matplotlib.image as mpimg

        try:
            img = mpimg.imread(path)
        except Exception as err:  # PIL raises several types for a non-image
            raise ValueError(f"map {str(path)!r} is not a readable image: {err}") from None
        img = np.asarray(img)
        if img.dtype.kind == "f":
            img = np.round(img * 255.0)
        img = img.astype(np.int64)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        if img.ndim != 3 or img.shape[2] < 3:
            raise ValueError(f"map {str(path)!r} must be an RGB(A) or grey image, got shape {img.shape}")
        border = np.all(img[..., :3] == color, axis=2)
        if border.all():
            raise ValueError(f"map {str(path)!r} has no road pixels: every pixel has the border colour "
                             f"{tuple(int(c) for c in color)}")
        start = cfg["car"]["start"] if start is None else start
        heading = cfg["car"]["start_heading"] if start_heading is None else start_heading
        border_t = torch.as_tensor(border)
        if centerline is None:
            probe = object.__new__(cls)
            probe.border, probe.height, probe.width = border_t, *border.shape
            probe._check_start(start, str(path))
            field = border_distance_field(border_t, float(cfg["map"]["distance_cap"]))
            centerline = trace_centerline(field, start, float(heading))
        return cls(border_t, centerline, start, heading, name=name or path.stem)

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


def trace_centerline(field: Tensor, start: Sequence[float], heading_deg: float) -> np.ndarray:
    """Follow the ridge of the border distance ``field`` (padded, as :func:`border_distance_field`)
    from ``start`` in direction ``heading_deg`` until the loop closes; returns ``[M, 2]`` points.

    At each step of ``trace.step`` px the direction is the one, within +- ``trace.fan_deg`` of the
    current heading, whose point ``lookahead`` steps ahead lies deepest inside the road.
    """
    tc = _cfg()["track"]["trace"]
    step, lookahead = float(tc["step"]), float(tc["lookahead"])
    fan = np.deg2rad(np.linspace(-tc["fan_deg"], tc["fan_deg"], int(tc["fan_count"])))
    f = field.cpu().numpy()
    h, w = f.shape

    def depth(px, py):
        ix = np.clip(np.floor(px).astype(int) + 1, 0, w - 1)
        iy = np.clip(np.floor(py).astype(int) + 1, 0, h - 1)
        return f[iy, ix]

    p = np.asarray(start, dtype=float)
    a = math.radians(heading_deg)
    pts = [p.copy()]
    max_steps = int(4 * (h + w) / step) * 2
    for i in range(max_steps):
        cand = a + fan
        reach = step * lookahead
        score = depth(p[0] + reach * np.cos(cand), p[1] - reach * np.sin(cand)) - 1e-3 * np.abs(fan)
        a = float(cand[int(np.argmax(score))])
        p = p + step * np.array([math.cos(a), -math.sin(a)])
        if depth(p[:1], p[1:])[0] <= 0:
            raise ValueError(f"could not trace the centre line: the ridge walk from {tuple(start)} ran off "
                             "the road; pass centerline=[(x, y), ...] in driving order")
        if i >= tc["min_steps"] and np.linalg.norm(p - pts[0]) < 1.5 * step:
            return np.asarray(pts)
        pts.append(p.copy())
    raise ValueError(f"could not trace the centre line from {tuple(start)}: the ridge walk did not close "
                     f"the loop in {max_steps} steps; pass centerline=[(x, y), ...] in driving order")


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

"""Tests of envs.tracks: ray casting against a pixel-by-pixel march and geometry, built-ins, and hand-drawn
PNG maps (tests/drawn_maps.py): loading, radars on the raw image, progress along the road over laps, the
disk cache, the map picture, and the one-line errors of bad maps."""

from __future__ import annotations

import json
import math
import os
import struct
import time
import warnings
import zlib

import numpy as np
import pytest
import torch
from PIL import Image

import envs.tracks as tracks
from envs.car import FASTER, LEFT, RIGHT, SLOWER, CarEnv
from envs.render import load_trajectory, main
from envs.tracks import Track, distance_to
from tests import drawn_maps as dm

pytestmark = pytest.mark.usefixtures("track_cache_in_tmp")  # built maps never reach the user's cache


def ring_track(width=300, height=200, inner=60, start=(150.0, 40.0)) -> Track:
    """A rectangular ring road: outer wall 10 px from the edge, an inner island `inner` px in."""
    y, x = np.mgrid[0:height, 0:width]
    outer = (x < 10) | (x >= width - 10) | (y < 10) | (y >= height - 10)
    island = (x >= inner + 10) & (x < width - inner - 10) & (y >= inner + 10) & (y < height - inner - 10)
    c = 10 + inner / 2
    centre = [(c, c), (width - c, c), (width - c, height - c), (c, height - c)][::-1]
    return Track(outer | island, centre[::-1], start, 0.0, name="ring")


def box_track(width=200, height=120, start=(50.5, 60.5)) -> Track:
    y, x = np.mgrid[0:height, 0:width]
    border = (x < 10) | (x >= width - 10) | (y < 10) | (y >= height - 10)
    pts = [(30, 30), (width - 30, 30), (width - 30, height - 30), (30, height - 30)]
    return Track(border, pts, start, 0.0, name="box")


def reference_march(track: Track, x: float, y: float, angle: float, max_length: int = 300) -> int:
    """The tutorial's way: step 1 px at a time until the pixel is border (or off the map)."""
    border = track.border.numpy()
    h, w = border.shape
    length = 0
    while length < max_length:
        px = math.floor(x + length * math.cos(angle))
        py = math.floor(y - length * math.sin(angle))
        if not (0 <= px < w and 0 <= py < h) or border[py, px]:
            break
        length += 1
    return length


def test_radar_matches_geometry_on_hand_made_track():
    track = box_track()
    x0, y0 = 50.5, 60.5
    # walls: x = 190 (right), x = 10 (left edge of road), y = 10 (top), y = 110 (bottom)
    expected = {0: 190 - x0, 90: y0 - 10, 180: x0 - 10, -90: 110 - y0, 45: (y0 - 10) * math.sqrt(2),
                -45: (110 - y0) * math.sqrt(2)}
    ang = torch.tensor([math.radians(a) for a in expected], dtype=torch.float64)
    d = track.cast(torch.full_like(ang, x0), torch.full_like(ang, y0), ang)
    for got, want in zip(d.tolist(), expected.values()):
        assert abs(got - want) <= 1.0, (got, want)
    # capped at max_length
    far = track.cast(torch.tensor([x0]), torch.tensor([y0]), torch.tensor([0.0]), max_length=50)
    assert far.item() == 50


def test_cast_equals_reference_march_on_builtin_track():
    track = Track.builtin("paper")
    g = torch.Generator().manual_seed(0)
    road = (~track.border).nonzero()
    pick = road[torch.randint(len(road), (150,), generator=g)]
    y = pick[:, 0].double() + torch.rand(150, generator=g, dtype=torch.float64)
    x = pick[:, 1].double() + torch.rand(150, generator=g, dtype=torch.float64)
    a = (torch.rand(150, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    got = track.cast(x, y, a)
    ref = torch.tensor([reference_march(track, *v) for v in zip(x.tolist(), y.tolist(), a.tolist())],
                       dtype=torch.float64)
    assert torch.equal(got, ref)
    got32 = track.cast(x.float(), y.float(), a.float())
    assert (got32 - ref.float()).abs().max() <= 1.0


def test_distance_field_is_exact_euclidean():
    g = torch.Generator().manual_seed(1)
    mask = torch.rand(40, 50, generator=g) < 0.02
    mask[0, 0] = True
    d = distance_to(mask, cap=30)
    pts = mask.nonzero().float()
    yy, xx = torch.meshgrid(torch.arange(40.0), torch.arange(50.0), indexing="ij")
    brute = ((yy[..., None] - pts[:, 0]) ** 2 + (xx[..., None] - pts[:, 1]) ** 2).min(-1).values.sqrt()
    assert torch.allclose(d, brute.clamp_max(30), atol=1e-4)


def test_builtin_tracks():
    track = Track.builtin("paper")
    assert track.border.shape == (2080, 2000)
    assert not track.border[920, 830]
    assert track.start == (830.0, 920.0) and track.start_heading == 0.0
    assert track.length > 3000 and len(track.checkpoints) >= 10
    assert not track.is_border(track.checkpoints[:, 0], track.checkpoints[:, 1]).any()
    assert Track.builtin("paper") is track  # cached
    other = Track.builtin("paper", seed=3)
    assert not torch.equal(other.border, track.border)
    with pytest.raises(ValueError, match="unknown built-in track"):
        Track.builtin("nope")
    with pytest.raises(ValueError, match="width"):
        Track.builtin("paper", width=10)


def test_png_round_trip(tmp_path):
    track = ring_track()
    path = track.to_png(tmp_path / "ring.png")
    loaded = Track.from_png(path, start=(150.0, 40.0), start_heading=0.0, cache_dir=False)
    assert torch.equal(loaded.border, track.border)
    # the lap is the shortest way round: the island's 2 x (160 + 60) px perimeter, corners cut by a cell
    assert 440 <= loaded.length < 450
    # progress is defined on every road pixel of the loaded map
    road = (~loaded.border).nonzero()
    assert torch.isfinite(loaded.arc_at(road[:, 1].float() + 0.5, road[:, 0].float() + 0.5)).all()


# ----------------------------------------------------------------------------------------------
# Hand-drawn maps
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    """name -> (path, centre line [M, 2] in driving order, start (x, y), heading): drawn once per module."""
    d = tmp_path_factory.mktemp("maps")
    s = dm.SMALL_START
    out = {}

    def add(name, img, centre, start=s[:2], heading=s[2], suffix=".png", **save):
        path = d / f"{name}{suffix}"
        Image.fromarray(img).save(path, **save)
        out[name] = (path, centre, start, heading)

    small, centre = dm.draw(dm.SMALL_SIZE, dm.SMALL, start=s, start_half=50, noise=3.0)
    add("small", small, centre)
    add("small_jpeg", small, centre, suffix=".jpg", quality=80)
    img, _ = dm.draw(dm.SMALL_SIZE, dm.SMALL, start=s, start_half=50, extra_strokes=[dm.SMALL_BRANCH], rgba=True,
                     transparent_border=True)
    add("branch_rgba", img, centre)
    img, open_centre = dm.draw(dm.SMALL_SIZE, dm.SMALL_OPEN, closed=False, start=s, start_half=50)
    add("open", img, open_centre)
    img, _ = dm.draw(dm.SMALL_SIZE, dm.SMALL, start=s, start_half=50, extra_strokes=[dm.SMALL_SECOND])
    add("two_roads", img, centre)
    img, centre = dm.draw((1920, 1080), dm.MEANDER, start=(860, 950, 0), noise=4.0, seed=1)
    add("meander", img, centre, start=(860.0, 950.0), heading=0.0)
    ring = dm.ring(d / "ring.png")
    phi = np.linspace(0.0, 2 * math.pi, 2000, endpoint=False)
    out["ring"] = (ring, np.stack([320 + 160 * np.cos(phi), 240 + 160 * np.sin(phi)], 1)[::-1], (320.0, 400.0), 0.0)
    return out


def load(maps, name, **kw) -> Track:
    path, _, start, heading = maps[name]
    return Track.from_png(path, start=kw.pop("start", start), start_heading=kw.pop("start_heading", heading), **kw)


def raw_border(path, tolerance=64) -> np.ndarray:
    """The tutorial's test on the raw image, with a tolerance: every channel within it of white (transparent
    pixels are white)."""
    img = np.asarray(Image.open(path).convert("RGBA")).astype(float)
    rgb = np.round(img[..., :3] * img[..., 3:] / 255 + 255 * (1 - img[..., 3:] / 255))
    return (np.abs(rgb - 255) <= tolerance).all(-1)


def march(border: np.ndarray, x: float, y: float, angle: float, max_length: int = 300) -> int:
    h, w = border.shape
    length = 0
    while length < max_length:
        px, py = math.floor(x + length * math.cos(angle)), math.floor(y - length * math.sin(angle))
        if not (0 <= px < w and 0 <= py < h) or border[py, px]:
            break
        length += 1
    return length


def lap_from_start(centre: np.ndarray, start, step: float = 6.0) -> np.ndarray:
    """The closed centre line resampled every ``step`` px, starting at its point nearest ``start``."""
    seg = np.linalg.norm(np.diff(np.vstack([centre, centre[:1]]), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(0.0, s[-1], step)
    closed = np.vstack([centre, centre[:1]])
    pts = np.stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])], 1)
    return np.roll(pts, -int(np.argmin(((pts - np.asarray(start)) ** 2).sum(1))), axis=0)


def pursue(env: CarEnv, centre: np.ndarray, steps: int, look: float = 60.0, speed: float = 12.0):
    """Drive car 0 along ``centre`` (pure pursuit ``look`` px ahead); returns poses [T, 4] and progress [T]."""
    pts = lap_from_start(centre, env.start, step=4.0)
    td = env.reset()
    poses, progress = [], []
    for _ in range(steps):
        x, y, heading, v = td["pose"][0].tolist()
        i = int(np.argmin(((pts - [x, y]) ** 2).sum(1)))
        tx, ty = pts[(i + int(look / 4.0)) % len(pts)]
        err = (math.degrees(math.atan2(y - ty, tx - x)) - heading + 180.0) % 360.0 - 180.0
        a = LEFT if err > 2 else RIGHT if err < -2 else FASTER if v < speed else SLOWER
        td["action"] = torch.tensor([a])
        td = env.step(td)["next"]
        assert not td["done"].any(), f"the test driver crashed at {td['pose'][0].tolist()}"
        poses.append(td["pose"][0].tolist())
        progress.append(float(td["progress"]))
    return np.asarray(poses), np.asarray(progress)


@pytest.mark.parametrize("name", ["small", "small_jpeg", "branch_rgba", "ring", "meander"])
def test_drawn_maps_load(maps, name):
    track = load(maps, name)
    _, centre, start, heading = maps[name]
    drawn = np.linalg.norm(np.diff(np.vstack([centre, centre[:1]]), axis=0), axis=1).sum()
    # the lap is the shortest way round: less than the drawn centre line, cutting the corners' insides
    assert 0.6 * drawn < track.length < drawn, (track.length, drawn)
    if name == "ring":  # the shortest way round an annulus is its inner circle (radius 160 - 45 px)
        assert abs(track.length - 2 * math.pi * 115) < 0.03 * track.length
    assert track.start == tuple(start) and track.start_heading == heading
    assert len(track.checkpoints) == max(1, round(track.length / 250))
    assert not track.is_border(track.checkpoints[:, 0], track.checkpoints[:, 1]).any()
    # checkpoints sit where progress is k * spacing (checkpoint 0 is at the start line, where it wraps)
    got = track.arc_at(track.checkpoints[:, 0], track.checkpoints[:, 1])
    gap = torch.remainder(got - track.checkpoint_arc + track.length / 2, track.length) - track.length / 2
    assert gap.abs().max() < 12.0
    # progress is defined on every road pixel a car can reach
    road = torch.as_tensor(~raw_border(maps[name][0])).nonzero()
    ok = torch.isfinite(track.arc_at(road[:, 1].float() + 0.5, road[:, 0].float() + 0.5))
    assert ok.float().mean() > 0.999


def test_diagonal_start_line(maps):
    # a start line at 45 deg is a diagonal chain of cells: shortest paths must not slip between its corners
    th = math.radians(45.0)
    start = (320 + 160 * math.cos(th), 240 + 160 * math.sin(th))  # lower right of the ring, driving up-right
    track = load(maps, "ring", start=start, start_heading=45.0, cache_dir=False)
    assert abs(track.length - 2 * math.pi * 115) < 0.03 * track.length


def test_thin_diagonal_wall_holds():
    # a 1 px wall at -45 deg is a staircase of cells: a shortest path must not jump it (knight moves) or slip
    # through its corners; the lap goes round both of its ends
    y, x = np.mgrid[0:200, 0:200]
    frame = (x < 10) | (x >= 190) | (y < 10) | (y >= 190)
    wall = (x + y == 200) & (x >= 60) & (x <= 140)
    track = Track(frame | wall, None, (130.0, 130.0), 45.0)
    assert track.length > 2 * 80 * math.sqrt(2)


def test_a_speck_on_the_start_line_does_not_open_it(maps, tmp_path):
    path, _, start, heading = maps["small"]
    img = np.asarray(Image.open(path)).copy()
    img[452:458, 243:250] = 255  # a white speck in the road, on the start line, below the car
    specked = tmp_path / "speck.png"
    Image.fromarray(img).save(specked)
    track = Track.from_png(specked, start=start, start_heading=heading, cache_dir=False)
    assert abs(track.length - load(maps, "small").length) < 10.0


@pytest.mark.parametrize("name", ["small", "small_jpeg", "branch_rgba", "meander"])
def test_radars_equal_a_pixel_march_on_the_raw_image(maps, name):
    track = load(maps, name)
    border = raw_border(maps[name][0])
    assert np.array_equal(track.border.numpy(), border)
    g = np.random.default_rng(0)
    road = np.argwhere(~border)
    pick = road[g.integers(len(road), size=120)]
    x, y = pick[:, 1] + g.random(120), pick[:, 0] + g.random(120)
    a = g.uniform(-math.pi, math.pi, 120)
    got = track.cast(torch.as_tensor(x), torch.as_tensor(y), torch.as_tensor(a)).numpy()
    want = np.array([march(border, *v) for v in zip(x, y, a)])
    assert np.abs(got - want).max() <= 1


def test_painted_start_line_and_edges(maps):
    path, _, (sx, sy), _ = maps["small"]
    img = np.asarray(Image.open(path).convert("RGB")).astype(int)
    track = load(maps, "small")
    green = (img[..., 1] > img[..., 0] + 40)           # the chequered start line
    grey = (img.min(-1) > 100) & (img.max(-1) < 191)   # anti-aliased edge pixels below the tolerance
    assert green.sum() > 500 and grey.sum() > 500
    assert not track.border.numpy()[green].any() and not track.border.numpy()[grey].any()
    # the tolerance is what makes the noisy near-white border: with none, most of it would be road
    white = (img.min(-1) >= 191) & (img.min(-1) < 255)
    assert white.sum() > 100_000 and track.border.numpy()[white].all()
    exact = tracks._border_mask(path.read_bytes(), "map", np.array([255, 255, 255]), 0)
    assert not exact[white].any()


def test_progress_grows_along_the_road(maps):
    for name in ("meander", "branch_rgba", "ring"):
        track = load(maps, name)
        _, centre, start, _ = maps[name]
        lap = np.roll(lap_from_start(centre, start), -4, axis=0)  # from 24 px ahead of the start round to it
        normal = np.roll(lap, -1, 0) - np.roll(lap, 1, 0)
        normal = np.stack([-normal[:, 1], normal[:, 0]], 1) / np.linalg.norm(normal, axis=1, keepdims=True)
        for offset in (-20.0, 0.0, 20.0):  # the centre line and a lane either side of it
            p = torch.as_tensor(lap + offset * normal, dtype=torch.float32)
            arc = track.arc_at(p[:, 0], p[:, 1]).numpy()
            assert np.isfinite(arc).all()
            step = np.diff(arc)
            wraps = step < -track.length / 2
            assert wraps.sum() == 1, (name, offset)        # at the start line, once
            # on the centre line it always grows; a lane hugging a hairpin's sharp inner tip goes round the
            # tip on a level line of the geodesic distance, where the 2 px cells leave it flat to within 1 px
            assert (step[~wraps] > (0.0 if offset == 0 else -1.0)).all(), (name, offset, step[~wraps].min())
            unwrapped = arc + track.length * np.concatenate([[0], np.cumsum(wraps)])
            assert abs(unwrapped[-1] - unwrapped[0] - track.length) < 0.05 * track.length


def test_straight_drive_earns_the_distance(maps):
    for name, steps in (("meander", 14), ("small", 10)):
        path, _, start, heading = maps[name]
        env = CarEnv(batch_size=[1], track=path, start=start, start_heading=heading)
        td = env.reset()
        assert td["progress"].item() == 0
        for _ in range(steps):
            td["action"] = torch.tensor([FASTER])
            td = env.step(td)["next"]
        assert not td["done"].any()
        ratio = td["progress"].item() / td["distance"].item()
        assert 0.98 < ratio < 1.01, (name, ratio)


@pytest.mark.parametrize("name, steps, laps", [("ring", 260, 3), ("meander", 520, 1)])
def test_laps_earn_the_lap_length_and_keep_adding(maps, name, steps, laps):
    path, centre, start, heading = maps[name]
    env = CarEnv(batch_size=[1], track=path, start=start, start_heading=heading, max_steps=steps + 1)
    length = env.track.length
    poses, progress = pursue(env, centre, steps)
    assert (np.diff(progress) > 0).all()  # driving on, progress never falls
    # each time the car crosses the start line again, it has earned one more lap length
    line = env.track.start_line.numpy()
    u = np.array([math.cos(math.radians(heading)), -math.sin(math.radians(heading))])
    side = (poses[:, :2] - line.mean(0)) @ u
    near = np.linalg.norm(poses[:, :2] - line.mean(0), axis=1) < np.linalg.norm(line[1] - line[0])
    crossings = np.flatnonzero((side[:-1] < 0) & (side[1:] >= 0) & near[1:]) + 1
    assert len(crossings) == laps
    for k, i in enumerate(crossings, start=1):
        assert abs(progress[i] - k * length) < 20.0, (k, progress[i], k * length)
    assert progress[-1] > laps * length


def test_carenv_start_is_where_progress_starts(maps):
    path, _, _, _ = maps["small"]
    start, heading = (600.0, 420.0), 0.0
    env = CarEnv(batch_size=[1], track=path, start=start, start_heading=heading)
    assert env.start == start and env.track.start == start
    line = env.track.start_line.numpy()
    # the start line crosses the road just behind the given start
    assert abs(line[:, 0].mean() - (start[0] - tracks._cfg()["track"]["progress_cut"])) < 1.0
    assert line[:, 1].min() < start[1] - 30 and line[:, 1].max() > start[1] + 30
    assert 0 < env.track.arc_at(torch.tensor([start[0]]), torch.tensor([start[1]])).item() < 10
    # the tutorial's default start on its 1920 x 1080 maps: its (830, 920) sprite corner + 30 px
    env = CarEnv(batch_size=[1], track=maps["meander"][0])
    assert env.start == (860.0, 950.0) and env.start_heading == 0.0


def test_centerline_is_still_an_option(maps):
    path, centre, start, heading = maps["small"]
    track = Track.from_png(path, start=start, start_heading=heading, centerline=centre[::40], cache_dir=False)
    drawn = np.linalg.norm(np.diff(np.vstack([centre, centre[:1]]), axis=0), axis=1).sum()
    assert abs(track.length - drawn) / drawn < 0.01
    assert track.start_line is None


def assert_same_track(got: Track, want: Track) -> None:
    """Every attribute equal: tensors in dtype and value (NaN equal to NaN), the rest in type and value."""
    assert got.__dict__.keys() == want.__dict__.keys()
    for k, v in want.__dict__.items():
        w = got.__dict__[k]
        if isinstance(v, torch.Tensor):
            assert v.dtype == w.dtype and np.array_equal(v.numpy(), w.numpy(), equal_nan=True), k
        else:
            assert type(v) is type(w) and v == w, k


def no_build(*args, **kwargs):
    raise AssertionError("built again")


def test_disk_cache(maps, tmp_path, monkeypatch):
    path, _, start, heading = maps["small"]
    built = Track.from_png(path, start=start, start_heading=heading, cache_dir=tmp_path)
    entries = list(tmp_path.glob("*.npz"))
    assert len(entries) == 1
    with np.load(entries[0], allow_pickle=False) as z:  # plain arrays, no pickle
        assert z["field"].shape == (built.height + 2, built.width + 2)

    with monkeypatch.context() as mp:
        mp.setattr(tracks, "_geodesic_progress", no_build)
        cached = Track.from_png(path, start=start, start_heading=heading, cache_dir=tmp_path)
        assert_same_track(cached, built)
        # another start, or another file content, is another entry
        with pytest.raises(AssertionError, match="built again"):
            Track.from_png(path, start=(600.0, 420.0), start_heading=heading, cache_dir=tmp_path)
        other = tmp_path / "other.png"
        img = np.asarray(Image.open(path)).copy()
        img[0, 0] = 250
        Image.fromarray(img).save(other)
        with pytest.raises(AssertionError, match="built again"):
            Track.from_png(other, start=start, start_heading=heading, cache_dir=tmp_path)
    # a corrupt entry is rebuilt (and rewritten), not a crash
    for garbage in (b"PK\x03\x04 not a zip", entries[0].read_bytes()[:5000]):
        entries[0].write_bytes(garbage)
        with pytest.warns(RuntimeWarning, match="failed its checks"):
            again = Track.from_png(path, start=start, start_heading=heading, cache_dir=tmp_path)
        assert np.array_equal(again.arc_field.numpy(), built.arc_field.numpy(), equal_nan=True)
        with np.load(entries[0], allow_pickle=False) as z:
            assert str(z["key"])


def rewrite_entry(entry, rehash: bool = False, **arrays) -> None:
    """Replace arrays of the cache entry ``entry`` in place (same file name, same key). ``rehash``: store the
    content hash of the new arrays too, as a faulty writer would, so only the value checks can catch it."""
    with np.load(entry, allow_pickle=False) as z:
        stored = {k: z[k] for k in z.files}
    stored.update(arrays)
    if rehash:
        del stored["digest"]
        stored["digest"] = np.asarray(tracks._digest(stored))
    with open(entry, "wb") as f:
        np.savez(f, **stored)


def only_entry(folder):
    (entry,) = folder.glob("*.npz")
    return entry


def poisons(z):
    """name -> (arrays to write over the entry's, whether the hash is recomputed, the check that must fail)."""
    field, shape = z["field"], z["shape"]
    nan_field = field.copy()
    nan_field[5, 5] = np.nan
    return {
        # the distance field the rays are cast on, all zeros: every ray would read 0
        "zero rays": ({"field": np.zeros_like(field)}, False, "content hash"),
        "zero rays, hash made to match": ({"field": np.zeros_like(field)}, True, "field is not 0 exactly"),
        "NaN in the field": ({"field": nan_field}, True, "field is not finite"),
        "field of the wrong shape": ({"field": field[:-1]}, True, "field is not float32"),
        "field as float64": ({"field": field.astype(np.float64)}, True, "field is not float32"),
        "progress out of range": ({"arc_field": np.abs(z["arc_field"]) + 1e6}, True, "arc_field"),
        "progress on the wrong cells": ({"arc_field": z["arc_field"][:, :-1]}, True, "arc_field"),
        "a raster of another map": ({"shape": shape + 1}, True, "map of shape"),
        "a border cut short": ({"border": z["border"][:-1]}, True, "border"),
        "no checkpoints": ({"checkpoints": z["checkpoints"][:0], "checkpoint_arc": z["checkpoint_arc"][:0]}, True,
                           "checkpoints"),
        "another start": ({"start": z["start"] + 1.0}, True, "start"),
        "another key": ({"key": np.asarray("0" * 64)}, True, "another key"),
        "a pickled array": ({"arc": np.array([object()] * 3, dtype=object)}, False, "pickle"),
    }


POISONS = list(poisons({k: np.zeros((8, 8), dtype=np.float32) for k in
                        ("field", "shape", "arc_field", "border", "checkpoints", "checkpoint_arc", "start")}))


@pytest.mark.parametrize("poison", POISONS)
def test_a_poisoned_cache_entry_is_detected_and_rebuilt(maps, tmp_path, monkeypatch, poison):
    # an entry under the right key and file name whose contents are wrong is never trusted: it is deleted
    # and the track rebuilt, equal to a fresh build, and the rewritten entry is good again
    path, _, start, heading = maps["ring"]
    fresh = Track.from_png(path, start=start, start_heading=heading, cache_dir=False)
    Track.from_png(path, start=start, start_heading=heading, cache_dir=tmp_path)
    entry = only_entry(tmp_path)
    with np.load(entry, allow_pickle=False) as z:
        arrays, rehash, check = poisons(z)[poison]
    rewrite_entry(entry, rehash=rehash, **arrays)
    with pytest.warns(RuntimeWarning, match=f"failed its checks .*{check}"):
        again = Track.from_png(path, start=start, start_heading=heading, cache_dir=tmp_path)
    assert_same_track(again, fresh)
    assert only_entry(tmp_path) == entry
    monkeypatch.setattr(tracks, "_geodesic_progress", no_build)
    assert_same_track(Track.from_png(path, start=start, start_heading=heading, cache_dir=tmp_path), fresh)


@pytest.mark.parametrize("cut", ["empty", "first 100 bytes", "half", "all but the last byte", "random bytes"])
def test_a_truncated_or_garbage_cache_entry_is_rebuilt(maps, tmp_path, cut):
    path, _, start, heading = maps["ring"]
    fresh = Track.from_png(path, start=start, start_heading=heading, cache_dir=False)
    Track.from_png(path, start=start, start_heading=heading, cache_dir=tmp_path)
    entry = only_entry(tmp_path)
    data = entry.read_bytes()
    entry.write_bytes({"empty": b"", "first 100 bytes": data[:100], "half": data[:len(data) // 2],
                       "all but the last byte": data[:-1],
                       "random bytes": np.random.default_rng(0).bytes(len(data))}[cut])
    with pytest.warns(RuntimeWarning, match="failed its checks"):
        again = Track.from_png(path, start=start, start_heading=heading, cache_dir=tmp_path)
    assert_same_track(again, fresh)
    assert entry.read_bytes()[:2] == b"PK" and entry.stat().st_size == len(data)  # rewritten whole


def test_the_cache_evicts_the_least_recently_used_entries_over_its_cap(maps, tmp_path, monkeypatch):
    path, _, (x, y), heading = maps["small"]
    mp = tracks._cfg()["map"]
    monkeypatch.setitem(mp, "cache_dir", str(tmp_path))
    starts = {name: (x + dx, y) for name, dx in (("a", 0.0), ("b", 10.0), ("c", 20.0), ("d", 30.0))}
    # files that are not entries are never deleted, nor counted: an .npz of another name, other files
    foreign = [tmp_path / "notes.npz", tmp_path / "small.npz", tmp_path / "readme.txt"]
    for f in foreign:
        f.write_bytes(b"x" * 1000)
        os.utime(f, (1.0, 1.0))  # older than any entry
    entry = {}
    for name in ("a", "b"):
        Track.from_png(path, start=starts[name], start_heading=heading)
        (entry[name],) = set(tmp_path.glob("small-*.npz")) - set(entry.values())
    os.utime(entry["a"], (1000.0, 1000.0))
    os.utime(entry["b"], (2000.0, 2000.0))
    size = max(e.stat().st_size for e in entry.values())
    monkeypatch.setitem(mp, "cache_max_bytes", int(2.5 * size))  # room for two entries
    # using a makes it the most recently used, so b goes when c is saved
    with monkeypatch.context() as m:
        m.setattr(tracks, "_geodesic_progress", no_build)
        Track.from_png(path, start=starts["a"], start_heading=heading)
    Track.from_png(path, start=starts["c"], start_heading=heading)
    (entry["c"],) = set(tmp_path.glob("small-*.npz")) - set(entry.values())
    assert entry["a"].exists() and not entry["b"].exists() and entry["c"].exists()
    assert all(f.exists() for f in foreign)
    # an entry that another process deletes while a save tidies the folder is skipped, not an error
    os.utime(entry["a"], (1000.0, 1000.0))
    scandir = os.scandir

    def racing_scandir(folder):
        listing = list(scandir(folder))
        entry["a"].unlink()  # gone after it was listed, before it is looked at
        return listing

    with monkeypatch.context() as m:
        m.setattr(tracks.os, "scandir", racing_scandir)
        Track.from_png(path, start=starts["d"], start_heading=heading)
    entries = list(tmp_path.glob("small-*.npz"))
    assert len(entries) == 2 and entry["c"] in entries
    assert sum(e.stat().st_size for e in entries) <= 2.5 * size
    assert all(f.exists() for f in foreign)
    # a cap smaller than one entry keeps none; null is no cap; a cap that is not a byte count is an error
    monkeypatch.setitem(mp, "cache_max_bytes", 0)
    Track.from_png(path, start=(x + 40.0, y), start_heading=heading)
    assert not list(tmp_path.glob("small-*.npz")) and all(f.exists() for f in foreign)
    monkeypatch.setitem(mp, "cache_max_bytes", None)
    for dx in (40.0, 50.0):
        Track.from_png(path, start=(x + dx, y), start_heading=heading)
    assert len(list(tmp_path.glob("small-*.npz"))) == 2
    for bad in (-1, 1.5, "1 GB"):
        monkeypatch.setitem(mp, "cache_max_bytes", bad)
        with pytest.raises(ValueError, match="map.cache_max_bytes"):
            Track.from_png(path, start=(x, y), start_heading=heading)


def test_stale_temporary_entry_files_are_deleted_on_the_next_save(maps, tmp_path):
    path, _, start, heading = maps["ring"]
    hexes = "0123456789abcdef" * 2
    old = time.time() - 2 * tracks.STALE_TEMP_S
    stale = [tmp_path / f".ring-{hexes}.npz.4242-deadbeef.tmp", tmp_path / f".small-{hexes}.npz.17.tmp"]
    live = tmp_path / f".ring-{hexes[::-1]}.npz.4343-cafef00d.tmp"  # a writer that is still writing
    foreign = [tmp_path / ".notes.tmp", tmp_path / f"ring-{hexes}.npz.1.tmp"]
    for f in stale + foreign + [live]:
        f.write_bytes(b"partial")
        if f is not live:
            os.utime(f, (old, old))
    Track.from_png(path, start=start, start_heading=heading, cache_dir=tmp_path)
    assert not any(f.exists() for f in stale)
    assert live.exists() and all(f.exists() for f in foreign)
    assert len(list(tmp_path.glob("ring-*.npz"))) == 1
    assert sorted(tmp_path.glob(".*.tmp")) == sorted([live, foreign[0]])  # the save left no temporary file


def png_header(path, width: int, height: int, rows: bool = False):
    """A 1-bit palette PNG of ``width x height`` px, all one colour: a complete, valid image (``rows``; its
    zeros compress to about 1 KB per 10 M px) or just its header (IHDR then IEND, no pixel data)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    out = [b"\x89PNG\r\n\x1a\n", chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 1, 3, 0, 0, 0)),
           chunk(b"PLTE", bytes([255, 255, 255, 0, 0, 0]))]
    if rows:
        pack = zlib.compressobj(9)
        line = bytes(1 + -(-width // 8))  # filter byte 0, then the row's bits
        out.append(chunk(b"IDAT", b"".join(pack.compress(line) for _ in range(height)) + pack.flush()))
    out.append(chunk(b"IEND", b""))
    path.write_bytes(b"".join(out))
    return path


def bmp_header(path, width: int, height: int):
    """Just the header of a 1-bit ``width x height`` BMP (no pixel data)."""
    dib = struct.pack("<IiiHHIIiiII", 40, width, height, 1, 1, 0, 0, 2835, 2835, 2, 0)
    path.write_bytes(b"BM" + struct.pack("<IHHI", 62, 0, 0, 62) + dib + bytes([255, 255, 255, 0, 0, 0, 0, 0]))
    return path


def test_an_oversized_map_is_refused_from_its_header_before_decoding(maps, tmp_path, monkeypatch):
    limit = tracks._cfg()["map"]["max_pixels"]
    big = png_header(tmp_path / "big.png", 12000, 12000, rows=True)  # 144 M px in a small file
    assert big.stat().st_size < 100_000
    with pytest.warns(Image.DecompressionBombWarning), Image.open(big) as im:  # a real image, to Pillow a bomb
        assert im.size == (12000, 12000)
    with monkeypatch.context() as mp:
        mp.setattr(Image, "open", no_build)  # refused from its bytes: no image library opens it
        t = time.perf_counter()
        msg = one_line_error(big, "12000 x 12000 px")
        assert time.perf_counter() - t < 2.0
        assert f"limit of {limit} px" in msg and "map.max_pixels" in msg and "max_pixels=" in msg
        # the cache is not read either: a cached entry of it is never loaded
        mp.setattr(tracks, "_cache_load", no_build)
        with pytest.raises(ValueError, match="over the limit"):
            Track.from_png(big)
    # past Pillow's own decompression-bomb limit our limit still speaks first, with the size
    huge = png_header(tmp_path / "huge.png", 30000, 20000)
    one_line_error(huge, f"30000 x 20000 px = 600.0 M px, over the limit of {limit} px")
    # so it does for another format, which Pillow opens lazily: BMP headers of 144 M px, where Pillow would warn
    # of a decompression bomb (our limit speaks instead), and of 600 M px, which Pillow refuses before it gives
    # the image's size
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        one_line_error(bmp_header(tmp_path / "big.bmp", 12000, 12000), "12000 x 12000 px = 144.0 M px")
    one_line_error(bmp_header(tmp_path / "huge.bmp", 30000, 20000), f"has 600000000 px = 600.0 M px .*, over the "
                   f"limit of {limit} px")
    # max_pixels= overrides the config's limit both ways; a format other than PNG is checked by Pillow's lazy
    # open (it reads the header only), under the same limit
    path, _, start, heading = maps["small"]
    msg = one_line_error(path, "800 x 500 px", max_pixels=100_000, start=start, start_heading=heading)
    assert "limit of 100000 px" in msg
    one_line_error(maps["small_jpeg"][0], "800 x 500 px", max_pixels=100_000, start=start, start_heading=heading)
    with pytest.raises(ValueError, match="max_pixels"):
        Track.from_png(path, max_pixels=0)
    monkeypatch.setitem(tracks._cfg()["map"], "max_pixels", 100_000)
    one_line_error(path, "over the limit of 100000 px", start=start, start_heading=heading)
    assert Track.from_png(path, start=start, start_heading=heading, max_pixels=400_000).width == 800
    with pytest.raises(ValueError, match="800 x 500 px"):
        tracks._border_mask(path.read_bytes(), "map", np.array([255, 255, 255]), 64)


def one_line_error(maps_or_path, match, **kw):
    with pytest.raises(ValueError, match=match) as err:
        Track.from_png(maps_or_path, cache_dir=False, **kw)
    message = str(err.value)
    assert "\n" not in message and str(maps_or_path) in message
    return message


def test_bad_maps_raise_one_line_naming_the_file(maps, tmp_path):
    path, _, start, heading = maps["small"]
    one_line_error(path, "off the road", start=(5.0, 5.0))
    one_line_error(path, "outside", start=(5000.0, 5.0))
    one_line_error(path, "footprint", start=(start[0], start[1] + 36), start_heading=heading)
    one_line_error(path, "faces a wall .* closer than one step", start=start, start_heading=90)
    one_line_error(path, "across the road", start=(start[0], start[1] + 15), start_heading=-90)
    msg = one_line_error(maps["open"][0], "not a closed loop", start=start, start_heading=heading)
    assert "ahead" in msg and "back" in msg and "px" in msg
    one_line_error(maps["two_roads"][0], "2 separate roads", start=start, start_heading=heading)
    text = tmp_path / "map.png"
    text.write_text("not an image")
    one_line_error(text, "not a readable image")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    one_line_error(empty, "empty")
    white = tmp_path / "white.png"
    Image.fromarray(np.full((50, 60, 3), 250, dtype=np.uint8)).save(white)
    one_line_error(white, "no road")
    one_line_error(tmp_path / "missing.png", "not a file")
    for bad in ["white", (300, 0, 0), (1, 2), (0.5, 0, 0)]:
        with pytest.raises(ValueError, match="border_color"):
            Track.from_png(path, border_color=bad)
    for bad in [-1, 256, 2.5, True]:
        with pytest.raises(ValueError, match="tolerance"):
            Track.from_png(path, tolerance=bad)
    with pytest.raises(ValueError, match="no road"):
        Track(np.ones((20, 20), dtype=bool), [(1, 1), (5, 1), (5, 5)], (2, 2))


def test_render_cli_draws_the_map_and_a_winner(maps, tmp_path, capsys):
    path, centre, start, heading = maps["small"]
    winner = tmp_path / "winner.npy"
    np.save(winner, np.c_[centre[::50], np.zeros((len(centre[::50]), 2))])
    out = tmp_path / "map.png"
    assert main(["--track", str(path), "--start", *map(str, start), "--render", str(out), "--winner", str(winner)]) == 0
    assert Image.open(out).size[0] >= 900
    assert "loaded in" in capsys.readouterr().out
    as_json = tmp_path / "winner.json"
    as_json.write_text(json.dumps({"trajectory": centre[::50].tolist()}))
    assert np.allclose(load_trajectory(as_json), load_trajectory(winner))
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros(3))
    with pytest.raises(SystemExit) as exit_:
        main(["--track", str(path), "--start", *map(str, start), "--render", str(out), "--winner", str(bad)])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "bad.npy" in err

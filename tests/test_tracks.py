"""Tests of envs.tracks: ray casting against a pixel-by-pixel march and geometry, PNG maps, built-ins."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from envs.tracks import Track, distance_to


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


def test_png_round_trip_and_traced_centerline(tmp_path):
    track = ring_track()
    path = track.to_png(tmp_path / "ring.png")
    loaded = Track.from_png(path, start=(150.0, 40.0), start_heading=0.0)
    assert torch.equal(loaded.border, track.border)
    # the ridge cuts the square corners (the medial axis runs diagonally there)
    assert abs(loaded.length - track.length) / track.length < 0.2
    # progress is defined on every road pixel of the loaded map
    road = (~loaded.border).nonzero()
    assert torch.isfinite(loaded.arc_at(road[:, 1].float() + 0.5, road[:, 0].float() + 0.5)).all()


def test_bad_maps_raise(tmp_path):
    text = tmp_path / "map.png"
    text.write_text("not an image")
    with pytest.raises(ValueError, match="not a readable image"):
        Track.from_png(text)
    with pytest.raises(ValueError, match="not a file"):
        Track.from_png(tmp_path / "missing.png")
    import matplotlib.image as mpimg

    white = tmp_path / "white.png"
    mpimg.imsave(white, np.full((50, 60, 3), 255, dtype=np.uint8))
    with pytest.raises(ValueError, match="no road"):
        Track.from_png(white)
    ring = ring_track().to_png(tmp_path / "ring.png")
    with pytest.raises(ValueError, match="off the road"):
        Track.from_png(ring, start=(5.0, 5.0))
    with pytest.raises(ValueError, match="outside"):
        Track.from_png(ring, start=(5000.0, 5.0))
    for bad in ["white", (300, 0, 0), (1, 2), (0.5, 0, 0)]:
        with pytest.raises(ValueError, match="border_color"):
            Track.from_png(ring, border_color=bad)
    with pytest.raises(ValueError, match="no road"):
        Track(np.ones((20, 20), dtype=bool), [(1, 1), (5, 1), (5, 5)], (2, 2))

"""Tests of envs.maps: the shipped ``tutorial`` map is what its generator paints, it loads as a track and in the
car env with the car on the road at the tutorial's start, a scripted driver gets round it, and its lap is a
plausible length."""

from __future__ import annotations

import doctest
import math

import numpy as np
import pytest
import torch
from PIL import Image

import envs.maps
import envs.tracks as tracks
from envs.car import CarEnv, CenteringPolicy
from envs.maps import tutorial
from envs.tracks import Track

MAX_PNG_BYTES = 150_000  # the map is committed: it must stay small


pytestmark = pytest.mark.usefixtures("track_cache_in_tmp")  # built maps never reach the user's cache




@pytest.fixture(scope="module")
def track() -> Track:
    """The shipped map, loaded once per module (later loads read the cache)."""
    return Track.from_png(envs.maps.path("tutorial"))


def test_shipped_png_is_what_the_generator_paints(tmp_path):
    shipped = envs.maps.path("tutorial")
    assert shipped.parent == envs.maps.FOLDER and shipped.name == "tutorial.png"
    assert shipped.stat().st_size < MAX_PNG_BYTES
    painted = envs.maps.write("tutorial", tmp_path)
    assert painted == tmp_path / "tutorial.png"
    want = np.asarray(Image.open(painted).convert("RGB"))
    got = np.asarray(Image.open(shipped).convert("RGB"))
    assert got.shape == (tutorial.CANVAS[1], tutorial.CANVAS[0], 3)
    assert np.array_equal(got, want), "the PNG is stale: paint it again with `python -m envs.maps`"
    # a palette picture of white, the road and the start line's colours, each with its anti-aliased greys
    image = Image.open(shipped)
    assert image.mode == "P" and len(image.getcolors()) <= len(tutorial.palette())


def test_names_and_errors():
    assert envs.maps.NAMES == ("tutorial",)
    with pytest.raises(ValueError, match="unknown map 'nope'"):
        envs.maps.path("nope")
    assert doctest.testmod(envs.maps, raise_on_error=False).failed == 0


def test_the_brush_runs_right_through_the_start_and_varies_in_width():
    pts, width = tutorial.centre_line()
    assert np.allclose(pts[0], tutorial.START)
    ahead, behind = pts[40] - pts[0], pts[0] - pts[-40]  # 20 px either way along the brush
    for v in (ahead, behind):
        assert abs(math.degrees(math.atan2(-v[1], v[0])) - tutorial.START_HEADING) < 1.0
    assert 90.0 < width.min() and width.max() < 180.0 and width.max() - width.min() > 50.0
    # the road keeps off the canvas edge
    w, h = tutorial.CANVAS
    half = width / 2.0
    assert (pts[:, 0] - half).min() > 40 and (pts[:, 0] + half).max() < w - 40
    assert (pts[:, 1] - half).min() > 40 and (pts[:, 1] + half).max() < h - 40


def test_track_loads_with_the_car_on_the_road(track):
    assert track.border.shape == (2080, 2000)
    assert track.start == (860.0, 950.0) and track.start_heading == 0.0  # the tutorial's, the loader's default
    # the car's whole square footprint at the start is road (the painted start line is road too)
    half = tracks._cfg()["car"]["size"] / 2
    x, y = track.start
    assert not track.border[int(y - half): int(y + half) + 1, int(x - half): int(x + half) + 1].any()
    line = np.asarray(Image.open(envs.maps.path("tutorial")).convert("RGB")).astype(int)
    yellow = (line[..., 0] > 200) & (line[..., 2] < 100)
    assert yellow.sum() > 500 and not track.border.numpy()[yellow].any()
    # the road there runs along +x: the walls either side are about as far, the one ahead far off
    ang = torch.tensor([90.0, -90.0, 0.0]).deg2rad()
    left, right, ahead = track.cast(torch.full((3,), x), torch.full((3,), y), ang).tolist()
    assert abs(left - right) < 10 and left + right > 140 and ahead >= 250
    assert not track.is_border(track.checkpoints[:, 0], track.checkpoints[:, 1]).any()


def test_lap_length_is_plausible(track):
    pts, _ = tutorial.centre_line()
    drawn = float(np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T).sum())
    # the lap is the shortest way round: shorter than the brush's path, which it follows but for the corners
    assert 0.75 * drawn < track.length < drawn, (track.length, drawn)
    assert 7000 < track.length < 12000
    assert len(track.checkpoints) == round(track.length / tracks._cfg()["track"]["checkpoint_spacing"])


def test_a_shipped_map_is_a_track_by_its_name(track):
    env = CarEnv(batch_size=[1], track="tutorial")
    assert env.track.name == "tutorial" and env.track.length == track.length


def test_centering_driver_gets_round(track):
    env = CarEnv(batch_size=[1], track=str(envs.maps.path("tutorial")), max_steps=600)
    assert env.start == (860.0, 950.0) and env.start_heading == 0.0
    assert env.track.length == track.length  # built from the cache the fixture wrote
    td = env.rollout(600, policy=CenteringPolicy(), break_when_any_done=True)
    assert td.shape == (1, 600) and not td["next", "terminated"].any(), td["next", "pose"][0, -1].tolist()
    progress = td["next", "progress"][0, :, 0].numpy()
    distance = td["next", "distance"][0, :, 0].numpy()
    step = np.diff(np.concatenate([[0.0], progress]))
    assert (step > -2.0).all(), step.min()  # it never drives backwards (beyond the cells' rounding)
    assert (step > 5.0).mean() > 0.95
    # a lap and more, along the road: progress is most of the distance driven (corners cut or swung wide)
    assert progress[-1] > track.length and int(td["next", "laps"][0, -1]) == 1
    assert 0.8 < progress[-1] / distance[-1] < 1.05

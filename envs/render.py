"""A picture of a track, to check a new map before training on it.

:func:`draw_track` draws what the car env sees of a map: road and border (after the colour
tolerance), the progress field along the road, the checkpoints, the start line, the start pose with
its heading, the car's footprint and its five radars there, and car trajectories if given.
``python -m envs.car --track PATH --render out.png [--winner FILE]`` calls it from the command line;
``FILE`` is a trajectory (:func:`load_trajectory`), for example a NEAT winner's drive.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from envs.tracks import Track, _cfg


def load_trajectory(path) -> np.ndarray:
    """Car positions ``[T, 2]`` (x, y px) from a trajectory file.

    ``.npy``: a float array ``[T, >=2]`` or ``[B, T, >=2]`` whose first two columns are x, y (a rollout's
    ``pose`` key, ``np.save(path, td["next", "pose"][0].numpy())``; with ``B`` the first car is drawn).
    ``.json``: a list of ``[x, y, ...]`` rows, or an object holding one under ``"trajectory"``.
    """
    path = Path(path)
    label = f"trajectory {str(path)!r}"
    if not path.is_file():
        raise ValueError(f"{label} is not a file")
    try:
        if path.suffix.lower() == ".npy":
            arr = np.load(path, allow_pickle=False)
        elif path.suffix.lower() == ".json":
            data = json.loads(path.read_text())
            arr = np.asarray(data["trajectory"] if isinstance(data, dict) else data, dtype=float)
        else:
            raise ValueError("expected a .npy or .json file")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{label} cannot be read as a [T, 2] array of positions ({err})") from None
    if arr.ndim == 3:
        arr = arr[0]
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 2 or arr.dtype.kind not in "fiu" or \
            not np.all(np.isfinite(arr[:, :2])):
        raise ValueError(f"{label} must hold finite [T, >=2] (x, y, ...) positions, got shape {arr.shape}")
    return arr[:, :2].astype(float)


def draw_track(track: Track, path, trajectories=None, title: str | None = None,
               labels: Sequence[str] | None = None, start=None, start_heading=None) -> Path:
    """Draw ``track`` to the picture ``path`` (any format matplotlib writes) and return the path.

    ``trajectories``: a tensor/array ``[B, T, >=2]`` or ``[T, >=2]`` of (x, y, ...) (e.g. a rollout's
    ``pose``), or a list of ``[T, >=2]`` arrays. The car is drawn at ``start`` / ``start_heading``
    (default: the track's).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    cfg = _cfg()
    sx, sy = track.start if start is None else start
    heading = math.radians(track.start_heading if start_heading is None else start_heading)
    w, h = track.width, track.height
    fig, ax = plt.subplots(figsize=(10, 10 * h / w * 0.92 + 0.6))
    s = max(1, w // 1000)  # about the figure's own resolution: no point resampling more pixels than that
    ax.imshow(np.where(track.border.cpu().numpy()[::s, ::s], 1.0, 0.72), cmap="gray", vmin=0, vmax=1,
              interpolation="nearest", extent=(0, w, h, 0))
    c = track.arc_cell
    field = track.arc_field.cpu().numpy()
    k = max(1, s // c)
    im = ax.imshow(field[::k, ::k], cmap="viridis", alpha=0.75, interpolation="nearest",
                   extent=(0, field.shape[1] * c, field.shape[0] * c, 0))
    fig.colorbar(im, ax=ax, fraction=0.025, pad=0.01, label=f"progress along the road (px; lap {track.length:.0f})")
    line = track.centerline.cpu().numpy()
    ax.plot(line[:, 0], line[:, 1], "-", color="white", lw=0.6, alpha=0.7)
    k = track.checkpoints.cpu().numpy()
    ax.plot(k[:, 0], k[:, 1], "o", color="tab:orange", ms=5, mec="k", mew=0.5,
            label=f"{len(k)} checkpoints, every {track.checkpoint_spacing:.0f} px")
    for i, (x, y) in enumerate(k):
        ax.annotate(str(i), (x, y), xytext=(4, 4), textcoords="offset points", fontsize=7, color="k")
    if track.start_line is not None:
        e = track.start_line.cpu().numpy()
        ax.plot(e[:, 0], e[:, 1], "-", color="tab:red", lw=2, label="start line (progress 0 / lap)")

    # the car at the start: footprint, heading, radars
    size = float(cfg["car"]["size"])
    corners = heading + np.deg2rad([45.0, 135.0, 225.0, 315.0])
    r = size / 2 * math.sqrt(2.0)
    ax.add_patch(Polygon(np.stack([sx + r * np.cos(corners), sy - r * np.sin(corners)], 1), closed=True,
                         fc="none", ec="tab:red", lw=1.2, label=f"car ({size:.0f} px) at ({sx:.0f}, {sy:.0f})"))
    angles = heading + np.deg2rad(cfg["radar"]["angles_deg"])
    t = torch.as_tensor(angles, dtype=torch.float64)
    lengths = track.cast(torch.full_like(t, sx), torch.full_like(t, sy), t).numpy()
    for a, d in zip(angles, lengths):
        ax.plot([sx, sx + d * math.cos(a)], [sy, sy - d * math.sin(a)], "-", color="tab:cyan", lw=1)
        ax.plot(sx + d * math.cos(a), sy - d * math.sin(a), ".", color="tab:cyan", ms=5)
    ax.plot([], [], "-", color="tab:cyan", label="radars: " + ", ".join(f"{d:.0f}" for d in lengths) + " px")
    ax.annotate("", (sx + 1.6 * size * math.cos(heading), sy - 1.6 * size * math.sin(heading)), (sx, sy),
                arrowprops={"arrowstyle": "->", "color": "tab:red", "lw": 1.5})

    if trajectories is not None:
        if isinstance(trajectories, (Tensor, np.ndarray)):
            arr = trajectories.detach().cpu().numpy() if isinstance(trajectories, Tensor) else trajectories
            trajectories = [arr] if arr.ndim == 2 else list(arr)
        for i, tr in enumerate(trajectories):
            tr = tr.detach().cpu().numpy() if isinstance(tr, Tensor) else np.asarray(tr)
            label = labels[i] if labels is not None and i < len(labels) else None
            ax.plot(tr[:, 0], tr[:, 1], lw=1.2, label=label)
            ax.plot(tr[-1, 0], tr[-1, 1], "x", color="k", ms=5)
    ax.set_title(title or f"{track.name}: {w} x {h} px, lap {track.length:.0f} px")
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.legend(loc="upper right", fontsize=7, framealpha=0.85)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    """``python -m envs.car --track PATH --render out.png [--winner FILE]``: draw a map as the env sees it."""
    from trainers.cli import OneLineParser, fail

    parser = OneLineParser(prog="python -m envs.car", description=(
        "Draw a track as the car env sees it: road and border, the progress field, checkpoints, the start "
        "line, the car's footprint and five radars at the start, and optionally a saved trajectory."))
    parser.add_argument("--track", required=True,
                        help="a map image (white = off-track), or a built-in track name ('default', 'paper', ...)")
    parser.add_argument("--render", required=True, metavar="OUT", help="the picture to write (.png, .pdf, ...)")
    parser.add_argument("--winner", metavar="FILE", default=None,
                        help="a trajectory to draw: .npy [T, >=2] or .json list of [x, y] rows (e.g. a NEAT "
                             "winner's poses)")
    parser.add_argument("--start", type=float, nargs=2, metavar=("X", "Y"), default=None,
                        help="the car's centre in px (default: the map's; the tutorial's (830, 920) top-left "
                             "corner of its 60 px sprite is the centre (860, 950))")
    parser.add_argument("--start-heading", type=float, default=None, help="deg, 0 = +x, counter-clockwise")
    parser.add_argument("--no-cache", action="store_true", help="build the map again instead of using the cache")
    args = parser.parse_args(argv)
    from envs.car import resolve_track

    try:
        t0 = time.perf_counter()
        if args.no_cache and Path(args.track).is_file():
            track = Track.from_png(args.track, start=args.start, start_heading=args.start_heading, cache_dir=False)
        else:
            track = resolve_track(args.track, args.start, args.start_heading)
        built = time.perf_counter() - t0
        trajectory = None if args.winner is None else load_trajectory(args.winner)
        out = draw_track(track, args.render, trajectories=trajectory, start=args.start,
                         start_heading=args.start_heading,
                         labels=None if args.winner is None else [Path(args.winner).name])
    except (ValueError, OSError) as err:
        fail(parser.prog, str(err))
    print(f"{track!r} loaded in {built:.2f} s; wrote {out}")
    return 0

"""Hand-drawn-style race maps for the tests, made the way a paint program would make them.

A road is a stroke of varying width along a Catmull-Rom spline through control points: black (or dark
grey) on white, with anti-aliased grey edges, a chequered start line painted in green across the road,
optional JPEG-like noise, as RGB or RGBA. :func:`draw` returns the image and the stroke's centre line
(px, in driving order) so a test can drive along it; the shapes below cover hairpins, long meanders, a
dead-end branch off the loop, a road that does not close, and two separate roads.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage

GREEN, LIGHT_GREEN = (40, 170, 60), (150, 230, 150)


def spline(control, closed: bool = True, spacing: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Centripetal-free (uniform) Catmull-Rom through ``control`` rows ``(x, y[, extra...])``, sampled
    about every ``spacing`` px. Extra columns (a width) are interpolated alongside. Returns
    ``(points [M, 2], extra [M, E])``."""
    c = np.asarray(control, dtype=float)
    p = np.vstack([c[-1:], c, c[:2]]) if closed else np.vstack([c[:1], c, c[-1:]])
    segs = len(c) if closed else len(c) - 1
    out = []
    for i in range(segs):
        p0, p1, p2, p3 = p[i], p[i + 1], p[i + 2], p[i + 3]
        n = max(2, int(math.ceil(np.linalg.norm(p2[:2] - p1[:2]) / spacing)))
        t = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
        out.append(0.5 * (2 * p1 + (p2 - p0) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2
                          + (3 * p1 - p0 - 3 * p2 + p3) * t ** 3))
    if not closed:
        out.append(c[-1:])
    s = np.vstack(out)
    return s[:, :2], s[:, 2:]


def _coverage(size, pts: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Anti-aliased coverage ``[H, W]`` in 0..1 of the union of discs of radius ``half`` along ``pts``."""
    w, h = size
    ix = np.clip(np.floor(pts[:, 0]).astype(int), 0, w - 1)
    iy = np.clip(np.floor(pts[:, 1]).astype(int), 0, h - 1)
    owner = np.full((h, w), -1, dtype=np.int64)
    owner[iy, ix] = np.arange(len(pts))
    _, (ny, nx) = ndimage.distance_transform_edt(owner < 0, return_indices=True)
    k = owner[ny, nx]
    yy, xx = np.mgrid[0:h, 0:w]
    d = np.hypot(xx + 0.5 - pts[k, 0], yy + 0.5 - pts[k, 1])
    return np.clip(half[k] - d + 0.5, 0.0, 1.0)


def draw(size, control, closed: bool = True, extra_strokes=(), start=None, start_half: float = 110.0,
         road=(0, 0, 0), noise: float = 0.0, rgba: bool = False, transparent_border: bool = False, seed: int = 0):
    """Paint a map. ``control`` rows are ``(x, y, road width px)``; ``extra_strokes`` are further open
    strokes (a branch, a second road) in the same format; ``start = (x, y, heading deg)`` paints a
    chequered green start line across the road there (``start_half`` px either side of the start).
    Returns ``(image uint8 [H, W, 3|4], centre [M, 2])``."""
    pts, extra = spline(control, closed)
    cov = _coverage(size, pts, extra[:, 0] / 2.0)
    for stroke in extra_strokes:
        sp, se = spline(stroke, closed=False)
        cov = np.maximum(cov, _coverage(size, sp, se[:, 0] / 2.0))
    w, h = size
    colour = np.broadcast_to(np.asarray(road, dtype=float), (h, w, 3)).copy()
    if start is not None:
        x0, y0, hd = start
        u = np.array([math.cos(math.radians(hd)), -math.sin(math.radians(hd))])
        yy, xx = np.mgrid[0:h, 0:w] + 0.5
        along = (xx - x0) * u[0] + (yy - y0) * u[1]
        across = -(xx - x0) * u[1] + (yy - y0) * u[0]
        band = (np.abs(along) < 8) & (np.abs(across) < start_half)
        square = ((np.floor(along / 8) + np.floor(across / 8)) % 2 == 0)
        colour[band & square] = GREEN
        colour[band & ~square] = LIGHT_GREEN
    img = 255.0 * (1.0 - cov[..., None]) + colour * cov[..., None]
    if noise > 0:
        img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    if rgba:
        alpha = np.full((h, w, 1), 255, dtype=np.uint8)
        if transparent_border:  # off-track left transparent (and black underneath)
            alpha[..., 0] = np.round(255 * cov).astype(np.uint8)
            img[cov == 0] = 0
        img = np.concatenate([img, alpha], axis=2)
    return img, pts


def save(img: np.ndarray, path) -> Path:
    Image.fromarray(img).save(path)
    return Path(path)


# ----------------------------------------------------------------------------------------------
# Shapes: rows (x, y, width) in px, in driving order
# ----------------------------------------------------------------------------------------------
def scaled(control, sx: float, sy: float, sw: float = 1.0):
    return [(x * sx, y * sy, wd * sw) for x, y, wd in control]


# 1920 x 1080, the tutorial's size: a wide bottom straight through the tutorial's start (860, 950) heading
# 0 (right), up the right side, four hairpins across the top, down the left side.
MEANDER = [
    (300, 950, 170), (860, 950, 200), (1450, 950, 180), (1720, 860, 140), (1790, 560, 110), (1730, 250, 100),
    (1580, 170, 100), (1450, 260, 90), (1420, 520, 90), (1330, 660, 90), (1230, 540, 90), (1210, 300, 90),
    (1120, 170, 80), (1020, 280, 80), (1000, 520, 80), (910, 660, 90), (810, 540, 90), (790, 300, 90),
    (680, 160, 100), (450, 160, 130), (240, 260, 150), (170, 560, 160), (190, 840, 170),
]

# 800 x 500: a small loop with a hairpin in the middle of its top; start (250, 430) heading 0 (right).
SMALL = [
    (120, 430, 80), (400, 430, 90), (650, 420, 80), (740, 330, 70), (720, 180, 70), (640, 80, 70),
    (550, 110, 70), (530, 250, 70), (470, 320, 70), (410, 250, 70), (400, 120, 70), (300, 70, 80),
    (150, 90, 80), (70, 250, 80),
]
SMALL_START = (250.0, 430.0, 0.0)
SMALL_SIZE = (800, 500)
# a dead-end spur from the left side into the island (60 px wide, open end)
SMALL_BRANCH = [(80, 260, 60), (200, 260, 60), (290, 280, 60)]
# an open road: the small loop with its left side missing (a C shape, both ends open)
SMALL_OPEN = SMALL[:-2]
# a second, separate road: a small ring drawn in the island
SMALL_SECOND = [(180, 200, 40), (300, 210, 40), (300, 330, 40), (180, 330, 40), (180, 205, 40)]


def ring(path, size=(640, 480), radius=160, width=90, dpi=100) -> Path:
    """A plain ring road (an annulus) drawn with matplotlib and saved as it saves PNGs (RGBA, anti-aliased);
    centred in the map; start (size/2 + (0, radius)) heading 0 drives it counter-clockwise on screen."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w, h = size
    fig = plt.figure(figsize=(w / dpi, h / dpi), dpi=dpi, facecolor="white")
    ax = fig.add_axes([0, 0, 1, 1])
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.axis("off")
    from matplotlib.patches import Annulus

    ax.add_patch(Annulus((w / 2, h / 2), radius + width / 2, width, color="black"))
    fig.savefig(path, dpi=dpi, facecolor="white")
    plt.close(fig)
    return Path(path)

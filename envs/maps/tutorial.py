"""The ``tutorial`` map: a race track drawn the way users of the pygame NEAT car tutorial paint theirs.

Those maps are paint-program pictures: a white canvas (white is off-track) with a dark road brushed on
by hand as one closed loop, of uneven width, with round brush ends and anti-aliased edges, and
sometimes a start line painted across the road. The tutorial puts its car's 60 px sprite with its
top-left corner at (830, 920), so the car's centre is (860, 950), heading +x (right).

:func:`draw` paints such a map deterministically: the road is a round brush dragged along a closed
uniform Catmull-Rom spline through :data:`CONTROL` (x, y and the brush's width at each point), the
width wobbling a little along the stroke as a hand's would; the brush's edge is anti-aliased on
:data:`AA_LEVELS` grey levels, and a chequered start line is painted across the road just behind the
car. The picture is a palette image of 25 colours (white, and 8 blends with white of each of the 3 paints),
so the PNG stays small enough to ship.
``python -m envs.maps`` writes it to ``envs/maps/tutorial.png``.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image
from scipy import ndimage

CANVAS = (2000, 2080)  # (width, height) px: the paper's map size
START = (860.0, 950.0)  # the car's centre: the tutorial's sprite corner (830, 920) + half its 60 px sprite
START_HEADING = 0.0  # deg; 0 = +x (the road runs to the right through the start)

# The road's centre line in driving order, starting at the start: rows (x px, y px, road width px).
# The points either side of the start lie on y = 950, so the spline's tangent there is +x. The loop
# runs right from the start, down the right side in an S-bend, left along the bottom through two
# hairpins pointing up, up the left side in an S-bend, right along the top through two hairpins
# pointing down, down the top-right corner, back left along a gently waving lane above the start
# straight, and round a left U-turn onto the start straight again. Hairpins' legs are 260 px apart
# (a turn radius of ~130 px, about the car's at its start speed); walls between neighbouring roads
# are >= ~90 px thick, and every road keeps >= ~45 px from the canvas edge.
CONTROL = (
    # the start straight, heading +x
    (860, 950, 150), (1120, 950, 145), (1360, 975, 140),
    # a right turn down, an S-bend down the right side, the bottom-right corner
    (1580, 1070, 130), (1720, 1260, 120), (1670, 1470, 115), (1760, 1680, 125), (1700, 1900, 135),
    # along the bottom: two hairpins pointing up (legs at x = 1450 / 1190 and 930 / 670)
    (1560, 1960, 130), (1450, 1820, 115), (1450, 1520, 110), (1320, 1390, 105), (1190, 1520, 110),
    (1190, 1830, 115), (1060, 1955, 120), (930, 1830, 115), (930, 1520, 105), (800, 1390, 105),
    (670, 1520, 110), (650, 1800, 125),
    # the bottom-left corner and an S-bend up the left side
    (500, 1950, 150), (270, 1890, 165), (180, 1620, 160), (250, 1330, 145), (170, 1030, 135),
    (190, 730, 135), (170, 430, 150),
    # the top-left corner and two hairpins pointing down (legs at x = 620 / 880 and 1140 / 1400)
    (260, 180, 160), (480, 125, 140), (620, 220, 120), (630, 380, 110), (750, 470, 105), (880, 380, 110),
    (890, 220, 115), (1010, 130, 120), (1140, 220, 115), (1150, 380, 110), (1270, 470, 105),
    (1400, 380, 110), (1420, 210, 120),
    # the top-right corner, down to the lane
    (1560, 125, 140), (1760, 160, 150), (1830, 380, 140), (1770, 620, 125),
    # the lane back left above the start straight, gently waving
    (1560, 700, 115), (1300, 680, 110), (1040, 715, 115), (800, 680, 120),
    # the left U-turn onto the start straight
    (560, 700, 135), (440, 820, 160), (540, 950, 155), (660, 950, 150),
)

# The hand's wobble: the brush width (px) changes by these sinusoids of arc length on top of the widths
# above, each (amplitude px, whole waves per lap, phase rad): whole waves, so the stroke closes smoothly.
WIDTH_WOBBLE = ((6.0, 16, 0.4), (3.0, 40, 2.1))
SAMPLE_SPACING = 0.5  # px between the brush's dabs along the spline

ROAD = (52, 52, 56)  # the brushed road's colour (dark grey)
AA_LEVELS = 8  # the edge's coverage is rounded to this many levels (and so this many greys per colour)

# The painted start line: a chequered strip across the road, its middle this far behind the car's
# centre (px, along the heading), of this many rows of squares of this size (px); two colours.
START_LINE_BEHIND = 40.0
START_LINE_ROWS = 2
START_LINE_SQUARE = 10.0
START_LINE_REACH = 120.0  # px either side of the car's centre line: past the road's edges at the start
START_LINE_COLOURS = ((20, 20, 20), (240, 200, 40))  # near-black and yellow: neither is near white

WHITE = (255, 255, 255)  # the canvas: off-track


def spline(control=CONTROL, spacing: float = SAMPLE_SPACING) -> tuple[np.ndarray, np.ndarray]:
    """The closed uniform Catmull-Rom spline through ``control`` rows ``(x, y, width)``, sampled about every
    ``spacing`` px, first sample on the first control point: ``(points [M, 2] px, width [M] px)``, the width
    interpolated along by the same spline. The curve passes through every control point, its tangent there
    parallel to the chord between the point's neighbours."""
    c = np.asarray(control, dtype=float)
    n = len(c)
    rows = []
    for i in range(n):
        p0, p1, p2, p3 = (c[(i + k) % n] for k in (-1, 0, 1, 2))
        steps = max(2, math.ceil(float(np.hypot(*(p2[:2] - p1[:2]))) / spacing))
        t = (np.arange(steps) / steps)[:, None]
        rows.append(p1 + 0.5 * t * ((p2 - p0) + t * ((2 * p0 - 5 * p1 + 4 * p2 - p3) + t * (3 * (p1 - p2) + p3 - p0))))
    s = np.vstack(rows)
    return s[:, :2], s[:, 2]


def centre_line() -> tuple[np.ndarray, np.ndarray]:
    """The brush's path ``[M, 2]`` px in driving order from the start, and its width ``[M]`` px including
    the hand's wobble."""
    pts, width = spline()
    seg = np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T)
    lap = np.concatenate([[0.0], np.cumsum(seg)[:-1]]) / seg.sum()  # 0 .. 1 round the lap
    for amplitude, waves, phase in WIDTH_WOBBLE:
        width = width + amplitude * np.sin(2.0 * math.pi * waves * lap + phase)
    return pts, width


def coverage(pts: np.ndarray, width: np.ndarray, size=CANVAS) -> np.ndarray:
    """How much of each pixel ``[H, W]`` (0..1) the round brush covers: a dab of diameter ``width[i]`` at
    each ``pts[i]``. Each pixel is judged by its nearest dab (a Euclidean distance transform of the pixels
    the dabs fall in), and covered in proportion to how far inside that dab's rim its centre lies, over a
    1 px ramp: the anti-aliased edge of a paint program's brush."""
    w, h = size
    ix = np.clip(np.floor(pts[:, 0]).astype(np.int64), 0, w - 1)
    iy = np.clip(np.floor(pts[:, 1]).astype(np.int64), 0, h - 1)
    dab = np.full((h, w), -1, dtype=np.int64)
    dab[iy, ix] = np.arange(len(pts))
    nearest = ndimage.distance_transform_edt(dab < 0, return_distances=False, return_indices=True)
    k = dab[nearest[0], nearest[1]]
    yy, xx = np.mgrid[0:h, 0:w]
    d = np.hypot(xx + 0.5 - pts[k, 0], yy + 0.5 - pts[k, 1])
    return np.clip(width[k] / 2.0 - d + 0.5, 0.0, 1.0)


def palette() -> list[tuple[int, int, int]]:
    """The map's colours: index 0 white, then for each paint (the road, then the start line's two colours)
    its :data:`AA_LEVELS` blends with white, from the faintest edge to the full colour."""
    colours = [WHITE]
    for paint in (ROAD, *START_LINE_COLOURS):
        for level in range(1, AA_LEVELS + 1):
            c = level / AA_LEVELS
            colours.append(tuple(int(round(255.0 * (1.0 - c) + v * c)) for v in paint))
    return colours


def start_line_paint(size=CANVAS) -> np.ndarray:
    """``[H, W]`` int: 0 where the road's colour is painted, 1 or 2 on the start line's chequer squares."""
    w, h = size
    x0 = START[0] - START_LINE_BEHIND * math.cos(math.radians(START_HEADING))
    y0 = START[1] + START_LINE_BEHIND * math.sin(math.radians(START_HEADING))
    ux, uy = math.cos(math.radians(START_HEADING)), -math.sin(math.radians(START_HEADING))
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    along = (xx - x0) * ux + (yy - y0) * uy
    across = -(xx - x0) * uy + (yy - y0) * ux
    half = START_LINE_ROWS * START_LINE_SQUARE / 2.0
    band = (np.abs(along) < half) & (np.abs(across) < START_LINE_REACH)
    odd = (np.floor((along + half) / START_LINE_SQUARE) + np.floor(across / START_LINE_SQUARE)) % 2
    return np.where(band, 1 + odd.astype(np.int64), 0)


def draw() -> Image.Image:
    """Paint the map: a palette (``"P"``) image of :data:`CANVAS`, colours :func:`palette`."""
    pts, width = centre_line()
    level = np.round(coverage(pts, width) * AA_LEVELS).astype(np.int64)
    paint = start_line_paint()
    index = np.where(level > 0, 1 + paint * AA_LEVELS + level - 1, 0).astype(np.uint8)
    image = Image.fromarray(index)  # "L"; putpalette makes it "P"
    image.putpalette([v for rgb in palette() for v in rgb])
    return image

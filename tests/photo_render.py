"""Synthetic photographs of a heap in a Hele-Shaw cell, rendered from a known profile (tests/test_photo.py).

The scene, as a backlit cell looks through a camera: a dark frame (the two side walls and the floor bar)
around the cell; inside it bright air above the heap and, below the surface, beads: touching discs on a
jittered hexagonal packing, each with a bright centre (a bead focusing the light behind it) on the dark
gaps between them.  Every edge is anti-aliased (a pixel's value is its covered fraction, a linear ramp one
pixel wide), so the true surface is the half-coverage line ``row = floor - h(x) / pixel``; then the lens
(a Gaussian blur), the lighting (a multiplicative gradient), the sensor's noise and 8-bit quantisation.
A tilted camera is the whole scene rotated by ``tilt_deg`` (counterclockwise as seen) about the cell's
bottom-left corner.  ``holes`` are pockets of air inside the heap (a surface that is not single-valued).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

#: the paper's centre-pour form A - theta_c d - theta_c xi exp(-d/xi), d = |x - 0.1 m|, written by hand
#: (rounded top of height 55 mm, slope 0.5, 10 mm at the walls of a 0.2 m cell)
AMPLITUDE, THETA_C, XI, CENTRE = 0.06, 0.5, 0.01, 0.1


def centre_pour(x: np.ndarray) -> np.ndarray:
    d = np.abs(np.asarray(x) - CENTRE)
    return AMPLITUDE - THETA_C * d - THETA_C * XI * np.exp(-d / XI)


def side_pour(x: np.ndarray) -> np.ndarray:
    """Poured at the left wall: 70 mm there, falling at slope 0.33 to 9 mm at the right wall, a 15 mm round."""
    x = np.asarray(x)
    return 0.075 - 0.33 * x - 0.33 * 0.015 * np.exp(-x / 0.015)


def render_photo(
    profile: Callable[[np.ndarray], np.ndarray],
    *,
    shape: tuple[int, int] = (400, 1000),
    left: float = 50.3,
    right: float = 950.3,
    floor: float = 370.4,
    cell_width: float = 0.2,
    tilt_deg: float = 0.0,
    noise: float = 0.02,
    lighting: float = 0.0,
    blur: float = 1.0,
    bead_radius: float = 3.0,
    holes: Sequence[tuple[float, float, float, float]] = (),
    seed: int = 0,
    frame: float = 0.08,
    air: float = 0.8,
    gap: float = 0.12,
    bead: float = 0.5,
) -> np.ndarray:
    """An 8-bit grey photograph of the heap ``profile`` (m -> m) in a cell whose inner walls are at columns
    ``left`` and ``right`` and whose floor is at row ``floor`` (pixel centres are integers; before the tilt).

    ``lighting`` is the amplitude of a brightness gradient (1 + lighting (col/W - 1/2 + (row/H - 1/2)/2)),
    ``noise`` the standard deviation of the sensor's Gaussian noise on a [0, 1] scale; ``holes`` are
    ellipses of air (x, y, rx, ry in pixels of the cell: x from the left wall, y above the floor).
    """
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    phi = np.radians(tilt_deg)
    dx, dy = cols - left, floor - rows
    x_px = np.cos(phi) * dx + np.sin(phi) * dy  # cell coordinates in pixels: along the floor...
    y_px = -np.sin(phi) * dx + np.cos(phi) * dy  # ...and above it
    pixel = cell_width / (right - left)
    width_px = right - left

    def ramp(d: np.ndarray) -> np.ndarray:
        return np.clip(d + 0.5, 0.0, 1.0)

    inside = ramp(x_px) * ramp(width_px - x_px) * ramp(y_px)
    xs = np.clip(x_px, 0.0, width_px) * pixel
    surface = profile(xs) / pixel
    slope = np.gradient(profile(np.linspace(0, cell_width, 2001)), cell_width / 2000)
    slope_here = np.interp(xs, np.linspace(0, cell_width, 2001), slope)
    heap = ramp((surface - y_px) / np.sqrt(1 + slope_here**2))
    for hx, hy, rx, ry in holes:
        r = np.sqrt(((x_px - hx) / rx) ** 2 + ((y_px - hy) / ry) ** 2)
        heap = heap * ramp((r - 1) * min(rx, ry))

    texture = np.full(shape, gap)
    where = heap > 0
    spacing = 2 * bead_radius
    top = float(surface.max()) + 2 * spacing
    ny, nx = int(top / (spacing * np.sqrt(3) / 2)) + 3, int(width_px / spacing) + 4
    jj, ii = np.mgrid[-1:ny, -1:nx].astype(float)
    cx = (ii + 0.5 * (jj % 2)) * spacing
    cy = jj * spacing * np.sqrt(3) / 2
    centres = np.column_stack([cx.ravel(), cy.ravel()]) + rng.normal(0, 0.15 * bead_radius, (cx.size, 2))
    brightness = rng.uniform(0.6, 1.2, len(centres))
    dist, which = cKDTree(centres).query(np.column_stack([x_px[where], y_px[where]]))
    texture[where] = gap + bead * brightness[which] * np.clip(1 - (dist / bead_radius) ** 2, 0, None)

    scene = frame * (1 - inside) + inside * (air * (1 - heap) + texture * heap)
    image = ndimage.gaussian_filter(scene, blur)
    image *= 1 + lighting * ((cols / shape[1] - 0.5) + 0.5 * (rows / shape[0] - 0.5))
    image += rng.normal(0, noise, shape)
    return np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)

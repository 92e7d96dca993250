"""The one look of every picture mjtestbed makes: robot colours, point-of-interest colour and sizes.

Shared by the rerun recording (output/recording.py) and the offscreen renders (output/render.py), so a
robot is the same colour in the viewer, in Fig. 12 and in the figures.
"""

from __future__ import annotations

import numpy as np

# Robot r's colour: blue and red as in the paper's figures, then tab10 without its greens (green is the
# points of interest). Shape (8, 3), uint8; more robots cycle (see robot_colors).
ROBOT_COLORS = np.array(
    [
        [31, 119, 180],  # blue
        [214, 39, 40],  # red
        [255, 127, 14],  # orange
        [148, 103, 189],  # purple
        [140, 86, 75],  # brown
        [227, 119, 194],  # pink
        [127, 127, 127],  # grey
        [23, 190, 207],  # cyan
    ],
    dtype=np.uint8,
)
ROBOT_COLORS.setflags(write=False)


POI_COLOR = np.array([44, 160, 44], dtype=np.uint8)
POI_COLOR.setflags(write=False)


WAYPOINT_COLOR = np.array([20, 20, 20], dtype=np.uint8)  # the paper draws waypoints as black circles


POI_RADIUS_RANGE = (0.01, 0.05)  # radius at Z = 0 and at the frame's largest Z


def robot_colors(n_robots: int) -> np.ndarray:
    """Colours of robots 0 .. n_robots-1, shape (n_robots, 3) uint8, cycling ROBOT_COLORS past 8 robots."""
    return ROBOT_COLORS[np.arange(n_robots) % len(ROBOT_COLORS)]


def poi_radii(accumulation: np.ndarray, *, radius_range: tuple[float, float] = POI_RADIUS_RANGE) -> np.ndarray:
    """Marker radii in metres for points of interest with accumulation Z, shape (m,) -> (m,).

    Linear in Z from ``radius_range[0]`` at Z = 0 to ``radius_range[1]`` at this frame's largest Z, so
    sizes compare points within one frame (Fig. 12); the values of Z are in the ``metrics/`` plots.
    Negative or non-finite Z counts as 0.
    """
    z = np.asarray(accumulation, dtype=float)
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    r_min, r_max = radius_range
    top = z.max(initial=0.0)
    return r_min + (r_max - r_min) * (z / top if top > 0 else z)

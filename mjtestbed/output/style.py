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

# Robot geoms drawn in the robot's colour (Fig. 12 and the rerun recording): the PCB, the LED and the
# four propeller discs (the paper's "blue-lit and red-lit quadrotors"); seen from above, the discs make
# most of the robot. The other geoms keep their MJCF material's colour.
TINTED_GEOMS = ("pcb", "led", "prop1", "prop2", "prop3", "prop4")

FLOOR_COLOR = np.array([200, 200, 200], dtype=np.uint8)  # the rerun floor beyond the arena
ARENA_COLOR = np.array([60, 60, 60], dtype=np.uint8)  # the arena's boundary line
PHI_COLORMAP = "viridis"  # the true phi on the floor (rerun): low dark blue, high yellow
# viridis at 33 evenly spaced points (matplotlib's, rounded to uint8), interpolated linearly: the
# recording draws the phi map without importing matplotlib (~0.5 s of every run's start); within
# 3 levels (of 255) of matplotlib's own everywhere (tests/test_figures.py)
_VIRIDIS_33 = np.array([[68, 1, 84], [71, 13, 96], [72, 24, 106], [72, 35, 116], [71, 45, 123], [69, 55, 129],
                        [66, 64, 134], [62, 73, 137], [59, 82, 139], [55, 91, 141], [51, 99, 141],
                        [47, 107, 142], [44, 114, 142], [41, 122, 142], [38, 130, 142], [35, 137, 142],
                        [33, 145, 140], [31, 152, 139], [31, 160, 136], [34, 167, 133], [40, 174, 128],
                        [50, 182, 122], [63, 188, 115], [78, 195, 107], [94, 201, 98], [112, 207, 87],
                        [132, 212, 75], [152, 216, 62], [173, 220, 48], [194, 223, 35], [216, 226, 25],
                        [236, 229, 27], [253, 231, 37]], dtype=float)

# Short, readable titles of the metrics' plots (rerun); a metric not listed is titled by its name.
METRIC_TITLES = {  # short enough to be read whole above a plot in a two-column grid
    "coef_error": "coef. error",
    "consensus_error": "consensus error",
    "integral_param_error": "weighted param. error",
    "lyapunov": "Lyapunov V",
    "mean_waypoint_error": "waypoint error",
    "stability_margin": "S (LP)",
    "stability_margin_est": "S (estimated phi)",
    "mean_accumulation": "mean Z",
    "max_accumulation": "max Z",
    "tracking_error": "tracking error (m)",
    "flown_margin": "flown S",
    "flown_margin_planning_radius": "flown S (rho)",
    "flown_margin_settled": "flown S (laps)",
    "z_peak_growth": "Z peak growth",
    "estimation_error": "estimation error (m)",
}


def metric_title(name: str) -> str:
    return METRIC_TITLES.get(name, name.replace("_", " "))


def phi_colors(values: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 PHI_COLORMAP colours of phi values, scaled from their min to their max."""
    values = np.asarray(values, dtype=float)
    low, high = np.nanmin(values), np.nanmax(values)
    unit = (values - low) / (high - low) if high > low else np.zeros_like(values)
    anchors = np.linspace(0.0, 1.0, len(_VIRIDIS_33))
    channels = [np.interp(unit, anchors, _VIRIDIS_33[:, k]) for k in range(3)]
    return np.stack(channels, axis=-1).round().astype(np.uint8)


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



# The iteration label of a Fig. 12 snapshot: light text on a dark, mostly opaque box in the top-left
# corner, the text LABEL_HEIGHT_FRACTION of the image height (17 px at 480 px). Two short lines
# ("iteration" / "20") so that at 4:3 the box fits in the margin the orthographic top view leaves
# beside the (square) arena and hides nothing of it.
LABEL_HEIGHT_FRACTION = 1 / 28
LABEL_TEXT_COLOR = np.array([240, 240, 240], dtype=np.uint8)
LABEL_BACKGROUND = np.array([0, 0, 0, 170], dtype=np.uint8)  # RGBA


def label_font(image_height: int):
    """The label's PIL font for an image ``image_height`` px high (Pillow's built-in scalable font)."""
    from PIL import ImageFont

    return ImageFont.load_default(size=max(8, round(LABEL_HEIGHT_FRACTION * image_height)))


def label_box(text: str, image_height: int) -> tuple[int, int, int, int]:
    """(left, top, right, bottom) pixels of the box behind ``text`` (lines split at newlines) in an image
    ``image_height`` px high: the text's measured extent plus a padding, a padding from the corner. One
    definition, used to draw the label and by the tests that look for it."""
    from PIL import Image, ImageDraw

    font = label_font(image_height)
    pad = max(2, round(0.3 * font.size))
    _, _, right, bottom = ImageDraw.Draw(Image.new("L", (1, 1))).multiline_textbbox((0, 0), text, font=font)
    return pad, pad, 3 * pad + right, 3 * pad + bottom


# -- plots: Figs. 4-11, the study's plots and any new metric's --------------------------------------
# One size and resolution for every plot: 6.4 x 3.6 in at 300 dpi is 1920 x 1080 px, a column-wide
# figure at print resolution; the PDF beside each PNG is the vector copy for the paper.
FIGURE_SIZE = (6.4, 3.6)  # inches
FIGURE_DPI = 300
FIGURE_FORMATS = ("png", "pdf")
FONT_SIZE = 9  # pt, the figures' body text; titles one larger
LINE_WIDTH = 1.2
# The loop's phases, shaded behind the curves (axvspan) in these light colours, labelled once.
PHASE_COLORS = {"learning": "#fdd9a0", "shaping": "#c6dbef", "settling": "#d9d9d9"}
PHASE_ALPHA = 0.45


def plot_rc() -> dict:
    """matplotlib rcParams of the one look (used as ``matplotlib.rc_context(plot_rc())``)."""
    return {"font.size": FONT_SIZE, "axes.titlesize": FONT_SIZE + 1, "axes.labelsize": FONT_SIZE,
            "legend.fontsize": FONT_SIZE - 2, "xtick.labelsize": FONT_SIZE - 1, "ytick.labelsize": FONT_SIZE - 1,
            "lines.linewidth": LINE_WIDTH, "axes.grid": True, "grid.alpha": 0.3, "savefig.dpi": FIGURE_DPI,
            "pdf.fonttype": 42}  # TrueType in the PDF: text stays text for the journal


def new_figure(ncols: int = 1, *, width: float | None = None):
    """(figure, axes) of the one look (one Axes, or an array of ``ncols``); side-by-side panels widen the figure proportionally
    unless ``width`` (inches) is given. Call inside ``matplotlib.rc_context(plot_rc())``."""
    import matplotlib.pyplot as plt

    size = (width or FIGURE_SIZE[0] * (1 + 0.8 * (ncols - 1)), FIGURE_SIZE[1])
    fig, axes = plt.subplots(1, ncols, figsize=size, dpi=FIGURE_DPI, layout="constrained")
    return fig, axes


def finish_axes(ax, *, title: str, xlabel: str, ylabel: str, legend: bool = False) -> None:
    """Title (no figure number: the file name carries it), axis labels with units, the legend inside."""
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", framealpha=0.85)


def save_figure(fig, stem) -> list:
    """Writes ``stem``.png and ``stem``.pdf (FIGURE_FORMATS), closes the figure; returns the paths."""
    from pathlib import Path

    import matplotlib.pyplot as plt

    stem = Path(stem)
    written = []
    for extension in FIGURE_FORMATS:
        written.append(stem.with_name(f"{stem.name}.{extension}"))
        fig.savefig(written[-1], dpi=FIGURE_DPI)
    plt.close(fig)
    return written

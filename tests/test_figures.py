"""Figs. 4-11 (mjtestbed/output/figures.py): files, resolution, phase shading and axes, read back from
the files and from the matplotlib artists, on a synthetic metrics.csv with all three phases."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from PIL import Image

from mjtestbed.output import figures, style
from mjtestbed.output.figures import FIGURES, FigureSpec, build_figure, plot_figures
from mjtestbed.rundir import METRICS_COLUMNS, read_metrics

N_LEARN, N_SHAPE, N_SETTLE = 40, 300, 60


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run directory holding only metrics.csv: learning -40..-1, shaping 0..299, settling 300..359;
    every metric decays like a converging quantity, Z rises in learning and falls afterwards."""
    out = tmp_path_factory.mktemp("figures")
    iteration = np.arange(-N_LEARN, N_SHAPE + N_SETTLE)
    time = 0.1 * (iteration + N_LEARN) + 2.0  # learning does not start at t = 0 here: Fig. 11 must follow
    phase = np.array(["learning"] * N_LEARN + ["shaping"] * N_SHAPE + ["settling"] * N_SETTLE)
    decay = 1e-3 + np.exp(-np.arange(len(iteration)) / 30.0)
    rows = []
    for k in range(len(iteration)):
        values = {name: 1.0 + decay[k] for name in METRICS_COLUMNS[3:]}
        values.update(coef_error=decay[k], consensus_error=decay[k], integral_param_error=decay[k],
                      mean_waypoint_error=decay[k], stability_margin=40.0 - 80 * decay[k],
                      flown_margin=38.0 - 80 * decay[k], flown_margin_planning_radius=35.0 - 80 * decay[k],
                      flown_margin_settled=39.0 - 80 * decay[k] if phase[k] == "settling" else float("nan"),
                      mean_accumulation=float(k if k < N_LEARN else N_LEARN * (1 + decay[k])),
                      event=-1.0, relearning=0.0)  # a run without field events
        rows.append([int(iteration[k]), repr(float(time[k])), phase[k]] + [repr(float(values[n])) for n in METRICS_COLUMNS[3:]])
    with open(out / "metrics.csv", "w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(METRICS_COLUMNS)
        writer.writerows(rows)
    return out


@pytest.fixture(scope="module")
def metrics(run_dir):
    return read_metrics(run_dir)


def phase_patches(ax) -> list[str]:
    return [p.get_gid().removeprefix("phase:") for p in ax.patches if (p.get_gid() or "").startswith("phase:")]


def test_every_figure_is_a_print_resolution_png_and_a_pdf(run_dir):
    written = plot_figures(run_dir)
    assert len(written) == 2 * len(FIGURES)
    for spec in FIGURES:
        png, pdf = (run_dir / "figures" / f"{spec.stem}.{ext}" for ext in ("png", "pdf"))
        assert png in written and pdf in written
        with Image.open(png) as image:
            assert image.width >= 1600, (png.name, image.size)
        assert pdf.read_bytes()[:5] == b"%PDF-"
    names = sorted(p.name for p in (run_dir / "figures").iterdir())
    assert names[:2] == ["fig04_coef_error.pdf", "fig04_coef_error.png"]


@pytest.mark.parametrize("spec", FIGURES, ids=lambda spec: spec.stem)
def test_phases_shaded_units_and_no_figure_number(metrics, spec):
    fig = build_figure(metrics, spec)
    ax = fig.axes[0]
    assert phase_patches(ax) == list(spec.phases)  # one span per phase, in order, over the plotted rows
    for patch in ax.patches:
        assert patch.get_facecolor()[:3] == pytest.approx(
            tuple(int(style.PHASE_COLORS[patch.get_gid()[6:]][i:i + 2], 16) / 255 for i in (1, 3, 5)))
    assert "Fig" not in ax.get_title() and ax.get_title()
    assert "(" in ax.get_ylabel() and "(" in ax.get_xlabel()  # units on both axes
    assert ax.get_yscale() == ("log" if spec.log else "linear")


def test_converging_quantities_on_log_axes():
    assert {spec.metric for spec in FIGURES if spec.log} >= {"coef_error", "consensus_error", "mean_waypoint_error"}


def test_fig11_covers_the_whole_run_from_the_first_learning_iteration(metrics):
    spec = next(spec for spec in FIGURES if spec.number == 11)
    ax = build_figure(metrics, spec).axes[0]
    (line,) = ax.get_lines()
    x = line.get_xdata()
    first_learning = metrics["time"][np.flatnonzero(metrics["phase"] == "learning")[0]]
    assert x[0] == first_learning and ax.get_xlim()[0] == first_learning
    assert x[-1] == metrics["time"][-1] and len(x) == len(metrics["time"])
    spans = {p.get_gid(): p.get_extents() for p in ax.patches}
    assert list(spans) == ["phase:learning", "phase:shaping", "phase:settling"]


def test_fig10_keeps_the_flown_margins_and_their_legend(metrics):
    spec = next(spec for spec in FIGURES if spec.number == 10)
    ax = build_figure(metrics, spec).axes[0]
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    gaps = figures.flown_margin_gaps(metrics)
    assert any(t.startswith("LP margin S") for t in texts)
    assert any(f"{gaps['flown_margin']:+.1f} from S" in t for t in texts)
    assert any(f"{gaps['flown_margin_planning_radius']:+.1f} from S" in t for t in texts)
    assert any(t.startswith("flown over whole laps") and f"{gaps['flown_margin_settled']:+.1f} from S" in t for t in texts)
    assert len(ax.get_lines()) == 5  # S, three flown margins, the zero line
    unsettled = {**metrics, "flown_margin_settled": np.full(len(metrics["time"]), np.nan)}  # a run that never settled
    assert "flown_margin_settled" not in figures.flown_margin_gaps(unsettled)
    assert len(build_figure(unsettled, spec).axes[0].get_lines()) == 4


def test_any_metric_column_by_spec_alone(run_dir, metrics):
    spec = FigureSpec(13, "tracking_error", "Tracking error", "RMS tracking error (m)", x="iteration", log=True)
    written = plot_figures(run_dir, specs=[spec])
    assert [p.name for p in written] == ["fig13_tracking_error.png", "fig13_tracking_error.pdf"]
    ax = build_figure(metrics, spec).axes[0]
    np.testing.assert_array_equal(ax.get_lines()[0].get_ydata(), metrics["tracking_error"])
    with pytest.raises(KeyError, match="no_such_metric"):
        build_figure(metrics, FigureSpec(14, "no_such_metric", "t", "y (-)"))
    with pytest.raises(ValueError, match="phases"):
        FigureSpec(14, "tracking_error", "t", "y (-)", phases=("flying",))


def test_shared_style_puts_labels_and_the_legend_inside(tmp_path):
    """What the study's plots (study/report.py) draw with: y labels, the legend inside the axes."""
    import matplotlib

    with matplotlib.rc_context(style.plot_rc()):
        fig, axes = style.new_figure(2)
        for ax in axes:
            ax.plot([0, 1, 2], [3, 1, 2], label="a rather long legend entry, as the study's are")
        style.finish_axes(axes[0], title="t", xlabel="x (m/s)", ylabel="y (m)", legend=True)
        fig.canvas.draw()
        legend, box = axes[0].get_legend().get_window_extent(), axes[0].get_window_extent()
        assert box.x0 <= legend.x0 and legend.x1 <= box.x1 and box.y0 <= legend.y0 and legend.y1 <= box.y1
        assert axes[0].get_ylabel() == "y (m)"
        written = style.save_figure(fig, tmp_path / "study_plot")
    assert [p.suffix for p in written] == [".png", ".pdf"]
    with Image.open(written[0]) as image:
        assert image.width >= 1600


def test_phi_colours_are_matplotlibs_viridis():
    """style.phi_colors interpolates viridis from 33 anchors so the recording needs no matplotlib:
    within 3 levels (of 255) of matplotlib's own colormap over the whole range."""
    from matplotlib import colormaps

    values = np.linspace(3.0, 170.0, 1001)
    ours = style.phi_colors(values).astype(int)
    theirs = (255 * colormaps[style.PHI_COLORMAP](np.linspace(0, 1, 1001))[:, :3]).round().astype(int)
    assert np.abs(ours - theirs).max() <= 3
    assert style.phi_colors(np.full(4, 7.0)).shape == (4, 3)  # a flat field: the low end, no division

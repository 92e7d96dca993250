"""The figures the README quotes are the ones today's code makes (tools/readme_figures.py writes them)."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("readme_figures", ROOT / "tools" / "readme_figures.py")
readme_figures = importlib.util.module_from_spec(spec)
spec.loader.exec_module(readme_figures)

# The runs are deterministic (same code, same seed, same numbers), so the only slack is the README's
# rounding: half of its last digit. A code change that moves a result fails here until
# `python3 tools/readme_figures.py` has rewritten the README.
TOLERANCE = {"kinematic_final_margin": 0.05, "physics_final_margin": 0.05, "physics_flown_margin": 0.05,
             "physics_tracking_rms_cm": 0.05, "physics_flight_s": 0.5}


def test_every_quoted_figure_is_known_and_quoted():
    quoted = readme_figures.quoted((ROOT / "README.md").read_text())
    assert set(quoted) == set(readme_figures.FIGURES)


def test_rewrite_replaces_only_the_marked_values():
    text = "S = <!-- figure:kinematic_final_margin -->+1.0<!-- /figure --> and +1.0 unmarked"
    values = {name: "+9.9" for name in readme_figures.FIGURES}
    assert readme_figures.rewrite(text, values) == "S = <!-- figure:kinematic_final_margin -->+9.9<!-- /figure --> and +1.0 unmarked"
    with pytest.raises(SystemExit):
        readme_figures.rewrite("<!-- figure:nonsense -->1<!-- /figure -->", values)


@pytest.mark.slow
def test_readme_quotes_what_the_default_runs_give(kinematic_paper_run, physics_paper_run):
    summaries = {"kinematic": kinematic_paper_run[1], "physics": physics_paper_run[1]}
    quoted = readme_figures.quoted((ROOT / "README.md").read_text())
    for name, (run, compute, _) in readme_figures.FIGURES.items():
        fresh = compute(summaries[run])
        for text in quoted[name]:
            assert abs(float(text) - fresh) <= TOLERANCE[name], f"README {name} = {text}, the run gives {fresh:.3f}"


def test_benchmarks_quote_every_benchmark_figure_as_a_number():
    """BENCHMARKS.md's "Current figures" are the ones the script writes (numbers, not placeholders)."""
    quoted = readme_figures.quoted((ROOT / "BENCHMARKS.md").read_text())
    assert set(quoted) == set(readme_figures.BENCHMARK_FIGURES)
    for name, texts in quoted.items():
        assert all(float(text) > 0 for text in texts), name

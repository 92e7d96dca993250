"""The figures the README quotes are the ones today's code makes (tools/readme_figures.py writes them)."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("readme_figures", ROOT / "tools" / "readme_figures.py")
readme_figures = importlib.util.module_from_spec(spec)
spec.loader.exec_module(readme_figures)

# The runs are deterministic (same code, same seed, same numbers) on one class of machine
# (readme_figures.machine_class: the CPU's vector instructions choose OpenBLAS's and numba's kernels), so
# there the only slack is the README's rounding: half of its last digit. A code change that moves a
# result fails here until `python3 tools/readme_figures.py` has rewritten the README.
TOLERANCE = {"kinematic_final_margin": 0.05, "physics_final_margin": 0.05, "physics_flown_margin": 0.05,
             "physics_tracking_rms_cm": 0.05, "physics_flight_s": 0.5}
# On another class of CPU the arithmetic rounds differently in the last bits and the gated shaping
# amplifies that: measured 2026-12-16, a2587b5 on an AMD EPYC (avx2, fma) against the README made on the
# 2026-12-15 machine: S 43.43 vs 43.47 (kinematic), 45.36 vs 43.9 (physics), flown margin 46.8 vs 44.7,
# flight 204.2 vs 206.6 s; and 1e-13 relative changes of c alone move the kinematic S between 38.4 and
# 46.4; 2026-12-25, f292350 on an AMD EPYC with avx512f / avx512_bf16: kinematic S 47.5 against the
# README's 38.7 (physics S 43.7, flown margin 42.8, RMS 1.7 cm, flight 206 s: within the spreads above).
# Beyond these spreads a quoted figure is stale, whatever the machine.
ACROSS_MACHINES = {"kinematic_final_margin": 10.0, "physics_final_margin": 8.0, "physics_flown_margin": 8.0,
                   "physics_tracking_rms_cm": 0.5, "physics_flight_s": 10.0}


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
    readme = (ROOT / "README.md").read_text()
    quoted = readme_figures.quoted(readme)
    made_on = readme_figures.MACHINE_MARKER.search(readme)["machine"]
    tolerance = TOLERANCE if made_on == readme_figures.machine_class() else ACROSS_MACHINES
    for name, (run, compute, _) in readme_figures.FIGURES.items():
        fresh = compute(summaries[run])
        for text in quoted[name]:
            assert abs(float(text) - fresh) <= tolerance[name], (
                f"README {name} = {text} (made on {made_on}), the run gives {fresh:.3f} on {readme_figures.machine_class()}")


def test_the_readme_says_which_machine_class_made_its_figures():
    match = readme_figures.MACHINE_MARKER.search((ROOT / "README.md").read_text())
    assert match is not None and match["machine"].split()[0] in ("x86_64", "aarch64", "arm64")
    assert readme_figures.machine_class().split()[0] == __import__("platform").machine()


def test_benchmarks_quote_every_benchmark_figure_as_a_number():
    """BENCHMARKS.md's "Current figures" are the ones the script writes (numbers, not placeholders)."""
    quoted = readme_figures.quoted((ROOT / "BENCHMARKS.md").read_text())
    assert set(quoted) == set(readme_figures.BENCHMARK_FIGURES)
    for name, texts in quoted.items():
        assert all(float(text) > 0 for text in texts), name

"""The `mjtestbed` command: run | render | study | bench | scenarios | export | compare.

Bad input (a scenario file, a --set override, a flag, an --out that cannot hold a run) ends with one
line on stderr naming what is wrong and exit status 2; a failed run (or a disk that refused the run's
files) exits 1; a run stopped by SIGINT, SIGTERM or SIGHUP exits 128 + the signal's number (130, 143,
129).
"""

from __future__ import annotations

import _signal  # the C module, already loaded: `import signal` builds its enums first, a window Ctrl-C found
import os
import sys


def _interrupted_while_importing(signum, frame) -> None:
    """Ctrl-C while this module's own imports run (before main can catch anything): one line, 130."""
    sys.stderr.write("mjtestbed: interrupted\n")
    os._exit(130)


try:  # only while the imports below run; the caller's handler is put back after them
    _caller_sigint = _signal.signal(_signal.SIGINT, _interrupted_while_importing)
except ValueError:  # imported outside the main thread: signals are not ours to handle
    _caller_sigint = None

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import signal  # noqa: E402
from pathlib import Path  # noqa: E402

from mjtestbed.errors import InputError, Interrupted, RenderError, StorageError, UsageError  # noqa: E402
from mjtestbed.runtime.clock import NotedSigint  # noqa: E402

if _caller_sigint is not None:
    signal.signal(signal.SIGINT, _caller_sigint)

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line and exit 2, like every other bad input
        raise UsageError(message)


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mjtestbed", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = commands.add_parser("run", help="run a scenario headless into a run directory")
    run.add_argument("scenario", nargs="?", help="scenario file or shipped name (default: paper)")
    run.add_argument("--out", type=Path, help="run directory to create (default: runs/<name>-<time>)")
    run.add_argument("--mode", choices=("physics", "kinematic"), help="override the scenario's mode")
    run.add_argument("--seed", type=int, help="override the scenario's seed")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                     help="override one scenario setting (repeatable), validated like the file")
    run.add_argument("--no-render", action="store_true", help="skip the Fig. 12 snapshots and Figs. 4-11")
    run.add_argument("--quiet", action="store_true", help="no progress bar and no summary at the end")

    render = commands.add_parser("render", help="re-render Fig. 12 snapshots and Figs. 4-11 from a run directory")
    render.add_argument("run_dir", type=Path)
    render.add_argument("--iterations", type=int, nargs="+", help="path-shaping iterations to render")

    scenarios = commands.add_parser("scenarios", help="list the shipped scenarios")
    scenarios.add_argument("--json", action="store_true", help="print one JSON object {name: description}")

    export = commands.add_parser("export", help="a run's final paths as trajectory files for real robots")
    export.add_argument("run_dir", type=Path)
    export.add_argument("--format", choices=("crazyswarm2",), default="crazyswarm2",
                        help="crazyswarm2: uav_trajectories polynomial CSVs for uploadTrajectory")
    export.add_argument("--out", type=Path, required=True, help="new directory to write the files into")
    export.add_argument("--offset", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("DX", "DY", "DZ"),
                        help="metres added to every point (the arena's place in the lab frame)")

    compare = commands.add_parser("compare", help="two runs' final metrics side by side, and one figure")
    compare.add_argument("run_a", type=Path)
    compare.add_argument("run_b", type=Path)
    compare.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    compare.add_argument("--out", type=Path,
                         help="the figure to write (default: RUN_B/compare_with_<name of RUN_A>.png); never overwritten")

    bench = commands.add_parser("bench", help="run a benchmark and print its figures")
    bench.add_argument("name", help="benchmark name (see `mjtestbed bench list`)")
    bench.add_argument("--json", action="store_true", help="print one JSON object instead of a table")

    study = commands.add_parser("study", help="parameter studies (tracking): a sweep of physics runs, resumable")
    study.add_argument("name", choices=("tracking",))
    study.add_argument("spec", nargs="?", type=Path, help="study spec TOML (default: the built-in default study)")
    study.add_argument("--quick", action="store_true",
                       help="a smoke test instead: 2 short runs, too short for a verdict (the report says so)")
    study.add_argument("--out", type=Path, help="study directory (default: studies/<name>); rerun to resume")
    study.add_argument("--scenario", help="base scenario file or shipped name")
    study.add_argument("--seed", type=int, help="seed of every case (default: the scenario's)")
    study.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                       help="scenario setting for every case (repeatable), after the spec's overrides")
    study.add_argument("--speed-scale", type=float, nargs="+", metavar="K", help="sweep: speed bound scales")
    study.add_argument("--wind", nargs="+", metavar="MEAN:GUST", help="sweep: wind levels, m/s, e.g. 0:0 1:0.3")
    study.add_argument("--controller", nargs="+", metavar="KIND", help="sweep: nmpc and/or se3")
    study.add_argument("--horizon", type=int, nargs="+", metavar="N", help="sweep: NMPC horizons")
    study.add_argument("--inflation", type=float, nargs="+", metavar="X", help="sweep: inflations, e.g. 0 0.05")
    study.add_argument("--warmup", type=float, help="s left out of the tracking statistics at each run's start")
    study.add_argument("--backend", choices=("local", "ray"), default="local", help="local process pool or Ray")
    study.add_argument("--address", help="ray: cluster address (default: a local instance)")
    study.add_argument("--workers", type=int, help="local: worker processes (default: all cores)")
    study.add_argument("--dry-run", action="store_true", help="list the cases and which are cached, run nothing")
    study.add_argument("--reuse-stale", action="store_true",
                       help="keep cached cases flown by other code (marked stale in the report) instead of re-flying")
    study.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    study.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def interrupted_exit(signal_name: str | None) -> int:
    """128 + the number of the signal that stopped a run (SIGINT when unknown)."""
    number = getattr(signal, signal_name or "SIGINT", signal.SIGINT)
    return 128 + int(number)


def _cmd_run(args) -> int:
    from mjtestbed import api
    from mjtestbed import scenario as scenarios

    overrides = list(args.overrides)
    if args.mode:
        overrides.append(f"mode={args.mode}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    scenario = scenarios.load(scenarios.resolve_path(args.scenario), overrides=overrides)
    result = api.run(scenario, args.out, progress=not args.quiet, render=not args.no_render)
    out, summary = result.run_dir, result.summary
    status = summary["status"]
    if not args.quiet:  # the result on stdout; the one status line below goes to stderr either way
        from mjtestbed.runtime.assembly import summary_text

        print(summary_text(out, summary, result.metrics))
    detail = f": {summary['error']}" if summary.get("error") else ""
    print(f"{status}: {out} ({summary['message']}){detail}", file=sys.stderr)
    if status == "interrupted":
        return interrupted_exit(summary.get("signal"))
    return EXIT_OK if status == "completed" else EXIT_FAILED


def _cmd_scenarios(args) -> int:
    import tomllib

    from mjtestbed import scenario

    described = {path.stem: tomllib.loads(path.read_text()).get("description", "") for path in scenario.shipped()}
    if args.json:
        print(json.dumps(described))
        return EXIT_OK
    for name, description in described.items():
        print(f"{name:<16} {description}")
    return EXIT_OK


def _cmd_render(args) -> int:
    from mjtestbed.output.redraw import render_run

    written = render_run(args.run_dir, iterations=args.iterations)
    print(f"rendered: {len(written)} file(s) into {args.run_dir}")
    return EXIT_OK


def _cmd_export(args) -> int:
    from mjtestbed.output.export import export_crazyswarm2

    files = export_crazyswarm2(args.run_dir, args.out, offset=tuple(args.offset))
    print(f"{len(files)} files: {args.out}", file=sys.stderr)
    return EXIT_OK


def _cmd_compare(args) -> int:
    from mjtestbed.output.compare import compare_runs, format_comparison

    comparison = compare_runs(args.run_a, args.run_b, figure=args.out)
    print(json.dumps(comparison, allow_nan=True) if args.json else format_comparison(comparison))
    return EXIT_OK


def _cmd_bench(args) -> int:
    from mjtestbed.bench import BENCHMARKS, format_table, run_benchmark

    if args.name == "list":
        if args.json:
            print(json.dumps({name: text for name, (_, text) in BENCHMARKS.items()}))
            return EXIT_OK
        for name, (_, text) in BENCHMARKS.items():
            print(f"{name:<10} {text}")
        return EXIT_OK
    if args.name not in BENCHMARKS:
        raise UsageError(f"unknown benchmark {args.name!r}; choose one of: {', '.join(BENCHMARKS)}")
    result = run_benchmark(args.name, command=" ".join(["mjtestbed"] + sys.argv[1:]))
    print(json.dumps(result) if args.json else format_table(result))
    return EXIT_OK


def _cmd_study(args) -> int:
    from mjtestbed import study

    if args.quick and args.spec:
        raise UsageError("--quick and a spec file exclude each other")
    spec = study.load_spec(args.spec) if args.spec else study.QUICK_SPEC if args.quick else study.DEFAULT_SPEC
    spec = study.override_spec(spec, scenario=args.scenario, seed=args.seed, overrides=args.overrides,
                               warmup=args.warmup, speed_scale=args.speed_scale, wind=args.wind,
                               controller=args.controller, horizon=args.horizon, inflation=args.inflation)
    out = args.out or Path("studies") / spec.name
    if args.dry_run:
        for case in study.expand_cases(spec):
            state = study.cached_state(study.case_dir(out, case), case)
            word = {"current": "cached ", "stale": "stale  " if args.reuse_stale else "to run  "}.get(state, "to run  ")
            print(f"{case.key}  {word}{case.label}")
        return EXIT_OK
    result = study.run_study(spec, out, backend=args.backend, workers=args.workers, address=args.address,
                             progress=not args.quiet, reuse_stale=args.reuse_stale)
    from mjtestbed.study.report import summary_rows

    rows = summary_rows(result)
    failed = [r for r in result.results if not r.completed]
    stale = sum(r.stale for r in result.results)
    if args.json:
        print(json.dumps({"study": str(out), "report": str(out / "results.md"), "ran": len(result.ran),
                          "cached": len(result.results) - len(result.ran), "stale": stale,
                          "not_completed": len(failed), "flights": rows}))
    else:
        for row in rows:
            print(f"{row['flight']}{' (stale)' if row['stale'] else ''}: {row['verdict']}")
        print(f"full table: {out / 'results.md'}")
    print(f"{len(result.ran)} case(s) run, {len(result.results) - len(result.ran)} cached"
          f"{f' ({stale} stale, kept with --reuse-stale)' if stale else ''}, {len(failed)} not completed: {out}",
          file=sys.stderr)
    return EXIT_FAILED if failed else EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """The command line's exit status for ``argv`` (default sys.argv[1:])."""
    return _dispatch(argv)[0]


def _dispatch(argv: list[str] | None) -> tuple[int, bool]:
    """(exit status, whether a Ctrl-C reached this function's own handler): `console` ends the process
    at once after such a Ctrl-C (its docstring says why)."""
    logging.basicConfig(level=os.environ.get("MJTESTBED_LOG", "WARNING"), format="%(levelname)s %(name)s: %(message)s")
    sigint = NotedSigint()
    try:  # only where Ctrl-C is Python's default: a caller's own handler stays
        noting = signal.getsignal(signal.SIGINT) is signal.default_int_handler
        if noting:
            signal.signal(signal.SIGINT, sigint)
            sys.unraisablehook = sigint.unraisable
    except ValueError:  # not the main thread: signals are not ours to handle
        noting = False
    try:
        args = _parser().parse_args(argv)
        handler = {"run": _cmd_run, "scenarios": _cmd_scenarios, "render": _cmd_render, "bench": _cmd_bench,
                   "study": _cmd_study, "export": _cmd_export, "compare": _cmd_compare}[args.command]
        return handler(args), False
    except InputError as error:
        print(f"mjtestbed: error: {error}", file=sys.stderr)
        return EXIT_USAGE, False
    except KeyboardInterrupt as interrupt:  # e.g. Ctrl-C while the heavy modules are imported
        print("mjtestbed: interrupted", file=sys.stderr)
        return interrupted_exit(interrupt.name if isinstance(interrupt, Interrupted) else None), True
    except ImportError as error:  # Ctrl-C inside an extension module's initialisation (highspy's) ends as
        interrupt = _interrupt_behind(error)  # "ImportError: initialization failed", caused by the interrupt
        if interrupt is None and not sigint.received:  # (or not chained to it: then only the note knows)
            raise
        print("mjtestbed: interrupted", file=sys.stderr)
        return interrupted_exit(interrupt.name if isinstance(interrupt, Interrupted) else None), True
    except (RenderError, StorageError) as error:  # no GL here, a full disk: one line, no traceback
        print(f"mjtestbed: error: {error}", file=sys.stderr)
        return EXIT_FAILED, False
    finally:
        if noting:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            sys.unraisablehook = sigint.previous_unraisable


def _interrupt_behind(error: BaseException) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt that caused ``error`` (its __cause__ / __context__ chain), or None."""
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, KeyboardInterrupt):
            return error
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return None


def console() -> None:
    """The `mjtestbed` command (and `python -m mjtestbed.cli`): main's status as the exit status, with a
    Ctrl-C before main's own handling still one line.

    A Ctrl-C that `_dispatch` caught itself (in the imports or elsewhere outside a run's own orderly stop)
    ends the process at once, stdout and stderr flushed, without Python's shutdown: an extension module
    interrupted inside its import can crash that shutdown ("free(): double free detected", SIGABRT after
    the one line; seen in 1 of 20 interrupted start-ups). Nothing of a run is open then."""
    try:
        status, caught = _dispatch(None)
    except KeyboardInterrupt:
        print("mjtestbed: interrupted", file=sys.stderr)
        status, caught = EXIT_INTERRUPTED, True
    if caught:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    sys.exit(status)


if __name__ == "__main__":
    console()

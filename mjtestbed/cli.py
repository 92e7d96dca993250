"""The `mjtestbed` command: run | render | study | bench | scenarios.

Bad input (a scenario file, a --set override, a flag) ends with one line on stderr naming what is
wrong and exit status 2; an interrupted run exits 130, a failed run 1.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from datetime import datetime
from pathlib import Path

from mjtestbed.errors import InputError, RenderError, UsageError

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

    commands.add_parser("scenarios", help="list the shipped scenarios")

    bench = commands.add_parser("bench", help="run a benchmark and print its figures")
    bench.add_argument("name", help="benchmark name (see `mjtestbed bench list`)")
    bench.add_argument("--json", action="store_true", help="print one JSON object instead of a table")

    study = commands.add_parser("study", help="parameter studies (tracking): a sweep of physics runs, resumable")
    study.add_argument("name", choices=("tracking",))
    study.add_argument("spec", nargs="?", type=Path, help="study spec TOML (default: the built-in default study)")
    study.add_argument("--quick", action="store_true", help="the tiny built-in study (4 short runs) instead")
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
    study.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _cmd_run(args) -> int:
    from mjtestbed import scenario as scenarios
    from mjtestbed.rundir import check_new_run_dir

    path = scenarios.resolve_path(args.scenario)
    overrides = list(args.overrides)
    if args.mode:
        overrides.append(f"mode={args.mode}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    scenario = scenarios.load(path, overrides=overrides)
    out = args.out or Path("runs") / f"{scenario.name}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    check_new_run_dir(out)

    from mjtestbed.runtime.assembly import run_scenario, summary_text

    summary = run_scenario(scenario, out, progress=not args.quiet, render=not args.no_render)
    status = summary["status"]
    if not args.quiet:  # the result on stdout; the one status line below goes to stderr either way
        print(summary_text(out, summary))
    print(f"{status}: {out} ({summary['message']})", file=sys.stderr)
    return {"completed": EXIT_OK, "interrupted": EXIT_INTERRUPTED}.get(status, EXIT_FAILED)


def _cmd_scenarios(args) -> int:
    import tomllib

    from mjtestbed import scenario

    for path in scenario.shipped():
        table = tomllib.loads(path.read_text())
        print(f"{path.stem:<16} {table.get('description', '')}")
    return EXIT_OK


def _cmd_render(args) -> int:
    from mjtestbed.output.redraw import render_run

    render_run(args.run_dir, iterations=args.iterations)
    return EXIT_OK


def _cmd_bench(args) -> int:
    from mjtestbed.bench import BENCHMARKS, format_table, run_benchmark

    if args.name == "list":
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
            cached = study.is_finished(study.case_dir(out, case), case)
            print(f"{case.key}  {'cached ' if cached else 'to run  '}{case.label}")
        return EXIT_OK
    result = study.run_study(spec, out, backend=args.backend, workers=args.workers, address=args.address,
                             progress=not args.quiet)
    print((out / "results.md").read_text().split("## Cases")[0].rstrip())
    failed = [r for r in result.results if not r.completed]
    print(f"{len(result.ran)} case(s) run, {len(result.results) - len(result.ran)} cached, {len(failed)} not "
          f"completed: {out}", file=sys.stderr)
    return EXIT_FAILED if failed else EXIT_OK


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=os.environ.get("MJTESTBED_LOG", "WARNING"), format="%(levelname)s %(name)s: %(message)s")
    try:
        args = _parser().parse_args(argv)
        handler = {"run": _cmd_run, "scenarios": _cmd_scenarios, "render": _cmd_render, "bench": _cmd_bench,
                   "study": _cmd_study}[args.command]
        return handler(args)
    except InputError as error:
        print(f"mjtestbed: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("mjtestbed: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except RenderError as error:  # no GL on this machine: one line, no traceback
        print(f"mjtestbed: error: {error}", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())

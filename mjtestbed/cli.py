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

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(ValueError):
    """A command-line argument that is not valid."""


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
    run.add_argument("--quiet", action="store_true", help="no progress bar")

    render = commands.add_parser("render", help="re-render Fig. 12 snapshots and Figs. 4-11 from a run directory")
    render.add_argument("run_dir", type=Path)
    render.add_argument("--iterations", type=int, nargs="+", help="path-shaping iterations to render")

    commands.add_parser("scenarios", help="list the shipped scenarios")

    bench = commands.add_parser("bench", help="run a benchmark and print its figures")
    bench.add_argument("name", help="benchmark name (see `mjtestbed bench list`)")
    bench.add_argument("--json", action="store_true", help="print one JSON object instead of a table")

    study = commands.add_parser("study", help="parameter studies (tracking)")
    study.add_argument("name", choices=("tracking",))
    return parser


def resolve_scenario_path(name: str | None) -> Path:
    from mjtestbed import scenario

    if name is None:
        return scenario.default_path()
    path = Path(name)
    if path.is_file():
        return path
    shipped = scenario.SCENARIO_DIR / f"{name}.toml"
    if shipped.is_file():
        return shipped
    names = ", ".join(p.stem for p in scenario.shipped())
    raise UsageError(f"scenario {name!r} is neither a file nor a shipped scenario ({names})")


def _cmd_run(args) -> int:
    from mjtestbed import scenario as scenarios
    from mjtestbed.rundir import check_new_run_dir

    path = resolve_scenario_path(args.scenario)
    overrides = list(args.overrides)
    if args.mode:
        overrides.append(f"mode={args.mode}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    scenario = scenarios.load(path, overrides=overrides)
    out = args.out or Path("runs") / f"{scenario.name}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    check_new_run_dir(out)

    from mjtestbed.runner import run_scenario

    summary = run_scenario(scenario, out, progress=not args.quiet, render=not args.no_render)
    status = summary["status"]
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
    from mjtestbed.runner import render_run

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
    print(json.dumps(result, indent=None if args.json else 2) if args.json else format_table(result))
    return EXIT_OK


def _cmd_study(args) -> int:
    raise UsageError("`mjtestbed study tracking` is not built yet (issue 7)")


def main(argv: list[str] | None = None) -> int:
    from mjtestbed.errors import INPUT_ERRORS

    logging.basicConfig(level=os.environ.get("MJTESTBED_LOG", "WARNING"), format="%(levelname)s %(name)s: %(message)s")
    try:
        args = _parser().parse_args(argv)
        handler = {"run": _cmd_run, "scenarios": _cmd_scenarios, "render": _cmd_render, "bench": _cmd_bench,
                   "study": _cmd_study}[args.command]
        return handler(args)
    except (UsageError, *INPUT_ERRORS) as error:
        print(f"mjtestbed: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("mjtestbed: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())

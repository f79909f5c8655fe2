"""The ``mps-opt`` command line.

Each subcommand lives in its own module of this package, exposing ``register(subparsers)``
that adds its parser and sets ``func`` (a callable taking the parsed args and returning an
exit code). ``bench`` has sub-subcommands registered the same way by ``bench_*`` modules.

Errors derived from :class:`mps_opt.errors.MpsOptError` (and a few well-known others)
become one line on stderr and exit code 2; nothing is printed as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from mps_opt.errors import MpsOptError

# Subcommand modules, in help order. A module that fails to import (e.g. a missing
# optional dependency) only disables its own subcommand.
COMMANDS = ("inspect", "simulate", "evaluate", "sweep", "render", "convert")
BENCH_COMMANDS = ("bench_solvers", "bench_metrics", "bench_proposals", "bench_simulate")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mps-opt",
        description="Model Predictive Simulation: proposals, refinement, WOSAC metrics.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"mps_opt.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith("mps_opt.cli"):
                continue  # not written yet
            raise
        mod.register(sub)
    bench = sub.add_parser("bench", help="benchmarks that print tables (or JSON lines)")
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="WHAT")
    for name in BENCH_COMMANDS:
        try:
            mod = importlib.import_module(f"mps_opt.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith("mps_opt.cli"):
                continue
            raise
        mod.register(bench_sub)
    bench.set_defaults(func=lambda args: (bench.print_help(), 2)[1])
    return parser






def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse already printed a one-line usage error
        return int(e.code or 0)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except MpsOptError as e:
        print(f"mps-opt {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (FileNotFoundError, IsADirectoryError, PermissionError) as e:
        print(f"mps-opt {args.command}: error: {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into e.g. `head`: not an error of ours
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print(f"mps-opt {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

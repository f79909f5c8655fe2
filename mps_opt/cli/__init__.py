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

# Subcommand modules, in help order. They import their heavy dependencies (torch, ray,
# TensorFlow, solvers) only when run, so every command is listed on any install.
COMMANDS = ("inspect", "simulate", "evaluate", "sweep", "render", "convert")
BENCH_COMMANDS = ("bench_solvers", "bench_metrics", "bench_proposals", "bench_simulate")


def _register(subparsers, names) -> None:
    for name in names:
        importlib.import_module(f"mps_opt.cli.{name}").register(subparsers)


class _OneLineParser(argparse.ArgumentParser):
    """Usage errors as one line (exit 2), like every other bad input; subcommand
    parsers inherit the class."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(
        prog="mps-opt",
        description="Model Predictive Simulation: proposals, refinement, WOSAC metrics.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _register(sub, COMMANDS)
    bench = sub.add_parser("bench", help="benchmarks that print tables (or JSON lines)")
    _register(bench.add_subparsers(dest="bench_command", metavar="WHAT"), BENCH_COMMANDS)
    bench.set_defaults(func=lambda args: (bench.print_help(), 2)[1])
    return parser






def main(argv: list[str] | None = None) -> int:
    from mps_opt.memory import keep_freed_memory

    keep_freed_memory()  # this process's allocator keeps freed pages (see mps_opt.memory)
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
    except (FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
            PermissionError) as e:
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

"""``mps-opt sweep GRID.yaml --out DIR``: run an ablation grid and tabulate it."""

from __future__ import annotations

import json
import math
import sys

from mps_opt.cli.simulate import positive_int


def register(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a grid of formulations x solvers x proposals and tabulate WOSAC metrics",
        description="Run every cell of GRID.yaml into DIR/<cell>/ (resolved config.yaml, "
                    "rollouts, run.json, per-scenario metrics), then write DIR/results.csv, "
                    "DIR/results.md and DIR/plots/*.png. Resumable: rerunning skips finished "
                    "scenarios and cached metrics.",
    )
    p.add_argument("grid", metavar="GRID.yaml", help="the grid file (see experiments/*.yaml)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--executor", choices=("local", "ray"), default="local")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="parallel scenario workers per cell")
    p.add_argument("--ray-address", help="address of a running Ray cluster")
    p.add_argument("--scenarios", nargs="+", metavar="PATH",
                   help="scenario files/directories, replacing the grid's list")
    p.add_argument("--metrics-config", help="WOSAC metrics config: 2024, 2024_pip167 or 2025 "
                                            "(default: the grid's, else 2024)")
    p.add_argument("--cells", nargs="+", metavar="NAME", help="run only these cells")
    p.add_argument("--shared", metavar="DIR",
                   help="what ${shared} means in the grid (default: $MPS_OPT_SHARED)")
    p.add_argument("--no-resume", action="store_true",
                   help="recompute simulations and metrics that already exist")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--json", action="store_true",
                   help="print the results table as JSON instead of Markdown")
    p.set_defaults(func=run)


def run(args) -> int:
    from mps_opt.experiments.grid import load_grid
    from mps_opt.experiments.sweep import run_sweep
    from mps_opt.experiments.tables import build_table, markdown

    # With --cells, only the chosen cells must resolve (run_sweep checks them).
    grid = load_grid(args.grid, shared=args.shared, check=not args.cells)
    results = run_sweep(grid, args.out, executor=args.executor, workers=args.workers,
                        ray_address=args.ray_address, scenarios=args.scenarios,
                        metrics_config=args.metrics_config, resume=not args.no_resume,
                        cells=args.cells, plots=not args.no_plots,
                        progress=not args.json and sys.stderr.isatty(),
                        log=lambda msg: print(msg, file=sys.stderr, flush=True))
    table = build_table(results)

    def num(v: float) -> float | None:  # JSON has no NaN (e.g. the SE of one scenario)
        return v if math.isfinite(v) else None

    if args.json:
        rows = [{"cell": r.cell, "formulation": r.formulation, "solver": r.solver,
                 "proposal": r.proposal, "num_scenarios": r.num_scenarios, "failed": r.failed,
                 "baseline": r.baseline, "status_counts": r.status_counts,
                 "fallbacks": r.fallbacks,
                 "mean": {m: num(s.mean) for m, s in r.stats.items()},
                 "se": {m: num(s.se) for m, s in r.stats.items()},
                 "ci95": {m: [num(s.lo), num(s.hi)] for m, s in r.stats.items()},
                 "delta": {m: num(s.mean) for m, s in r.delta.items()}} for r in table.rows]
        print(json.dumps({"out": args.out, "rows": rows}, indent=1, allow_nan=False))
    else:
        print(markdown(table, title=f"{grid.name}"))
    failed = sum(r.failed for r in table.rows)
    if failed:
        print(f"mps-opt sweep: {failed} scenario run(s) failed (see DIR/<cell>/run.json)",
              file=sys.stderr)
        return 1
    return 0

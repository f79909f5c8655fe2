"""``mps-opt simulate``: closed-loop MPS rollouts of one or many scenarios."""

from __future__ import annotations

import argparse
import json
import sys


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (``--workers 0`` is a usage error, not 1)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def register(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="closed-loop MPS rollouts of scenarios (the bundled real one by default)",
        description="Run the MPC loop: proposals -> refinement -> softmin draw -> execute R "
                    "steps -> replan. Writes <scenario_id>.rollouts.binproto, config.yaml "
                    "and run.json to --out.",
    )
    p.add_argument("paths", nargs="*", metavar="PATH",
                   help="TFRecord / JSON scenario files or directories (default: the bundled "
                        "real scenario 637f20cafde22ff8)")
    p.add_argument("--formulation", help="formulation preset (formulations/*.yaml) or YAML path")
    p.add_argument("--solver", help="solver preset (solvers/*.yaml); default: the formulation's")
    p.add_argument("--proposal", help="proposal model: constant_velocity, lane_graph, idm, learned, "
                                      "or package.module:Class")
    p.add_argument("--rollouts", type=int, help="rollouts per scenario (default 32)")
    p.add_argument("--candidates", type=int, help="joint candidates per replan (default 60)")
    p.add_argument("--replan-every", type=int, help="steps executed per plan, 1..10 (default 10)")
    p.add_argument("--horizon", type=int, help="planning horizon in steps (default 80)")
    p.add_argument("--seed", type=int, help="base seed (default 0)")
    p.add_argument("--config", dest="config_file", metavar="FILE",
                   help="a run config YAML (e.g. the config.yaml of an earlier run)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. sim.ego_policy=mps, "
                        "formulation.weights.collision=2, proposal.options.noise=0.1")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--executor", choices=("local", "ray"), default="local")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="parallel scenario workers (processes or Ray CPUs)")
    p.add_argument("--ray-address", help="address of a running Ray cluster (default: start a "
                                         "local one)")
    p.add_argument("--no-resume", action="store_true",
                   help="recompute scenarios whose valid output already exists")
    p.add_argument("--submission", metavar="DIR",
                   help="also pack the challenge submission (shards + tar.gz) into DIR")
    p.add_argument("--num-shards", type=positive_int, default=1, help="submission shards")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from mps_opt.data.loading import BUNDLED_SCENARIO
    from mps_opt.presets import parse_overrides
    from mps_opt.sim.config import resolve_run_config
    from mps_opt.sim.runner import run_many

    config = resolve_run_config(
        config_file=args.config_file,
        formulation=args.formulation,
        solver=args.solver,
        proposal=args.proposal,
        sim={"rollouts": args.rollouts, "candidates": args.candidates,
             "replan_every": args.replan_every, "horizon": args.horizon, "seed": args.seed},
        overrides=parse_overrides(args.overrides),
    )
    paths = args.paths or [str(BUNDLED_SCENARIO)]
    summary = run_many(paths, config, args.out, executor=args.executor, workers=args.workers,
                       ray_address=args.ray_address, resume=not args.no_resume,
                       progress=not args.json and sys.stderr.isatty())
    if args.submission and not summary["failed"]:
        summary["submission"] = [str(p) for p in pack_submission(args.out, config, paths,
                                                                 args.submission, args.num_shards)]
    if args.json:
        print(json.dumps({k: v for k, v in summary.items() if k != "scenarios"}, indent=1))
    else:
        _print_summary(summary, args.out)
    if summary["failed"]:
        for f in summary["failed"]:
            if f.get("bad_input"):  # the reader's message names the file and record
                print(f"mps-opt simulate: error: {f['error']}", file=sys.stderr)
            else:
                print(f"mps-opt simulate: scenario {f.get('scenario_id') or f['path']} "
                      f"failed: {f['error']}", file=sys.stderr)
        # bad input is exit 2 as everywhere; a scenario that failed while running, 1
        return 2 if any(f.get("bad_input") for f in summary["failed"]) else 1
    return 0


def pack_submission(out_dir, config, paths, submission_dir, num_shards):
    """Shards + tar.gz of every scenario's rollouts in ``out_dir``."""
    from pathlib import Path

    from mps_opt.data.loading import iter_scenarios, scenario_files
    from mps_opt.rollouts import read_rollouts
    from mps_opt.sim.runner import rollouts_path
    from mps_opt.submission import SubmissionMetadata, pack_tar, write_submission

    meta = SubmissionMetadata.from_dict(config.submission, source="config submission")
    scenarios, rollouts = {}, []
    for f in scenario_files(paths):
        for s in iter_scenarios(f):
            scenarios[s.scenario_id] = s
            rollouts.append(read_rollouts(rollouts_path(Path(out_dir), s.scenario_id)))
    shards = write_submission(rollouts, meta, submission_dir, scenarios=scenarios,
                              num_shards=num_shards)
    tar = pack_tar(shards, Path(submission_dir) / "submission.tar.gz")
    return [*shards, tar]


def _print_summary(summary: dict, out) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"mps-opt simulate -> {out}")
    for col in ("scenario", "agents", "status", "seconds", "proposal s", "refine s",
                "fallbacks", "solver statuses"):
        table.add_column(col)
    for sid, st in summary["scenarios"].items():
        if not st:
            table.add_row(str(sid), "-", "failed", "-", "-", "-", "-", "-")
            continue
        sec = st["seconds"]
        table.add_row(str(sid), str(st["num_agents"]), "ok", f"{sec.get('total', 0):.2f}",
                      f"{sec.get('proposal', 0):.2f}", f"{sec.get('refine', 0):.2f}",
                      str(st["fallbacks"]),
                      ", ".join(f"{k}:{v}" for k, v in st["status_counts"].items()))
    Console(stderr=False).print(table)
    print(f"done {summary['done']}, skipped {summary['skipped']} (existing output), "
          f"failed {len(summary['failed'])}; wall {summary['wall_seconds']:.1f} s")

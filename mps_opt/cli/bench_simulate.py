"""``mps-opt bench simulate``: wall time of full closed-loop runs against scene size, and
formulations side by side: ``--formulation two_step,factorized`` runs each on every scene
in one process, in turn, and reports each one's time as a ratio to the first."""

from __future__ import annotations

import json
import sys
import time


def register(sub) -> None:
    p = sub.add_parser("simulate", help="time full MPS runs per scenario (agents vs seconds); "
                                        "several formulations side by side")
    p.add_argument("paths", nargs="*", metavar="PATH",
                   help="scenario files/directories (default: the bundled scenario)")
    p.add_argument("--formulation", default=None,
                   help="a formulation, or several separated by commas (timed side by side; "
                        "ratios to the first); FORMULATION+PROPOSAL picks a proposal model "
                        "for that entry, e.g. two_step+lane_graph,factorized+idm, and "
                        "FORMULATION@SOLVER its solver preset, e.g. "
                        "two_step,constrained_qp@clarabel,constrained_qp@active_set")
    p.add_argument("--solver")
    p.add_argument("--proposal", help="default: the run default (see mps-opt simulate)")
    p.add_argument("--rollouts", type=int, default=32)
    p.add_argument("--candidates", type=int, default=60)
    p.add_argument("--replan-every", type=int, default=10)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", action="store_true", help="one JSON object per scenario")
    p.set_defaults(func=run)


def run(args) -> int:
    from mps_opt.data.loading import BUNDLED_SCENARIO, iter_scenarios, scenario_files
    from mps_opt.presets import parse_overrides
    from mps_opt.sim.config import resolve_run_config
    from mps_opt.sim.loop import Simulator
    from mps_opt.workers import cpu_seconds

    entries = [n.strip() for n in (args.formulation or "").split(",") if n.strip()] or [""]
    sims = []
    for entry in entries:
        entry, _, solver = entry.partition("@")
        name, _, proposal = entry.partition("+")
        solver = solver or (args.solver if len(entries) == 1 else None)
        config = resolve_run_config(
            formulation=name or None, solver=solver or None,
            proposal=proposal or args.proposal,
            sim={"rollouts": args.rollouts, "candidates": args.candidates,
                 "replan_every": args.replan_every},
            overrides=parse_overrides(args.overrides))
        sims.append((config, Simulator(config)))
    names = [f"{c.formulation['name']}+{c.proposal.name}@{c.solver['name']}" for c, _ in sims]
    rows = []
    for f in scenario_files(args.paths or [str(BUNDLED_SCENARIO)]):
        for scenario in iter_scenarios(f):
            first = None
            rows_before = len(rows)
            for config, sim in sims:
                t0, c0 = time.perf_counter(), cpu_seconds()
                _, stats = sim.run(scenario)
                seconds = time.perf_counter() - t0
                first = seconds if first is None else first
                row = {"scenario_id": scenario.scenario_id, "agents": stats.num_agents,
                       "seconds": round(seconds, 3),
                       "cpu_seconds": round(cpu_seconds() - c0, 3),
                       "proposal_seconds": round(stats.seconds["proposal"], 3),
                       "refine_seconds": round(stats.seconds["refine"], 3),
                       "score_seconds": round(stats.seconds.get("refine.score", 0.0), 3),
                       "ratio": round(seconds / first, 3) if first else None,
                       "formulation": config.formulation["name"], "solver": config.solver["name"],
                       "proposal": config.proposal.name,
                       "rollouts": config.sim.rollouts, "candidates": config.sim.candidates,
                       "fallbacks": stats.fallbacks, "errors": len(stats.errors)}
                rows.append(row)
                if stats.errors:
                    # a replan whose formulation raised kept its anchors: that run's time
                    # is not the time of a full run (and is often less)
                    print(f"warning: {names[len(rows) - 1 - rows_before]} on "
                          f"{scenario.scenario_id}: {len(stats.errors)} replan(s) failed and "
                          f"kept their anchors; first: {stats.errors[0]}", file=sys.stderr,
                          flush=True)
                if args.json:
                    print(json.dumps(row), flush=True)
    if not args.json:
        from rich.console import Console
        from rich.table import Table

        config = sims[0][0]
        table = Table(title=f"mps-opt bench simulate: {', '.join(names)}, "
                            f"K={config.sim.rollouts} J={config.sim.candidates} "
                            f"R={config.sim.replan_every}")
        for col in ("scenario", "agents", "formulation", "seconds", "cpu s", "proposal s",
                    "refine s", "score s", f"x {names[0]}"):
            table.add_column(col, justify="right")
        for r in sorted(rows, key=lambda r: r["agents"]):
            table.add_row(r["scenario_id"], str(r["agents"]),
                          f"{r['formulation']}+{r['proposal']}@{r['solver']}",
                          f"{r['seconds']:.2f}", f"{r['cpu_seconds']:.2f}",
                          f"{r['proposal_seconds']:.2f}", f"{r['refine_seconds']:.2f}",
                          f"{r['score_seconds']:.2f}", f"{r['ratio']:.2f}")
        Console().print(table)
    return 0

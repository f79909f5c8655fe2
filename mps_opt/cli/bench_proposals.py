"""``mps-opt bench proposals [--json] [PATH ...] [--samples 60]``: open-loop proposal scores.

For every scenario (default: the bundled one plus the real TFRecords in
``$MPS_OPT_SHARED/data/womd/tfrecord`` when that variable is set; duplicates by scenario id are scored once) and every proposal model: one
``propose`` call from "now" over 8 s (80 steps), scored by
:func:`mps_opt.proposals.evaluation.open_loop_metrics`: minADE / minFDE (m) over the J
samples per evaluated agent (SDC + tracks_to_predict; valid logged steps only), the
fraction of vehicle anchor points off the road edges (point on the off-road side of its
nearest road-edge segment), and the wall time of the call (after one untimed warm-up). ``--json`` prints one object
per proposal and scenario (keys proposal, scenario_id, min_ade, min_fde,
offroad_fraction, seconds, cpu_seconds, num_agents).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

DEFAULT_PROPOSALS = ("constant_velocity", "lane_graph", "idm", "learned")


def shared_tfrecord_dir() -> Path | None:
    env = os.environ.get("MPS_OPT_SHARED")
    if not env:
        return None
    d = Path(env) / "data" / "womd" / "tfrecord"
    return d if d.is_dir() else None


def default_paths() -> list[Path]:
    from mps_opt.data.loading import BUNDLED_SCENARIO

    paths = [BUNDLED_SCENARIO]
    d = shared_tfrecord_dir()
    if d is not None:
        paths.append(d)
    return paths


def register(subparsers) -> None:
    p = subparsers.add_parser("proposals", help="open-loop minADE / minFDE / off-road / time of proposal models")
    p.add_argument("paths", nargs="*", metavar="PATH", help="scenario files or directories")
    p.add_argument("--samples", type=int, default=60, help="J samples per call (default 60)")
    p.add_argument("--rollouts", type=int, default=1, help="K rollouts per call (default 1)")
    p.add_argument("--horizon", type=int, default=80, help="steps (default 80 = 8 s)")
    p.add_argument("--proposals", default=",".join(DEFAULT_PROPOSALS),
                   help="comma-separated names or package.module:Class (default: all built-ins)")
    p.add_argument("--agents", choices=("eval", "all"), default="eval",
                   help="score the evaluated agents (default) or every sim agent")
    p.add_argument("--checkpoint", default=None,
                   help="checkpoint of the learned model (default: the bundled demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.set_defaults(func=run)


def run(args) -> int:
    from mps_opt.data.loading import iter_scenarios, scenario_files
    from mps_opt.errors import BackendUnavailable
    from mps_opt.proposals import build_proposal
    from mps_opt.proposals.evaluation import open_loop_metrics

    files = scenario_files([Path(p) for p in args.paths] if args.paths else default_paths())
    scenarios, seen = [], set()
    for f in files:
        for sc in iter_scenarios(f):
            if sc.scenario_id not in seen:
                seen.add(sc.scenario_id)
                scenarios.append(sc)
    models = []
    for name in [n.strip() for n in args.proposals.split(",") if n.strip()]:
        try:
            opts = {"checkpoint": args.checkpoint} if name == "learned" and args.checkpoint else {}
            models.append(build_proposal(name, **opts))
        except BackendUnavailable as e:
            if args.paths or name != "learned":
                raise
            print(f"# skipping {name}: {e}")
    rows = []
    for sc in scenarios:
        for m in models:
            r = open_loop_metrics(m, sc, num_samples=args.samples, horizon=args.horizon,
                                  num_rollouts=args.rollouts, seed=args.seed, agents=args.agents)
            rows.append(r)
            if args.json:
                print(json.dumps(r), flush=True)
    if not args.json:
        head = f"{'proposal':<20} {'scenario':<18} {'agents':>6} {'minADE':>8} {'minFDE':>8} {'offroad':>8} {'seconds':>8} {'cpu_s':>8}"
        print(head)
        print("-" * len(head))
        for r in rows:
            print(f"{r['proposal']:<20} {r['scenario_id']:<18} {r['num_agents']:>6} {r['min_ade']:>8.3f} "
                  f"{r['min_fde']:>8.3f} {r['offroad_fraction']:>8.4f} {r['seconds']:>8.3f} {r['cpu_seconds']:>8.3f}")
    return 0

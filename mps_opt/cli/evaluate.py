"""``mps-opt evaluate PATH --rollouts FILE [--metrics fast|official] [--config ...] [--json]``.

PATH: a scenario TFRecord (any record may match) or JSON. FILE: a ``ScenarioRollouts``
binproto, or a ``SimAgentsChallengeSubmission`` shard holding that scenario's rollouts.
The rollouts are validated against the scenario first (exit 2 with one line if wrong).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from mps_opt.errors import BackendUnavailable, InputError, RolloutsError

CONFIGS = ("2024", "2024_pip167", "2025")


def read_scenario_entries(path: Path) -> list[tuple]:
    """[(Scenario, scenario proto or None)] of one file; the proto is kept for TFRecords
    so the official code sees exactly the recorded scenario."""
    from mps_opt.data.loading import _is_json, _is_pickle, iter_scenarios

    if not path.exists():
        raise InputError(path, "no such file")
    if _is_json(path) or _is_pickle(path):
        return [(scenario, None) for scenario in iter_scenarios(path)]
    from mps_opt.data.womd import iter_scenario_protos, scenario_from_proto

    out = []
    for index, proto in enumerate(iter_scenario_protos(path)):
        try:
            out.append((scenario_from_proto(proto, source=str(path)), proto))
        except (ValueError, IndexError) as e:
            raise InputError(path, f"invalid Scenario: {e}", index) from None
    return out


def read_rollouts_protos(path: Path) -> list:
    """ScenarioRollouts protos of a rollouts binproto or of a submission shard."""
    from google.protobuf.message import DecodeError
    from waymo_open_dataset.protos import sim_agents_submission_pb2 as pb

    from mps_opt.rollouts import read_binproto_bytes

    data = read_binproto_bytes(path)
    sub = pb.SimAgentsChallengeSubmission()
    try:
        sub.ParseFromString(data)
        if sub.submission_type == sub.SIM_AGENTS_SUBMISSION and sub.scenario_rollouts:
            return list(sub.scenario_rollouts)
    except DecodeError:
        pass
    one = pb.ScenarioRollouts()
    try:
        one.ParseFromString(data)
    except DecodeError:
        raise InputError(path, "not a ScenarioRollouts or SimAgentsChallengeSubmission binproto") from None
    if not one.scenario_id or not one.joint_scenes:
        raise InputError(path, "not a ScenarioRollouts binproto (no scenario_id or joint scenes)")
    return [one]


def load_pair(scenario_path: Path, rollouts_path: Path):
    """(Scenario, scenario proto or None, Rollouts, ScenarioRollouts proto), matched by
    scenario id and validated against the challenge spec."""
    from mps_opt.rollouts import rollouts_from_proto, validate_rollouts

    scenarios = read_scenario_entries(scenario_path)
    protos = read_rollouts_protos(rollouts_path)
    by_id = {s.scenario_id: (s, p) for s, p in scenarios}
    matches = [r for r in protos if r.scenario_id in by_id]
    if not matches:
        raise RolloutsError(
            f"{rollouts_path}: rollouts are of scenario(s) {sorted({r.scenario_id for r in protos})[:3]}, "
            f"but {scenario_path} holds {sorted(by_id)[:3]}")
    if len(matches) > 1:
        raise RolloutsError(f"{rollouts_path}: {len(matches)} rollout sets match {scenario_path}; "
                            "evaluate one scenario at a time")
    r_proto = matches[0]
    scenario, s_proto = by_id[r_proto.scenario_id]
    try:
        rollouts = rollouts_from_proto(r_proto, source=str(rollouts_path))
        validate_rollouts(rollouts, scenario)
    except RolloutsError as e:
        msg = str(e).removeprefix(f"{rollouts_path}: ")
        raise RolloutsError(f"{rollouts_path}: {msg}") from None
    return scenario, s_proto, rollouts, r_proto


def _fast(scenario, rollouts, config: str) -> dict:
    try:
        from mps_opt.metrics import compute_metrics
    except ImportError as e:
        raise BackendUnavailable(f"fast metrics are not available ({e}); use --metrics official") from None
    result = compute_metrics(scenario, rollouts, config)
    if hasattr(result, "as_dict"):
        result = result.as_dict()
    elif not isinstance(result, dict):
        import dataclasses

        result = dataclasses.asdict(result)
    return dict(result)


def _run(args) -> int:
    scenario, s_proto, rollouts, r_proto = load_pair(args.path, args.rollouts)
    if args.metrics == "official":
        from mps_opt.official import evaluate_official

        values = evaluate_official(s_proto if s_proto is not None else scenario, r_proto, args.config)
    else:
        values = _fast(scenario, rollouts, args.config)
    if getattr(args, "collisions", False):
        from mps_opt.metrics.collisions import collision_report

        report = collision_report(scenario, rollouts)
        report.pop("scenario_id")
        if args.json:
            values = {**values, "collisions": report}
        else:
            _print_collisions(report)
    if args.json:
        print(json.dumps({"scenario_id": scenario.scenario_id, "metrics": args.metrics,
                          "config": args.config, **values}))
    else:
        print(f"scenario {scenario.scenario_id}  metrics {args.metrics}  config {args.config}")
        for k, v in values.items():
            text = f"{v:.6f}" if isinstance(v, float) and math.isfinite(v) else str(v)
            print(f"  {k:45s} {text}")
    return 0


def _print_collisions(report: dict) -> None:
    rows = [(r["rollout"], p) for r in report["rollouts"] for p in r["pairs"]]
    print(f"collisions: {len(rows)} (rollout, agent, other) pairs in "
          f"{sum(1 for r in report['rollouts'] if r['pairs'])} of {len(report['rollouts'])} "
          f"rollouts; {report['rollouts_with_new_collision']} rollouts with a pair the log "
          "does not have")
    for p in report["log"]:
        print(f"  log      agent {p['agent']} x {p['other']}  steps {p['steps']}")
    for k, p in rows:
        tag = "" if not p["in_log"] else "  (also in the log)"
        print(f"  rollout {k:2d} agent {p['agent']} x {p['other']}  steps {p['steps']}{tag}")


def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="WOSAC metrics of a scenario's rollouts")
    p.add_argument("path", type=Path, help="scenario .tfrecord or .json")
    p.add_argument("--rollouts", type=Path, required=True,
                   help="ScenarioRollouts binproto (or a submission shard)")
    p.add_argument("--metrics", choices=("fast", "official"), default="fast",
                   help="fast: our implementation; official: the waymo-open-dataset code "
                        "(2-3 min per scenario)")
    p.add_argument("--config", choices=CONFIGS, default="2024",
                   help="2024: leaderboard metric (pip 1.6.4 code); 2024_pip167; 2025")
    p.add_argument("--collisions", action="store_true",
                   help="also list, per rollout, which agent pairs collide and at which "
                        "future steps (and whether the log has the same pair)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_run)

"""``mps-opt bench metrics [--json] [PATH ...] [--config ...]``: fast vs official metrics.

Per scenario (and rollout set) and config: the official seconds, the fast seconds (median
of ``--repeat`` calls of :func:`mps_opt.metrics.compute_metrics`), their ratio, and the
largest absolute difference over all metric fields.

Cases:
- PATH a ``ScenarioRollouts`` binproto: those rollouts; the scenario is found by id among
  ``--scenario`` files, the bundled scenario and the shared TFRecords.
- PATH a scenario file or directory: synthetic rollouts (logged future plus random drift,
  :func:`mps_opt.metrics.synthetic.log_drift_rollouts`, seed ``--seed``).
- ``--official-seconds-from REF`` (reference JSONs, or directories of them, as
  the official package wrote them): the rollouts stored next to each JSON, with the official values
  and ``_seconds`` read from it instead of re-running the official code.
Default (no PATH, no ``--official-seconds-from``): the bundled scenario plus the shared
TFRecords with synthetic rollouts. Other cases run the official code (minutes per case)
unless ``--no-official``. ``--json``: one object per line (keys scenario_id, config,
official_seconds, fast_seconds, ratio, max_abs_diff, plus fast_cpu_seconds (process CPU
time, robust to a loaded machine), source, num_agents, num_eval_agents).
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

from mps_opt.cli.bench_proposals import shared_tfrecord_dir


def register(subparsers) -> None:
    p = subparsers.add_parser("metrics", help="fast vs official WOSAC metrics: seconds and differences")
    p.add_argument("paths", nargs="*", metavar="PATH",
                   help="rollout binprotos, or scenario files / directories (synthetic rollouts)")
    p.add_argument("--config", action="append", default=None,
                   help="2024, 2024_pip167 or 2025 (repeatable; default: all three)")
    p.add_argument("--official-seconds-from", action="append", default=[], metavar="REF",
                   help="reference JSON (or directory of them): take its official values "
                        "and _seconds, score the rollouts stored next to it")
    p.add_argument("--scenario", action="append", default=[], metavar="FILE",
                   help="scenario files to look rollout scenario ids up in")
    p.add_argument("--no-official", action="store_true",
                   help="do not run the official code (fast seconds only)")
    p.add_argument("--repeat", type=int, default=3, help="fast calls per case (default 3)")
    p.add_argument("--seed", type=int, default=0, help="seed of synthetic rollouts")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.set_defaults(func=run)


def _reference_jsons(refs) -> list[Path]:
    out = []
    for r in refs:
        r = Path(r)
        out += sorted(r.glob("*.json")) if r.is_dir() else [r]
    return out


class _Scenarios:
    """Scenario lookup by id over the given files plus the bundled and shared ones."""

    def __init__(self, extra):
        from mps_opt.data.loading import BUNDLED_SCENARIO

        self.paths = [Path(p) for p in extra] + [BUNDLED_SCENARIO]
        d = shared_tfrecord_dir()
        if d is not None:
            self.paths.append(d)
        self._by_id = None

    def get(self, scenario_id: str):
        from mps_opt.data.loading import iter_scenarios, scenario_files
        from mps_opt.errors import InputError

        if self._by_id is None:
            self._by_id = {}
            for f in scenario_files(self.paths):
                for s in iter_scenarios(f):
                    self._by_id.setdefault(s.scenario_id, s)
        if scenario_id not in self._by_id:
            raise InputError(scenario_id, "scenario not found; pass its file with --scenario")
        return self._by_id[scenario_id]


def _cases(args):
    """(label, scenario, rollouts, official values per config or None)."""
    from mps_opt.data.loading import iter_scenarios, scenario_files
    from mps_opt.errors import InputError
    from mps_opt.metrics import synthetic
    from mps_opt.rollouts import read_rollouts

    lookup = _Scenarios(args.scenario)
    for ref in _reference_jsons(args.official_seconds_from):
        try:
            data = json.loads(Path(ref).read_text())
        except (OSError, ValueError) as e:
            raise InputError(ref, f"not a reference JSON ({e})") from None
        if "configs" not in data or "scenario_id" not in data:
            raise InputError(ref, "reference JSON without 'configs' / 'scenario_id'")
        rollouts = read_rollouts(Path(ref).with_name(Path(ref).stem + ".rollouts.binproto"))
        yield str(ref), lookup.get(data["scenario_id"]), rollouts, data["configs"]
    paths = list(args.paths)
    if not paths and not args.official_seconds_from:
        from mps_opt.data.loading import BUNDLED_SCENARIO

        paths = [BUNDLED_SCENARIO] + ([shared_tfrecord_dir()] if shared_tfrecord_dir() else [])
    seen = set()
    for p in map(Path, paths):
        if p.suffix == ".binproto":
            r = read_rollouts(p)
            yield str(p), lookup.get(r.scenario_id), r, None
            continue
        for f in scenario_files([p]):
            for s in iter_scenarios(f):
                if s.scenario_id in seen:
                    continue
                seen.add(s.scenario_id)
                yield (f"{f} (synthetic)", s, synthetic.log_drift_rollouts(s, seed=args.seed),
                       None)


def run(args) -> int:
    from mps_opt.data.agents import eval_agent_ids
    from mps_opt.metrics import CONFIGS, compute_metrics

    configs = args.config or list(CONFIGS)
    rows = []
    for label, scenario, rollouts, official in _cases(args):
        for cfg in configs:
            times, cpu, got = [], [], None
            for _ in range(max(1, args.repeat)):
                t0, c0 = time.perf_counter(), time.process_time()
                got = compute_metrics(scenario, rollouts, cfg)
                times.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
            fast = statistics.median(times)
            want, off_s = None, None
            if official is not None and cfg in official:
                want = official[cfg]
                off_s = want.get("_seconds")
            elif official is None and not args.no_official:
                from mps_opt.errors import BackendUnavailable
                from mps_opt.official import evaluate_official

                try:
                    want = evaluate_official(scenario, rollouts, cfg)
                    off_s = want.get("_seconds")
                except BackendUnavailable as e:  # e.g. no pip 1.6.4 side install for 2024
                    print(f"mps-opt bench metrics: {cfg}: official skipped: {e}",
                          file=sys.stderr)
            diff = None
            if want is not None:
                keys = [k for k in got if k in want]
                diff = max(abs(float(got[k]) - float(want[k])) for k in keys)
            row = dict(scenario_id=scenario.scenario_id, config=cfg,
                       official_seconds=off_s, fast_seconds=fast,
                       ratio=(off_s / fast) if off_s else None, max_abs_diff=diff,
                       fast_cpu_seconds=statistics.median(cpu), source=label, num_agents=int(rollouts.num_agents),
                       num_eval_agents=len(eval_agent_ids(scenario)))
            rows.append(row)
            if args.json:
                print(json.dumps(row), flush=True)
    if not args.json:
        _table(rows)
    return 0


def _table(rows) -> None:
    fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    head = (f"{'scenario':18s} {'config':12s} {'agents':>6s} {'official s':>10s} "
            f"{'fast s':>8s} {'cpu s':>6s} {'ratio':>8s} {'max |diff|':>10s}  source")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['scenario_id']:18s} {r['config']:12s} "
              f"{r['num_agents']:>3d}/{r['num_eval_agents']:<2d} "
              f"{fmt(r['official_seconds'], '10.1f')} {fmt(r['fast_seconds'], '8.3f')} "
              f"{fmt(r['fast_cpu_seconds'], '6.3f')} "
              f"{fmt(r['ratio'], '8.0f')} {fmt(r['max_abs_diff'], '10.2e')}  {r['source']}")

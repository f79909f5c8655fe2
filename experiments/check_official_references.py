"""Check the official oracle against every reference in $MPS_OPT_SHARED/reference (default: a folder shared/ beside the repository).

Runs mps_opt.official.evaluate_official for each reference JSON and each config in it and
compares every field to 1e-5. Takes 2-3 minutes per (reference, config): 15 calls in all.

    .venv/bin/python experiments/check_official_references.py [--only s1_official_cv] \
        [--configs 2024 2025] [--out runs/official_check.json]

Exit code 0 when every value matches, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from mps_opt.data.womd import iter_scenario_protos
from mps_opt.official import evaluate_official

ROOT = Path(__file__).resolve().parents[1]
TOL = 1e-5


def shared_dir() -> Path:
    env = os.environ.get("MPS_OPT_SHARED")
    return Path(env) if env else ROOT / ".." / "shared"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="*", help="reference names (default: all)")
    p.add_argument("--configs", nargs="*", help="configs (default: all in each file)")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "official_check.json")
    args = p.parse_args()
    shared = shared_dir()
    refs = sorted((shared / "reference").glob("*.json"))
    if args.only:
        refs = [r for r in refs if r.stem in args.only]
    results, ok = [], True
    for ref_path in refs:
        ref = json.loads(ref_path.read_text())
        scenario = next(iter_scenario_protos(shared / "data" / "womd" / "tfrecord"
                                             / f"{ref['scenario_id']}.tfrecord"))
        from waymo_open_dataset.protos import sim_agents_submission_pb2

        rollouts = sim_agents_submission_pb2.ScenarioRollouts.FromString(
            ref_path.with_suffix(".rollouts.binproto").read_bytes())
        for config, expected in ref["configs"].items():
            if args.configs and config not in args.configs:
                continue
            start = time.perf_counter()
            got = evaluate_official(scenario, rollouts, config)
            keys = sorted(k for k in expected if not k.startswith("_"))
            diffs = {k: abs(got.get(k, float("nan")) - expected[k]) for k in keys}
            worst = max(diffs, key=lambda k: diffs[k] if diffs[k] == diffs[k] else 1e9)
            extra = sorted(set(k for k in got if not k.startswith("_")) - set(keys))
            match = (all(d <= TOL for d in diffs.values()) and not extra
                     and got["_package"] == expected["_package"])
            ok &= match
            row = dict(reference=ref_path.stem, config=config, package=got["_package"],
                       max_abs_diff=diffs[worst], worst_field=worst, extra_fields=extra,
                       match=match, seconds=time.perf_counter() - start)
            results.append(row)
            print(f"{ref_path.stem:16s} {config:12s} pkg {got['_package']:6s} "
                  f"max|diff| {diffs[worst]:.2e} ({worst}) {'OK' if match else 'MISMATCH'} "
                  f"{row['seconds']:.0f}s", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print(f"{sum(r['match'] for r in results)}/{len(results)} match to {TOL}; wrote {args.out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

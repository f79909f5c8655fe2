"""Metrics of a sweep per split: the tuning and held-out scenes of
``experiments/interaction_split.yaml``, each cell's mean and its paired difference from a
reference cell (mean ± SE over the split's scenes, and on how many scenes it is higher).

    .venv/bin/python experiments/split_report.py runs/interaction/per_scenario.csv [MORE.csv] \
        [--split experiments/interaction_split.yaml] [--against two_step-lane_graph]

Several CSVs (sweeps run into different directories) are read as one table.

Prints Markdown.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import yaml

METRICS = (("metametric", "meta"), ("collision_indication_likelihood", "collision"),
           ("offroad_indication_likelihood", "offroad"),
           ("distance_to_nearest_object_likelihood", "dist obj"),
           ("time_to_collision_likelihood", "TTC"), ("linear_speed_likelihood", "lin speed"),
           ("min_average_displacement_error", "minADE"), ("seconds", "s/scene"))


def _fail(msg: str):
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def _mean_se(xs):
    n = len(xs)
    m = sum(xs) / n
    se = math.sqrt(sum((x - m) ** 2 for x in xs) / (n - 1) / n) if n > 1 else float("nan")
    return m, se


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("csv", nargs="+")
    p.add_argument("--split", default=str(Path(__file__).with_name("interaction_split.yaml")))
    p.add_argument("--against", default="two_step-lane_graph")
    a = p.parse_args()
    try:
        rows = [r for path in a.csv for r in csv.DictReader(open(path, newline=""))]
        split = yaml.safe_load(open(a.split))
    except (OSError, yaml.YAMLError) as e:
        _fail(f"{e}")
    cells = list(dict.fromkeys(r["cell"] for r in rows))
    if a.against not in cells:
        _fail(f"{', '.join(a.csv)}: no cell {a.against!r}; cells: {', '.join(cells)}")
    val = {(r["cell"], r["scenario_id"]): r for r in rows}
    for part in ("held_out", "tuning"):
        ids = [s for s in split[part] if any((c, s) in val for c in cells)]
        print(f"\n### {part.replace('_', '-')} scenes ({len(ids)} of {len(split[part])})\n")
        print("| cell | n | " + " | ".join(h for _, h in METRICS) + f" | Δ meta vs {a.against} |"
              " Δ collision | higher meta |")
        print("|---" * (len(METRICS) + 5) + "|")
        for c in cells:
            have = [s for s in ids if (c, s) in val]
            if not have:
                continue
            means = []
            for k, _ in METRICS:
                m, _se = _mean_se([float(val[(c, s)][k]) for s in have])
                means.append(f"{m:.4f}" if k != "seconds" else f"{m:.1f}")
            both = [s for s in have if (a.against, s) in val]
            d = {}
            for k in ("metametric", "collision_indication_likelihood"):
                diffs = [float(val[(c, s)][k]) - float(val[(a.against, s)][k]) for s in both]
                d[k] = _mean_se(diffs) if diffs else (float("nan"), float("nan"))
            higher = sum(float(val[(c, s)]["metametric"]) > float(val[(a.against, s)]["metametric"])
                         for s in both)
            print(f"| {c} | {len(have)} | " + " | ".join(means)
                  + f" | {d['metametric'][0]:+.4f} ± {d['metametric'][1]:.4f}"
                  + f" | {d['collision_indication_likelihood'][0]:+.4f} ± "
                    f"{d['collision_indication_likelihood'][1]:.4f} | {higher}/{len(both)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

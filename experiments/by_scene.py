"""Per-scene view of a sweep: a metric of every cell on every scenario, and its mean over
scene-size groups (sim agents), from the sweep's ``per_scenario.csv``.

    .venv/bin/python experiments/by_scene.py runs/ablation/per_scenario.csv \
        [--metric metametric] [--bins 20]   # groups: < 20 sim agents, >= 20
        [--against CELL]                    # + paired differences against CELL

Prints Markdown (scenarios sorted by agent count, columns = cells).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections import defaultdict

from mps_opt.experiments.tables import summarize


def _fail(msg: str):
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("csv")
    p.add_argument("--metric", default="metametric")
    p.add_argument("--bins", type=int, nargs="*", default=[20],
                   help="agent-count edges of the scene-size groups")
    p.add_argument("--against", metavar="CELL",
                   help="also print every cell's paired difference from CELL (mean ± SE "
                        "over the scenarios both have)")
    a = p.parse_args()
    try:
        with open(a.csv, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        _fail(f"{a.csv}: {e.strerror}")
    if not rows:
        _fail(f"{a.csv}: no rows")
    if a.metric not in rows[0]:
        _fail(f"{a.csv}: no column {a.metric!r}")
    cells = list(dict.fromkeys(r["cell"] for r in rows))
    value = {(r["cell"], r["scenario_id"]): float(r[a.metric]) if r[a.metric] else math.nan
             for r in rows}
    agents = {r["scenario_id"]: int(r["num_agents"]) for r in rows if r["num_agents"]}
    scenes = sorted(agents, key=lambda s: (agents[s], s))
    print(f"{a.metric} per scenario (columns: cells)\n")
    print("| scenario | agents | " + " | ".join(cells) + " |")
    print("|---|---|" + "---|" * len(cells))
    for s in scenes:
        vals = [value.get((c, s), math.nan) for c in cells]
        print(f"| {s} | {agents[s]} | " + " | ".join(
            "-" if math.isnan(v) else f"{v:.4f}" for v in vals) + " |")
    edges = [0, *sorted(a.bins), 10 ** 9]
    groups = defaultdict(list)
    for s in scenes:
        for lo, hi in zip(edges[:-1], edges[1:]):
            if lo <= agents[s] < hi:
                groups[(lo, hi)].append(s)
    print(f"\nmean {a.metric} by scene size\n")
    print("| sim agents | scenes | " + " | ".join(cells) + " |")
    print("|---|---|" + "---|" * len(cells))
    for (lo, hi), ss in groups.items():
        means = []
        for c in cells:
            v = [value[(c, s)] for s in ss if (c, s) in value and not math.isnan(value[(c, s)])]
            means.append(f"{sum(v) / len(v):.4f}" if len(v) == len(ss) else
                         (f"{sum(v) / len(v):.4f} (n={len(v)})" if v else "-"))
        label = f">= {lo}" if hi == 10 ** 9 else f"{lo}-{hi - 1}"
        print(f"| {label} | {len(ss)} | " + " | ".join(means) + " |")
    if a.against:
        if a.against not in cells:
            _fail(f"{a.csv}: no cell {a.against!r}; cells: {', '.join(cells)}")
        print(f"\npaired difference of {a.metric} against {a.against} (mean ± SE over "
              f"scenarios)\n")
        print("| cell | n | mean diff ± SE | scenarios higher / lower |")
        print("|---|---|---|---|")
        for c in cells:
            if c == a.against:
                continue
            d = [value[(c, s)] - value[(a.against, s)] for s in scenes
                 if (c, s) in value and (a.against, s) in value]
            d = [x for x in d if not math.isnan(x)]
            if not d:
                continue
            st = summarize(d)  # the sweep tables' mean and standard error
            print(f"| {c} | {len(d)} | {st.mean:+.4f} ± {st.se:.4f} | "
                  f"{sum(x > 0 for x in d)} / {sum(x < 0 for x in d)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

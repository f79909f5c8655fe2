"""Results tables of a sweep: one row per cell (method rows, metric columns), laid out
like the MPS paper's ablation, with the spread over scenarios and the change against the
no-refinement row of the same proposal model.

Every statistic is over scenarios (the unit the challenge averages over): the mean, its
standard error (sample std / sqrt(n)), and a percentile bootstrap 95% interval of the mean
with a fixed seed, so the same per-scenario numbers always give the same table.
"""

from __future__ import annotations

import csv
import math
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

BOOTSTRAP_SAMPLES = 2000
BOOTSTRAP_SEED = 0

# Table columns in the order of the official SimAgentMetrics (those present are shown).
METRICS = (
    "metametric",
    "linear_speed_likelihood", "linear_acceleration_likelihood",
    "angular_speed_likelihood", "angular_acceleration_likelihood",
    "distance_to_nearest_object_likelihood", "collision_indication_likelihood",
    "time_to_collision_likelihood", "distance_to_road_edge_likelihood",
    "offroad_indication_likelihood", "traffic_light_violation_likelihood",
    "min_average_displacement_error", "simulated_collision_rate", "simulated_offroad_rate",
    "simulated_traffic_light_violation_rate",
)
SHORT = {
    "metametric": "meta", "linear_speed_likelihood": "lin speed",
    "linear_acceleration_likelihood": "lin accel", "angular_speed_likelihood": "ang speed",
    "angular_acceleration_likelihood": "ang accel",
    "distance_to_nearest_object_likelihood": "dist obj",
    "collision_indication_likelihood": "collision", "time_to_collision_likelihood": "TTC",
    "distance_to_road_edge_likelihood": "dist edge",
    "offroad_indication_likelihood": "offroad",
    "traffic_light_violation_likelihood": "traffic light",
    "min_average_displacement_error": "minADE", "simulated_collision_rate": "coll rate",
    "simulated_offroad_rate": "offroad rate",
    "simulated_traffic_light_violation_rate": "TL viol rate", "seconds_per_scenario": "s/scen",
}
DELTA_METRICS = ("metametric", "collision_indication_likelihood",
                 "offroad_indication_likelihood")
BASELINE_FORMULATION = "no_refinement"


@dataclass(frozen=True)
class Stat:
    """Mean over n scenarios with its standard error and bootstrap 95% interval (NaN
    values are left out; se is NaN for n < 2)."""

    mean: float
    se: float
    lo: float
    hi: float
    n: int


def summarize(values: Sequence[float], samples: int = BOOTSTRAP_SAMPLES,
              seed: int = BOOTSTRAP_SEED) -> Stat:
    """Mean, standard error and percentile-bootstrap 95% interval of ``values``.

    The bootstrap resamples the n finite values with replacement ``samples`` times from a
    generator seeded with ``seed`` (fresh per call, so the result depends only on the
    values and their order)."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    n = x.size
    if n == 0:
        return Stat(math.nan, math.nan, math.nan, math.nan, 0)
    mean = float(x.mean())
    se = float(x.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
    idx = np.random.default_rng(seed).integers(0, n, size=(samples, n))
    boot = x[idx].mean(axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return Stat(mean, se, float(lo), float(hi), n)


@dataclass(frozen=True)
class Row:
    """One cell of the table.

    stats: metric name (and "seconds_per_scenario") -> Stat over scenarios.
    delta: metric -> Stat of the paired per-scenario difference (this cell minus its
      no-refinement baseline, over the scenarios both have); empty without a baseline.
    """

    cell: str
    formulation: str
    solver: str
    proposal: str
    num_scenarios: int
    failed: int
    stats: dict[str, Stat]
    status_counts: dict[str, int]
    fallbacks: int
    baseline: str | None
    delta: dict[str, Stat]


@dataclass(frozen=True)
class Table:
    rows: tuple[Row, ...]
    metrics: tuple[str, ...]  # the metric columns present in every row


def _baseline_for(result, results) -> object | None:
    if result.formulation == BASELINE_FORMULATION:
        return None
    same = [r for r in results if r.formulation == BASELINE_FORMULATION
            and r.proposal == result.proposal]
    keyed = [r for r in same if _extra(r.cell.overrides) == _extra(result.cell.overrides)]
    return (keyed or same or [None])[0]


def _extra(overrides: dict) -> dict:
    """The overrides that define the setting (not formulation/solver tuning)."""
    return {k: v for k, v in overrides.items() if k.split(".")[0] not in ("formulation", "solver")}


def build_table(results) -> Table:
    """Rows from :class:`~mps_opt.experiments.sweep.CellResult` objects (in their order)."""
    present = [m for m in METRICS
               if results and all(all(m in d for d in r.metrics.values()) for r in results
                                  if r.metrics)]
    rows = []
    for r in results:
        sids = list(r.metrics)
        stats = {m: summarize([r.metrics[s][m] for s in sids]) for m in present}
        stats["seconds_per_scenario"] = summarize(
            [r.stats[s]["seconds"].get("total", math.nan) for s in sids if s in r.stats])
        statuses: Counter = Counter()
        fallbacks = 0
        for s in sids:
            st = r.stats.get(s) or {}
            statuses.update(st.get("status_counts", {}))
            fallbacks += int(st.get("fallbacks", 0))
        base = _baseline_for(r, results)
        delta = {}
        if base is not None:
            common = [s for s in sids if s in base.metrics]
            for m in DELTA_METRICS:
                if m in present:
                    delta[m] = summarize([r.metrics[s][m] - base.metrics[s][m] for s in common])
        rows.append(Row(r.cell.name, r.formulation, r.solver, r.proposal, len(sids),
                        len(r.failed), stats, dict(sorted(statuses.items())), fallbacks,
                        base.cell.name if base is not None else None, delta))
    return Table(tuple(rows), tuple(present))


def _num(v: float) -> str:
    return "" if v is None or not math.isfinite(v) else repr(float(v))


def write_csv(table: Table, path: str | os.PathLike) -> Path:
    """One line per cell: identity, then mean/se/ci_lo/ci_hi/n of every metric, the
    seconds per scenario, the deltas against the baseline, statuses and fallbacks."""
    path = Path(path)
    cols = ["cell", "formulation", "solver", "proposal", "num_scenarios", "failed"]
    for m in (*table.metrics, "seconds_per_scenario"):
        cols += [f"{m}_{s}" for s in ("mean", "se", "ci_lo", "ci_hi")]
    cols += ["baseline"] + [f"delta_{m}_{s}" for m in DELTA_METRICS if m in table.metrics
                            for s in ("mean", "se")]
    cols += ["status_counts", "fallbacks"]
    lines = []
    for r in table.rows:
        rec = {"cell": r.cell, "formulation": r.formulation, "solver": r.solver,
               "proposal": r.proposal, "num_scenarios": r.num_scenarios, "failed": r.failed,
               "baseline": r.baseline or "", "fallbacks": r.fallbacks,
               "status_counts": ";".join(f"{k}:{v}" for k, v in r.status_counts.items())}
        for m, st in r.stats.items():
            rec.update({f"{m}_mean": _num(st.mean), f"{m}_se": _num(st.se),
                        f"{m}_ci_lo": _num(st.lo), f"{m}_ci_hi": _num(st.hi)})
        for m, st in r.delta.items():
            rec.update({f"delta_{m}_mean": _num(st.mean), f"delta_{m}_se": _num(st.se)})
        lines.append(rec)
    return _write_rows(path, cols, lines)


def _write_rows(path: Path, cols: list[str], records) -> Path:
    """CSV of ``records`` (dicts; missing columns empty), written atomically."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for rec in records:
            w.writerow({c: rec.get(c, "") for c in cols})
    os.replace(tmp, path)
    return path


def write_per_scenario_csv(results, path: str | os.PathLike) -> Path:
    """One line per (cell, scenario): the cell's identity, the scenario id and agent
    count, every metric and the wall time; for paired comparisons of cells beyond the
    mean (the table's rows are means over these lines)."""
    path = Path(path)
    metrics = [m for m in METRICS if any(m in d for r in results for d in r.metrics.values())]
    cols = ["cell", "formulation", "solver", "proposal", "scenario_id", "num_agents",
            *metrics, "seconds", "fallbacks"]
    lines = []
    for r in results:
        for sid, values in r.metrics.items():
            st = r.stats.get(sid) or {}
            rec = {"cell": r.cell.name, "formulation": r.formulation, "solver": r.solver,
                   "proposal": r.proposal, "scenario_id": sid,
                   "num_agents": st.get("num_agents", ""),
                   "seconds": _num(st.get("seconds", {}).get("total", math.nan)),
                   "fallbacks": st.get("fallbacks", "")}
            rec.update({m: _num(values[m]) for m in metrics if m in values})
            lines.append(rec)
    return _write_rows(path, cols, lines)


def read_csv(path: str | os.PathLike) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _f(v: float, digits: int = 4) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _signed(v: float, digits: int = 4) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:+.{digits}f}"


def _method(r: Row) -> str:
    return r.formulation if r.formulation == BASELINE_FORMULATION else f"{r.formulation} / {r.solver}"


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def markdown(table: Table, title: str = "Sweep results") -> str:
    """Three tables: means per metric with the change of the meta-metric against the
    no-refinement row; spreads (SE, bootstrap 95% CI) of the headline metrics; solver
    statuses."""
    ms = table.metrics
    n_max = max((r.num_scenarios for r in table.rows), default=0)
    parts = [f"# {title}", "",
             f"Mean over scenarios (n = scenarios scored, up to {n_max}). Likelihoods: higher "
             f"is better; minADE (m) and rates: lower is better. Δ meta: paired change of the "
             f"meta-metric against the `{BASELINE_FORMULATION}` row with the same proposal "
             f"model (± its standard error). s/scen: measured wall time per scenario "
             f"(stats.json seconds.total); it varies between runs, the metrics do not.", ""]
    header = ["method", "proposal", "n", "meta ± SE", "Δ meta"] + [SHORT[m] for m in ms[1:]] + ["s/scen"]
    rows = []
    for r in table.rows:
        meta = r.stats.get("metametric")
        d = r.delta.get("metametric")
        cells = [_method(r), r.proposal, str(r.num_scenarios),
                 f"{_f(meta.mean)} ± {_f(meta.se)}" if meta else "-",
                 (f"{_signed(d.mean)} ± {_f(d.se)}" if d and d.n > 1 else _signed(d.mean) if d else "-")]
        cells += [_f(r.stats[m].mean, 3 if m == "min_average_displacement_error" else 4)
                  for m in ms[1:]]
        cells.append(_f(r.stats["seconds_per_scenario"].mean, 2))
        rows.append(cells)
    parts += [_md_table(header, rows), ""]

    head_metrics = [m for m in ("metametric", "collision_indication_likelihood",
                                "offroad_indication_likelihood",
                                "min_average_displacement_error") if m in ms]
    head_metrics.append("seconds_per_scenario")
    parts += ["## Spread over scenarios", "",
              f"Mean, standard error and percentile bootstrap 95% interval of the mean "
              f"({BOOTSTRAP_SAMPLES} resamples of the scenarios, seed {BOOTSTRAP_SEED}).", ""]
    header = ["method", "proposal"] + [f"{SHORT[m]} (SE) [95% CI]" for m in head_metrics]
    rows = []
    for r in table.rows:
        cells = [_method(r), r.proposal]
        for m in head_metrics:
            st = r.stats[m]
            dg = 2 if m == "seconds_per_scenario" else 4
            cells.append(f"{_f(st.mean, dg)} ({_f(st.se, dg)}) [{_f(st.lo, dg)}, {_f(st.hi, dg)}]")
        rows.append(cells)
    parts += [_md_table(header, rows), ""]

    parts += ["## Solver statuses", "",
              "Counts of per-solve statuses summed over scenarios; fallbacks: agents that fell "
              "back to a candidate's anchors or constant velocity after a failed refinement.", ""]
    header = ["cell", "method", "proposal", "scenarios", "failed", "statuses", "fallbacks",
              "Δ collision", "Δ offroad"]
    rows = []
    for r in table.rows:
        dc = r.delta.get("collision_indication_likelihood")
        do = r.delta.get("offroad_indication_likelihood")
        rows.append([r.cell, _method(r), r.proposal, str(r.num_scenarios), str(r.failed),
                     ", ".join(f"{k}: {v}" for k, v in r.status_counts.items()) or "-",
                     str(r.fallbacks), _signed(dc.mean) if dc else "-",
                     _signed(do.mean) if do else "-"])
    parts += [_md_table(header, rows), ""]
    return "\n".join(parts)


def write_markdown(table: Table, path: str | os.PathLike, title: str = "Sweep results") -> Path:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(markdown(table, title))
    os.replace(tmp, path)
    return path

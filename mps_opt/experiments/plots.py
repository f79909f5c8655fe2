"""Plots of a sweep (matplotlib, Agg backend, PNG):

- ``likelihoods.png``: component likelihoods per cell, grouped bars, one panel per
  proposal model;
- ``realism_vs_time.png``: meta-metric against wall time per scenario (log x), one point
  per formulation/solver cell with standard-error bars;
- ``collision_vs_time.png``: simulated collision rate against wall time per scenario.
"""

from __future__ import annotations

import os
from pathlib import Path

from mps_opt.experiments.tables import SHORT, Row, Table, build_table

COMPONENTS = (
    "linear_speed_likelihood", "linear_acceleration_likelihood", "angular_speed_likelihood",
    "angular_acceleration_likelihood", "distance_to_nearest_object_likelihood",
    "collision_indication_likelihood", "time_to_collision_likelihood",
    "distance_to_road_edge_likelihood", "offroad_indication_likelihood",
    "traffic_light_violation_likelihood",
)
_MARKERS = "osD^vP*Xhp<>"


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _label(r: Row) -> str:
    return r.formulation if r.formulation == "no_refinement" else f"{r.formulation}/{r.solver}"


def plot_likelihoods(table: Table, path: Path, title: str = "") -> Path:
    plt = _plt()
    import numpy as np

    comps = [m for m in COMPONENTS if m in table.metrics]
    proposals = list(dict.fromkeys(r.proposal for r in table.rows))
    fig, axes = plt.subplots(len(proposals), 1, figsize=(max(8, 1.1 * len(comps) + 3),
                                                         3.6 * len(proposals)),
                             squeeze=False)
    for ax, prop in zip(axes[:, 0], proposals):
        rows = [r for r in table.rows if r.proposal == prop]
        width = 0.8 / max(len(rows), 1)
        x = np.arange(len(comps))
        for i, r in enumerate(rows):
            means = [r.stats[m].mean for m in comps]
            errs = [0 if not np.isfinite(r.stats[m].se) else r.stats[m].se for m in comps]
            ax.bar(x + (i - (len(rows) - 1) / 2) * width, means, width, yerr=errs,
                   label=_label(r), capsize=2)
        ax.set_xticks(x, [SHORT[m] for m in comps], rotation=20)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("likelihood (higher is better)")
        ax.set_title(f"{title} - proposal: {prop}" if title else f"proposal: {prop}")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_vs_time(table: Table, metric: str, path: Path, ylabel: str, title: str = "") -> Path:
    plt = _plt()
    import numpy as np

    fig, ax = plt.subplots(figsize=(10, 5))
    proposals = list(dict.fromkeys(r.proposal for r in table.rows))
    methods = list(dict.fromkeys(_label(r) for r in table.rows))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for r in table.rows:
        t = r.stats["seconds_per_scenario"]
        y = r.stats[metric]
        if not (np.isfinite(t.mean) and np.isfinite(y.mean)) or t.mean <= 0:
            continue
        m = methods.index(_label(r))
        ax.errorbar(t.mean, y.mean,
                    xerr=None if not np.isfinite(t.se) else t.se,
                    yerr=None if not np.isfinite(y.se) else y.se,
                    fmt=_MARKERS[proposals.index(r.proposal) % len(_MARKERS)],
                    color=colors[m % len(colors)], capsize=3, markersize=7,
                    label=f"{_label(r)} ({r.proposal})")
    ax.set_xscale("log")
    ax.set_xlabel("wall time per scenario (s, log scale)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(results_or_table, out_dir: str | os.PathLike, title: str = "") -> list[Path]:
    """The three PNGs into ``out_dir`` (created); takes CellResults or a Table."""
    table = results_or_table if isinstance(results_or_table, Table) else build_table(results_or_table)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [plot_likelihoods(table, out / "likelihoods.png", title)]
    if "metametric" in table.metrics:
        paths.append(plot_vs_time(table, "metametric", out / "realism_vs_time.png",
                                  "realism meta-metric (higher is better)",
                                  f"{title}: realism vs time".strip(": ")))
    if "simulated_collision_rate" in table.metrics:
        paths.append(plot_vs_time(table, "simulated_collision_rate", out / "collision_vs_time.png",
                                  "simulated collision rate (lower is better)",
                                  f"{title}: collisions vs time".strip(": ")))
    return paths

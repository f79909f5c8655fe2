"""Sweeps over formulations, solvers and proposal models: grid YAML -> cells -> run_many
-> per-scenario WOSAC metrics -> results tables (CSV, Markdown) and plots.

    grid = load_grid("experiments/smoke.yaml")
    results = run_sweep(grid, "out/smoke")       # resumable; writes results.csv/md, plots/
"""

from mps_opt.experiments.grid import Cell, Grid, default_shared, load_grid, parse_grid
from mps_opt.experiments.sweep import CellResult, run_sweep, score_cell
from mps_opt.experiments.tables import Stat, Table, build_table, markdown, summarize

__all__ = ["Cell", "CellResult", "Grid", "Stat", "Table", "build_table", "default_shared",
           "load_grid", "markdown", "parse_grid", "run_sweep", "score_cell", "summarize"]

"""Running a grid: every cell through ``run_many``, then scoring with ``compute_metrics``.

Layout of the output directory::

    DIR/grid.yaml                       the grid as run (cells fully listed)
    DIR/<cell>/config.yaml, run.json    written by run_many
    DIR/<cell>/<sid>.rollouts.binproto  rollouts, <sid>.stats.json: per scenario
    DIR/<cell>/<sid>.metrics.<cfg>.json per-scenario metrics (cached, keyed by the
                                        rollouts file's sha256 and the metrics code's)
    DIR/results.csv, results.md, plots/ tables and plots (mps_opt.experiments.tables/plots)

Resumable: run_many skips scenarios with valid outputs and scoring reuses a metrics file
whose recorded rollouts hash matches. A cell directory holding outputs of another config
is an error before any cell runs (``--no-resume`` or another ``--out``). Results depend
only on the grid (seeds in it).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from mps_opt.errors import ConfigError
from mps_opt.experiments.grid import Cell, Grid
from mps_opt.sim.runner import config_changes  # noqa: F401  (part of this module's API)


@dataclass(frozen=True)
class CellResult:
    """One cell's outcome: its config identity, run summary and per-scenario metrics.

    metrics: scenario id -> metric dict (official field names); scenarios whose
      simulation failed are absent and listed in ``failed``.
    stats: scenario id -> the run's stats.json dict (seconds.total, status_counts, ...).
    """

    cell: Cell
    formulation: str
    solver: str
    proposal: str
    out_dir: Path
    metrics: dict[str, dict[str, float]]
    stats: dict[str, dict]
    failed: tuple[str, ...]
    simulated: int
    scored: int


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def metrics_fingerprint() -> str:
    """sha256 of the metrics package's source and config files: cached metrics made by
    other metrics code are recomputed, not reused."""
    import mps_opt.metrics as pkg

    root = Path(pkg.__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file() and p.suffix in (".py", ".yaml",
                                                                              ".textproto")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def metrics_path(cell_dir: Path, scenario_id: str, metrics_config: str) -> Path:
    return cell_dir / f"{scenario_id}.metrics.{metrics_config}.json"


class _ScenarioCache:
    """Scenarios loaded once per sweep (every cell scores the same ones)."""

    def __init__(self) -> None:
        self._by_job: dict[tuple[str, int], object] = {}

    def get(self, path: str, index: int):
        key = (path, index)
        if key not in self._by_job:
            from mps_opt.data.loading import load_scenario

            self._by_job[key] = load_scenario(path, index)
        return self._by_job[key]


def score_cell(cell_dir: Path, jobs, scenarios: _ScenarioCache, metrics_config: str,
               resume: bool = True) -> tuple[dict[str, dict], int]:
    """Metrics of every scenario with rollouts in ``cell_dir`` (cached as JSON).

    Returns (scenario id -> metrics, number newly computed)."""
    from mps_opt.metrics import compute_metrics
    from mps_opt.rollouts import read_rollouts
    from mps_opt.sim.runner import rollouts_path

    out: dict[str, dict] = {}
    computed = 0
    code = metrics_fingerprint()
    for job in jobs:
        scenario = scenarios.get(job.path, job.index)
        sid = scenario.scenario_id
        rpath = rollouts_path(cell_dir, sid)
        if not rpath.exists():
            continue
        digest = _sha256(rpath)
        mpath = metrics_path(cell_dir, sid, metrics_config)
        if resume and mpath.exists():
            try:
                cached = json.loads(mpath.read_text())
            except json.JSONDecodeError:
                cached = {}
            if (cached.get("rollouts_sha256") == digest and cached.get("config") == metrics_config
                    and cached.get("metrics_code") == code):
                out[sid] = cached["metrics"]
                continue
        metrics = compute_metrics(scenario, read_rollouts(rpath), config=metrics_config)
        record = {"scenario_id": sid, "config": metrics_config, "rollouts_sha256": digest,
                  "metrics_code": code,
                  "source": {"path": job.path, "index": job.index},
                  "metrics": {k: float(v) for k, v in metrics.items()}}
        _atomic_write(mpath, json.dumps(record, indent=1))
        out[sid] = record["metrics"]
        computed += 1
    return out, computed


def grid_to_dict(grid: Grid, scenario_paths: Iterable[Path], metrics_config: str) -> dict:
    return {
        "name": grid.name,
        "scenarios": [str(p) for p in scenario_paths],
        "metrics_config": metrics_config,
        "base": grid.base,
        "cells": [{"name": c.name, "formulation": c.formulation, "solver": c.solver,
                   "proposal": c.proposal, "set": dict(c.overrides)} for c in grid.cells],
    }


def run_sweep(grid: Grid, out_dir: str | os.PathLike, *, executor: str = "local",
              workers: int = 1, ray_address: str | None = None,
              scenarios: list[str | os.PathLike] | None = None,
              metrics_config: str | None = None, resume: bool = True,
              cells: list[str] | None = None, tables: bool = True, plots: bool = True,
              progress: bool = False,
              log: Callable[[str], None] | None = None) -> list[CellResult]:
    """Run (or resume) every cell of ``grid`` into ``out_dir/<cell>/``, score it, and
    write ``results.csv``, ``per_scenario.csv``, ``results.md`` and ``plots/`` (when
    ``tables``/``plots``).

    scenarios: replaces the grid's scenario list. metrics_config: replaces the grid's.
    cells: run only the named cells (the tables cover those).
    """
    import yaml

    from mps_opt.sim.runner import list_jobs, run_many

    paths = [Path(p) for p in scenarios] if scenarios else list(grid.scenarios)
    if not paths:
        raise ConfigError(f"{grid.source or '<grid>'}: key 'scenarios': no scenarios (give them "
                          f"in the grid or with --scenarios)")
    mcfg = metrics_config or grid.metrics_config
    from mps_opt.metrics import CONFIGS

    if mcfg not in CONFIGS:
        raise ConfigError(f"metrics config {mcfg!r} unknown; known: {', '.join(CONFIGS)}")
    selected = [grid.cell(n) for n in cells] if cells else list(grid.cells)
    from mps_opt.experiments.grid import check_cells

    check_cells(grid, selected)  # every selected cell resolves before any work starts
    from mps_opt.sim.runner import check_config, check_resumable

    for cell in selected:  # ... builds, and can resume its directory
        config = cell.resolve(grid.base)
        check_config(config)
        if resume:
            check_resumable(Path(out_dir) / cell.name, config)
    say = log or (lambda msg: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(out / "grid.yaml", yaml.safe_dump(grid_to_dict(grid, paths, mcfg),
                                                   sort_keys=False))
    jobs = list_jobs(paths)
    cache = _ScenarioCache()
    results: list[CellResult] = []
    for i, cell in enumerate(selected):
        config = cell.resolve(grid.base)
        cell_dir = out / cell.name
        t0 = time.perf_counter()
        say(f"[{i + 1}/{len(selected)}] {cell.name}: simulate {len(jobs)} scenario(s)")
        summary = run_many(paths, config, cell_dir, executor=executor, workers=workers,
                           ray_address=ray_address, resume=resume, progress=progress)
        metrics, computed = score_cell(cell_dir, jobs, cache, mcfg, resume=resume)
        stats = {sid: st for sid, st in summary["scenarios"].items() if st}
        failed = tuple(f.get("scenario_id") or f"{f['path']}#{f['index']}"
                       for f in summary["failed"])
        say(f"[{i + 1}/{len(selected)}] {cell.name}: simulated {summary['done']}, skipped "
            f"{summary['skipped']}, failed {len(failed)}; scored {computed} new; "
            f"{time.perf_counter() - t0:.1f} s")
        for f in summary["failed"]:
            say(f"    failed {f.get('scenario_id') or f['path']}: {f['error']}")
        results.append(CellResult(cell, config.formulation["name"], config.solver["name"],
                                  config.proposal.name, cell_dir, metrics, stats, failed,
                                  summary["done"], computed))
    if tables:
        from mps_opt.experiments.tables import (build_table, write_csv, write_markdown,
                                                write_per_scenario_csv)

        table = build_table(results)
        write_csv(table, out / "results.csv")
        write_per_scenario_csv(results, out / "per_scenario.csv")
        write_markdown(table, out / "results.md", title=f"{grid.name} ({mcfg} metrics)")
    if plots:
        from mps_opt.experiments.plots import write_plots

        write_plots(results, out / "plots", title=grid.name)
    return results

"""Runs the simulator over many scenarios: local processes or a Ray cluster.

Outputs in ``out_dir``:
  ``<scenario_id>.rollouts.binproto``  a ScenarioRollouts (written atomically)
  ``<scenario_id>.stats.json``         that scenario's RunStats (written atomically)
  ``config.yaml``                      the fully resolved RunConfig
  ``run.json``                         per-scenario stats, totals, failures, seed

Resumable: a scenario whose rollouts file exists and passes validation is skipped. A
failing scenario is reported in run.json and the others finish. Results depend only on
the config (seeds come from (seed, scenario id)), never on the executor or worker count.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from mps_opt.errors import ConfigError, MpsOptError
from mps_opt.sim.config import RunConfig


@dataclass(frozen=True)
class Job:
    """One scenario (a file and the record index inside it), or one rollout group of it
    (``group`` set) when a big scene's rollouts are spread over workers."""

    path: str
    index: int = 0
    group: int | None = None


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def list_jobs(paths: Iterable[str | os.PathLike]) -> list[Job]:
    """Expand files/directories into jobs, one per scenario record."""
    from mps_opt.data.loading import _is_json, _is_pickle, scenario_files
    from mps_opt.data.tfrecord import iter_records

    jobs = []
    for f in scenario_files(list(paths)):
        if _is_json(f) or _is_pickle(f):
            jobs.append(Job(str(f), 0))
        else:
            # A corrupt record becomes a job that fails with the reader's error; the
            # records before it and the other files still run.
            n, broken = 0, False
            try:
                for _ in iter_records(f):
                    n += 1
            except MpsOptError:
                broken = True
            jobs.extend(Job(str(f), i) for i in range(n + broken))
    return jobs


def rollouts_path(out_dir: Path, scenario_id: str) -> Path:
    return out_dir / f"{scenario_id}.rollouts.binproto"


def existing_output_ok(out_dir: Path, scenario, config: RunConfig) -> bool:
    from mps_opt.rollouts import read_rollouts, validate_rollouts

    path = rollouts_path(out_dir, scenario.scenario_id)
    if not path.exists():
        return False
    try:
        validate_rollouts(read_rollouts(path), scenario, num_rollouts=config.sim.rollouts,
                          num_steps=config.sim.steps)
    except MpsOptError:
        return False
    return (out_dir / f"{scenario.scenario_id}.stats.json").exists()


def run_job(job: Job, config_dict: dict, out_dir: str, resume: bool = True) -> dict:
    """Simulate one scenario and write its outputs. Never raises: returns a record."""
    from mps_opt.data.loading import load_scenario
    from mps_opt.rollouts import write_rollouts
    from mps_opt.sim.loop import Simulator

    out = Path(out_dir)
    record = {"path": job.path, "index": job.index}
    try:
        scenario = load_scenario(job.path, job.index)
        record["scenario_id"] = scenario.scenario_id
        config = RunConfig.model_validate(config_dict)
        if resume and existing_output_ok(out, scenario, config):
            stats = json.loads((out / f"{scenario.scenario_id}.stats.json").read_text())
            return {**record, "status": "skipped", "stats": stats}
        if job.group is not None:
            rollouts, stats = Simulator(config).run(scenario, groups=[job.group])
            _write_part(out, scenario.scenario_id, job.group, rollouts, stats.to_dict())
            return {**record, "status": "part", "group": job.group}
        rollouts, stats = Simulator(config).run(scenario)
        write_rollouts(rollouts_path(out, scenario.scenario_id), rollouts)
        stats_d = stats.to_dict()
        _atomic_write_text(out / f"{scenario.scenario_id}.stats.json",
                           json.dumps(stats_d, indent=1))
        return {**record, "status": "done", "stats": stats_d}
    except MpsOptError as e:
        return {**record, "status": "failed", "error": str(e)}
    except Exception as e:  # reported; the other scenarios go on
        return {**record, "status": "failed", "error": f"{type(e).__name__}: {e}",
                "traceback": traceback.format_exc(limit=8)}


def _part_path(out: Path, scenario_id: str, group: int) -> Path:
    return out / ".parts" / f"{scenario_id}.group{group:04d}.npz"


def _write_part(out: Path, scenario_id: str, group: int, rollouts, stats: dict) -> None:
    import numpy as np

    path = _part_path(out, scenario_id, group)
    path.parent.mkdir(exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.npz")
    np.savez(tmp, object_id=rollouts.object_id, x=rollouts.x, y=rollouts.y, z=rollouts.z,
             heading=rollouts.heading, stats=json.dumps(stats))
    os.replace(tmp, path)


def _merge_parts(out: Path, scenario_id: str, num_groups: int, record: dict) -> dict:
    """Join a scenario's rollout groups (in group order) into its rollouts file."""
    import numpy as np

    from mps_opt.rollouts import Rollouts, write_rollouts

    parts = [np.load(_part_path(out, scenario_id, g)) for g in range(num_groups)]
    rollouts = Rollouts(scenario_id, parts[0]["object_id"],
                        *(np.concatenate([p[f] for p in parts]) for f in ("x", "y", "z", "heading")))
    stats = [json.loads(str(p["stats"])) for p in parts]
    merged = dict(stats[0])
    for key in ("seconds", "status_counts"):
        c: Counter = Counter()
        for st in stats:
            c.update(st[key])
        merged[key] = dict(sorted(c.items()))
    for key in ("fallbacks", "replans", "num_errors"):
        merged[key] = sum(st[key] for st in stats)
    merged["errors"] = [e for st in stats for e in st["errors"]][:20]
    write_rollouts(rollouts_path(out, scenario_id), rollouts)
    _atomic_write_text(out / f"{scenario_id}.stats.json", json.dumps(merged, indent=1))
    for g in range(num_groups):
        _part_path(out, scenario_id, g).unlink()
    return {**record, "status": "done", "stats": merged}


def _collect(records: list[dict], out: Path, num_groups: int) -> list[dict]:
    """One record per scenario: merge the group parts of split scenarios."""
    by_key: dict[tuple, list[dict]] = {}
    for r in records:
        by_key.setdefault((r["path"], r["index"]), []).append(r)
    merged = []
    for (path, index), recs in by_key.items():
        if all(r["status"] != "part" for r in recs):
            merged.append(recs[0])
            continue
        failed = [r for r in recs if r["status"] == "failed"]
        if failed:
            merged.append(failed[0])
        elif all(r["status"] == "skipped" for r in recs):
            merged.append(recs[0])
        else:
            merged.append(_merge_parts(out, recs[0]["scenario_id"], num_groups,
                                       {k: recs[0][k] for k in ("path", "index", "scenario_id")}))
    return merged


def _summarize(config: RunConfig, records: list[dict], seconds: float, executor: str) -> dict:
    totals: Counter = Counter()
    statuses: Counter = Counter()
    fallbacks = 0
    for r in records:
        st = r.get("stats")
        if st:
            totals.update(st["seconds"])
            statuses.update(st["status_counts"])
            fallbacks += st["fallbacks"]
    return {
        "seed": config.sim.seed,
        "executor": executor,
        "wall_seconds": round(seconds, 3),
        "num_scenarios": len(records),
        "done": sum(r["status"] == "done" for r in records),
        "skipped": sum(r["status"] == "skipped" for r in records),
        "failed": [{k: r.get(k) for k in ("path", "index", "scenario_id", "error")}
                   for r in records if r["status"] == "failed"],
        "seconds": {k: round(v, 4) for k, v in sorted(totals.items())},
        "status_counts": dict(sorted(statuses.items())),
        "fallbacks": fallbacks,
        "scenarios": {r.get("scenario_id") or f"{r['path']}#{r['index']}": r.get("stats")
                      for r in records},
    }


def run_many(paths: Iterable[str | os.PathLike], config: RunConfig, out_dir: str | os.PathLike,
             *, executor: str = "local", workers: int | None = None,
             ray_address: str | None = None, resume: bool = True,
             progress: bool = False) -> dict:
    """Simulate every scenario of ``paths`` into ``out_dir``; return the run summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = list_jobs(paths)
    from mps_opt.sim.loop import rollout_groups

    num_groups = len(rollout_groups(config.sim.rollouts, config.sim.rollout_group))
    if num_groups > 1 and (executor == "ray" or (workers or 1) > 1):
        # Spread each scene's rollout groups over the workers; same results either way.
        jobs = [Job(j.path, j.index, g) for j in jobs for g in range(num_groups)]
    _atomic_write_text(out / "config.yaml", config.to_yaml())
    cfg = config.model_dump(mode="json")
    t0 = time.perf_counter()
    if executor == "local":
        records = _run_local(jobs, cfg, str(out), workers, resume, progress)
    elif executor == "ray":
        records = _run_ray(jobs, cfg, str(out), workers, ray_address, resume, progress)
    else:
        raise ConfigError(f"unknown executor {executor!r}; known: local, ray")
    records = _collect(records, out, num_groups)
    summary = _summarize(config, records, time.perf_counter() - t0, executor)
    _atomic_write_text(out / "run.json", json.dumps(summary, indent=1))
    return summary


def _progress_bar(enabled: bool, total: int):
    from contextlib import nullcontext

    if not enabled:
        return nullcontext(None)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("simulate"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), transient=False)


def _run_local(jobs, cfg, out, workers, resume, progress) -> list[dict]:
    workers = max(1, min(workers or 1, len(jobs) or 1))
    records: list[dict | None] = [None] * len(jobs)
    with _progress_bar(progress, len(jobs)) as bar:
        task = bar.add_task("simulate", total=len(jobs)) if bar else None
        if workers == 1:
            for i, job in enumerate(jobs):
                records[i] = run_job(job, cfg, out, resume)
                if bar:
                    bar.advance(task)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                futs = {pool.submit(run_job, job, cfg, out, resume): i for i, job in enumerate(jobs)}
                for fut in as_completed(futs):
                    records[futs[fut]] = fut.result()
                    if bar:
                        bar.advance(task)
    return records  # type: ignore[return-value]


def _run_ray(jobs, cfg, out, workers, address, resume, progress) -> list[dict]:
    try:
        import ray
    except ImportError:
        from mps_opt.errors import BackendUnavailable

        raise BackendUnavailable("executor 'ray' needs ray: pip install mps-opt[ray]") from None
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False,
                     log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(run_job)
        refs = [remote.remote(job, cfg, out, resume) for job in jobs]
        index = {ref: i for i, ref in enumerate(refs)}
        records: list[dict | None] = [None] * len(jobs)
        pending = list(refs)
        with _progress_bar(progress, len(jobs)) as bar:
            task = bar.add_task("simulate", total=len(jobs)) if bar else None
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    records[index[ref]] = ray.get(ref)
                    if bar:
                        bar.advance(task)
        return records  # type: ignore[return-value]
    finally:
        if started:
            ray.shutdown()

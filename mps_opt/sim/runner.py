"""Runs the simulator over many scenarios: local processes or a Ray cluster.

Outputs in ``out_dir``:
  ``<scenario_id>.rollouts.binproto``  a ScenarioRollouts (written atomically)
  ``<scenario_id>.stats.json``         that scenario's RunStats (written atomically)
  ``config.yaml``                      the fully resolved RunConfig
  ``run.json``                         per-scenario stats, totals, failures, seed

Resumable: a scenario whose rollouts file exists and passes validation, beside a readable
stats file made with the same config, is skipped. Each stats file holds the fingerprint of
the config (and package version) that made it: resuming into a directory with outputs of
another config is an error before anything runs (``--no-resume`` or another ``--out``).
A failing scenario is reported in run.json and the others finish. Results depend only on
the config (seeds come from (seed, scenario id)), never on the executor or worker count.

Before any scenario runs, the config is checked by building the proposal model and the
formulation once (names, options, formulation/solver pairing), and the inputs are checked
for one scenario id given twice.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from mps_opt.errors import ConfigError, InputError, MpsOptError
from mps_opt.sim.config import RunConfig

FINGERPRINT_KEY = "config_fingerprint"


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
    from mps_opt.data.loading import _is_tfrecord, scenario_files
    from mps_opt.data.tfrecord import record_offsets

    jobs = []
    for f in scenario_files(list(paths)):
        if not _is_tfrecord(f):
            jobs.append(Job(str(f), 0))
        else:
            # A corrupt record becomes a job that fails with the reader's error; the
            # records before it and the other files still run.
            offsets, error = record_offsets(f)
            jobs.extend(Job(str(f), i) for i in range(len(offsets) + (error is not None)))
    return jobs


def rollouts_path(out_dir: Path, scenario_id: str) -> Path:
    return out_dir / f"{scenario_id}.rollouts.binproto"


def stats_path(out_dir: Path, scenario_id: str) -> Path:
    return out_dir / f"{scenario_id}.stats.json"


def config_fingerprint(config: RunConfig) -> str:
    """What the outputs of a run depend on: the resolved config (less the submission
    metadata, which no rollout depends on) and the package version, hashed."""
    from mps_opt import __version__

    data = config.model_dump(mode="json")
    data.pop("submission", None)
    blob = json.dumps({"config": data, "version": __version__}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def read_stats(path: Path) -> dict | None:
    """A scenario's stats file, or None where it is missing or unreadable (a corrupt
    file means the scenario is recomputed)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _flatten(d, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def config_changes(out_dir: Path, config: RunConfig) -> list[str]:
    """Dotted keys where ``out_dir/config.yaml`` (from an earlier run) differs from
    ``config``; empty when there is no earlier config."""
    import yaml

    path = Path(out_dir) / "config.yaml"
    if not path.exists():
        return []
    try:
        old = _flatten(yaml.safe_load(path.read_text()) or {})
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return ["config.yaml (unreadable)"]
    new = _flatten(config.model_dump(mode="json"))
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


def check_resumable(out_dir: str | os.PathLike, config: RunConfig) -> None:
    """ConfigError if ``out_dir`` holds a scenario output made with another config (or
    by a version of the package that did not record it): resuming would mix them."""
    out = Path(out_dir)
    if not out.is_dir():
        return
    want = config_fingerprint(config)
    for path in sorted(out.glob("*.stats.json")):
        stats = read_stats(path)
        if stats is None:
            continue  # unreadable: that scenario is recomputed
        if stats.get(FINGERPRINT_KEY) != want:
            changed = [k for k in config_changes(out, config) if not k.startswith("submission.")]
            why = f"differs at {', '.join(changed[:4])}" if changed else \
                "no config fingerprint recorded" if FINGERPRINT_KEY not in stats else \
                "another config or package version"
            raise ConfigError(f"{out}: holds outputs of another config ({path.name}: {why}); "
                              f"use --no-resume to recompute them, or another --out")


def existing_output_ok(out_dir: Path, scenario, config: RunConfig) -> dict | None:
    """The stats of a scenario's finished output, or None where it must be (re)computed:
    no rollouts, rollouts that fail validation, a missing or unreadable stats file, or a
    stats file of another config."""
    from mps_opt.rollouts import read_rollouts, validate_rollouts

    path = rollouts_path(out_dir, scenario.scenario_id)
    if not path.exists():
        return None
    stats = read_stats(stats_path(out_dir, scenario.scenario_id))
    if stats is None or stats.get(FINGERPRINT_KEY) != config_fingerprint(config):
        return None
    try:
        validate_rollouts(read_rollouts(path), scenario, num_rollouts=config.sim.rollouts,
                          num_steps=config.sim.steps)
    except MpsOptError:
        return None
    return stats


def check_config(config: RunConfig) -> None:
    """Build the proposal model and the formulation once, as every scenario would: an
    unknown name, a bad option or a formulation/solver mismatch is one ConfigError here,
    not a failure per scenario. Works through the registries, for any formulation or
    proposal model they know."""
    from mps_opt.sim.loop import Simulator

    try:
        Simulator(config)
    except MpsOptError:
        raise
    except Exception as e:  # a plug-in's or a backend's own complaint
        raise ConfigError(f"config: formulation {config.formulation.get('name')!r}, solver "
                          f"{config.solver.get('name')!r}, proposal {config.proposal.name!r}: "
                          f"{type(e).__name__}: {e}") from None


def job_scenario_id(job: Job) -> str:
    """The scenario id of a job's record, read without building the scenario where the
    format allows it (a TFRecord's proto, a JSON's parsed text)."""
    from mps_opt.data.loading import _is_json, _is_tfrecord, load_scenario

    if _is_json(Path(job.path)):
        from mps_opt.data.gpudrive_json import json_scenario_id

        return json_scenario_id(job.path)
    if _is_tfrecord(Path(job.path)):
        from mps_opt.data.womd import record_scenario_id

        return record_scenario_id(job.path, job.index)
    return load_scenario(job.path, job.index).scenario_id


def check_unique_ids(jobs: list[Job]) -> None:
    """InputError naming both files if two inputs hold one scenario id (their outputs
    would overwrite each other). Records that cannot be read are left to their job."""
    seen: dict[str, Job] = {}
    for job in jobs:
        if job.group not in (None, 0):
            continue
        try:
            sid = job_scenario_id(job)
        except MpsOptError:
            continue
        first = seen.setdefault(sid, job)
        if first is not job:
            raise InputError(job.path, f"scenario id {sid!r} is also in {_where(first)}; "
                                       "each scenario may be given once", _record(job))


def _record(job: Job) -> int | None:
    """The record index to name in messages (TFRecords only: a JSON holds one)."""
    from mps_opt.data.loading import _is_tfrecord

    return job.index if _is_tfrecord(Path(job.path)) else None


def _where(job: Job) -> str:
    rec = _record(job)
    return job.path if rec is None else f"{job.path} (record {rec})"


def _run_job_in_worker(job: Job, config_dict: dict, out_dir: str, resume: bool = True) -> dict:
    """run_job in a ray worker, a process of mps-opt's own: its allocator keeps freed
    pages, as the ``mps-opt`` command's does (see :mod:`mps_opt.memory`)."""
    from mps_opt.memory import keep_freed_memory

    keep_freed_memory()
    return run_job(job, config_dict, out_dir, resume)


def run_job(job: Job, config_dict: dict, out_dir: str, resume: bool = True) -> dict:
    """Simulate one scenario and write its outputs. Never raises: returns a record."""
    from mps_opt.data.loading import load_scenario
    from mps_opt.rollouts import write_rollouts
    from mps_opt.sim.loop import Simulator

    out = Path(out_dir)
    record = {"path": job.path, "index": job.index}
    try:
        try:
            scenario = load_scenario(job.path, job.index)
        except MpsOptError as e:  # bad input: the CLI exits 2 once the others are done
            return {**record, "status": "failed", "error": str(e), "bad_input": True}
        record["scenario_id"] = scenario.scenario_id
        config = RunConfig.model_validate(config_dict)
        fingerprint = config_fingerprint(config)
        done = existing_output_ok(out, scenario, config) if resume else None
        if done is not None:
            return {**record, "status": "skipped", "stats": done}
        if job.group is not None:
            rollouts, stats = Simulator(config).run(scenario, groups=[job.group])
            _write_part(out, scenario.scenario_id, job.group, rollouts, stats.to_dict())
            return {**record, "status": "part", "group": job.group}
        rollouts, stats = Simulator(config).run(scenario)
        write_rollouts(rollouts_path(out, scenario.scenario_id), rollouts)
        stats_d = {**stats.to_dict(), FINGERPRINT_KEY: fingerprint}
        _atomic_write_text(stats_path(out, scenario.scenario_id), json.dumps(stats_d, indent=1))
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


def _merge_parts(out: Path, scenario_id: str, num_groups: int, record: dict,
                 fingerprint: str) -> dict:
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
    merged[FINGERPRINT_KEY] = fingerprint
    write_rollouts(rollouts_path(out, scenario_id), rollouts)
    _atomic_write_text(stats_path(out, scenario_id), json.dumps(merged, indent=1))
    for g in range(num_groups):
        _part_path(out, scenario_id, g).unlink()
    return {**record, "status": "done", "stats": merged}


def _collect(records: list[dict], out: Path, num_groups: int, fingerprint: str) -> list[dict]:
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
                                       {k: recs[0][k] for k in ("path", "index", "scenario_id")},
                                       fingerprint))
    return merged


def policies(config: RunConfig) -> dict[str, object]:
    """What the formulation and solver do with unfinished solves (their
    ``on_max_iterations`` and ``retry_failed`` settings, where they have them)."""
    out: dict[str, object] = {}
    for section in ("formulation", "solver"):
        data = getattr(config, section)
        for key in ("on_max_iterations", "retry_failed", "fallback"):
            if key in data:
                out[f"{section}.{key}"] = data[key]
    return out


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
        FINGERPRINT_KEY: config_fingerprint(config),
        "executor": executor,
        "wall_seconds": round(seconds, 3),
        "num_scenarios": len(records),
        "done": sum(r["status"] == "done" for r in records),
        "skipped": sum(r["status"] == "skipped" for r in records),
        "failed": [{k: r.get(k) for k in ("path", "index", "scenario_id", "error", "bad_input")
                    if k != "bad_input" or r.get(k)}
                   for r in records if r["status"] == "failed"],
        "seconds": {k: round(v, 4) for k, v in sorted(totals.items())},
        "status_counts": dict(sorted(statuses.items())),
        "fallbacks": fallbacks,
        "policies": policies(config),
        "scenarios": {r.get("scenario_id") or f"{r['path']}#{r['index']}": r.get("stats")
                      for r in records},
    }


def run_many(paths: Iterable[str | os.PathLike], config: RunConfig, out_dir: str | os.PathLike,
             *, executor: str = "local", workers: int | None = None,
             ray_address: str | None = None, resume: bool = True,
             progress: bool = False) -> dict:
    """Simulate every scenario of ``paths`` into ``out_dir``; return the run summary.

    Raises ConfigError / InputError before any scenario runs for: a bad worker count, a
    config the registries cannot build, outputs of another config in ``out_dir`` (when
    resuming), an ``out_dir`` that is a file, and one scenario id in two inputs."""
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"workers: expected an integer >= 1, got {workers!r}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a directory (--out names the output "
                              "directory)")
    check_config(config)
    if resume:
        check_resumable(out, config)
    jobs = list_jobs(paths)
    check_unique_ids(jobs)
    out.mkdir(parents=True, exist_ok=True)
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
    records = _collect(records, out, num_groups, config_fingerprint(config))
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

            pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                       initializer=_ignore_sigint)
            try:
                futs = {pool.submit(run_job, job, cfg, out, resume): i for i, job in enumerate(jobs)}
                for fut in as_completed(futs):
                    records[futs[fut]] = fut.result()
                    if bar:
                        bar.advance(task)
            except KeyboardInterrupt:
                # Ctrl-C: the workers ignore it (no traceback from each); stop them here.
                # Finished outputs were written atomically and stay.
                _stop_pool(pool)
                raise
            pool.shutdown()
    return records  # type: ignore[return-value]


def _ignore_sigint() -> None:
    """Worker initializer: the terminal's Ctrl-C goes to the parent alone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _stop_pool(pool) -> None:
    for proc in list(getattr(pool, "_processes", {}).values()):
        proc.terminate()
    pool.shutdown(wait=True, cancel_futures=True)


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
        remote = ray.remote(num_cpus=1)(_run_job_in_worker)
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

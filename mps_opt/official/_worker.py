"""Subprocess entry point of the official-metric oracle (run as a script, not imported).

Usage: python _worker.py CONFIG_TEXTPROTO_NAME SCENARIO.binproto ROLLOUTS.binproto

Runs with whatever ``waymo_open_dataset`` comes first on ``sys.path`` (the oracle puts the
pip 1.6.4 side install first on PYTHONPATH for the 2024 leaderboard metric). It does not
import mps_opt, so TensorFlow and the old package never meet our process. The last stdout
line is ``MPS_OPT_RESULT <json>``; failures exit with a code the parent maps to an error:
3 = a package is missing, 4 = the rollouts fail the official validation, 5 = other.
"""

import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


def _fail(code: int, message: str) -> None:
    print("MPS_OPT_ERROR " + json.dumps({"code": code, "message": message}), flush=True)
    sys.exit(code)


def _version(package_dir: Path) -> str:
    import importlib.metadata as md

    for dist in md.distributions(path=[str(package_dir.parent)]):
        if (dist.metadata["Name"] or "").lower().startswith("waymo-open-dataset"):
            return dist.version
    return "unknown"


def main(argv) -> None:
    config_name, scenario_path, rollouts_path = argv
    try:
        import tensorflow as tf
    except ImportError as e:
        _fail(3, f"tensorflow is not installed in {sys.executable} ({e}); run ./setup.sh "
                 "to make the oracle environment .venv/oracle")
    threads = int(os.environ.get("MPS_OPT_TF_THREADS", "0"))
    if threads > 0:  # keep a background check from taking every core
        tf.config.threading.set_intra_op_parallelism_threads(threads)
        tf.config.threading.set_inter_op_parallelism_threads(threads)
    try:
        from google.protobuf import text_format
        from waymo_open_dataset.protos import (
            scenario_pb2, sim_agents_metrics_pb2, sim_agents_submission_pb2)
        from waymo_open_dataset.utils.sim_agents import submission_specs
        from waymo_open_dataset.wdl_limited.sim_agents_metrics import metrics
    except ImportError as e:
        _fail(3, f"the official waymo-open-dataset metrics cannot be imported ({e})")

    # waymo_open_dataset is a namespace package: locate the install by the metrics module
    # (with the 1.6.4 side install first on the path, its modules win).
    metrics_dir = Path(metrics.__file__).resolve().parent
    package_dir = metrics_dir.parents[1]
    config_path = metrics_dir / config_name
    if not config_path.exists():
        _fail(3, f"{config_path} does not exist in this package version")
    config = sim_agents_metrics_pb2.SimAgentMetricsConfig()
    text_format.Parse(config_path.read_text(), config)

    scenario = scenario_pb2.Scenario.FromString(Path(scenario_path).read_bytes())
    rollouts = sim_agents_submission_pb2.ScenarioRollouts.FromString(
        Path(rollouts_path).read_bytes())
    try:
        submission_specs.validate_scenario_rollouts(rollouts, scenario)
    except ValueError as e:
        _fail(4, f"official validation: {e}")

    start = time.perf_counter()
    try:
        result = metrics.compute_scenario_metrics_for_bundle(config, scenario, rollouts)
    except Exception as e:  # report it as one line; the parent raises
        _fail(5, f"{type(e).__name__}: {e}")
    out = {f.name: float(getattr(result, f.name))
           for f in result.DESCRIPTOR.fields if f.name != "scenario_id"}
    out["_package"] = _version(package_dir)
    out["_seconds"] = time.perf_counter() - start
    print("MPS_OPT_RESULT " + json.dumps(out), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])

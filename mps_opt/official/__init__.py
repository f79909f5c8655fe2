"""The official WOSAC metric implementation as an oracle (a subprocess of its own
environment, .venv/oracle)."""

from mps_opt.official.oracle import (
    CONFIGS, OfficialConfig, OfficialMetricsFailed, evaluate_official, oracle_python,
    wod_164_dir,
)

__all__ = ["CONFIGS", "OfficialConfig", "OfficialMetricsFailed", "evaluate_official",
           "oracle_python", "wod_164_dir"]

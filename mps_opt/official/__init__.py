"""The official WOSAC metric implementation as an oracle (subprocess, optional extra)."""

from mps_opt.official.oracle import (
    CONFIGS, OfficialConfig, OfficialMetricsFailed, evaluate_official, wod_164_dir,
)

__all__ = ["CONFIGS", "OfficialConfig", "OfficialMetricsFailed", "evaluate_official",
           "wod_164_dir"]

"""Fast WOSAC sim-agents metrics in numpy, equal to the official waymo-open-dataset ones.

``compute_metrics(scenario, rollouts, config)`` scores one scenario's rollouts as the
official ``compute_scenario_metrics_for_bundle`` does (config "2024": pip 1.6.4 code with the
2024 config, the leaderboard the MPS paper reports; "2024_pip167": pip 1.6.7 code with the
2024 config; "2025": pip 1.6.7 with the 2025 sim-agents config). ``aggregate_metrics``
averages scenario results as the official ``aggregate_scenario_metrics``. No TensorFlow.

Modules: ``config`` (the YAML configs in ``configs/``), ``features`` (log + rollouts with the
logged history prepended, float32-rounded inputs as the official tensors), ``kinematics``,
``interaction`` (rounded-box distances, time to collision), ``road`` (road-edge distance,
red lights), ``estimators`` (histograms, Bernoulli), ``scoring``, ``synthetic`` (test
rollouts). Differences from the official code that remain:

- the :class:`~mps_opt.data.types.Scenario` container stores zeros at invalid track steps;
  a proto holding other values there feeds them to the official finite differences at the
  edges of a valid span (e.g. the speed at the current step of an agent invalid one step
  earlier). None of the checked scenarios is affected.
- distances are computed in float64 from float32-rounded inputs (the official code computes
  in float32): a value within ~1e-5 m of a histogram edge can fall in the other bin.
"""

from mps_opt.metrics.config import CONFIGS, MetricsConfig, load_config
from mps_opt.metrics.features import Features, compute_features
from mps_opt.metrics.scoring import (FIELDS, aggregate_metrics, bucket_metrics,
                                     compute_metrics, compute_metrics_many,
                                     score_features)

__all__ = ["CONFIGS", "FIELDS", "Features", "MetricsConfig", "aggregate_metrics",
           "bucket_metrics", "compute_features", "compute_metrics", "compute_metrics_many",
           "load_config",
           "score_features"]

"""Scenario scores from features (the official ``compute_scenario_metrics_for_bundle``)
and their aggregation over scenarios."""

from __future__ import annotations

import numpy as np

from mps_opt.data.types import Scenario
from mps_opt.errors import MpsOptError
from mps_opt.metrics import estimators
from mps_opt.metrics.config import BUCKETS, FEATURE_NAMES, MetricsConfig, load_config
from mps_opt.metrics.features import Features, compute_features
from mps_opt.rollouts import Rollouts

# Output fields in the order of the official SimAgentMetrics proto.
FIELDS = (
    "metametric", "average_displacement_error", "min_average_displacement_error",
    "linear_speed_likelihood", "linear_acceleration_likelihood", "angular_speed_likelihood",
    "angular_acceleration_likelihood", "distance_to_nearest_object_likelihood",
    "collision_indication_likelihood", "time_to_collision_likelihood",
    "distance_to_road_edge_likelihood", "offroad_indication_likelihood",
    "traffic_light_violation_likelihood", "simulated_collision_rate",
    "simulated_offroad_rate", "simulated_traffic_light_violation_rate",
)
TRAFFIC_LIGHT_FIELDS = ("traffic_light_violation_likelihood",
                        "simulated_traffic_light_violation_rate")


def _masked_exp_mean(log_lik: np.ndarray, mask: np.ndarray) -> float:
    n = mask.sum()
    if n == 0:
        return float("nan")
    return float(np.exp(np.where(mask, log_lik, 0.0).sum() / n))


def score_features(f: Features, cfg: MetricsConfig) -> dict[str, float]:
    """The scenario's metric fields from its features (sample 0 = log)."""
    if cfg.traffic_light_violation and f.traffic_light_violation is None:
        raise ValueError(f"config {cfg.name} scores traffic-light violations: compute the "
                         "features with traffic_lights=True")
    out: dict[str, float] = {}
    out["average_displacement_error"] = float(f.ade.mean())
    out["min_average_displacement_error"] = float(f.ade.mean(axis=1).min())
    from mps_opt.metrics.kinematics import kinematic_validity

    speed_valid, accel_valid = kinematic_validity(f.valid)
    ttc_valid = f.valid & f.is_vehicle[:, None] if cfg.ttc_vehicles_only else f.valid
    series = {
        "linear_speed": (f.linear_speed, speed_valid),
        "angular_speed": (f.angular_speed, speed_valid),
        "linear_acceleration": (f.linear_acceleration, accel_valid),
        "angular_acceleration": (f.angular_acceleration, accel_valid),
        "distance_to_nearest_object": (f.distance_to_nearest_object, f.valid),
        "time_to_collision": (f.time_to_collision, ttc_valid),
        "distance_to_road_edge": (f.distance_to_road_edge, f.valid),
    }
    for name, (values, mask) in series.items():
        ll = estimators.timeseries_log_likelihood(values[0], values[1:], cfg.features[name])
        out[f"{name}_likelihood"] = _masked_exp_mean(ll, mask)

    def ever(per_step, mask):  # [S, E, F] -> [S, E]: happened at some scored step
        return (per_step & mask[None]).any(axis=-1)

    events = {"collision_indication": (f.collision_per_step, f.valid),
              "offroad_indication": (f.offroad_per_step, f.valid)}
    if cfg.traffic_light_violation:
        events["traffic_light_violation"] = (f.traffic_light_violation,
                                             f.valid & f.is_vehicle[:, None])
    for name, (per_step, mask) in events.items():
        ind = ever(per_step, mask)
        ll = estimators.scenario_log_likelihood(ind[0], ind[1:], cfg.features[name])
        out[f"{name}_likelihood"] = float(np.exp(ll.mean()))
    out["simulated_collision_rate"] = float(ever(f.collision_per_step, f.valid)[1:].mean())
    out["simulated_offroad_rate"] = float(ever(f.offroad_per_step, f.valid)[1:].mean())
    if cfg.traffic_light_violation:
        # The rate counts every evaluated agent (not only vehicles), as the official code.
        out["simulated_traffic_light_violation_rate"] = float(
            ever(f.traffic_light_violation, f.valid)[1:].mean())
    out["metametric"] = float(sum(cfg.weight(n) * out[f"{n}_likelihood"]
                                  for n in FEATURE_NAMES if f"{n}_likelihood" in out))
    return {k: out[k] for k in FIELDS if k in out}


def compute_metrics(scenario: Scenario, rollouts: Rollouts, config: str = "2025"
                    ) -> dict[str, float]:
    """Official WOSAC scenario metrics of ``rollouts`` (K rollouts x the scenario's sim
    agents x 80 steps) under ``config`` (one of :data:`CONFIGS`: "2024" = pip 1.6.4 code
    with the 2024 config, "2024_pip167" = 1.6.7 code with the 2024 config, "2025").

    Returns the fields of the official ``SimAgentMetrics`` (without scenario_id); "2024"
    has no traffic-light fields, as 1.6.4 does not compute them.
    """
    cfg = load_config(config)
    hist = cfg.features["distance_to_nearest_object"].histogram
    feats = compute_features(scenario, rollouts, traffic_lights=cfg.traffic_light_violation,
                             distance_cap=hist.max_val + 1.0 if hist is not None else None)
    return score_features(feats, cfg)


def compute_metrics_many(scenario: Scenario, rollouts: Rollouts,
                         configs=("2024", "2024_pip167", "2025")) -> dict[str, dict[str, float]]:
    """:func:`compute_metrics` for several configs, computing the features once."""
    cfgs = [load_config(c) for c in configs]
    caps = {c.features["distance_to_nearest_object"].histogram.max_val for c in cfgs}
    feats = compute_features(scenario, rollouts,
                             traffic_lights=any(c.traffic_light_violation for c in cfgs),
                             distance_cap=max(caps) + 1.0)
    return {name: score_features(feats, c) for name, c in zip(configs, cfgs)}


def aggregate_metrics(per_scenario: list[dict]) -> dict:
    """Dataset score: the plain mean over scenarios of every numeric field (the official
    ``aggregate_scenario_metrics``), plus the official buckets
    (``aggregate_metrics_to_buckets``) when the dicts carry a ``config`` name or all come
    from one config: ``realism_meta_metric``, ``kinematic_metrics``,
    ``interactive_metrics``, ``map_based_metrics``, ``min_ade``.

    per_scenario: dicts as :func:`compute_metrics` returns (extra keys such as
    ``scenario_id`` are ignored; a ``config`` key names the config for the buckets).
    """
    if not per_scenario:
        raise MpsOptError("aggregate_metrics: no scenarios")
    keys = [k for k in FIELDS if all(k in m for m in per_scenario)]
    out: dict = {k: float(np.mean([float(m[k]) for m in per_scenario])) for k in keys}
    out["num_scenarios"] = len(per_scenario)
    configs = {m.get("config") for m in per_scenario} - {None}
    if len(configs) == 1:
        cfg = load_config(configs.pop())
        out["config"] = cfg.name
        out.update(bucket_metrics(out, cfg))
    return out


def bucket_metrics(metrics: dict, cfg: MetricsConfig) -> dict[str, float]:
    """The official bucketed view: weighted mean of each bucket's likelihoods."""
    out = {"realism_meta_metric": metrics["metametric"],
           "min_ade": metrics["min_average_displacement_error"]}
    for bucket, names in BUCKETS.items():
        w = [cfg.weight(n) for n in names if f"{n}_likelihood" in metrics]
        v = [metrics[f"{n}_likelihood"] for n in names if f"{n}_likelihood" in metrics]
        if sum(w) == 0:
            raise MpsOptError(f"config {cfg.name}: bucket {bucket} has zero weight")
        out[f"{bucket}_metrics"] = float(np.dot(w, v) / sum(w))
    for k in ("simulated_collision_rate", "simulated_offroad_rate",
              "simulated_traffic_light_violation_rate"):
        if k in metrics:
            out[k] = metrics[k]
    return out

"""Metric configurations: the numbers of the official configs plus the code-level switches
that distinguish the package versions, loaded from ``configs/<name>.yaml``."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import yaml

from mps_opt.errors import ConfigError

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
CONFIGS = ("2024", "2024_pip167", "2025")

# Likelihood features in the order of the official meta-metric sum.
FEATURE_NAMES = (
    "linear_speed", "linear_acceleration", "angular_speed", "angular_acceleration",
    "distance_to_nearest_object", "collision_indication", "time_to_collision",
    "distance_to_road_edge", "offroad_indication", "traffic_light_violation",
)
BUCKETS = {
    "kinematic": ("linear_speed", "linear_acceleration", "angular_speed",
                  "angular_acceleration"),
    "interactive": ("distance_to_nearest_object", "collision_indication",
                    "time_to_collision"),
    "map_based": ("distance_to_road_edge", "offroad_indication", "traffic_light_violation"),
}


@dataclass(frozen=True)
class HistogramSpec:
    """``num_bins`` equal bins over [min_val, max_val]; ``pseudocount`` added to each."""

    min_val: float
    max_val: float
    num_bins: int
    pseudocount: float

    def __post_init__(self):
        if not self.max_val > self.min_val or self.num_bins < 1 or self.pseudocount < 0:
            raise ConfigError(f"bad histogram {self}")


@dataclass(frozen=True)
class FeatureSpec:
    """One likelihood feature: a histogram (time series) or a Bernoulli (per agent)."""

    name: str
    weight: float
    histogram: HistogramSpec | None = None
    bernoulli_pseudocount: float | None = None
    independent_timesteps: bool = False

    def __post_init__(self):
        if (self.histogram is None) == (self.bernoulli_pseudocount is None):
            raise ConfigError(f"feature {self.name}: exactly one of histogram / bernoulli")


@dataclass(frozen=True)
class MetricsConfig:
    """A complete metric definition. ``features`` maps a name of :data:`FEATURE_NAMES`
    to its spec; ``traffic_light_violation`` absent means the code version does not know
    the feature (1.6.4) and its fields are not reported."""

    name: str
    package_version: str
    ttc_vehicles_only: bool
    traffic_light_violation: bool
    features: dict

    def __post_init__(self):
        expected = set(FEATURE_NAMES[:-1]) | ({"traffic_light_violation"}
                                              if self.traffic_light_violation else set())
        if set(self.features) != expected:
            raise ConfigError(f"config {self.name}: features {sorted(self.features)}, "
                              f"expected {sorted(expected)}")

    def weight(self, feature: str) -> float:
        spec = self.features.get(feature)
        return spec.weight if spec is not None else 0.0


def _feature(name: str, raw: dict, source: str) -> FeatureSpec:
    try:
        weight = float(raw["metametric_weight"])
        if "histogram" in raw:
            h = raw["histogram"]
            return FeatureSpec(
                name, weight,
                histogram=HistogramSpec(float(h["min_val"]), float(h["max_val"]),
                                        int(h["num_bins"]),
                                        float(h["additive_smoothing_pseudocount"])),
                independent_timesteps=bool(raw.get("independent_timesteps", False)))
        if "bernoulli" in raw:
            b = raw["bernoulli"] or {}
            return FeatureSpec(name, weight,
                               bernoulli_pseudocount=float(
                                   b.get("additive_smoothing_pseudocount", 0.001)),
                               independent_timesteps=bool(raw.get("independent_timesteps",
                                                                  False)))
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"{source}: feature {name}: {e!r}") from None
    raise ConfigError(f"{source}: feature {name} has neither histogram nor bernoulli")


@functools.lru_cache(maxsize=None)
def load_config(name: str) -> MetricsConfig:
    """The config named ``name`` (one of :data:`CONFIGS`) or a path to a YAML file."""
    path = CONFIG_DIR / f"{name}.yaml" if name in CONFIGS else Path(name)
    if not path.is_file():
        raise ConfigError(f"unknown metrics config {name!r}; known: {', '.join(CONFIGS)}")
    raw = yaml.safe_load(path.read_text())
    try:
        feats = {k: _feature(k, v, str(path)) for k, v in raw["features"].items()}
        return MetricsConfig(name=str(raw["name"]), package_version=str(raw["package_version"]),
                             ttc_vehicles_only=bool(raw["ttc_vehicles_only"]),
                             traffic_light_violation=bool(raw["traffic_light_violation"]),
                             features=feats)
    except (KeyError, TypeError) as e:
        raise ConfigError(f"{path}: missing or bad key {e}") from None

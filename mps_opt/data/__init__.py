"""Scenario data: containers, TFRecord / JSON readers, agent selection."""

from mps_opt.data.types import (
    Lane, MapFeatureType, ObjectType, Polyline, RoadMap, Scenario, SignalState, StopSign,
    Tracks, TrafficLights,
)
from mps_opt.data.agents import eval_agent_ids, eval_agent_indices, sim_agent_ids, sim_agent_indices
from mps_opt.data.loading import BUNDLED_SCENARIO, iter_scenarios, load_scenario, scenario_files

__all__ = [
    "BUNDLED_SCENARIO", "Lane", "MapFeatureType", "ObjectType", "Polyline", "RoadMap",
    "Scenario", "SignalState", "StopSign", "Tracks", "TrafficLights", "eval_agent_ids",
    "eval_agent_indices", "iter_scenarios", "load_scenario", "scenario_files",
    "sim_agent_ids", "sim_agent_indices",
]

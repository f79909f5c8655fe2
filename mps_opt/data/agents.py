"""Which tracks are simulated and which are evaluated, as the challenge specifies.

Sim agents: every track valid at the current step (``current_time_index``), in track
order. Evaluation agents: the SDC plus ``tracks_to_predict``, sorted by object id.
"""

from __future__ import annotations

import numpy as np

from mps_opt.data.types import Scenario


def sim_agent_indices(scenario: Scenario) -> np.ndarray:
    """Track indices of the simulated agents, in track order. [num_sim_agents] int64."""
    return np.flatnonzero(scenario.tracks.valid[:, scenario.current_time_index]).astype(np.int64)


def sim_agent_ids(scenario: Scenario) -> np.ndarray:
    return scenario.tracks.object_id[sim_agent_indices(scenario)]


def eval_agent_ids(scenario: Scenario) -> np.ndarray:
    """Object ids of the evaluated agents (SDC + tracks_to_predict), sorted, unique."""
    idx = np.concatenate([[scenario.sdc_index], scenario.tracks_to_predict]).astype(np.int64)
    return np.unique(scenario.tracks.object_id[idx])


def eval_agent_indices(scenario: Scenario) -> np.ndarray:
    return scenario.tracks.index_of(eval_agent_ids(scenario))

"""Which tracks are simulated and which are evaluated, as the challenge specifies.

Sim agents: every track valid at the current step (``current_time_index``), in track
order. Evaluation agents: the SDC plus ``tracks_to_predict``, sorted by object id.
:func:`wosac_mismatch` says where a scene breaks the challenge's timing assumptions.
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


WOSAC_STEPS = 91
WOSAC_CURRENT = 10
WOSAC_STEP_SECONDS = 0.1


def wosac_mismatch(scenario: Scenario) -> str | None:
    """What in the scene breaks WOSAC's assumptions (91 steps at 10 Hz, current step 10),
    as one phrase; None when it meets them. The step is the median timestamp difference,
    allowed 5 % off 0.1 s (logged WOMD steps jitter by about 1 %)."""
    problems = []
    if scenario.num_steps != WOSAC_STEPS:
        problems.append(f"{scenario.num_steps} steps, not {WOSAC_STEPS}")
    if scenario.current_time_index != WOSAC_CURRENT:
        problems.append(f"current step {scenario.current_time_index}, not {WOSAC_CURRENT}")
    if scenario.num_steps > 1:
        dt = float(np.median(np.diff(scenario.timestamps)))
        if abs(dt - WOSAC_STEP_SECONDS) > 0.05 * WOSAC_STEP_SECONDS:
            problems.append(f"steps of {dt:.3g} s, not {WOSAC_STEP_SECONDS} s (10 Hz)")
    if not problems:
        return None
    return "WOSAC metrics assume 91 steps at 10 Hz with current step 10; this scene has " \
        + ", ".join(problems)

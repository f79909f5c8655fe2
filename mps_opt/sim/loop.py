"""The closed-loop MPC simulation of one scenario.

For each group of rollouts (all K by default), starting from the logged history:
repeat until ``steps`` future steps exist: sample J joint candidates from the proposal
model over horizon F, refine and score them with the formulation, draw one by softmin
(inside the formulation), execute its first R steps, append them to the history, replan.

Headings follow the refined velocity direction and are held when an agent is slower
than ``min_speed``; z is held from the current step. Outputs are in the world frame.
A failure of the formulation (an exception, or non-finite states) never ends a rollout:
the affected agents fall back to the best usable candidate's anchors or, failing that,
constant velocity, and the fallback is counted.
"""

from __future__ import annotations

import time
import zlib
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mps_opt.data.agents import sim_agent_indices
from mps_opt.data.types import Scenario
from mps_opt.kinematics import constant_velocity, finite_difference_states, heading_from_velocity
from mps_opt.rollouts import Rollouts
from mps_opt.scene import SceneHistory, initial_history
from mps_opt.sim.config import RunConfig


_MAX_SELECTION_RECORDS = 64  # per-call diagnostics kept in run.json


@dataclass
class RunStats:
    """What happened in one scenario's simulation (written to run.json)."""

    scenario_id: str
    num_agents: int = 0
    seconds: Counter = field(default_factory=Counter)  # stage -> wall seconds
    status_counts: Counter = field(default_factory=Counter)
    fallbacks: int = 0
    errors: list[str] = field(default_factory=list)
    replans: int = 0
    seed: list[int] = field(default_factory=list)
    # per MPS call, the formulation's diagnostics (Refinement.info), with its step
    selection: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "scenario_id": self.scenario_id,
            "num_agents": self.num_agents,
            "seconds": {k: round(v, 6) for k, v in sorted(self.seconds.items())},
            "status_counts": dict(sorted(self.status_counts.items())),
            "fallbacks": self.fallbacks,
            "errors": self.errors[:20],
            "num_errors": len(self.errors),
            "replans": self.replans,
            "seed": self.seed,
            **({"selection": self.selection[:_MAX_SELECTION_RECORDS]} if self.selection else {}),
        }


def scenario_seed(seed: int, scenario_id: str) -> list[int]:
    """The entropy of a scenario's random streams: independent of worker and order."""
    return [int(seed) & 0xFFFFFFFF, zlib.crc32(scenario_id.encode())]


def rollout_groups(num_rollouts: int, group: int) -> list[range]:
    size = num_rollouts if group <= 0 else min(group, num_rollouts)
    return [range(s, min(s + size, num_rollouts)) for s in range(0, num_rollouts, size)]


def _append(history: SceneHistory, states: np.ndarray, heading: np.ndarray) -> SceneHistory:
    """Append r executed steps. states: [K, N, r, 4]; heading: [K, N, r]."""
    r = states.shape[2]
    return history.replace(
        step=history.step + r,
        xy=np.concatenate([history.xy, states[..., :2]], axis=2),
        velocity=np.concatenate([history.velocity, states[..., 2:]], axis=2),
        heading=np.concatenate([history.heading, heading], axis=2),
        valid=np.concatenate([history.valid, np.ones(states.shape[:3], bool)], axis=2),
    )


def _constant_velocity(history: SceneHistory, r: int) -> np.ndarray:
    """[K, N, r, 4] constant-velocity continuation of the current state."""
    return constant_velocity(history.current_state, r, history.dt)


def _anchor_states(history: SceneHistory, proposals, r: int) -> np.ndarray:
    """[K, N, r, 4] the first usable candidate's anchors, velocities by differences."""
    valid = proposals.valid & np.isfinite(proposals.anchors).all(axis=(-1, -2))
    j = np.argmax(valid, axis=1)  # [K, N]: first valid candidate per agent
    k_idx, n_idx = np.meshgrid(np.arange(valid.shape[0]), np.arange(valid.shape[2]), indexing="ij")
    anchors = proposals.anchors[k_idx, j, n_idx, :r]  # [K, N, r, 2]
    out = finite_difference_states(np.asarray(anchors, np.float64), history.xy[:, :, -1, :],
                                   history.dt)
    usable = valid[k_idx, j, n_idx]
    return np.where(usable[..., None, None], out, _constant_velocity(history, r))


def _logged_future(scenario: Scenario, agent_index: int, start: int, r: int) -> np.ndarray:
    """[r, 4] logged states after ``start``, holding the last valid one where invalid."""
    tr = scenario.tracks
    out = np.empty((r, 4))
    last = None
    for t in range(start + 1, start + 1 + r):
        if t < tr.num_steps and tr.valid[agent_index, t]:
            last = np.array([tr.x[agent_index, t], tr.y[agent_index, t],
                             tr.vx[agent_index, t], tr.vy[agent_index, t]])
        if last is None:  # not valid since the current step: hold the current state
            c = scenario.current_time_index
            last = np.array([tr.x[agent_index, c], tr.y[agent_index, c], 0.0, 0.0])
            for tt in range(start, c - 1, -1):
                if tt < tr.num_steps and tr.valid[agent_index, tt]:
                    last = np.array([tr.x[agent_index, tt], tr.y[agent_index, tt], 0.0, 0.0])
                    break
        out[t - start - 1] = last
    return out


class Simulator:
    """Runs the closed loop for one scenario with a built proposal model and formulation."""

    def __init__(self, config: RunConfig, proposal_model=None, formulation=None):
        from mps_opt.build import build_formulation
        from mps_opt.proposals.registry import build_proposal

        self.config = config
        fconf = config.formulation_config()
        self.min_speed = fconf.field.min_speed
        self.proposal = proposal_model or build_proposal(config.proposal.name,
                                                         **config.proposal.options)
        self.formulation = formulation or build_formulation(fconf, config.solver_config())

    def _plan(self, history: SceneHistory, rng_prop, rng_sel, r: int, stats: RunStats) -> np.ndarray:
        """One MPS call for all rollouts of the group: [K, N, r, 4] executed states."""
        sim = self.config.sim
        t0 = time.perf_counter()
        proposals = self.proposal.propose(history, sim.horizon, sim.candidates, rng_prop)
        stats.seconds["proposal"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            ref = self.formulation.refine(history, proposals, rng_sel)
        except Exception as e:  # a failing formulation never ends the rollout
            stats.errors.append(f"step {history.step}: {type(e).__name__}: {e}")
            stats.status_counts["exception"] += 1
            stats.fallbacks += history.num_rollouts * history.num_agents
            stats.seconds["refine"] += time.perf_counter() - t0
            return _anchor_states(history, proposals, r)
        stats.seconds["refine"] += time.perf_counter() - t0
        for k, v in ref.seconds.items():
            stats.seconds[f"refine.{k}"] += v
        stats.status_counts.update(ref.status_counts)
        if ref.info:
            stats.selection.append({"step": int(history.step), **ref.info})
        stats.fallbacks += int(ref.fallbacks)
        states = np.asarray(ref.trajectory[:, :, :r], dtype=np.float64)
        bad = ~np.isfinite(states).all(axis=(-1, -2))  # [K, N]
        if bad.any():
            stats.fallbacks += int(bad.sum())
            stats.status_counts["non_finite_output"] += int(bad.sum())
            states = np.where(bad[..., None, None], _anchor_states(history, proposals, r), states)
        return states

    def run(self, scenario: Scenario, progress: Callable[[int], None] | None = None,
            groups: list[int] | None = None) -> tuple[Rollouts, RunStats]:
        """Simulate all rollouts, or only the rollout groups ``groups`` (their rollouts
        in group order), which is how one scenario's rollouts are spread over workers."""
        sim = self.config.sim
        t_start = time.perf_counter()
        agents = sim_agent_indices(scenario)
        all_groups = rollout_groups(sim.rollouts, sim.rollout_group)
        chosen = list(range(len(all_groups))) if groups is None else list(groups)
        N, K, T = len(agents), sum(len(all_groups[g]) for g in chosen), sim.steps
        stats = RunStats(scenario.scenario_id, num_agents=N,
                         seed=scenario_seed(sim.seed, scenario.scenario_id))
        out_xy = np.zeros((K, N, T, 2))
        out_heading = np.zeros((K, N, T))
        out_z = np.zeros((K, N, T))
        sdc_pos = np.flatnonzero(agents == scenario.sdc_index)
        sdc = int(sdc_pos[0]) if len(sdc_pos) else None
        root = np.random.SeedSequence(stats.seed)
        offset = 0
        for g in chosen:
            group = all_groups[g]
            # Streams per group: proposals, world selection, SDC proposals, SDC selection.
            seeds = np.random.SeedSequence(root.entropy, spawn_key=(g,)).spawn(4)
            rng_prop, rng_sel, rng_ego_prop, rng_ego_sel = (np.random.default_rng(s) for s in seeds)
            history = initial_history(scenario, agents, len(group))
            done = 0
            while done < T:
                r = min(sim.replan_every, T - done)
                if N == 0:
                    done += r
                    continue
                states = self._plan(history, rng_prop, rng_sel, r, stats)
                if sdc is not None and sim.ego_policy != "joint":
                    states[:, sdc] = self._ego_states(scenario, history, sdc, r,
                                                      rng_ego_prop, rng_ego_sel, stats)
                t0 = time.perf_counter()
                heading = heading_from_velocity(states[..., 2:], history.current_heading,
                                                self.min_speed)
                history = _append(history, states, heading)
                stats.seconds["append"] += time.perf_counter() - t0
                done += r
                stats.replans += 1
                if progress:
                    progress(r * len(group))
            now = scenario.current_time_index
            rows = slice(offset, offset + len(group))
            out_xy[rows] = history.xy[:, :, now + 1:now + 1 + T]
            out_heading[rows] = history.heading[:, :, now + 1:now + 1 + T]
            out_z[rows] = history.z[:, :, None]
            offset += len(group)
        stats.seconds["total"] = time.perf_counter() - t_start
        heading = (out_heading + np.pi) % (2 * np.pi) - np.pi  # official TTC wants wrapped
        rollouts = Rollouts(scenario.scenario_id, scenario.tracks.object_id[agents],
                            out_xy[..., 0], out_xy[..., 1], out_z, heading)
        return rollouts, stats

    def _ego_states(self, scenario, history, sdc, r, rng_prop, rng_sel, stats) -> np.ndarray:
        """[K, r, 4] the SDC's executed states under ``ego_policy``."""
        policy = self.config.sim.ego_policy
        if policy == "log_replay":
            fut = _logged_future(scenario, int(history.agent_index[sdc]), history.step, r)
            return np.broadcast_to(fut, (history.num_rollouts, r, 4)).copy()
        if policy == "constant_velocity":
            return _constant_velocity(history, r)[:, sdc]
        if policy == "mps":  # a separate MPS call whose draw decides only the SDC
            return self._plan(history, rng_prop, rng_sel, r, stats)[:, sdc]
        raise ValueError(f"unknown ego_policy {policy!r}")


def simulate_scenario(scenario: Scenario, config: RunConfig, **kw) -> tuple[Rollouts, RunStats]:
    return Simulator(config, **kw).run(scenario)

"""The MPS factor graph of one call: candidates prepared in a scene frame, and scored.

:func:`prepare` turns a (SceneHistory, ProposalSet) pair into arrays in the *scene
frame* (world minus a per-scenario origin, so float32 keeps ~1e-5 m), replaces what
cannot be used by a fallback and counts it:

- an agent whose current state is not finite (all-invalid history) is *absent*: it is
  held at its last finite logged position with zero velocity (or the origin) and takes
  no part in any factor;
- a candidate agent whose anchors or goal are not finite, or whose proposal is marked
  invalid, gets constant-velocity anchors from its current state (a fallback).

:class:`Scorer` evaluates every factor per candidate: ``energies(states, batch)`` ->
factor -> [K, J] (weighted, summed over agents and steps), plus the per-agent [K, J, N].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mps_opt.factors.fields import FieldParams
from mps_opt.factors.scoring import field_energies
from mps_opt.factors.smooth import smoothing_energies
from mps_opt.kinematics import constant_velocity, finite_difference_states, heading_from_velocity
from mps_opt.map.road_edges import RoadEdgeIndex, point_index
from mps_opt.problems import SmoothingWeights

FACTOR_TYPES = ("motion", "goal", "linear_motion", "velocity_change", "obstacle", "collision")


@dataclass(frozen=True)
class FactorWeights:
    """The factor weights of one formulation (built from its config: ``from_config``)
    and the step length dt (s)."""

    motion: float
    goal: float
    linear_motion: float
    velocity_change: float
    obstacle: float
    collision: float
    dt: float

    @property
    def smoothing(self) -> SmoothingWeights:
        return SmoothingWeights(self.motion, self.goal, self.linear_motion,
                                self.velocity_change, self.dt)

    @classmethod
    def from_config(cls, weights, dt: float) -> "FactorWeights":
        return cls(weights.motion, weights.goal, weights.linear_motion,
                   weights.velocity_change, weights.obstacle, weights.collision, dt)


@dataclass(frozen=True)
class EdgeSettings:
    """Road-edge sampling of f_O (built from a FieldConfig: ``from_config``)."""

    spacing: float
    neighbors: int
    cell: float

    @classmethod
    def from_config(cls, f) -> "EdgeSettings":
        return cls(f.road_edge_spacing, f.obstacle_neighbors, f.grid_cell)


def field_params(f) -> FieldParams:
    """FieldParams from a FieldConfig."""
    return FieldParams(f.length_scale, f.width_scale, f.cutoff, f.min_speed)


@dataclass(frozen=True)
class CandidateBatch:
    """One MPS call in the scene frame. K rollouts, J candidates, N agents, F steps.

    origin: [2] scene-frame origin (world = frame + origin).
    current: [K, N, 4] s^0 (frame, float64). heading0: [K, N].
    present: [K, N] agent takes part (finite current state).
    anchors: [K, J, N, F, 2] float32 frame; goals: [K, J, N, 2] float32.
    usable: [K, J, N] the proposal was used as given (False: fallback or absent).
    length, width: [N] (m). dt: step (s).
    """

    origin: np.ndarray
    current: np.ndarray
    heading0: np.ndarray
    present: np.ndarray
    anchors: np.ndarray
    goals: np.ndarray
    usable: np.ndarray
    length: np.ndarray
    width: np.ndarray
    dt: float

    @property
    def shape(self) -> tuple[int, int, int, int]:
        K, J, N, F, _ = self.anchors.shape
        return K, J, N, F

    @property
    def fallbacks(self) -> int:
        """Candidate agents (present) whose proposal was replaced."""
        return int((~self.usable & self.present[:, None, :]).sum())

    def finite_difference_states(self) -> np.ndarray:
        """[K, J, N, F, 4] the anchors as states, velocities by finite differences from
        the current position (float32 frame)."""
        return finite_difference_states(self.anchors, self.current[:, None, :, :2], self.dt)


def scene_origin(scenario) -> np.ndarray:
    """[2] a fixed point of the scenario (the SDC at the current step, else 0)."""
    tr = scenario.tracks
    now = scenario.current_time_index
    i = scenario.sdc_index
    if 0 <= i < tr.num_tracks and tr.valid[i, now]:
        p = np.array([tr.x[i, now], tr.y[i, now]])
        if np.isfinite(p).all():
            return p
    return np.zeros(2)


def prepare(history, proposals, dt: float | None = None) -> CandidateBatch:
    """CandidateBatch from a SceneHistory and a ProposalSet (never raises on bad values)."""
    dt = float(history.dt if dt is None else dt)
    origin = scene_origin(history.scenario)
    K, N = history.num_rollouts, history.num_agents
    J, F = proposals.num_samples, proposals.horizon
    cur = np.array(history.current_state, dtype=np.float64).reshape(K, N, 4)
    present = np.isfinite(cur).all(-1)
    if not present.all():  # hold absent agents at their last finite position, v = 0
        xy = np.asarray(history.xy, dtype=np.float64)
        ok = np.isfinite(xy).all(-1) & np.asarray(history.valid, bool)
        last = np.where(ok.any(-1), xy.shape[2] - 1 - np.argmax(ok[..., ::-1], -1), -1)
        held = np.take_along_axis(xy, np.maximum(last, 0)[..., None, None], 2)[:, :, 0]
        held = np.where((last >= 0)[..., None], held, origin)
        cur = np.where(present[..., None], cur, np.concatenate([held, np.zeros_like(held)], -1))
    cur[..., :2] -= origin
    h0 = np.asarray(history.current_heading, dtype=np.float64).reshape(K, N)
    h0 = np.where(np.isfinite(h0), h0, 0.0)
    anchors = np.asarray(proposals.anchors).reshape(K, J, N, F, 2)
    goals = np.asarray(proposals.goals).reshape(K, J, N, 2)
    a = np.empty((K, J, N, F, 2), np.float32)
    _minus_point(anchors, origin, a)
    g = (goals - origin).astype(np.float32)
    usable = np.asarray(proposals.valid, bool) & present[:, None, :]
    usable &= np.isfinite(a.sum((-2, -1))) & np.isfinite(g.sum(-1))
    bad = ~usable
    if bad.any():
        kk, jj, nn = np.nonzero(bad)
        cv = constant_velocity(cur[kk, nn], F, dt).astype(np.float32)
        a[kk, jj, nn] = cv[..., :2]
        g[kk, jj, nn] = cv[:, -1, :2]
    length = np.asarray(history.length, dtype=np.float64)
    width = np.asarray(history.width, dtype=np.float64)
    length = np.where(np.isfinite(length) & (length > 0), length, 1.0)
    width = np.where(np.isfinite(width) & (width > 0), width, 1.0)
    return CandidateBatch(origin, cur, h0, present, a, g, usable, length, width, dt)


def _minus_point(x: np.ndarray, origin: np.ndarray, out: np.ndarray) -> None:
    """out = x - origin for points x [..., 2] and one point origin [2], cast to out's
    dtype. As complex numbers (x + iy) where the layouts allow: one subtraction per point
    instead of a broadcast over its 2 coordinates (about 4x faster, same values)."""
    cplx = {np.float32: np.complex64, np.float64: np.complex128}
    xt, ot = cplx.get(x.dtype.type), cplx.get(out.dtype.type)
    if xt is not None and ot is not None and x.strides[-1] == x.itemsize \
            and out.strides[-1] == out.itemsize:
        o = xt(complex(float(origin[0]), float(origin[1])))
        np.subtract(x.view(xt)[..., 0], o, out=out.view(ot)[..., 0], casting="same_kind")
    else:
        np.subtract(x, origin, out=out, casting="same_kind")


def edge_index(scenario, origin: np.ndarray, settings: EdgeSettings,
               radius: float) -> RoadEdgeIndex:
    """The RoadEdgeIndex of a scenario in the frame at ``origin`` (cached with the road
    map: built once per map and settings)."""
    return point_index(scenario.road_map, origin, settings.spacing, settings.cell,
                       settings.neighbors, radius)


@dataclass
class Scorer:
    """Evaluates every factor of candidates of one scenario (see module docstring)."""

    weights: FactorWeights
    fields: FieldParams
    edges: EdgeSettings
    threads: int = 2
    seconds: dict = field(default_factory=dict)

    def road_index(self, batch: CandidateBatch, scenario) -> RoadEdgeIndex:
        """The scenario's road-edge index in the batch's frame, searched as far as the
        largest agent's field reaches (cached per scenario)."""
        radius = self.fields.cutoff * max(self.fields.length_scale, self.fields.width_scale) \
            * 0.5 * float(max(batch.length.max(), batch.width.max())) + 1.0
        return edge_index(scenario, batch.origin, self.edges, radius)

    def headings(self, states: np.ndarray, batch: CandidateBatch) -> np.ndarray:
        """[K, J, N, F] headings from the velocity direction, held when slow."""
        K, J, N, F = batch.shape
        h0 = np.broadcast_to(batch.heading0[:, None], (K, J, N))
        return heading_from_velocity(states[..., 2:], h0, self.fields.min_speed
                                      ).astype(np.float32)

    def _smooth(self, states, batch, energies=smoothing_energies) -> dict:
        """factor -> [K, J, N] smooth energies by ``energies`` (absent agents: 0)."""
        cur = np.broadcast_to(batch.current[:, None].astype(np.float32),
                              states.shape[:3] + (4,))
        e = energies(states, batch.anchors, batch.goals, cur, self.weights.smoothing)
        pres = batch.present[:, None, :]
        return {k: np.where(pres, v, 0.0) for k, v in e.items()}

    def energies(self, states: np.ndarray, batch: CandidateBatch, scenario,
                 smooth: bool = True, score: bool = True) -> tuple[dict, dict]:
        """(factor -> [K, J] weighted totals, factor -> [K, J, N] per agent).

        states: [K, J, N, F, 4] in the batch's frame. smooth / score: compute the smooth
        factors / f_O and f_C (a skipped factor reports zeros). Compiled kernels,
        parallel over ``threads`` threads (:func:`~mps_opt.factors.scoring.field_energies`
        and :func:`~mps_opt.factors.smooth.smoothing_energies`); :meth:`energies_reference`
        is the same computation in numpy.
        """
        import time

        from mps_opt.compiled import kernel_threads

        K, J, N, F = batch.shape
        per_agent: dict[str, np.ndarray] = {}
        w = self.weights
        t0 = time.perf_counter()
        secs = {}
        with kernel_threads(self.threads):
            if score and N:
                index = self.road_index(batch, scenario)
                t1 = time.perf_counter()
                ob, col = field_energies(states, batch.heading0, batch.length, batch.width,
                                         index, self.fields, batch.present)
                per_agent["obstacle"], per_agent["collision"] = w.obstacle * ob, w.collision * col
                secs["road_index"], secs["fields"] = t1 - t0, time.perf_counter() - t1
            t2 = time.perf_counter()
            if smooth:
                per_agent.update(self._smooth(states, batch))
            secs["smooth_energy"] = time.perf_counter() - t2
        secs["total"] = time.perf_counter() - t0
        self.seconds = secs
        return self._totals(per_agent, (K, J, N))

    def energies_reference(self, states: np.ndarray, batch: CandidateBatch, scenario,
                           smooth: bool = True, score: bool = True) -> tuple[dict, dict]:
        """:meth:`energies` in numpy (headings, f_O and f_C by the reference forms of
        :mod:`mps_opt.factors.scoring`, the smooth factors by
        :func:`~mps_opt.factors.smooth.smoothing_energies_reference`): the tests' oracle."""
        from mps_opt.factors.scoring import (collision_energy_reference,
                                             obstacle_energy_reference)
        from mps_opt.factors.smooth import smoothing_energies_reference

        K, J, N, F = batch.shape
        per_agent: dict[str, np.ndarray] = {}
        w = self.weights
        if score and N:
            h = self.headings(states, batch)
            cs = (np.cos(h), np.sin(h))
            xy = states[..., :2]
            index = self.road_index(batch, scenario)
            per_agent["obstacle"] = w.obstacle * obstacle_energy_reference(
                xy, h, batch.length, batch.width, index, self.fields, batch.present, cs)
            per_agent["collision"] = w.collision * collision_energy_reference(
                xy, h, batch.length, batch.width, self.fields, batch.present, cs)
        if smooth:
            per_agent.update(self._smooth(states, batch, smoothing_energies_reference))
        return self._totals(per_agent, (K, J, N))

    @staticmethod
    def _totals(per_agent: dict, shape: tuple) -> tuple[dict, dict]:
        zeros = np.zeros(shape)
        per_agent = {k: per_agent.get(k, zeros) for k in FACTOR_TYPES}
        totals = {k: v.sum(-1).astype(np.float64) for k, v in per_agent.items()}
        return totals, per_agent

"""Interaction-aware proposals: lane-graph routes driven by the Intelligent Driver Model.

For every vehicle and cyclist of every distinct scene state among the K rollouts (equal
rollouts cost one):

1. Lanes and routes as :mod:`~mps_opt.proposals.lane_graph` finds them (the same lane
   matching, successor routes and first red light / stop sign ahead per route).
2. Parked: an agent slower than ``stopped_speed`` with no lane match, or farther than
   ``parked_lateral`` from every matched lane centre, gets one ``stay`` mode.
3. Predicted paths of all agents (pedestrians included): agents on a lane move along the
   route of their best lane match at their current speed, the others in a straight line
   at their current velocity; agents at rest are a single point. Paths are points every
   ``interaction.path_step`` m, each with its arrival time.
4. Virtual leaders per route of agent i, from the points of every other agent m's path
   that lie on the route ahead of i (on its lanes, or past its end where the route goes
   on straight; lateral offset from the centreline within the two half widths +
   ``lateral_margin``, + ``pedestrian_margin`` for pedestrians), oncoming points (angle
   to the route above ``opposite_heading``) left out. Grouped per (route, m) and
   classified by m's earliest point there:

   - *leader*: m is on the route now, heading along it (angle below ``same_heading``) and
     ahead of i's front. It is predicted at its current speed along the route, braking at
     its current deceleration (up to ``max_leader_decel``) when it is braking now; its rear
     bumper is the leader position.
   - *merging* (heading along the route, reaching it later) or *crossing* (any other
     angle): m reaches the zone at t_m (its first point on the route), i at
     t_i = distance to the zone / max(v_i, ``min_arrival_speed``). i yields when m
     arrives clearly first (t_m < t_i - ``time_margin``), or on a tie when m has right
     of way: m is in the zone already or a pedestrian, or i turns left (heading change
     above ``turn_angle`` before the zone) and m does not, or else m arrives first
     (within ``tie_seconds``: the one coming from the right goes first). An agent
     already in the zone never yields. A yielding agent gets a virtual stopped leader
     ``yield_margin`` before the zone: for a crossing until m has left it (its last
     point there, times ``pedestrian_clear_factor`` for pedestrians) +
     ``clear_buffer``, for ever if m is at rest; for a merge until m merges, then
     moving on at m's speed.
   - a binding stop ahead (a red light, or a stop sign while moving, needing at most
     ``stop_decel`` of braking; a yellow light needing at most ``caution_decel``) is a
     stopped leader at the stop point, so that the box front halts at the line as in
     lane_graph.

   The route's leader at every step is the nearest of them.
5. Longitudinal profiles: the IDM along the route, integrated with the scene's step dt
   over the horizon, vectorized over (scenes, agents, routes, parameter sets)::

       a = a_max [1 - (v / v0)^delta - (s* / s)^2],   s* = s0 + v T + v dv / (2 sqrt(a_max b))

   with s the bumper-to-bumper gap to the leader and dv = v - v_leader. The free-road
   term brakes at most at b (an agent above its desired speed eases off), the total at
   most at b_max; speeds stay >= 0. Each route gets ``param_sets`` parameter sets drawn
   uniformly from the per-type ranges of the preset: the desired speed v0 is a factor of
   the lane's speed limit (``default_speed_limit`` when unknown) or, for the first
   ``current_share`` of the sets of a moving agent, of its current speed; T, a_max, b
   drawn likewise, s0, delta fixed.
6. Anchors: the route centreline at the integrated arc length plus the agent's initial
   offset from the centreline, blended out over the distance the agent covers in
   ``blend_seconds`` at its current speed (at least ``blend_min_distance``), so that an
   agent starting from rest does not slide sideways.
7. Probabilities: lane weight as lane_graph (split evenly over the lane's routes), split
   evenly over the parameter sets; an agent at rest on a lane stays with probability
   1 - ``start_prior`` and starts (the IDM modes) with ``start_prior``; plus one
   constant-velocity mode of weight ``cv_weight``. Each joint sample draws one mode per
   agent independently; log_prob is the sum of the drawn modes' log probabilities.

Pedestrians, other types and moving agents without a lane match: perturbed constant
velocity, as lane_graph. A walking pedestrian whose path a vehicle crosses clearly first
(the case where the vehicle does not yield) waits before it until the vehicle is through.

Defaults live in ``idm.yaml`` beside this module; options given to the constructor
override them key by key and are validated (ConfigError naming the key). Deterministic
for a given generator state.
"""

from __future__ import annotations

import importlib.resources
from typing import Annotated, Any

import numba
import numpy as np
import yaml
from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, ValidationError
from scipy.spatial import cKDTree

from mps_opt.data.types import ObjectType
from mps_opt.errors import ConfigError
from mps_opt.proposals.base import ProposalSet
from mps_opt.proposals.constant_velocity import constant_velocity_anchors
from mps_opt.proposals.lane_graph import (LaneGraphProposal, _group_logsumexp, _interp_routes,
                                          _smoothstep)
from mps_opt.proposals.map_index import MapIndex, map_index
from mps_opt.scene import SceneHistory

_VEH, _PED, _CYC = int(ObjectType.VEHICLE), int(ObjectType.PEDESTRIAN), int(ObjectType.CYCLIST)
_MAX_PATH_POINTS = 160     # per agent: caps the predicted path at 160 x path_step
_LEADER_QUERY_K = 32       # lane points per path point (nearest first)
_SCENE_SHIFT = 1e6         # m: x offset that keeps the scenes apart in one KD-tree


# ------------------------------------------------------------------ options
def _as_range(x: Any) -> Any:
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        return (float(x), float(x))
    return x


def _ordered(r: tuple[float, float]) -> tuple[float, float]:
    if not 0 <= r[0] <= r[1]:
        raise ValueError(f"expected 0 <= lo <= hi, got [{r[0]}, {r[1]}]")
    return r


def _positive(r: tuple[float, float]) -> tuple[float, float]:
    if r[0] <= 0:
        raise ValueError(f"expected 0 < lo <= hi, got [{r[0]}, {r[1]}]")
    return r


Range = Annotated[tuple[float, float], BeforeValidator(_as_range), AfterValidator(_ordered)]
PositiveRange = Annotated[Range, AfterValidator(_positive)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AgentParams(_Strict):
    """IDM parameters of one agent type (see ``idm.yaml``)."""

    v0_limit_factor: Range
    v0_current_factor: Range
    current_share: float = Field(ge=0, le=1)
    T: Range
    s0: float = Field(ge=0)
    a_max: PositiveRange
    b: PositiveRange
    delta: float = Field(gt=0)
    b_max: float = Field(gt=0)
    stop_decel: float = Field(gt=0)
    caution_decel: float = Field(ge=0)


class InteractionParams(_Strict):
    lateral_margin: float = Field(ge=0)
    pedestrian_margin: float = Field(ge=0)
    pedestrian_clear_factor: float = Field(ge=1)
    same_heading: float = Field(gt=0, le=np.pi)
    opposite_heading: float = Field(gt=0, le=np.pi)
    time_margin: float = Field(ge=0)
    tie_seconds: float = Field(ge=0)
    yield_margin: float = Field(ge=0)
    clear_buffer: float = Field(ge=0)
    path_step: float = Field(gt=0)
    min_arrival_speed: float = Field(gt=0)
    turn_angle: float = Field(ge=0)
    max_leader_decel: float = Field(ge=0)


class IDMOptions(_Strict):
    """All options of :class:`IDMProposal`; ``lane_graph`` holds options of the lane
    matching and routes (fields of :class:`LaneGraphProposal`)."""

    param_sets: int = Field(ge=1, le=64)
    cv_weight: float = Field(gt=0, lt=1)
    start_prior: float = Field(gt=0, lt=1)
    blend_seconds: float = Field(ge=0)
    blend_min_distance: float = Field(gt=0)
    stopped_speed: float = Field(ge=0)
    parked_lateral: float = Field(ge=0)
    default_speed_limit: float = Field(gt=0)
    interaction: InteractionParams
    vehicle: AgentParams
    cyclist: AgentParams
    lane_graph: dict[str, Any] = Field(default_factory=dict)


def default_options() -> dict[str, Any]:
    """The shipped defaults (``mps_opt/proposals/idm.yaml``) as a plain dict."""
    text = importlib.resources.files("mps_opt.proposals").joinpath("idm.yaml").read_text()
    return yaml.safe_load(text)


def _merge(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``, nested mappings merged key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _ragged(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(group, position within group) of every element of groups of ``counts`` [G]."""
    counts = np.asarray(counts, dtype=np.int64)
    group = np.repeat(np.arange(len(counts)), counts)
    within = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    return group, within


def _direction(vel: np.ndarray, speed: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """[O, 2] unit direction of motion: the velocity's when faster than 0.2 m/s (as
    :func:`~mps_opt.proposals.constant_velocity.current_direction`), else the heading's."""
    return np.where((speed > 0.2)[:, None], vel / np.maximum(speed, 1e-9)[:, None],
                    np.stack([np.cos(heading), np.sin(heading)], -1))


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


class IDMProposal:
    """See the module docstring. Distances m, speeds m/s, accelerations m/s^2, times s."""

    name = "idm"

    def __init__(self, **options: Any):
        try:
            self.options = IDMOptions.model_validate(_merge(default_options(), options))
        except ValidationError as e:
            err = e.errors()[0]
            key = ".".join(str(x) for x in err["loc"])
            raise ConfigError(f"proposal 'idm': option {key!r}: {err['msg']}") from None
        o = self.options
        try:
            self._lanes = LaneGraphProposal(**{"cv_weight": o.cv_weight, "start_prior": o.start_prior,
                                               "blend_seconds": o.blend_seconds, **o.lane_graph})
        except TypeError as e:
            raise ConfigError(f"proposal 'idm': option 'lane_graph': {e}") from None

    # ------------------------------------------------------------------ main
    def propose(self, history: SceneHistory, horizon: int, num_samples: int,
                rng: np.random.Generator) -> ProposalSet:
        K, N, F, J = history.num_rollouts, history.num_agents, int(horizon), int(num_samples)
        # The draws lane_graph makes, first and of fixed shape; parameter draws follow.
        uniform = rng.random((K, N, J))
        noise = rng.standard_normal((2, K, J, N))
        idx = map_index(history.scenario)
        types = np.asarray(history.agent_type)
        laneish = np.isin(types, (_VEH, _CYC))
        if not laneish.any() or idx.lane_tree is None:
            return self._lanes._assemble(history, F, J, uniform, noise, None)
        # Distinct scene states among the rollouts (all equal at the first replan).
        now = np.concatenate([history.xy[:, :, -1], history.velocity[:, :, -1],
                              history.heading[:, :, -1, None]], -1).reshape(K, -1)
        _, first_k, scene_of = np.unique(now, axis=0, return_index=True, return_inverse=True)
        scene_of = scene_of.reshape(-1)
        modes, waits = self._modes(idx, history, first_k, F, rng)
        kk, nn = np.nonzero(np.broadcast_to(laneish, (K, N)))
        owned = None if modes is None else (kk, nn, scene_of[kk] * N + nn, len(first_k) * N, modes)
        ps = self._lanes._assemble(history, F, J, uniform, noise, owned)
        if waits is not None:
            # Pedestrians walk straight lines from "now": re-timing a line is a gather of
            # its points at the source steps (0 = the current position).
            wo, src = waits
            wk, wn = np.nonzero(np.isin(scene_of[:, None] * N + np.arange(N)[None, :], wo))
            src_kn = src[np.searchsorted(wo, scene_of[wk] * N + wn)]          # [W, F]
            xy0 = history.xy[wk, wn, -1][:, None, None, :]                     # [W, 1, 1, 2]
            step = (ps.anchors[wk, :, wn, -1] - xy0[:, 0]) / F                 # [W, J, 2]
            ps.anchors[wk, :, wn] = xy0 + step[:, :, None, :] * src_kn[:, None, :, None]
            ps.goals[wk, :, wn] = ps.anchors[wk, :, wn, -1]
        return ps

    # ------------------------------------------------------------ the modes
    def _modes(self, idx: MapIndex, history: SceneHistory, first_k: np.ndarray, F: int,
               rng: np.random.Generator):
        """Modes of the owners o = g * N + n (scene g = rollout first_k[g], agent n):
        (owner [M] sorted, log prob [M] normalized per owner, anchors [M, F, 2]), None
        when no owner has a mode; and the pedestrians' waits (see
        :meth:`_pedestrian_waits`)."""
        o_ = self.options
        N, G, dt = history.num_agents, len(first_k), history.dt
        t = dt * np.arange(1, F + 1)
        # Per owner [O]: state at "now".
        pos = history.xy[first_k, :, -1].reshape(-1, 2)
        vel = history.velocity[first_k, :, -1].reshape(-1, 2)
        hdg = history.heading[first_k, :, -1].reshape(-1)
        speed = np.linalg.norm(vel, axis=1)
        accel = _longitudinal_accel(history, first_k).reshape(-1)
        agent = np.tile(np.arange(N), G)
        typ = np.asarray(history.agent_type)[agent]
        length, width = history.length[agent], history.width[agent]
        moving = speed >= o_.stopped_speed
        laneish = np.flatnonzero(np.isin(typ, (_VEH, _CYC)))

        # 1. Lane matches and routes once per distinct agent state.
        state = np.stack([agent[laneish].astype(np.float64), pos[laneish, 0], pos[laneish, 1],
                          vel[laneish, 0], vel[laneish, 1], hdg[laneish]], 1)
        _, u_first, u_of = np.unique(state, axis=0, return_index=True, return_inverse=True)
        u_of = u_of.reshape(-1)
        uo = laneish[u_first]                                  # one owner per distinct state
        U = len(uo)
        matched = self._lanes._match_lanes(idx, pos[uo], vel[uo], hdg[uo], typ[uo])
        if matched is None:
            m_u = m_lane = np.zeros(0, dtype=np.int64)
            m_s0 = m_lw = m_lat = np.zeros(0)
        else:
            m_u, m_lane, m_s0, m_lw, m_lat = matched
        min_lat = np.full(U, np.inf)
        np.minimum.at(min_lat, m_u, np.abs(m_lat))
        # 2. Parked: at rest, off every lane.
        parked_u = ~moving[uo] & (min_lat > o_.parked_lateral)
        keep = ~parked_u[m_u]
        m_u, m_lane, m_s0, m_lw = m_u[keep], m_lane[keep], m_s0[keep], m_lw[keep]
        if len(m_u):
            r_match, r_route, d_stop, stop_kind, _ = self._lanes._route_rows(
                idx, history, m_lane, m_s0, speed[uo][m_u], length[uo][m_u], t)
        else:
            r_match = r_route = stop_kind = np.zeros(0, dtype=np.int64)
            d_stop = np.zeros(0)
        r_u = m_u[r_match]
        r_lw = m_lw[r_match] - np.log(np.bincount(r_match, minlength=len(m_u))[r_match])
        r_s0 = m_s0[r_match]
        # lane_graph clips a look-ahead match at the start of the lane it turns into; here
        # the agent keeps its true place, behind the start (a negative arc length), so that
        # gaps and speeds along the route are those it really has.
        if len(r_route):
            c0 = _route_points(idx, r_route, r_s0[:, None])[:, 0]
            tan0 = _route_points(idx, r_route, r_s0[:, None] + 0.5)[:, 0] - c0
            tan0 /= np.maximum(np.linalg.norm(tan0, axis=1, keepdims=True), 1e-9)
            behind = np.minimum(((pos[uo][r_u] - c0) * tan0).sum(1), 0.0)
            r_arc0 = r_s0 + np.where(r_s0 <= 0.0, behind, 0.0)
        else:
            r_arc0 = r_s0
        d_stop = d_stop + (r_s0 - r_arc0)                      # from the true centre
        r_limit = idx.lane_speed_limit[m_lane[r_match]]
        u_start = np.searchsorted(r_u, np.arange(U))
        u_count = np.bincount(r_u, minlength=U)

        # Expand the rows to owners: row e of owner e_owner is unique row e_row.
        own_u = u_of                                           # laneish owner -> state
        grp, within = _ragged(u_count[own_u])
        e_owner = laneish[grp]
        e_row = u_start[own_u][grp] + within
        E = len(e_owner)

        # 3. Predicted paths of every owner.
        best_row = np.full(len(pos), -1)
        has_route = u_count[own_u] > 0
        best_row[laneish[has_route]] = u_start[own_u][has_route]
        p_owner, p_time, p_xy, p_dir = self._paths(idx, pos, vel, hdg, speed, moving, best_row,
                                                    r_route, r_arc0, F * dt)
        waits = self._pedestrian_waits(N, typ, width, moving, p_owner, p_time, p_xy, p_dir, F, dt)

        # 4. Virtual leaders of every row, then the nearest per step.
        tk = dt * np.arange(F)                                 # times of the IDM updates
        lead_b, lead_v = self._leaders(idx, G, N, e_owner, e_row, r_route, r_arc0, r_limit,
                                       d_stop, stop_kind, pos, hdg, speed, accel, typ, length,
                                       width, moving, p_owner, p_time, p_xy, p_dir, tk)

        # 5. IDM per (row, parameter set).
        P = o_.param_sets
        e_typ = typ[e_owner]
        prm = {k: np.where(e_typ == _CYC, getattr(o_.cyclist, k), getattr(o_.vehicle, k))
               for k in ("s0", "delta", "b_max", "current_share")}
        draws = rng.random((5, E, P))

        def draw(key: str, u: np.ndarray) -> np.ndarray:
            lo = np.where(e_typ == _CYC, getattr(o_.cyclist, key)[0], getattr(o_.vehicle, key)[0])
            hi = np.where(e_typ == _CYC, getattr(o_.cyclist, key)[1], getattr(o_.vehicle, key)[1])
            return lo[:, None] + (hi - lo)[:, None] * u

        v_i = speed[e_owner]
        limit = np.where(r_limit[e_row] > 0, r_limit[e_row], o_.default_speed_limit)
        use_cur = (np.arange(P)[None, :] < np.round(prm["current_share"] * P)[:, None]) \
            & moving[e_owner][:, None]
        v0 = np.where(use_cur, draw("v0_current_factor", draws[0]) * v_i[:, None],
                      draw("v0_limit_factor", draws[1]) * limit[:, None])
        v0 = np.maximum(v0, 0.5)
        T, a_max, b = draw("T", draws[2]), draw("a_max", draws[3]), draw("b", draws[4])
        front0 = r_arc0[e_row] + 0.5 * length[e_owner]
        s_idm = _integrate_idm(v_i, v0, T, a_max, b, prm["s0"], prm["delta"], prm["b_max"],
                               lead_b - front0[:, None], lead_v, dt)     # [E, P, F]

        # 6. Anchors along the routes.
        route_m = np.repeat(r_route[e_row], P)
        s_query = (r_arc0[e_row][:, None, None] + s_idm).reshape(E * P, F)
        center = _route_points(idx, route_m, s_query) if E else np.zeros((0, F, 2))
        c0 = _route_points(idx, r_route[e_row], r_arc0[e_row][:, None])[:, 0] if E else np.zeros((0, 2))
        offset = np.repeat(pos[e_owner] - c0, P, axis=0)
        # The offset fades with the distance travelled, not with time: an agent starting
        # from rest beside the lane centre must not slide sideways (into a parked car).
        blend = np.maximum(v_i * o_.blend_seconds, o_.blend_min_distance)
        w = 1.0 - _smoothstep(s_idm / blend[:, None, None]).reshape(E * P, F)
        m_anchor = center
        m_anchor += offset[:, None, :] * w[:, :, None]
        m_owner = np.repeat(e_owner, P)
        start = np.where(moving[e_owner], 0.0, np.log(o_.start_prior))
        m_logp = np.repeat(r_lw[e_row] + start - np.log(P), P) + np.log1p(-o_.cv_weight)

        # 7. Stay for owners at rest on a lane, constant velocity for every lane owner,
        # a single stay mode for parked owners.
        lane_owner = np.unique(e_owner)
        rest = lane_owner[~moving[lane_owner]]
        parked = laneish[parked_u[own_u]]
        direction = _direction(vel, speed, hdg)
        cv = constant_velocity_anchors(pos[lane_owner], speed[lane_owner], direction[lane_owner], F, dt)
        stay_owner = np.concatenate([rest, parked])
        stay = np.broadcast_to(pos[stay_owner][:, None], (len(stay_owner), F, 2))
        m_owner = np.concatenate([m_owner, lane_owner, stay_owner])
        if not len(m_owner):
            return None, waits
        m_logp = np.concatenate([m_logp, np.full(len(lane_owner), np.log(o_.cv_weight)),
                                 np.full(len(rest), np.log1p(-o_.start_prior) + np.log1p(-o_.cv_weight)),
                                 np.zeros(len(parked))])
        m_anchor = np.concatenate([m_anchor, cv, stay])
        order = np.argsort(m_owner, kind="stable")
        m_owner, m_logp, m_anchor = m_owner[order], m_logp[order], m_anchor[order]
        m_logp = m_logp - _group_logsumexp(m_logp, m_owner, G * N)[m_owner]
        return (m_owner, m_logp, m_anchor), waits

    # ------------------------------------------------------ predicted paths
    def _paths(self, idx, pos, vel, hdg, speed, moving, best_row, r_route, r_s0, horizon_s):
        """Points of every owner's predicted path: (owner [Q], arrival time [Q] (s), xy
        [Q, 2], unit direction [Q, 2]); along the best route's centreline at the current
        speed for owners with one, else straight at the current velocity; one point for
        owners at rest."""
        step = self.options.interaction.path_step
        n_pts = np.where(moving, np.minimum(np.ceil(speed * horizon_s / step), _MAX_PATH_POINTS) + 1, 1)
        owner, k = _ragged(n_pts.astype(np.int64))
        d = k * step
        p_time = d / np.maximum(speed[owner], 1e-9)
        direction = _direction(vel, speed, hdg)
        xy = pos[owner] + direction[owner] * d[:, None]
        dirs = direction[owner].copy()
        on = (best_row[owner] >= 0) & moving[owner]
        if on.any():
            row = best_row[owner[on]]
            s = (r_s0[row] + d[on])[:, None]
            a = _route_points(idx, r_route[row], s)[:, 0]
            b = _route_points(idx, r_route[row], s + 0.5)[:, 0]
            tan = b - a
            xy[on] = a
            dirs[on] = tan / np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
        return owner, p_time, xy, dirs

    def _pairs(self, idx, G, N, e_owner, e_row, r_route, r_s0, length, width, p_owner, p_xy,
               p_dir, reach):
        """Path points near the rows' routes, oncoming ones left out: (path point [Q],
        row [Q], distance ahead of i's front along the route [Q] (m), lateral offset from
        the route [Q] (m), cos of the angle path / route [Q], route direction [Q] (rad)).

        On the route's lanes: path points near lane points (nearest lane point per lane),
        joined with the rows whose route holds that lane in the same scene. Past the
        route's end (routes are extended straight, as lane_graph's anchors): path points
        near that ray."""
        it = self.options.interaction
        E, L = len(e_owner), len(idx.lane_ids)
        r_max = float(width.max(initial=0.0)) + max(it.lateral_margin, it.pedestrian_margin)
        ok_len = len(idx.pt_xy)
        kq = min(_LEADER_QUERY_K, ok_len)
        # (both cores: the query points are split between threads, the same answers)
        dist, pt = idx.lane_tree.query(p_xy, k=kq, distance_upper_bound=r_max, workers=2)
        dist, pt = dist.reshape(len(p_xy), kq), pt.reshape(len(p_xy), kq)
        qp, qk = np.nonzero(pt < ok_len)
        pt = pt[qp, qk]
        lane = idx.pt_lane[pt]
        _, first = np.unique(qp * L + lane, return_index=True)   # row-major: nearest first
        qp, pt, lane = qp[first], pt[first], lane[first]
        tan = idx.pt_tangent[pt]
        rel = p_xy[qp] - idx.pt_xy[pt]
        s_lane = idx.pt_s[pt] + (rel * tan).sum(1)
        lat = np.abs(tan[:, 0] * rel[:, 1] - tan[:, 1] * rel[:, 0])
        cos = (p_dir[qp] * tan).sum(1)
        keep = cos > np.cos(it.opposite_heading)
        qp, lane, s_lane, lat, cos, tan = qp[keep], lane[keep], s_lane[keep], lat[keep], cos[keep], tan[keep]

        # Join with the rows' route lanes on (scene, lane).
        used, ru = np.unique(r_route[e_row], return_inverse=True)
        ru = ru.reshape(-1)
        routes = [idx.routes[r] for r in used]
        rl_count = np.array([len(r.lanes) for r in routes], dtype=np.int64)
        rl_lane = np.concatenate([np.asarray(r.lanes, dtype=np.int64) for r in routes]) \
            if routes else np.zeros(0, dtype=np.int64)
        rl_start = np.concatenate([r.lane_start_s for r in routes]) if routes else np.zeros(0)
        rl_off = np.cumsum(rl_count) - rl_count
        x_e, x_w = _ragged(rl_count[ru])
        x_i = rl_off[ru][x_e] + x_w
        x_key = (e_owner[x_e] // N) * L + rl_lane[x_i]
        order = np.argsort(x_key, kind="stable")
        x_key, x_e, x_start = x_key[order], x_e[order], rl_start[x_i][order]
        q_key = (p_owner[qp] // N) * L + lane
        lo = np.searchsorted(x_key, q_key, "left")
        hi = np.searchsorted(x_key, q_key, "right")
        pq, pw = _ragged(hi - lo)
        px = lo[pq] + pw
        pe = x_e[px]
        front = r_s0[e_row] + 0.5 * length[e_owner]                  # [E] arc of i's front
        out = [(qp[pq], pe, x_start[px] + s_lane[pq] - front[pe], lat[pq], cos[pq],
                np.arctan2(tan[pq, 1], tan[pq, 0]))]

        # Past the route's end: ray points every path_step per route (as far as its rows
        # look), matched to path points by distance, joined with the rows on (scene, route).
        if E and routes:
            step = it.path_step
            u_len = np.array([r.length for r in routes])
            u_end = np.stack([r.points[-1] for r in routes])
            u_tan = np.stack([r.end_tangent for r in routes])
            beyond = np.zeros(len(routes))
            np.maximum.at(beyond, ru, r_s0[e_row] + reach - u_len[ru])
            n_ray = np.where(beyond > 0, np.minimum(np.ceil(beyond / step), _MAX_PATH_POINTS) + 1, 0)
            ray_u, ray_k = _ragged(n_ray.astype(np.int64))
            if len(ray_u):
                ray_xy = u_end[ray_u] + u_tan[ray_u] * (ray_k * step)[:, None]
                near = cKDTree(ray_xy).sparse_distance_matrix(
                    cKDTree(p_xy), r_max + 0.5 * step, output_type="ndarray")
                ri, rp = near["i"].astype(np.int64), near["j"].astype(np.int64)
                nu = ray_u[ri]
                # One pair per (route, point): the one of the nearest ray sample; ahead of
                # the route's end and not oncoming (one compiled pass, see _ray_pass).
                along, lat_r, cos_r, keep = _ray_pairs(ri, rp, nu, ray_k, n_ray, p_xy, p_dir,
                                                       u_end, u_tan, step,
                                                       np.cos(it.opposite_heading))
                nu, rp, along, lat_r, cos_r = nu[keep], rp[keep], along[keep], lat_r[keep], cos_r[keep]
                U = len(routes)
                e_key = (e_owner // N) * U + ru
                order = np.argsort(e_key, kind="stable")
                e_key, e_sorted = e_key[order], order
                q_key = (p_owner[rp] // N) * U + nu
                lo = np.searchsorted(e_key, q_key, "left")
                hi = np.searchsorted(e_key, q_key, "right")
                rq, rw = _ragged(hi - lo)
                re = e_sorted[lo[rq] + rw]
                nu_q = nu[rq]
                out.append((rp[rq], re, u_len[nu_q] + along[rq] - front[re], lat_r[rq], cos_r[rq],
                            np.arctan2(u_tan[nu_q, 1], u_tan[nu_q, 0])))
        return tuple(np.concatenate(col) for col in zip(*out))

    # ------------------------------------------------------- pedestrians wait
    def _pedestrian_waits(self, N, typ, width, moving, p_owner, p_time, p_xy, p_dir, F, dt):
        """Walking pedestrians wait for a vehicle that crosses their path (an angle above
        ``same_heading`` either way) and reaches it clearly first
        (``time_margin`` before them) and is still there when they arrive (until it left
        + ``clear_buffer``; a vehicle at rest, for ever): half a second before their path
        meets the vehicle's, until it is clear. (owners [W] sorted, source step [W, F]:
        the step of the pedestrian's straight line shown at steps 1..F) or None."""
        it = self.options.interaction
        ped = np.flatnonzero((typ[p_owner] == _PED) & moving[p_owner])
        veh = np.flatnonzero(np.isin(typ[p_owner], (_VEH, _CYC)))
        if not len(ped) or not len(veh):
            return None
        shift = lambda pt: np.stack([(p_owner[pt] // N) * _SCENE_SHIFT, np.zeros(len(pt))], -1)  # noqa: E731
        near = cKDTree(p_xy[ped] + shift(ped)).sparse_distance_matrix(
            cKDTree(p_xy[veh] + shift(veh)), float(width.max()) + it.pedestrian_margin,
            output_type="ndarray")
        a, b = ped[near["i"]], veh[near["j"]]
        pa, pb = p_owner[a], p_owner[b]
        # A moving vehicle: the distance at which it considers the pedestrian (so that
        # the two sides agree on who goes first); one at rest: only the boxes touching
        # (pedestrians walk past parked cars).
        ok = near["v"] <= 0.5 * (width[pa] + width[pb]) + np.where(moving[pb], it.pedestrian_margin, 0.0)
        # Crossing paths only: a pedestrian walking along the road does not wait.
        ok &= np.abs((p_dir[a] * p_dir[b]).sum(1)) < np.cos(it.same_heading)
        a, b, pa, pb = a[ok], b[ok], pa[ok], pb[ok]
        if not len(a):
            return None
        key = pa * len(typ) + pb
        order = np.argsort(key, kind="stable")
        a, b, pa, pb, key = a[order], b[order], pa[order], pb[order], key[order]
        head = np.flatnonzero(np.concatenate([[True], np.diff(key) != 0]))
        t1 = np.minimum.reduceat(p_time[a], head)
        t2_in = np.minimum.reduceat(p_time[b], head)
        t2_out = np.where(moving[pb[head]], np.maximum.reduceat(p_time[b], head), np.inf)
        wait = (t1 > 0) & (t2_in < t1 - it.time_margin) & (t2_out + it.clear_buffer > t1)
        if not wait.any():
            return None
        # Per pedestrian the conflict it meets first.
        wp, t1, release = pa[head][wait], t1[wait], t2_out[wait] + it.clear_buffer
        order = np.lexsort((t1, wp))
        wp, t1, release = wp[order], t1[order], release[order]
        first = np.concatenate([[True], np.diff(wp) != 0])
        wp, t1, release = wp[first], t1[first], release[first]
        f_stop = np.clip(np.floor((t1 - 0.5) / dt), 0, F)
        f_go = np.clip(np.ceil(np.minimum(release, 2 * F * dt) / dt), f_stop, F)
        f = np.arange(1, F + 1)[None, :]
        src = np.where(f <= f_stop[:, None], f,
                       np.where(f <= f_go[:, None], f_stop[:, None], f - (f_go - f_stop)[:, None]))
        return wp, src.astype(np.float64)

    # ------------------------------------------------------- virtual leaders
    def _leaders(self, idx, G, N, e_owner, e_row, r_route, r_s0, r_limit, d_stop, stop_kind,
                 pos, hdg, speed, accel, typ, length, width, moving, p_owner, p_time, p_xy,
                 p_dir, tk):
        """Nearest virtual leader per row and IDM step: (rear bumper arc length [E, F]
        (m, inf: none), speed [E, F] (m/s))."""
        it = self.options.interaction
        E, F = len(e_owner), len(tk)
        ent_e, ent_b, ent_v = [], [], []
        # How far ahead a row looks (m from i's centre): past what it can cover.
        limit = np.where(r_limit[e_row] > 0, r_limit[e_row], self.options.default_speed_limit)
        reach = tk[-1] * np.maximum(speed[e_owner] + 3.0, 1.2 * limit) + 10.0

        # Stop lines: a stopped leader at the stop point, shifted by s0 so that the box
        # front comes to rest at the line (IDM keeps s0 to a leader at rest).
        e_typ = typ[e_owner]
        sec = lambda k: np.where(e_typ == _CYC, getattr(self.options.cyclist, k),  # noqa: E731
                                 getattr(self.options.vehicle, k))
        v_i = speed[e_owner]
        ds = d_stop[e_row]
        kind = stop_kind[e_row]
        need = v_i ** 2 / np.maximum(2 * np.maximum(ds, 0.0), 0.2)
        binding = np.isfinite(ds) & (((kind == 1) & (need <= sec("stop_decel")))
                                     | ((kind == 3) & moving[e_owner] & (need <= sec("stop_decel")))
                                     | ((kind == 2) & (need <= sec("caution_decel"))))
        sb = np.flatnonzero(binding)
        ent_e.append(sb)
        stop_b = r_s0[e_row[sb]] + ds[sb] + 0.5 * length[e_owner[sb]] + sec("s0")[sb]
        ent_b.append(np.broadcast_to(stop_b[:, None], (len(sb), F)))
        ent_v.append(np.zeros((len(sb), F)))

        pp, pe, ahead, lat, cos, rdir = self._pairs(idx, G, N, e_owner, e_row, r_route, r_s0,
                                                    length, width, p_owner, p_xy, p_dir, reach)
        pm, pi = p_owner[pp], e_owner[pe]
        tol = 0.5 * (width[pi] + width[pm]) + np.where(typ[pm] == _PED, it.pedestrian_margin,
                                                       it.lateral_margin)
        # Points up to 30 m behind i are kept to recognize agents following i on its route.
        keep = (pm != pi) & (lat <= tol) & (ahead > -(length[pi] + 30.0)) & (ahead < reach[pe])
        pp, pe, pm, ahead, cos, rdir = pp[keep], pe[keep], pm[keep], ahead[keep], cos[keep], rdir[keep]
        ptime = p_time[pp]

        # Group per (row, other owner): the earliest point decides the kind; the zone is
        # made of the points not behind i's rear.
        gkey = pe.astype(np.int64) * (G * N) + pm
        order = np.lexsort((ptime, gkey))
        gkey, pp, pe, pm, ahead, cos, rdir, ptime = (
            a[order] for a in (gkey, pp, pe, pm, ahead, cos, rdir, ptime))
        head = np.flatnonzero(np.concatenate([[True], np.diff(gkey) != 0])) if len(gkey) else np.zeros(0, np.int64)
        if len(head):
            ge, gm, gp = pe[head], pm[head], pp[head]
            t_first, ahead_first, g_cos = ptime[head], ahead[head], cos[head]
            gi = e_owner[ge]
            zone = ahead >= -length[e_owner[pe]]
            ahead_min = np.minimum.reduceat(np.where(zone, ahead, np.inf), head)
            t_in = np.minimum.reduceat(np.where(zone, ptime, np.inf), head)
            t_out = np.where(moving[gm], np.maximum.reduceat(np.where(zone, ptime, -np.inf), head), np.inf)
            # Pedestrians' own samples walk slower or faster than predicted: they keep
            # the zone longer.
            t_out = np.where(typ[gm] == _PED, t_out * it.pedestrian_clear_factor, t_out)
            same = g_cos >= np.cos(it.same_heading)
            front0 = r_s0[e_row[ge]] + 0.5 * length[gi]
            # On i's route heading along it: ahead of i's front now (a leader), or behind /
            # beside i (following it: ignored), or joining it later ahead of i (merging).
            leader = same & (t_first == 0) & (ahead_first > 0)
            follows = same & ((ahead_first <= 0) | (t_first == 0))
            t_i = ahead_min / np.maximum(speed[gi], it.min_arrival_speed)
            i_left = _wrap(rdir[head] - hdg[gi]) > it.turn_angle
            m_left = _wrap(np.arctan2(p_dir[gp, 1], p_dir[gp, 0]) - hdg[gm]) > it.turn_angle
            # Equal arrivals (within tie_seconds): the agent coming from the right goes first.
            rel = pos[gm] - pos[gi]
            m_right = np.cos(hdg[gi]) * rel[:, 1] - np.sin(hdg[gi]) * rel[:, 0] < 0
            with np.errstate(invalid="ignore"):
                first_in = (t_in < t_i - it.tie_seconds) | ((np.abs(t_in - t_i) <= it.tie_seconds) & m_right)
            ped = typ[gm] == _PED
            m_prio = (t_in == 0) | ped | (i_left & ~m_left) | ((i_left == m_left) & first_in)
            with np.errstate(invalid="ignore"):   # inf - inf where no zone point: no yield
                yields = ~follows & np.isfinite(ahead_min) & (ahead_min > 0) & (
                    (t_in < t_i - it.time_margin) | ((np.abs(t_in - t_i) <= it.time_margin) & m_prio))

            # Leaders: rear bumper at constant speed along the route, braking extrapolated.
            a = np.flatnonzero(leader)
            v_l = speed[gm[a]] * np.clip(g_cos[a], 0.0, 1.0)
            dec = np.clip(-accel[gm[a]], 0.0, it.max_leader_decel)
            t_stop = np.where(dec > 0, v_l / np.maximum(dec, 1e-9), np.inf)
            tt = np.minimum(tk[None, :], t_stop[:, None])
            x_l = v_l[:, None] * tt - 0.5 * dec[:, None] * tt * tt
            ent_e.append(ge[a])
            ent_b.append(front0[a, None] + ahead_first[a, None] - 0.5 * length[gm[a], None] + x_l)
            ent_v.append(v_l[:, None] - dec[:, None] * tt)
            # Merging agents i yields to: stopped at the merge point, then at their speed.
            mg = np.flatnonzero(yields & same)
            after = np.maximum(tk[None, :] - t_in[mg, None], 0.0)
            ent_e.append(ge[mg])
            ent_b.append(front0[mg, None] + ahead_first[mg, None] - 0.5 * length[gm[mg], None]
                         + speed[gm[mg], None] * after)
            ent_v.append(np.where(tk[None, :] >= t_in[mg, None], speed[gm[mg], None], 0.0))
            # Crossing agents i yields to: a stopped leader before the zone until it is clear.
            cr = np.flatnonzero(yields & ~same)
            blocked = tk[None, :] < (t_out[cr] + it.clear_buffer)[:, None]
            ent_e.append(ge[cr])
            ent_b.append(np.where(blocked, (front0[cr] + ahead_min[cr] - it.yield_margin)[:, None], np.inf))
            ent_v.append(np.zeros((len(cr), F)))

        # Nearest leader per (row, step).
        ent_e = np.concatenate(ent_e)
        lead_b = np.full((E, F), np.inf)
        lead_v = np.zeros((E, F))
        if len(ent_e):
            ent_b, ent_v = np.concatenate(ent_b), np.concatenate(ent_v)
            order = np.argsort(ent_e, kind="stable")
            ent_e, ent_b, ent_v = ent_e[order], ent_b[order], ent_v[order]
            rows, start = np.unique(ent_e, return_index=True)
            b_min = np.minimum.reduceat(ent_b, start, axis=0)
            grp = np.searchsorted(rows, ent_e)
            v_sel = np.where(ent_b == b_min[grp], ent_v, np.inf)
            v_min = np.minimum.reduceat(v_sel, start, axis=0)
            lead_b[rows] = b_min
            lead_v[rows] = np.where(np.isfinite(b_min), v_min, 0.0)
        return lead_b, lead_v


def _ray_pairs(ri, rp, nu, ray_k, n_ray, p_xy, p_dir, u_end, u_tan, step, cos_min):
    """For the (ray sample ri, path point rp) pairs within reach, on route nu's straight
    extension: (along [Q] distance past the route's end, lateral offset [Q], cos of the
    angle path / route [Q], keep [Q]: the pair of the ray sample nearest to the point,
    ahead of the end, cos above cos_min)."""
    Q = len(ri)
    out = np.empty((3, Q))
    keep = np.empty(Q, bool)
    if Q:
        from mps_opt.compiled import launch

        f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
        launch(_ray_pass, (ri, rp, nu, np.ascontiguousarray(ray_k, np.int64),
                           np.ascontiguousarray(n_ray, np.float64), f64(p_xy), f64(p_dir),
                           f64(u_end), f64(u_tan), float(step), float(cos_min), out, keep))
    return out[0], out[1], out[2], keep


@numba.njit(cache=True, parallel=True)
def _ray_pass(ri, rp, nu, ray_k, n_ray, p_xy, p_dir, u_end, u_tan, step, cos_min, out, keep):
    """:func:`_ray_pairs` per pair, in place in out [3, Q] and keep [Q]: the float64
    operations of the array form (rel = p - end; along = rel . tan; round half to even,
    clip to the samples, compare with the pair's sample), in its order."""
    for q in numba.prange(len(ri)):
        u = nu[q]
        p = rp[q]
        tx = u_tan[u, 0]
        ty = u_tan[u, 1]
        rx = p_xy[p, 0] - u_end[u, 0]
        ry = p_xy[p, 1] - u_end[u, 1]
        along = rx * tx + ry * ty
        k = min(max(np.rint(along / step), 0.0), n_ray[u] - 1.0)
        c = p_dir[p, 0] * tx + p_dir[p, 1] * ty
        out[0, q] = along
        out[1, q] = abs(tx * ry - ty * rx)
        out[2, q] = c
        keep[q] = (k == ray_k[ri[q]]) and along >= 0 and c > cos_min


def _route_points(idx: MapIndex, route: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points [M, F, 2] at arc lengths s [M, F] (m) along routes [M], as lane_graph's
    ``_interp_routes``, except that s < 0 lies before the start, straight back along the
    first tangent."""
    out = _interp_routes(idx, route, s)            # clips s < 0 to the start
    rows, cols = np.nonzero(s < 0)
    if len(rows):
        used, inv = np.unique(route[rows], return_inverse=True)
        start = np.stack([idx.routes[r].grid[1] - idx.routes[r].grid[0] for r in used])
        start /= np.maximum(np.linalg.norm(start, axis=1, keepdims=True), 1e-9)
        out[rows, cols] += s[rows, cols][:, None] * start[inv.reshape(-1)]
    return out


def _longitudinal_accel(history: SceneHistory, first_k: np.ndarray, steps: int = 5) -> np.ndarray:
    """[G, N] change of speed over the last ``steps`` history steps per second (m/s^2),
    0 where the history is shorter or not valid."""
    H = history.xy.shape[2]
    if H <= steps:
        return np.zeros((len(first_k), history.num_agents))
    v = np.linalg.norm(history.velocity[first_k][:, :, [-1 - steps, -1]], axis=-1)
    ok = history.valid[first_k][:, :, [-1 - steps, -1]].all(-1)
    return np.where(ok, (v[..., 1] - v[..., 0]) / (steps * history.dt), 0.0)


def _integrate_idm(v_init, v0, T, a_max, b, s0, delta, b_max, gap0, v_lead, dt):
    """Arc length travelled [E, P, F] (m) under the IDM. v_init [E] (m/s); v0, T, a_max,
    b [E, P]; s0, delta, b_max [E]; gap0 [E, F] leader rear minus the agent's initial
    front position at each step (m, inf: no leader), v_lead [E, F] (m/s); dt (s).
    Ballistic update: a speed that would turn negative within the step stops the agent
    there. One compiled pass over (row, parameter set), steps in order (:func:`_idm_pass`)."""
    E, P = v0.shape
    F = gap0.shape[1]
    out = np.empty((E, P, F))
    if E and P and F:
        from mps_opt.compiled import launch

        f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
        root = 2.0 * np.sqrt(a_max * b)
        quartic = bool(np.all(delta == 4.0))   # the usual exponent: two squarings, no pow
        launch(_idm_pass, (f64(v_init), f64(v0), f64(T), f64(a_max), f64(b), f64(root),
                           f64(s0), f64(delta), f64(b_max), f64(gap0), f64(v_lead),
                           float(dt), quartic, out))
    return out


@numba.njit(cache=True, parallel=True)
def _idm_pass(v_init, v0, T, a_max, b, root, s0, delta, b_max, gap0, v_lead, dt, quartic,
              out):
    """:func:`_integrate_idm` in place in out [E, P, F], the float64 operations of its
    array form (kept in the tests) in their order, one (row, parameter set) at a time."""
    E, P = v0.shape
    F = gap0.shape[1]
    for e in numba.prange(E):
        for p in range(P):
            s = 0.0
            v = v_init[e]
            for k in range(F):
                gap = gap0[e, k] - s
                dv = v - v_lead[e, k]
                s_star = s0[e] + max(v * T[e, p] + v * dv / root[e, p], 0.0)
                r = v / v0[e, p]
                if quartic:
                    r *= r
                    r *= r
                else:
                    r = r ** delta[e]
                free = max(a_max[e, p] * (1.0 - r), -b[e, p])
                # No leader: gap = inf, so the interaction term is s_star / inf = 0.
                inter = s_star / max(gap, 0.1)
                inter *= inter
                acc = max(free - a_max[e, p] * inter, -b_max[e])
                v_new = v + acc * dt
                if v_new < 0:
                    ds = 0.5 * v * v / max(-acc, 1e-9)
                else:
                    ds = 0.5 * (v + v_new) * dt
                v = max(v_new, 0.0)
                s = s + ds
                out[e, p, k] = s

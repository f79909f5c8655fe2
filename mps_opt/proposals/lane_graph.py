"""Lane-graph proposals: follow successor lanes with a few speed profiles.

For every vehicle and cyclist (one per distinct state across rollouts, so identical
rollouts cost one):

1. Lanes consistent with the agent: lane points within ``match_radius`` m of its
   position, or of its look-ahead point (position + velocity x ``lookahead_seconds``, cost
   + ``lookahead_penalty``: the lane it is changing or turning into), whose tangent is
   within ``heading_tolerance`` rad of the box heading; per lane the best match, at most
   ``max_lanes`` lanes by fit cost ``(lateral / lateral_scale)^2 + (heading error /
   heading_scale)^2``. Vehicles skip bike lanes.
2. Routes: depth-first enumeration of ``exit_lanes`` from each matched lane until the
   route covers the distance the fastest profile travels in the horizon (at most
   ``max_routes`` per lane, cached per scenario). Past a dead end the route is extended
   straight along its last tangent.
3. Speed profiles along the route (arc length s(t), constant accelerations):
   ``keep`` (current speed), ``speed_up`` (+1.5 m/s^2 toward the lane's speed limit),
   ``slow`` (-1.0 m/s^2 to half speed), ``brake`` (-3 m/s^2 to rest), ``stop_at_line``
   (constant deceleration to stop the box front at the first red light / stop sign on the
   route: a lane of the route in state STOP / ARROW_STOP / FLASHING_STOP at
   ``history.step``, at its stop point, or CAUTION / ARROW_CAUTION as a likely stop, or a
   stop sign controlling a lane of the route), ``stay`` (agents slower than 0.5 m/s).
   ``ease_up`` (+0.5 m/s^2), ``ease_off`` (-0.4 m/s^2 to 0.6 x speed). Stopped agents
   get ``stay`` (prior 1 - start_prior) and ``speed_up`` (start, start_prior) only.
4. Anchors: the route centerline at s0 + s(t) plus the agent's initial offset from the
   centerline, blended out with a smoothstep over ``blend_seconds``, so anchors start at
   the agent's true position and end on the lane.
5. Probabilities: lane weight ~ exp(-cost / 2) normalized over the matched lanes, split
   evenly over its routes, times a per-profile prior (crossing a red stop line, or a stop
   sign while still moving, x0.05; at rest at a stop sign an agent may start),
   plus a constant-velocity mode of weight ``cv_weight``. Each joint sample draws one mode
   per agent independently; log_prob is the sum of the drawn modes' log probabilities.

Pedestrians, other types and agents without a lane match walk / drive with perturbed
constant velocity (Gaussian speed and heading noise; their log density enters log_prob).
Deterministic for a given generator state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from mps_opt.data.types import ObjectType, SignalState
from mps_opt.proposals.base import ProposalSet
from mps_opt.proposals.constant_velocity import constant_velocity_anchors, current_direction
from mps_opt.proposals.map_index import GRID_STEP, MapIndex, map_index, project_on_route
from mps_opt.scene import SceneHistory

_LOG_2PI = float(np.log(2 * np.pi))
_RED = (int(SignalState.STOP), int(SignalState.ARROW_STOP), int(SignalState.FLASHING_STOP))
_CAUTION = (int(SignalState.CAUTION), int(SignalState.ARROW_CAUTION))
_BIKE_LANE = 3
# Profiles, in column order of the profile arrays.
PROFILES = ("keep", "speed_up", "slow", "brake", "stop_at_line", "stay", "ease_up", "ease_off")
_KEEP, _UP, _SLOW, _BRAKE, _STOP, _STAY, _EASE_UP, _EASE_OFF = range(8)
# Unnormalized prior per profile for a moving agent (stop_at_line set per stop kind).
_PRIOR = np.array([0.25, 0.1, 0.15, 0.05, 0.0, 0.8, 0.15, 0.2])
_STOPPED_SPEED = 0.5  # m/s


def _ramp(v0: np.ndarray, accel: np.ndarray, v_target: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Arc length [..., F] of a constant acceleration ``accel`` [...] (m/s^2, either sign)
    from v0 until v_target, then constant speed. t: [F] (s)."""
    a = accel[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where(a != 0, (v_target[..., None] - v0[..., None]) / a, 0.0)
    tau = np.clip(tau, 0.0, None)
    tt = np.minimum(t, tau)
    s = v0[..., None] * tt + 0.5 * a * tt * tt
    return s + np.maximum(t - tau, 0.0) * v_target[..., None]


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


@dataclass
class LaneGraphProposal:
    """See the module docstring. Distances m, speeds m/s, angles rad, times s."""

    match_radius: float = 3.5
    heading_tolerance: float = 1.0
    lateral_scale: float = 1.5
    lookahead_seconds: float = 1.5
    lookahead_penalty: float = 1.0
    heading_scale: float = 0.5
    max_lanes: int = 3
    max_routes: int = 6
    blend_seconds: float = 1.5
    cv_weight: float = 0.05
    pedestrian_speed_noise: float = 0.4
    pedestrian_heading_noise: float = 0.3
    unmatched_speed_noise: float = 0.15
    unmatched_heading_noise: float = 0.1
    start_prior: float = 0.2
    name: str = "lane_graph"

    # ------------------------------------------------------------------ main
    def propose(self, history: SceneHistory, horizon: int, num_samples: int,
                rng: np.random.Generator) -> ProposalSet:
        K, N, F, J = history.num_rollouts, history.num_agents, int(horizon), int(num_samples)
        dt = history.dt
        # Draws of fixed shape, so the result depends on the seed only.
        uniform = rng.random((K, N, J))
        noise = rng.standard_normal((2, K, J, N))

        xy = history.xy[:, :, -1]
        heading = history.heading[:, :, -1]
        types = np.asarray(history.agent_type)
        laneish = np.isin(types, (int(ObjectType.VEHICLE), int(ObjectType.CYCLIST)))

        # --- lane modes for vehicles / cyclists, once per distinct agent state
        idx = map_index(history.scenario)
        kk, nn = np.nonzero(np.broadcast_to(laneish, (K, N)))
        owned = None
        if len(kk) and idx.lane_tree is not None:
            state = np.stack([nn.astype(np.float64), xy[kk, nn, 0], xy[kk, nn, 1],
                              history.velocity[kk, nn, -1, 0], history.velocity[kk, nn, -1, 1],
                              heading[kk, nn]], 1)
            uniq, inverse = np.unique(state, axis=0, return_inverse=True)
            inverse = inverse.reshape(-1)
            un = uniq[:, 0].astype(np.int64)
            modes = self._lane_modes(idx, history, uniq[:, 1:3], uniq[:, 3:5], uniq[:, 5],
                                     types[un], history.length[un], F, dt)
            if modes is not None:
                owned = (kk, nn, inverse, len(uniq), modes)
        return self._assemble(history, F, J, uniform, noise, owned)

    def _assemble(self, history: SceneHistory, F: int, J: int, uniform: np.ndarray,
                  noise: np.ndarray, owned) -> ProposalSet:
        """The ProposalSet from a mode table and the draws.

        uniform: [K, N, J] in [0, 1), noise: [2, K, J, N] standard normal (drawn first, so
        the result depends on the seed only). owned: None, or (kk, nn [R] the (rollout,
        agent) pairs that may own modes, inverse [R] their owner ids in [0, U), U, (agent
        [M] owner ids sorted, log prob [M] normalized per owner, anchors [M, F, 2])).
        Each (k, n, j) of an owner with modes draws one of them by inverse CDF; every other
        (k, n) walks / drives with perturbed constant velocity.
        """
        K, N = history.num_rollouts, history.num_agents
        dt = history.dt
        speed, direction = current_direction(history)           # [K, N], [K, N, 2]
        xy = history.xy[:, :, -1]
        types = np.asarray(history.agent_type)

        # Every (k, n, j) picks one row of a table of trajectories (lane modes, then
        # perturbed constant velocity rows); one np.take writes the [K, N, J, F, 2]
        # output, returned as a transposed view [K, J, N, F, 2].
        per_agent = np.zeros((K, N, J))
        use_lane = np.zeros((K, N), dtype=bool)
        pick_all = np.zeros((K, N, J), dtype=np.int64)
        tables = []
        if owned is not None:
            kk, nn, inverse, num_owners, (m_agent, m_logp, m_anchor) = owned
            has = np.zeros(num_owners, dtype=bool)
            has[m_agent] = True
            sel = has[inverse]                                   # rows of (kk, nn)
            kk, nn, inv = kk[sel], nn[sel], inverse[sel]
            # Inverse-CDF draw per (k, n, j) among that owner's modes (offset trick:
            # the CDF of owner u lives in (u, u + 1]).
            p = np.exp(m_logp)
            start = np.searchsorted(m_agent, np.arange(num_owners))
            cum = np.cumsum(p)
            base = np.where(start > 0, cum[np.maximum(start - 1, 0)], 0.0)
            cdf = cum - base[m_agent] + m_agent
            q = inv[:, None] + uniform[kk, nn] * (1 - 1e-9)      # [R, J]
            pick = np.searchsorted(cdf, q, side="left")
            count = np.bincount(m_agent, minlength=num_owners)
            pick = np.clip(pick, start[inv][:, None], (start + count - 1)[inv][:, None])
            pick_all[kk, nn] = pick
            tables.append(m_anchor)
            per_agent[kk, nn] = m_logp[pick]
            use_lane[kk, nn] = True

        # --- perturbed constant velocity where no lane mode applies
        ck, cn = np.nonzero(~use_lane)
        if len(ck):
            ped = types[cn] == int(ObjectType.PEDESTRIAN)
            v = speed[ck, cn][:, None]
            # Vehicles without a lane: speed noise relative to their speed (parked cars stay).
            sn = np.where(ped, self.pedestrian_speed_noise, self.unmatched_speed_noise * v[:, 0] + 0.02)
            hn = np.where(ped, self.pedestrian_heading_noise, self.unmatched_heading_noise)
            e0, e1 = noise[0][ck, :, cn], noise[1][ck, :, cn]       # [C, J]
            sp = np.maximum(v + sn[:, None] * e0, 0.0)
            ang = hn[:, None] * e1
            c, s_ = np.cos(ang), np.sin(ang)
            d0 = direction[ck, cn][:, None]                           # [C, 1, 2]
            dirs = np.stack([c * d0[..., 0] - s_ * d0[..., 1], s_ * d0[..., 0] + c * d0[..., 1]], -1)
            offset = sum(len(t) for t in tables)
            tables.append(constant_velocity_anchors(xy[ck, cn][:, None], sp, dirs, F, dt)
                          .reshape(-1, F, 2))
            pick_all[ck, cn] = offset + np.arange(len(ck) * J).reshape(len(ck), J)
            per_agent[ck, cn] = -0.5 * (e0 * e0 + e1 * e1) - _LOG_2PI
        table = np.concatenate(tables) if tables else np.zeros((1, F, 2))  # N = 0: unused
        out = np.empty((K, N, J, F, 2))
        np.take(table, pick_all.reshape(-1), axis=0, out=out.reshape(-1, F, 2))
        anchors = out.transpose(0, 2, 1, 3, 4)
        return ProposalSet(anchors=anchors, goals=out[:, :, :, -1].transpose(0, 2, 1, 3).copy(),
                           log_prob=per_agent.sum(1), valid=np.ones((K, J, N), dtype=bool))

    # ------------------------------------------------------------ lane modes
    def _lane_modes(self, idx: MapIndex, history: SceneHistory, pos: np.ndarray,
                    vel: np.ndarray, heading: np.ndarray, types: np.ndarray,
                    length: np.ndarray, F: int, dt: float):
        """Modes of U distinct agents (pos, vel [U, 2], heading, types, length [U]):
        (agent [M] sorted, log prob [M] normalized per agent, anchors [M, F, 2]); None
        when no agent matches a lane."""
        U = len(pos)
        speed = np.linalg.norm(vel, axis=1)
        matched = self._match_lanes(idx, pos, vel, heading, types)
        if matched is None:
            return None
        agent, lane, s0, lw, _ = matched
        t = dt * np.arange(1, F + 1)
        v0 = speed[agent]
        r_match, r_route, d_stop, stop_kind, v_up = self._route_rows(idx, history, lane, s0, v0,
                                                                     length[agent], t)
        n_routes = np.bincount(r_match, minlength=len(agent))[r_match]
        ra = agent[r_match]
        rv0, rvup, rs0 = v0[r_match], v_up[r_match], s0[r_match]
        R = len(r_match)

        # Speed profiles [R, P, F] and their validity / log prior [R, P].
        P = len(PROFILES)
        prof = np.zeros((R, P, F))
        zeros = np.zeros(R)
        prof[:, _KEEP] = rv0[:, None] * t
        prof[:, _UP] = _ramp(rv0, np.where(rv0 < _STOPPED_SPEED, 1.0, 1.5), rvup, t)
        prof[:, _SLOW] = _ramp(rv0, np.full(R, -1.0), 0.5 * rv0, t)
        prof[:, _BRAKE] = _ramp(rv0, np.full(R, -3.0), zeros, t)
        prof[:, _EASE_UP] = _ramp(rv0, np.full(R, 0.5), rvup, t)
        prof[:, _EASE_OFF] = _ramp(rv0, np.full(R, -0.4), 0.6 * rv0, t)
        d_safe = np.where(np.isfinite(d_stop), np.maximum(d_stop, 0.0), 1.0)
        a_stop = -(rv0 ** 2) / np.maximum(2 * d_safe, 1e-3)
        prof[:, _STOP] = np.minimum(_ramp(rv0, a_stop, zeros, t), d_safe[:, None])
        moving = rv0 >= _STOPPED_SPEED
        has_stop = np.isfinite(d_stop) & (d_stop > 0.5) & (d_stop < prof[:, _UP, -1] + 5.0)
        valid = np.zeros((R, P), dtype=bool)
        valid[:, _KEEP] = moving
        valid[:, _UP] = True
        valid[:, _SLOW] = moving
        valid[:, _BRAKE] = rv0 > 2.0
        valid[:, _STOP] = moving & has_stop & (a_stop >= -6.0)
        valid[:, _STAY] = ~moving
        valid[:, _EASE_UP] = moving
        valid[:, _EASE_OFF] = moving
        prior = np.tile(_PRIOR, (R, 1))
        prior[:, _STOP] = np.where(stop_kind == 2, 0.3, 0.6)
        prior[~moving, _UP] = self.start_prior
        prior[~moving, _STAY] = 1.0 - self.start_prior
        too_fast = (idx.lane_speed_limit[lane[r_match]] > 0) & (rv0 > idx.lane_speed_limit[lane[r_match]] + 2)
        prior[too_fast, _UP] *= 0.3
        # Crossing a red stop line, or a stop sign without stopping first, is unlikely
        # (an agent already at rest at a stop sign may go).
        binding = (stop_kind == 1) | ((stop_kind == 3) & moving)
        crosses = binding[:, None] & (prof[:, :, -1] > d_safe[:, None] + 1.0)
        prior = np.where(crosses, prior * 0.05, prior)
        with np.errstate(divide="ignore"):
            lp = np.where(valid, np.log(np.maximum(prior, 1e-12)), -np.inf)
        lp = lp - _logsumexp(lp, axis=1)[:, None]
        lp = lp + (lw[r_match] - np.log(n_routes))[:, None] + np.log1p(-self.cv_weight)

        # Flatten valid (route row, profile) pairs into modes.
        rr, pp = np.nonzero(valid)
        s_query = rs0[rr, None] + prof[rr, pp]                       # [M, F]
        center = _interp_routes(idx, r_route[rr], s_query)           # [M, F, 2]
        c0 = _interp_routes(idx, r_route[rr], rs0[rr, None])[:, 0]    # [M, 2]
        offset = pos[ra[rr]] - c0
        w = 1.0 - _smoothstep(t / max(self.blend_seconds, 1e-6))
        m_anchor = center + offset[:, None, :] * w[None, :, None]
        m_agent = ra[rr]
        m_logp = lp[rr, pp]

        # One constant-velocity mode per matched agent (lane changes, parking lots).
        agents_with = np.unique(m_agent)
        direction = np.where((speed > 0.2)[:, None], vel / np.maximum(speed, 1e-9)[:, None],
                             np.stack([np.cos(heading), np.sin(heading)], -1))
        cv = constant_velocity_anchors(pos[agents_with], speed[agents_with],
                                       direction[agents_with], F, dt)
        m_agent = np.concatenate([m_agent, agents_with])
        m_logp = np.concatenate([m_logp, np.full(len(agents_with), np.log(self.cv_weight))])
        m_anchor = np.concatenate([m_anchor, cv])
        order = np.argsort(m_agent, kind="stable")
        m_agent, m_logp, m_anchor = m_agent[order], m_logp[order], m_anchor[order]
        m_logp = m_logp - _group_logsumexp(m_logp, m_agent, U)[m_agent]
        return m_agent, m_logp, m_anchor

    def _match_lanes(self, idx: MapIndex, pos: np.ndarray, vel: np.ndarray, heading: np.ndarray,
                     types: np.ndarray):
        """Lane matches of U agents (pos, vel [U, 2], heading, types [U]), step 1 of the
        module docstring: (agent [M] sorted, lane [M], s0 [M] the agent's arc length on
        the lane (m), lw [M] log lane weight normalized per agent, lat [M] signed lateral
        offset (m) of the query point from the lane centre); None when no agent matches
        a lane."""
        U = len(pos)
        # Query the current position and a look-ahead point (position + velocity x
        # lookahead_seconds): the second finds the lane an agent is changing or turning
        # into. Look-ahead matches pay ``lookahead_penalty`` in cost.
        look = pos + vel * self.lookahead_seconds
        qxy = np.concatenate([pos, look])
        qagent = np.concatenate([np.arange(U), np.arange(U)])
        qlook = np.repeat([False, True], U)
        kq = min(48, len(idx.pt_xy))
        dist, pt = idx.lane_tree.query(qxy, k=kq, distance_upper_bound=self.match_radius)
        dist, pt = dist.reshape(2 * U, kq), pt.reshape(2 * U, kq)
        ok = pt < len(idx.pt_xy)
        query = np.broadcast_to(np.arange(2 * U)[:, None], (2 * U, kq))[ok]
        pt, dist = pt[ok], dist[ok]
        agent = qagent[query]
        lane = idx.pt_lane[pt]
        tan = idx.pt_tangent[pt]
        dh = np.abs(np.angle(np.exp(1j * (np.arctan2(tan[:, 1], tan[:, 0]) - heading[agent]))))
        ok = dh <= self.heading_tolerance
        ok &= ~((idx.lane_type[lane] == _BIKE_LANE) & (types[agent] == int(ObjectType.VEHICLE)))
        query, agent, pt, dist, lane, tan, dh = (a[ok] for a in (query, agent, pt, dist, lane, tan, dh))
        if not len(agent):
            return None
        # Nearest point per (query, lane).
        order = np.lexsort((dist, lane, query))
        query, agent, pt, lane, tan, dh = (a[order] for a in (query, agent, pt, lane, tan, dh))
        first = np.concatenate([[True], (np.diff(query) != 0) | (np.diff(lane) != 0)])
        query, agent, pt, lane, tan, dh = (a[first] for a in (query, agent, pt, lane, tan, dh))
        rel = qxy[query] - idx.pt_xy[pt]
        lat = tan[:, 0] * rel[:, 1] - tan[:, 1] * rel[:, 0]
        s_q = idx.pt_s[pt] + (rel * tan).sum(1)
        # The agent's own arc length: look-ahead matches step back by the look-ahead travel.
        back = np.where(qlook[query], (vel[agent] * tan).sum(1) * self.lookahead_seconds, 0.0)
        s0 = np.clip(s_q - back, 0.0, idx.lane_length[lane])
        cost = (lat / self.lateral_scale) ** 2 + (dh / self.heading_scale) ** 2
        cost = cost + np.where(qlook[query], self.lookahead_penalty, 0.0)
        # Best match per (agent, lane), then the max_lanes best lanes per agent.
        order = np.lexsort((cost, lane, agent))
        agent, lane, s0, cost, lat = agent[order], lane[order], s0[order], cost[order], lat[order]
        first = np.concatenate([[True], (np.diff(agent) != 0) | (np.diff(lane) != 0)])
        agent, lane, s0, cost, lat = agent[first], lane[first], s0[first], cost[first], lat[first]
        order = np.lexsort((cost, agent))
        agent, lane, s0, cost, lat = agent[order], lane[order], s0[order], cost[order], lat[order]
        rank = np.arange(len(agent)) - np.searchsorted(agent, agent)
        keep = rank < self.max_lanes
        agent, lane, s0, cost, lat = agent[keep], lane[keep], s0[keep], cost[keep], lat[keep]
        lw = -0.5 * cost
        lw = lw - _group_logsumexp(lw, agent, U)[agent]
        return agent, lane, s0, lw, lat

    def _route_rows(self, idx: MapIndex, history: SceneHistory, lane: np.ndarray, s0: np.ndarray,
                    v0: np.ndarray, length: np.ndarray, t: np.ndarray):
        """Routes of M lane matches (lane, s0 (m), speed v0 (m/s), box length (m) [M];
        t [F] (s)), step 2 of the module docstring: (match [R] sorted, route [R] indices
        into ``idx.routes``, d_stop [R] distance (m) from the box center to the first
        stop ahead (inf: none), stop_kind [R] 0 none, 1 red light, 2 caution light, 3
        stop sign, v_up [M] the speed_up target (m/s))."""
        # Routes per (agent, lane): Python loop over matches only (routes are cached).
        vlim = idx.lane_speed_limit[lane]
        v_up = np.where(vlim > 0, np.maximum(vlim, v0 + 2.0), v0 + 3.0)
        reach = s0 + _ramp(v0, np.full_like(v0, 1.5), v_up, t[-1:])[:, 0] + 5.0
        red, caution = self._signal_lanes(history)
        r_match, r_route = [], []
        for m in range(len(lane)):
            routes = idx.routes_from(int(lane[m]), float(reach[m]), self.max_routes)
            r_match.extend([m] * len(routes))
            r_route.extend(routes)
        r_match = np.asarray(r_match, dtype=np.int64)
        r_route = np.asarray(r_route, dtype=np.int64)
        # First stop ahead per row: the stops of each used route (arc length, kind), padded.
        used, r_inv = np.unique(r_route, return_inverse=True)
        stops = [self._route_stops(idx, int(r), red, caution) for r in used]
        width = max(1, max(len(st[0]) for st in stops))
        stop_s = np.full((len(used), width), np.inf)
        stop_k = np.zeros((len(used), width), dtype=np.int64)
        for i, (ss, kk_) in enumerate(stops):
            stop_s[i, :len(ss)], stop_k[i, :len(ss)] = ss, kk_
        margin = 0.5 * length[r_match] + 0.5
        d_all = stop_s[r_inv.reshape(-1)] - (s0[r_match] + margin)[:, None]   # [R, width]
        d_all = np.where(d_all > -1.0, d_all, np.inf)
        first = np.argmin(d_all, axis=1)
        rows = np.arange(len(r_match))
        d_stop = d_all[rows, first]                          # distance center -> stop (m)
        stop_kind = np.where(np.isfinite(d_stop), stop_k[r_inv.reshape(-1)][rows, first], 0)
        # stop_kind: 0 none, 1 red light, 2 caution light, 3 stop sign
        return r_match, r_route, d_stop, stop_kind, v_up

    @staticmethod
    def _signal_lanes(history: SceneHistory) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
        """Lane ids -> stop point xy of lanes in a red / caution state at history.step."""
        tl = history.scenario.traffic_lights
        red, caution = {}, {}
        if tl.state.shape[0] > history.step and tl.state.shape[1]:
            st, lid = tl.state[history.step], tl.lane_id[history.step]
            ok, sp = tl.valid[history.step], tl.stop_point[history.step]
            for j in np.flatnonzero(ok):
                if int(st[j]) in _RED:
                    red[int(lid[j])] = sp[j, :2]
                elif int(st[j]) in _CAUTION:
                    caution[int(lid[j])] = sp[j, :2]
        return red, caution

    @staticmethod
    def _route_stops(idx: MapIndex, r: int, red: dict, caution: dict) -> tuple[np.ndarray, np.ndarray]:
        """Arc lengths (m) on route r where the box front must stop, and their kinds (1
        red light, 2 caution light, 3 stop sign). Light projections are cached per route
        and stop point."""
        route = idx.routes[r]
        s_out = list(route.stop_sign_s)
        k_out = [3] * len(s_out)
        for ln in route.lanes:
            lid = int(idx.lane_ids[ln])
            for table, k in ((red, 1), (caution, 2)):
                if lid in table:
                    p = table[lid]
                    key = (r, round(float(p[0]), 2), round(float(p[1]), 2))
                    hit = idx.stop_projection.get(key)
                    if hit is None:
                        hit = idx.stop_projection[key] = project_on_route(route, p)
                    s_out.append(hit)
                    k_out.append(k)
        return np.asarray(s_out, dtype=np.float64), np.asarray(k_out, dtype=np.int64)


def route_grids(idx: MapIndex, route: np.ndarray):
    """The grids of routes [M], stacked: (G [Q, 2] every used route's grid once, start [M]
    where route m's grid begins in G, n [M] its grid points, L [M] its length (m), tan
    [M, 2] its end tangent)."""
    used, inv = np.unique(route, return_inverse=True)
    inv = inv.reshape(-1)
    grids = [idx.routes[r].grid for r in used]
    n = np.array([len(g) for g in grids])
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    L = np.array([idx.routes[r].length for r in used])
    tan = np.stack([idx.routes[r].end_tangent for r in used])
    return np.concatenate(grids), start[inv], n[inv], L[inv], tan[inv]


def _interp_routes(idx: MapIndex, route: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points [M, F, 2] at arc lengths s [M, F] (m) along routes [M]; beyond the route's
    end the last tangent is followed straight, before its start s is clipped to 0.
    Uses the routes' uniform grids (no search)."""
    G, start, n, L, tan = route_grids(idx, route)
    tan = np.ascontiguousarray(tan, np.float64)
    s = np.ascontiguousarray(s, np.float64)
    out = np.empty(s.shape + (2,))
    if s.size:
        from mps_opt.compiled import launch

        launch(_interp_pass, (np.ascontiguousarray(G, np.float64), start.astype(np.int64),
                              (n - 2).astype(np.int64), np.ascontiguousarray(L, np.float64),
                              tan, s, float(GRID_STEP), out))
    return out


@numba.njit(cache=True, parallel=True)
def _interp_pass(G, start, last, L, tan, s, step, out):
    """:func:`_interp_routes` for every point, in place in out [M, F, 2]: route m's grid
    is G[start[m]:], its last segment starts at index last[m], its length is L[m] and its
    end tangent tan[m]. The float64 operations of the array form, in its order (clip,
    divide, truncate, lerp, then the straight extension past the end): the same bits,
    one pass over memory instead of a dozen [M, F] temporaries."""
    M, F = s.shape
    for m in numba.prange(M):
        Lm = L[m]
        for k in range(F):
            v = s[m, k]
            f = min(max(v, 0.0), Lm) / step
            i = min(np.int64(f), last[m])
            fr = f - i
            w = 1.0 - fr
            j = i + start[m]
            e = max(v - Lm, 0.0)
            out[m, k, 0] = (G[j, 0] * w + G[j + 1, 0] * fr) + e * tan[m, 0]
            out[m, k, 1] = (G[j, 1] * w + G[j + 1, 1] * fr) + e * tan[m, 1]


def _logsumexp(x: np.ndarray, axis: int) -> np.ndarray:
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    return (np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True)) + m).squeeze(axis)


def _group_logsumexp(x: np.ndarray, group: np.ndarray, size: int) -> np.ndarray:
    """[size] log-sum-exp of x [M] per group id [M] (-inf for empty groups)."""
    m = np.full(size, -np.inf)
    np.maximum.at(m, group, x)
    m0 = np.where(np.isfinite(m), m, 0.0)
    tot = np.zeros(size)
    np.add.at(tot, group, np.exp(x - m0[group]))
    with np.errstate(divide="ignore"):
        return np.log(tot) + m0

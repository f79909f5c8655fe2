import math

import numpy as np
import pytest

from mps_opt.data.types import SignalState
from mps_opt.errors import ConfigError
from mps_opt.proposals import build_proposal
from mps_opt.proposals.idm import IDMProposal, default_options
from mps_opt.proposals.lane_graph import LaneGraphProposal
from mps_opt.scene import initial_history

from .scenes import PED, VEH, Lane, StopSign, make_scenario, straight

LEN = 4.5  # box length of every agent of make_scenario (m)


def _crossing_lanes():
    ys = np.arange(-100, 100.01, 0.5)
    north = np.stack([np.zeros_like(ys), ys, np.zeros_like(ys)], -1)
    return [Lane(id=1, points=straight(-100, 100), speed_limit_mph=25),
            Lane(id=2, points=north, speed_limit_mph=25)]


def test_follower_stops_behind_a_braking_leader_with_gap_s0():
    # Leader 40 m ahead at 10 m/s, braking at 3 m/s^2 over the last second; follower at 12 m/s.
    sc = make_scenario([Lane(id=1, points=straight(-50, 300), speed_limit_mph=35)],
                       [(40.0, 0.0, 0.0, 10.0, VEH), (0.0, 0.0, 0.0, 12.0, VEH)])
    h = initial_history(sc, np.arange(2), 1)
    vel = h.velocity.copy()
    back = (vel.shape[2] - 1 - np.arange(vel.shape[2])) * 0.1      # s before "now"
    vel[0, 0, :, 0] = 10.0 + 3.0 * back
    h = h.replace(velocity=vel)
    ps = IDMProposal(cv_weight=1e-6).propose(h, 80, 60, np.random.default_rng(0))
    follower = ps.anchors[0, :, 1, :, 0]                             # [J, F] x (m)
    # The leader is predicted to stop after 10 / 3 s at 40 + 10^2 / 6 m (its rear 2.25 m less).
    rear = 40.0 + 100.0 / 6.0 - LEN / 2
    gap = rear - (follower + LEN / 2)
    s0 = default_options()["vehicle"]["s0"]
    assert gap.min() >= s0 - 0.05                                    # never closer than s0
    assert gap[:, -1].max() < s0 + 1.5                               # and comes to rest near it
    assert np.abs(follower[:, -1] - follower[:, -2]).max() / 0.1 < 1.0    # creeping to rest (IDM)
    # Without a leader the same follower would not stop (no leader, no red light).
    alone = make_scenario([Lane(id=1, points=straight(-50, 300), speed_limit_mph=35)],
                          [(0.0, 0.0, 0.0, 12.0, VEH)])
    free = IDMProposal(cv_weight=1e-6).propose(initial_history(alone, np.arange(1), 1), 80, 60,
                                               np.random.default_rng(0))
    assert free.anchors[0, :, 0, -1, 0].min() > 60.0


def test_leader_past_the_end_of_an_unconnected_lane_is_seen():
    # Two lane pieces end to end without successor links (as in maps converted from JSON):
    # the route goes on straight past the first piece's end, and so does the leader search.
    sc = make_scenario([Lane(id=1, points=straight(-50, 50), speed_limit_mph=35),
                        Lane(id=2, points=straight(50.5, 300), speed_limit_mph=35)],
                       [(0.0, 0.0, 0.0, 12.0, VEH), (75.0, 0.0, 0.0, 0.0, VEH)])
    ps = IDMProposal(cv_weight=1e-6).propose(initial_history(sc, np.arange(2), 1), 80, 60,
                                             np.random.default_rng(0))
    front = ps.anchors[0, :, 0, :, 0] + LEN / 2
    assert front.max() <= 75.0 - LEN / 2 - 1.0                      # stops behind its rear


def test_follower_converges_to_the_time_gap_behind_a_slower_leader():
    sc = make_scenario([Lane(id=1, points=straight(-50, 600), speed_limit_mph=35)],
                       [(40.0, 0.0, 0.0, 8.0, VEH), (0.0, 0.0, 0.0, 12.0, VEH)])
    h = initial_history(sc, np.arange(2), 1)
    # Fixed parameters; a desired speed far above the leader's, so the IDM equilibrium gap
    # s0 + v T / sqrt(1 - (v / v0)^4) is within 1 % of s0 + v T.
    model = IDMProposal(cv_weight=1e-6, vehicle={"T": 1.5, "a_max": 1.5, "b": 2.0,
                                                 "current_share": 0.0, "v0_limit_factor": 1.5})
    F = 250
    ps = model.propose(h, F, 20, np.random.default_rng(0))
    follower = ps.anchors[0, :, 1, :, 0]
    leader = 40.0 + 8.0 * 0.1 * np.arange(1, F + 1)                 # predicted at constant speed
    gap = leader - LEN - follower
    assert gap.min() > 2.0
    np.testing.assert_allclose(gap[:, -1], 2.0 + 8.0 * 1.5, atol=0.5)
    np.testing.assert_allclose(np.diff(follower[:, -10:], axis=1) / 0.1, 8.0, atol=0.1)


def test_parked_off_lane_car_stays_parked():
    # A car at rest 3 m beside the lane centre, a car at rest on the lane, a car at rest
    # 30 m from any lane (no lane match).
    sc = make_scenario([Lane(id=1, points=straight(-50, 300), speed_limit_mph=25)],
                       [(10.0, 3.0, 0.0, 0.0, VEH), (30.0, 0.0, 0.0, 0.0, VEH),
                        (50.0, 30.0, 1.0, 0.3, VEH)])
    h = initial_history(sc, np.arange(3), 2)
    ps = IDMProposal().propose(h, 80, 60, np.random.default_rng(0))
    np.testing.assert_array_equal(ps.anchors[:, :, 0], np.broadcast_to([10.0, 3.0], ps.anchors[:, :, 0].shape))
    np.testing.assert_array_equal(ps.anchors[:, :, 2], np.broadcast_to(h.xy[0, 2, -1], ps.anchors[:, :, 2].shape))
    # The one on the lane mostly stays and sometimes starts (start_prior 0.2).
    moved = np.linalg.norm(ps.anchors[:, :, 1, -1] - [30.0, 0.0], axis=-1) > 0.5
    assert 0.0 < moved.mean() <= 0.45
    # lane_graph lets the parked car drift with perturbed constant velocity.
    lg = LaneGraphProposal().propose(h, 80, 60, np.random.default_rng(0))
    assert not np.array_equal(lg.anchors[:, :, 0], ps.anchors[:, :, 0])


@pytest.mark.parametrize("xa, yb", [(-30.0, -28.0), (-28.0, -30.0), (-30.0, -30.0)])
def test_one_of_two_crossing_agents_yields(xa, yb):
    # A drives east, B north; both reach the crossing at the origin about 3 s from now.
    sc = make_scenario(_crossing_lanes(), [(xa, 0.0, 0.0, 10.0, VEH), (0.0, yb, np.pi / 2, 10.0, VEH)])
    h = initial_history(sc, np.arange(2), 1)

    def overlap(model):
        ps = model.propose(h, 80, 60, np.random.default_rng(0))
        a, b = ps.anchors[0, :, 0], ps.anchors[0, :, 1]              # [J, F, 2]
        near = lambda p: np.linalg.norm(p, axis=-1) < 4.0             # noqa: E731 in the crossing
        return (near(a) & near(b)).any(-1), ps

    both, ps = overlap(IDMProposal(cv_weight=1e-6))
    assert not both.any()                  # never both in the crossing at the same step
    # Exactly one of them waits: its time in the crossing comes after the other's.
    a, b = ps.anchors[0, :, 0], ps.anchors[0, :, 1]
    t_a = np.argmax(np.linalg.norm(a, axis=-1) < 4.0, axis=-1)
    t_b = np.argmax(np.linalg.norm(b, axis=-1) < 4.0, axis=-1)
    assert np.all(t_a > t_b) or np.all(t_b > t_a)
    # Without interactions they collide in most samples.
    assert overlap(LaneGraphProposal())[0].mean() > 0.5


def test_pedestrian_waits_for_a_car_that_arrives_clearly_first():
    # The car (4 m/s) reaches the crossing point about 1 s from now, the pedestrian
    # (1.4 m/s, walking north towards the lane) about 3 s from now.
    lanes = [Lane(id=1, points=straight(-100, 100), speed_limit_mph=25)]
    car, ped = (-6.0, 0.0, 0.0, 4.0, VEH), (0.0, -6.5, np.pi / 2, 1.4, PED)

    def ped_y(agents):
        sc = make_scenario(lanes, agents)
        ps = IDMProposal(cv_weight=1e-6).propose(initial_history(sc, np.arange(len(agents)), 1),
                                                 80, 60, np.random.default_rng(0))
        return ps.anchors[0, :, -1, :, 1], ps                        # [J, F] y (m)

    y, ps = ped_y([car, ped])
    speed = np.abs(np.diff(y, axis=1)) / 0.1
    held = (speed < 1e-9).sum(1)
    assert np.all(held >= 5)                                          # waits >= 0.5 s,
    assert y[:, :20].max() < -1.5                                     # off the lane while the car passes
    assert np.all(ps.anchors[0, :, 0, -1, 0] > 20.0)                  # the car goes on
    alone, _ = ped_y([(-60.0, 30.0, 0.0, 0.0, VEH), ped])            # no car near its path
    assert np.all((np.abs(np.diff(alone, axis=1)) / 0.1 < 1e-9).sum(1) == 0)
    lag = alone[:, 40] - y[:, 40]                                     # the same draws, no wait
    assert np.all(lag >= 0) and lag.mean() > 0.5


def test_red_light_is_a_stopped_leader_at_the_stop_point():
    sc = make_scenario([Lane(id=1, points=straight(-50, 200), speed_limit_mph=30)],
                       [(0.0, 0.0, 0.0, 10.0, VEH), (5.0, 10.0, 0.0, 1.0, PED)],
                       lights=[(1, SignalState.STOP, (40.0, 0.0))])
    h = initial_history(sc, np.arange(2), 1)
    ps = IDMProposal(cv_weight=1e-6).propose(h, 80, 60, np.random.default_rng(0))
    front = ps.anchors[0, :, 0, :, 0] + LEN / 2
    assert front.max() <= 40.0                 # never past the line ...
    # ... and at rest within 1.5 m before it (IDM halts at 0.5 m before the line, asymptotically)
    assert np.all(front[:, -1] > 38.0)
    assert np.abs(front[:, -1] - front[:, -2]).max() / 0.1 < 1.0
    ped = ps.anchors[0, :, 1, -1]
    assert ped[:, 0].std() > 0.5               # pedestrians: perturbed constant velocity


def test_starting_from_rest_beside_the_lane_does_not_slide_sideways():
    # At rest 1.5 m beside the lane centre (not parked): the starting modes leave the
    # offset while they move forward, never sideways faster than forward.
    sc = make_scenario([Lane(id=1, points=straight(-50, 300), speed_limit_mph=25)],
                       [(0.0, 1.5, 0.0, 0.0, VEH)])
    ps = IDMProposal(cv_weight=1e-6).propose(initial_history(sc, np.arange(1), 1), 80, 60,
                                             np.random.default_rng(0))
    a = ps.anchors[0, :, 0]                                          # [J, F, 2]
    moved = np.abs(a[:, -1, 0]) > 1.0
    assert moved.any()
    lateral = 1.5 - a[moved, :, 1]
    forward = a[moved, :, 0]
    assert np.all(lateral <= 0.5 * np.maximum(forward, 0.0) + 1e-6)
    assert np.abs(a[moved, -1, 1]).max() < 0.05                     # on the centreline at the end


def test_stops_at_stop_sign_and_may_start_from_rest():
    lanes = [Lane(id=1, points=straight(-50, 200), speed_limit_mph=25)]
    sign = StopSign(id=9, position=np.array([40.0, 0.0, 0.0]), lanes=(1,))
    # The second car waits at rest at a sign of its own on a parallel lane.
    lanes.append(Lane(id=2, points=straight(-50, 200, y=30.0), speed_limit_mph=25))
    sign2 = StopSign(id=10, position=np.array([40.0, 30.0, 0.0]), lanes=(2,))
    sc = make_scenario(lanes, [(0.0, 0.0, 0.0, 10.0, VEH), (37.0, 30.0, 0.0, 0.0, VEH)],
                       stop_signs=[sign, sign2])
    ps = IDMProposal(cv_weight=1e-6).propose(initial_history(sc, np.arange(2), 1), 80, 60,
                                             np.random.default_rng(0))
    assert (ps.anchors[0, :, 0, :, 0] + LEN / 2).max() <= 40.0
    moved = np.linalg.norm(ps.anchors[0, :, 1, -1] - [37.0, 30.0], axis=-1) > 0.5
    assert 0.0 < moved.mean() <= 0.45 and ps.anchors[0, moved, 1, -1, 0].min() > 45.0


def test_deterministic_per_seed_with_valid_shapes_on_the_real_scenario(real_scenario):
    from mps_opt.data.agents import sim_agent_indices

    h = initial_history(real_scenario, sim_agent_indices(real_scenario), 3)
    xy = h.xy.copy()
    xy[1] += [2.0, 0.0]                        # rollout 1 diverged
    h = h.replace(xy=xy)
    m = build_proposal("idm")
    a = m.propose(h, 40, 12, np.random.default_rng(5))
    b = m.propose(h, 40, 12, np.random.default_rng(5))
    c = m.propose(h, 40, 12, np.random.default_rng(6))
    np.testing.assert_array_equal(a.anchors, b.anchors)
    np.testing.assert_array_equal(a.log_prob, b.log_prob)
    assert not np.array_equal(a.anchors, c.anchors)
    N = h.num_agents
    assert a.anchors.shape == (3, 12, N, 40, 2) and a.goals.shape == (3, 12, N, 2)
    assert a.valid.shape == (3, 12, N) and a.valid.all()
    assert np.isfinite(a.anchors).all() and np.isfinite(a.log_prob).all() and np.all(a.log_prob <= 0)
    np.testing.assert_array_equal(a.goals, a.anchors[:, :, :, -1])
    step = np.linalg.norm(a.anchors[:, :, :, 0] - h.xy[:, None, :, -1], axis=-1)
    assert step.max() < 3.0                    # each rollout starts from its own state
    # Rollouts 0 and 2 are the same scene: the same modes, drawn independently.
    assert not np.array_equal(a.anchors[0], a.anchors[2])


def test_log_prob_is_the_sum_of_the_drawn_modes():
    # One agent per scene: log_prob of a sample is the log probability of its mode; the
    # probabilities of the distinct samples never sum above one.
    sc = make_scenario([Lane(id=1, points=straight(-50, 300), speed_limit_mph=25)],
                       [(0.0, 0.0, 0.0, 10.0, VEH)])
    ps = IDMProposal().propose(initial_history(sc, np.arange(1), 1), 80, 400, np.random.default_rng(0))
    ends, first = np.unique(ps.anchors[0, :, 0, -1].round(6), axis=0, return_index=True)
    p = np.exp(ps.log_prob[0, first])
    assert len(ends) == default_options()["param_sets"] + 1     # 8 IDM sets + constant velocity
    assert p.sum() == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("options, key", [
    ({"vehicle": {"T": "slow"}}, "vehicle.T"),
    ({"no_such_key": 1}, "no_such_key"),
    ({"interaction": {"time_margin": -1}}, "interaction.time_margin"),
    ({"vehicle": {"a_max": [2.0, 1.0]}}, "vehicle.a_max"),
    ({"cyclist": {"b": 0}}, "cyclist.b"),
])
def test_bad_options_are_config_errors_naming_the_key(options, key):
    with pytest.raises(ConfigError, match=f"'{key}"):
        build_proposal("idm", **options)


def test_options_override_the_yaml_defaults_key_by_key():
    m = build_proposal("idm", vehicle={"T": 1.2}, lane_graph={"max_routes": 2})
    assert m.options.vehicle.T == (1.2, 1.2)
    assert m.options.vehicle.s0 == default_options()["vehicle"]["s0"]
    assert m.options.cyclist.T == tuple(default_options()["cyclist"]["T"])
    with pytest.raises(ConfigError, match="lane_graph"):
        build_proposal("idm", lane_graph={"colour": 1})


def _closed_loop_gap(proposal: str, scene) -> float:
    """Smallest box distance (m) between agents 0 and 1 over a short closed loop."""
    from mps_opt.metrics.interaction import box_corners_2d, rect_signed_distance
    from mps_opt.sim.config import resolve_run_config
    from mps_opt.sim.loop import Simulator

    options = {"proposal.options.cv_weight": 1e-6} if proposal == "idm" else {}
    config = resolve_run_config(formulation="no_refinement", proposal=proposal,
                                sim={"rollouts": 4, "candidates": 8}, overrides=options)
    r, _ = Simulator(config).run(scene)
    half = lambda v: np.full(r.x[:, 0].size, v)  # noqa: E731
    boxes = [box_corners_2d(r.x[:, a].ravel(), r.y[:, a].ravel(), half(LEN / 2), half(1.0),
                            r.heading[:, a].ravel()) for a in (0, 1)]
    return float(rect_signed_distance(*boxes).min())


def test_closed_loop_crossing_without_collision():
    sc = make_scenario(_crossing_lanes(), [(-30.0, 0.0, 0.0, 10.0, VEH),
                                           (0.0, -29.0, np.pi / 2, 10.0, VEH)])
    assert _closed_loop_gap("idm", sc) > 0.5
    assert _closed_loop_gap("lane_graph", sc) < 0.0


def test_compiled_ray_pairs_equal_the_array_form():
    # the pairs past a route's end, as the array code picked them: nearest ray sample
    # (round half to even, clipped to the samples), ahead of the end, not oncoming
    from mps_opt.proposals.idm import _ray_pairs

    rng = np.random.default_rng(5)
    U, P, Q, step = 40, 300, 20000, 0.5
    n_ray = rng.integers(1, 30, U).astype(np.float64)
    u_end = rng.normal(0, 50, (U, 2))
    ang = rng.uniform(-np.pi, np.pi, U)
    u_tan = np.stack([np.cos(ang), np.sin(ang)], 1)
    p_xy = rng.normal(0, 50, (P, 2))
    a2 = rng.uniform(-np.pi, np.pi, P)
    p_dir = np.stack([np.cos(a2), np.sin(a2)], 1)
    ray_u = np.repeat(np.arange(U), n_ray.astype(np.int64))
    ray_k = np.concatenate([np.arange(int(n)) for n in n_ray])
    ri = rng.integers(0, len(ray_u), Q)
    rp = rng.integers(0, P, Q)
    nu = ray_u[ri]
    # some points exactly half a sample past a sample (the rounding ties) and behind the end
    tie = rng.random(Q) < 0.2
    p_xy_t = p_xy.copy()
    k = rng.integers(0, 10, Q)
    sel = np.flatnonzero(tie)
    pts = u_end[nu[sel]] + u_tan[nu[sel]] * ((k[sel] + 0.5) * step)[:, None]
    p_xy_t = np.concatenate([p_xy_t, pts])
    rp[sel] = P + np.arange(len(sel))
    p_dir_t = np.concatenate([p_dir, u_tan[nu[sel]]])
    cos_min = np.cos(np.deg2rad(135.0))
    along, lat, cos, keep = _ray_pairs(ri, rp, nu, ray_k, n_ray, p_xy_t, p_dir_t, u_end,
                                       u_tan, step, cos_min)
    rel = p_xy_t[rp] - u_end[nu]
    a_along = (rel * u_tan[nu]).sum(1)
    nearest = np.clip(np.round(a_along / step), 0, n_ray[nu] - 1) == ray_k[ri]
    a_lat = np.abs(u_tan[nu, 0] * rel[:, 1] - u_tan[nu, 1] * rel[:, 0])
    a_cos = (p_dir_t[rp] * u_tan[nu]).sum(1)
    a_keep = nearest & (a_along >= 0) & (a_cos > cos_min)
    assert a_keep.sum() > 100 and (~a_keep).sum() > 100
    np.testing.assert_array_equal(keep, a_keep)
    np.testing.assert_array_equal(along, a_along)
    np.testing.assert_array_equal(lat[keep], a_lat[keep])
    np.testing.assert_array_equal(cos, a_cos)


# The compiled pass raises to a non-integer power by the C library's pow, as Python's
# math.pow does. numpy's ``**`` on arrays is another implementation on CPUs with AVX-512
# (its SIMD pow), which differs from it in the last bit for some inputs (0.18% of this
# test's values on an AVX-512 VM, at most 7.5e-14 m); so the reference uses math.pow,
# and the test compares the integrations bit for bit on any CPU.
_libm_pow = np.vectorize(math.pow, otypes=[np.float64])


def _integrate_idm_arrays(v_init, v0, T, a_max, b, s0, delta, b_max, gap0, v_lead, dt):
    """The array form of idm._integrate_idm (its code before the compiled pass, with
    the C library's pow for non-integer exponents, as above)."""
    E, P = v0.shape
    F = gap0.shape[1]
    out = np.empty((E, P, F))
    s = np.zeros((E, P))
    v = np.broadcast_to(v_init[:, None], (E, P)).astype(np.float64)
    root = 2.0 * np.sqrt(a_max * b)
    s0, delta, b_max = s0[:, None], delta[:, None], b_max[:, None]
    quartic = bool(np.all(delta == 4.0))
    for k in range(F):
        gap = gap0[:, k, None] - s
        dv = v - v_lead[:, k, None]
        s_star = s0 + np.maximum(v * T + v * dv / root, 0.0)
        r = v / v0
        if quartic:
            r *= r
            r *= r
        else:
            r = _libm_pow(r, delta)
        free = np.maximum(a_max * (1.0 - r), -b)
        inter = s_star / np.maximum(gap, 0.1)
        inter *= inter
        acc = np.maximum(free - a_max * inter, -b_max)
        v_new = v + acc * dt
        stop = v_new < 0
        ds = np.where(stop, 0.5 * v * v / np.maximum(-acc, 1e-9), 0.5 * (v + v_new) * dt)
        v = np.maximum(v_new, 0.0)
        s = s + ds
        out[..., k] = s
    return out


@pytest.mark.parametrize("quartic", [True, False])
def test_compiled_idm_integration_equals_the_array_form(quartic):
    # leaders close and far, none (inf gap), braking to a stop within a step
    from mps_opt.proposals.idm import _integrate_idm

    rng = np.random.default_rng(7)
    E, P, F = 300, 5, 80
    v_init = rng.uniform(0, 20, E)
    v0 = rng.uniform(0.5, 25, (E, P))
    T, a_max, b = rng.uniform(0.5, 2, (E, P)), rng.uniform(0.5, 3, (E, P)), rng.uniform(1, 4, (E, P))
    s0, b_max = rng.uniform(1, 3, E), rng.uniform(4, 9, E)
    delta = np.full(E, 4.0) if quartic else rng.uniform(2, 6, E)
    gap0 = rng.uniform(-2, 80, (E, 1)) + np.linspace(0, 30, F)[None] * rng.uniform(0, 1, (E, 1))
    gap0[rng.random(E) < 0.3] = np.inf
    v_lead = rng.uniform(0, 15, (E, F))
    got = _integrate_idm(v_init, v0, T, a_max, b, s0, delta, b_max, gap0, v_lead, 0.1)
    want = _integrate_idm_arrays(v_init, v0, T, a_max, b, s0, delta, b_max, gap0, v_lead, 0.1)
    assert np.isfinite(want).all() and (np.diff(want, axis=-1) == 0).any()  # some stopped
    np.testing.assert_array_equal(got, want)

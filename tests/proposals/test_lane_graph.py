import numpy as np

from mps_opt.data.types import SignalState
from mps_opt.proposals import build_proposal
from mps_opt.proposals.evaluation import open_loop_metrics
from mps_opt.proposals.lane_graph import LaneGraphProposal
from mps_opt.scene import initial_history

from .scenes import PED, VEH, Lane, StopSign, left_turn, make_scenario, straight


def _dist_to_polyline(p, line):
    """[..., 2] points -> distance (m) to the polyline line [P, 2] (vertex-dense)."""
    return np.linalg.norm(p[..., None, :] - line[:, :2], axis=-1).min(-1)


def test_follows_straight_lane_and_blends_lateral_offset():
    sc = make_scenario([Lane(id=1, points=straight(-50, 200), speed_limit_mph=30)],
                       [(0.0, 1.0, 0.0, 10.0, VEH)])
    h = initial_history(sc, np.arange(1), 2)
    ps = LaneGraphProposal(cv_weight=1e-6).propose(h, 80, 60, np.random.default_rng(0))
    a = ps.anchors[:, :, 0]                                   # [K, J, F, 2]
    assert ps.anchors.shape == (2, 60, 1, 80, 2) and np.isfinite(a).all()
    # Starts at the true position (first anchor one step ahead), ends on the centerline.
    np.testing.assert_allclose(a[..., 0, :], np.broadcast_to([1.0, 1.0], a[..., 0, :].shape), atol=0.05)
    assert np.abs(a[..., 20:, 1]).max() < 1e-6
    assert np.all(np.diff(a[..., 0], axis=-1) >= -1e-9)       # never drives backwards
    ends = a[..., -1, 0]
    assert np.abs(ends - 80.0).min() < 0.5                      # the keep profile: 10 m/s x 8 s
    assert ends.max() > 85.0 and ends.min() < 60.0             # speed up / slow down present
    assert np.all(ps.log_prob < 0)


def test_follows_turning_lane():
    turn = left_turn(50.0, 20.0)
    lanes = [Lane(id=1, points=straight(0, 50), exit_lanes=(2,)),
             Lane(id=2, points=turn, entry_lanes=(1,), exit_lanes=(3,)),
             Lane(id=3, points=np.stack([np.full(261, 70.0), 20 + 0.5 * np.arange(261),
                                          np.zeros(261)], -1), entry_lanes=(2,))]
    sc = make_scenario(lanes, [(30.0, 0.0, 0.0, 10.0, VEH)])
    h = initial_history(sc, np.arange(1), 1)
    ps = LaneGraphProposal(cv_weight=1e-6).propose(h, 80, 60, np.random.default_rng(0))
    a = ps.anchors[0, :, 0]
    # keep: 80 m = 20 m straight + 10*pi m of arc + the rest up the third lane
    expected = np.array([70.0, 20.0 + 80.0 - 20.0 - 10 * np.pi])
    assert np.linalg.norm(a[:, -1] - expected, axis=-1).min() < 0.5
    route = np.concatenate([l.points for l in lanes])[:, :2]
    assert _dist_to_polyline(a, route).max() < 0.3


def _stop_fraction(state):
    lanes = [Lane(id=1, points=straight(-50, 200))]
    sc = make_scenario(lanes, [(0.0, 0.0, 0.0, 10.0, VEH), (5.0, 10.0, 0.0, 1.0, PED)],
                       lights=[(1, state, (40.0, 0.0))])
    h = initial_history(sc, np.arange(2), 1)
    ps = LaneGraphProposal().propose(h, 80, 60, np.random.default_rng(0))
    end = ps.anchors[0, :, 0, -1, 0]
    return ps, float(np.mean(end < 40.0))


def test_stops_at_red_light():
    ps, frac_red = _stop_fraction(SignalState.STOP)
    _, frac_green = _stop_fraction(SignalState.GO)
    assert frac_red >= 0.7 and frac_green <= 0.3
    # The stop-at-line profile parks the box front at the stop point (center 40 - 2.25 - 0.5),
    # braking at 10^2 / (2 * 37.25) m/s^2: at rest after 7.45 s.
    end = ps.anchors[0, :, 0, -1]
    assert np.abs(end[:, 0] - 37.25).min() < 0.05
    stopped = np.abs(end[:, 0] - 37.25) < 0.05
    np.testing.assert_allclose(ps.anchors[0, stopped, 0, -1], ps.anchors[0, stopped, 0, -4], atol=1e-6)
    # The pedestrian walks with perturbed constant velocity.
    ped_end = ps.anchors[0, :, 1, -1]
    assert ped_end[:, 0].std() > 0.5 and abs(ped_end[:, 0].mean() - 13.0) < 2.0


def test_deterministic_per_seed_and_per_rollout_state(real_scenario):
    from mps_opt.data.agents import sim_agent_indices

    h = initial_history(real_scenario, sim_agent_indices(real_scenario), 3)
    xy = h.xy.copy()
    xy[1] += [2.0, 0.0]                                       # rollout 1 diverged
    h = h.replace(xy=xy)
    m = build_proposal("lane_graph")
    a = m.propose(h, 40, 12, np.random.default_rng(5))
    b = m.propose(h, 40, 12, np.random.default_rng(5))
    c = m.propose(h, 40, 12, np.random.default_rng(6))
    np.testing.assert_array_equal(a.anchors, b.anchors)
    np.testing.assert_array_equal(a.log_prob, b.log_prob)
    assert not np.array_equal(a.anchors, c.anchors)
    assert a.anchors.shape == (3, 12, h.num_agents, 40, 2) and np.isfinite(a.anchors).all()
    # Each rollout's anchors start from its own state.
    step = np.linalg.norm(a.anchors[:, :, :, 0] - h.xy[:, None, :, -1], axis=-1)
    assert step.max() < 3.0
    assert np.all(np.isfinite(a.log_prob)) and np.all(a.log_prob <= 0)


def _ratio(scenarios, agents):
    cv, lg = build_proposal("constant_velocity"), build_proposal("lane_graph")
    rows = [(open_loop_metrics(cv, s, agents=agents), open_loop_metrics(lg, s, agents=agents))
            for s in scenarios]
    w = np.array([r[0]["num_agents"] for r in rows])
    ade = lambda k: float(np.sum([r[k]["min_ade"] * n for r, n in zip(rows, w)]) / w.sum())  # noqa: E731
    return ade(1) / ade(0), rows


def test_real_scenario_beats_constant_velocity(real_scenario):
    ratio, ((cv, lg),) = _ratio([real_scenario], "all")
    assert ratio <= 0.6, (cv, lg)
    assert lg["offroad_fraction"] < cv["offroad_fraction"]


def test_shared_tfrecords_beat_constant_velocity(shared):
    from mps_opt.data.loading import load_scenario

    files = sorted((shared / "data" / "womd" / "tfrecord").glob("*.tfrecord"))
    scenarios = [load_scenario(f) for f in files]
    ratio, rows = _ratio(scenarios, "eval")     # pooled over the evaluated agents
    assert ratio <= 0.6, rows
    for cv, lg in rows:
        assert lg["offroad_fraction"] < cv["offroad_fraction"], (cv, lg)


def test_stops_at_stop_sign_and_stays_stopped():
    lanes = [Lane(id=1, points=straight(-50, 200))]
    sign = StopSign(id=9, position=np.array([40.0, 0.0, 0.0]), lanes=(1,))
    sc = make_scenario(lanes, [(0.0, 0.0, 0.0, 10.0, VEH), (37.0, 0.0, 0.0, 0.0, VEH)],
                       stop_signs=[sign])
    h = initial_history(sc, np.arange(2), 1)
    ps = LaneGraphProposal().propose(h, 80, 60, np.random.default_rng(0))
    end = ps.anchors[0, :, 0, -1, 0]
    assert np.mean(end < 40.0) >= 0.7 and np.abs(end - 37.25).min() < 0.05
    # The stopped car mostly stays (stay prior 0.8; start 0.2).
    moved = np.linalg.norm(ps.anchors[0, :, 1, -1] - [37.0, 0.0], axis=-1) > 0.5
    assert 0.0 < moved.mean() <= 0.4


def _interp_routes_arrays(idx, route, s):
    """The array form of lane_graph._interp_routes (its code before the compiled pass)."""
    from mps_opt.proposals.lane_graph import route_grids
    from mps_opt.proposals.map_index import GRID_STEP

    G, start, n, L, tan = route_grids(idx, route)
    L = L[:, None]
    f = np.clip(s, 0.0, L) / GRID_STEP
    i0 = np.minimum(f.astype(np.int64), (n - 2)[:, None])
    frac = (f - i0)[..., None]
    i0 = i0 + start[:, None]
    out = G[i0] * (1.0 - frac) + G[i0 + 1] * frac
    out += np.maximum(s - L, 0.0)[..., None] * tan[:, None, :]
    return out


def test_compiled_route_points_equal_the_array_form_bit_for_bit():
    # every route the idm proposal built on a real scene, at arc lengths before the
    # start, on grid points, between them and past the end
    from mps_opt.data.agents import sim_agent_indices
    from mps_opt.data.loading import load_scenario
    from mps_opt.proposals.lane_graph import _interp_routes
    from mps_opt.proposals.map_index import GRID_STEP, map_index

    from solvers.common import REAL

    sc = load_scenario(REAL)
    h = initial_history(sc, sim_agent_indices(sc), 1)
    build_proposal("idm").propose(h, 40, 8, np.random.default_rng(0))
    idx = map_index(sc)
    R = len(idx.routes)
    assert R > 20
    rng = np.random.default_rng(3)
    route = rng.integers(0, R, 4000)
    length = np.array([r.length for r in idx.routes])[route][:, None]
    s = rng.uniform(-0.3, 1.3, (4000, 30)) * length
    s[:, :5] = np.round(s[:, :5] / GRID_STEP) * GRID_STEP  # exactly on grid points
    s[:, 5] = length[:, 0]  # exactly at the end
    got = _interp_routes(idx, route, s)
    want = _interp_routes_arrays(idx, route, s)
    assert got.shape == want.shape == (4000, 30, 2)
    np.testing.assert_array_equal(got, want)

"""The conventions of the official metric (../shared/reference/README.md), each on tiny
hand-made inputs whose answers are worked out by hand in the comments."""

from __future__ import annotations

import math

import numpy as np
import pytest

from metrics_helpers import rollouts_from_log, tiny_scenario
from mps_opt.data.types import Lane, ObjectType, TrafficLights
from mps_opt.metrics import compute_features, load_config, score_features
from mps_opt.metrics import estimators, interaction, kinematics, road
from mps_opt.metrics.config import FeatureSpec, HistogramSpec
from mps_opt.metrics.features import Features, scene_samples

T = 91


def straight(n, x0=0.0, step=1.0, y=0.0):
    """[n-agent] x increasing by ``step`` per step from x0 (one row per agent)."""
    return (np.asarray(x0, float).reshape(-1, 1) + step * np.arange(T)[None]).repeat(
        n // np.size(x0), axis=0), np.full((n, T), y, float)


# ------------------------------------------------------------------ kinematics


def test_central_difference_speed_is_3d_and_padded_with_nan():
    # x = 0, 1, 3, 6 and z = 0, 0, 4, 4 over 0.1 s steps:
    # step 1: dx = (3 - 0)/2 = 1.5, dz = 2 -> |(1.5, 0, 2)| = 2.5 m per step -> 25 m/s.
    x = np.array([0.0, 1.0, 3.0, 6.0])
    z = np.array([0.0, 0.0, 4.0, 4.0])
    speed, accel, w, dw = kinematics.kinematic_features(x, np.zeros(4), z, np.zeros(4), 0.1)
    assert math.isnan(speed[0]) and math.isnan(speed[-1])
    assert speed[1] == pytest.approx(25.0)
    # step 2: dx = (6 - 1)/2 = 2.5, dz = 2 -> sqrt(6.25 + 4) = 3.2016 -> 32.016 m/s
    assert speed[2] == pytest.approx(10 * math.sqrt(10.25))
    # accelerations: NaN at the two ends of each side (only 4 steps: all NaN).
    assert np.isnan(accel).all()


def test_angular_speed_wraps_the_heading_difference():
    # Headings 3.1, -3.1 (= 3.1832), -3.0: the 2-step delta at step 1 is -3.0 - 3.1 =
    # -6.1 rad, i.e. +0.1832 wrapped (after doubling and halving): 0.0916 rad per step.
    h = np.array([3.1, -3.1, -3.0])
    _, _, w, _ = kinematics.kinematic_features(np.zeros(3), np.zeros(3), np.zeros(3), h, 0.1)
    assert w[1] == pytest.approx((2 * math.pi - 6.1) / 2 / 0.1)


def test_kinematic_validity_is_a_central_and():
    v = np.array([True, True, True, True, True, False, True])
    speed_valid, accel_valid = kinematics.kinematic_validity(v)
    # speed[t] needs t-1 and t+1: never the ends; step 4 and 6 lose step 5.
    assert speed_valid.tolist() == [False, True, True, True, False, True, False]
    # acceleration[t] needs speed validity at t-1 and t+1.
    assert accel_valid.tolist() == [False, False, True, False, True, False, False]


def test_first_future_step_uses_the_logged_history():
    # One agent moving +1 m per step in the log; the rollout continues it, so the first
    # future step (index 11) has a finite speed of 10 m/s computed with step 10.
    x, y = straight(1)
    sc = tiny_scenario(x, y)
    f = compute_features(sc, rollouts_from_log(sc), traffic_lights=False)
    assert f.linear_speed.shape == (3, 1, 80)
    assert f.linear_speed[1, 0, 0] == pytest.approx(10.0)
    assert math.isnan(f.linear_speed[1, 0, -1])  # the last step has no successor
    assert np.isnan(f.linear_acceleration[1, 0, -2:]).all()


# ------------------------------------------------------------------ estimators


def test_histogram_bins_clip_pseudocount_and_nan_in_last_bin():
    spec = HistogramSpec(0.0, 10.0, 5, 0.1)  # bins [0,2) [2,4) [4,6) [6,8) [8,10]
    sim = np.array([[np.nan, 1.0, 3.0, 100.0, -5.0]])
    # bins: NaN -> 4 (last), 1 -> 0, 3 -> 1, 100 clipped to 10 -> 4, -5 clipped to 0 -> 0
    # counts + 0.1 = [2.1, 1.1, 0.1, 0.1, 2.1], total 5.5.
    log = np.array([[2.0, 10.0, 5.0]])  # 2.0 is an edge: the bin to its right (1)
    got = estimators.histogram_log_likelihood(log, sim, spec)
    np.testing.assert_allclose(got, np.log([[1.1 / 5.5, 2.1 / 5.5, 0.1 / 5.5]]), rtol=1e-6)


def test_bernoulli_uses_two_bins_with_pseudocount_0001():
    feat = FeatureSpec("collision_indication", 0.25, bernoulli_pseudocount=0.001)
    sim = np.array([[True], [False], [False], [False]])  # [K=4, N=1]
    got = estimators.scenario_log_likelihood(np.array([True]), sim, feat)
    assert got[0] == pytest.approx(math.log(1.001 / 4.002))


def test_independent_timesteps_pools_all_rollouts_and_steps_per_agent():
    spec = HistogramSpec(0.0, 2.0, 2, 0.0)
    pooled = FeatureSpec("f", 1.0, histogram=spec, independent_timesteps=True)
    per_step = FeatureSpec("f", 1.0, histogram=spec, independent_timesteps=False)
    sim = np.array([[[0.5, 1.5]], [[0.5, 0.5]]])  # [K=2, N=1, T=2]
    log = np.array([[0.5, 1.5]])
    # pooled: 3 of 4 samples in bin 0 -> p(0.5) = 3/4, p(1.5) = 1/4
    np.testing.assert_allclose(estimators.timeseries_log_likelihood(log, sim, pooled),
                               np.log([[0.75, 0.25]]))
    # per step: step 0 has 2/2 in bin 0; step 1 has 1/2 in bin 1
    np.testing.assert_allclose(estimators.timeseries_log_likelihood(log, sim, per_step),
                               np.log([[1.0, 0.5]]))


# ------------------------------------------------------------------ object distances


def _dist(ax, ay, bx, by, ah=0.0, bh=0.0, length=(4.0, 4.0), width=(2.0, 2.0)):
    x = np.array([[[ax], [bx]]], float)
    y = np.array([[[ay], [by]]], float)
    h = np.array([[[ah], [bh]]], float)
    return interaction.distance_to_nearest_object(
        x, y, h, np.array(length), np.array(width), np.ones((1, 2, 1), bool),
        np.array([0]))[0, 0, 0]


def test_rounded_box_distance_side_by_side():
    # 4x2 boxes 5 m apart along x: sharp gap 5 - 4 = 1; the rounding (0.7*2/2 = 0.7 m
    # radius) does not change a flat side: core gap 5 - 2*(2 - 0.7) = 2.4, minus 1.4 = 1.0.
    assert _dist(0, 0, 5, 0) == pytest.approx(1.0)


def test_rounded_box_distance_corner_to_corner():
    # 2x2 squares at (0,0) and (3,3): sharp corners (1,1),(2,2) are sqrt(2) apart; the
    # rounded boxes: cores of half size 0.3 -> corners (0.3,0.3),(2.7,2.7): 2.4*sqrt(2),
    # minus the two radii 0.7 -> 2.4*sqrt(2) - 1.4 = 1.9941.
    d = _dist(0, 0, 3, 3, length=(2, 2), width=(2, 2))
    assert d == pytest.approx(2.4 * math.sqrt(2) - 1.4)


def test_overlapping_boxes_have_negative_distance_and_collide():
    # 2x2 squares 1.5 apart: they overlap by 0.5 along x -> signed distance -0.5.
    assert _dist(0, 0, 1.5, 0, length=(2, 2), width=(2, 2)) == pytest.approx(-0.5)
    # rotated by 90 degrees a 4x2 box is a 2x4 box: at 2.5 m the 4-long side of A and
    # the 2-wide side of the rotated B: gap 2.5 - 2 - 1 = -0.5
    assert _dist(0, 0, 2.5, 0, bh=math.pi / 2) == pytest.approx(-0.5)


def test_rect_signed_distance_penetration_is_smallest_overlap():
    ca = interaction.box_corners_2d(np.array([0.0]), np.array([0.0]), 2.0, 1.0, np.array([0.0]))
    cb = interaction.box_corners_2d(np.array([3.5]), np.array([1.5]), 2.0, 1.0, np.array([0.0]))
    # overlap along x: 2 + 2 - 3.5 = 0.5; along y: 1 + 1 - 1.5 = 0.5 -> -0.5
    assert interaction.rect_signed_distance(ca, cb)[0] == pytest.approx(-0.5)


def test_nearest_object_ignores_self_and_invalid_and_counts_unevaluated():
    x = np.array([[[0.0, 0.0]], [[5.0, 5.0]], [[30.0, 30.0]]]).transpose(1, 0, 2)  # [1,3,2]
    y = np.zeros_like(x)
    valid = np.ones((1, 3, 2), bool)
    valid[0, 1, 1] = False  # the near object vanishes at step 1
    d = interaction.distance_to_nearest_object(x, y, np.zeros_like(x), np.full(3, 4.0),
                                               np.full(3, 2.0), valid, np.array([0]))
    # step 0: object 1 (not evaluated) at 5 m -> 1.0; step 1: object 2 at 30 m -> 26.0
    np.testing.assert_allclose(d[0, 0], [1.0, 26.0])
    alone = interaction.distance_to_nearest_object(x[:, :1], y[:, :1], x[:, :1] * 0,
                                                   np.array([4.0]), np.array([2.0]),
                                                   valid[:, :1], np.array([0]))
    assert (alone == interaction.EXTREMELY_LARGE_DISTANCE).all()


def test_distance_cap_keeps_values_below_the_cap_exact():
    rng = np.random.default_rng(0)
    x = rng.uniform(-30, 30, (2, 12, 5))
    y = rng.uniform(-30, 30, (2, 12, 5))
    h = rng.uniform(-3, 3, (2, 12, 5))
    L, W = rng.uniform(1, 5, 12), rng.uniform(0.5, 2.5, 12)
    v = rng.random((2, 12, 5)) > 0.1
    ev = np.array([0, 3, 7])
    exact = interaction.distance_to_nearest_object(x, y, h, L, W, v, ev)
    capped = interaction.distance_to_nearest_object(x, y, h, L, W, v, ev, cap=5.0)
    below = exact <= 5.0
    np.testing.assert_allclose(capped[below], exact[below])
    assert (capped[~below] > 5.0).all()


# ------------------------------------------------------------------ time to collision


def _ttc(other_x, other_y=0.0, other_h=0.0, ego_h=0.0, ego_speed=10.0, other_speed=5.0):
    x = np.array([[[0.0], [other_x]]])
    y = np.array([[[0.0], [other_y]]])
    h = np.array([[[ego_h], [other_h]]])
    sp = np.array([[[ego_speed], [other_speed]]])
    return interaction.time_to_collision(x, y, h, sp, np.array([4.0, 4.0]),
                                         np.array([2.0, 2.0]), np.ones((1, 2, 1), bool),
                                         np.array([0]))[0, 0, 0]


def test_ttc_to_the_object_ahead():
    # gap from ego front (x=2) to other back (24-2=22): 20 m at 10-5 m/s closing -> 4 s
    assert _ttc(24.0) == pytest.approx(4.0)
    assert _ttc(40.0) == 5.0  # 36 m / 5 m/s = 7.2 s, capped at 5
    assert _ttc(24.0, other_speed=12.0) == 5.0  # not closing in
    assert _ttc(-24.0) == 5.0  # behind


def test_ttc_corridor_heading_limits():
    # 70 degrees: allowed (lateral overlap large). Other's nearest corner offset along
    # ego axis: 2|cos70| + 1|sin70| = 1.6237; gap 20 - 2 - 1.6237 = 16.376 -> / 5 s
    assert _ttc(20.0, other_h=math.radians(70)) == pytest.approx(
        (20 - 2 - 2 * math.cos(math.radians(70)) - math.sin(math.radians(70))) / 5)
    assert _ttc(20.0, other_h=math.radians(80)) == 5.0  # beyond 75 degrees
    # The heading difference is not wrapped: pi-0.1 vs -pi+0.1 is "6.08 rad" -> excluded
    assert _ttc(-20.0, ego_h=math.pi - 0.1, other_h=-math.pi + 0.1, other_y=0.0) == 5.0
    # Small lateral overlap (0.3 m < 0.5): needs heading difference <= 10 degrees.
    # Other at y=1.7: |1.7| - 1 - 1 = -0.3 overlap.
    assert _ttc(24.0, other_y=1.7) == pytest.approx(4.0)
    # Rotated by 20 degrees the other's lateral half-extent is 2 sin20 + cos20 = 1.624;
    # at y = 2.4 the overlap is 2.4 - 1 - 1.624 = -0.22 (small): 20 > 10 degrees -> none.
    assert _ttc(24.0, other_y=2.4, other_h=math.radians(20)) == 5.0
    assert _ttc(24.0, other_y=1.7, other_h=math.radians(20)) < 5.0  # large overlap


# ------------------------------------------------------------------ road edges


def _edge(points):
    return road.RoadEdges.from_polylines([np.asarray(points, float)])


def test_road_edge_sign_left_is_on_road_and_max_over_corners():
    edges = _edge([[0, 0, 0], [100, 0, 0]])  # along +x: y > 0 is on-road
    x = np.array([[[50.0, 50.0]]])
    y = np.array([[[5.0, -5.0]]])
    z = np.full_like(x, 0.75)
    d = road.distance_to_road_edge(x, y, z, np.zeros_like(x), np.array([4.0]),
                                   np.array([2.0]), np.array([1.5]),
                                   np.ones_like(x, bool), edges)
    # on-road at y=5: corners at y 4 and 6 -> -4, -6 -> max -4; off-road at y=-5: corners
    # at -4, -6 -> +4, +6 -> max +6.
    np.testing.assert_allclose(d[0, 0], [-4.0, 6.0])


def test_road_edge_segment_choice_scales_z_by_3():
    # Lower edge at z=0 along y=0; an overpass edge at z=2 along y=4.5. The query at
    # (50, 4, 0) is 4 m from the lower edge, sqrt(0.5^2 + 2^2) = 2.06 m from the upper one
    # in plain 3-D, but sqrt(0.25 + 6^2) = 6.02 with z x3: the lower edge is chosen.
    edges = road.RoadEdges.from_polylines([np.array([[0, 0, 0], [100, 0, 0.0]]),
                                           np.array([[0, 4.5, 2], [100, 4.5, 2.0]])])
    q = np.array([[50.0, 4.0, 0.0]])
    assert edges.signed_distance(q)[0] == pytest.approx(-4.0)
    # Without the stretch the upper edge wins: 2-D distance 0.5, on its right -> +0.5.
    assert edges.signed_distance(q, z_stretch=1.0)[0] == pytest.approx(0.5)


def test_road_edge_sign_at_a_convex_vertex():
    # Polyline turning left: (0,0) -> (10,0) -> (10,10); the road is inside the corner.
    edges = _edge([[0, 0, 0], [10, 0, 0], [10, 10, 0]])
    pts = np.array([[12.0, -2.0, 0.0],  # outside, nearest the vertex: +sqrt(8)
                    [9.0, 1.0, 0.0],    # inside: -1
                    [11.0, 5.0, 0.0]])  # right of the second segment: +1
    np.testing.assert_allclose(edges.signed_distance(pts), [math.sqrt(8), -1.0, 1.0])


def test_road_edge_sign_at_a_concave_vertex():
    # Turning right: (0,0) -> (10,0) -> (10,-10); the road (left) wraps around the corner.
    edges = _edge([[0, 0, 0], [10, 0, 0], [10, -10, 0]])
    pts = np.array([[12.0, 2.0, 0.0],   # beyond the vertex on the road side: -sqrt(8)
                    [9.0, -1.0, 0.0]])  # inside the corner, off-road: +1
    np.testing.assert_allclose(edges.signed_distance(pts), [-math.sqrt(8), 1.0])


def test_nearest_segment_matches_brute_force():
    rng = np.random.default_rng(1)
    polys = [np.cumsum(rng.normal(0, 0.5, (rng.integers(2, 60), 3)) * [1, 1, 0.05], axis=0)
             + rng.uniform(-20, 20, 3) for _ in range(15)]
    polys.append(np.array([[-30.0, -30, 0], [30, 30, 0]]))  # one long segment
    edges = road.RoadEdges.from_polylines(polys)
    q = np.concatenate([rng.uniform(-25, 25, (400, 2)), rng.normal(0, 1, (400, 1))], axis=1)
    got = edges.signed_distance(q)
    # Brute force: the official formula over every segment.
    a, b = edges.start, edges.end
    ab, aq = b - a, q[:, None] - a
    t = np.clip(np.einsum("pmd,md->pm", aq[..., :2], ab[:, :2])
                / np.maximum((ab[:, :2] ** 2).sum(-1), 1e-300), 0, 1)
    r = aq - ab * t[..., None]
    i = np.argmin(np.sqrt(r[..., 0] ** 2 + r[..., 1] ** 2 + 9 * r[..., 2] ** 2), axis=1)
    d2 = np.hypot(r[np.arange(400), i, 0], r[np.arange(400), i, 1])
    np.testing.assert_allclose(np.abs(got), d2, atol=1e-9)


# ------------------------------------------------------------------ traffic lights


def _lights(state, lane_id=7, stop=(10.0, 0.0)):
    return TrafficLights(lane_id=np.full((T, 1), lane_id), state=np.full((T, 1), state),
                         stop_point=np.tile([[[stop[0], stop[1], 0.0]]], (T, 1, 1)),
                         valid=np.ones((T, 1), bool))


def _lane(lane_id, pts):
    return Lane(id=lane_id, points=np.asarray(pts, float), lane_type=road.SURFACE_STREET)


def test_red_light_violation_when_crossing_the_stop_point():
    lanes = road.LaneSegments.from_lanes([_lane(7, [[i, 0, 0] for i in range(21)])])
    x = (5.5 + np.arange(10.0))[None, None]  # crosses x=10 between steps 4 and 5
    y = np.zeros_like(x)
    v = np.ones_like(x, bool)
    lights = _lights(4)  # STOP
    lights = TrafficLights(lights.lane_id[:10], lights.state[:10], lights.stop_point[:10],
                           lights.valid[:10])
    hit = road.red_light_violation(x, y, v, lanes, lights)[0, 0]
    assert hit.tolist() == [False] * 5 + [True] + [False] * 4
    arrow = TrafficLights(lights.lane_id, np.ones_like(lights.state), lights.stop_point,
                          lights.valid)  # ARROW_STOP counts too
    assert road.red_light_violation(x, y, v, lanes, arrow)[0, 0, 5]
    go = TrafficLights(lights.lane_id, np.full_like(lights.state, 6), lights.stop_point,
                       lights.valid)
    assert not road.red_light_violation(x, y, v, lanes, go).any()
    v[0, 0, 5] = False  # not scored when the agent is invalid at that step
    assert not road.red_light_violation(x, y, v, lanes, lights).any()


def test_lane_matching_uses_the_official_formula():
    # The official distance is |(q - a) + t (b - a)|. For q = (8, 0.3): lane A, segment
    # (0,0)->(10,0): t = 0.8, |(8, 0.3) + (8, 0)| = 16.0; lane B, segment (7,2)->(9,2):
    # t = 0.5, |(1, -1.7) + (1, 0)| = 2.62. Lane B is matched although A is nearer.
    lanes = road.LaneSegments.from_lanes([_lane(1, [[0, 0, 0], [10, 0, 0]]),
                                          _lane(2, [[7, 2, 0], [9, 2, 0]])])
    assert road.match_lanes(np.array([[8.0, 0.3]]), lanes).tolist() == [2]


def test_lane_matching_includes_the_padding_segment_to_the_origin():
    # Lane 1 has 2 points, lane 2 has 3: padded with a zero point, lane 1 gets a segment
    # (51,0)->(0,0). For q = (53, 0) beyond lane 1's end:
    #   lane 1 real segment (50,0)->(51,0): t = 1, |(3,0) + (1,0)| = 4;
    #   lane 1 padding segment: (q - (51,0)).(-51, 0) < 0 -> t = 0, |(2, 0)| = 2;
    #   lane 2 (51,2.5)->(52,2.5): t = 1, |(2,-2.5) + (1,0)| = 3.905 (< 4).
    # Only the padding segment makes lane 1 the match.
    lanes = road.LaneSegments.from_lanes([
        _lane(1, [[50, 0, 0], [51, 0, 0]]),
        _lane(2, [[50, 2.5, 0], [51, 2.5, 0], [52, 2.5, 0]])])
    assert lanes.start.shape[0] == 2 + 2  # lane 1: real + padding; lane 2: two real
    assert road.match_lanes(np.array([[53.0, 0.0]]), lanes).tolist() == [1]
    longer = road.LaneSegments.from_lanes([
        _lane(1, [[50, 0, 0], [51, 0, 0]]),
        _lane(2, [[50, 2.5, 0], [51, 2.5, 0]]),   # now equally long: no padding at all
        ])
    assert longer.start.shape[0] == 2
    # lane 2 real (50,2.5)->(51,2.5): |(3,-2.5) + (1,0)| = 4.72 > 4 -> lane 1 anyway
    assert road.match_lanes(np.array([[53.0, 0.0]]), longer).tolist() == [1]


# ------------------------------------------------------------------ scene-level


def test_sim_agents_eval_agents_and_unevaluated_obstacles():
    # Track 0 (SDC) and track 1 (to predict) are evaluated; track 2 is simulated but not
    # evaluated; track 3 is invalid at step 10, so not simulated at all.
    x = np.stack([np.arange(T) * 1.0, np.arange(T) + 100.0, np.arange(T) + 5.0,
                  np.arange(T) + 2.0])
    y = np.zeros_like(x)
    valid = np.ones_like(x, bool)
    valid[3, 10] = False
    sc = tiny_scenario(x, y, valid=valid, tracks_to_predict=[1])
    sm = scene_samples(sc, rollouts_from_log(sc))
    assert sm.object_id.tolist() == [100, 101, 102]
    assert sm.eval_index.tolist() == [0, 1]
    f = compute_features(sc, rollouts_from_log(sc), traffic_lights=False)
    # SDC's nearest object is the unevaluated track 2, 5 m ahead: gap 1.0 (track 3 at 2 m
    # would overlap but is not simulated).
    np.testing.assert_allclose(f.distance_to_nearest_object[:, 0], 1.0)


def test_box_size_from_current_step_and_sim_valid_everywhere():
    x = np.stack([np.arange(T) * 1.0, np.arange(T) + 5.0])
    y = np.zeros_like(x)
    valid = np.ones_like(x, bool)
    valid[1, 40:] = False  # the log loses track 1; the rollouts keep it
    sc = tiny_scenario(x, y, valid=valid)
    lengths = sc.tracks.length.copy()
    lengths[1, 11:] = 10.0  # later logged sizes are ignored
    sc = sc.replace(tracks=type(sc.tracks)(**{**{k: getattr(sc.tracks, k) for k in (
        "x", "y", "z", "width", "height", "heading", "vx", "vy", "valid", "object_id",
        "object_type")}, "length": lengths}))
    f = compute_features(sc, rollouts_from_log(sc), traffic_lights=False)
    np.testing.assert_allclose(f.distance_to_nearest_object[1:, 0], 1.0)  # 4-m boxes
    # the log sample loses the obstacle where the log is invalid
    assert (f.distance_to_nearest_object[0, 0, 40 - 11:] == 1e10).all()


def test_ade_includes_the_history_and_min_ade_is_over_rollouts():
    x, y = straight(1)
    sc = tiny_scenario(x, y)
    r = rollouts_from_log(sc, num_rollouts=2)
    shifted = type(r)(r.scenario_id, r.object_id, r.x + np.array([1.0, 3.0])[:, None, None],
                      r.y, r.z, r.heading)
    f = compute_features(sc, shifted)
    # 80 future steps off by 1 m (rollout 0) or 3 m (rollout 1), 11 history steps exact
    np.testing.assert_allclose(f.ade[:, 0], [80 / 91, 240 / 91])
    m = score_features(f, load_config("2025"))
    assert m["average_displacement_error"] == pytest.approx(160 / 91)
    assert m["min_average_displacement_error"] == pytest.approx(80 / 91)


def _features(ttc, is_vehicle):
    E, F = ttc.shape[1:]
    z = np.zeros_like(ttc)
    return Features(valid=np.ones((E, F), bool),
                    object_type=np.where(is_vehicle, ObjectType.VEHICLE,
                                         ObjectType.PEDESTRIAN),
                    ade=np.zeros((ttc.shape[0] - 1, E)), linear_speed=z, linear_acceleration=z,
                    angular_speed=z, angular_acceleration=z,
                    distance_to_nearest_object=z + 10, time_to_collision=ttc,
                    distance_to_road_edge=z - 5, traffic_light_violation=z > 0)


def test_ttc_vehicles_only_in_pip167_all_agents_in_pip164():
    # Agent 0 (vehicle): log and sims all 5 s (top bin): p = (8 + 0.1) / (8 + 1) = 0.9.
    # Agent 1 (pedestrian): log 0.2 s (bin 0), sims 5 s: p = 0.1 / 9.
    ttc = np.full((3, 2, 4), 5.0)
    ttc[0, 1] = 0.2
    f = _features(ttc, np.array([True, False]))
    assert score_features(f, load_config("2024_pip167"))["time_to_collision_likelihood"] \
        == pytest.approx(0.9)
    # 1.6.4: exp(mean of 4 log 0.9 and 4 log(0.1/9)) = sqrt(0.9 * 0.1 / 9) = 0.1
    assert score_features(f, load_config("2024"))["time_to_collision_likelihood"] \
        == pytest.approx(0.1)


def test_metametric_is_the_weighted_sum_and_tl_fields_follow_the_version():
    f = _features(np.full((3, 2, 6), 5.0), np.array([True, True]))
    for name in ("2024", "2024_pip167", "2025"):
        cfg = load_config(name)
        m = score_features(f, cfg)
        want = sum(cfg.weight(k[:-len("_likelihood")]) * v for k, v in m.items()
                   if k.endswith("_likelihood"))
        assert m["metametric"] == pytest.approx(want)
        assert ("traffic_light_violation_likelihood" in m) == (name != "2024")
    assert sum(s.weight for s in load_config("2025").features.values()) == pytest.approx(1.0)


def test_collision_indication_is_ever_over_valid_log_steps():
    # 2 rollouts, 1 agent, 6 steps. Rollout 0 collides at step 3 (log-valid), rollout 1
    # only at step 5 where the log is invalid: that one does not count.
    f = _features(np.full((3, 1, 6), 5.0), np.array([True]))
    d = np.full((3, 1, 6), 10.0)
    d[1, 0, 3] = -0.1
    d[2, 0, 5] = -0.1
    valid = np.ones((1, 6), bool)
    valid[0, 5] = False
    f = Features(**{**f.__dict__, "distance_to_nearest_object": d, "valid": valid})
    m = score_features(f, load_config("2025"))
    assert m["simulated_collision_rate"] == pytest.approx(0.5)
    # log: no collision; sims: one of two -> p(no) = (1 + 0.001) / (2 + 0.002)
    assert m["collision_indication_likelihood"] == pytest.approx(1.001 / 2.002)

"""Factor definitions: hand-made scenes, brute-force references for the pruned scorers,
and geometric properties (hypothesis)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mps_opt.factors import (FieldParams, RoadEdgeIndex, box_points, collision_energy,
                             gaussian_field, heading_from_velocity, obstacle_energy,
                             resample_polyline, smoothing_energies)
from mps_opt.factors.fields import mahalanobis_sq
from mps_opt.problems import SmoothingWeights

FP = FieldParams()
angles = st.floats(-np.pi, np.pi, allow_nan=False)
coords = st.floats(-50, 50, allow_nan=False)
sizes = st.floats(0.5, 10, allow_nan=False)


def scene(xy, heading, F=1):
    """[1, 1, N, F, 2] / [1, 1, N, F] arrays of N static boxes."""
    xy = np.asarray(xy, np.float32)
    h = np.asarray(heading, np.float32)
    return (np.repeat(xy[None, None, :, None], F, 3), np.repeat(h[None, None, :, None], F, 3))


# ------------------------------------------------------------------ hand-made scenes

def test_two_overlapping_boxes_collide_far_apart_do_not():
    L, W = np.array([4.5, 4.5]), np.array([2.0, 2.0])
    xy, h = scene([[0, 0], [1.0, 0.3]], [0.0, 0.2])
    overlap = collision_energy(xy, h, L, W, FP).sum()
    xy, h = scene([[0, 0], [60.0, 0]], [0.0, 0.0])
    far = collision_energy(xy, h, L, W, FP).sum()
    assert overlap > 1.0  # each agent sees the other's center at m^2 < 0.1
    assert far == 0.0
    # touching bumper to bumper: between the two
    xy, h = scene([[0, 0], [4.5, 0]], [0.0, 0.0])
    touch = collision_energy(xy, h, L, W, FP).sum()
    assert 0.1 < touch < overlap


def test_collision_is_per_ordered_pair_and_summed_over_steps():
    L, W = np.array([4.0, 4.0]), np.array([2.0, 2.0])
    xy, h = scene([[0, 0], [0.0, 0.0]], [0.0, 0.0], F=3)
    e = collision_energy(xy, h, L, W, FP)
    # identical boxes at the same place: the center point has G = 1 -> v^2 = 1 per step
    np.testing.assert_allclose(e[0, 0], [3.0, 3.0], rtol=1e-6)


def test_box_on_road_edge_has_large_obstacle_energy():
    edge = resample_polyline(np.array([[-50.0, 0.0], [50.0, 0.0]]), 0.5)
    index = RoadEdgeIndex.build(edge, cell=1.0, neighbors=8, radius=10.0)
    L, W = np.array([4.5]), np.array([2.0])
    xy, h = scene([[3.0, 0.0]], [0.0])  # straddling the edge
    on = obstacle_energy(xy, h, L, W, index, FP).sum()
    xy, h = scene([[3.0, 20.0]], [0.0])
    off = obstacle_energy(xy, h, L, W, index, FP).sum()
    xy, h = scene([[3.0, 2.0]], [0.0])  # beside it, 2 m = 2 sigma_w
    near = obstacle_energy(xy, h, L, W, index, FP).sum()
    assert on > 0.99
    assert off == 0.0
    np.testing.assert_allclose(near, np.exp(-4.0), rtol=1e-4)


def test_absent_agents_take_no_part():
    L, W = np.array([4.0, 4.0]), np.array([2.0, 2.0])
    xy, h = scene([[0, 0], [0.5, 0.0]], [0.0, 0.0])
    e = collision_energy(xy, h, L, W, FP, present=np.array([[True, False]]))
    assert e.sum() == 0.0


# ------------------------------------------------------------------ brute force

def brute_collision(xy, h, L, W, fp):
    K, J, N, F = h.shape
    sl, sw = fp.sigmas(L, W)
    out = np.zeros((K, J, N))
    for k in range(K):
        for j in range(J):
            for t in range(F):
                for i in range(N):
                    for m in range(N):
                        if i != m:
                            q = box_points(xy[k, j, m, t].astype(float), float(h[k, j, m, t]),
                                           L[m], W[m])
                            v = gaussian_field(q, xy[k, j, i, t].astype(float),
                                               float(h[k, j, i, t]), sl[i], sw[i],
                                               fp.cutoff).max()
                            out[k, j, i] += v * v
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_pruned_collision_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    K, J, N, F = 2, 3, 6, 4
    xy = rng.uniform(-8, 8, (K, J, N, F, 2)).astype(np.float32)
    h = rng.uniform(-np.pi, np.pi, (K, J, N, F)).astype(np.float32)
    L, W = rng.uniform(1, 5, N), rng.uniform(0.8, 2.5, N)
    fp = FieldParams(length_scale=1.3, width_scale=0.8, cutoff=2.5)
    ref = brute_collision(xy, h, L, W, fp)
    assert ref.max() > 0.5  # the scene has real overlaps
    np.testing.assert_allclose(collision_energy(xy, h, L, W, fp), ref, atol=1e-5)


def test_pruned_obstacle_equals_brute_force_with_all_points_nearby():
    rng = np.random.default_rng(2)
    K, J, N, F = 2, 2, 4, 3
    xy = rng.uniform(-8, 8, (K, J, N, F, 2)).astype(np.float32)
    h = rng.uniform(-np.pi, np.pi, (K, J, N, F)).astype(np.float32)
    L, W = rng.uniform(1, 5, N), rng.uniform(0.8, 2.5, N)
    pts = rng.uniform(-10, 10, (150, 2))
    index = RoadEdgeIndex.build(pts, cell=1.0, neighbors=150, radius=100)  # every point
    sl, sw = FP.sigmas(L, W)
    ref = np.zeros((K, J, N))
    for k, j, i, t in np.ndindex(K, J, N, F):
        v = gaussian_field(pts, xy[k, j, i, t].astype(float), float(h[k, j, i, t]),
                           sl[i], sw[i], FP.cutoff).max()
        ref[k, j, i] += v * v
    np.testing.assert_allclose(obstacle_energy(xy, h, L, W, index, FP), ref, atol=1e-5)


def test_nearby_points_are_the_nearest_to_the_cell_center():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-20, 20, (400, 2))
    index = RoadEdgeIndex.build(pts, cell=1.0, neighbors=5, radius=30)
    q = np.array([[0.3, 0.4], [-7.2, 11.9]])
    got = index.nearby(q)
    for qi, g in zip(q, got):
        center = index.grid_origin + (np.floor((qi - index.grid_origin)) + 0.5)
        d = np.linalg.norm(pts - center, axis=1)
        expect = pts[np.argsort(d)[:5]]
        g = np.asarray(g, np.float64)
        key = lambda a: a[np.lexsort(a.T[::-1])]  # noqa: E731  order-free comparison
        np.testing.assert_allclose(key(g), key(expect), atol=1e-5)
    far = index.nearby(np.array([[1e5, 1e5]]))
    assert np.all(far > 1e6)  # outside the grid: the sentinel, field 0


def test_smoothing_energies_by_hand():
    w = SmoothingWeights(1.0, 1.0, 1.0, 2.0, 0.1)
    cur = np.array([0.0, 0.0, 1.0, 0.0])
    states = np.array([[0.1, 0.0, 1.0, 0.0], [0.3, 0.0, 2.0, 0.0]])  # F = 2
    anchors = np.array([[0.0, 0.0], [9.0, 9.0]])  # a^F unused by f_M
    goal = np.array([0.3, 1.0])
    e = smoothing_energies(states, anchors, goal, cur, w)
    assert e["motion"] == pytest.approx(0.01)
    assert e["goal"] == pytest.approx(1.0)
    assert e["linear_motion"] == pytest.approx(0.0 + (0.3 - 0.1 - 0.1) ** 2)
    assert e["velocity_change"] == pytest.approx(2.0 * 1.0)


# ------------------------------------------------------------------ properties

@settings(max_examples=60, deadline=None)
@given(coords, coords, angles, sizes, sizes, angles, coords, coords)
def test_box_points_rotate_and_translate_with_the_box(x, y, h, L, W, phi, tx, ty):
    R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    p = box_points(np.array([x, y]), h, L, W)
    moved = box_points(R @ np.array([x, y]) + [tx, ty], h + phi, L, W)
    np.testing.assert_allclose(moved, p @ R.T + [tx, ty], atol=1e-7 * (1 + abs(x) + abs(y)))


@settings(max_examples=60, deadline=None)
@given(coords, coords, angles, sizes, sizes)
def test_box_points_geometry(x, y, h, L, W):
    p = box_points(np.array([x, y]), h, L, W)
    np.testing.assert_allclose(p[0], [x, y], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(p[1] - p[0]), L / 2, rtol=1e-9)  # front
    np.testing.assert_allclose(np.linalg.norm(p[2] - p[0]), W / 2, rtol=1e-9)  # left
    np.testing.assert_allclose(np.linalg.norm(p[5:] - p[0], axis=1), np.hypot(L, W) / 2,
                               rtol=1e-9)
    fwd = np.array([np.cos(h), np.sin(h)])
    assert (p[1] - p[0]) @ fwd > 0  # front is ahead
    left = p[2] - p[0]
    assert fwd[0] * left[1] - fwd[1] * left[0] > 0  # left is to the left (2-D cross product)


@settings(max_examples=60, deadline=None)
@given(coords, coords, angles, sizes, sizes, st.floats(-8, 8), st.floats(-8, 8))
def test_field_is_point_symmetric_and_peaks_at_the_center(x, y, h, L, W, dx, dy):
    sl, sw = FP.sigmas(np.array(L), np.array(W))
    c = np.array([x, y])
    q = np.array([[x + dx, y + dy], [x - dx, y - dy], [x, y]])
    g = gaussian_field(q, c, h, sl, sw, FP.cutoff)
    assert g[0] == pytest.approx(g[1], rel=1e-9, abs=1e-12)
    assert g[2] == 1.0
    assert 0.0 <= g[0] <= 1.0


@settings(max_examples=60, deadline=None)
@given(angles, sizes, sizes, st.floats(-8, 8), st.floats(-8, 8))
def test_field_mirror_symmetry_in_the_agent_frame(h, L, W, u, v):
    """G(u, v) = G(u, -v) = G(-u, v) in the agent's (along, across) coordinates, and the
    width along the heading is set by the length."""
    sl, sw = FP.sigmas(np.array(L), np.array(W))
    f, l = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
    pts = np.array([u * f + v * l, u * f - v * l, -u * f + v * l])
    m2 = mahalanobis_sq(pts, np.zeros(2), h, sl, sw)
    np.testing.assert_allclose(m2, m2[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(m2[0], (u / sl) ** 2 + (v / sw) ** 2, rtol=1e-9, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(coords, coords), min_size=2, max_size=6),
       st.floats(0.1, 3.0))
def test_resampled_polyline_keeps_ends_and_spacing(pts, spacing):
    p = np.array(pts, dtype=np.float64)
    q = resample_polyline(p, spacing)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    if (seg <= 1e-9).all():  # one distinct point (vertices within 1e-9 m are repeats)
        assert q.shape == (1, 2)
        np.testing.assert_allclose(q[0], p[0], atol=1e-9)
        return
    np.testing.assert_allclose(q[0], p[0], atol=1e-9)
    np.testing.assert_allclose(q[-1], p[-1], atol=1e-9)
    assert np.linalg.norm(np.diff(q, axis=0), axis=1).max() <= spacing + 1e-9


def test_headings_follow_velocity_and_hold_when_slow():
    v = np.array([[1.0, 0.0], [0.0, 0.1], [0.0, 2.0], [0.0, 0.0]])
    h = heading_from_velocity(v, 0.7, min_speed=0.5)
    np.testing.assert_allclose(h, [0.0, 0.0, np.pi / 2, np.pi / 2])
    h = heading_from_velocity(np.zeros((3, 2)), -2.0, min_speed=0.5)
    np.testing.assert_allclose(h, [-2.0, -2.0, -2.0])

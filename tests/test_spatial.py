"""Spatial indexes: memory bounded by the number of map points, not the map's extent,
and the same lookups as a dense grid."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mps_opt.factors import FieldParams, RoadEdgeIndex, gaussian_field, obstacle_energy
from mps_opt.map.road_edges import road_edge_grid
from mps_opt.spatial import MAX_RESAMPLED_SEGMENT, STRIDE, OccupiedCells, segment_steps

from corrupt_scenes import FAR, real, with_far_road_edge

REPO = Path(__file__).resolve().parents[2]


def test_compiled_half_planes_equal_the_array_code_on_a_real_map():
    # the keep-on-road half-planes of constrained_qp: the compiled pass (a grid with a
    # dense cell table) gives bit for bit what the array code (the sparse-table path) does,
    # at points around the real map's road edges, outside its box and NaN
    sc = real()
    grid = road_edge_grid(sc.road_map, 1.0, 5.0)
    assert grid.occupied.dense is not None
    sparse = dataclasses.replace(grid, occupied=dataclasses.replace(grid.occupied, dense=None),
                                 _derived={})
    rng = np.random.default_rng(3)
    mid = 0.5 * (grid.start + grid.end)
    pts = mid[rng.integers(0, len(mid), 20000)] + rng.normal(0, 4.0, (20000, 2))
    pts[:3] = [[np.nan, 0.0], [1e9, 1e9], [-1e9, 5.0]]
    pts = pts.reshape(100, 200, 2)
    fast, slow = grid.half_planes(pts), sparse.half_planes(pts)
    assert fast[3].sum() > 5000 and not fast[3].all()  # near and far points both
    for a, b in zip(fast, slow):
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)


def test_bounded_exact_half_planes_equal_the_unbounded_within_the_bound():
    # scp asks only for the points within the grid's radius of their edge: with
    # max_distance the k-d tree search is bounded, and every such point comes back bit
    # for bit as without the bound (points just past it too: the bound has slack)
    sc = real()
    grid = road_edge_grid(sc.road_map, 1.0, 5.0)
    rng = np.random.default_rng(4)
    mid = 0.5 * (grid.start + grid.end)
    pts = mid[rng.integers(0, len(mid), 20000)] + rng.normal(0, 8.0, (20000, 2))
    pts = pts.reshape(100, 200, 2)
    full = grid.exact_half_planes(pts)
    assert full[3].all()  # at any distance
    for bound in (0.5, 5.0):
        part = grid.exact_half_planes(pts, max_distance=bound)
        within = np.abs(full[2]) <= bound
        assert 1000 < within.sum() < within.size
        assert part[3][within].all() and not part[3].all()  # far points not looked up
        for a, b in zip(full, part):
            assert a.shape == b.shape
            np.testing.assert_array_equal(a[within], b[within])


def test_sparse_and_dense_row_maps_agree():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 60, (300, 2))
    occ = OccupiedCells.near(pts, np.zeros(2), 1.0, (80, 80), 3.0)
    assert occ.dense is not None  # a small box: the dense row map
    sparse = dataclasses.replace(occ, dense=None)
    ix = rng.integers(-5, 90, 20000)
    iy = rng.integers(-5, 90, 20000)
    g = np.stack([ix, iy], -1).astype(np.float64)
    g[:5] = [np.nan, 3.0]  # NaN states are outside
    np.testing.assert_array_equal(occ.rows(g), sparse.rows(g))
    rows = occ.rows(g)
    assert (rows[:5] == -1).all()
    hit = rows >= 0
    np.testing.assert_array_equal(occ.keys[rows[hit]], ix[hit] * STRIDE + iy[hit])
    assert not hit[:5].any()
    # every cell whose center is within the reach of a point is occupied (a superset:
    # the square of ceil(reach / cell) + 1 cells around each point's cell)
    gx, gy = np.meshgrid(np.arange(80), np.arange(80), indexing="ij")
    centers = np.stack([gx.ravel() + 0.5, gy.ravel() + 0.5], -1)
    d = np.linalg.norm(centers[:, None] - pts[None], axis=-1).min(1)
    within = d <= 3.0
    assert (occ.rows(centers[within] - 0.5) >= 0).all()
    d_occ = np.linalg.norm(occ.centers()[:, None] - pts[None], axis=-1).min(1)
    assert d_occ.max() <= np.sqrt(2) * 5.5


def test_far_point_adds_a_few_cells_and_is_still_seen():
    """A lone point 4000 km away: a handful of table rows, and its field is exact."""
    edge = np.stack([np.linspace(-50, 50, 201), np.zeros(201)], -1)
    near_only = RoadEdgeIndex.build(edge)
    both = RoadEdgeIndex.build(np.concatenate([edge, [[FAR, -FAR]]]))
    assert both.occupied.dense is None  # the box is 4000 km wide: sorted keys
    assert len(both.table) - len(near_only.table) < 25 * 25
    fp = FieldParams()
    L, W = np.array([4.5]), np.array([2.0])
    xy = np.array([FAR + 1.0, -FAR + 0.5], np.float32).reshape(1, 1, 1, 1, 2)
    h = np.zeros((1, 1, 1, 1), np.float32)
    e = obstacle_energy(xy, h, L, W, both, fp)
    sl, sw = fp.sigmas(L, W)
    v = gaussian_field(np.array([[FAR, -FAR]]), xy.reshape(2).astype(float), 0.0, sl[0],
                       sw[0], fp.cutoff).max()
    assert e.item() > 0.01
    # float32 scoring of coordinates of 4e6 m cancels digits: a loose tolerance
    np.testing.assert_allclose(e.item(), v * v, rtol=0.1)


def test_far_vertex_segments_are_not_resampled():
    assert segment_steps(np.array([10.0, MAX_RESAMPLED_SEGMENT * 2]), 0.5).tolist() == [20, 1]
    sc = with_far_road_edge(real())
    grid = road_edge_grid(sc.road_map, 1.0, 5.0)
    base = road_edge_grid(real().road_map, 1.0, 5.0)
    assert grid.occupied.dense is None
    assert len(grid.nearest) < 1.1 * len(base.nearest) + 500
    # beside the far vertex, one of its two segments is found
    e0 = sc.road_map.road_edges[0].points
    vertex = e0[len(e0) // 2, :2]
    q = vertex[None] + [[0.0, 1.0]]
    seg = grid.segment_of(q)[0]
    assert seg >= 0
    assert np.allclose(grid.end[seg], vertex) or np.allclose(grid.start[seg], vertex)


@pytest.mark.skipif(not sys.platform.startswith("linux"),
                    reason="reads the child's peak memory from /proc/self/status")
def test_far_map_runs_in_bounded_memory(tmp_path):
    """The whole pipeline (loading, all four indexes, a short closed loop, the offroad
    metric) on a map spanning 4000 km peaks far below the dense grid's gigabytes."""
    from mps_opt.data.womd import write_tfrecord_scenarios

    path = tmp_path / "far.tfrecord"
    write_tfrecord_scenarios(path, [with_far_road_edge(real())])
    script = textwrap.dedent(f"""
        import resource
        # a regression fails with MemoryError here instead of exhausting the machine
        resource.setrlimit(resource.RLIMIT_AS, (12 << 30, 12 << 30))
        from mps_opt.data import load_scenario
        from mps_opt.metrics import compute_metrics
        from mps_opt.proposals.map_index import build_map_index
        from mps_opt.map.road_edges import road_edge_grid
        from mps_opt.sim.config import resolve_run_config
        from mps_opt.sim.loop import Simulator
        sc = load_scenario({str(path)!r})
        build_map_index(sc.road_map)
        road_edge_grid(sc.road_map).exact_half_planes(sc.tracks.xy[:, 10])
        cfg = resolve_run_config(sim={{"rollouts": 2, "steps": 20, "candidates": 8}})
        ro, stats = Simulator(cfg).run(sc)
        assert "exception" not in stats.status_counts, stats.status_counts
        m = compute_metrics(sc, ro, "2024")
        # VmHWM is this process's own peak: ru_maxrss would also count the parent's,
        # which the kernel carries over the exec of a vforked child (pytest's peak)
        peak = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")]
        print("maxrss_kb", peak[0].split()[1])
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         cwd=REPO, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    rss_gb = int(out.stdout.split("maxrss_kb")[1]) / 2 ** 20
    assert rss_gb < 1.5, rss_gb


@pytest.mark.parametrize("bad, problem", [
    (np.nan, "points has nan at vertex"),
    (np.inf, "points has inf at vertex"),
    (2.0e7, "beyond +-1e+07 m"),
])
def test_corrupt_map_geometry_is_one_line_naming_file_feature_and_field(tmp_path, bad, problem):
    from corrupt_scenes import proto_of, write_records

    sc = real()
    proto = proto_of(sc)
    feature = next(f for f in proto.map_features if f.HasField("road_edge"))
    feature.road_edge.polyline[1].x = bad
    path = write_records(tmp_path / "bad.tfrecord", [proto.SerializeToString()])
    out = subprocess.run([sys.executable, "-m", "mps_opt", "inspect", str(path)],
                         capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert str(path) in lines[0] and f"road_edge feature {feature.id}" in lines[0]
    assert problem in lines[0]


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 60), st.integers(1, 60), st.integers(1, 25), st.floats(0.1, 8.0),
       st.integers(0, 2 ** 31 - 1))
def test_near_cells_by_dilation_equal_the_per_offset_search(gx, gy, q, reach, seed):
    """A moderate box searches its near cells as a dilated boolean grid; points outside
    the box (within reach of it or not) count as in the per-offset key search."""
    import mps_opt.spatial as spatial

    pts = np.random.default_rng(seed).uniform(-15, 75, (q, 2))
    fast = OccupiedCells.near(pts, np.zeros(2), 1.0, (gx, gy), reach)
    old = spatial._DILATE_MAX
    try:
        spatial._DILATE_MAX = 0
        slow = OccupiedCells.near(pts, np.zeros(2), 1.0, (gx, gy), reach)
    finally:
        spatial._DILATE_MAX = old
    np.testing.assert_array_equal(fast.keys, slow.keys)

"""The shared road-edge index: one cache per road map, dropped with the map, and the same
structures served to proposals, factors and constraints."""

from __future__ import annotations

import gc

import numpy as np

from mps_opt.data.types import Polyline, RoadMap
from mps_opt.map import road_edges as re_
from mps_opt.map.road_edges import edge_segments, per_map, point_index, road_edge_grid


def _map(shift: float = 0.0) -> RoadMap:
    pts = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 10.0, 0.0]])
    pts[:, 0] += shift
    return RoadMap(road_edges=(Polyline(id=1, points=pts),))


def test_per_map_builds_once_and_forgets_a_freed_map():
    m = _map()
    calls = []
    build = lambda: calls.append(1) or len(calls)  # noqa: E731
    assert per_map(m, ("k",), build) == 1
    assert per_map(m, ("k",), build) == 1  # cached
    assert per_map(m, ("other",), build) == 2
    mid = id(m)
    del m
    gc.collect()
    assert mid not in re_._maps  # the entry died with its map


def test_a_new_map_never_gets_another_maps_structures():
    a = _map(0.0)
    seg_a = edge_segments(a).start.copy()
    del a
    gc.collect()
    for shift in (5.0, 7.0, 9.0):  # new maps may reuse the freed id
        b = _map(shift)
        np.testing.assert_array_equal(edge_segments(b).start[:, 0], seg_a[:, 0] + shift)
        del b
        gc.collect()


def test_consumers_share_the_index_of_a_map():
    from mps_opt.proposals.map_index import build_map_index

    m = _map()
    assert edge_segments(m) is edge_segments(m)
    assert build_map_index(m).edges is edge_segments(m)
    assert road_edge_grid(m, 1.0, 5.0) is road_edge_grid(m, 1.0, 5.0)
    idx = point_index(m, np.array([1.0, 2.0]), radius=6.0)
    assert point_index(m, np.array([1.0, 2.0]), radius=6.0) is idx
    assert point_index(m, np.array([0.0, 0.0]), radius=6.0) is not idx
    # off-road: right of the first edge (the road keeps to the left of x = 0..10, y = 0)
    off = edge_segments(m).offroad(np.array([[5.0, -1.0], [5.0, 1.0]]))
    assert off.tolist() == [True, False]


def test_the_grid_drops_zero_length_segments_the_proposals_keep():
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    m = RoadMap(road_edges=(Polyline(id=1, points=pts),))
    assert edge_segments(m).num_segments == 2
    assert road_edge_grid(m).num_segments == 1

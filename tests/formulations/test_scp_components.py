"""scp's connected components of the pair graph: the same as scipy's on any graph."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from mps_opt.formulations._scp import _components


def _reference(N, pi, pj, ri):
    involved = np.zeros(N, bool)
    involved[pi] = involved[pj] = involved[ri] = True
    _, label = connected_components(coo_matrix((np.ones(len(pi)), (pi, pj)), shape=(N, N)),
                                    directed=False)
    label = np.where(involved, label, -1)
    order = {c: n for n, c in enumerate(sorted({int(c) for c in label if c >= 0},
             key=lambda c: np.flatnonzero(label == c).min()))}
    return np.array([order.get(int(c), -1) for c in label])


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 40).flatmap(lambda N: st.tuples(
    st.just(N),
    st.lists(st.tuples(st.integers(0, N - 1), st.integers(0, N - 1)), max_size=60),
    st.lists(st.integers(0, N - 1), max_size=10))))
def test_components_match_scipy(case):
    N, edges, road = case
    edges = [(min(a, b), max(a, b)) for a, b in edges if a != b]
    pi = np.array([a for a, _ in edges], np.int64)
    pj = np.array([b for _, b in edges], np.int64)
    ri = np.array(road, np.int64)
    comps, label = _components(N, (pi, pj), (ri,))
    want = _reference(N, pi, pj, ri)
    np.testing.assert_array_equal(label, want)
    assert len(comps) == (want.max() + 1 if (want >= 0).any() else 0)
    for c, agents in enumerate(comps):
        np.testing.assert_array_equal(agents, np.flatnonzero(want == c))

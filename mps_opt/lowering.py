"""Lowering of trajectory problems to backend-neutral QPs.

The smoothing problem (f_M, f_G, f_L, f_A, defined once by
:func:`mps_opt.factors.smooth.axis_operator`) of one trajectory is linear least
squares ``E(x) = sum_r w_r (J x - b)_r^2`` in the 4F states; as a QP that is
``P = 2 J'WJ``, ``q = -2 J'W b``, ``constant = b'Wb`` so that ``0.5 x'Px + q'x + constant``
is exactly the energy. J and W depend only on (F, weights); b is linear in the anchors,
goal and current state, so every trajectory of a batch shares P and the pattern.

Variable layout of one trajectory: ``x[4 (t-1) + k]`` for step t = 1..F and
k = 0..3 = (x, y, vx, vy). Positions are local to the current position ``s^0_xy``
(the QP is translation invariant, and solver tolerances then act on meters of motion,
not on world coordinates in the thousands); :class:`QuadraticProgram.offset` shifts back.
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.sparse as sp

from mps_opt.factors.smooth import axis_operator, row_weights
from mps_opt.problems import QuadraticProgram, SmoothingProblem, SmoothingWeights


def state_index(t: np.ndarray | int, k: np.ndarray | int) -> np.ndarray:
    """Flat variable index of step t (1-based) and component k (0..3)."""
    return 4 * (np.asarray(t) - 1) + np.asarray(k)


@functools.lru_cache(maxsize=32)
def smoothing_jacobian(horizon: int, weights: SmoothingWeights) -> tuple[sp.csr_matrix, np.ndarray]:
    """(J [6F, 4F] sparse, w [6F]) of the smoothing residuals of one trajectory: the
    per-axis operator of :func:`mps_opt.factors.smooth.axis_operator` laid out on the
    interleaved states.

    Row blocks per axis d (x then y): f_M (t = 1..F-1), f_G (t = F), f_L (t = 1..F),
    f_A (t = 1..F); 3F rows per axis.
    """
    F = horizon
    op = axis_operator(F, weights.dt)
    r, c = np.nonzero(op.A)
    vals = op.A[r, c]
    t = c % F + 1  # per-axis column c is p_t (c < F) or v_t
    kind = np.where(c < F, 0, 2)
    rows = np.concatenate([r, r + 3 * F])
    cols = np.concatenate([state_index(t, kind), state_index(t, kind + 1)])
    J = sp.csr_matrix((np.concatenate([vals, vals]), (rows, cols)), shape=(6 * F, 4 * F))
    return J, np.tile(row_weights(F, weights), 2)


@functools.lru_cache(maxsize=32)
def _data_operator(horizon: int, dt: float) -> sp.csr_matrix:
    """B [3F, F+3] of :func:`~mps_opt.factors.smooth.axis_operator` as CSR (a product
    touches only its nonzeros, so a non-finite value stays in its own rows)."""
    return sp.csr_matrix(axis_operator(horizon, dt).B)


def smoothing_rhs(anchors: np.ndarray, goals: np.ndarray, current: np.ndarray,
                  dt: float) -> np.ndarray:
    """b [B..., 6F] of the smoothing residuals (``B d`` per axis, x then y), positions
    local to ``current[..., :2]``.

    anchors [B..., F, 2], goals [B..., 2], current [B..., 4] (m, m/s)."""
    F = anchors.shape[-2]
    batch = anchors.shape[:-2]
    p0 = current[..., None, :2]
    d = np.zeros(batch + (2, F + 3), np.result_type(anchors, goals, current, np.float64))
    d[..., : F - 1] = (anchors[..., : F - 1, :] - p0).swapaxes(-1, -2)
    d[..., F] = goals - current[..., :2]
    d[..., F + 2] = current[..., 2:]  # p_0 is the local origin: its column stays 0
    flat = d.reshape(-1, F + 3)
    b = (_data_operator(F, float(dt)) @ flat.T).T
    return b.reshape(batch + (6 * F,))


def smoothing_energy(states: np.ndarray, anchors: np.ndarray, goals: np.ndarray,
                     current: np.ndarray, weights: SmoothingWeights) -> np.ndarray:
    """[B...] energy sum w r^2 of the smoothing factors at states [B..., F, 4] (world)."""
    F = anchors.shape[-2]
    J, w = smoothing_jacobian(F, weights)
    x = states.copy()
    x[..., :2] -= current[..., None, :2]
    x = x.reshape(x.shape[:-2] + (4 * F,))
    b = smoothing_rhs(anchors, goals, current, weights.dt)
    r = (J @ x.reshape(-1, 4 * F).T).T.reshape(b.shape) - b
    return np.einsum("...r,r->...", r * r, w)


@functools.lru_cache(maxsize=32)
def smoothing_qp_matrices(horizon: int, weights: SmoothingWeights) -> tuple[sp.csc_matrix, sp.csr_matrix, np.ndarray]:
    """(P = 2 J'WJ [4F, 4F] CSC, J, w) for one trajectory. Built once per horizon and
    weights: every QP of a run shares these objects (a QuadraticProgram keeps a P that is
    already float64 CSC), so they are never modified in place."""
    J, w = smoothing_jacobian(horizon, weights)
    P = sp.csc_matrix(2.0 * (J.T @ sp.diags(w) @ J))
    P.sort_indices()
    return P, J, w


def smoothing_q(J: sp.csr_matrix, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """q = -2 J'W b for b [B..., R] -> [B..., n]."""
    flat = b.reshape(-1, b.shape[-1])
    q = -2.0 * (J.T @ (flat * w).T).T
    return np.ascontiguousarray(q.reshape(b.shape[:-1] + (J.shape[1],)))


def smoothing_to_qp(problem: SmoothingProblem) -> QuadraticProgram:
    """The smoothing problem as an unconstrained (m = 0) batched QP over [B..., 4F].

    The result's solution (through ``variable_shape`` and ``offset``) is [B..., F, 4] in
    the world frame.
    """
    F = problem.horizon
    P, J, w = smoothing_qp_matrices(F, problem.weights)
    b = smoothing_rhs(np.asarray(problem.anchors, float), np.asarray(problem.goals, float),
                      np.asarray(problem.current, float), problem.weights.dt)
    q = smoothing_q(J, w, b)
    batch = problem.batch_shape
    initial = None
    if problem.initial is not None:
        x0 = np.array(problem.initial, dtype=np.float64)
        x0[..., :2] -= problem.current[..., None, :2]
        initial = x0.reshape(batch + (4 * F,))
    return QuadraticProgram(
        P=P, q=q, A=sp.csc_matrix((0, 4 * F)), l=np.zeros(0), u=np.zeros(0),
        valid=None if problem.valid is None else np.asarray(problem.valid, bool),
        initial=initial, variable_shape=(F, 4), offset=trajectory_offset(problem.current, F),
        constant=np.einsum("...r,r->...", b * b, w))


def trajectory_offset(current: np.ndarray, horizon: int) -> np.ndarray:
    """[B..., F, 4] offset that maps local states back to the world frame."""
    off = np.zeros(current.shape[:-1] + (horizon, 4))
    off[..., :2] = current[..., None, :2]
    return off


def smoothing_solution_dense(problem: SmoothingProblem) -> np.ndarray:
    """[B..., F, 4] exact solution by a sparse factorization of P (reference / fallback)."""
    qp = smoothing_to_qp(problem)
    import scipy.sparse.linalg as spla

    lu = spla.splu(qp.P.tocsc())
    q = qp.q.reshape(-1, qp.num_variables)
    x = -lu.solve(np.ascontiguousarray(q.T)).T
    F = problem.horizon
    return x.reshape(problem.batch_shape + (F, 4)) + qp.offset

"""The compiled inner loop of :mod:`mps_opt.solvers.active_set`: the dual active-set
method of Goldfarb and Idnani for one strictly convex QP, run for every item of a batch
in parallel (numba ``prange``, one item per task).

Per item: ``min 0.5 x'Px + q'x  s.t.  g_i . x <= h_i`` over the one-sided rows (the
finite upper sides ``a_r x <= u_r`` and lower sides ``-a_r x <= -l_r`` of A's rows; an
equality row is its two sides). With ``C = P^-1`` (dense, shared by every item) and the
active set W (multipliers lambda_W, L the Cholesky factor of ``M_W = G_W C G_W'``), the
method starts at the unconstrained optimum ``x = -C q`` with W empty and repeats: take
the most violated row p, and with

    y = L^-1 G_W C g_p,    r = L'^-1 y,    (G d)_p = g_p C g_p - y . y

(d the primal direction ``C g_p - C G_W' r``, never formed) take the smaller of the full
step ``t2 = violation_p / (G d)_p`` (p becomes tight and joins W) and the partial step
``t1 = min_{w: r_w > 0} lambda_w / r_w`` (that row's multiplier reaches 0 and it leaves
W; then the same p again): ``lambda_W -= t r``, ``lambda_p += t``. Every step keeps the
KKT stationarity and the dual signs, and the objective grows, so the method ends (in
exact arithmetic) at the optimum or proves the QP infeasible (p depends on W,
``(G d)_p ~ 0``, and no row can leave). The primal point ``x = C (-q - G_W' lambda)`` is
formed when a row joins W, by a banded solve with the Cholesky factor of P.

A step that drops a row costs O(|W|^2), one that adds a row O(|W|^2 + |W| nnz(g) +
nnz(g_p) n + n p + nnz(A)) (p: the band of P; the new column of M_W is G_W (C g_p), with
C g_p a sum of nnz(g_p) contiguous rows of C). The set of a constrained smoothing QP
holds a few to about 150 rows (a trajectory held along a road edge: one row per step).
With a shared H = A C A' (every item has the same A) an added row costs O(|W|^2 + m |W|)
instead: M_W's entries are H's, and A x is formed from H's rows (:func:`_shared_ax`); x
is formed once at the end.

Both triangular solves with L read its rows (contiguous); so does the new column.

A warm start (:func:`_warm_set`) builds W and L from the rows of given multipliers the
way the steps would (one new column and row of L per row) and takes the multipliers of
the equality-constrained optimum on W, so it is a point of the method (or, where one of
them is negative, none: then the item starts cold).
"""

from __future__ import annotations

import numba
import numpy as np

from mps_opt.solvers._ipm_kernel import (_a_mult, _band_mult, _bound_scale,
                                         _item_values)

OPTIMAL, MAX_ITERATIONS, NUMERICAL_ERROR, INFEASIBLE = 0, 1, 2, 3


@numba.njit(cache=True, inline="always")
def _add_row(indptr, cols, a, r, coef, out):
    """out += coef * a_r."""
    for e in range(indptr[r], indptr[r + 1]):
        out[cols[e]] += coef * a[e]


@numba.njit(cache=True)
def _drop(L, k, kb):
    """The Cholesky factor of M_W without row and column kb, in place in the first k - 1
    rows of L (O(k^2): the rows below kb shift up, and the block they leave gets the
    rank-one update with the dropped column, by Givens rotations)."""
    v = np.empty(k)
    for i in range(kb + 1, k):
        v[i - 1] = L[i, kb]
    for i in range(kb, k - 1):
        for j in range(kb):
            L[i, j] = L[i + 1, j]
        for j in range(kb, i + 1):
            L[i, j] = L[i + 1, j + 1]
    for j in range(kb, k - 1):
        ljj = L[j, j]
        r = np.sqrt(ljj * ljj + v[j] * v[j])
        c = r / ljj
        s = v[j] / ljj
        L[j, j] = r
        for i in range(j + 1, k - 1):
            L[i, j] = (L[i, j] + s * v[i]) / c
            v[i] = c * v[i] - s * L[i, j]


@numba.njit(cache=True)
def _grow(arr, cap):
    out = np.empty(cap, arr.dtype)
    out[:len(arr)] = arr
    return out


@numba.njit(cache=True, inline="always")
def _axpy(coef, v, out):
    """out += coef * v."""
    for i in range(len(out)):
        out[i] += coef * v[i]


@numba.njit(cache=True, inline="always")
def _row_dot(indptr, cols, a, r, v):
    """a_r . v."""
    acc = 0.0
    for e in range(indptr[r], indptr[r + 1]):
        acc += a[e] * v[cols[e]]
    return acc


@numba.njit(cache=True, inline="always")
def _shared_ax(Ax0, H, k, wrow, wsign, lam, Ax):
    """Ax = A x0 - A C G_W' lambda = Ax0 - sum_w s_w lambda_w H[r_w] (H = A C A', rows
    contiguous: O(m |W|) in vector loops, where a banded solve and a sparse product
    are latency-bound); from the multipliers, so without drift."""
    m = len(Ax)
    for i in range(m):
        Ax[i] = Ax0[i]
    # four rows of H per sweep of Ax (a quarter of the loads and stores of Ax), each
    # element's subtractions in the same order as one row at a time: the same bits
    w = 0
    while w + 4 <= k:
        c0, c1 = wsign[w] * lam[w], wsign[w + 1] * lam[w + 1]
        c2, c3 = wsign[w + 2] * lam[w + 2], wsign[w + 3] * lam[w + 3]
        r0, r1, r2, r3 = H[wrow[w]], H[wrow[w + 1]], H[wrow[w + 2]], H[wrow[w + 3]]
        for i in range(m):
            acc = Ax[i] - c0 * r0[i]
            acc -= c1 * r1[i]
            acc -= c2 * r2[i]
            Ax[i] = acc - c3 * r3[i]
        w += 4
    while w < k:
        coef = wsign[w] * lam[w]
        row = H[wrow[w]]
        for i in range(m):
            Ax[i] -= coef * row[i]
        w += 1


@numba.njit(cache=True, inline="always")
def _band_solve_inv(ab, dinv, p, n, y):
    """Solve L L' x = y in place (L the band factor of ``_band_cholesky``, dinv [n] 1 / its
    diagonal: products, not divisions, on the recurrence's critical path)."""
    pw = p + 1
    for j in range(n):
        yj = y[j] * dinv[j]
        y[j] = yj
        top = min(p, n - 1 - j)
        for k in range(1, top + 1):
            y[j + k] -= ab[j * pw + k] * yj
    for j in range(n - 1, -1, -1):
        acc = y[j]
        top = min(p, n - 1 - j)
        for k in range(1, top + 1):
            acc -= ab[j * pw + k] * y[j + k]
        y[j] = acc * dinv[j]


@numba.njit(cache=True, inline="always")
def _primal(q, indptr, cols, a, k, wrow, wsign, lam, Lb, dinv, p, x, Ax):
    """x = C (-q - G_W' lambda) (a banded solve) and Ax = A x: the primal point of the
    multipliers, exact (no drift from accumulated steps)."""
    n = len(q)
    for i in range(n):
        x[i] = -q[i]
    for w in range(k):
        _add_row(indptr, cols, a, wrow[w], -wsign[w] * lam[w], x)
    _band_solve_inv(Lb, dinv, p, n, x)
    _a_mult(indptr, cols, a, x, Ax)


@numba.njit(cache=True, inline="always")
def _column(shared, H, C, indptr, cols, a, k, wrow, wsign, prow, psign, cgp, gcp):
    """The new column of M_W for the side (prow, psign): gcp[:k] = G_W C g_p; returns
    g_p C g_p. With a shared H its entries are H's; else from C g_p (cgp [n]), formed once
    (C's rows are contiguous; a pair per w would gather nnz(g)^2 scattered entries of C)."""
    if shared:
        hp = H[prow]  # H is symmetric to the bit (0.5 (H + H')): its row p, contiguous
        for w in range(k):
            gcp[w] = wsign[w] * psign * hp[wrow[w]]
        return hp[prow]
    for i in range(len(cgp)):
        cgp[i] = 0.0
    for e in range(indptr[prow], indptr[prow + 1]):
        _axpy(psign * a[e], C[cols[e]], cgp)
    for w in range(k):
        gcp[w] = wsign[w] * _row_dot(indptr, cols, a, wrow[w], cgp)
    return psign * _row_dot(indptr, cols, a, prow, cgp)


@numba.njit(cache=True, inline="always")
def _forward(L, b, k, y):
    """y[:k] = L^-1 b[:k] (L's rows: contiguous)."""
    for i in range(k):
        acc = b[i]
        for t in range(i):
            acc -= L[i, t] * y[t]
        y[i] = acc / L[i, i]


@numba.njit(cache=True, inline="always")
def _backward(L, y, k, r):
    """r[:k] = L'^-1 y[:k] by rows of L (contiguous), not its columns."""
    for i in range(k):
        r[i] = y[i]
    for t in range(k - 1, -1, -1):
        r[t] /= L[t, t]
        rt = r[t]
        for i in range(t):
            r[i] -= L[t, i] * rt


@numba.njit(cache=True)
def _warm_set(y0, l, u, Ax0, shared, H, C, indptr, cols, a, dependence, tol_dual, limit, wrow,
              wsign, lam, L, gcp, y, cgp):
    """The active set of the multipliers y0 [m] (OSQP's sign: > 0 the upper side of a row
    is active, < 0 its lower side), in place in wrow / wsign / lam / L; returns its size
    (0: start cold). Rows are taken in order and a side linearly dependent on those
    before it is left out; the multipliers are then those of the equality-constrained
    optimum on the set, ``lambda = M_W^-1 (G_W x0 - h_W)`` (x0 the unconstrained
    optimum), so the start is a true point of the method whatever y0 was: where one of
    them is negative beyond the dual tolerance (y0 is not the answer of a QP on a subset
    of these rows) the set is not dual feasible, and the item starts cold."""
    k = 0
    for r in range(len(y0)):
        if y0[r] == 0.0:
            continue
        sgn = 1.0 if y0[r] > 0.0 else -1.0
        if not np.isfinite(u[r] if sgn > 0.0 else l[r]):
            continue
        if k >= limit or k >= len(wrow) - 1:
            return 0
        gpcp = _column(shared, H, C, indptr, cols, a, k, wrow, wsign, r, sgn, cgp, gcp)
        _forward(L, gcp, k, y)
        gd = gpcp
        for i in range(k):
            gd -= y[i] * y[i]
        if not (gd > dependence * gpcp):
            continue  # dependent on the rows before it
        for i in range(k):
            L[k, i] = y[i]
        L[k, k] = np.sqrt(gd)
        wrow[k] = r
        wsign[k] = sgn
        k += 1
    if k == 0:
        return 0
    for w in range(k):  # G_W x0 - h_W
        r = wrow[w]
        gcp[w] = Ax0[r] - u[r] if wsign[w] > 0.0 else l[r] - Ax0[r]
    _forward(L, gcp, k, y)
    _backward(L, y, k, lam)
    lmax = 0.0
    for w in range(k):
        lmax = max(lmax, abs(lam[w]))
    for w in range(k):
        if lam[w] < -tol_dual * (1.0 + lmax):
            return 0
        lam[w] = max(lam[w], 0.0)
    return k


@numba.njit(cache=True)
def _solve_item(q, l, u, av, y0, x, dual, C, H, Pb, Lb, p, indptr, cols, const, slot,
                tol_feas, tol_dual, dependence, max_iter, max_active):
    """One item; x [n] gets the answer and dual [m] (if not empty) its multipliers in
    OSQP's sign (y0 [m], if not empty: a warm start in the same sign, see
    :func:`_warm_set`). Returns (status, steps).

    The new column of M_W is G_W (C g_p), C g_p formed once per added row; the primal
    point is only formed when a row joins W (a banded solve with the factor Lb of P and
    one product with A), so a step that drops a row costs O(|W|^2) and one that adds a
    row O(|W|^2 + |W| nnz(g) + nnz(g_p) n + n p + nnz(A))."""
    n = len(q)
    m = len(indptr) - 1
    # A's values: the shared ones as they are where no entry varies by item (no copy)
    a = const if len(av) == 0 else _item_values(const, slot, av)
    tolp = tol_feas * _bound_scale(l, u)
    Ax = np.empty(m)
    dinv = np.empty(n)
    for j in range(n):
        dinv[j] = 1.0 / Lb[j * (p + 1)]
    limit = min(max_active, n)
    cap = min(limit, 32)  # grown by doubling: most sets are small
    warm = 0
    for r in range(len(y0)):
        warm += y0[r] != 0.0
    while cap < min(limit, warm + 1):
        cap = min(limit, 2 * cap)
    wrow = np.empty(cap, np.int64)
    wsign = np.empty(cap)
    lam = np.empty(cap)
    r_w = np.empty(cap)
    y = np.empty(cap)
    gcp = np.empty(cap)
    L = np.empty((cap, cap))
    # the bounds of the sides not in W (a side in W: +-inf), so the scan has no branch
    # on membership
    ub = u.copy()
    lb = l.copy()
    k = 0
    steps = 0
    status = -1
    _primal(q, indptr, cols, a, 0, wrow, wsign, lam, Lb, dinv, p, x, Ax)  # unconstrained optimum
    shared = H.shape[0] == m and m > 0
    cgp = np.empty(n)  # C g_p
    Ax0 = Ax.copy() if shared else Ax
    if warm:
        k = _warm_set(y0, l, u, Ax, shared, H, C, indptr, cols, a, dependence, tol_dual, limit,
                      wrow, wsign, lam, L, gcp, y, cgp)
        if k:
            for w in range(k):
                if wsign[w] > 0:
                    ub[wrow[w]] = np.inf
                else:
                    lb[wrow[w]] = -np.inf
            if shared:
                _shared_ax(Ax0, H, k, wrow, wsign, lam, Ax)
            else:
                _primal(q, indptr, cols, a, k, wrow, wsign, lam, Lb, dinv, p, x, Ax)
    while status < 0:
        # the most violated side not in W
        best = tolp
        prow = -1
        for r in range(m):
            v = max(Ax[r] - ub[r], lb[r] - Ax[r])
            if v > best:
                best = v
                prow = r
        psign = 1.0
        if prow >= 0 and lb[prow] - Ax[prow] >= best:
            psign = -1.0
        if prow < 0:
            status = OPTIMAL
            break
        if k >= limit:
            status = NUMERICAL_ERROR
            break
        if k >= cap:
            cap = min(limit, 2 * cap)
            wrow, wsign, lam = _grow(wrow, cap), _grow(wsign, cap), _grow(lam, cap)
            r_w, y, gcp = _grow(r_w, cap), _grow(y, cap), _grow(gcp, cap)
            L2 = np.empty((cap, cap))
            L2[:k, :k] = L[:k, :k]
            L = L2
        gpcp = _column(shared, H, C, indptr, cols, a, k, wrow, wsign, prow, psign, cgp, gcp)
        viol = best  # g_p x - h_p, followed along the steps (g_p . d = (G d)_p)
        lam_p = 0.0
        while True:
            steps += 1
            if steps > max_iter:
                status = MAX_ITERATIONS
                break
            # r = M_W^-1 G_W c_p (y = L^-1 G_W c_p on the way: the new row of L)
            _forward(L, gcp, k, y)
            _backward(L, y, k, r_w)
            # (G d)_p = g_p C g_p - (G_W C g_p)' M_W^-1 (G_W C g_p): the Schur complement
            gd_p = gpcp
            for i in range(k):
                gd_p -= y[i] * y[i]
            dependent = not (gd_p > dependence * gpcp)
            t2 = np.inf if dependent else max(viol, 0.0) / gd_p
            t1 = np.inf
            kb = -1
            for w in range(k):
                if r_w[w] > 0.0:
                    ratio = lam[w] / r_w[w]
                    if ratio < t1:
                        t1 = ratio
                        kb = w
            if t1 == np.inf and t2 == np.inf:
                status = INFEASIBLE
                break
            t = min(t1, t2)
            if not dependent:
                viol -= t * gd_p
            for w in range(k):
                lam[w] -= t * r_w[w]
            lam_p += t
            if t2 <= t1:  # p joins W
                for i in range(k):
                    L[k, i] = y[i]
                L[k, k] = np.sqrt(gd_p)
                wrow[k] = prow
                wsign[k] = psign
                lam[k] = lam_p
                if psign > 0:
                    ub[prow] = np.inf
                else:
                    lb[prow] = -np.inf
                k += 1
                if shared:
                    _shared_ax(Ax0, H, k, wrow, wsign, lam, Ax)
                else:
                    _primal(q, indptr, cols, a, k, wrow, wsign, lam, Lb, dinv, p, x, Ax)
                break
            # row kb leaves W (its multiplier reached 0); then p again
            if wsign[kb] > 0:
                ub[wrow[kb]] = u[wrow[kb]]
            else:
                lb[wrow[kb]] = l[wrow[kb]]
            _drop(L, k, kb)
            for w in range(kb, k - 1):
                wrow[w] = wrow[w + 1]
                wsign[w] = wsign[w + 1]
                lam[w] = lam[w + 1]
                gcp[w] = gcp[w + 1]
            k -= 1
    if status == OPTIMAL:
        # verified on the KKT conditions of the original QP. x and Ax are those that
        # _primal formed from the final multipliers (the last change of W was a row
        # joining it; with a shared H they are formed here, exactly), so only G' lambda
        # is new here.
        if shared:
            _primal(q, indptr, cols, a, k, wrow, wsign, lam, Lb, dinv, p, x, Ax)
        gl = np.zeros(n)
        lmax = 0.0
        lmin = 0.0
        for w in range(k):
            lmax = max(lmax, abs(lam[w]))
            lmin = min(lmin, lam[w])
            _add_row(indptr, cols, a, wrow[w], wsign[w] * lam[w], gl)
        worst = 0.0
        for r in range(m):
            worst = max(worst, max(Ax[r] - u[r], l[r] - Ax[r]))
        px = np.empty(n)
        _band_mult(Pb, p, n, x, px)
        res = 0.0
        scale = 0.0
        for i in range(n):
            res = max(res, abs(px[i] + q[i] + gl[i]))
            scale = max(scale, max(abs(q[i]), max(abs(px[i]), abs(gl[i]))))
        ok = (worst <= tolp and lmin >= -tol_dual * (1.0 + lmax)
              and res <= tol_dual * (1.0 + scale))
        if not ok:
            status = NUMERICAL_ERROR
        elif len(dual):
            for w in range(k):
                dual[wrow[w]] = wsign[w] * lam[w]
    return status, steps


@numba.njit(cache=True, parallel=True)
def _solve_batch(items, q, l, u, av, y0, x, dual, C, H, Pb, Lb, p, indptr, cols, const, slot,
                 tol_feas, tol_dual, dependence, max_iter, max_active, status, iters):
    """The items ``items`` of the batch, in place in x [B, n], status and iters [B]
    (data as :func:`mps_opt.solvers._ipm_kernel._solve_batch`; C [n, n] = P^-1, H [m, m]
    = A C A' where every item has the same A, else [0, 0]; Pb / Lb [n (p+1)] the band of
    P and of its Cholesky factor)."""
    for t in numba.prange(len(items)):
        b = items[t]
        st, it = _solve_item(q[b], l[b], u[b], av[b], y0[b], x[b], dual[b], C, H, Pb, Lb, p,
                             indptr, cols, const, slot, tol_feas, tol_dual, dependence,
                             max_iter, max_active)
        status[b] = st
        iters[b] = it


def solve_batch(*args):
    """:func:`_solve_batch`, one launch at a time (see :mod:`mps_opt.compiled`)."""
    from mps_opt.compiled import launch

    launch(_solve_batch, args)

"""The compiled inner loop of :mod:`mps_opt.solvers.batched_ipm`: the primal-dual
interior point (Mehrotra predictor-corrector) of one banded QP, run for every item of a
batch in parallel (numba ``prange``, one item per task).

Per item the data are the shared pattern (A in CSR order, P as a band) and the item's
vectors; every array the iterations need is the item's own, so items never wait on
each other and the cost is the item's own iterations (a numpy pass over a whole chunk
costs as much for its last slow item as for a thousand).

Band layout (as ``batched_ipm``): ``band[j * (p + 1) + k] = K[j + k, j]`` for the
symmetric matrix K with bandwidth p.
"""

from __future__ import annotations

import numba
import numpy as np

OPTIMAL, MAX_ITERATIONS, NUMERICAL_ERROR = 0, 1, 2


@numba.njit(cache=True, inline="always")
def _band_mult(band, p, n, x, out):
    """out = K x for the symmetric band K."""
    pw = p + 1
    for i in range(n):
        out[i] = 0.0
    for j in range(n):
        base = j * pw
        out[j] += band[base] * x[j]
        top = min(p, n - 1 - j)
        for k in range(1, top + 1):
            v = band[base + k]
            out[j + k] += v * x[j]
            out[j] += v * x[j + k]


@numba.njit(cache=True, inline="always")
def _band_cholesky(ab, p, n):
    """In-place lower banded Cholesky (ab[j, k] = L[j + k, j] afterwards); False where a
    pivot is not positive and finite."""
    pw = p + 1
    for j in range(n):
        d = ab[j * pw]
        if not (d > 0.0) or not np.isfinite(d):
            return False
        d = np.sqrt(d)
        ab[j * pw] = d
        top = min(p, n - 1 - j)
        for k in range(1, top + 1):
            ab[j * pw + k] /= d
        for i in range(1, top + 1):
            li = ab[j * pw + i]
            row = (j + i) * pw
            for kk in range(0, top - i + 1):
                ab[row + kk] -= ab[j * pw + i + kk] * li
    return True


@numba.njit(cache=True, inline="always")
def _band_solve(ab, p, n, y):
    """Solve L L' x = y in place with the factor of :func:`_band_cholesky`."""
    pw = p + 1
    for j in range(n):
        y[j] /= ab[j * pw]
        yj = y[j]
        top = min(p, n - 1 - j)
        for k in range(1, top + 1):
            y[j + k] -= ab[j * pw + k] * yj
    for j in range(n - 1, -1, -1):
        acc = y[j]
        top = min(p, n - 1 - j)
        for k in range(1, top + 1):
            acc -= ab[j * pw + k] * y[j + k]
        y[j] = acc / ab[j * pw]


@numba.njit(cache=True, inline="always")
def _a_mult(indptr, cols, a, x, out):
    """out = A x (A in CSR order)."""
    m = len(indptr) - 1
    for r in range(m):
        acc = 0.0
        for e in range(indptr[r], indptr[r + 1]):
            acc += a[e] * x[cols[e]]
        out[r] = acc


@numba.njit(cache=True, inline="always")
def _item_values(const, slot, av):
    """A's values of one item in CSR order: ``const``, with each entry that has a slot
    taken from the item's values ``av``."""
    a = np.empty(len(const))
    for e in range(len(const)):
        a[e] = const[e] if slot[e] < 0 else av[slot[e]]
    return a


@numba.njit(cache=True, inline="always")
def _bound_scale(l, u):
    """1 + the largest finite bound of magnitude below 1e5 (the primal residual's scale:
    a far bound of a row that does not apply must not loosen the test)."""
    out = 0.0
    for r in range(len(u)):
        if np.isfinite(u[r]) and abs(u[r]) < 1e5:
            out = max(out, abs(u[r]))
        if np.isfinite(l[r]) and abs(l[r]) < 1e5:
            out = max(out, abs(l[r]))
    return 1.0 + out


@numba.njit(cache=True, inline="always")
def _at_mult(indptr, cols, a, y, out):
    """out = A' y."""
    m = len(indptr) - 1
    for i in range(len(out)):
        out[i] = 0.0
    for r in range(m):
        yr = y[r]
        if yr != 0.0:
            for e in range(indptr[r], indptr[r + 1]):
                out[cols[e]] += a[e] * yr


@numba.njit(cache=True, inline="always")
def _step_length(s, ds, z, dz, on):
    best = np.inf
    for r in range(len(s)):
        if on[r]:
            if ds[r] < 0.0:
                best = min(best, -s[r] / ds[r])
            if dz[r] < 0.0:
                best = min(best, -z[r] / dz[r])
    return best


@numba.njit(cache=True)
def _solve_item(q, l, u, av, x, Pb, p, indptr, cols, const, slot, tol_feas, tol_gap_abs,
                tol_gap_rel, max_iter, reg, refinement):
    """Run the interior point on one item; x [n] (the start) is overwritten with the
    answer. Returns (status, iterations).

    The one-sided rows are the finite upper sides ``a_r x + su_r = u_r`` and lower sides
    ``-a_r x + sl_r = -l_r`` (slacks s >= 0, duals z >= 0); the Newton system is the
    reduced ``(P + A' W A) dx = rhs`` with ``W = zu / su + zl / sl``."""
    n = len(q)
    m = len(indptr) - 1
    pw = p + 1
    nb = n * pw
    a = _item_values(const, slot, av)
    onu = np.isfinite(u)
    onl = np.isfinite(l)
    su = np.ones(m)
    zu = np.zeros(m)
    sl = np.ones(m)
    zl = np.zeros(m)
    Ax = np.empty(m)
    _a_mult(indptr, cols, a, x, Ax)
    nact = 0
    for r in range(m):
        if onu[r]:
            su[r] = max(u[r] - Ax[r], 1.0)
            zu[r] = 1.0
            nact += 1
        if onl[r]:
            sl[r] = max(Ax[r] - l[r], 1.0)
            zl[r] = 1.0
            nact += 1
    bscale = _bound_scale(l, u)
    nact = max(nact, 1)
    qscale = 0.0
    pdiag = 0.0
    for i in range(n):
        qscale = max(qscale, abs(q[i]))
        pdiag = max(pdiag, abs(Pb[i * pw]))
    shift = reg * (1.0 + pdiag)
    Px = np.empty(n)
    ATz = np.empty(n)
    rd = np.empty(n)
    rpu = np.zeros(m)
    rpl = np.zeros(m)
    y = np.empty(m)
    w = np.empty(m)
    ab = np.empty(nb)
    rhs = np.empty(n)
    dx = np.empty(n)
    Adx = np.empty(m)
    dsu = np.zeros(m)
    dsl = np.zeros(m)
    dzu = np.zeros(m)
    dzl = np.zeros(m)
    rcu = np.zeros(m)
    rcl = np.zeros(m)
    tmp = np.empty(n)
    tmp2 = np.empty(n)
    for it in range(max_iter + 1):
        _band_mult(Pb, p, n, x, Px)
        _a_mult(indptr, cols, a, x, Ax)
        for r in range(m):
            y[r] = (zu[r] if onu[r] else 0.0) - (zl[r] if onl[r] else 0.0)
        _at_mult(indptr, cols, a, y, ATz)
        dres = 0.0
        pxm = 0.0
        atm = 0.0
        obj = 0.0
        finite = True
        for i in range(n):
            rd[i] = Px[i] + q[i] + ATz[i]
            dres = max(dres, abs(rd[i]))
            pxm = max(pxm, abs(Px[i]))
            atm = max(atm, abs(ATz[i]))
            obj += x[i] * (0.5 * Px[i] + q[i])
            if not np.isfinite(x[i]):
                finite = False
        dscale = 1.0 + max(max(pxm, atm), qscale)
        pres = 0.0
        gap = 0.0
        for r in range(m):
            if onu[r]:
                rpu[r] = Ax[r] + su[r] - u[r]
                pres = max(pres, abs(rpu[r]))
                gap += su[r] * zu[r]
            if onl[r]:
                rpl[r] = -Ax[r] + sl[r] + l[r]
                pres = max(pres, abs(rpl[r]))
                gap += sl[r] * zl[r]
        done = (pres <= tol_feas * bscale and dres <= tol_feas * dscale
                and gap <= tol_gap_abs + tol_gap_rel * abs(obj))
        if done:
            return OPTIMAL, it
        if not finite:
            return NUMERICAL_ERROR, it
        if it == max_iter:
            return MAX_ITERATIONS, it
        # the Newton matrix P + A' W A (+ a tiny shift relative to P's own diagonal, not
        # to W's, which grows without bound near the optimum)
        for r in range(m):
            w[r] = (zu[r] / su[r] if onu[r] else 0.0) + (zl[r] / sl[r] if onl[r] else 0.0)
        for e in range(nb):
            ab[e] = Pb[e]
        for j in range(n):
            ab[j * pw] += shift
        for r in range(m):
            wr = w[r]
            if wr == 0.0:
                continue
            for e1 in range(indptr[r], indptr[r + 1]):
                c1 = cols[e1]
                v1 = wr * a[e1]
                for e2 in range(indptr[r], indptr[r + 1]):
                    c2 = cols[e2]
                    if c2 <= c1:
                        ab[c2 * pw + (c1 - c2)] += v1 * a[e2]
        if not _band_cholesky(ab, p, n):
            return NUMERICAL_ERROR, it + 1
        mu = gap / nact
        alpha = 0.0
        for phase in range(2):
            if phase == 0:  # affine (predictor) direction: rc = s z
                for r in range(m):
                    rcu[r] = su[r] * zu[r] if onu[r] else 0.0
                    rcl[r] = sl[r] * zl[r] if onl[r] else 0.0
            # rhs = -rd - A'(tu - tl), t = (z rp - rc) / s per side
            for r in range(m):
                tu = (zu[r] * rpu[r] - rcu[r]) / su[r] if onu[r] else 0.0
                tl = (zl[r] * rpl[r] - rcl[r]) / sl[r] if onl[r] else 0.0
                y[r] = tu - tl
            _at_mult(indptr, cols, a, y, rhs)
            for i in range(n):
                rhs[i] = -rd[i] - rhs[i]
                dx[i] = rhs[i]
            _band_solve(ab, p, n, dx)
            for _ in range(refinement):  # W spans many decades: refine the solve
                _band_mult(Pb, p, n, dx, tmp)
                _a_mult(indptr, cols, a, dx, Adx)
                for r in range(m):
                    y[r] = w[r] * Adx[r]
                _at_mult(indptr, cols, a, y, tmp2)
                for i in range(n):
                    tmp[i] = rhs[i] - tmp[i] - tmp2[i]
                _band_solve(ab, p, n, tmp)
                for i in range(n):
                    dx[i] += tmp[i]
            _a_mult(indptr, cols, a, dx, Adx)
            for r in range(m):
                if onu[r]:
                    dsu[r] = -rpu[r] - Adx[r]
                    dzu[r] = (-rcu[r] - zu[r] * dsu[r]) / su[r]
                if onl[r]:
                    dsl[r] = -rpl[r] + Adx[r]
                    dzl[r] = (-rcl[r] - zl[r] * dsl[r]) / sl[r]
            step = min(_step_length(su, dsu, zu, dzu, onu), _step_length(sl, dsl, zl, dzl, onl))
            if phase == 0:
                a_aff = min(1.0, step)
                gap_aff = 0.0
                for r in range(m):
                    if onu[r]:
                        gap_aff += (su[r] + a_aff * dsu[r]) * (zu[r] + a_aff * dzu[r])
                    if onl[r]:
                        gap_aff += (sl[r] + a_aff * dsl[r]) * (zl[r] + a_aff * dzl[r])
                sigma = min(max(gap_aff / max(gap, 1e-300), 0.0), 1.0) ** 3
                # corrector: rc = s z + ds_aff dz_aff - sigma mu
                for r in range(m):
                    if onu[r]:
                        rcu[r] = su[r] * zu[r] + dsu[r] * dzu[r] - sigma * mu
                    if onl[r]:
                        rcl[r] = sl[r] * zl[r] + dsl[r] * dzl[r] - sigma * mu
            else:
                alpha = min(1.0, 0.99 * step)
        for i in range(n):
            x[i] += alpha * dx[i]
        for r in range(m):
            if onu[r]:
                su[r] += alpha * dsu[r]
                zu[r] += alpha * dzu[r]
            if onl[r]:
                sl[r] += alpha * dsl[r]
                zl[r] += alpha * dzl[r]
    return MAX_ITERATIONS, max_iter


@numba.njit(cache=True, parallel=True)
def _solve_batch(items, q, l, u, av, x, Pb, p, indptr, cols, const, slot, tol_feas,
                 tol_gap_abs, tol_gap_rel, max_iter, reg, refinement, status, iters):
    """Solve the items ``items`` of the batch in place in x [B, n]; status, iters [B].

    q [B, n], l, u [B, m], av [B, nv] (the per-item A values: entry e of the CSR order is
    ``av[b, slot[e]]`` where slot[e] >= 0, else ``const[e]``), Pb [1 or B, n (p+1)]."""
    shared_p = Pb.shape[0] == 1
    for t in numba.prange(len(items)):
        b = items[t]
        pb = Pb[0] if shared_p else Pb[b]
        st, it = _solve_item(q[b], l[b], u[b], av[b], x[b], pb, p, indptr, cols, const, slot,
                             tol_feas, tol_gap_abs, tol_gap_rel, max_iter, reg, refinement)
        status[b] = st
        iters[b] = it


def solve_batch(*args):
    """:func:`_solve_batch`, one launch at a time (see :mod:`mps_opt.compiled`)."""
    from mps_opt.compiled import launch

    launch(_solve_batch, args)

"""A batched primal-dual interior-point QP solver in numpy for many small banded QPs.

Why not ADMM: on the constrained smoothing QP (``constrained_qp``: 320 variables, 1360
speed / acceleration / road rows) OSQP needs 800-2100 ADMM iterations per item (eps
1e-4..1e-7, measured), an interior point method 10-20. Each interior-point iteration
factors ``P + A' W A`` (W diagonal, per item); with variables ordered in time that
matrix is *banded* (bandwidth p = 9 there), so the factorization is a banded Cholesky
of n p^2 / 2 flops per item, run here for a whole chunk of items at once with the batch
as the last (contiguous) axis: one numpy operation per column of the band serves every
item of the chunk.

Algorithm (per item, Mehrotra predictor-corrector): ``l <= Ax <= u`` becomes the
one-sided rows ``u - Ax = s_u >= 0`` and ``Ax - l = s_l >= 0`` with duals z_u, z_l (a
side whose bound is infinite in an item is masked out: s = 1, z = 0, never updated).
Newton steps on the perturbed KKT conditions via the reduced system
``(P + A'(W_u + W_l)A) dx = rhs``, one common step length for primal and dual (0.99 of
the distance to the boundary), centering ``sigma = (mu_aff / mu)^3``. An item stops when

    ||r_primal||_inf <= tol_feas (1 + ||finite bounds < 1e5||_inf),
    ||r_dual||_inf <= tol_feas (1 + max(||q||, ||Px||, ||A'z||)_inf),
    complementarity s'z <= tol_gap_abs + tol_gap_rel |objective|

(status OPTIMAL; the gap tolerance is tight because the smoothing objective is flat: a
1e-8 relative gap still moves positions by ~1e-4 relative), or at ``max_iter``
(MAX_ITERATIONS); a non-finite or non-positive pivot gives NUMERICAL_ERROR. There is no
infeasibility certificate: with ``retry_failed`` every item that did not end OPTIMAL
(and, after ``tail_after`` iterations, a chunk's last ``tail_items`` running items,
which would each cost a full numpy pass per iteration) is re-solved by the ``fallback``
backend (clarabel), whose status it then gets. Items that reached ``max_iter`` follow
``on_max_iterations``: ``fallback`` (re-solved like the others) or ``use`` (the last
iterate is returned with status MAX_ITERATIONS; the caller's policy applies). Every
re-solve is counted in the result's ``extras["resolved"]`` as ``"<status>-><fallback>"``
(e.g. ``"max_iterations->clarabel"``), so a run reports the interior point's unfinished
solves even when the fallback then solved them.

Patterns with a band wider than ``max_bandwidth`` (in the given variable order) are
handed to the ``fallback`` backend whole.

Measured (bench_core_opt.py constrained, real scene, J=60, shared 2-core machine): about
clarabel's speed on constrained_qp (K=4: 13.2 s vs 14.8 s; K=2: 6.8 s vs 5.5 s; the
per-column numpy passes cost ~0.3 ms per item and iteration), agreement < 3e-5 relative.
"""

from __future__ import annotations

import functools
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from typing import Literal

import numpy as np
import scipy.sparse as sp

from mps_opt.problems import QuadraticProgram, SolveResult, SolveStatus
from mps_opt.solvers._qp import FallbackQPBackend, item_view, qp_result, start_items
from mps_opt.solvers.registry import SolverConfig


class BatchedIpmConfig(SolverConfig):
    name: str = "batched_ipm"
    tol_feas: float = 1e-8  # primal / dual residual relative to the data (and P x, A'z)
    tol_gap_abs: float = 1e-10
    tol_gap_rel: float = 1e-11
    max_iter: int = 60
    chunk: int = 1024  # items per chunk (the band of a chunk: n (p+1) chunk doubles)
    threads: int = 1  # chunks in parallel (numpy releases the GIL in its loops)
    max_bandwidth: int = 48
    fallback: str = "clarabel"  # backend for patterns with a wider band
    retry_failed: bool = True  # items that end without OPTIMAL are re-solved by fallback
    # items at max_iter: re-solved by the fallback, or their last iterate returned as is
    on_max_iterations: Literal["fallback", "use"] = "fallback"
    min_batch: int = 0  # smaller batches go to the fallback whole (per-pass overhead)
    tail_items: int = 8  # a chunk's last <= tail_items running items go to the fallback
    tail_after: int = 20  # ... once this many iterations are done
    regularization: float = 1e-12  # added to the diagonal (relative to P's largest entry)
    refinement: int = 0  # iterative-refinement rounds of each Newton solve


class _Pattern:
    """Everything about a QP's sparsity pattern that the iterations reuse."""

    def __init__(self, qp: QuadraticProgram, A_varies, P_varies: bool):
        """A_varies: [nnz] mask of the A entries whose value differs between items (or
        None); P_varies: per-item P values are given."""
        n, m = qp.num_variables, qp.num_constraints
        self.n, self.m = n, m
        Pu = sp.triu(qp.P, format="csc")
        Pu.sort_indices()
        self.Pu = Pu
        A = qp.A.tocsc()
        A.sort_indices()
        self.A = A
        # CSC data order -> (row, col) of each A nonzero
        a_col = np.repeat(np.arange(n), np.diff(A.indptr))
        a_row = A.indices.astype(np.int64)
        self.a_row, self.a_col = a_row, a_col
        # P nonzero e of triu (i <= j) sits at band (k = j - i, column i)
        p_i = np.asarray(Pu.indices, np.int64)
        p_j = np.repeat(np.arange(n), np.diff(Pu.indptr))
        bw = int((p_j - p_i).max()) if Pu.nnz else 0
        # pairs of nonzeros of each A row (c1 >= c2) -> band (c1 - c2, c2)
        order = np.argsort(a_row, kind="stable")
        rows_sorted = a_row[order]
        starts = np.searchsorted(rows_sorted, np.arange(m + 1))
        e1, e2 = [], []
        counts = np.diff(starts)
        for c in np.unique(counts):
            if c == 0:
                continue
            rr = np.flatnonzero(counts == c)
            ent = order[starts[rr][:, None] + np.arange(c)]  # [R, c] entries of each row
            ii, jj = np.tril_indices(c)
            e1.append(ent[:, ii].reshape(-1)); e2.append(ent[:, jj].reshape(-1))
        e1 = np.concatenate(e1) if e1 else np.zeros(0, np.int64)
        e2 = np.concatenate(e2) if e2 else np.zeros(0, np.int64)
        c1, c2 = a_col[e1], a_col[e2]
        swap = c1 < c2
        c1, c2 = np.where(swap, c2, c1), np.where(swap, c1, c2)
        if len(c1):
            bw = max(bw, int((c1 - c2).max()))
        self.bandwidth = bw
        p = bw
        self.p = p
        nb = n * (p + 1)
        self.p_pos = p_i * (p + 1) + (p_j - p_i)  # flat band index of each triu P entry
        self.p_i, self.p_j = p_i, p_j
        pos = c2 * (p + 1) + (c1 - c2)
        pair_row = a_row[e1]
        self.P_varies = P_varies
        # entries whose value differs between items (A_varies: [nnz] mask or None)
        vary = np.zeros(A.nnz, bool) if A_varies is None else np.asarray(A_varies, bool)
        self.vary = vary
        self.A_varies = bool(vary.any())
        const = np.where(vary, 0.0, A.data)
        self.A0 = sp.csc_matrix((const, A.indices, A.indptr), shape=A.shape).tocsr()
        self.A0T = self.A0.T.tocsr()
        # G'WG band = Qc @ w (pairs of constant entries) + Qv @ (w a_e1 a_e2) (the others)
        cp = ~(vary[e1] | vary[e2])
        self.Qc = sp.csr_matrix((const[e1[cp]] * const[e2[cp]], (pos[cp], pair_row[cp])),
                                shape=(nb, m))
        vp = ~cp
        self.v_idx = np.flatnonzero(vary)  # varying entries, in order
        slot = np.full(A.nnz, -1)
        slot[self.v_idx] = np.arange(len(self.v_idx))
        self.pv_row = pair_row[vp]
        self.pv_var1, self.pv_var2 = vary[e1[vp]], vary[e2[vp]]
        self.pv_slot1, self.pv_slot2 = np.maximum(slot[e1[vp]], 0), np.maximum(slot[e2[vp]], 0)
        self.pv_c1, self.pv_c2 = const[e1[vp]][:, None], const[e2[vp]][:, None]
        self.Qv = sp.csr_matrix((np.ones(int(vp.sum())), (pos[vp], np.arange(int(vp.sum())))),
                                shape=(nb, int(vp.sum())))
        # gather-scatter maps of the varying entries: A x and A' y
        nv = len(self.v_idx)
        self.v_row, self.v_col = a_row[self.v_idx], a_col[self.v_idx]
        self.S_row = sp.csr_matrix((np.ones(nv), (self.v_row, np.arange(nv))), shape=(m, nv))
        self.S_col = sp.csr_matrix((np.ones(nv), (self.v_col, np.arange(nv))), shape=(n, nv))
        if P_varies:
            npn = Pu.nnz
            off = (p_i != p_j).astype(float)
            self.SP_i = sp.csr_matrix((np.ones(npn), (p_i, np.arange(npn))), shape=(n, npn))
            self.SP_j = sp.csr_matrix((off, (p_j, np.arange(npn))), shape=(n, npn))
        else:
            self.Psym = (Pu + sp.triu(Pu, 1).T).tocsr()
            band = np.zeros(nb)
            np.add.at(band, self.p_pos, Pu.data)
            self.P_band = band


@functools.lru_cache(maxsize=8)
def _update_index(p: int):
    """Index arrays (I, KK) of the trailing update: entry (row j+1+I, band KK) loses
    L[I+KK] L[I] when column j is eliminated."""
    I, KK = [], []
    for i in range(p):
        for kk in range(p - i):
            I.append(i); KK.append(kk)
    I, KK = np.array(I), np.array(KK)
    return I, KK, I + KK


def _band_cholesky(ab: np.ndarray, p: int, n: int) -> np.ndarray:
    """In-place lower banded Cholesky of ab [n + p, p+1, B] (ab[j, k] = K[j+k, j]; rows
    n.. are padding); returns [B] False where a pivot is not positive."""
    ok = np.ones(ab.shape[2], bool)
    I, KK, IK = _update_index(p)
    for j in range(n):
        d = ab[j, 0]
        ok &= d > 0
        np.sqrt(np.maximum(d, 1e-300), out=d)
        if p == 0:
            continue
        L = ab[j, 1:]
        L /= d
        blk = ab[j + 1:j + 1 + p]
        blk[I, KK] -= L[IK] * L[I]
    return ok


def _band_solve(ab: np.ndarray, p: int, n: int, b: np.ndarray) -> np.ndarray:
    """Solve L L' x = b for b [n, B] with the factor of :func:`_band_cholesky`."""
    y = np.zeros((n + p,) + b.shape[1:])
    y[:n] = b
    diag = ab[:n, 0]
    for j in range(n):
        y[j] /= diag[j]
        if p:
            y[j + 1:j + 1 + p] -= ab[j, 1:] * y[j]
    y[n:] = 0.0
    for j in range(n - 1, -1, -1):
        if p:
            y[j] -= np.einsum("kb,kb->b", ab[j, 1:], y[j + 1:j + 1 + p])
        y[j] /= diag[j]
    return y[:n]


class _Chunk:
    """The data of a chunk of items, batch last: q [n, B], l, u [m, B], values [nnz, B]."""

    def __init__(self, pat: _Pattern, q, l, u, Av, Pv):
        self.pat, self.q, self.l, self.u, self.Av, self.Pv = pat, q, l, u, Av, Pv
        if Pv is None:
            self.p_diag_max = float(np.abs(pat.P_band.reshape(pat.n, pat.p + 1)[:, 0]).max()) \
                if pat.n else 0.0
        else:
            on_diag = pat.p_i == pat.p_j
            self.p_diag_max = np.abs(Pv[on_diag]).max(0) if on_diag.any() else 0.0

    def take(self, keep):
        f = lambda a: None if a is None else np.ascontiguousarray(a[:, keep])  # noqa: E731
        return _Chunk(self.pat, f(self.q), f(self.l), f(self.u), f(self.Av), f(self.Pv))

    def Ax(self, x):
        pat = self.pat
        out = pat.A0 @ x
        if self.Av is not None:
            out += pat.S_row @ (self.Av * x[pat.v_col])
        return out

    def ATy(self, y):
        pat = self.pat
        out = pat.A0T @ y
        if self.Av is not None:
            out += pat.S_col @ (self.Av * y[pat.v_row])
        return out

    def Px(self, x):
        pat = self.pat
        if self.Pv is None:
            return pat.Psym @ x
        return pat.SP_i @ (self.Pv * x[pat.p_j]) + pat.SP_j @ (self.Pv * x[pat.p_i])

    def kkt(self, w, reg):
        """[n, p+1, B] band of P + A' diag(w) A (+ reg * max diag on the diagonal)."""
        pat = self.pat
        p, n = pat.p, pat.n
        B = self.q.shape[1]
        if self.Pv is None:
            band = np.repeat(pat.P_band[:, None], B, axis=1)
        else:
            band = np.zeros((n * (p + 1), B))
            np.add.at(band, pat.p_pos, self.Pv)
        if pat.m:
            band += pat.Qc @ w
            if self.Av is not None and len(pat.pv_row):
                g1 = np.where(pat.pv_var1[:, None], self.Av[pat.pv_slot1], pat.pv_c1)
                g2 = np.where(pat.pv_var2[:, None], self.Av[pat.pv_slot2], pat.pv_c2)
                band += pat.Qv @ (w[pat.pv_row] * g1 * g2)
        band = np.concatenate([band.reshape(n, p + 1, B), np.zeros((p, p + 1, B))])
        band[n:, 0] = 1.0  # padding rows: an identity block below the matrix
        # a tiny shift relative to P's own diagonal (not to W's, which grows without
        # bound near the optimum and would then distort every direction)
        diag = band[:, 0]
        diag += reg * (1.0 + self.p_diag_max)
        return band


def _solve_chunk(ch: _Chunk, x0: np.ndarray, cfg: BatchedIpmConfig, tail_ok: bool = False):
    """Run the IPM on every item of the chunk; (x [n, B], statuses [B], iterations [B]).
    tail_ok: the last few slow items may end early (they are re-solved by the fallback).

    The one-sided rows ``g . x <= h`` are the upper sides (rows ``ru``, g = a) and the
    lower sides (rows ``rl``, g = -a) that are finite in some item of the chunk; a side
    infinite in one item is masked there (s = 1, z = 0, never updated)."""
    pat = ch.pat
    n, m = pat.n, pat.m
    B = x0.shape[1]
    X = np.array(x0, float)
    status = np.full(B, -1)  # -1 running, 0 optimal, 1 max iter, 2 numerical
    iters = np.zeros(B, int)
    idx = np.arange(B)  # live items (columns of the working arrays)
    x = X.copy()
    ru = np.flatnonzero(np.isfinite(ch.u).any(1))
    rl = np.flatnonzero(np.isfinite(ch.l).any(1))
    nu = len(ru)
    h = np.concatenate([ch.u[ru], -ch.l[rl]])  # [mg, B]
    mask = np.isfinite(h)
    h = np.where(mask, h, 0.0)
    mg = len(h)
    c = ch

    def Gx(Ax):
        return np.concatenate([Ax[ru], -Ax[rl]])

    def to_rows(v, sign):
        out = np.zeros((m, v.shape[1]))
        out[ru] += v[:nu]
        out[rl] += -v[nu:] if sign else v[nu:]
        return out

    if mg:
        s = np.where(mask, np.maximum(h - Gx(c.Ax(x)), 1.0), 1.0)
        z = mask.astype(float)
        nact = np.maximum(mask.sum(0), 1)
        bscale = 1.0 + np.where(np.abs(h) < 1e5, np.abs(h), 0).max(0)
    qscale = np.abs(c.q).max(0)
    alive = np.ones(B, bool)  # columns still running (the others are finished)
    for it in range(cfg.max_iter + 1):
        Px = c.Px(x)
        if mg:
            ATz = c.ATy(to_rows(z, True))
            rd = Px + c.q + ATz
            dscale = 1.0 + np.maximum(np.maximum(np.abs(Px).max(0), np.abs(ATz).max(0)), qscale)
            rp = np.where(mask, Gx(c.Ax(x)) + s - h, 0.0)
            gap = (s * z).sum(0)
            obj = np.abs(0.5 * (x * Px).sum(0) + (c.q * x).sum(0))
            pres = np.abs(rp).max(0)
        else:
            rd = Px + c.q
            dscale = 1.0 + np.maximum(np.abs(Px).max(0), qscale)
            gap = obj = pres = np.zeros(len(idx))
            bscale = 1.0
        dres = np.abs(rd).max(0)
        done = ((pres <= cfg.tol_feas * bscale) & (dres <= cfg.tol_feas * dscale)
                & (gap <= cfg.tol_gap_abs + cfg.tol_gap_rel * obj))
        bad = ~np.isfinite(x).all(0)
        # the last few slow items of a chunk would each cost a whole numpy pass over
        # the band per iteration: they end here (MAX_ITERATIONS) and go to the fallback
        tail = (cfg.tail_items and tail_ok and B > 4 * cfg.tail_items
                and it >= cfg.tail_after and (alive & ~(done | bad)).sum() <= cfg.tail_items)
        stop = alive & (True if it == cfg.max_iter or tail else done | bad)
        if stop.any():
            X[:, idx[stop]] = x[:, stop]
            status[idx[stop]] = np.where(done[stop], 0, np.where(bad[stop], 2, 1))
            iters[idx[stop]] = it
            alive &= ~stop
        if not alive.any():
            break
        # finished items ride along (their answers are stored) until a quarter of the
        # columns is finished: compacting copies every array of the chunk
        if alive.sum() < 0.75 * len(alive):
            keep = alive
            alive = alive[keep]
            idx = idx[keep]
            c = c.take(keep)
            x, rd, qscale = x[:, keep], rd[:, keep], qscale[keep]
            if mg:
                mask, h, s, z, rp = (a[:, keep] for a in (mask, h, s, z, rp))
                nact, bscale, gap = nact[keep], bscale[keep], gap[keep]
        if mg == 0:
            ab = c.kkt(None, cfg.regularization)
            ok = _band_cholesky(ab, pat.p, n)
            x = x + _band_solve(ab, pat.p, n, -rd)
            x[:, ~ok] = np.nan
            continue
        wg = np.where(mask, z / s, 0.0)
        w = to_rows(wg, False)
        ab = c.kkt(w, cfg.regularization)
        ok = _band_cholesky(ab, pat.p, n)
        mu = gap / nact

        def direction(rc):
            # (P + G'WG) dx = -rd - G' S^-1 (Z rp - rc); ds = -rp - G dx;
            # dz = S^-1 (-rc - Z ds)
            t = np.where(mask, (z * rp - rc) / s, 0.0)
            rhs = -rd - c.ATy(to_rows(t, True))
            dx = _band_solve(ab, pat.p, n, rhs)
            for _ in range(cfg.refinement):  # W spans many decades: refine the solve
                res = rhs - c.Px(dx) - c.ATy(w * c.Ax(dx))
                dx += _band_solve(ab, pat.p, n, res)
            ds = np.where(mask, -rp - Gx(c.Ax(dx)), 0.0)
            dz = np.where(mask, (-rc - z * ds) / s, 0.0)
            return dx, ds, dz

        def step_len(ds, dz):
            with np.errstate(divide="ignore", invalid="ignore"):
                a_s = np.where(ds < 0, -s / ds, np.inf).min(0)
                a_z = np.where(dz < 0, -z / dz, np.inf).min(0)
            return np.minimum(a_s, a_z)

        rc = s * z
        _, ds, dz = direction(rc)
        a_aff = np.minimum(1.0, step_len(ds, dz))
        gap_aff = ((s + a_aff * ds) * (z + a_aff * dz)).sum(0)
        sigma = np.clip(gap_aff / np.maximum(gap, 1e-300), 0.0, 1.0) ** 3
        rc = np.where(mask, rc + ds * dz - sigma * mu, 0.0)
        dx, ds, dz = direction(rc)
        a = np.minimum(1.0, 0.99 * step_len(ds, dz))
        x = x + a * dx
        s = np.where(mask, s + a * ds, 1.0)
        z = np.where(mask, z + a * dz, 0.0)
        x[:, ~ok] = np.nan
    return X, status, iters


_STATUS = [SolveStatus.OPTIMAL, SolveStatus.MAX_ITERATIONS, SolveStatus.NUMERICAL_ERROR]


class BatchedIpmBackend(FallbackQPBackend):
    """Batched interior point on banded QPs (see the module docstring)."""

    name = "batched_ipm"
    Config = BatchedIpmConfig

    def __init__(self, config: BatchedIpmConfig | None = None, **options):
        self.config = (config or BatchedIpmConfig()).with_options(options)

    def solve_qp(self, qp: QuadraticProgram, **kw) -> SolveResult:
        cfg = self.config.with_options(kw)
        t0 = time.perf_counter()
        batch = qp.batch_shape
        B = int(np.prod(batch)) if batch else 1
        n, m = qp.num_variables, qp.num_constraints
        item = item_view(batch, B)
        q = item(qp.q, n)
        l = item(qp.l, m)
        u = item(qp.u, m)
        Av = None if qp.A_values is None else item(np.asarray(qp.A_values, float), qp.A.nnz)
        Pv = None if qp.P_values is None else item(np.asarray(qp.P_values, float),
                                                   np.shape(qp.P_values)[-1])
        orig = qp
        vary = None
        if Av is not None and B > 0:
            # entries equal in every item join the constant part of A
            vary = (Av != Av[:1]).any(0)
            A = qp.A.copy()
            A.data = Av[0].copy()
            qp = _with(qp, A=A)
            Av = np.ascontiguousarray(Av[:, vary]) if vary.any() else None
        pat = _Pattern(qp, vary, Pv is not None)
        if pat.bandwidth > cfg.max_bandwidth or (0 < B < cfg.min_batch and cfg.fallback):
            return self._whole_to_fallback(
                qp, f"bandwidth {pat.bandwidth} > max_bandwidth {cfg.max_bandwidth}", cfg, t0)
        finite = np.isfinite(q).all(1) & ~np.isnan(l).any(1) & ~np.isnan(u).any(1)
        if Av is not None:
            finite &= np.isfinite(Av).all(1)
        if Pv is not None:
            finite &= np.isfinite(Pv).all(1)
        x, statuses, iters, todo = start_items(qp, batch, B, finite, item)
        chunks = [todo[i:i + cfg.chunk] for i in range(0, len(todo), max(1, cfg.chunk))]

        resolve_max = cfg.on_max_iterations == "fallback"
        tail_ok = bool(cfg.retry_failed and resolve_max and self._fallback_backend() is not None)

        def run(ids):
            T = lambda a: None if a is None else np.ascontiguousarray(a[ids].T)  # noqa: E731
            ch = _Chunk(pat, T(q), T(l), T(u), T(Av), T(Pv))
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                xs, st, it = _solve_chunk(ch, T(x), cfg, tail_ok)
            return ids, xs, st, it

        if cfg.threads > 1 and len(chunks) > 1:
            with ThreadPoolExecutor(min(cfg.threads, len(chunks))) as pool:
                results = list(pool.map(run, chunks))
        else:
            results = [run(c) for c in chunks]
        for ids, xs, st, it in results:
            x[ids] = xs.T
            iters[ids] = it
            for b, s in zip(ids, st):
                statuses[b] = _STATUS[s]
        bad = ~np.isfinite(x).all(1)
        x[bad] = 0.0 if qp.initial is None else item(qp.initial, n)[bad]
        retry = [b for b in todo if statuses[b] != SolveStatus.OPTIMAL and
                 (resolve_max or statuses[b] != SolveStatus.MAX_ITERATIONS)]
        resolved: Counter = Counter()
        if retry and cfg.retry_failed and self._fallback_backend() is not None:
            # the few items the interior point did not finish go to the fallback backend
            resolved = self._resolve_items(orig, np.array(retry), batch, cfg, x, statuses,
                                           iters)
        return qp_result(qp, x, statuses, iters, todo, batch, t0, self.name,
                         bandwidth=pat.bandwidth, resolved=dict(resolved))


def _with(qp: QuadraticProgram, **changes) -> QuadraticProgram:
    import dataclasses

    return dataclasses.replace(qp, A_values=None, **changes)

"""A batched primal-dual active-set QP solver in numpy for many small QPs that share P.

Made for the QPs of ``constrained_qp``: every trajectory of a call has the same Hessian
(the two_step smoothing, n = 4F variables), the same constraint pattern, constant values
in most rows (speed and acceleration polygons) and only a few active rows at the
optimum. An interior point pays for every row in every iteration; an active-set method
only for the rows that bind.

Algorithm (per item; the primal-dual active-set method of Hintermueller, Ito and
Kunisch): ``l <= Ax <= u`` becomes the one-sided rows ``g_i . x <= h_i`` (finite upper
bounds: g = a, h = u; finite lower bounds: g = -a, h = -l; a row with ``l == u`` is an
equality, always active, of either sign). Given a working set W, the equality QP
``min 0.5 x'Px + q'x  s.t.  G_W x = h_W`` is solved in the range space of the shared
``C = P^-1``:

    (G_W C G_W') lambda = G_W x_u - h_W,    x = x_u - C G_W' lambda,    x_u = -C q,

then W drops the rows with a negative multiplier and adds the rows that ``x`` violates,
all at once. It starts from the rows violated at the given initial point (for
``constrained_qp``: the closed-form smoothing, i.e. x_u). An item is done when W does
not change; its answer is then *verified* on the KKT conditions of the original QP:

    primal   max(G x - h) <= tol_feas (1 + ||finite |h| < 1e5||_inf) (every row, W too),
    dual     lambda >= -tol_dual (1 + ||lambda||_inf),
    stationarity  ||P x + q + G' lambda||_inf <= tol_dual (1 + max(||q||, ||Px||, ||G' lambda||)_inf)

(complementarity holds by construction: lambda = 0 off W, and primal on W says the row
is tight). Verified items get OPTIMAL. Items whose set still changes after ``max_iter``
updates (the method can cycle on degenerate problems) get MAX_ITERATIONS, items that
fail the check (e.g. infeasible ones: their W is inconsistent) NUMERICAL_ERROR; with
``retry_failed`` both are re-solved by the ``fallback`` backend (clarabel), whose status
they then get, and each re-solve is counted in ``extras["resolved"]`` as
``"<status>-><fallback>"`` (as batched_ipm does).

Batching: ``C``, ``H = G_c C`` and ``G_c C G_c'`` are computed once per call for the
constant part ``G_c`` of the rows (entries equal in every item); the per-item
``G_W C G_W'`` is a gather from that table plus the few per-item entries (road-edge
normals). Items are grouped by |W| (padded to a multiple of 8) so that one batched
``numpy.linalg.solve`` serves a group.

Not handled here (the whole call goes to the fallback, its backend reported as
``active_set-><fallback>``): per-item P values, a P that is not positive definite, more
than ``max_variables`` variables or more than ``max_rows`` one-sided rows.

Measured (tests/solvers/bench_qp_backends.py 1 60: the QPs of one constrained_qp call on
the bundled scene, 886 relaxed QPs with 640 rows + 118 with 1360 rows; shared, loaded
2-core machine): every QP verified optimal, no fallback, same objective as clarabel to
7e-10 relative, in about clarabel's time (27.8 s vs 27.2 s). The method needs one pass
per row added or dropped (mean 26 passes on the relaxed QPs, 111 on the full ones, up
to ~330), and a pass costs O(n^2 + |W|^2) per item in numpy; a primal-dual active-set
variant with all changes at once (few, larger solves) cycled on ~45% of these QPs.
Hence ``max_iter`` 25: the items that need more passes (about 8% of them with idm
proposals) go to clarabel, which costs less than the numpy tail (one refine, idm, K=1,
J=60: QP stage 6.9 s at max_iter 25, 12.0 s at 400, clarabel alone 10.7 s).
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from mps_opt.problems import QuadraticProgram, SolveResult, SolveStatus
from mps_opt.solvers._qp import FallbackQPBackend, item_view, qp_result, start_items
from mps_opt.solvers.registry import SolverConfig


class ActiveSetConfig(SolverConfig):
    name: str = "active_set"
    # passes (one row added or dropped each) before the fallback: the few items with
    # long sets are cheaper in clarabel than in further numpy passes (measured)
    max_iter: int = 25
    max_active: int = 320  # rows in one working set (the inverse is [rows, rows])
    dependence: float = 1e-10  # a row whose g C g' left after W is below this share of
    # its own is linearly dependent on W (it cannot be added)
    tol_feas: float = 1e-9  # primal residual relative to (1 + the finite bounds)
    tol_dual: float = 1e-9  # dual sign and stationarity, relative (see the module docstring)
    regularization: float = 1e-12  # on the diagonal of G_W C G_W' (relative to its mean
    # diagonal): keeps a set with dependent rows solvable (their multipliers then tell)
    max_entries: int = 4_000_000  # doubles of one group's G_W C G_W' (groups are split)
    max_rows: int = 4000  # one-sided rows: the shared [rows, rows] table is dense
    max_variables: int = 2000  # C = P^-1 is dense
    fallback: str = "clarabel"
    retry_failed: bool = True  # items without a verified optimum are re-solved by fallback


class _Rows:
    """The one-sided rows ``G x <= h`` of a call, constant and per-item parts apart.

    G row r is A row ``src[r]`` times ``sign[r]``. ``Gc`` [mg, n] sparse holds the entries
    equal in every item; the others (``vrows``: rows with one, ``vcol`` [mv, ev] their
    columns, ``values`` [B, mv, ev] their per-item values, 0 where padded) are added per
    item."""

    def __init__(self, qp: QuadraticProgram, Av: np.ndarray | None, l: np.ndarray,
                 u: np.ndarray):
        A = qp.A.tocsc()
        A.sort_indices()
        n = A.shape[1]
        B = l.shape[0]
        ru = np.flatnonzero(np.isfinite(u).any(0))
        rl = np.flatnonzero(np.isfinite(l).any(0))
        self.src = np.concatenate([ru, rl])
        self.sign = np.concatenate([np.ones(len(ru)), -np.ones(len(rl))])
        self.nu = len(ru)
        mg = len(self.src)
        self.mg = mg
        with np.errstate(invalid="ignore"):
            eq = np.isfinite(l) & (l == u)  # [B, m]
        h = np.concatenate([u[:, ru], -l[:, rl]], 1)
        # an equality row is its upper copy (always active, either sign); its lower copy
        # is masked out (the two would be dependent)
        self.eq = np.concatenate([eq[:, ru], np.zeros((B, len(rl)), bool)], 1)
        self.mask = np.isfinite(h) & ~np.concatenate([np.zeros((B, len(ru)), bool),
                                                      eq[:, rl]], 1)
        self.h = np.where(self.mask, h, 0.0)
        a_col = np.repeat(np.arange(n), np.diff(A.indptr))
        a_row = A.indices.astype(np.int64)
        vary = np.zeros(A.nnz, bool) if Av is None else (Av != Av[:1]).any(0)
        data = A.data if Av is None else Av[0]
        # G entries: for each G row the A entries of its source row
        order = np.argsort(a_row, kind="stable")
        starts = np.searchsorted(a_row[order], np.arange(A.shape[0] + 1))
        cnt = np.diff(starts)[self.src]
        g_row = np.repeat(np.arange(mg), cnt)
        ent = order[np.concatenate([np.arange(starts[s], starts[s + 1]) for s in self.src])] \
            if mg else np.zeros(0, np.int64)
        g_sign = self.sign[g_row]
        c_ent = ~vary[ent]
        self.Gc = sp.csr_matrix((g_sign[c_ent] * data[ent[c_ent]],
                                 (g_row[c_ent], a_col[ent[c_ent]])), shape=(mg, n))
        v_ent = ~c_ent
        vr = g_row[v_ent]
        self.vrows = np.unique(vr)
        self.vslot = np.full(mg, -1)
        self.vslot[self.vrows] = np.arange(len(self.vrows))
        per = np.bincount(self.vslot[vr], minlength=len(self.vrows)) if len(vr) else \
            np.zeros(0, np.int64)
        ev = int(per.max()) if len(per) else 0
        self.ev = ev
        mv = len(self.vrows)
        # position of each varying entry within its row's padded list
        pos = np.zeros(len(vr), np.int64)
        if len(vr):
            first = np.searchsorted(self.vslot[vr], np.arange(mv))  # vr sorted by row
            pos = np.arange(len(vr)) - first[self.vslot[vr]]
        self.vcol = np.zeros((mv, ev), np.int64)
        self.vcol[self.vslot[vr], pos] = a_col[ent[v_ent]]
        self.values = np.zeros((B, mv, ev))
        if len(vr):
            self.values[:, self.vslot[vr], pos] = g_sign[v_ent] * Av[:, ent[v_ent]]

    def Gx(self, x: np.ndarray, items: np.ndarray) -> np.ndarray:
        """[b, mg] G x for x [b, n] of the items ``items``."""
        out = (self.Gc @ x.T).T
        if len(self.vrows):
            out[:, self.vrows] += (self.values[items] * x[:, self.vcol]).sum(-1)
        return out

    def GTy(self, y: np.ndarray, items: np.ndarray) -> np.ndarray:
        """[b, n] G' y for y [b, mg]."""
        out = np.asarray((self.Gc.T @ y.T).T)
        if len(self.vrows):
            b, n = y.shape[0], self.Gc.shape[1]
            w = self.values[items] * y[:, self.vrows, None]  # [b, mv, ev]
            flat = (np.arange(b)[:, None, None] * n + self.vcol[None]).reshape(-1)
            out += np.bincount(flat, w.reshape(-1), minlength=b * n).reshape(b, n)
        return out


class _Shared:
    """C = P^-1 and the tables of the constant rows (one per call)."""

    def __init__(self, P: np.ndarray, C: np.ndarray, rows: _Rows):
        self.P, self.C = P, C
        self.items = None  # the items of the arrays _kkt_check gets (None: all)
        self.rows = rows
        Gc = rows.Gc
        self.H = np.asarray(Gc @ C)  # [mg, n] = G_c C
        self.GCG = np.asarray(Gc @ self.H.T)  # [mg, mg] = G_c C G_c'

    def kkt_matrix(self, idx: np.ndarray, pad: np.ndarray, items: np.ndarray) -> np.ndarray:
        """[b, k, k] G_W C G_W' for the rows idx [b, k] (pad [b, k]: padding slots)."""
        M = self.GCG[idx[:, :, None], idx[:, None, :]]
        r = self.rows
        if len(r.vrows):
            slot = r.vslot[idx]  # [b, k], -1: no per-item entries
            has = (slot >= 0) & ~pad
            if has.any():
                vv = np.where(has[..., None], r.values[items[:, None], np.maximum(slot, 0)], 0.0)
                vc = r.vcol[np.maximum(slot, 0)]  # [b, k, ev]
                # g_i = gc_i + gv_i: gc_i C gv_j = H[i, vcol_j] . vv_j (and its transpose)
                T = (self.H[idx[:, :, None, None], vc[:, None, :, :]] * vv[:, None]).sum(-1)
                M += T + np.swapaxes(T, 1, 2)
                Cvv = self.C[vc[:, :, None, :, None], vc[:, None, :, None, :]]
                M += np.einsum("bie,bijef,bjf->bij", vv, Cvv, vv)
        return M


def _rows_first(W: np.ndarray, k: int) -> np.ndarray:
    """[b, k] the rows of W [b, mg] in order, then other rows (or 0) as padding."""
    out = np.zeros((len(W), k), np.int64)
    top = np.argsort(~W, axis=1, kind="stable")[:, :k]
    out[:, :top.shape[1]] = top
    return out


def _eqp(sh: _Shared, W: np.ndarray, xu: np.ndarray, Gxu: np.ndarray, items: np.ndarray,
         cfg: ActiveSetConfig, inverse: bool = False):
    """Solve the equality QPs ``min 0.5 x'Px + q'x  s.t.  G_W x = h_W`` from scratch for
    the sets W [b, mg] of ``items`` (grouped by |W|); (x [b, n], lambda [b, mg],
    and with ``inverse`` the inverses of G_W C G_W' [b, kmax, kmax] in row order)."""
    r = sh.rows
    b = len(items)
    k = W.sum(1)
    lam = np.zeros((b, r.mg))
    kmax = int(k.max(initial=0))
    Minv = np.zeros((b, kmax, kmax)) if inverse else None
    kpad = -(-k // 8) * 8
    for kp in np.unique(kpad):
        if kp == 0:
            continue
        grp = np.flatnonzero(kpad == kp)
        size = max(1, cfg.max_entries // (kp * kp))
        for s in range(0, len(grp), size):
            g = grp[s:s + size]
            it = items[g]
            order = _rows_first(W[g], kp)
            pad = np.arange(kp)[None, :] >= k[g][:, None]
            idx = np.where(pad, 0, order)
            M = sh.kkt_matrix(idx, pad, it)
            M[(pad[:, :, None] | pad[:, None, :]) & ~np.eye(kp, dtype=bool)] = 0.0
            diag = np.einsum("bii->bi", M)
            mean_d = np.where(pad, 0.0, diag).sum(1) / np.maximum(k[g], 1)
            diag += np.where(pad, 1.0 - diag, cfg.regularization * mean_d[:, None])
            rhs = np.where(pad, 0.0, np.take_along_axis(Gxu[g] - r.h[it], idx, 1))
            try:
                lg = np.linalg.solve(M, rhs[..., None])[..., 0]
                if inverse:
                    inv = np.linalg.inv(M)
                    inv[(pad[:, :, None] | pad[:, None, :])] = 0.0
                    kk = min(kp, kmax)
                    Minv[g, :kk, :kk] = inv[:, :kk, :kk]
            except np.linalg.LinAlgError:  # a singular set: the items fail the check
                lg = np.full_like(rhs, np.nan)
            lfull = np.zeros((len(g), r.mg + 1))  # the last column takes the padding
            np.put_along_axis(lfull, np.where(pad, r.mg, idx), lg, 1)
            lam[g] = lfull[:, :-1]
    x = xu - r.GTy(lam, items) @ sh.C
    return x, lam, Minv


def _kkt_check(sh: _Shared, X, LAM, q, tolp, cfg: ActiveSetConfig) -> np.ndarray:
    """[b] the KKT conditions of the original QP hold at (X [b, n], LAM [b, mg]) for the
    items ``items`` (primal on every row, dual sign, stationarity; see the docstring)."""
    r = sh.rows
    items = np.arange(len(X)) if sh.items is None else sh.items
    with np.errstate(invalid="ignore", over="ignore"):
        Gx = r.Gx(X, items)
        h, mask, eq = r.h[items], r.mask[items], r.eq[items]
        prim = np.where(mask, Gx - h, -np.inf).max(1, initial=-np.inf)
        prim = np.maximum(prim, np.where(eq, np.abs(Gx - h), 0.0).max(1, initial=0.0))
        lam_scale = 1.0 + np.abs(LAM).max(1, initial=0.0)
        dual = np.where(eq, 0.0, -LAM).max(1, initial=0.0)
        Px = X @ sh.P
        GTl = r.GTy(LAM, items)
        stat = np.abs(Px + q + GTl).max(1)
        dscale = 1.0 + np.maximum.reduce([np.abs(q).max(1), np.abs(Px).max(1),
                                          np.abs(GTl).max(1)])
        return ((prim <= tolp) & (dual <= cfg.tol_dual * lam_scale)
                & (stat <= cfg.tol_dual * dscale) & np.isfinite(X).all(1))


def _solve_items(sh: _Shared, q, cfg: ActiveSetConfig):
    """The dual active-set passes over every item; (x [B, n], lambda [B, mg], status
    [B]: 0 verified, 1 max iterations / too many active rows, 2 failed (infeasible, or
    the check), passes [B]).

    Per pass and item: the most violated row p (or the one being added), its column
    c = G_W C g_p of G_W C G_W' and rr = (G_W C G_W')^-1 c, the step t along
    -z = -(C g_p - C G_W' rr) that makes p tight (full step: p joins W, the inverse is
    bordered) or that first brings a multiplier of W to zero (partial step: that row
    leaves W, the inverse is reduced, p stays pending). Multipliers stay >= 0
    throughout, so a primal feasible x is optimal."""
    r = sh.rows
    B, n = q.shape
    C = sh.C
    every = np.arange(B)
    xu = -q @ C
    Gxu = r.Gx(xu, every)
    scale_h = 1.0 + np.where(r.mask & (np.abs(r.h) < 1e5), np.abs(r.h), 0.0).max(
        1, initial=0.0)
    tolp = cfg.tol_feas * scale_h  # [B]
    # start: the unconstrained optimum with the equality rows (never dropped)
    inW = r.eq.copy()
    x, lam_rows, Minv = _eqp(sh, inW, xu, Gxu, every, cfg, inverse=True)
    k = inW.sum(1)
    cap = max(16, -(-int(k.max(initial=0) + 1) // 16) * 16)
    Mi = np.zeros((B, cap, cap))
    Mi[:, :Minv.shape[1], :Minv.shape[2]] = Minv
    slots = np.full((B, cap), -1)
    order = _rows_first(inW, cap)
    filled = np.arange(cap)[None, :] < k[:, None]
    slots[filled] = order[filled]
    S = dict(item=every, x=x, inW=inW, Mi=Mi, slots=slots,
             lam=np.where(filled, np.take_along_axis(lam_rows, np.maximum(slots, 0), 1), 0.0),
             seq=np.where(filled, np.take_along_axis(r.eq, np.maximum(slots, 0), 1), False),
             pending=np.full(B, -1), lam_p=np.zeros(B), k=k,
             run=np.isfinite(x).all(1))
    ineq = r.mask & ~r.eq
    status = np.full(B, 2)  # what never reaches an optimal set fails
    passes = np.zeros(B, int)
    X, LAM = x.copy(), np.zeros((B, r.mg))

    def record(S, rows, code, it):
        ids = S["item"][rows]
        X[ids], status[ids], passes[ids] = S["x"][rows], code, it
        lr = np.zeros((len(ids), r.mg + 1))
        np.put_along_axis(lr, np.where(S["slots"][rows] >= 0, S["slots"][rows], r.mg),
                          S["lam"][rows], 1)
        LAM[ids] = lr[:, :-1]
        S["run"][rows] = False

    def step(S, it):
        """One pass over the running items of a cohort (arrays updated in place)."""
        item, x, inW, slots, pending, k, Mi, lam, seq, run = (
            S[key] for key in ("item", "x", "inW", "slots", "pending", "k", "Mi", "lam",
                               "seq", "run"))
        b = len(item)
        ar = np.arange(b)
        Gx = r.Gx(x, item)
        s_all = np.where(ineq[item] & ~inW, Gx - r.h[item], -np.inf)
        p = np.where(pending >= 0, pending, s_all.argmax(1))
        sp_ = Gx[ar, p] - r.h[item, p]
        finished = run & (pending < 0) & ~(s_all.max(1) > tolp[item])
        if finished.any():  # primal feasible, dual feasible throughout: optimal
            record(S, finished, 0, it)
        if it == cfg.max_iter:
            record(S, run.copy(), 1, it)
        if not run.any():
            return
        filled = slots >= 0
        # d = C g_p (rows of H = G_c C plus the per-item entries); G d gives the new
        # column of G_W C G_W' and g_p C g_p
        d = sh.H[p]
        if len(r.vrows):
            slot_p = r.vslot[p]
            vp = slot_p >= 0
            if vp.any():
                vv = r.values[item[vp], slot_p[vp]]  # [v, ev]
                d[vp] += np.einsum("ve,ven->vn", vv, C[r.vcol[slot_p[vp]]])
        Gd = r.Gx(d, item)
        col = np.where(filled, np.take_along_axis(Gd, np.maximum(slots, 0), 1), 0.0)
        cpp = Gd[ar, p]
        rr = np.einsum("bij,bj->bi", Mi, col)  # multipliers' change per unit step
        gz = cpp - (col * rr).sum(1)  # g_p . z, z = C g_p - C G_W' rr
        dependent = gz <= cfg.dependence * np.maximum(cpp, 1e-300)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = np.where(dependent, np.inf, sp_ / gz)
            ratio = np.where(filled & ~seq & (rr > 0), lam / rr, np.inf)
        j = ratio.argmin(1)
        t2 = ratio[ar, j]
        fail = run & ~np.isfinite(t1) & ~np.isfinite(t2)  # p cannot be met: infeasible
        full = run & ~fail & (t1 <= t2)
        part = run & ~fail & ~full
        t = np.where(full | part, np.minimum(t1, t2), 0.0)
        rfull = np.zeros((b, r.mg + 1))
        np.put_along_axis(rfull, np.where(filled, slots, r.mg), rr, 1)
        z = d - r.GTy(rfull[:, :-1], item) @ C
        x -= t[:, None] * z
        lam -= t[:, None] * rr
        lam[~filled] = 0.0
        S["lam_p"] += t
        # one rank-one change of the inverse serves both kinds of step: bordering with
        # p (full) or removing row j (partial; Schur complement of its pivot)
        e = np.argmax(~filled, 1)  # the first free slot (a cohort keeps one)
        Mjj = Mi[ar, j, j]
        with np.errstate(divide="ignore", invalid="ignore"):
            coef = np.where(full, 1.0 / gz, np.where(part, -1.0 / Mjj, 0.0))
        u = np.where(full[:, None], rr, np.where(part[:, None], Mi[ar, :, j], 0.0))
        Mi += u[:, :, None] * (coef[:, None] * u)[:, None, :]
        f = np.flatnonzero(full)
        if len(f):
            ef = e[f]
            Mi[f, :, ef] = -rr[f] / gz[f, None]
            Mi[f, ef, :] = -rr[f] / gz[f, None]
            Mi[f, ef, ef] = 1.0 / gz[f]
            slots[f, ef] = p[f]
            lam[f, ef] = S["lam_p"][f]
            inW[f, p[f]] = True
            k[f] += 1
            pending[f] = -1
            S["lam_p"][f] = 0.0
        g = np.flatnonzero(part)
        if len(g):
            jg = j[g]
            Mi[g, jg, :] = 0.0
            Mi[g, :, jg] = 0.0
            inW[g, slots[g, jg]] = False
            slots[g, jg] = -1
            lam[g, jg] = 0.0
            k[g] -= 1
            pending[g] = p[g]
        if fail.any():
            record(S, fail, 2, it + 1)
        over = run & (k >= cfg.max_active)  # too large a set: the fallback
        if over.any():
            record(S, over, 1, it + 1)

    def widen(S, cap):
        """The cohort S with room for ``cap`` rows (its slots keep their places)."""
        old = S["Mi"].shape[1]
        out = dict(S)
        out["Mi"] = np.zeros((len(S["item"]), cap, cap))
        out["Mi"][:, :old, :old] = S["Mi"]
        out["slots"] = np.pad(S["slots"], ((0, 0), (0, cap - old)), constant_values=-1)
        out["lam"], out["seq"] = (np.pad(S[key], ((0, 0), (0, cap - old)))
                                  for key in ("lam", "seq"))
        return out

    # cohorts by capacity: an item's inverse is [cap, cap] of its cohort, and an item
    # whose set fills its cohort moves to one twice as wide (the cost of a pass is
    # b cap^2: small sets must not pay for the largest)
    cohorts = {cap: S}
    for it in range(cfg.max_iter + 1):
        moved: dict[int, list] = {}
        for cap in sorted(cohorts):
            S = cohorts[cap]
            run = S["run"]
            if run.sum() < 0.75 * len(run):  # compact: drop the finished rows
                S = {key: a[run] for key, a in S.items()}
            if not S["run"].any():
                del cohorts[cap]
                continue
            step(S, it)
            full = S["run"] & (S["k"] >= cap)
            if full.any():
                moved.setdefault(2 * cap, []).append(
                    widen({key: a[full] for key, a in S.items()}, 2 * cap))
                S = {key: a[~full] for key, a in S.items()}
            cohorts[cap] = S
        for cap, parts in moved.items():
            if cap in cohorts:
                parts = [cohorts[cap]] + parts
            cohorts[cap] = {key: np.concatenate([s[key] for s in parts]) for key in parts[0]}
        if not cohorts:
            break
    # verified on the KKT conditions of the original QP; where the inverse updates
    # drifted, the answer of the set is computed from scratch and checked again
    sh.items = None
    good = _kkt_check(sh, X, LAM, q, tolp, cfg)
    redo = np.flatnonzero((status == 0) & ~good)
    if len(redo):
        W = np.zeros((len(redo), r.mg), bool)
        W[LAM[redo] != 0] = True
        W |= r.eq[redo]
        xr, lr, _ = _eqp(sh, W, xu[redo], Gxu[redo], redo, cfg)
        sh.items = redo
        ok = _kkt_check(sh, xr, lr, q[redo], tolp[redo], cfg)
        sh.items = None
        X[redo[ok]], LAM[redo[ok]] = xr[ok], lr[ok]
        good[redo[ok]] = True
    status[(status == 0) & ~good] = 2
    return X, LAM, status, passes


_STATUS = [SolveStatus.OPTIMAL, SolveStatus.MAX_ITERATIONS, SolveStatus.NUMERICAL_ERROR]


class ActiveSetBackend(FallbackQPBackend):
    """Batched primal-dual active set on QPs with a shared P (see the module docstring)."""

    name = "active_set"
    Config = ActiveSetConfig

    def __init__(self, config: ActiveSetConfig | None = None, **options):
        self.config = (config or ActiveSetConfig()).with_options(options)

    def _unsupported(self, qp: QuadraticProgram, why: str, cfg, t0: float) -> SolveResult:
        return self._whole_to_fallback(qp, why, cfg, t0, extras={"unsupported": why})

    def solve_qp(self, qp: QuadraticProgram, **kw) -> SolveResult:
        cfg = self.config.with_options(kw) if kw else self.config
        t0 = time.perf_counter()
        batch = qp.batch_shape
        B = int(np.prod(batch)) if batch else 1
        n, m = qp.num_variables, qp.num_constraints
        item = item_view(batch, B)
        if qp.P_values is not None:
            return self._unsupported(qp, "per-item P values", cfg, t0)
        if n > cfg.max_variables:
            return self._unsupported(qp, f"{n} variables > max_variables", cfg, t0)
        q = item(qp.q, n)
        l = item(qp.l, m)
        u = item(qp.u, m)
        Av = None if qp.A_values is None else item(np.asarray(qp.A_values, float), qp.A.nnz)
        Pu = sp.triu(qp.P, format="csc")
        Pd = (Pu + sp.triu(Pu, 1).T).toarray()
        try:
            # C = P^-1 through the Cholesky factor (P positive definite is required)
            C = scipy.linalg.cho_solve(scipy.linalg.cho_factor(Pd, lower=True), np.eye(n))
        except (np.linalg.LinAlgError, ValueError):
            return self._unsupported(qp, "P is not positive definite", cfg, t0)
        C = 0.5 * (C + C.T)
        finite = np.isfinite(q).all(1) & ~np.isnan(l).any(1) & ~np.isnan(u).any(1)
        if Av is not None:
            finite &= np.isfinite(Av).all(1)
        x, statuses, iters, todo = start_items(qp, batch, B, finite, item)
        if len(todo):
            rows = _Rows(qp, None if Av is None else Av[todo], l[todo], u[todo])
            if rows.mg > cfg.max_rows:
                return self._unsupported(qp, f"{rows.mg} one-sided rows > max_rows", cfg, t0)
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                if rows.mg:
                    xs, _, st, it = _solve_items(_Shared(Pd, C, rows), q[todo], cfg)
                else:  # no rows (e.g. a smoothing problem): the unconstrained optimum
                    xs = -q[todo] @ C
                    st, it = np.where(np.isfinite(xs).all(1), 0, 2), np.ones(len(todo), int)
            x[todo] = np.where(np.isfinite(xs), xs, x[todo])
            iters[todo] = it
            for b, s in zip(todo, st):
                statuses[b] = _STATUS[s]
        retry = np.array([b for b in todo if statuses[b] != SolveStatus.OPTIMAL], np.int64)
        resolved: Counter = Counter()
        if len(retry) and cfg.retry_failed and self._fallback_backend() is not None:
            # the items the active set did not verify go to the fallback backend
            resolved = self._resolve_items(qp, retry, batch, cfg, x, statuses, iters)
        return qp_result(qp, x, statuses, iters, todo, batch, t0, self.name,
                         resolved=dict(resolved))

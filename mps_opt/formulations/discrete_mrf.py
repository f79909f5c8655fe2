"""A discrete pairwise energy (Markov random field) over many independent graphs, and
inference on it: min-sum belief propagation, coordinate descent (ICM) and Gibbs sampling.

G graphs (the rollouts) of N nodes (the agents), each node with up to L labels (its
candidates). For an assignment x [G, N] of labels:

    E(x) = sum_n unary[g, n, x_n] + sum_e table[e, x_first(e), x_second(e)]

Labels whose unary is >= ``BIG`` are not allowed (padding). Every operation is vectorized
over all graphs and edges; the only Python loops run over iterations and colour classes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

BIG = np.float32(1e6)  # unary of a label that does not exist


@dataclass(frozen=True)
class PairwiseMRF:
    """unary: [G, N, L] float32; graph, first, second: [E] int64 (first != second, both
    nodes of graph ``graph``); table: [E, L, L] float32, rows the labels of ``first``."""

    unary: np.ndarray
    graph: np.ndarray
    first: np.ndarray
    second: np.ndarray
    table: np.ndarray
    # incidence lists sorted by node (built once): see __post_init__
    _inc: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        G, N, L = self.unary.shape
        if self.table.shape != (len(self.graph), L, L):
            raise ValueError(f"table shape {self.table.shape} != ({len(self.graph)}, {L}, {L})")
        E = len(self.graph)
        u = self.graph * N + self.first  # flat node ids
        v = self.graph * N + self.second
        # incidences: e < E is edge e seen from `first`, e >= E from `second`
        node = np.concatenate([u, v])
        order = np.argsort(node, kind="stable")
        nodes, starts = np.unique(node[order], return_index=True)
        self._inc.update(u=u, v=v, order=order, nodes=nodes, starts=starts, E=E)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.unary.shape

    def _sum_incident(self, per_incidence: np.ndarray) -> np.ndarray:
        """[G * N, L] sum over each node's incidences of per_incidence [2E, L]."""
        G, N, L = self.unary.shape
        out = np.zeros((G * N, L), per_incidence.dtype)
        inc = self._inc
        if len(inc["order"]):
            out[inc["nodes"]] = np.add.reduceat(per_incidence[inc["order"]], inc["starts"], 0)
        return out

    def energy(self, x: np.ndarray) -> np.ndarray:
        """[G] float64 energy of assignments x [G, N]."""
        G, N, L = self.unary.shape
        un = np.take_along_axis(self.unary, x[..., None], 2)[..., 0].astype(np.float64).sum(1)
        if len(self.graph):
            pe = self.table[np.arange(len(self.graph)), x[self.graph, self.first],
                            x[self.graph, self.second]]
            un += np.bincount(self.graph, weights=pe, minlength=G)
        return un

    def conditional(self, x: np.ndarray) -> np.ndarray:
        """[G, N, L] energy of each label of each node with every other node at x."""
        G, N, L = self.unary.shape
        if not len(self.graph):
            return self.unary.copy()
        e = np.arange(len(self.graph))
        from_first = self.table[e, :, x[self.graph, self.second]]  # [E, L] labels of first
        from_second = self.table[e, x[self.graph, self.first], :]  # labels of second
        inc = self._sum_incident(np.concatenate([from_first, from_second]))
        return self.unary + inc.reshape(G, N, L)


def colouring(mrf: PairwiseMRF) -> np.ndarray:
    """[G, N] colour classes: no edge joins two nodes of one colour, so a colour's nodes
    can be updated at once. Rounds of local maxima of a fixed pseudo-random priority
    (deterministic); each round is one colour."""
    G, N, _ = mrf.unary.shape
    flat = np.arange(G * N, dtype=np.uint64)
    prio = ((flat * np.uint64(2654435761) + np.uint64(97)) % np.uint64(4294967291)).astype(np.int64)
    colour = np.full(G * N, -1, np.int64)
    u, v = mrf._inc["u"], mrf._inc["v"]
    c = 0
    while (colour < 0).any():
        open_ = colour < 0
        live = open_[u] & open_[v]
        blocked = np.zeros(G * N, bool)
        # a node waits while an uncoloured neighbour has a higher priority
        blocked[u[live & (prio[u] < prio[v])]] = True
        blocked[v[live & (prio[v] < prio[u])]] = True
        colour[open_ & ~blocked] = c
        c += 1
    return colour.reshape(G, N)


@dataclass(frozen=True)
class BPResult:
    """beliefs: [G, N, L] min-marginal estimates (min-sum); iterations run; residuals:
    largest message change per iteration; energies: mean energy over graphs of the
    belief-argmin assignment after each iteration; converged: residual < tolerance."""

    beliefs: np.ndarray
    iterations: int
    residuals: list
    energies: list
    converged: bool

    @property
    def assignment(self) -> np.ndarray:
        return np.argmin(self.beliefs, -1)


def min_sum_bp(mrf: PairwiseMRF, iterations: int = 10, damping: float = 0.5,
               tolerance: float = 1e-3) -> BPResult:
    """Loopy min-sum (max-product in the energy domain) belief propagation, damped.

    Messages m_{s->t}(x_t) = min_{x_s} [unary_s(x_s) + sum_{n != t} m_{n->s}(x_s) +
    P_st(x_s, x_t)], normalized to min 0, mixed ``damping * old + (1 - damping) * new``.
    On a tree (and with damping < 1) the beliefs converge to the exact min-marginals.
    """
    G, N, L = mrf.unary.shape
    E = len(mrf.graph)
    un = mrf.unary.reshape(G * N, L).astype(np.float32)
    if E == 0:
        return BPResult(mrf.unary.copy(), 0, [], [float(mrf.energy(np.argmin(mrf.unary, -1)).mean())],
                        True)
    u, v = mrf._inc["u"], mrf._inc["v"]
    # msg[:E] first -> second (labels of second); msg[E:] second -> first (labels of first)
    msg = np.zeros((2 * E, L), np.float32)
    residuals, energies = [], []
    converged = False
    it = 0
    for it in range(1, iterations + 1):
        # incoming sums per node: incidence e (seen from first) receives msg[E + e], and
        # incidence E + e (seen from second) receives msg[e]
        incoming = mrf._sum_incident(np.concatenate([msg[E:], msg[:E]]))
        belief = un + incoming
        h_first = belief[u] - msg[E:]  # [E, L] first's cost without second's message
        h_second = belief[v] - msg[:E]
        new = np.empty_like(msg)
        new[:E] = (h_first[:, :, None] + mrf.table).min(1)
        new[E:] = (h_second[:, None, :] + mrf.table).min(2)
        new -= new.min(1, keepdims=True)
        delta = float(np.abs(new - msg).max())
        msg = damping * msg + (1.0 - damping) * new
        residuals.append(delta)
        x = np.argmin(belief.reshape(G, N, L), -1)
        energies.append(float(mrf.energy(x).mean()))
        if delta < tolerance:
            converged = True
            break
    incoming = mrf._sum_incident(np.concatenate([msg[E:], msg[:E]]))
    beliefs = (un + incoming).reshape(G, N, L)
    return BPResult(beliefs, it, residuals, energies, converged)


def icm(mrf: PairwiseMRF, x: np.ndarray, colours: np.ndarray, sweeps: int = 10) -> tuple[np.ndarray, int]:
    """Coordinate descent (iterated conditional modes) by colour classes from x [G, N]:
    every node of a colour moves to its best label given its neighbours. Never raises the
    energy. Returns (x, sweeps run)."""
    x = x.copy()
    ncol = int(colours.max()) + 1 if colours.size else 0
    s = 0
    for s in range(1, sweeps + 1):
        changed = False
        for c in range(ncol):
            cond = mrf.conditional(x)
            best = np.argmin(cond, -1)
            cur = np.take_along_axis(cond, x[..., None], 2)[..., 0]
            low = np.take_along_axis(cond, best[..., None], 2)[..., 0]
            upd = (colours == c) & (low < cur)  # strict: ties stay where they are
            if upd.any():
                x = np.where(upd, best, x)
                changed = True
        if not changed:
            break
    return x, s


def gibbs(mrf: PairwiseMRF, x: np.ndarray, colours: np.ndarray, temperature: float,
          sweeps: int, rng: np.random.Generator) -> np.ndarray:
    """Gibbs sampling of p(x) ~ exp(-E(x) / temperature) by colour classes, from x.
    Draws one uniform number per node per colour per sweep (a fixed count), so the
    generator advances the same way whatever the energies."""
    G, N, L = mrf.unary.shape
    x = x.copy()
    ncol = int(colours.max()) + 1 if colours.size else 0
    for _ in range(sweeps):
        for c in range(ncol):
            u = rng.random((G, N))
            cond = mrf.conditional(x).astype(np.float64)
            if temperature <= 0:
                draw = np.argmin(cond, -1)
            else:
                p = np.exp(-(cond - cond.min(-1, keepdims=True)) / temperature)
                cdf = np.cumsum(p, -1)
                draw = (cdf < u[..., None] * cdf[..., -1:]).sum(-1)
                draw = np.minimum(draw, L - 1)
                # rounding at the top end must not pick a label that does not exist
                bad = np.take_along_axis(cond, draw[..., None], 2)[..., 0] >= BIG
                draw = np.where(bad, np.argmin(cond, -1), draw)
            x = np.where(colours == c, draw, x)
    return x

"""Softmin selection of one candidate per rollout.

p_j = exp(-(E_j - min E) / T) / sum, per rollout; non-finite energies get p = 0; a row
with no finite energy is drawn uniformly. T = 0 picks the lowest energy (first on ties).
One uniform number per rollout is drawn from ``rng`` (always, also for T = 0), so the
generator advances the same way whatever the energies: deterministic per seed.
"""

from __future__ import annotations

import numpy as np


def softmin_probabilities(energies: np.ndarray, temperature: float) -> np.ndarray:
    """[K, J] selection probabilities of energies [K, J]."""
    E = np.asarray(energies, dtype=np.float64)
    finite = np.isfinite(E)
    K, J = E.shape
    Ef = np.where(finite, E, np.inf)
    emin = Ef.min(1, keepdims=True)
    if temperature <= 0:
        p = np.zeros((K, J))
        p[np.arange(K), np.argmin(Ef, 1)] = 1.0
    else:
        with np.errstate(invalid="ignore", over="ignore"):
            p = np.where(finite, np.exp(-(Ef - emin) / temperature), 0.0)
    none = ~finite.any(1)
    p[none] = 1.0
    return p / p.sum(1, keepdims=True)


def softmin_draw(energies: np.ndarray, temperature: float,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(chosen [K] int64, probabilities [K, J]) by inverse-CDF sampling."""
    p = softmin_probabilities(energies, temperature)
    u = rng.random(p.shape[0])
    cdf = np.cumsum(p, 1)
    chosen = (cdf < u[:, None] * cdf[:, -1:]).sum(1)
    chosen = np.minimum(chosen, p.shape[1] - 1)
    # never land on a zero-probability candidate through rounding at the top end
    zero = p[np.arange(len(chosen)), chosen] == 0
    if zero.any():
        chosen[zero] = np.argmax(p[zero], 1)
    return chosen.astype(np.int64), p


def uniform_draw(num_rollouts: int, num_candidates: int, rng: np.random.Generator) -> np.ndarray:
    """[K] one candidate uniformly at random per rollout."""
    return rng.integers(0, num_candidates, size=num_rollouts).astype(np.int64)

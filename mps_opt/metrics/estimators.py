"""Likelihood estimators of the official metric: smoothed histograms and Bernoullis.

Binning follows TensorFlow Probability's ``find_bins`` as the official code uses it:
values are clipped into [min, max], a value on an interior edge belongs to the bin on its
right, the max edge belongs to the last bin, and NaN lands in the last bin (so the NaN
padding of finite differences puts its mass in the top bin). Edges and values are float32,
as in the official code, so that values on bin edges fall the same way.
"""

from __future__ import annotations

import numpy as np

from mps_opt.metrics.config import FeatureSpec, HistogramSpec

BERNOULLI_HISTOGRAM = dict(min_val=-0.5, max_val=1.5, num_bins=2)


def bin_edges(spec: HistogramSpec) -> np.ndarray:
    """[num_bins + 1] float32 edges."""
    return np.linspace(np.float32(spec.min_val), np.float32(spec.max_val), spec.num_bins + 1,
                       dtype=np.float64).astype(np.float32)


def bin_index(values: np.ndarray, spec: HistogramSpec) -> np.ndarray:
    """Bin of each value (any shape), int64 in [0, num_bins)."""
    v = np.clip(np.asarray(values, dtype=np.float32), np.float32(spec.min_val),
                np.float32(spec.max_val))
    idx = np.searchsorted(bin_edges(spec), v, side="right") - 1  # NaN sorts last
    return np.clip(idx, 0, spec.num_bins - 1)


def histogram_log_likelihood(log_values: np.ndarray, sim_values: np.ndarray,
                             spec: HistogramSpec) -> np.ndarray:
    """Log-probability of each log sample under the smoothed histogram of its population.

    log_values: [B, M]; sim_values: [B, P] (B independent populations). Returns [B, M].
    """
    B = sim_values.shape[0]
    nb = spec.num_bins
    sim_bins = bin_index(sim_values, spec) + nb * np.arange(B)[:, None]
    counts = np.bincount(sim_bins.ravel(), minlength=B * nb).reshape(B, nb).astype(np.float64)
    counts += spec.pseudocount
    with np.errstate(divide="ignore"):  # a zero pseudocount allows empty bins: -inf
        log_p = np.log(counts / counts.sum(axis=1, keepdims=True))
    return np.take_along_axis(log_p, bin_index(log_values, spec), axis=1)


def timeseries_log_likelihood(log_values: np.ndarray, sim_values: np.ndarray,
                              feature: FeatureSpec) -> np.ndarray:
    """Log-likelihood of a time-series feature, per (agent, step).

    log_values: [N, T]; sim_values: [K, N, T]. With ``independent_timesteps`` each agent
    pools its K*T simulated values into one distribution; otherwise each (agent, step)
    pools its K values. Returns [N, T].
    """
    K, N, T = sim_values.shape
    if log_values.shape != (N, T):
        raise ValueError(f"log values {log_values.shape}, expected {(N, T)}")
    spec = _histogram_of(feature)
    sim = np.moveaxis(sim_values, 0, -1)  # [N, T, K]
    if feature.independent_timesteps:
        return histogram_log_likelihood(log_values, sim.reshape(N, T * K), spec)
    out = histogram_log_likelihood(log_values.reshape(N * T, 1), sim.reshape(N * T, K), spec)
    return out.reshape(N, T)


def scenario_log_likelihood(log_values: np.ndarray, sim_values: np.ndarray,
                            feature: FeatureSpec) -> np.ndarray:
    """Per-agent log-likelihood of a per-agent feature. log_values: [N]; sim_values [K, N]
    (booleans for a Bernoulli feature). Returns [N]."""
    return timeseries_log_likelihood(np.asarray(log_values, np.float32)[:, None],
                                     np.asarray(sim_values, np.float32)[..., None],
                                     feature)[:, 0]


def _histogram_of(feature: FeatureSpec) -> HistogramSpec:
    if feature.histogram is not None:
        return feature.histogram
    # A Bernoulli is the two-bin histogram [-0.5, 0.5), [0.5, 1.5] of 0/1 values.
    return HistogramSpec(pseudocount=feature.bernoulli_pseudocount, **BERNOULLI_HISTOGRAM)

"""Gaussian fields, box points and headings of f_O and f_C.

Field of agent i at a point q (the definition every formulation mirrors): with the
agent's position p, heading theta, and sigmas ``sigma_l = length_scale * length / 2``
(along the heading), ``sigma_w = width_scale * width / 2`` (across it),

    d = R(-theta) (q - p),    m^2 = (d_l / sigma_l)^2 + (d_w / sigma_w)^2,
    G_i(q) = exp(-m^2 / 2)  if m < cutoff,  else 0.

G is 1 at the agent's center and exp(-1/2) at the middle of its front bumper (for scale
1). Truncation at ``cutoff`` (default 3, where G = 0.011) is what lets the scorer prune
far pairs and points exactly.

Box points of an agent (collision checking points): its center, the 4 side midpoints
and the 4 corners of its length x width box, in that order:
center, front, left, rear, right, front-left, rear-left, rear-right, front-right.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# (alpha, beta): point = center + alpha * (length / 2) u + beta * (width / 2) v, with u the
# heading direction and v its left normal.
BOX_COEFFS = np.array([[0, 0], [1, 0], [0, 1], [-1, 0], [0, -1],
                       [1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)


@dataclass(frozen=True)
class FieldParams:
    """See the module docstring. min_speed: below it (m/s) the heading is held."""

    length_scale: float = 1.0
    width_scale: float = 1.0
    cutoff: float = 3.0
    min_speed: float = 0.5

    def sigmas(self, length, width) -> tuple[np.ndarray, np.ndarray]:
        """(sigma_l, sigma_w) [N] (m), floored at 5 cm so degenerate boxes stay finite."""
        sl = np.maximum(self.length_scale * 0.5 * np.asarray(length, dtype=np.float64), 0.05)
        sw = np.maximum(self.width_scale * 0.5 * np.asarray(width, dtype=np.float64), 0.05)
        return sl, sw

    def reach(self, length, width) -> np.ndarray:
        """[N] distance (m) beyond which the agent's field is 0."""
        sl, sw = self.sigmas(length, width)
        return self.cutoff * np.maximum(sl, sw)


def box_points(xy, heading, length, width) -> np.ndarray:
    """[..., 9, 2] collision checking points of boxes at xy [..., 2] with heading [...],
    length and width broadcastable to [...] (m)."""
    xy = np.asarray(xy, dtype=np.float64)
    c, s = np.cos(heading), np.sin(heading)
    hl = 0.5 * np.asarray(length, dtype=np.float64)
    hw = 0.5 * np.asarray(width, dtype=np.float64)
    al = BOX_COEFFS[:, 0] * hl[..., None]
    bw = BOX_COEFFS[:, 1] * hw[..., None]
    x = xy[..., None, 0] + al * c[..., None] - bw * s[..., None]
    y = xy[..., None, 1] + al * s[..., None] + bw * c[..., None]
    return np.stack([x, y], -1)


def mahalanobis_sq(points, center, heading, sigma_l, sigma_w) -> np.ndarray:
    """[..., P] squared Mahalanobis radius m^2 of points [..., P, 2] in the field of an
    agent at center [..., 2], heading [...], sigmas [...]."""
    d = np.asarray(points) - np.asarray(center)[..., None, :]
    c = np.cos(heading)[..., None]
    s = np.sin(heading)[..., None]
    dl = (d[..., 0] * c + d[..., 1] * s) / np.asarray(sigma_l)[..., None]
    dw = (-d[..., 0] * s + d[..., 1] * c) / np.asarray(sigma_w)[..., None]
    return dl * dl + dw * dw


def gaussian_field(points, center, heading, sigma_l, sigma_w, cutoff: float = 3.0) -> np.ndarray:
    """[..., P] field values G(q) of the module docstring (reference implementation)."""
    m2 = mahalanobis_sq(points, center, heading, sigma_l, sigma_w)
    return np.where(m2 < cutoff * cutoff, np.exp(-0.5 * m2), 0.0)

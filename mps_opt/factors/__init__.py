"""The MPS factor graph: residuals and energies of f_M, f_G, f_L, f_A (smooth), f_O
(road edges) and f_C (collision); Gaussian fields and box points. Definitions:
:mod:`~mps_opt.factors.smooth`, :mod:`~mps_opt.factors.fields`,
:mod:`~mps_opt.factors.scoring`; the road-edge index (:mod:`mps_opt.map.road_edges`) and
the kinematics (:mod:`mps_opt.kinematics`) are re-exported from lower layers."""

from mps_opt.factors.fields import (
    BOX_COEFFS,
    FieldParams,
    box_points,
    gaussian_field,
    mahalanobis_sq,
)
from mps_opt.factors.graph import (
    FACTOR_TYPES,
    CandidateBatch,
    EdgeSettings,
    FactorWeights,
    Scorer,
    edge_index,
    prepare,
    scene_origin,
)
from mps_opt.kinematics import constant_velocity, heading_from_velocity
from mps_opt.map.road_edges import RoadEdgeIndex, resample_polyline, road_edge_points
from mps_opt.factors.scoring import collision_energy, obstacle_energy
from mps_opt.factors.smooth import (
    SMOOTH_FACTORS,
    axis_map,
    axis_system,
    smoothing_energies,
    smoothing_residuals,
)

__all__ = [
    "BOX_COEFFS", "FACTOR_TYPES", "SMOOTH_FACTORS", "CandidateBatch", "EdgeSettings",
    "FactorWeights", "FieldParams", "RoadEdgeIndex", "Scorer", "axis_map", "axis_system",
    "box_points", "collision_energy", "constant_velocity", "edge_index", "gaussian_field",
    "heading_from_velocity", "mahalanobis_sq", "obstacle_energy", "prepare",
    "resample_polyline", "road_edge_points", "scene_origin", "smoothing_energies",
    "smoothing_residuals",
]

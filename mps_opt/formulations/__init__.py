"""Formulations: how the factor graph of one MPS call becomes problems, and selection."""

from mps_opt.formulations.base import (
    FACTOR_TYPES,
    FactorWeightsConfig,
    FieldConfig,
    Formulation,
    FormulationConfig,
    Refinement,
)
from mps_opt.formulations.registry import (
    all_formulations,
    build_formulation,
    load_formulation,
)

__all__ = ["FACTOR_TYPES", "FactorWeightsConfig", "FieldConfig", "Formulation",
           "FormulationConfig", "Refinement", "all_formulations", "build_formulation",
           "load_formulation"]

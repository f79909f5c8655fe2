"""Formulations: how the factor graph of one MPS call becomes problems, and selection.

Build one from presets with :func:`mps_opt.build.load_formulation`.
"""

from mps_opt.formulations.base import (
    FACTOR_TYPES,
    FactorWeightsConfig,
    FieldConfig,
    Formulation,
    FormulationConfig,
    Refinement,
    SolverSlot,
)
from mps_opt.formulations.registry import all_formulations

__all__ = ["FACTOR_TYPES", "FactorWeightsConfig", "FieldConfig", "Formulation",
           "FormulationConfig", "Refinement", "SolverSlot", "all_formulations"]

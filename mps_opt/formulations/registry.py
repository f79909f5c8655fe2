"""The table of formulations, by name, and ``build_formulation``.

A formulation class lives in its own module, has a pydantic ``Config`` class attribute
(a subclass of :class:`mps_opt.formulations.base.FormulationConfig`) and is constructed
as ``cls(formulation_config, solver_config)``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from mps_opt.errors import ConfigError


@dataclass(frozen=True)
class FormulationSpec:
    name: str
    module: str
    attr: str


FORMULATIONS: tuple[FormulationSpec, ...] = (
    FormulationSpec("no_refinement", "mps_opt.formulations.no_refinement", "NoRefinement"),
    FormulationSpec("two_step", "mps_opt.formulations.two_step", "TwoStep"),
    FormulationSpec("factorized", "mps_opt.formulations.factorized", "Factorized"),
    # core-opt (rows to be adjusted by their owner)
    FormulationSpec("constrained_qp", "mps_opt.formulations.constrained_qp", "ConstrainedQP"),
    FormulationSpec("scp", "mps_opt.formulations.scp", "SCP"),
    FormulationSpec("nlp", "mps_opt.formulations.nlp", "NLP"),
)

_TABLE = {s.name: s for s in FORMULATIONS}
if len(_TABLE) != len(FORMULATIONS):
    raise RuntimeError("duplicate formulation name in FORMULATIONS")


def all_formulations() -> list[str]:
    return list(_TABLE)


def formulation_class(name: str) -> type:
    spec = _TABLE.get(name)
    if spec is None:
        raise ConfigError(f"unknown formulation {name!r}; known: {', '.join(_TABLE)}")
    try:
        module = importlib.import_module(spec.module)
    except ModuleNotFoundError as e:
        if e.name == spec.module:
            raise ConfigError(f"formulation {name!r} is not implemented yet "
                              f"(module {spec.module} missing)") from None
        raise
    return getattr(module, spec.attr)


def config_class(name: str) -> type:
    return formulation_class(name).Config


def build_formulation(formulation_config, solver_config=None):
    """Build a formulation from validated configs (``load_preset`` results).

    ``solver_config`` None -> the formulation's default solver preset
    (``formulation_config.solver``).
    """
    cls = formulation_class(formulation_config.name)
    if not isinstance(formulation_config, cls.Config):
        formulation_config = cls.Config.model_validate(formulation_config.model_dump())
    if solver_config is None:
        from mps_opt.presets import load_preset

        solver_config = load_preset("solver", formulation_config.solver)
    return cls(formulation_config, solver_config)


def load_formulation(name_or_path: str, solver: str | None = None,
                     overrides: dict | None = None, solver_overrides: dict | None = None):
    """Presets -> formulation in one call: ``load_formulation("two_step", "gauss_newton")``."""
    from mps_opt.presets import load_preset

    fconf = load_preset("formulation", name_or_path, overrides)
    sconf = load_preset("solver", solver or fconf.solver, solver_overrides)
    return build_formulation(fconf, sconf)

"""The config layer's one place of construction: validated configs in, built objects out.

Every lookup of a formulation happens here, once, before any scenario runs: the
formulation and solver presets (:mod:`mps_opt.presets`) and the formulation and backend
registries. (Proposal models are built by :func:`mps_opt.proposals.registry.build_proposal`;
their options are checked up front by ``resolve_run_config``.) A formulation receives constructed backends (its ``solvers`` slots,
see :class:`mps_opt.formulations.base.SolverSlot`) and plain settings; it never reads
YAML or looks up a registry itself.
"""

from __future__ import annotations

from pydantic import BaseModel

from mps_opt.formulations.registry import formulation_class
from mps_opt.presets import load_preset
from mps_opt.solvers.registry import backend_class, check_supports

__all__ = ["build_formulation", "load_formulation", "solver_configs"]


def _coerce(model: type[BaseModel], config: BaseModel) -> BaseModel:
    return config if isinstance(config, model) else model.model_validate(config.model_dump())


def solver_configs(formulation_config, solver_config=None) -> dict[str, BaseModel]:
    """Constructor argument -> validated solver config, for every solver slot of the
    formulation. ``solver_config`` (the run's ``solver`` section) fills the slot named by
    the ``solver`` field; other slots load the preset their field names."""
    cls = formulation_class(formulation_config.name)
    out: dict[str, BaseModel] = {}
    for arg, slot in cls.solvers.items():
        if slot.field == "solver" and solver_config is not None:
            conf = solver_config
        else:
            conf = load_preset("solver", getattr(formulation_config, slot.field))
        model = backend_class(conf.name).Config
        conf = _coerce(model, conf)
        fixed = {k: v for k, v in slot.fixed.items() if k in model.model_fields}
        if fixed:
            conf = model.model_validate({**conf.model_dump(), **fixed})
        out[arg] = conf
    return out


def build_formulation(formulation_config, solver_config=None):
    """The formulation of a validated config (a ``load_preset`` result or the run's
    ``formulation`` section), with its backends constructed and checked.
    ``solver_config`` None -> the formulation's default solver preset (``solver:``)."""
    cls = formulation_class(formulation_config.name)
    formulation_config = _coerce(cls.Config, formulation_config)
    backends = {}
    for arg, conf in solver_configs(formulation_config, solver_config).items():
        backend = backend_class(conf.name)(conf)
        check_supports(backend, cls.solvers[arg].problem_class)
        backends[arg] = backend
    return cls(formulation_config, **backends)


def load_formulation(name_or_path: str, solver: str | None = None,
                     overrides: dict | None = None, solver_overrides: dict | None = None):
    """Presets -> formulation in one call: ``load_formulation("two_step", "gauss_newton")``."""
    fconf = load_preset("formulation", name_or_path, overrides)
    sconf = load_preset("solver", solver or fconf.solver, solver_overrides)
    return build_formulation(fconf, sconf)

"""Formulations by name, found by convention: formulation ``<name>`` is the class whose
``name`` is ``"<name>"`` in the module ``mps_opt/formulations/<name>.py``. Adding a
formulation is that module plus its preset ``mps_opt/presets/formulations/<name>.yaml``;
no table to edit.

A formulation class has a pydantic ``Config`` class attribute (a subclass of
:class:`mps_opt.formulations.base.FormulationConfig`), a ``solvers`` mapping of
constructor arguments to :class:`~mps_opt.formulations.base.SolverSlot` and ``refine``;
the config layer (:func:`mps_opt.build.build_formulation`) constructs it as
``cls(formulation_config, **backends)``.
"""

from __future__ import annotations

import importlib
import pkgutil
from functools import lru_cache

import mps_opt.formulations as _package
from mps_opt.errors import ConfigError


def _formulation_in(module) -> type | None:
    name = module.__name__.rsplit(".", 1)[-1]
    for obj in vars(module).values():
        if (isinstance(obj, type) and obj.__module__ == module.__name__
                and getattr(obj, "name", None) == name and callable(getattr(obj, "refine", None))
                and hasattr(obj, "Config") and hasattr(obj, "solvers")):
            return obj
    return None


@lru_cache(maxsize=None)
def all_formulations() -> list[str]:
    """Every formulation of the package, by name (imports the formulation modules; none
    imports a solver package at module level)."""
    names = []
    for info in pkgutil.iter_modules(_package.__path__):
        if info.name.startswith("_") or info.ispkg:
            continue
        module = importlib.import_module(f"{_package.__name__}.{info.name}")
        if _formulation_in(module) is not None:
            names.append(info.name)
    return sorted(names)


def formulation_class(name: str) -> type:
    """The class of formulation ``name`` (ConfigError listing the known ones)."""
    if not isinstance(name, str) or not name.isidentifier() or name.startswith("_"):
        raise ConfigError(f"unknown formulation {name!r}; known: {', '.join(all_formulations())}")
    module_name = f"{_package.__name__}.{name}"
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name == module_name:
            raise ConfigError(f"unknown formulation {name!r}; known: "
                              f"{', '.join(all_formulations())}") from None
        raise
    cls = _formulation_in(module)
    if cls is None:
        raise ConfigError(f"unknown formulation {name!r} (module {module_name} defines no "
                          f"formulation class named {name!r}); known: "
                          f"{', '.join(all_formulations())}")
    return cls


def config_class(name: str) -> type:
    return formulation_class(name).Config

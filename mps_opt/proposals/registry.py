"""Proposal models by name: the built-ins or a user class given as ``package.module:Class``.

``build_proposal(name, **options)`` instantiates the model with ``options`` as keyword
arguments. A plug-in is any class whose instances have a callable ``propose(history,
horizon, num_samples, rng)`` returning a :class:`~mps_opt.proposals.base.ProposalSet`.
Unknown names raise :class:`~mps_opt.errors.BackendUnavailable`; a bad plug-in path raises
:class:`~mps_opt.errors.ConfigError` naming the path and what is missing.
"""

from __future__ import annotations

import importlib
from typing import Callable

from mps_opt.errors import BackendUnavailable, ConfigError
from mps_opt.proposals.base import ProposalModel


# name -> (module, attribute path of the constructor): the built-in models, imported only
# when used. learned is built from a checkpoint.
BUILTIN: dict[str, tuple[str, str]] = {
    "constant_velocity": ("mps_opt.proposals.constant_velocity", "ConstantVelocityProposal"),
    "lane_graph": ("mps_opt.proposals.lane_graph", "LaneGraphProposal"),
    "idm": ("mps_opt.proposals.idm", "IDMProposal"),
    "learned": ("mps_opt.proposals.learned", "LearnedProposal.from_checkpoint"),
}


def _constructor(name: str) -> Callable[..., ProposalModel]:
    """The constructor of ``name``: a plug-in class ``package.module:ClassName`` or a
    built-in (imports its module); BackendUnavailable for an unknown built-in name."""
    if ":" in name:
        return load_plugin_class(name)
    if name not in BUILTIN:
        raise BackendUnavailable(f"unknown proposal model {name!r}; available: "
                                 f"{', '.join(BUILTIN)} or 'package.module:ClassName'")
    module, attr = BUILTIN[name]
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def available_proposals() -> tuple[str, ...]:
    return tuple(BUILTIN)


def load_plugin_class(path: str) -> type:
    """The class named by ``package.module:ClassName`` (ConfigError naming what is missing)."""
    module_name, sep, attr = path.partition(":")
    if not sep or not module_name or not attr:
        raise ConfigError(f"proposal plug-in {path!r}: expected 'package.module:ClassName'")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        raise ConfigError(f"proposal plug-in {path!r}: module {module_name!r} not found "
                          f"({e.name!r} is missing)") from e
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"proposal plug-in {path!r}: module {module_name!r} has no "
                              f"attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(getattr(obj, "propose", None)):
        raise ConfigError(f"proposal plug-in {path!r}: {attr!r} has no propose(history, "
                          f"horizon, num_samples, rng) method")
    return obj


def build_proposal(name: str, **options) -> ProposalModel:
    """A proposal model: a built-in name (see :func:`available_proposals`) or a plug-in
    ``package.module:ClassName``, constructed with ``options``."""
    factory = _constructor(name)
    if ":" in name:
        try:
            model = factory(**options)
        except TypeError as e:
            raise ConfigError(f"proposal plug-in {name!r}: bad options {sorted(options)}: {e}") from e
        if not getattr(model, "name", None):
            try:
                model.name = name
            except AttributeError:
                pass
        return model
    try:
        return factory(**options)
    except TypeError as e:
        raise ConfigError(f"proposal {name!r}: bad options {sorted(options)}: {e}") from e


def check_options(name: str, options: dict) -> None:
    """Refuse bad proposal options before any scenario runs (ConfigError naming the model
    and the option): unknown names, wrong types, values the model rejects. Dataclass
    models (constant_velocity, lane_graph) are validated field by field; idm by its typed
    options; learned and plug-ins by their constructor's signature (the checkpoint is
    not loaded here)."""
    import dataclasses
    import inspect

    from pydantic import TypeAdapter, ValidationError

    options = dict(options or {})
    target = _constructor(name)
    if isinstance(target, type) and dataclasses.is_dataclass(target):
        known = {f.name for f in dataclasses.fields(target) if f.init}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(f"proposal {name!r}: unknown option {unknown[0]!r}; known: "
                              f"{', '.join(sorted(known))}")
        try:
            TypeAdapter(target).validate_python(options)
        except ValidationError as e:
            err = e.errors()[0]
            key = ".".join(str(x) for x in err["loc"])
            raise ConfigError(f"proposal {name!r}: option {key!r}: {err['msg']}") from None
        except (TypeError, ValueError) as e:
            raise ConfigError(f"proposal {name!r}: {e}") from None
        return
    if name == "idm":
        target(**options)  # validates its typed options, ConfigError naming the key
        return
    try:
        inspect.signature(target).bind(**options)
    except TypeError as e:
        raise ConfigError(f"proposal {name!r}: bad options {sorted(options)}: {e}") from None

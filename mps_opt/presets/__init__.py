"""YAML presets for formulations and solvers, validated into typed configs.

The presets are package data: ``mps_opt/presets/formulations/<name>.yaml`` and
``mps_opt/presets/solvers/<name>.yaml``, read through :mod:`importlib.resources`, so an
installed wheel runs from any directory (the repository's top-level ``formulations/`` and
``solvers/`` are links to these folders). Each holds a ``name:`` matching its registry
name (which picks the config model) and only the settings that differ from that model's
defaults: the shared factor weights and field settings are defined once, in
:class:`mps_opt.formulations.base.FormulationConfig`. A formulation preset also names
its default ``solver:``. Overrides are dotted keys
(``{"weights.collision": 2.0}``); string values are parsed as YAML scalars so CLI
``key=value`` pairs work. Every problem is a :class:`ConfigError` naming the file and key.
"""

from __future__ import annotations

import os
from importlib.resources import files
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ValidationError

from mps_opt.errors import BackendUnavailable, ConfigError

Kind = Literal["formulation", "solver"]
PRESET_DIRS: dict[str, Traversable] = {"formulation": files(__name__) / "formulations",
                                       "solver": files(__name__) / "solvers"}


def preset_names(kind: Kind) -> list[str]:
    d = PRESET_DIRS[_kind(kind)]
    if not d.is_dir():
        return []
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".yaml"))


def _kind(kind: str) -> str:
    if kind not in PRESET_DIRS:
        raise ConfigError(f"unknown preset kind {kind!r}; known: formulation, solver")
    return kind


def preset_path(kind: Kind, name_or_path: str) -> Path | Traversable:
    """The YAML file of a preset name (package data), or the given path to a YAML file."""
    s = str(name_or_path)
    p = Path(s)
    if p.suffix in (".yaml", ".yml") or "/" in s or "\\" in s:
        if not p.is_file():
            raise ConfigError(f"{p}: no such {kind} preset file")
        return p
    f = PRESET_DIRS[_kind(kind)] / f"{s}.yaml"
    if not f.is_file():
        raise ConfigError(f"unknown {kind} preset {s!r} (no {f}); known: "
                          f"{', '.join(preset_names(kind)) or 'none'}")
    return f


def _set_dotted(data: dict, key: str, value: Any, where: str) -> None:
    parts = key.split(".")
    node = data
    for i, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{where}: override {key!r}: {'.'.join(parts[:i + 1])!r} "
                              f"is not a mapping")
        node = child
    node[parts[-1]] = value


def _config_model(kind: str, name: Any, where: str) -> type[BaseModel]:
    if kind == "formulation":
        from mps_opt.formulations.registry import config_class

        # imports only the named module; the error lists the known formulations
        try:
            return config_class(name)
        except ConfigError as e:
            raise ConfigError(f"{where}: key 'name': {e}") from None
    from mps_opt.solvers import registry as reg

    known = reg.all_backends()
    if not isinstance(name, str) or name not in known:
        raise ConfigError(f"{where}: key 'name': unknown {kind} {name!r}; known: "
                          f"{', '.join(known)}")
    try:
        return reg.config_class(name)
    except BackendUnavailable as e:
        raise ConfigError(f"{where}: key 'name': {e}") from None


def validate_config(kind: Kind, data: dict, where: str = "<config>") -> BaseModel:
    """Validate a plain dict (with ``name``) into the config model of its registry entry."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping of keys, got {type(data).__name__}")
    if "name" not in data:
        raise ConfigError(f"{where}: key 'name' is missing")
    model = _config_model(_kind(kind), data["name"], where)
    try:
        return model.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        key = ".".join(str(x) for x in err["loc"])
        more = f" (and {e.error_count() - 1} more)" if e.error_count() > 1 else ""
        msg = err["msg"].removeprefix("Value error, ")
        # a model-level check has no location: its message names the key itself
        at = f"key {key!r}: " if key else ""
        raise ConfigError(f"{where}: {at}{msg}{more}") from None


def read_yaml_file(path: str | Path, what: str) -> Any:
    """The parsed YAML of a config file; ConfigError naming the file when it is missing
    (``no such {what}``) or not valid YAML."""
    try:
        return yaml.safe_load(
            (Path(path) if isinstance(path, (str, os.PathLike)) else path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, expected a {what}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (not UTF-8), expected a YAML "
                          f"{what}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None


def load_preset(kind: Kind, name_or_path: str,
                overrides: dict[str, object] | None = None) -> BaseModel:
    """Read, merge dotted ``overrides`` into, and validate a preset."""
    path = preset_path(_kind(kind), name_or_path)
    data = read_yaml_file(path, f"{kind} preset file")
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of keys, got {type(data).__name__}")
    for key, value in (overrides or {}).items():
        if isinstance(value, str):
            try:
                value = yaml.safe_load(value)
            except yaml.YAMLError:
                pass
        _set_dotted(data, key, value, str(path))
    return validate_config(kind, data, str(path))


def parse_overrides(pairs: list[str] | None) -> dict[str, str]:
    """CLI ``key=value`` strings -> override dict."""
    out: dict[str, str] = {}
    for p in pairs or []:
        if "=" not in p:
            raise ConfigError(f"override {p!r} is not of the form key=value")
        k, v = p.split("=", 1)
        out[k.strip()] = v
    return out

"""Sweep grids: a YAML file -> a validated :class:`Grid` of named cells.

Format (every key optional except that some cell must result)::

    name: ablation                    # used in titles
    scenarios:                        # files or directories; relative to this YAML's folder
      - ${shared}/data/womd/tfrecord  # ${shared}: --shared DIR or $MPS_OPT_SHARED
      - ../tests/data/637f20cafde22ff8.tfrecord
    metrics_config: "2024"            # 2024 | 2024_pip167 | 2025
    base:                             # a run config dict (sections as resolve_run_config takes)
      sim: {rollouts: 32, candidates: 60, horizon: 80, seed: 0}
      proposal: {name: lane_graph}
    grid:                             # blocks; each expands to the product of its axes
      - formulation: [no_refinement, two_step]
        proposal: [lane_graph, constant_velocity]
        solver: [closed_form]         # null (or absent) = the formulation's default solver
        sim.candidates: [30, 60]      # any dotted run-config key is an axis too
    cells:                            # explicit cells
      - name: two_step_gn_lane        # optional; a default name is built from the values
        formulation: two_step
        solver: gauss_newton
        proposal: lane_graph
        set: {formulation.weights.collision: 2.0}

A cell's name is the directory it runs into (letters, digits, ``._-+=``), unique in the
grid. Cells keep the order of the file: grid blocks first, then ``cells``.
"""

from __future__ import annotations

import itertools
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from mps_opt.errors import ConfigError

_NAME_RE = re.compile(r"^[A-Za-z0-9._+=-]+$")
_AXES = ("formulation", "solver", "proposal")
_SECTIONS = ("sim", "proposal", "formulation", "solver", "submission")


def default_shared() -> Path | None:
    """Where ``${shared}`` points when ``--shared`` is not given: $MPS_OPT_SHARED, or
    None (a grid that uses ``${shared}`` is then refused, naming the file)."""
    env = os.environ.get("MPS_OPT_SHARED")
    return Path(env) if env else None


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CellSpec(_Strict):
    name: str | None = None
    formulation: str | None = None
    solver: str | None = None
    proposal: str | None = None
    set: dict[str, Any] = Field(default_factory=dict)

    @field_validator("set")
    @classmethod
    def _dotted(cls, v: dict[str, Any]) -> dict[str, Any]:
        for key in v:
            if key.split(".")[0] not in _SECTIONS or "." not in key:
                raise ValueError(f"override key {key!r} must be dotted and start with one of "
                                 f"{', '.join(_SECTIONS)} (e.g. sim.seed)")
        return v


class GridSpec(_Strict):
    name: str = "sweep"
    scenarios: list[str] = Field(default_factory=list)
    metrics_config: str = "2024"
    base: dict[str, Any] = Field(default_factory=dict)
    grid: list[dict[str, list[Any]]] = Field(default_factory=list)
    cells: list[CellSpec] = Field(default_factory=list)

    @field_validator("base")
    @classmethod
    def _sections(cls, v: dict[str, Any]) -> dict[str, Any]:
        for key in v:
            if key not in _SECTIONS:
                raise ValueError(f"unknown section {key!r}; known: {', '.join(_SECTIONS)}")
        return v


@dataclass(frozen=True)
class Cell:
    """One grid cell: presets by name (None = base / default) and dotted overrides."""

    name: str
    formulation: str | None
    solver: str | None
    proposal: str | None
    overrides: dict[str, Any] = field(default_factory=dict)

    def resolve(self, base: dict[str, Any]):
        """The cell's :class:`~mps_opt.sim.config.RunConfig` on top of ``base``."""
        from mps_opt.sim.config import resolve_run_config

        try:
            return resolve_run_config(base=base, formulation=self.formulation,
                                      solver=self.solver, proposal=self.proposal,
                                      overrides=dict(self.overrides))
        except ConfigError as e:
            raise ConfigError(f"cell {self.name!r}: {e}") from None


@dataclass(frozen=True)
class Grid:
    """A validated sweep: its source file, scenario paths (absolute), base config, cells."""

    source: Path | None
    name: str
    scenarios: tuple[Path, ...]
    metrics_config: str
    base: dict[str, Any]
    cells: tuple[Cell, ...]

    def cell(self, name: str) -> Cell:
        for c in self.cells:
            if c.name == name:
                return c
        raise ConfigError(f"{self.source}: no cell named {name!r}; cells: "
                          f"{', '.join(c.name for c in self.cells)}")


def _fmt(v: Any) -> str:
    return "default" if v is None else str(v)


def default_cell_name(formulation, solver, proposal, overrides: dict[str, Any]) -> str:
    parts = [_fmt(formulation)]
    if solver is not None:
        parts.append(str(solver))
    if proposal is not None:
        parts.append(str(proposal))
    parts += [f"{k.split('.')[-1]}={v}" for k, v in overrides.items()]
    return re.sub(r"[^A-Za-z0-9._+=-]", "_", "-".join(parts))


def _expand_block(block: dict[str, list[Any]], where: str) -> list[Cell]:
    axes = list(block)
    for a in axes:
        if a not in _AXES and (a.split(".")[0] not in _SECTIONS or "." not in a):
            raise ConfigError(f"{where}: axis {a!r}: not one of {', '.join(_AXES)} nor a "
                              f"dotted run-config key (e.g. sim.candidates)")
        if not block[a]:
            raise ConfigError(f"{where}: axis {a!r}: empty list of values")
    cells = []
    for values in itertools.product(*(block[a] for a in axes)):
        chosen = dict(zip(axes, values))
        over = {k: v for k, v in chosen.items() if k not in _AXES}
        f, s, p = (chosen.get(a) for a in _AXES)
        cells.append(Cell(default_cell_name(f, s, p, over), f, s, p, over))
    return cells


def _substitute(text: str, shared: Path | None, where: str) -> str:
    def sub(m: re.Match) -> str:
        if m.group(1) != "shared":
            raise ConfigError(f"{where}: unknown variable ${{{m.group(1)}}}; known: ${{shared}}")
        if shared is None:
            raise ConfigError(f"{where}: ${{shared}} is not set: pass --shared DIR or set "
                              f"MPS_OPT_SHARED to the folder that holds the scenario data")
        return str(shared)

    return re.sub(r"\$\{([^}]*)\}", sub, text)


def parse_grid(data: Any, source: str | os.PathLike | None = None,
               shared: str | os.PathLike | None = None, check: bool = True) -> Grid:
    """Validate a grid mapping (as read from YAML). Relative scenario paths resolve against
    ``source``'s folder (the current directory when None). ``check``: resolve every cell's
    run config now (presets exist, keys valid), so a bad cell fails before any work."""
    src = Path(source) if source is not None else None
    where = str(src) if src else "<grid>"
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping with keys scenarios, base, grid, cells")
    try:
        spec = GridSpec.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        key = ".".join(str(x) for x in err["loc"])
        raise ConfigError(f"{where}: key {key!r}: {err['msg']}") from None

    from mps_opt.metrics import CONFIGS

    if spec.metrics_config not in CONFIGS:
        raise ConfigError(f"{where}: key 'metrics_config': unknown {spec.metrics_config!r}; "
                          f"known: {', '.join(CONFIGS)}")
    shared_dir = Path(shared) if shared is not None else default_shared()
    # a relative --shared or $MPS_OPT_SHARED is where the user typed it (the working
    # directory), not beside the grid file as the grid's own relative paths are
    shared_dir = shared_dir.absolute() if shared_dir is not None else None
    folder = src.parent if src else Path.cwd()
    scenarios = []
    for i, s in enumerate(spec.scenarios):
        p = Path(_substitute(s, shared_dir, f"{where}: key 'scenarios.{i}'"))
        scenarios.append(p if p.is_absolute() else (folder / p))
    cells: list[Cell] = []
    for i, block in enumerate(spec.grid):
        cells += _expand_block(block, f"{where}: key 'grid.{i}'")
    for i, c in enumerate(spec.cells):
        name = c.name or default_cell_name(c.formulation, c.solver, c.proposal, c.set)
        cells.append(Cell(name, c.formulation, c.solver, c.proposal, dict(c.set)))
    if not cells:
        raise ConfigError(f"{where}: no cells: give a 'grid' of axes or a list of 'cells'")
    seen: dict[str, int] = {}
    for i, c in enumerate(cells):
        if not _NAME_RE.match(c.name):
            raise ConfigError(f"{where}: cell {c.name!r}: a name may hold only letters, digits "
                              f"and ._+=-")
        if c.name in seen:
            raise ConfigError(f"{where}: cell name {c.name!r} appears twice; give the cells "
                              f"distinct 'name's")
        seen[c.name] = i
    grid = Grid(src, spec.name, tuple(scenarios), spec.metrics_config, dict(spec.base),
                tuple(cells))
    if check:
        check_cells(grid, grid.cells)
    return grid


def check_cells(grid: Grid, cells) -> None:
    """Resolve ``cells`` on the grid's base (ConfigError naming the file and cell)."""
    for c in cells:
        try:
            c.resolve(grid.base)
        except ConfigError as e:
            raise ConfigError(f"{grid.source or '<grid>'}: {e}") from None


def load_grid(path: str | os.PathLike, shared: str | os.PathLike | None = None,
              check: bool = True) -> Grid:
    """Read and validate a grid YAML file (ConfigError naming the file and key)."""
    from mps_opt.presets import read_yaml_file

    path = Path(path)
    return parse_grid(read_yaml_file(path, "grid file"), path, shared, check)

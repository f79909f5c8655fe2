"""Grid YAML parsing: expansion, naming, paths, and errors that name the file and key."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from mps_opt.errors import ConfigError
from mps_opt.experiments.grid import load_grid, parse_grid

REPO = Path(__file__).resolve().parents[2]


def _write(tmp_path, data, name="g.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return p


def test_axes_expand_to_the_product_and_cells_follow(tmp_path):
    p = _write(tmp_path, {
        "scenarios": ["scenes", "/abs/x.tfrecord", "${shared}/data/womd/json"],
        "base": {"sim": {"rollouts": 2, "candidates": 3, "horizon": 20}},
        "grid": [{"formulation": ["no_refinement", "two_step"],
                  "proposal": ["lane_graph", "constant_velocity"]}],
        "cells": [{"name": "gn", "formulation": "two_step", "solver": "gauss_newton",
                   "proposal": "lane_graph", "set": {"formulation.weights.collision": 2.0}}],
    })
    g = load_grid(p, shared="/sh")
    assert [c.name for c in g.cells] == [
        "no_refinement-lane_graph", "no_refinement-constant_velocity",
        "two_step-lane_graph", "two_step-constant_velocity", "gn"]
    assert g.scenarios == (tmp_path / "scenes", Path("/abs/x.tfrecord"),
                           Path("/sh/data/womd/json"))
    assert g.metrics_config == "2024"
    cfg = g.cell("gn").resolve(g.base)
    assert cfg.solver["name"] == "gauss_newton" and cfg.formulation["weights"]["collision"] == 2.0
    assert cfg.sim.rollouts == 2 and cfg.proposal.name == "lane_graph"
    # The formulation's default solver when the cell names none.
    assert g.cell("two_step-lane_graph").resolve(g.base).solver["name"] == "closed_form"


def test_dotted_axes_become_overrides(tmp_path):
    g = parse_grid({"grid": [{"formulation": ["two_step"], "solver": ["closed_form", "gauss_newton"],
                              "sim.candidates": [4, 8]}]}, tmp_path / "x.yaml")
    names = [c.name for c in g.cells]
    assert names == ["two_step-closed_form-candidates=4", "two_step-closed_form-candidates=8",
                     "two_step-gauss_newton-candidates=4", "two_step-gauss_newton-candidates=8"]
    assert g.cells[1].resolve(g.base).sim.candidates == 8


@pytest.mark.parametrize("data, needle", [
    ({"cells": [{"formulation": "two_step", "colour": 1}]}, "key 'cells.0.colour'"),
    ({"base": {"simulation": {}}, "cells": [{"formulation": "two_step"}]}, "key 'base'"),
    ({"grid": [{"formulation": ["two_step"], "speed": [1]}]}, "key 'grid.0': axis 'speed'"),
    ({"grid": [{"formulation": []}]}, "axis 'formulation': empty"),
    ({"cells": [{"formulation": "no_such_thing"}]}, "no_such_thing"),
    ({"cells": [{"name": "a", "formulation": "two_step"},
                {"name": "a", "formulation": "no_refinement"}]}, "appears twice"),
    ({"cells": [{"name": "a/b", "formulation": "two_step"}]}, "only letters"),
    ({"metrics_config": "2023", "cells": [{"formulation": "two_step"}]}, "key 'metrics_config'"),
    ({"scenarios": ["${nope}/x"], "cells": [{"formulation": "two_step"}]}, "key 'scenarios.0'"),
    ({"cells": [{"formulation": "two_step", "set": {"sim.rolouts": 2}}]}, "rolouts"),
    ({"cells": [{"formulation": "two_step", "set": {"seed": 2}}]}, "key 'cells.0.set'"),
    ({"scenarios": []}, "no cells"),
    ([1, 2], "expected a mapping"),
])
def test_errors_name_the_file_and_the_key(tmp_path, data, needle):
    p = _write(tmp_path, data)
    with pytest.raises(ConfigError) as e:
        load_grid(p)
    assert str(p) in str(e.value) and needle in str(e.value)


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ConfigError, match="no such grid file"):
        load_grid(tmp_path / "none.yaml")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_grid(_write(tmp_path, "cells: [a: b: c"))


def test_shared_variable_must_be_set(monkeypatch):
    monkeypatch.delenv("MPS_OPT_SHARED", raising=False)
    with pytest.raises(ConfigError, match=r"ablation.yaml: key 'scenarios.0': \$\{shared\} is "
                                          r"not set: pass --shared DIR or set MPS_OPT_SHARED"):
        load_grid(REPO / "experiments" / "ablation.yaml")
    monkeypatch.setenv("MPS_OPT_SHARED", "/elsewhere")
    g = load_grid(REPO / "experiments" / "ablation.yaml")
    assert str(g.scenarios[0]).startswith("/elsewhere/")


def test_a_relative_shared_dir_is_relative_to_the_working_directory(tmp_path, monkeypatch):
    # `MPS_OPT_SHARED=../shared mps-opt sweep experiments/ablation.yaml` (the README's
    # command) means ../shared from where it is typed, not from the grid's folder
    (tmp_path / "experiments").mkdir()
    grid = _write(tmp_path / "experiments", {"scenarios": ["${shared}/data", "scenes"],
                                             "cells": [{"formulation": "two_step"}]})
    work = tmp_path / "users" / "checkout"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    monkeypatch.setenv("MPS_OPT_SHARED", "../shared")
    g = load_grid(grid)
    assert g.scenarios[0].resolve() == (tmp_path / "users" / "shared" / "data").resolve()
    assert g.scenarios[1] == tmp_path / "experiments" / "scenes"  # the grid's own: beside it
    g = load_grid(grid, shared="../other")
    assert g.scenarios[0].resolve() == (tmp_path / "users" / "other" / "data").resolve()


def test_bundled_grids_parse():
    smoke = load_grid(REPO / "experiments" / "smoke.yaml")
    assert len(smoke.cells) == 2 and all(p.exists() for p in smoke.scenarios)
    ablation = load_grid(REPO / "experiments" / "ablation.yaml", shared="/data")
    extra = load_grid(REPO / "experiments" / "ablation_extra.yaml", shared="/data")
    # between them, the two grids cover every formulation and every proposal model
    grids = (ablation, extra)
    assert {c.formulation for g in grids for c in g.cells} == {
        "no_refinement", "two_step", "constrained_qp", "scp", "nlp"}
    assert {c.proposal for g in grids for c in g.cells} == {
        "lane_graph", "constant_velocity", "learned"}
    for g in grids:  # the challenge settings
        assert all(c.resolve(g.base).sim.rollouts == 32 for c in g.cells)
    # a cell name in both grids is the same experiment (its rows are comparable)
    main = {c.name: c for c in ablation.cells}
    shared = [c for c in extra.cells if c.name in main]
    assert shared
    for c in shared:
        assert c.resolve(extra.base) == main[c.name].resolve(ablation.base), c.name

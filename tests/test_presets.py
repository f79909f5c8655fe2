"""Presets and registries: loading, overrides, and the errors that name file and key."""

from __future__ import annotations

import pytest

from mps_opt.errors import BackendUnavailable, ConfigError
from mps_opt.presets import load_preset, preset_names
from mps_opt.problems import ProblemClass
from mps_opt.solvers import registry


@pytest.mark.parametrize("name", registry.all_backends())
def test_solver_presets_load(name):
    if name not in registry.available_backends():
        pytest.skip(f"{name} not installed")
    cfg = load_preset("solver", name)
    assert cfg.name == name
    backend = registry.build_backend(cfg)
    assert backend.name == name


@pytest.mark.parametrize("name", ["two_step", "no_refinement"])
def test_formulation_presets_load_and_build(name):
    from mps_opt.build import load_formulation

    cfg = load_preset("formulation", name)
    assert cfg.name == name and cfg.solver
    assert cfg.weights.velocity_change == 2.0
    f = load_formulation(name)
    assert f.name == name


def test_step_length_is_not_a_setting(tmp_path):
    # old config.yaml files say dt: 0.1 (accepted); any other step is refused by name
    assert load_preset("formulation", "two_step", {"dt": 0.1}) == load_preset("formulation",
                                                                             "two_step")
    with pytest.raises(ConfigError, match=r"two_step.yaml: key .*dt is not a setting: the "
                                          r"step is 0.1 s"):
        load_preset("formulation", "two_step", {"dt": 0.2})


def test_min_speed_has_one_home():
    from mps_opt.sim.config import resolve_run_config

    base = resolve_run_config()
    # a config.yaml of an earlier run holds sim.min_speed equal to the field's: accepted
    old = resolve_run_config(base={"sim": {"min_speed": 0.5}})
    assert old == base
    with pytest.raises(ConfigError, match=r"key 'sim.min_speed': set it as "
                                          r"formulation.field.min_speed \(now 0.5\)"):
        resolve_run_config(overrides={"sim.min_speed": "1.0"})
    moved = resolve_run_config(overrides={"formulation.field.min_speed": "1.0"})
    assert moved.formulation_config().field.min_speed == 1.0


def test_formulations_receive_constructed_backends():
    from mps_opt.build import build_formulation, load_formulation
    from mps_opt.solvers.closed_form import ClosedFormBackend
    from mps_opt.solvers.active_set import ActiveSetBackend

    cq = load_formulation("constrained_qp")
    assert isinstance(cq.backend, ActiveSetBackend)
    # the screening smoother is the preset's closed form, in float64 (fixed by the slot)
    assert isinstance(cq.smoother, ClosedFormBackend) and cq.smoother.config.dtype == "float64"
    # a solver that cannot solve the slot's problem class is refused before any scenario
    with pytest.raises(Exception, match="cannot solve qp problems"):
        build_formulation(load_preset("formulation", "constrained_qp"),
                          load_preset("solver", "gauss_newton"))


def test_dotted_overrides_and_string_values():
    cfg = load_preset("formulation", "two_step", {"weights.collision": 2.5,
                                                  "temperature": "0.5",
                                                  "field.cutoff": "2"})
    assert cfg.weights.collision == 2.5 and cfg.temperature == 0.5 and cfg.field.cutoff == 2.0


def test_unknown_key_names_file_and_key(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("name: two_step\nweights:\n  colision: 2.0\n")
    with pytest.raises(ConfigError) as e:
        load_preset("formulation", str(f))
    assert str(f) in str(e.value) and "weights.colision" in str(e.value)


def test_unknown_override_key_names_file_and_key():
    with pytest.raises(ConfigError) as e:
        load_preset("solver", "closed_form", {"dtipe": "float64"})
    assert "closed_form.yaml" in str(e.value) and "dtipe" in str(e.value)


def test_wrong_type_names_key(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("name: gauss_newton\nmax_iterations: lots\n")
    with pytest.raises(ConfigError) as e:
        load_preset("solver", str(f))
    assert "max_iterations" in str(e.value) and str(f) in str(e.value)


def test_unknown_preset_lists_known_ones():
    with pytest.raises(ConfigError) as e:
        load_preset("formulation", "three_step")
    assert "two_step" in str(e.value) and "no_refinement" in str(e.value)


def test_unknown_registry_name_in_file(tmp_path):
    f = tmp_path / "x.yaml"
    f.write_text("name: magic_solver\n")
    with pytest.raises(ConfigError) as e:
        load_preset("solver", str(f))
    assert "'name'" in str(e.value) and "closed_form" in str(e.value) and str(f) in str(e.value)


def test_not_a_mapping(tmp_path):
    f = tmp_path / "list.yaml"
    f.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_preset("solver", str(f))


def test_every_preset_name_matches_its_file():
    for kind in ("formulation", "solver"):
        for name in preset_names(kind):
            try:
                cfg = load_preset(kind, name)
            except ConfigError as e:  # another helper's backend not installed here
                if "needs the package" in str(e) or "not implemented" in str(e):
                    continue
                raise
            assert cfg.name == name


def test_unknown_backend_lists_available():
    with pytest.raises(BackendUnavailable) as e:
        registry.get_backend("nope")
    for n in ("closed_form", "gauss_newton"):
        assert n in str(e.value)


def test_missing_package_names_package_and_extra(monkeypatch):
    spec = registry.BackendSpec("fancy", "mps_opt.solvers.closed_form", "ClosedFormBackend",
                                requires=("no_such_pkg_xyz",), extra="fancy")
    monkeypatch.setitem(registry._TABLE, "fancy", spec)
    assert "fancy" in registry.all_backends() and "fancy" not in registry.available_backends()
    with pytest.raises(BackendUnavailable) as e:
        registry.get_backend("fancy")
    assert "no_such_pkg_xyz" in str(e.value) and "pip install 'mps-opt[fancy]'" in str(e.value)


def test_check_supports_lists_capable_backends():
    be = registry.get_backend("closed_form")
    registry.check_supports(be, ProblemClass.LEAST_SQUARES)
    with pytest.raises(BackendUnavailable) as e:
        registry.check_supports(be, ProblemClass.NLP)
    assert "closed_form" in str(e.value)
    for n in registry.backends_for(ProblemClass.NLP):
        assert n in str(e.value)


def test_invalid_backend_options_are_config_errors():
    with pytest.raises(ConfigError, match="max_iterations"):
        registry.get_backend("gauss_newton", max_iterations=0)

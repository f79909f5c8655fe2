"""The layout rules that keep the layers one-directional, and the installed package
running on its own (presets are package data)."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PKG = REPO / "mps_opt"


def imports_of(path: Path) -> set[str]:
    """Every module name a file imports (absolute; relative imports resolved)."""
    tree = ast.parse(path.read_text())
    mod = ".".join(path.relative_to(REPO).with_suffix("").parts)
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = mod.split(".")[:-node.level]
                base = ".".join(parent + ([base] if base else []))
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return out


def modules_under(sub: str) -> list[Path]:
    return sorted((PKG / sub).rglob("*.py"))


def test_formulations_never_read_presets_or_look_up_backends():
    for f in modules_under("formulations"):
        bad = {m for m in imports_of(f) if m.startswith(("mps_opt.presets", "mps_opt.solvers",
                                                         "mps_opt.build", "yaml"))}
        assert not bad, f"{f.relative_to(REPO)} imports {sorted(bad)}"


def test_backends_never_import_formulations():
    for f in modules_under("solvers"):
        bad = {m for m in imports_of(f) if m.startswith("mps_opt.formulations")}
        assert not bad, f"{f.relative_to(REPO)} imports {sorted(bad)}"


@pytest.mark.parametrize("low", ["data", "proposals", "metrics"])
def test_low_layers_import_nothing_above_them(low):
    above = ("mps_opt.factors", "mps_opt.formulations", "mps_opt.solvers", "mps_opt.sim",
             "mps_opt.build", "mps_opt.presets", "mps_opt.experiments", "mps_opt.cli")
    for f in modules_under(low):
        bad = {m for m in imports_of(f) if m.startswith(above)}
        assert not bad, f"{f.relative_to(REPO)} imports {sorted(bad)}"


def test_top_level_preset_folders_are_the_package_data():
    for kind in ("formulations", "solvers"):
        top = REPO / kind
        assert top.is_dir() and (top.resolve() == (PKG / "presets" / kind).resolve()), kind


@pytest.mark.slow
def test_wheel_alone_runs_the_main_job_from_elsewhere(tmp_path):
    """``pip wheel``, unpacked alone on PYTHONPATH, simulates from a folder outside the
    repository (no repository files reachable)."""
    wheel_dir = tmp_path / "wheel"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(wheel_dir), str(REPO)], check=True, cwd=tmp_path,
                   capture_output=True)
    (wheel,) = wheel_dir.glob("mps_opt-*.whl")
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        z.extractall(site)
    assert "mps_opt/presets/formulations/two_step.yaml" in names
    assert "mps_opt/presets/solvers/closed_form.yaml" in names
    work = tmp_path / "elsewhere"
    work.mkdir()
    # -I would drop PYTHONPATH; -S keeps the venv's editable install of the repository
    # from being imported instead, so the site packages come back through PYTHONPATH
    import numpy  # noqa: F401  (its site-packages folder holds the dependencies)
    deps = Path(numpy.__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(deps)])}
    run = subprocess.run([sys.executable, "-S", "-m", "mps_opt", "simulate", "--rollouts", "1",
                          "--set", "sim.steps=10", "--set", "sim.horizon=10",
                          "--set", "sim.candidates=4", "--out", "out"],
                         cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert list((work / "out").glob("*.rollouts.binproto"))
    check = subprocess.run([sys.executable, "-S", "-c", "import mps_opt; print(mps_opt.__file__)"],
                           cwd=work, env=env, capture_output=True, text=True)
    assert check.stdout.strip().startswith(str(site)), check.stdout

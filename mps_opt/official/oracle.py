"""The official WOSAC metrics as an oracle: one scenario, its rollouts, one config.

Each call runs the official waymo-open-dataset code in a subprocess of the oracle's own
Python (TensorFlow never enters our process, the core runs on numpy 2 while the oracle
keeps TensorFlow 2.18's numpy 1.x, and two package versions can be used side by side).
That Python is :func:`oracle_python`: ``$MPS_OPT_ORACLE_PYTHON``, else the environment
``.venv/oracle`` that setup.sh makes from ``oracle-requirements.txt``, else this Python
when TensorFlow is importable here.

- ``"2024"``: pip ``waymo-open-dataset-tf-2-12-0==1.6.4`` with
  ``challenge_2024_config.textproto`` -- the 2024 leaderboard metric. 1.6.4 is a side
  install at ``.venv/wod-1.6.4`` (or ``$MPS_OPT_WOD_164``), put first on PYTHONPATH.
- ``"2024_pip167"``: the installed pip 1.6.7 with the 2024 config (1.6.7 scores time to
  collision for vehicles only, whatever the config).
- ``"2025"``: pip 1.6.7 with ``challenge_2025_sim_agents_config.textproto``.

It takes 2-3 minutes per scenario on 2 cores.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Literal, get_args

from mps_opt.errors import BackendUnavailable, MpsOptError, RolloutsError

OfficialConfig = Literal["2024", "2024_pip167", "2025"]
CONFIGS: tuple[str, ...] = get_args(OfficialConfig)

_CONFIG_FILES = {
    "2024": "challenge_2024_config.textproto",
    "2024_pip167": "challenge_2024_config.textproto",
    "2025": "challenge_2025_sim_agents_config.textproto",
}
_WORKER = Path(__file__).resolve().parent / "_worker.py"
_INSTALL_164 = ("{python} -m pip install --no-deps --target {target} "
                "waymo-open-dataset-tf-2-12-0==1.6.4")


class OfficialMetricsFailed(MpsOptError):
    """The official code ran but raised (the message is its one-line reason)."""


def wod_164_dir() -> Path:
    """Where the pip 1.6.4 side install is looked for."""
    env = os.environ.get("MPS_OPT_WOD_164")
    return Path(env) if env else Path(sys.prefix) / "wod-1.6.4"


ORACLE_ENV = "MPS_OPT_ORACLE_PYTHON"
_REQUIREMENTS = Path(__file__).resolve().parent / "oracle-requirements.txt"


def oracle_python() -> Path | None:
    """The Python that runs the official code (see the module doc); None if there is none."""
    import importlib.util

    env = os.environ.get(ORACLE_ENV)
    if env:
        return Path(env)
    own = Path(sys.prefix) / "oracle" / "bin" / "python"
    if own.exists():
        return own
    if importlib.util.find_spec("tensorflow") is not None:
        return Path(sys.executable)
    return None


def _check_backend(config: str) -> tuple[Path, dict[str, str]]:
    """(oracle Python, worker environment); BackendUnavailable saying how to install what
    is missing."""
    env = dict(os.environ)
    env.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    python = oracle_python()
    if python is None or not python.exists():
        where = f"{ORACLE_ENV}={python}" if python is not None else f"{sys.prefix}/oracle"
        raise BackendUnavailable(
            f"official metrics need TensorFlow in the oracle environment ({where} is "
            "missing): run ./setup.sh, or make a venv with pip install -r "
            f"{_REQUIREMENTS} and pip install --no-deps waymo-open-dataset-tf-2-12-0==1.6.7, "
            f"and set {ORACLE_ENV} to its python")
    if config == "2024":
        target = wod_164_dir()
        if not (target / "waymo_open_dataset" / "wdl_limited").is_dir():
            raise BackendUnavailable(
                f"config '2024' needs the pip 1.6.4 side install at {target}: "
                + _INSTALL_164.format(python=sys.executable, target=target))
        env["PYTHONPATH"] = os.pathsep.join(
            [str(target)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    # A missing 1.6.7 package in the oracle is reported by the worker (exit code 3).
    return python, env


def _as_protos(scenario, rollouts):
    from mps_opt.data.womd import scenario_to_proto
    from mps_opt.rollouts import rollouts_to_proto

    scenario_proto = scenario if hasattr(scenario, "SerializeToString") else scenario_to_proto(scenario)
    rollouts_proto = rollouts if hasattr(rollouts, "SerializeToString") else rollouts_to_proto(rollouts)
    return scenario_proto, rollouts_proto


def _validate(scenario, rollouts) -> None:
    """Our own spec check first: a clear one-line error instead of minutes of TensorFlow."""
    from mps_opt.data.womd import scenario_from_proto
    from mps_opt.rollouts import rollouts_from_proto, validate_rollouts

    s = scenario_from_proto(scenario) if hasattr(scenario, "SerializeToString") else scenario
    r = rollouts_from_proto(rollouts) if hasattr(rollouts, "SerializeToString") else rollouts
    validate_rollouts(r, s)


def evaluate_official(scenario, rollouts, config: OfficialConfig = "2024",
                      *, timeout_s: float | None = 1800.0) -> dict[str, float]:
    """Official ``SimAgentMetrics`` of one scenario's rollouts.

    scenario: a :class:`mps_opt.data.Scenario` or a ``scenario_pb2.Scenario`` (pass the
    proto when you have it: the container drops lane boundaries, which the metrics do not
    use, but the proto is then exactly what the official code sees). rollouts: a
    :class:`mps_opt.rollouts.Rollouts` or a ``ScenarioRollouts`` proto.

    Returns the proto's field names (``metametric``, ``linear_speed_likelihood``, ...,
    as in the reference JSON files the official package produced) plus ``_package`` (version that scored it, as a
    string) and ``_seconds`` (wall time of the official call).
    """
    if config not in _CONFIG_FILES:
        raise BackendUnavailable(f"unknown official config {config!r}; choose one of {CONFIGS}")
    python, env = _check_backend(config)
    _validate(scenario, rollouts)
    scenario_proto, rollouts_proto = _as_protos(scenario, rollouts)
    with tempfile.TemporaryDirectory(prefix="mps_opt_official_") as tmp:
        s_path, r_path = Path(tmp) / "scenario.binproto", Path(tmp) / "rollouts.binproto"
        s_path.write_bytes(scenario_proto.SerializeToString())
        r_path.write_bytes(rollouts_proto.SerializeToString())
        try:
            proc = subprocess.run(
                [str(python), str(_WORKER), _CONFIG_FILES[config], str(s_path), str(r_path)],
                env=env, cwd=tmp, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise OfficialMetricsFailed(f"official metrics ({config}) took over {timeout_s} s") from None
    lines = proc.stdout.strip().splitlines()
    for line in reversed(lines):
        if line.startswith("MPS_OPT_RESULT "):
            out = json.loads(line.removeprefix("MPS_OPT_RESULT "))
            return {k: (v if k == "_package" else float(v)) for k, v in out.items()}
        if line.startswith("MPS_OPT_ERROR "):
            err = json.loads(line.removeprefix("MPS_OPT_ERROR "))
            kind = {3: BackendUnavailable, 4: RolloutsError}.get(err["code"], OfficialMetricsFailed)
            raise kind(f"official metrics ({config}): {err['message']}")
    tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    raise OfficialMetricsFailed(
        f"official metrics ({config}) worker exited {proc.returncode}: {tail}")

"""The run configuration of the closed-loop simulator.

A run config has five sections::

    sim:          rollouts, candidates, horizon, replan_every, seed, ego_policy, ...
    proposal:     name (built-in or ``package.module:Class``) and its options
    formulation:  a formulation preset (``formulations/<name>.yaml``), fully resolved
    solver:       a solver preset (``solvers/<name>.yaml``), fully resolved
    submission:   challenge metadata, used only with ``--submission``

``resolve_run_config`` merges, in this order: defaults, a config file (e.g. the
``config.yaml`` a previous run wrote), the CLI options, and dotted ``--set`` overrides
(``sim.seed=3``, ``formulation.weights.collision=2``, ``proposal.options.noise=0.1``).
Every problem is a :class:`ConfigError` naming the file (or ``--set``) and the key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from mps_opt.errors import BackendUnavailable, ConfigError

SECTIONS = ("sim", "proposal", "formulation", "solver", "submission")


class _Strict(BaseModel):
    # strict: ``sim.rollouts=true`` or ``rollouts: "3"`` is an error, not 1 or 3
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class SimConfig(_Strict):
    """Closed-loop settings.

    rollouts: K joint rollouts per scenario (32 for the challenge).
    candidates: J joint samples drawn from the proposal model at every replan.
    horizon: F planned steps per MPS call (the proposal and factor-graph horizon).
    steps: simulated future steps (80 for the challenge).
    replan_every: R steps executed from each plan (10 = the paper and the challenge's
      1 Hz limit; 1 = pure MPC).
    rollout_group: rollouts planned together in one batched call and drawing from one
      random stream; the unit of distribution. Results depend on it (not on the
      executor or the number of workers). 0 means all rollouts in one group.
    seed: base seed; each scenario's streams are derived from (seed, scenario id).
    ego_policy: how the SDC is driven. ``joint``: as one of the agents of the joint
      MPS plan. ``mps``: its own MPS call (separate proposals, refinement and draw), the
      challenge's factorization of SDC and world policies. ``log_replay``: the logged
      future. ``constant_velocity``: its velocity at each replan.

    The heading rule of executed states (held below a speed) is the formulation's
    ``field.min_speed``, the same one its factors use.
    """

    rollouts: int = Field(32, ge=1)
    candidates: int = Field(60, ge=1)
    horizon: int = Field(80, ge=1)
    steps: int = Field(80, ge=1)
    replan_every: int = Field(10, ge=1, le=10)
    rollout_group: int = Field(0, ge=0)
    seed: int = 0
    ego_policy: Literal["joint", "mps", "log_replay", "constant_velocity"] = "joint"

    @model_validator(mode="before")
    @classmethod
    def _moved_keys(cls, data: Any) -> Any:
        if isinstance(data, dict) and "min_speed" in data:
            raise ValueError("min_speed is set once, as formulation.field.min_speed (the "
                             "heading rule of the factors and of the executed states)")
        return data

    @model_validator(mode="after")
    def _plan_covers_execution(self):
        if self.horizon < self.replan_every:
            raise ValueError(f"horizon ({self.horizon}) must be at least replan_every "
                             f"({self.replan_every}): each plan executes replan_every steps")
        return self


# The default run: the paper's two_step inference over interaction-aware IDM proposals,
# better than two_step + lane_graph on the tuning split, the held-out split and the
# ScenarioNet scenes (RESULTS.md, "Interaction"); ``--proposal lane_graph`` is the paper's
# own setting, ``--formulation factorized`` the per-agent selection.
DEFAULT_FORMULATION = "two_step"
DEFAULT_PROPOSAL = "idm"


class ProposalConfig(_Strict):
    name: str = DEFAULT_PROPOSAL
    options: dict[str, Any] = Field(default_factory=dict)


def _default_submission() -> dict[str, Any]:
    return {
        "account_name": "unset@example.org",
        "unique_method_name": "mps-opt",
        "authors": ["unset"],
        "affiliation": "unset",
        "description": "Model Predictive Simulation with mps-opt",
        "method_link": "https://example.org/mps-opt",
        "uses_lidar_data": False,
        "uses_camera_data": False,
        "uses_public_model_pretraining": False,
        "public_model_names": [],
        "num_model_parameters": "0",
        "acknowledge_complies_with_closed_loop_requirement": True,
    }


class RunConfig(_Strict):
    """The resolved config of one run (what ``config.yaml`` holds)."""

    sim: SimConfig = SimConfig()
    proposal: ProposalConfig = ProposalConfig()
    formulation: dict[str, Any]
    solver: dict[str, Any]
    submission: dict[str, Any] = Field(default_factory=_default_submission)

    def formulation_config(self):
        from mps_opt.presets import validate_config

        return validate_config("formulation", dict(self.formulation), "formulation")

    def solver_config(self):
        from mps_opt.presets import validate_config

        return validate_config("solver", dict(self.solver), "solver")

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


def _parse_value(text: Any) -> Any:
    if not isinstance(text, str):
        return text
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def _set_dotted(data: dict, key: str, value: Any, where: str) -> None:
    parts = key.split(".")
    if parts[0] not in SECTIONS:
        raise ConfigError(f"{where}: key {key!r}: unknown section {parts[0]!r}; keys start "
                          f"with one of {', '.join(SECTIONS)} (e.g. sim.seed=1)")
    node = data
    for i, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{where}: key {key!r}: {'.'.join(parts[:i + 1])!r} is not a mapping")
        node = child
    node[parts[-1]] = value


def _read_yaml(path: Path) -> dict:
    from mps_opt.presets import read_yaml_file

    data = read_yaml_file(path, "config file")
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping with sections {', '.join(SECTIONS)}")
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{path}: unknown key {unknown[0]!r}; known sections: {', '.join(SECTIONS)}")
    return data


def _validate_section(model: type[BaseModel], data: Any, where: str, section: str):
    try:
        return model.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        key = ".".join([section] + [str(x) for x in err["loc"]])
        msg = err["msg"].removeprefix("Value error, ")
        raise ConfigError(f"{where}: key {key!r}: {msg}") from None


def resolve_run_config(
    *,
    config_file: str | Path | None = None,
    formulation: str | None = None,
    solver: str | None = None,
    proposal: str | None = None,
    sim: dict[str, Any] | None = None,
    overrides: dict[str, Any] | None = None,
    base: dict[str, Any] | None = None,
) -> RunConfig:
    """Merge defaults, ``base`` (a dict like config.yaml, e.g. a sweep cell), a config
    file, CLI options and ``--set`` overrides into a validated :class:`RunConfig`.

    ``formulation`` / ``solver`` name presets (or YAML paths); naming another formulation
    than the file's replaces the file's formulation section; its solver then defaults to
    the new formulation's ``solver:`` unless given.
    """
    from mps_opt.presets import load_preset, validate_config

    where = str(config_file) if config_file else "config"
    data: dict[str, Any] = {}
    for src in (base or {}), (_read_yaml(Path(config_file)) if config_file else {}):
        for section, value in src.items():
            if section not in SECTIONS:
                raise ConfigError(f"{where}: unknown key {section!r}; known sections: "
                                  f"{', '.join(SECTIONS)}")
            data[section] = dict(value) if isinstance(value, dict) else value

    sim_data = dict(data.get("sim") or {})
    sim_data.update({k: v for k, v in (sim or {}).items() if v is not None})
    data["sim"] = sim_data
    if proposal is not None:
        data["proposal"] = {"name": proposal, **({} if (data.get("proposal") or {}).get("name") != proposal
                                                 else {"options": data["proposal"].get("options", {})})}

    # --set overrides, split by section; formulation/solver overrides go through presets.
    f_over: dict[str, Any] = {}
    s_over: dict[str, Any] = {}
    rest: dict[str, Any] = {}
    for key, value in (overrides or {}).items():
        value = _parse_value(value)
        section, _, sub = key.partition(".")
        if section == "formulation" and sub:
            f_over[sub] = value
        elif section == "solver" and sub:
            s_over[sub] = value
        else:
            _set_dotted(rest, key, value, "--set")
    for section, value in rest.items():
        cur = data.setdefault(section, {})
        if not isinstance(cur, dict) or not isinstance(value, dict):
            data[section] = value
            continue
        _deep_merge(cur, value)

    # Formulation: a preset by name, or the file's resolved section.
    form_data = data.get("formulation")
    if formulation is not None and (not form_data or form_data.get("name") != formulation):
        fconf = load_preset("formulation", formulation, f_over)
        form_changed = True
    elif form_data:
        merged = dict(form_data)
        for k, v in f_over.items():
            _set_nested(merged, k, v)
        fconf = validate_config("formulation", merged, f"{where} (formulation)")
        form_changed = False
    else:
        fconf = load_preset("formulation", DEFAULT_FORMULATION, f_over)
        form_changed = True

    solver_data = data.get("solver")
    if solver is not None and (not solver_data or solver_data.get("name") != solver):
        sconf = load_preset("solver", solver, s_over)
    elif solver_data and not (form_changed and solver is None and
                              solver_data.get("name") != fconf.solver):
        merged = dict(solver_data)
        for k, v in s_over.items():
            _set_nested(merged, k, v)
        sconf = validate_config("solver", merged, f"{where} (solver)")
    else:
        sconf = load_preset("solver", fconf.solver, s_over)

    # config.yaml files written before min_speed had one home hold sim.min_speed
    sim_data = dict(data.get("sim") or {})
    if "min_speed" in sim_data:
        legacy = sim_data.pop("min_speed")
        if legacy != fconf.field.min_speed:
            raise ConfigError(f"{where}: key 'sim.min_speed': set it as "
                              f"formulation.field.min_speed (now {fconf.field.min_speed}), "
                              f"the one heading rule of factors and executed states")
    proposal_config = _validate_section(ProposalConfig, data.get("proposal") or {}, where,
                                        "proposal")
    from mps_opt.proposals.registry import check_options

    try:
        check_options(proposal_config.name, proposal_config.options)
    except (ConfigError, BackendUnavailable) as e:
        raise ConfigError(f"{where}: key 'proposal': {e}") from None
    return RunConfig(
        sim=_validate_section(SimConfig, sim_data, where, "sim"),
        proposal=proposal_config,
        formulation=fconf.model_dump(mode="json"),
        solver=sconf.model_dump(mode="json"),
        submission=_validate_submission(data.get("submission"), where),
    )


def _validate_submission(value: Any, where: str) -> dict[str, Any]:
    merged = _default_submission()
    if value:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: key 'submission': expected a mapping")
        unknown = sorted(set(value) - set(merged))
        if unknown:
            raise ConfigError(f"{where}: key 'submission.{unknown[0]}': unknown; known: "
                              f"{', '.join(merged)}")
        merged.update(value)
    return merged


def _set_nested(data: dict, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = data
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"--set: key {dotted!r}: {p!r} is not a mapping")
    node[parts[-1]] = value


def _deep_merge(dst: dict, src: dict) -> None:
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict):
            _deep_merge(dst[k], v)
        else:
            dst[k] = v

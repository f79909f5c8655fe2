"""One entry point for scenario files: TFRecords of Scenario protos, GPUDrive/Nocturne
JSON or ScenarioNet pickles, single files or directories (a ScenarioNet database folder
expands to the scenes its summary lists)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

from mps_opt.data.types import Scenario
from mps_opt.errors import InputError

BUNDLED_SCENARIO = Path(__file__).resolve().parents[1] / "assets" / "637f20cafde22ff8.tfrecord"

_TFRECORD_SUFFIXES = (".tfrecord", ".tfrecords")


def _is_json(path: Path) -> bool:
    return path.suffix.lower() == ".json"


def _is_pickle(path: Path) -> bool:
    return path.suffix.lower() == ".pkl"


def _is_tfrecord(path: Path) -> bool:
    if _is_json(path) or _is_pickle(path):  # ScenarioNet names hold ".tfrecord-" too
        return False
    name = path.name.lower()
    return name.endswith(_TFRECORD_SUFFIXES) or ".tfrecord-" in name or "tfrecord" in path.suffix


def scenario_files(paths) -> list[Path]:
    """Expand files and directories into the scenario files they hold (sorted)."""
    out: list[Path] = []
    for p in [Path(p) for p in ([paths] if isinstance(paths, (str, os.PathLike)) else paths)]:
        from mps_opt.data import scenarionet

        if scenarionet.is_database(p):
            out.extend(scenarionet.database_files(p))
        elif p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and (
                _is_json(q) or _is_tfrecord(q)
                or (_is_pickle(q) and q.name not in scenarionet.DATABASE_FILES)))
            if not found:
                raise InputError(p, "directory holds no .tfrecord, .json or .pkl scenario files")
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise InputError(p, "no such file")
    return out


def iter_scenarios(path: str | os.PathLike) -> Iterator[Scenario]:
    """Yield every scenario of one file (a TFRecord may hold many; a JSON or a scene
    pickle holds one)."""
    path = Path(path)
    if _is_json(path):
        from mps_opt.data.gpudrive_json import load_json_scenario

        yield load_json_scenario(path)
    elif _is_pickle(path):
        from mps_opt.data.scenarionet import iter_scenarionet

        yield from iter_scenarionet(path)
    else:
        from mps_opt.data.womd import iter_tfrecord_scenarios

        yield from iter_tfrecord_scenarios(path)


def load_scenario(path: str | os.PathLike | None = None, index: int = 0) -> Scenario:
    """Load one scenario (the ``index``-th record of a TFRecord); the bundled one if None."""
    path = BUNDLED_SCENARIO if path is None else Path(path)
    if _is_tfrecord(path) and not _is_json(path):  # seek to the record, decode it alone
        from mps_opt.data.womd import load_tfrecord_scenario

        return load_tfrecord_scenario(path, index)
    for k, scenario in enumerate(iter_scenarios(path)):
        if k == index:
            return scenario
    raise InputError(path, f"has no scenario at record {index}")

"""GPUDrive/Nocturne JSON scenarios and ScenarioNet pickles -> WOMD ``Scenario`` protos
in a TFRecord, so the official tools (protos, metrics) can read and score them."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

from mps_opt.data.loading import iter_scenarios
from mps_opt.data.womd import scenario_to_proto, write_tfrecord_scenarios
from mps_opt.errors import InputError


def json_to_protos(json_paths: Iterable[str | os.PathLike]) -> list:
    """``scenario_pb2.Scenario`` protos of the given JSON or ScenarioNet files, in order."""
    return [scenario_to_proto(s) for p in json_paths for s in iter_scenarios(p)]


def json_to_tfrecord(json_paths: Iterable[str | os.PathLike] | str | os.PathLike,
                     out_path: str | os.PathLike) -> int:
    """Convert one or more JSON scenarios or ScenarioNet pickles into one TFRecord; return the records written.

    The file is written atomically, and only after every input was read, so a bad input
    (an :class:`InputError` naming it) leaves no partial output.
    """
    if isinstance(json_paths, (str, os.PathLike)):
        json_paths = [json_paths]
    paths = [Path(p) for p in json_paths]
    if not paths:
        raise InputError(out_path, "no JSON scenarios to convert")
    protos = json_to_protos(paths)
    ids = [p.scenario_id for p in protos]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise InputError(out_path, f"scenario ids repeat across the inputs: {dup[:5]}")
    return write_tfrecord_scenarios(out_path, protos)

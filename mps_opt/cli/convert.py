"""``mps-opt convert PATH... --out FILE.tfrecord``: GPUDrive/Nocturne JSON or ScenarioNet
pickles -> Scenario TFRecord."""

from __future__ import annotations

from pathlib import Path


def _run(args) -> int:
    from mps_opt.data.convert import json_to_tfrecord
    from mps_opt.data.loading import _is_json, _is_pickle, scenario_files

    paths = [p for p in scenario_files(args.paths) if _is_json(p) or _is_pickle(p)]
    n = json_to_tfrecord(paths, args.out)
    print(f"wrote {n} scenario{'s' * (n != 1)} to {args.out}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("convert", help="convert GPUDrive/Nocturne JSON scenarios or "
                                              "ScenarioNet pickles to a Scenario-proto TFRecord")
    p.add_argument("paths", nargs="+", type=Path,
                   help="JSON or .pkl files, directories or ScenarioNet databases")
    p.add_argument("--out", type=Path, required=True, help="output .tfrecord")
    p.set_defaults(func=_run)

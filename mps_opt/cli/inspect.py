"""``mps-opt inspect PATH... [--json]``: what a scenario file holds (one line / JSON
object per scenario)."""

from __future__ import annotations

import json
from pathlib import Path


def summary(scenario) -> dict:
    from mps_opt.data.agents import eval_agent_ids, sim_agent_indices

    return {
        "scenario_id": scenario.scenario_id,
        "num_tracks": int(scenario.tracks.num_tracks),
        "num_sim_agents": int(len(sim_agent_indices(scenario))),
        "num_eval_agents": int(len(eval_agent_ids(scenario))),
        "sdc_id": int(scenario.sdc_id),
        "num_steps": int(scenario.num_steps),
        "map_features": scenario.road_map.counts(),
        "source": scenario.source,
    }


def _run(args) -> int:
    from mps_opt.data.loading import iter_scenarios, scenario_files

    for path in scenario_files(args.paths):
        for scenario in iter_scenarios(path):
            s = summary(scenario)
            if args.json:
                print(json.dumps(s))
            else:
                feats = ", ".join(f"{k} {v}" for k, v in s["map_features"].items())
                print(f"{s['scenario_id']}: {s['num_tracks']} tracks, {s['num_sim_agents']} sim "
                      f"agents, {s['num_eval_agents']} eval agents, SDC {s['sdc_id']}, "
                      f"{s['num_steps']} steps; map: {feats}  [{path}]")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("inspect", help="summarize scenario files (.tfrecord / .json)")
    p.add_argument("paths", nargs="+", type=Path, metavar="PATH", help="files or directories")
    p.add_argument("--json", action="store_true", help="one JSON object per scenario")
    p.set_defaults(func=_run)

"""A synthetic scene with more sim agents than any real scene here (for benchmarks of time
and memory, not for realism): the 84-agent ee519cf571686d19 of the shared scenario set
with copies of its sim agents added, each shifted sideways by ``shift`` metres
(perpendicular to its heading at the current step, the same offset at every step), until
the scene holds ``agents`` sim agents.

    .venv/bin/python tests/sim/make_crowded_scene.py OUT.tfrecord [agents] [shift]

then, e.g., ``/usr/bin/time -v .venv/bin/mps-opt simulate OUT.tfrecord --out runs/crowded
--no-resume``. The shared set is found as by the tests ($MPS_OPT_SHARED or ../shared).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

import numpy as np

from mps_opt.data.loading import load_scenario
from mps_opt.data.types import Tracks
from mps_opt.data.womd import write_tfrecord_scenarios

REPO = Path(__file__).resolve().parents[2]


def crowded(scenario, agents: int, shift: float):
    """``scenario`` with copies of its sim agents (valid at the current step) added until
    it holds ``agents`` of them; copy c of agent i is shifted by ``shift * (1 + c // n)``
    to its left (n: the original count), so no two copies coincide."""
    tr = scenario.tracks
    cur = scenario.current_time_index
    sim = np.flatnonzero(tr.valid[:, cur])
    extra = agents - len(sim)
    if extra <= 0:
        return scenario
    src = sim[np.arange(extra) % len(sim)]
    dist = shift * (1 + np.arange(extra) // len(sim))
    h = tr.heading[src, cur]
    dx, dy = -np.sin(h) * dist, np.cos(h) * dist
    fields = {}
    for f in Tracks.STATE_FIELDS:
        a = np.asarray(getattr(tr, f))
        add = a[src].copy()
        if f == "x":
            add += dx[:, None]
        elif f == "y":
            add += dy[:, None]
        fields[f] = np.concatenate([a, add])
    ids = np.asarray(tr.object_id)
    fields["valid"] = np.concatenate([tr.valid, tr.valid[src]])
    fields["object_id"] = np.concatenate([ids, ids.max() + 1 + np.arange(extra)])
    fields["object_type"] = np.concatenate([tr.object_type, tr.object_type[src]])
    return dataclasses.replace(scenario, tracks=Tracks(**fields),
                               scenario_id=f"{scenario.scenario_id}x{agents}")


def main(out: str, agents: int = 128, shift: float = 4.0) -> None:
    shared = Path(os.environ.get("MPS_OPT_SHARED", REPO.parent / "shared"))
    path = shared / "data" / "womd" / "tfrecord" / "ee519cf571686d19.tfrecord"
    scenario = crowded(load_scenario(str(path)), agents, shift)
    write_tfrecord_scenarios(out, [scenario])
    n = int(scenario.tracks.valid[:, scenario.current_time_index].sum())
    print(f"{out}: {scenario.scenario_id}, {n} sim agents")


if __name__ == "__main__":
    a = sys.argv[1:]
    main(a[0], int(a[1]) if len(a) > 1 else 128, float(a[2]) if len(a) > 2 else 4.0)

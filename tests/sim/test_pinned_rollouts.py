"""Pinning test: the rollouts of every formulation on a real scene are exactly those the
code gave when the file ``tests/data/pinned_rollouts.npz`` was written.

It pins behaviour across refactors (moving code between modules, injecting backends,
sharing one definition of an energy): a change that alters any formulation's rollouts
fails here. A change that is *meant* to alter them regenerates the file, says so in its
commit message, and shows the new numbers::

    .venv/bin/python tests/sim/test_pinned_rollouts.py --write

Settings are small so the whole file runs in well under a minute: the real 26-agent
scene ``gpudrive_tfrecord-00031-of-01000_45`` (WOMD), 2 rollouts, 20 steps (2 replans),
J = 6 candidates (idm, lane_graph, constant_velocity), horizon 20.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1] / "data"
SCENE = DATA / "gpudrive_tfrecord-00031-of-01000_45.json"
PINNED = DATA / "pinned_rollouts.npz"

# (formulation preset, solver preset or None for the preset's own, proposal model)
CELLS = [("no_refinement", None, "idm"), ("two_step", "closed_form", "idm"),
         ("two_step", "gauss_newton", "idm"), ("two_step", "closed_form", "lane_graph"),
         ("two_step", "closed_form", "constant_velocity"), ("factorized", None, "idm"),
         ("constrained_qp", "clarabel", "idm"), ("constrained_qp", "batched_ipm", "idm"),
         ("scp", None, "idm"), ("nlp", None, "idm")]
SIM = {"rollouts": 2, "candidates": 6, "horizon": 20, "steps": 20, "replan_every": 10,
       "seed": 7}


def run_cell(formulation: str, solver: str | None, proposal: str) -> np.ndarray:
    """[K, N, T, 3] x, y, heading of the cell's rollouts."""
    from mps_opt.data import load_scenario
    from mps_opt.sim.config import resolve_run_config
    from mps_opt.sim.loop import Simulator

    config = resolve_run_config(formulation=formulation, solver=solver, proposal=proposal,
                                sim=SIM)
    rollouts, stats = Simulator(config).run(load_scenario(SCENE))
    assert not stats.errors, stats.errors
    return np.stack([rollouts.x, rollouts.y, rollouts.heading], -1)


def key(formulation: str, solver: str | None, proposal: str) -> str:
    return f"{formulation}+{solver or 'preset'}+{proposal}"


@pytest.mark.parametrize("formulation,solver,proposal", CELLS, ids=[key(*c) for c in CELLS])
def test_rollouts_are_pinned(formulation, solver, proposal):
    pinned = np.load(PINNED)
    got = run_cell(formulation, solver, proposal)
    want = pinned[key(formulation, solver, proposal)]
    assert got.shape == want.shape
    # Same code on the same machine gives the same bits. Another processor does not: on
    # an AMD EPYC (AVX2) the file written on an Intel Xeon differed by up to 1.9e-6 m
    # (gauss_newton, a few of 1800 values at |x| ~ 2650 m: reassociated sums amplified by
    # an iterative solver's stopping test over 20 closed-loop steps). 1e-5 m absorbs that
    # and still fails on any behavioural change seen so far (the smallest, scp's
    # component QPs of a new pattern warm-started with the duals of their rows, moved the
    # rollouts by 1.4e-5 m; OSQP warm starts in scp before it by 7.2e-4 m).
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)


if __name__ == "__main__":
    if "--write" not in sys.argv:
        sys.exit("usage: test_pinned_rollouts.py --write  (regenerates " f"{PINNED.name})")
    out = {key(*c): run_cell(*c) for c in CELLS}
    np.savez_compressed(PINNED, **out)
    for k, v in out.items():
        print(f"{k:32s} {v.shape} mean |xy| {np.abs(v[..., :2]).mean():.4f}")

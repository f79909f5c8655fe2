"""Benchmark of the core-opt backends and joint formulations (a script, not a test).

    .venv/bin/python tests/formulations/bench_core_opt.py smoothing   # N=50, J=60, F=80
    .venv/bin/python tests/formulations/bench_core_opt.py scp [K]      # real 50-agent scene
    .venv/bin/python tests/formulations/bench_core_opt.py nlp [K]
    .venv/bin/python tests/formulations/bench_core_opt.py constrained [K] [solver[:families] ...]
        # constrained_qp, J=60: one refine() per setting (default: clarabel without
        # family screening = the original path, clarabel, batched_ipm); for K <= 4 also
        # the agreement of every trajectory's states with the first setting

Anchors: the lane_graph proposal on the bundled real scenario (50 sim agents).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from mps_opt.data.agents import sim_agent_indices
from mps_opt.data.loading import load_scenario
from mps_opt.kinematics import heading_from_velocity
from mps_opt.factors.graph import prepare
from mps_opt.formulations._boxes import count_overlaps
from mps_opt.problems import SmoothingProblem
from mps_opt.proposals.lane_graph import LaneGraphProposal
from mps_opt.scene import initial_history
from mps_opt.solvers.registry import get_backend
from mps_opt.build import build_formulation


def scene(K: int, J: int, F: int = 80, seed: int = 0):
    sc = load_scenario()
    hist = initial_history(sc, sim_agent_indices(sc), K)
    props = LaneGraphProposal().propose(hist, F, J, np.random.default_rng(seed))
    return sc, hist, props


def smoothed_scene(K: int, J: int, F: int = 80):
    """(history, proposals, batch, states [K, J, N, F, 4]): the real scene's lane_graph
    candidates and their float64 closed-form smoothing (constrained_qp's unconstrained
    optimum)."""
    from mps_opt.formulations.constrained_qp import ConstrainedQPConfig

    sc, hist, props = scene(K, J, F)
    batch = prepare(hist, props, 0.1)
    Kk, Jj, N, _ = batch.shape
    smooth = get_backend("closed_form", dtype="float64").solve(SmoothingProblem(
        anchors=batch.anchors, goals=batch.goals,
        current=np.broadcast_to(batch.current[:, None], (Kk, Jj, N, 4)),
        weights=ConstrainedQPConfig().weights.smoothing(0.1))).solution
    return hist, props, batch, np.asarray(smooth)


def smoothing():
    sc, hist, props = scene(1, 60)
    batch = prepare(hist, props, 0.1)
    K, J, N, F = batch.shape
    problem = SmoothingProblem(np.asarray(batch.anchors, np.float64), np.asarray(batch.goals, np.float64),
                               np.broadcast_to(batch.current[:, None], (K, J, N, 4)).copy())
    ref = get_backend("closed_form", dtype="float64").solve(problem).solution
    loc = np.abs(ref[..., :2] - problem.current[..., None, :2]).max()
    rows = []
    for name, opts in [("closed_form", {}), ("gauss_newton", {}), ("osqp", {}),
                       ("osqp", {"threads": 2}), ("clarabel", {"threads": 1}),
                       ("clarabel", {"threads": 2}), ("ipopt", {}),
                       ("cvxpy", {"solver": "CLARABEL"}), ("cvxpy", {"solver": "OSQP"})]:
        try:
            b = get_backend(name, **opts)
        except Exception as e:  # noqa: BLE001
            print(name, opts, "unavailable:", e)
            continue
        t = time.perf_counter()
        r = b.solve(problem)
        dt = time.perf_counter() - t
        dev = np.abs(np.asarray(r.solution, np.float64) - ref).max()
        rows.append((name, opts, dt, r.status.value, r.iterations, dev, dev / loc))
    print(f"smoothing N={N} J={J} F={F} ({N * J} trajectories), one process")
    print(f"{'backend':32s} {'seconds':>9s} {'status':>10s} {'iters':>6s} {'max dev (m)':>12s} {'rel dev':>9s}")
    for name, opts, dt, st, it, dev, rel in rows:
        label = name + (" " + ",".join(f"{k}={v}" for k, v in opts.items()) if opts else "")
        print(f"{label:32s} {dt:9.3f} {st:>10s} {it:6d} {dev:12.2e} {rel:9.1e}")


def joint(kind: str, K: int):
    from mps_opt.formulations.nlp import NLPConfig
    from mps_opt.formulations.scp import SCPConfig
    from mps_opt.formulations.two_step import TwoStepConfig

    sc, hist, props = scene(K, 16, seed=1)
    two = build_formulation(TwoStepConfig()).refine(hist, props, np.random.default_rng(0))
    form = build_formulation(SCPConfig()) if kind == "scp" else build_formulation(NLPConfig())
    t = time.perf_counter()
    out = form.refine(hist, props, np.random.default_rng(0))
    total = time.perf_counter() - t

    def overlaps(ref):
        n = []
        for k in range(K):
            tr = ref.trajectory[k]
            h = heading_from_velocity(tr[..., 2:], hist.current_heading[k], 0.5)
            n.append(count_overlaps(tr[..., :2], h, hist.length, hist.width))
        return n

    def fo_fc(ref):
        j = ref.chosen
        k = np.arange(K)
        return (ref.factor_energies["obstacle"][k, j] + ref.factor_energies["collision"][k, j])

    its = [i["iterations"] for i in out.info["candidates"]]
    secs = [i["seconds"] for i in out.info["candidates"]]
    print(f"{kind} on the real scene: N={hist.num_agents}, K={K} rollouts, J=16 lane_graph "
          f"candidates, F=80, M=1; total {total:.2f} s ({out.seconds})")
    print("per candidate: iterations", its, "mean", np.mean(its), "| seconds", np.round(secs, 2),
          "mean", round(float(np.mean(secs)), 2))
    print("statuses", out.status_counts, "fallbacks", out.fallbacks)
    print("overlapping (pair, step) boxes two_step", overlaps(two), "->", kind, overlaps(out))
    print("f_O + f_C of the chosen candidate two_step", np.round(fo_fc(two), 2), "->",
          np.round(fo_fc(out), 2))


def constrained(K: int, settings: list[str]):
    from mps_opt.formulations.constrained_qp import (ConstrainedQPConfig,
                                                     solve_constrained)
    from mps_opt.presets import load_preset

    hist, props, batch, smooth = smoothed_scene(K, 60)
    Kk, J, N, F = batch.shape
    print(f"constrained_qp on the real scene: N={N}, K={K}, J={J}, F={F} "
          f"({K * J * N} trajectories)")
    print(f"{'setting':28s} {'refine s':>9s} {'qp s':>8s} {'QPs':>6s} {'iters':>6s} "
          f"{'fallbacks':>9s} {'max rel dev':>12s} {'statuses'}")
    ref = None
    cur = np.broadcast_to(batch.current[:, None], (Kk, J, N, 4))
    for setting in settings:
        solver, _, fam = setting.partition(":")
        cfg = ConstrainedQPConfig(solver=solver, screen_families=fam != "nofamilies")
        form = build_formulation(cfg, load_preset("solver", solver))
        t = time.perf_counter()
        out = form.refine(hist, props, np.random.default_rng(0))
        total = time.perf_counter() - t
        nqp, its, fb = out.info["qp_trajectories"], out.iterations, out.fallbacks
        dev, counts = float("nan"), out.status_counts
        if K <= 4:  # agreement of every trajectory (a second solve: skipped for large K)
            states, counts, fb, its, nqp = solve_constrained(cfg, form.backend, batch, hist,
                                                             np.asarray(smooth))
            loc = states.copy()
            loc[..., :2] -= cur[..., None, :2]
            if ref is None:
                ref, scale = states, np.abs(loc).max((-1, -2))
            dev = (np.abs(states - ref).max((-1, -2)) / np.maximum(scale, 1e-9)).max()
        print(f"{setting:28s} {total:9.2f} {out.seconds['qp']:8.2f} {nqp:6d} {its:6d} "
              f"{fb:9d} {dev:12.2e} {dict(counts)}")


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "smoothing"
    K = int(sys.argv[2]) if len(sys.argv) > 2 else 4
    if what == "smoothing":
        smoothing()
    elif what == "constrained":
        constrained(K, sys.argv[3:] or ["clarabel:nofamilies", "clarabel", "batched_ipm"])
    else:
        joint(what, K)

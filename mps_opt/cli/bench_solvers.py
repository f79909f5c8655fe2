"""``mps-opt bench solvers``: wall time of the smoothing (refinement) stage of one MPS
call, J x N trajectories of F steps, for every available backend that solves the
smoothing least squares, against ``closed_form`` and an arithmetic lower bound.

Anchors come from the bundled real scenario: its sim agents (cycled, shifted 40 m per
copy, when N exceeds them) with constant-velocity lines under speed and heading noise per
candidate. Columns: seconds (median of ``--repeat`` solves), iterations, max_deviation
(largest |difference| of states from closed_form in float64, m or m/s),
ratio_to_closed_form (seconds / closed_form seconds). The ``lower_bound`` row is the
closed form's essential FLOPs ``2 * (2 J N) * (F + 2) * 2F`` divided by this machine's
measured float32 matmul rate. Slow backends are timed on a subset of trajectories and
scaled (``extrapolated``), so the table always finishes.
"""

from __future__ import annotations

import json
import time

import numpy as np


def cv_like_anchors(current: np.ndarray, heading: np.ndarray, J: int, F: int, dt: float,
                    rng: np.random.Generator, speed_noise: float = 1.0,
                    heading_noise: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity-like anchors [..., J, N, F, 2] and goals from current [..., N, 4]
    (speed and heading noise per candidate; the box heading when slow)."""
    cur = np.asarray(current, dtype=np.float64)
    spd = np.linalg.norm(cur[..., 2:], axis=-1)
    hd = np.where(spd > 0.2, np.arctan2(cur[..., 3], cur[..., 2]), heading)
    shape = cur.shape[:-2] + (J, cur.shape[-2])
    sp = np.maximum(spd[..., None, :] + speed_noise * rng.standard_normal(shape), 0.0)
    th = hd[..., None, :] + heading_noise * rng.standard_normal(shape)
    t = dt * np.arange(1, F + 1)
    d = np.stack([np.cos(th), np.sin(th)], -1) * sp[..., None]
    anchors = cur[..., None, :, None, :2] + d[..., None, :] * t[:, None]
    return anchors, anchors[..., -1, :].copy()


def smoothing_problem(num_agents: int, J: int, F: int, seed: int = 0, scenario=None):
    from mps_opt.data.agents import sim_agent_indices
    from mps_opt.data.loading import load_scenario
    from mps_opt.problems import SmoothingProblem

    s = scenario or load_scenario()
    idx = sim_agent_indices(s)
    now = s.current_time_index
    tr = s.tracks
    reps = int(np.ceil(num_agents / len(idx)))
    sel = np.tile(idx, reps)[:num_agents]
    shift = np.repeat(np.arange(reps), len(idx))[:num_agents] * 40.0
    cur = np.stack([tr.x[sel, now] + shift, tr.y[sel, now], tr.vx[sel, now], tr.vy[sel, now]], -1)
    rng = np.random.default_rng(seed)
    anchors, goals = cv_like_anchors(cur, tr.heading[sel, now], J, F, 0.1, rng)
    anchors = anchors + 0.3 * rng.standard_normal(anchors.shape)  # not exactly on a line
    return SmoothingProblem(anchors, goals, np.broadcast_to(cur, (J, num_agents, 4)).copy())


def matmul_rate(repeat: int = 5, n: int = 1024) -> float:
    """Measured float32 dense matmul rate (FLOP/s), best of ``repeat``."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n)).astype(np.float32)
    a @ a
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - t0)
    return 2.0 * n ** 3 / best


def _subset(problem, n: int):
    from mps_opt.problems import SmoothingProblem

    F = problem.horizon
    return SmoothingProblem(problem.anchors.reshape(-1, F, 2)[:n],
                            problem.goals.reshape(-1, 2)[:n],
                            problem.current.reshape(-1, 4)[:n], problem.weights)


def bench_rows(agents=(10, 50, 100), J: int = 60, F: int = 80, repeat: int = 5,
               backends: list[str] | None = None, budget: float = 20.0) -> list[dict]:
    from mps_opt.problems import ProblemClass
    from mps_opt.solvers.registry import backends_for, get_backend

    from mps_opt.solvers.registry import backend_class, check_supports

    names = backends or backends_for(ProblemClass.LEAST_SQUARES)
    for name in names:  # bad names are bad input: one line, exit 2
        backend_class(name)
        check_supports(name, ProblemClass.LEAST_SQUARES)
    if "closed_form" in names:
        names = ["closed_form"] + [n for n in names if n != "closed_form"]
    rate = matmul_rate()
    rows = []
    exact = get_backend("closed_form", dtype="float64")
    for N in agents:
        problem = smoothing_problem(N, J, F)
        B = J * N
        ref = exact.solve(problem).solution.reshape(B, F, 4)
        base_seconds = None
        for name in names:
            try:
                backend = get_backend(name)
            except Exception as e:  # noqa: BLE001 - a broken backend is a row, not a crash
                rows.append({"backend": name, "agents": N, "candidates": J, "horizon": F,
                             "error": str(e)})
                continue
            # probe on a small subset to decide whether the full batch fits the budget
            probe_n = min(B, 60)
            probe = np.inf
            for _ in range(2):  # the first call pays one-time set-up (maps, imports)
                t0 = time.perf_counter()
                backend.solve(_subset(problem, probe_n))
                probe = min(probe, time.perf_counter() - t0)
            predicted = probe * B / probe_n
            n = B if (predicted <= budget or name == "closed_form") else \
                max(probe_n, int(B * budget / predicted / repeat))
            sub = problem if n == B else _subset(problem, n)
            times, res = [], None
            reps = repeat if n == B else 1
            for _ in range(reps):
                t0 = time.perf_counter()
                res = backend.solve(sub)
                times.append(time.perf_counter() - t0)
            sec = float(np.median(times)) * (B / n)
            best = float(np.min(times)) * (B / n)
            sol = np.asarray(res.solution, dtype=np.float64).reshape(n, F, 4)
            dev = float(np.abs(sol - ref[:n]).max())
            if name == "closed_form":
                base_seconds = sec
            rows.append({
                "backend": name, "agents": N, "candidates": J, "horizon": F,
                "trajectories": B, "seconds": sec, "min_seconds": best,
                "iterations": int(res.iterations),
                "max_deviation": dev,
                "ratio_to_closed_form": sec / base_seconds if base_seconds else None,
                "status": res.status.value, "extrapolated": n < B,
                "timed_trajectories": n,
            })
        flops = 2.0 * (2 * B) * (F + 2) * (2 * F)
        lb = flops / rate
        rows.append({"backend": "lower_bound", "agents": N, "candidates": J, "horizon": F,
                     "trajectories": B, "seconds": lb, "iterations": 0, "max_deviation": 0.0,
                     "ratio_to_closed_form": lb / base_seconds if base_seconds else None,
                     "flops": flops, "matmul_flops_per_s": rate})
    return rows


def two_step_rows(K: int = 32, J: int = 60, F: int = 80, solvers=("closed_form",),
                  repeat: int = 2, threads: int = 2) -> list[dict]:
    """Wall time of ``two_step.refine`` (prepare + smooth + score + select) on the bundled
    scenario (all its sim agents) with constant-velocity-like anchors, per solver."""
    from mps_opt.data.agents import sim_agent_indices
    from mps_opt.data.loading import load_scenario
    from mps_opt.build import load_formulation
    from mps_opt.proposals.base import ProposalSet
    from mps_opt.scene import initial_history

    s = load_scenario()
    h = initial_history(s, sim_agent_indices(s), K)
    rng = np.random.default_rng(0)
    anchors, goals = cv_like_anchors(h.current_state, h.current_heading, J, F, 0.1, rng)
    N = h.num_agents
    props = ProposalSet(anchors, goals, np.zeros((K, J)), np.ones((K, J, N), bool))
    rows = []
    for solver in solvers:
        f = load_formulation("two_step", solver, overrides={"threads": threads})
        best = None
        for _ in range(repeat):
            t0 = time.perf_counter()
            c0 = time.process_time()
            r = f.refine(h, props, np.random.default_rng(1))
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            if best is None or wall < best[0]:
                best = (wall, cpu, dict(r.seconds), dict(f.scorer.seconds))
        rows.append({"formulation": "two_step", "backend": solver, "rollouts": K,
                     "candidates": J, "agents": N, "horizon": F, "seconds": best[0],
                     "cpu_seconds": best[1], "stages": best[2], "score_parts": best[3]})
    return rows


def _fmt(rows: list[dict]) -> str:
    head = f"{'backend':<20} {'N':>4} {'J':>3} {'F':>3} {'median':>10} {'min':>10} " \
           f"{'iters':>5} {'max_dev':>9} {'x closed':>8}  note"
    out = [head, "-" * len(head)]
    for r in rows:
        if "error" in r:
            out.append(f"{r['backend']:<20} {r['agents']:>4} {r['candidates']:>3} "
                       f"{r['horizon']:>3}  error: {r['error']}")
            continue
        ratio = r["ratio_to_closed_form"]
        note = "extrapolated from %d" % r["timed_trajectories"] if r.get("extrapolated") else ""
        if r["backend"] == "lower_bound":
            note = f"{r['flops'] / 1e6:.0f} MFLOP at {r['matmul_flops_per_s'] / 1e9:.0f} GFLOP/s"
        out.append(f"{r['backend']:<20} {r['agents']:>4} {r['candidates']:>3} {r['horizon']:>3} "
                   f"{r['seconds'] * 1e3:>8.2f}ms {r.get('min_seconds', r['seconds']) * 1e3:>8.2f}ms "
                   f"{r['iterations']:>5} {r['max_deviation']:>9.2e} "
                   f"{(f'{ratio:.2f}' if ratio is not None else '-'):>8}  {note}")
    return "\n".join(out)


def _run(args) -> int:
    if args.two_step:
        rows = two_step_rows(args.two_step, args.candidates, args.horizon,
                             args.backends or ["closed_form"], max(1, min(args.repeat, 3)))
        for r in rows:
            if args.json:
                print(json.dumps(r))
            else:
                st = ", ".join(f"{k} {v:.3f}s" for k, v in r["stages"].items())
                sp = ", ".join(f"{k} {v:.3f}s" for k, v in r["score_parts"].items())
                print(f"two_step/{r['backend']}: K={r['rollouts']} J={r['candidates']} "
                      f"N={r['agents']} F={r['horizon']}: {r['seconds']:.3f}s wall "
                      f"({r['cpu_seconds']:.3f}s cpu); {st}; score: {sp}")
        return 0
    rows = bench_rows(args.agents, args.candidates, args.horizon, args.repeat,
                      args.backends, args.budget)
    if args.json:
        for r in rows:
            print(json.dumps(r))
    else:
        print(_fmt(rows))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("solvers", help="smoothing-stage time per solver backend")
    p.add_argument("--json", action="store_true", help="one JSON object per row")
    p.add_argument("--agents", type=int, nargs="+", default=[10, 50, 100])
    p.add_argument("--candidates", type=int, default=60)
    p.add_argument("--horizon", type=int, default=80)
    p.add_argument("--repeat", type=int, default=5, help="solves per backend (median)")
    p.add_argument("--backends", nargs="+", default=None,
                   help="backend names (default: every available least-squares backend)")
    p.add_argument("--budget", type=float, default=20.0,
                   help="seconds per backend and size before timing a subset and scaling")
    p.add_argument("--two-step", type=int, default=0, metavar="K",
                   help="instead: time two_step.refine with K rollouts on the bundled "
                        "scenario (per --backends, default closed_form)")
    p.set_defaults(func=_run)

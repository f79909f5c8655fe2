"""Which agent pairs collide, and when: the events behind the collision metric.

An evaluated agent collides with another object at a step when their boxes with rounded
corners overlap (signed distance < 0), as the WOSAC collision indication counts it (see
:func:`mps_opt.metrics.interaction.distance_to_nearest_object`). For each rollout this
lists every (evaluated agent, other object) pair with the steps where they overlap, and
whether the same pair also overlaps in the logged future, so a person can tell a
simulated crash from one the data already has.
"""

from __future__ import annotations

import numpy as np

from mps_opt.data.types import Scenario
from mps_opt.metrics.features import scene_samples
from mps_opt.metrics.interaction import (CORNER_ROUNDING_FACTOR, COLLISION_DISTANCE_THRESHOLD,
                                         box_corners_2d, rect_signed_distance)
from mps_opt.rollouts import Rollouts


def _intervals(steps: np.ndarray) -> list[list[int]]:
    """Sorted step indices -> [[first, last], ...] runs of consecutive steps."""
    if len(steps) == 0:
        return []
    cut = np.flatnonzero(np.diff(steps) > 1)
    starts = np.r_[steps[0], steps[cut + 1]]
    ends = np.r_[steps[cut], steps[-1]]
    return [[int(a), int(b)] for a, b in zip(starts, ends)]


def overlapping_pairs(scenario: Scenario, rollouts: Rollouts):
    """(s, e, n, t) index arrays of every overlap in the future steps: sample s (0 = the
    log, k + 1 = rollout k), evaluated agent e (index into the eval agents), other sim
    agent n (index into the sim agents), future step t (0 = the step after the current)."""
    smp = scene_samples(scenario, rollouts)
    cur = smp.current
    x, y, h, valid = (a[:, :, cur + 1:] for a in (smp.x, smp.y, smp.heading, smp.valid))
    S, N, T = x.shape
    ev = smp.eval_index
    shrink = np.minimum(smp.length, smp.width) * CORNER_ROUNDING_FACTOR / 2.0
    hl, hw = smp.length / 2.0 - shrink, smp.width / 2.0 - shrink
    outer = np.hypot(hl, hw) + shrink
    found = []
    for s in range(S):  # per sample: [E, N, T] temporaries
        dx = x[s][None] - x[s, ev][:, None]
        dy = y[s][None] - y[s, ev][:, None]
        ok = valid[s][None] & valid[s, ev][:, None] & (ev[:, None] != np.arange(N))[..., None]
        near = ok & (np.hypot(dx, dy) < (outer[ev][:, None] + outer[None, :])[..., None])
        e, n, t = np.nonzero(near)
        if len(e) == 0:
            continue
        g = ev[e]
        ca = box_corners_2d(x[s, g, t], y[s, g, t], hl[g], hw[g], h[s, g, t])
        cb = box_corners_2d(x[s, n, t], y[s, n, t], hl[n], hw[n], h[s, n, t])
        d = rect_signed_distance(ca, cb) - shrink[g] - shrink[n]
        hit = d < COLLISION_DISTANCE_THRESHOLD
        found.append((np.full(hit.sum(), s), e[hit], n[hit], t[hit]))
    if not found:
        z = np.zeros(0, np.int64)
        return smp, (z, z, z, z)
    return smp, tuple(np.concatenate(p) for p in zip(*found))


def collision_report(scenario: Scenario, rollouts: Rollouts) -> dict:
    """JSON-ready report: per rollout the colliding pairs (object ids) with their step
    intervals (future steps, 0 = the first simulated step) and ``in_log``; the pairs of
    the log; and the fraction of rollouts in which each evaluated agent collides."""
    smp, (s, e, n, t) = overlapping_pairs(scenario, rollouts)
    ids = smp.object_id
    ev = smp.eval_index
    K = smp.num_rollouts
    log_pairs = {(int(a), int(b)) for a, b in zip(e[s == 0], n[s == 0])}

    def pairs_of(sample: int) -> list[dict]:
        m = s == sample
        out = []
        for a, b in sorted({(int(a), int(b)) for a, b in zip(e[m], n[m])}):
            steps = np.sort(t[m & (e == a) & (n == b)])
            out.append({"agent": int(ids[ev[a]]), "other": int(ids[b]),
                        "steps": _intervals(steps), "num_steps": int(len(steps)),
                        "in_log": (a, b) in log_pairs})
        return out

    per_rollout = [{"rollout": k, "pairs": pairs_of(k + 1)} for k in range(K)]
    hit = np.zeros((K, len(ev)), bool)
    sim = s > 0
    hit[s[sim] - 1, e[sim]] = True
    return {
        "scenario_id": scenario.scenario_id,
        "log": pairs_of(0),
        "rollouts": per_rollout,
        "collision_rate_per_agent": {str(int(ids[g])): round(float(hit[:, i].mean()), 4)
                                     for i, g in enumerate(ev)},
        "rollouts_with_new_collision": int(sum(
            any(not p["in_log"] for p in r["pairs"]) for r in per_rollout)),
    }

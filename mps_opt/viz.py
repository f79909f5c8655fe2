"""Matplotlib drawings of a scenario and of one simulated rollout (used by ``mps-opt render``).

World frame, meters, equal aspect. The view is fitted to the simulated agents (valid at the
current step) plus a margin, so a large map does not shrink the scene to a dot.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mps_opt.data.agents import sim_agent_indices
from mps_opt.data.types import Scenario

# Map style per feature group: (colour, line width, z-order).
_MAP_STYLE = {
    "lanes": ("#9aa5b1", 0.6, 1),
    "road_lines": ("#e0b000", 0.8, 2),
    "road_edges": ("#202020", 1.2, 3),
    "crosswalks": ("#5b8def", 0.8, 2),
    "speed_bumps": ("#c05bd8", 0.8, 2),
    "driveways": ("#7fb77e", 0.6, 1),
}
_TYPE_COLOURS = {1: "#1f77b4", 2: "#d62728", 3: "#2ca02c", 4: "#7f7f7f", 0: "#7f7f7f"}
_SDC_COLOUR = "#ff7f0e"


def _plt():
    import matplotlib

    matplotlib.use("Agg")  # files only; never needs a display
    import matplotlib.pyplot as plt

    return plt


def box_corners(x, y, heading, length, width) -> np.ndarray:
    """Corners [..., 4, 2] of boxes centred at (x, y) with yaw ``heading`` (rad)."""
    x, y, h, l, w = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64)
                                           for a in (x, y, heading, length, width)))
    local = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])  # [4, 2]
    dx = local[:, 0] * l[..., None]
    dy = local[:, 1] * w[..., None]
    c, s = np.cos(h)[..., None], np.sin(h)[..., None]
    return np.stack([x[..., None] + c * dx - s * dy, y[..., None] + s * dx + c * dy], axis=-1)


def draw_map(ax, scenario: Scenario) -> None:
    """Polylines by feature type, stop signs as octagon markers, signals at their stops."""
    from matplotlib.collections import LineCollection

    m = scenario.road_map
    for group, (colour, lw, z) in _MAP_STYLE.items():
        feats = getattr(m, group)
        segs = [f.points[:, :2] for f in feats if len(f.points) >= 2]
        if group in ("crosswalks", "speed_bumps", "driveways"):  # closed polygons
            segs = [np.vstack([s, s[:1]]) for s in segs]
        if segs:
            ax.add_collection(LineCollection(segs, colors=colour, linewidths=lw, zorder=z,
                                             label=group.replace("_", " ")))
    if m.stop_signs:
        p = np.array([s.position[:2] for s in m.stop_signs])
        ax.scatter(p[:, 0], p[:, 1], marker="8", s=45, c="#b00000", edgecolors="w",
                   linewidths=0.8, zorder=4, label="stop signs")
    tl = scenario.traffic_lights
    t = min(scenario.current_time_index, tl.valid.shape[0] - 1)
    if tl.valid.shape[1] and tl.valid[t].any():
        colour = {1: "r", 2: "y", 3: "g", 4: "r", 5: "y", 6: "g", 7: "r", 8: "y"}
        k = np.flatnonzero(tl.valid[t])
        ax.scatter(tl.stop_point[t, k, 0], tl.stop_point[t, k, 1], s=18, zorder=4,
                   c=[colour.get(int(s), "k") for s in tl.state[t, k]], edgecolors="k",
                   linewidths=0.4, marker="s", label="signals (now; black unknown)")


def draw_boxes(ax, corners: np.ndarray, colours, alpha: float = 0.85, zorder: int = 6):
    """Filled boxes from corners [N, 4, 2]; returns the PolyCollection (for animation)."""
    from matplotlib.collections import PolyCollection

    coll = PolyCollection(list(corners), facecolors=colours, edgecolors="k", linewidths=0.5,
                          alpha=alpha, zorder=zorder)
    ax.add_collection(coll)
    return coll


def _view(ax, xy: np.ndarray, margin: float = 15.0) -> None:
    if len(xy) == 0:
        ax.autoscale()
        return
    lo, hi = xy.min(axis=0) - margin, xy.max(axis=0) + margin
    span = max(hi - lo) / 2
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - span, mid[0] + span)
    ax.set_ylim(mid[1] - span, mid[1] + span)


def _agent_colours(scenario: Scenario, idx: np.ndarray) -> list[str]:
    types = scenario.tracks.object_type[idx]
    cols = [_TYPE_COLOURS.get(int(t), "#7f7f7f") for t in types]
    return [(_SDC_COLOUR if i == scenario.sdc_index else c) for i, c in zip(idx, cols)]


def render_scenario(scenario: Scenario, out: str | os.PathLike, *, dpi: int = 150) -> Path:
    """PNG of the map, every track's box at the current step (sim agents) and its logged
    history (steps 0..current) as a trail, coloured by type (SDC orange)."""
    plt = _plt()
    tr, t0 = scenario.tracks, scenario.current_time_index
    idx = sim_agent_indices(scenario)
    fig, ax = plt.subplots(figsize=(8, 8))
    draw_map(ax, scenario)
    cols = _agent_colours(scenario, idx)
    for i, c in zip(idx, cols):
        v = tr.valid[i, : t0 + 1]
        ax.plot(tr.x[i, : t0 + 1][v], tr.y[i, : t0 + 1][v], "-", color=c, lw=1.2, alpha=0.8, zorder=5)
    corners = box_corners(tr.x[idx, t0], tr.y[idx, t0], tr.heading[idx, t0],
                          tr.length[idx, t0], tr.width[idx, t0])
    draw_boxes(ax, corners, cols)
    _view(ax, np.stack([tr.x[idx, t0], tr.y[idx, t0]], axis=-1))
    ax.set_aspect("equal")
    ax.set_title(f"{scenario.scenario_id}: {len(idx)} sim agents at step {t0} "
                 f"(SDC orange, vehicles blue, pedestrians red, cyclists green)", fontsize=8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=6)
    out = Path(out)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


def render_rollout(scenario: Scenario, rollouts, out: str | os.PathLike, *, rollout: int = 0,
                   fps: int = 10, dpi: int = 80, trail: int = 20) -> Path:
    """GIF of one simulated rollout: boxes coloured per agent with their last ``trail``
    steps; the logged history is shown first. Box sizes are the log's at the current step;
    traffic signals are drawn as they are at the current step."""
    import imageio.v2 as imageio

    plt = _plt()
    tr, t0 = scenario.tracks, scenario.current_time_index
    idx = tr.index_of(rollouts.object_id)
    k = rollout
    hist_x, hist_y = tr.x[idx, : t0 + 1], tr.y[idx, : t0 + 1]
    xs = np.concatenate([hist_x, rollouts.x[k]], axis=1)  # [N, 11 + T]
    ys = np.concatenate([hist_y, rollouts.y[k]], axis=1)
    hs = np.concatenate([tr.heading[idx, : t0 + 1], rollouts.heading[k]], axis=1)
    valid = np.concatenate([tr.valid[idx, : t0 + 1], np.ones(rollouts.x[k].shape, bool)], axis=1)
    length, width = tr.length[idx, t0], tr.width[idx, t0]
    cmap = plt.get_cmap("tab20")
    cols = [cmap(i % 20) for i in range(len(idx))]
    fig, ax = plt.subplots(figsize=(7, 7))
    draw_map(ax, scenario)
    # Fit the view to the scene now (agents that drive far away may leave it).
    _view(ax, np.stack([xs[valid[:, t0], t0], ys[valid[:, t0], t0]], axis=-1), margin=25.0)
    ax.set_aspect("equal")
    trails = [ax.plot([], [], "-", color=c, lw=1.0, zorder=5)[0] for c in cols]
    boxes = draw_boxes(ax, np.zeros((len(idx), 4, 2)), cols)
    title = ax.set_title("", fontsize=8)
    frames = []
    for t in range(xs.shape[1]):
        corners = box_corners(xs[:, t], ys[:, t], hs[:, t], length, width)
        corners[~valid[:, t]] = np.nan
        boxes.set_verts(list(corners))
        lo = max(0, t - trail)
        for line, x, y, v in zip(trails, xs[:, lo:t + 1], ys[:, lo:t + 1], valid[:, lo:t + 1]):
            line.set_data(x[v], y[v])
        phase = "log" if t <= t0 else "sim"
        title.set_text(f"{scenario.scenario_id} rollout {k}: step {t} ({phase})")
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    out = Path(out)
    imageio.mimsave(out, frames, duration=1.0 / fps, loop=0)
    return out


def render_rollout_fan(scenario: Scenario, rollouts, out: str | os.PathLike, *,
                       dpi: int = 150, max_rollouts: int | None = None) -> Path:
    """PNG of every simulated rollout at once: per agent (one colour each), the paths of
    all K rollouts as thin lines from the current step, the box at the current step and
    the logged future dashed in black where the log has it. Where the rollouts of an
    agent fan out (turn or go straight, yield or not), the simulation is multi-modal."""
    from matplotlib.collections import LineCollection

    plt = _plt()
    tr, t0 = scenario.tracks, scenario.current_time_index
    idx = tr.index_of(rollouts.object_id)
    K = rollouts.num_rollouts if max_rollouts is None else min(max_rollouts,
                                                               rollouts.num_rollouts)
    x0, y0 = tr.x[idx, t0], tr.y[idx, t0]
    # [K, N, 1 + T] paths from the current position
    xs = np.concatenate([np.broadcast_to(x0, (K, len(idx)))[..., None], rollouts.x[:K]], -1)
    ys = np.concatenate([np.broadcast_to(y0, (K, len(idx)))[..., None], rollouts.y[:K]], -1)
    cmap = plt.get_cmap("tab20")
    cols = [cmap(i % 20) for i in range(len(idx))]
    fig, ax = plt.subplots(figsize=(8, 8))
    draw_map(ax, scenario)
    paths = np.stack([xs, ys], -1).transpose(1, 0, 2, 3)  # [N, K, 1 + T, 2]
    alpha = max(0.3, min(0.8, 8.0 / max(K, 1)))
    for n, c in enumerate(cols):
        ax.add_collection(LineCollection(list(paths[n]), colors=[c], linewidths=1.0,
                                         alpha=alpha, zorder=5))
    t_end = min(tr.valid.shape[1], t0 + 1 + rollouts.x.shape[-1])
    fut = tr.valid[idx, t0:t_end]
    for n in range(len(idx)):  # the log's future, where it exists
        v = fut[n]
        if v.sum() >= 2:
            ax.plot(tr.x[idx[n], t0:t_end][v], tr.y[idx[n], t0:t_end][v], "--", color="k",
                    lw=0.6, alpha=0.7, zorder=6)
    corners = box_corners(x0, y0, tr.heading[idx, t0], tr.length[idx, t0], tr.width[idx, t0])
    draw_boxes(ax, corners, cols, zorder=7)
    _view(ax, np.stack([x0, y0], axis=-1), margin=25.0)
    ax.set_aspect("equal")
    ax.set_title(f"{scenario.scenario_id}: {K} rollouts of {len(idx)} agents from step {t0} "
                 f"(one colour per agent; dashed: the log)", fontsize=8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    out = Path(out)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out

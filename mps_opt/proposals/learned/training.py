"""Training data and loop of the learned proposal model (torch).

Samples: every vehicle / pedestrian / cyclist valid at a "now" step with at least one
valid logged future step, at several "now" steps per scenario (the scene at that step
is the history up to it; targets are the next ``future_steps`` logged positions in the
agent's frame, invalid past the end of the log).
"""

from __future__ import annotations

import time
from typing import Callable, Iterable

import numpy as np
import torch

from mps_opt.data.types import ObjectType, Scenario
from mps_opt.proposals.learned.features import FeatureConfig, build_features, to_local
from mps_opt.proposals.learned.model import ModelConfig, MotionTransformer, wta_loss
from mps_opt.scene import initial_history

_PLAIN = ("agent", "agent_valid", "neighbor_pose", "neighbor_valid", "map_pose", "map_light",
          "map_valid")
# Per sample, what the neighbors / chunks indices point at is stored gathered:
# neighbor_agent [B, NB, H, C_AGENT], map_points [B, NM, P, C_CHUNK] (+ valid masks).
_STORED = _PLAIN + ("neighbor_agent", "neighbor_agent_valid", "map_points", "map_points_valid")


def scenario_samples(scenario: Scenario, now_steps: Iterable[int], future_steps: int = 80,
                     cfg: FeatureConfig = FeatureConfig()) -> dict[str, np.ndarray]:
    """Inputs, ``target`` [B, F, 2] (m, agent frame) and ``target_valid`` [B, F]."""
    tr = scenario.tracks
    out: dict[str, list] = {k: [] for k in _STORED + ("target", "target_valid")}
    for now in now_steps:
        if now >= tr.num_steps - 1:
            continue
        agents = np.flatnonzero(tr.valid[:, now] & np.isin(
            tr.object_type, (int(ObjectType.VEHICLE), int(ObjectType.PEDESTRIAN),
                             int(ObjectType.CYCLIST))))
        if len(agents) == 0:
            continue
        hist = initial_history(scenario.replace(current_time_index=now), agents, 1)
        feats = build_features(hist, cfg)
        steps = np.arange(now + 1, now + 1 + future_steps)
        inside = steps < tr.num_steps
        st = np.clip(steps, 0, tr.num_steps - 1)
        fut = np.stack([tr.x[agents][:, st], tr.y[agents][:, st]], -1)
        fv = tr.valid[agents][:, st] & inside
        keep = fv.any(1)
        local = to_local(fut, feats["origin"][0], feats["heading"][0])
        for k in _PLAIN:
            out[k].append(feats[k][keep])
        ni = feats["neighbor_index"][keep]
        out["neighbor_agent"].append(feats["agent"][ni])
        out["neighbor_agent_valid"].append(feats["agent_valid"][ni] & feats["neighbor_valid"][keep][..., None])
        out["map_points"].append(feats["chunk_inputs"][feats["map_chunk"][keep]])
        out["map_points_valid"].append(feats["chunk_valid"][feats["map_chunk"][keep]]
                                       & feats["map_valid"][keep][..., None])
        out["target"].append((local * fv[..., None])[keep].astype(np.float32))
        out["target_valid"].append(fv[keep])
    if not out["agent"]:
        return {}
    return {k: np.concatenate(v) for k, v in out.items()}


def merge_samples(parts: list[dict]) -> dict[str, np.ndarray]:
    parts = [p for p in parts if p]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}


def intention_points(target: np.ndarray, valid: np.ndarray, k: int, seed: int = 0,
                     iters: int = 25) -> np.ndarray:
    """[k, 2] k-means centers of the last valid target point of each sample (m)."""
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
    end = target[np.arange(len(target)), last].astype(np.float64)
    rng = np.random.default_rng(seed)
    centers = end[rng.choice(len(end), size=min(k, len(end)), replace=False)]
    if len(centers) < k:
        centers = np.concatenate([centers, np.zeros((k - len(centers), 2))])
    for _ in range(iters):
        lab = np.argmin(((end[:, None] - centers[None]) ** 2).sum(-1), 1)
        for c in range(k):
            if (lab == c).any():
                centers[c] = end[lab == c].mean(0)
    return centers[np.argsort(np.hypot(centers[:, 0], centers[:, 1]))]


def _forward(model: MotionTransformer, t: dict, b):
    focal = model.encode_agents(t["agent"][b], t["agent_valid"][b])
    nbr = model.encode_agents(t["neighbor_agent"][b], t["neighbor_agent_valid"][b])
    mp = model.encode_chunks(t["map_points"][b], t["map_points_valid"][b])
    return model(focal, nbr, t["neighbor_pose"][b], t["neighbor_valid"][b], mp,
                 t["map_pose"][b], t["map_light"][b], t["map_valid"][b])


def train(samples: dict[str, np.ndarray], cfg: ModelConfig | None = None, epochs: int = 10,
          batch_size: int = 128, lr: float = 1e-3, seed: int = 0, max_seconds: float | None = None,
          model: MotionTransformer | None = None,
          log: Callable[[str], None] | None = None) -> tuple[MotionTransformer, list[float]]:
    """Train (or continue training ``model``); returns the model and the mean loss of
    every epoch."""
    torch.manual_seed(seed)
    if model is None:
        cfg = cfg or ModelConfig()
        if not cfg.intention_points:
            ip = intention_points(samples["target"], samples["target_valid"], cfg.num_modes, seed)
            cfg = ModelConfig.from_dict({**cfg.to_dict(), "intention_points": ip.tolist()})
        model = MotionTransformer(cfg)
    F = model.cfg.future_steps
    tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in samples.items()}
    tensors["target"] = tensors["target"][:, :F]
    tensors["target_valid"] = tensors["target_valid"][:, :F]
    n = len(tensors["agent"])
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    gen = torch.Generator().manual_seed(seed)
    losses: list[float] = []
    t0 = time.perf_counter()
    model.train()
    for epoch in range(epochs):
        perm = torch.randperm(n, generator=gen)
        total, count = 0.0, 0
        for a in range(0, n, batch_size):
            b = perm[a:a + batch_size]
            traj, logits = _forward(model, tensors, b)
            loss, parts = wta_loss(traj, logits, tensors["target"][b], tensors["target_valid"][b])
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            opt.step()
            total += float(loss.detach()) * len(b)
            count += len(b)
        losses.append(total / max(count, 1))
        if log:
            log(f"epoch {epoch + 1}/{epochs} loss {losses[-1]:.4f} "
                f"({time.perf_counter() - t0:.0f} s)")
        if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
            break
    model.eval()
    return model, losses


@torch.no_grad()
def evaluate(model: MotionTransformer, samples: dict[str, np.ndarray]) -> dict:
    """Mean loss terms and minADE (m) over the samples, without training."""
    t = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in samples.items()}
    F = model.cfg.future_steps
    traj, logits = _forward(model, t, slice(None))
    loss, parts = wta_loss(traj, logits, t["target"][:, :F], t["target_valid"][:, :F])
    return {"loss": float(loss), **parts}

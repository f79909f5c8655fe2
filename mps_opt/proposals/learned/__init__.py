"""The learned proposal: a small MTR-style transformer (torch, imported lazily).

``LearnedProposal.from_checkpoint(checkpoint=None)`` loads a checkpoint (the bundled demo
``mps_opt/assets/proposal_learned.pt`` by default). ``propose`` runs the model on CPU
once per distinct rollout (identical rollouts share one pass), batched over agents; each
joint sample draws one mode per agent from softmax(score / temperature), independently;
log_prob is the sum of the drawn modes' log probabilities. Horizons beyond the model's
``future_steps`` continue each mode at its final velocity.

Without torch, building it raises BackendUnavailable.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mps_opt.errors import BackendUnavailable
from mps_opt.proposals.base import ProposalSet
from mps_opt.scene import SceneHistory

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[2] / "assets" / "proposal_learned.pt"


def require_torch():
    try:
        import torch
    except ImportError as e:
        raise BackendUnavailable(
            "the learned proposal needs torch: pip install mps-opt[torch]") from e
    return torch


@dataclass
class LearnedProposal:
    model: Any
    temperature: float = 1.0
    batch_size: int = 1024
    checkpoint: str = ""
    meta: dict | None = None
    name: str = "learned"

    @classmethod
    def from_checkpoint(cls, checkpoint: str | os.PathLike | None = None,
                        temperature: float = 1.0, threads: int | None = 1,
                        batch_size: int = 1024) -> "LearnedProposal":
        """Load a checkpoint (default: the bundled demo). ``threads``: torch CPU threads
        (process-wide ``torch.set_num_threads``; 1 by default because these small batches
        run slower with more threads on a shared machine; None leaves torch's setting)."""
        torch = require_torch()
        from mps_opt.proposals.learned.checkpoint import load_checkpoint

        if threads:
            torch.set_num_threads(int(threads))
        path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
        model, meta = load_checkpoint(path)
        if temperature <= 0:
            raise ValueError("learned: temperature must be > 0")
        return cls(model=model, temperature=float(temperature), batch_size=int(batch_size),
                   checkpoint=str(path), meta=meta)

    def predict(self, history: SceneHistory) -> tuple[np.ndarray, np.ndarray]:
        """Mode trajectories [K, N, M, F_model, 2] (m, world) and log probabilities
        [K, N, M] for every rollout (computed once per distinct rollout)."""
        torch = require_torch()
        from mps_opt.proposals.learned.features import build_features, to_world

        K, N = history.num_rollouts, history.num_agents
        keys = np.concatenate([history.xy.reshape(K, -1), history.velocity.reshape(K, -1),
                               history.heading.reshape(K, -1), history.valid.reshape(K, -1)], 1)
        uniq, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        sub = history.replace(xy=history.xy[first], velocity=history.velocity[first],
                              heading=history.heading[first], valid=history.valid[first],
                              z=history.z[first])
        feats = build_features(sub, self.model.cfg.features)
        # The fused "fast path" of nn.TransformerEncoderLayer masks with a slow CPU
        # softmax; the plain path (scaled_dot_product_attention) is several times faster.
        # For these short sequences the plain "math" attention kernel beats the CPU flash one.
        from torch.nn.attention import SDPBackend, sdpa_kernel

        fast = torch.backends.mha.get_fastpath_enabled()
        torch.backends.mha.set_fastpath_enabled(False)
        try:
            with sdpa_kernel([SDPBackend.MATH]):
                traj, lg = self._run(torch, feats)
        finally:
            torch.backends.mha.set_fastpath_enabled(fast)
        lg = lg / self.temperature
        lg = lg - lg.max(1, keepdims=True)
        logp = lg - np.log(np.exp(lg).sum(1, keepdims=True))
        B, M, F = traj.shape[:3]
        world = to_world(traj.reshape(B, M * F, 2), feats["origin"].reshape(B, 2),
                         feats["heading"].reshape(B)).reshape(B, M, F, 2)
        Ku = len(first)
        world = world.reshape(Ku, N, M, F, 2)[inv]
        return world, logp.reshape(Ku, N, M)[inv]

    def _run(self, torch, feats: dict) -> tuple[np.ndarray, np.ndarray]:
        """(trajectories [B, M, F, 2] focal frame, logits [B, M]) as float64 arrays."""
        B = len(feats["agent"])
        trajs, logits = [], []
        T = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in feats.items()
             if k not in ("origin", "heading")}
        m = self.model
        with torch.no_grad():
            # Every agent and every map chunk once, then gathered per focal agent.
            agent_tokens = m.encode_agents(T["agent"], T["agent_valid"])
            chunk_tokens = m.encode_chunks(T["chunk_inputs"], T["chunk_valid"])
            for a in range(0, B, self.batch_size):
                sl = slice(a, a + self.batch_size)
                t, lg = m(agent_tokens[sl], agent_tokens[T["neighbor_index"][sl]],
                          T["neighbor_pose"][sl], T["neighbor_valid"][sl],
                          chunk_tokens[T["map_chunk"][sl]], T["map_pose"][sl],
                          T["map_light"][sl], T["map_valid"][sl])
                trajs.append(t.numpy().astype(np.float64))
                logits.append(lg.numpy().astype(np.float64))
        return np.concatenate(trajs), np.concatenate(logits)

    def propose(self, history: SceneHistory, horizon: int, num_samples: int,
                rng: np.random.Generator) -> ProposalSet:
        K, N, J, F = history.num_rollouts, history.num_agents, int(num_samples), int(horizon)
        uniform = rng.random((K, N, J))
        world, logp = self.predict(history)                            # [K,N,M,Fm,2], [K,N,M]
        M, Fm = world.shape[2], world.shape[3]
        if F <= Fm:
            world = world[:, :, :, :F]
        else:  # continue at the final velocity
            last = world[:, :, :, -1]
            prev = world[:, :, :, -2] if Fm > 1 else history.xy[:, :, -1][:, :, None]
            steps = np.arange(1, F - Fm + 1)
            ext = last[..., None, :] + (last - prev)[..., None, :] * steps[:, None]
            world = np.concatenate([world, ext], axis=3)
        cdf = np.cumsum(np.exp(logp), axis=-1)
        pick = (uniform[..., None] > cdf[:, :, None, :]).sum(-1)
        pick = np.minimum(pick, M - 1)                                 # [K, N, J]
        rows = (np.arange(K * N)[:, None] * M + pick.reshape(K * N, J)).reshape(-1)
        out = np.empty((K, N, J, F, 2))
        np.take(world.reshape(K * N * M, F, 2), rows, axis=0, out=out.reshape(-1, F, 2))
        lp = np.take_along_axis(logp, pick, axis=2)                    # [K, N, J]
        anchors = out.transpose(0, 2, 1, 3, 4)
        return ProposalSet(anchors=anchors, goals=out[:, :, :, -1].transpose(0, 2, 1, 3).copy(),
                           log_prob=lp.sum(1), valid=np.ones((K, J, N), dtype=bool))


__all__ = ["DEFAULT_CHECKPOINT", "LearnedProposal", "require_torch"]

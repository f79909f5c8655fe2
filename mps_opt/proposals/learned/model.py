"""A small MTR-style motion transformer (torch; import this module only when torch is
wanted).

Polyline encoders (PointNet-like: per-point MLP, max-pool, concat, MLP, max-pool) turn the
focal agent's history, its neighbors' histories and the nearby map chunks into tokens
(map chunks are encoded once in their own frame, ``encode_chunks``, and placed in the
focal frame by an MLP of their relative pose plus their traffic-light state);
a transformer encoder mixes them; M intention queries (learned embeddings plus an MLP of
k-means intention points, MTR's idea) attend to the tokens in a transformer decoder;
heads give per mode a trajectory [F, 2] (m, focal frame) and a score logit.

Training loss (``wta_loss``): winner-take-all (the mode with the least masked ADE) smooth
L1 regression + cross-entropy of the scores toward the winner.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from mps_opt.proposals.learned.features import C_AGENT, C_CHUNK, FeatureConfig


@dataclass(frozen=True)
class ModelConfig:
    d_model: int = 64
    num_heads: int = 4
    encoder_layers: int = 1
    decoder_layers: int = 2
    num_modes: int = 6
    future_steps: int = 80
    features: FeatureConfig = field(default_factory=FeatureConfig)
    # [num_modes, 2] intention points (m, focal frame); zeros until set from data.
    intention_points: tuple = ()

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d)
        d["features"] = FeatureConfig(**d.get("features", {}))
        d["intention_points"] = tuple(tuple(p) for p in d.get("intention_points", ()))
        return cls(**d)


def _mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.LayerNorm(hidden), nn.ReLU(),
                         nn.Linear(hidden, cout))


def _masked_max(x: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    x = x.masked_fill(~valid.unsqueeze(-1), float("-inf"))
    out = x.max(dim=dim).values
    return torch.where(torch.isfinite(out), out, torch.zeros_like(out))


class PolylineEncoder(nn.Module):
    """[B, M, P, C] points with valid [B, M, P] -> [B, M, d] tokens."""

    def __init__(self, cin: int, d: int):
        super().__init__()
        self.pre = _mlp(cin, d, d)
        self.post = _mlp(2 * d, d, d)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        h = self.pre(x)
        pooled = _masked_max(h, valid, dim=-2)
        h = torch.cat([h, pooled.unsqueeze(-2).expand_as(h)], -1)
        return _masked_max(self.post(h), valid, dim=-2)


class MotionTransformer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.agent_encoder = PolylineEncoder(C_AGENT, d)
        self.map_encoder = PolylineEncoder(C_CHUNK, d)
        self.map_pose = _mlp(4 + 3, d, d)
        self.neighbor_pose = _mlp(6, d, d)
        self.kind = nn.Embedding(3, d)  # focal, neighbor, map
        enc = nn.TransformerEncoderLayer(d, cfg.num_heads, 4 * d, dropout=0.0, batch_first=True)
        # encoder_layers = 0: the queries read the tokens directly (cheapest inference).
        self.encoder = (nn.TransformerEncoder(enc, cfg.encoder_layers, enable_nested_tensor=False)
                        if cfg.encoder_layers > 0 else None)
        dec = nn.TransformerDecoderLayer(d, cfg.num_heads, 4 * d, dropout=0.0, batch_first=True)
        self.decoder = nn.TransformerDecoder(dec, cfg.decoder_layers)
        self.query = nn.Parameter(torch.randn(cfg.num_modes, d) * 0.02)
        self.intention_mlp = _mlp(2, d, d)
        ip = torch.zeros(cfg.num_modes, 2)
        if cfg.intention_points:
            ip = torch.tensor(cfg.intention_points, dtype=torch.float32).reshape(cfg.num_modes, 2)
        self.register_buffer("intention", ip)
        self.traj_head = _mlp(d, 2 * d, cfg.future_steps * 2)
        self.score_head = _mlp(d, d, 1)

    def encode_chunks(self, points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Map chunks [..., P, C_CHUNK] (chunk frame) with valid [..., P] -> [..., d]."""
        return self.map_encoder(points, valid)

    def encode_agents(self, history: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Agent histories [..., H, C_AGENT] (own frame) with valid [..., H] -> [..., d]."""
        return self.agent_encoder(history, valid)

    def forward(self, focal, neighbor_tokens, neighbor_pose, neighbor_valid, map_tokens,
                map_pose, map_light, map_valid):
        """focal [B, d] = ``encode_agents`` of the focal agents; neighbor_tokens [B, NB, d]
        = ``encode_agents`` of their neighbors (own frames), placed by an MLP of
        neighbor_pose [B, NB, 6]; map_tokens [B, NM, d] = ``encode_chunks`` of the nearby
        chunks, placed by an MLP of map_pose [B, NM, 4] and map_light [B, NM, 3]. Returns
        trajectories [B, M, F, 2] (m, focal frame) and score logits [B, M]."""
        B = focal.shape[0]
        focal = focal.unsqueeze(1)
        nbr = neighbor_tokens + self.neighbor_pose(neighbor_pose)
        mp = map_tokens + self.map_pose(torch.cat([map_pose, map_light], -1))
        tokens = torch.cat([focal + self.kind.weight[0], nbr + self.kind.weight[1],
                            mp + self.kind.weight[2]], 1)
        tok_valid = torch.cat([torch.ones(B, 1, dtype=torch.bool, device=focal.device),
                               neighbor_valid, map_valid], 1)
        memory = (self.encoder(tokens, src_key_padding_mask=~tok_valid)
                  if self.encoder is not None else tokens)
        q = (self.query + self.intention_mlp(self.intention / 20.0)).unsqueeze(0).expand(B, -1, -1)
        h = self.decoder(q, memory, memory_key_padding_mask=~tok_valid)
        F = self.cfg.future_steps
        traj = self.traj_head(h).reshape(B, -1, F, 2) * 10.0
        # Residual to the intention point's straight path, so modes start distinct.
        frac = torch.linspace(1.0 / F, 1.0, F, device=focal.device)
        traj = traj + self.intention[None, :, None, :] * frac[None, None, :, None]
        return traj, self.score_head(h).squeeze(-1)


def wta_loss(traj: torch.Tensor, logits: torch.Tensor, target: torch.Tensor,
             target_valid: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """Winner-take-all loss. traj [B, M, F, 2], logits [B, M], target [B, F, 2] (m, focal
    frame), target_valid [B, F]. Rows without any valid target step are ignored."""
    w = target_valid.float()
    err = torch.linalg.norm(traj - target[:, None], dim=-1)                     # [B, M, F]
    ade = (err * w[:, None]).sum(-1) / w.sum(-1, keepdim=True).clamp(min=1.0)
    winner = ade.argmin(1)
    rows = torch.arange(traj.shape[0], device=traj.device)
    best = traj[rows, winner]                                                  # [B, F, 2]
    reg = nn.functional.smooth_l1_loss(best, target, reduction="none").sum(-1)
    has = (w.sum(-1) > 0).float()
    reg = ((reg * w).sum(-1) / w.sum(-1).clamp(min=1.0) * has).sum() / has.sum().clamp(min=1.0)
    cls = (nn.functional.cross_entropy(logits, winner, reduction="none") * has).sum() / has.sum().clamp(min=1.0)
    min_ade = (ade.min(1).values * has).sum() / has.sum().clamp(min=1.0)
    return reg + cls, {"regression": float(reg.detach()), "classification": float(cls.detach()),
                       "min_ade": float(min_ade.detach())}

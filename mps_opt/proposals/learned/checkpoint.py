"""Checkpoint format of the learned proposal model (torch).

A checkpoint is ``torch.save`` of a dict: ``format`` = "mps-opt-proposal", ``version``
(int, currently 1), ``config`` (``ModelConfig.to_dict()``: plain Python values),
``state_dict`` (tensors) and ``meta`` (free-form: training data, epochs, losses).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from mps_opt.errors import InputError
from mps_opt.proposals.learned.model import ModelConfig, MotionTransformer

FORMAT = "mps-opt-proposal"
VERSION = 1


def save_checkpoint(path: str | os.PathLike, model: MotionTransformer, meta: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    torch.save({"format": FORMAT, "version": VERSION, "config": model.cfg.to_dict(),
                "state_dict": state, "meta": dict(meta or {})}, path)
    return path


def load_checkpoint(path: str | os.PathLike) -> tuple[MotionTransformer, dict]:
    """(model in eval mode on CPU, meta). InputError naming the file on a bad checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such checkpoint file")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many kinds on a corrupt file
        raise InputError(path, f"not a readable torch checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise InputError(path, f"not an {FORMAT} checkpoint (missing 'format': {FORMAT!r})")
    if blob.get("version") != VERSION:
        raise InputError(path, f"checkpoint version {blob.get('version')!r}, this code reads {VERSION}")
    for key in ("config", "state_dict"):
        if key not in blob:
            raise InputError(path, f"checkpoint has no {key!r}")
    try:
        cfg = ModelConfig.from_dict(blob["config"])
        model = MotionTransformer(cfg)
        model.load_state_dict(blob["state_dict"])
    except (TypeError, RuntimeError, KeyError) as e:
        raise InputError(path, f"checkpoint config / weights do not match the model: {e}") from e
    model.eval()
    return model, dict(blob.get("meta", {}))

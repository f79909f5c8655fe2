"""Train the learned proposal model and save a checkpoint.

    .venv/bin/python experiments/train_proposal.py --data $MPS_OPT_SHARED/data/womd \
        --out mps_opt/assets/proposal_learned.pt --epochs 15

--data takes TFRecord / JSON scenario files or directories (searched recursively for
.json and *tfrecord* files). Samples
are taken at several "now" steps per scenario (--now-steps). --holdout files are scored
(minADE over the modes, loss) after training but never trained on.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _files(paths: list[str]) -> list[Path]:
    """Scenario files named or found (recursively) under the given directories."""
    from mps_opt.data.loading import scenario_files

    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(q for q in p.rglob("*") if q.is_file()
                              and (q.suffix.lower() == ".json" or "tfrecord" in q.name.lower())))
        else:
            out.extend(scenario_files(p))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("--data", nargs="+", required=True, help="scenario files or directories")
    ap.add_argument("--out", required=True, help="checkpoint path to write")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--now-steps", default="10,20,30,40,50", help="comma-separated 'now' steps")
    ap.add_argument("--holdout", nargs="*", default=[], help="scenario files scored, not trained on")
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--max-seconds", type=float, default=None, help="stop after this much training")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--d-model", type=int, default=64)
    ap.add_argument("--modes", type=int, default=6)
    args = ap.parse_args(argv)

    from mps_opt.proposals.learned import require_torch

    torch = require_torch()
    torch.set_num_threads(args.threads)
    from mps_opt.data.loading import iter_scenarios
    from mps_opt.proposals.learned.checkpoint import save_checkpoint
    from mps_opt.proposals.learned.model import ModelConfig
    from mps_opt.proposals.learned.training import evaluate, merge_samples, scenario_samples, train

    now_steps = [int(s) for s in args.now_steps.split(",") if s.strip()]
    hold = {p.resolve() for p in _files(args.holdout)} if args.holdout else set()
    files = [p for p in _files(args.data) if p.resolve() not in hold]
    t0 = time.perf_counter()
    parts, ids = [], []
    for f in files:
        for sc in iter_scenarios(f):
            parts.append(scenario_samples(sc, now_steps))
            ids.append(sc.scenario_id)
    samples = merge_samples(parts)
    if not samples:
        print("train_proposal: no training samples in --data", file=sys.stderr)
        return 2
    held = merge_samples([scenario_samples(sc, now_steps) for f in sorted(hold)
                          for sc in iter_scenarios(f)])
    print(f"{len(samples['agent'])} samples from {len(ids)} scenarios "
          f"({time.perf_counter() - t0:.1f} s); holdout samples: {len(held.get('agent', []))}")
    cfg = ModelConfig(d_model=args.d_model, num_modes=args.modes)
    model, losses = train(samples, cfg, epochs=args.epochs, batch_size=args.batch_size,
                          lr=args.lr, seed=args.seed, max_seconds=args.max_seconds, log=print)
    train_eval = evaluate(model, samples)
    meta = {"trained_on": ids, "now_steps": now_steps, "epochs_run": len(losses),
            "epoch_losses": losses, "train_eval": train_eval, "num_samples": len(samples["agent"])}
    if held:
        meta["holdout"] = [str(p) for p in sorted(hold)]
        meta["holdout_eval"] = evaluate(model, held)
    out = save_checkpoint(args.out, model, meta)
    print(json.dumps({k: v for k, v in meta.items() if k != "trained_on"}, indent=1))
    print(f"saved {out} ({out.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

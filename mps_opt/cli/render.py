"""``mps-opt render PATH --out FILE.png`` (map, boxes at the current step, history),
``mps-opt render PATH --rollouts FILE --out FILE.gif [--rollout K]`` (an animation of one
rollout) or ``mps-opt render PATH --rollouts FILE --out FILE.png`` (every rollout's paths
at once: the multi-modality of the simulation)."""

from __future__ import annotations

from pathlib import Path

from mps_opt.errors import ConfigError


def _run(args) -> int:
    from mps_opt import viz

    suffix = args.out.suffix.lower()
    if args.rollouts is None:
        from mps_opt.data.loading import load_scenario

        if suffix != ".png":
            raise ConfigError(f"--out {args.out}: a scenario renders to a .png "
                              "(an animation needs --rollouts)")
        scenario = load_scenario(args.path, index=args.index)
        viz.render_scenario(scenario, args.out)
    else:
        from mps_opt.cli.evaluate import load_pair

        if suffix not in (".gif", ".png"):
            raise ConfigError(f"--out {args.out}: rollouts render to a .gif (one rollout, "
                              "animated) or a .png (every rollout's paths)")
        scenario, _, rollouts, _ = load_pair(args.path, args.rollouts)
        if suffix == ".png":
            viz.render_rollout_fan(scenario, rollouts, args.out)
            print(f"wrote {args.out}")
            return 0
        if not 0 <= args.rollout < rollouts.num_rollouts:
            raise ConfigError(f"--rollout {args.rollout}: the file has rollouts "
                              f"0..{rollouts.num_rollouts - 1}")
        viz.render_rollout(scenario, rollouts, args.out, rollout=args.rollout, fps=args.fps)
    print(f"wrote {args.out}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("render", help="draw a scenario (.png), a rollout (.gif) or "
                              "all rollouts (.png)")
    p.add_argument("path", type=Path, help="scenario .tfrecord or .json")
    p.add_argument("--out", type=Path, required=True,
                   help="output .png or .gif (with --rollouts: .gif animates one rollout, "
                        ".png draws every rollout's paths)")
    p.add_argument("--index", type=int, default=0, help="record of a multi-scenario TFRecord")
    p.add_argument("--rollouts", type=Path, help="ScenarioRollouts binproto to animate")
    p.add_argument("--rollout", type=int, default=0, help="which of the rollouts (0-based)")
    p.add_argument("--fps", type=int, default=10, help="GIF frame rate")
    p.set_defaults(func=_run)

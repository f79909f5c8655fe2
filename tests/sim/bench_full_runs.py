"""Full default runs, one process each, as a user runs them from the command line.

    .venv/bin/python tests/sim/bench_full_runs.py [--rounds 3] [--old-tree DIR]
        [--entries two_step,constrained_qp,scp,nlp,two_step+lane_graph]

Each entry is ``mps-opt simulate --formulation F [--proposal P] --out TMP --no-resume``
on the bundled scene (``F+P`` names a proposal model; without it, the preset's default),
in a fresh process, so each pays its own start-up (imports, compiled-kernel cache loads)
as a user's run does. ``--old-tree DIR``: an unpacked ``git archive COMMIT`` of an earlier
commit; its default two_step run (``python -m mps_opt simulate``, run in DIR so that
its package is the one imported) is timed after every round. Rounds alternate the
entries. Prints, per round, wall seconds, the ratio to the round's first entry and the
peak resident memory of the process or its largest worker (MiB), then the ratios' ranges.
A benchmark, not a test: the numbers move with the machine's load.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def timed(cmd: list[str], cwd: Path) -> tuple[float, float, int]:
    """(wall s, peak resident memory in MiB, exit code) of one process. The peak is the
    largest of the process's and its waited children's (the forked candidate workers),
    not their sum: ``os.wait4``'s ``ru_maxrss`` (KiB on Linux)."""
    # stderr goes to a file, not a pipe: a pipe that nobody reads while waiting would
    # block a process that writes more than its buffer
    with tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        # reaped here, so Popen must not wait for it again
        proc.returncode = rc = os.waitstatus_to_exitcode(status)
        if rc:
            err.seek(0)
            tail = err.read().decode(errors="replace")[-2000:]
            print(f"{' '.join(cmd)} (in {cwd}) failed ({rc}):\n{tail}", file=sys.stderr)
    return wall, usage.ru_maxrss / 1024.0, rc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--entries", default="two_step,constrained_qp,scp,nlp")
    ap.add_argument("--old-tree", type=Path, default=None)
    args = ap.parse_args(argv)
    entries = [e for e in args.entries.split(",") if e]
    rows: dict[str, list[tuple[float, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="mps_full_runs_") as tmp:
        for r in range(1, args.rounds + 1):
            walls = {}
            for e in entries:
                form, _, prop = e.partition("+")
                cmd = [sys.executable, "-m", "mps_opt", "simulate", "--formulation", form,
                       "--out", f"{tmp}/{e}", "--no-resume"]
                if prop:
                    cmd += ["--proposal", prop]
                walls[e] = timed(cmd, ROOT)
            if args.old_tree is not None:
                walls["old:two_step"] = timed(
                    [sys.executable, "-m", "mps_opt", "simulate", "--formulation", "two_step",
                     "--out", f"{tmp}/old", "--no-resume"], args.old_tree.resolve())
            base = walls[entries[0]][0]
            for name, (wall, mem, rc) in walls.items():
                ratio = wall / base
                rows.setdefault(name, []).append((wall, ratio))
                print(f"round {r}  {name:28s} {wall:8.2f} s  x {entries[0]} {ratio:6.2f}  "
                      f"{mem:7.0f} MiB" + ("" if rc == 0 else f"  FAILED rc={rc}"), flush=True)
    print(f"\nranges over {args.rounds} rounds (x the round's {entries[0]}):")
    for name, v in rows.items():
        w, x = [a for a, _ in v], [b for _, b in v]
        print(f"  {name:28s} {min(w):7.2f}-{max(w):7.2f} s   x {min(x):.2f}-{max(x):.2f}")
    if "old:two_step" in rows:
        old = [w for w, _ in rows["old:two_step"]]
        for name in (e for e in entries if e.startswith("two_step")):
            f = [w / o for (w, _), o in zip(rows[name], old)]
            print(f"  {name} / old two_step, per round: {min(f):.2f}-{max(f):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

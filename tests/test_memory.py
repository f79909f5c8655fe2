"""The allocator settings of mps-opt's own processes (mps_opt.memory)."""

import os
import subprocess
import sys


def _applied(env: dict) -> str:
    code = "from mps_opt.memory import keep_freed_memory as k; print(k(), k())"
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")
             and k != "MPS_OPT_MALLOC"}
    out = subprocess.run([sys.executable, "-c", code], env={**clean, **env},
                         capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_applied_once_on_glibc_and_skipped_where_the_user_chose():
    if not sys.platform.startswith("linux"):
        assert _applied({}) == "False False"
        return
    assert _applied({}) == "True True"
    assert _applied({"MPS_OPT_MALLOC": "0"}) == "False False"
    assert _applied({"MALLOC_ARENA_MAX": "2"}) == "False False"


def test_a_library_import_changes_nothing():
    code = ("import mps_opt, mps_opt.sim.loop, mps_opt.memory as m; "
            "print(bool(m._APPLIED))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"

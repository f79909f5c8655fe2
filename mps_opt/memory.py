"""Allocator settings for mps-opt's own processes (the ``mps-opt`` command and the sweep
workers; a library import changes nothing).

A run allocates and frees arrays of tens to hundreds of MB per replan (candidate states,
scorer passes). glibc returns freed memory to the system (it trims the heap top and
unmaps large blocks), so the next replan's arrays are fresh pages again, and on the VMs
measured a first touch of a page costs more than the copy into it. Keeping the heap
(every block from the heap, where glibc would map the large ones; no trimming below 2 GB
of free top; 64 MB padding per extension; glibc still maps where the heap cannot grow)
makes the pages reusable: the default run on the bundled scene took 10-15% less wall
time, constrained_qp about 5% (experiments/results/benchmark_log.md, "Allocator"), at
the same peak memory. Memory freed after the peak stays with the process until it ends.

Skipped where the user set any ``MALLOC_*`` variable (their choice stands), with
``MPS_OPT_MALLOC=0``, and off glibc.
"""

from __future__ import annotations

import ctypes
import os
import sys

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_MAX = -1, -2, -4
_SETTINGS = ((_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, (1 << 31) - 1), (_M_TOP_PAD, 64 << 20))
_APPLIED: list[bool] = []


def keep_freed_memory() -> bool:
    """Apply the settings once per process; whether they are in force."""
    if not _APPLIED:
        _APPLIED.append(_apply())
    return _APPLIED[0]


def _apply() -> bool:
    if not sys.platform.startswith("linux") or os.environ.get("MPS_OPT_MALLOC") == "0":
        return False
    if any(k.startswith("MALLOC_") for k in os.environ):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in _SETTINGS)

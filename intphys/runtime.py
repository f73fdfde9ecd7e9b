"""Process settings for CPU-bound torch work.

glibc returns a freed block of more than 128 KiB to the system at once (``mmap``
threshold) or trims the heap top above 128 KiB, so every fresh (E, 150) per-edge tensor
of the dynamics model is mapped in anew and costs a pass of page faults, about as much
as the matrix product that fills it (benchmarks/bench_dynamics.py measures both). Keeping
blocks up to 32 MiB on the heap and never trimming below 1 GiB removes that, with no
effect on any result: only where memory comes from changes. The perception stages'
activations and feature maps reach 50 MB, above glibc's 32 MiB ceiling on that
threshold, so they take ``mmap=False``: no block is mapped on its own at all (a
100-step training with its evaluation: 28 million page faults -> 1.7 million, 118 s ->
101 s, all of it in the evaluation; the same weights; README, Perception).
"""

from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD = -1  # mallopt parameters, from glibc's malloc.h
_M_MMAP_THRESHOLD = -3
_M_MMAP_MAX = -4
MMAP_THRESHOLD = 32 << 20  # glibc's upper limit on 64-bit systems
TRIM_THRESHOLD = 1 << 30
TRIM_THRESHOLD_NO_MMAP = (1 << 31) - 1  # the most mallopt's int takes: the heap is all there is


def tune_allocator(mmap: bool = True) -> bool:
    """Keep large freed blocks in the process (glibc only); True where it took effect.
    ``mmap=False``: serve every block from the heap, those above 32 MiB too."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    trim = TRIM_THRESHOLD if mmap else TRIM_THRESHOLD_NO_MMAP
    ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, trim))
    return ok and (mmap or bool(mallopt(_M_MMAP_MAX, 0)))

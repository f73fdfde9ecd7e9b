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


def torch_device(setting: str) -> str:
    """A stage's torch device for its ``device`` param: ``cuda`` when asked for, or when
    ``auto`` and torch sees a CUDA device; else ``cpu``."""
    import torch

    return "cuda" if setting == "cuda" or (setting == "auto" and torch.cuda.is_available()) else "cpu"


def native_bfloat16(device: str = "cpu") -> bool:
    """Whether ``device`` (``cpu`` or ``cuda``) multiplies bfloat16 in hardware: a CUDA
    GPU that supports it, or a CPU with AMX or AVX-512 BF16 (x86) or the BF16 extension
    (Arm). Elsewhere torch emulates bfloat16 products, far slower than float32: on an
    AVX2-only CPU a (4096 x 512) @ (512 x 512) product ran at 1.3 GFLOP/s against 128.5 in
    float32, and a perception training step took 6.07 s against 0.52 s (README)."""
    import torch

    if device == "cuda":
        # without including_emulation=False a pre-Ampere GPU (V100, T4) answers yes and emulates it
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):  # torch's own, where it has them
        f = getattr(torch.cpu, probe, None)
        if f is not None and f():
            return True
    return bool(_cpu_flags() & {"amx_bf16", "avx512_bf16", "bf16"})  # x86 flags, Arm features


def _cpu_flags() -> set[str]:
    """The CPU's feature flags as Linux lists them (empty elsewhere)."""
    try:
        text = open("/proc/cpuinfo").read()  # noqa: SIM115 (a one-shot read)
    except OSError:
        return set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return set(value.split())
    return set()

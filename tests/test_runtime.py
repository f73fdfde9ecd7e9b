"""The allocator settings of intphys/runtime.py: where memory comes from, nothing else."""

from __future__ import annotations

import platform
import subprocess
import sys
from pathlib import Path

import pytest

from intphys.runtime import tune_allocator

ROOT = Path(__file__).resolve().parents[1]
GLIBC = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"

REUSE = """
import resource, torch
from intphys.runtime import tune_allocator
assert tune_allocator(mmap={mmap})
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
a = torch.ones(128 << 18)  # 128 MiB, above glibc's 32 MiB ceiling on the mmap threshold
del a
f0 = faults()
b = torch.ones(64 << 18)
print(faults() - f0)
"""


def refault(mmap: bool) -> int:
    """Page faults of filling a 64 MiB block after freeing a 128 MiB one, in a fresh
    process (the settings are process-wide)."""
    out = subprocess.run([sys.executable, "-c", REUSE.format(mmap=mmap)], cwd=ROOT, capture_output=True, text=True,
                         check=True)  # fmt: skip
    return int(out.stdout.split()[-1])


def test_tune_allocator_takes_effect_on_glibc():
    assert tune_allocator() == GLIBC


@pytest.mark.skipif(not GLIBC, reason="glibc only")
def test_no_mmap_keeps_blocks_above_32_mib():
    mapped, kept = refault(True), refault(False)
    assert mapped > 16_000 * 0.9  # every 4 KiB page of a fresh mapping faults once
    assert kept < mapped / 10


def test_native_bfloat16_is_a_bool_per_device_and_follows_the_cpu_flags(monkeypatch):
    import torch

    from intphys import runtime

    assert isinstance(runtime.native_bfloat16("cpu"), bool)
    if not torch.cuda.is_available():
        assert runtime.native_bfloat16("cuda") is False
    # without torch's probes, the flags Linux lists decide
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        monkeypatch.setattr(torch.cpu, probe, lambda: False, raising=False)
    monkeypatch.setattr(runtime, "_cpu_flags", lambda: {"avx2", "fma"})
    assert runtime.native_bfloat16("cpu") is False
    for flags in ({"avx2", "amx_bf16"}, {"avx512f", "avx512_bf16"}, {"asimd", "bf16"}):
        monkeypatch.setattr(runtime, "_cpu_flags", lambda f=flags: f)
        assert runtime.native_bfloat16("cpu") is True
    assert runtime.torch_device("cpu") == "cpu"
    assert runtime.torch_device("cuda") == "cuda"
    assert runtime.torch_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")

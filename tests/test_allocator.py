"""keep_freed_memory: freed large tensors come back without page faults; elsewhere than glibc it
does nothing and says so; a refused setting raises."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from torchrl_sparse_attn import allocator

FAULTS = """
import json, resource, sys, torch
from torchrl_sparse_attn.allocator import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else None
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(2):  # 64 MiB, twice: faulted in either way (and a small object may take the
    torch.empty(16 << 20).fill_(1.0)  # freed block's start once: the next one extends the heap)
before = faults()
for _ in range(5):
    torch.empty(16 << 20).fill_(1.0)  # allocated, written, freed
print(json.dumps({"kept": kept, "faults": faults() - before}))
"""

PAGES = 5 * (64 << 20) // 4096  # the five tensors' 4 KiB pages


def _faults(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", FAULTS, mode], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(allocator._glibc() is None, reason="not glibc")
def test_freed_tensors_are_reused_without_page_faults():
    default, kept = _faults("default"), _faults("keep")
    # glibc's default: each 64 MiB tensor is a fresh mmap, every 4 KiB page faulted on its first
    # write (transparent huge pages, where the kernel gives them unasked, would fault less)
    assert default["kept"] is None and default["faults"] >= PAGES // 2
    assert kept["kept"] is True and kept["faults"] < PAGES // 100


def test_another_c_library_is_left_alone(monkeypatch):
    monkeypatch.setattr(allocator, "_glibc", lambda: None)
    assert allocator.keep_freed_memory() is False


def test_a_refused_setting_raises_naming_it(monkeypatch):
    class Refusing:
        @staticmethod
        def mallopt(param, value):
            return 0

    monkeypatch.setattr(allocator, "_glibc", lambda: Refusing)
    with pytest.raises(RuntimeError, match=r"mallopt\(-4, 0\) failed"):
        allocator.keep_freed_memory()

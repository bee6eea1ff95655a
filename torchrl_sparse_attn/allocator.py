"""Keeping freed CPU memory in the process, so that large tensors are not page-faulted afresh.

glibc's ``malloc`` serves every allocation of 32 MiB or more (often from 128 KiB) with its own
``mmap`` and gives it back to the kernel when it is freed, so each new tensor of that size
touches fresh pages: the kernel zero-fills every 4 KiB page on its first write. An update of
the critic at 128 agents and a batch of 1024 allocates and frees several GiB (its
``[M, H, N, N]`` weights alone are 256 MiB per pass), and on a 2-core EPYC VM the faults cost
about 0.5 ms per MiB (a fresh 64 MiB ``fill_``: 35 ms against 2.6 ms for a reused one): a third
of that update's time (``benchmarks/scaling.py --allocator``). :func:`keep_freed_memory` turns
``mmap`` off for ``malloc`` and its trimming of the heap's top, so freed blocks stay in the
heap and the next update reuses them, as a caching allocator would (PyTorch has one for CUDA,
none for the CPU). The price: the process keeps its peak memory until it exits.

It changes no value computed, only where memory comes from; it acts on the allocations made
after the call. Elsewhere than glibc (macOS, musl) it does nothing and says so.

Example:
    >>> from torchrl_sparse_attn.allocator import keep_freed_memory
    >>> keep_freed_memory() in (True, False)  # True under glibc
    True
"""

from __future__ import annotations

import ctypes
import functools

__all__ = ["keep_freed_memory"]

# mallopt(3) parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


@functools.lru_cache(maxsize=None)
def _glibc():
    """The process's C library, if it is glibc (has ``mallopt`` and ``gnu_get_libc_version``)."""
    try:
        libc = ctypes.CDLL(None)
    except OSError:
        return None
    if not (hasattr(libc, "mallopt") and hasattr(libc, "gnu_get_libc_version")):
        return None
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.mallopt.restype = ctypes.c_int
    return libc


def keep_freed_memory() -> bool:
    """Makes glibc's ``malloc`` keep freed memory for reuse (no ``mmap``, no trimming).

    Returns:
        ``True`` where it took effect (glibc), ``False`` where the C library is another one.

    Raises:
        RuntimeError: glibc refused a setting (``mallopt`` returned 0).
    """
    libc = _glibc()
    if libc is None:
        return False
    # -1: trimming off (glibc stores it as the largest size_t)
    for param, value in ((_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, -1)):
        if libc.mallopt(param, value) != 1:
            raise RuntimeError(f"glibc's mallopt({param}, {value}) failed")
    return True

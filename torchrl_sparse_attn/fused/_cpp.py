"""The C++ route: ``csrc/attention_chain.cpp`` compiled on first use, or ``None`` without one.

:func:`load` builds the extension with ``torch.utils.cpp_extension.load`` against the
installed torch (``-O3 -march=native``: the build is for the machine it runs on, so the
extension's name carries a digest of the source, the compiler flags and the CPU model, and a
cache shared by different CPUs never hands one a binary built for another). The build goes to
torch's extension cache (``$TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``):
the first use of a new source compiles (tens of seconds), every later process loads the built
library (well under a second). A machine without a working compiler (or ninja) gets ``None``
and one warning, and the critic keeps today's path.
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
import warnings
from pathlib import Path
from types import ModuleType

from ..hardware import cpu_model

CSRC = Path(__file__).resolve().parent / "csrc"
SOURCE = CSRC / "attention_chain.cpp"
HEADERS = tuple(sorted(CSRC.glob("*.h")))
# -march=native: the kernels' lane vectors are the target's widest registers (csrc/lanes.h).
# -fassociative-math (with the two flags it needs) lets g++ vectorize the row sums; no
# -ffinite-math-only, which would fold away the NaN and +inf checks.  -Wno-psabi: g++ notes
# that passing vectors wider than SSE by value changes the ABI; every such call stays inside
# the one translation unit.
CFLAGS = (
    "-O3",
    "-march=native",
    "-fno-math-errno",
    "-fassociative-math",
    "-fno-signed-zeros",
    "-fno-trapping-math",
    "-std=c++20",
    "-Wno-psabi",
)


@functools.lru_cache(maxsize=1)
def openmp_flags() -> tuple[str, ...]:
    """``-fopenmp`` where torch runs its ``at::parallel_for`` on OpenMP, on Linux.

    The kernels split their rows with ``at::parallel_for``, whose OpenMP loop lives in torch's
    headers: compiled without ``-fopenmp`` its pragma is dropped and every kernel runs on one
    thread whatever ``torch.set_num_threads`` says (the 8-agent update's C++ products took as
    long at 2 threads as at 1). With it, the extension's ``GOMP_*`` calls bind to the
    ``libgomp.so.1`` torch has loaded, so both share one thread pool and its thread count.
    Elsewhere (Apple's clang has no ``-fopenmp``) the kernels stay on one thread.
    """
    import torch

    if not sys.platform.startswith("linux"):
        return ()
    if "parallel backend: OpenMP" not in torch.__config__.parallel_info():
        return ()
    return ("-fopenmp",)


# Set to any value to refuse the build (as on a machine without a compiler): tests, benchmarks.
DISABLE_ENV = "TORCHRL_SPARSE_ATTN_NO_CPP"


def extension_name() -> str:
    """The extension's name: a digest of its source, flags and the CPU model it is built for."""
    digest = hashlib.sha256()
    for path in (SOURCE, *HEADERS):
        digest.update(path.read_bytes())
    digest.update(" ".join(CFLAGS + openmp_flags()).encode())
    digest.update(cpu_model().encode())
    return f"torchrl_sparse_attn_chain_{digest.hexdigest()[:12]}"


@functools.lru_cache(maxsize=1)
def load() -> ModuleType | None:
    """The compiled extension (built on first use, then cached on disk), or ``None``.

    ``None`` when ``$TORCHRL_SPARSE_ATTN_NO_CPP`` is set or the build fails (no compiler, no
    ninja, no headers); the failure is reported once as a warning.
    """
    if os.environ.get(DISABLE_ENV):
        return None
    try:
        from torch.utils import cpp_extension

        return cpp_extension.load(
            name=extension_name(),
            sources=[str(SOURCE)],
            extra_cflags=list(CFLAGS + openmp_flags()),
            extra_ldflags=list(openmp_flags()),
            extra_include_paths=[str(CSRC)],
            verbose=False,
        )
    except Exception as exc:  # no compiler, no ninja, a failed build: today's path
        first = str(exc).strip().splitlines()[:1]
        warnings.warn(
            "torchrl_sparse_attn: the fused attention chain's C++ extension could not be built "
            f"({type(exc).__name__}: {first[0] if first else ''}); the critic uses the "
            "unfused path",
            RuntimeWarning,
            stacklevel=2,
        )
        return None


def available() -> bool:
    """Whether the C++ route can run here (building it on first call)."""
    return load() is not None

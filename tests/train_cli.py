"""Running ``train.py`` as a user does, for the end-to-end tests (one torch thread)."""

from __future__ import annotations

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAIN = os.path.join(ROOT, "train.py")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}


def run_train(args, cwd=None, timeout=300) -> subprocess.CompletedProcess:
    """``python train.py *args`` in ``cwd`` (the repository by default), output captured."""
    return subprocess.run(
        [sys.executable, TRAIN, *args],
        cwd=cwd or ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=timeout,
    )

"""Shared test set-up: one torch thread per test process (2-core machines oversubscribe badly)."""

from __future__ import annotations

import os
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)
warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")

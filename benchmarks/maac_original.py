"""The original MAAC code's update (shariqiqbal2810/MAAC), timed in this process beside ours:
the library of ``python -m benchmarks.update --original``.

    git clone https://github.com/shariqiqbal2810/MAAC /tmp/MAAC
    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.update --original /tmp/MAAC --threads 1 2

Nothing of the original is in this repository: ``--original`` names a checkout, whose
``algorithms`` and ``utils`` packages are imported from there. One update is what its
``main.py`` does per update: ``update_critic`` → ``update_policies`` → ``update_all_targets``
on a sample of ``batch`` transitions (``main.py``'s defaults: hidden 128, 4 heads, learning
rates 1e-3, τ = 1e-3, γ = 0.99, reward scale 100), on the same agents' observation and action
sizes as :data:`benchmarks.update.CONFIGS`, timed in turn with ours so that both see the same
machine state.
"""

from __future__ import annotations

import importlib
import subprocess
import sys
import time
import types
from pathlib import Path

import torch

#: the file a checkout of the original code must hold
ENTRY = Path("algorithms") / "attention_sac.py"


class _NoLogger:
    """What ``main.py`` passes (a tensorboardX writer), writing nothing: ``update_policies``
    logs unconditionally, and the critic computes its attention entropies for it, as in
    training."""

    def add_scalar(self, *args, **kwargs) -> None:
        pass

    def add_scalars(self, *args, **kwargs) -> None:
        pass


def load_attention_sac(checkout: str | Path) -> type:
    """``AttentionSAC`` from a checkout of shariqiqbal2810/MAAC.

    Raises:
        FileNotFoundError: ``checkout`` does not hold ``algorithms/attention_sac.py``.
        ImportError: a different ``algorithms`` or ``utils`` package is imported already.
    """
    root = Path(checkout).expanduser().resolve()
    if not (root / ENTRY).is_file():
        raise FileNotFoundError(
            f"--original {checkout}: expected a checkout of shariqiqbal2810/MAAC holding {ENTRY}"
        )
    for name in ("algorithms", "utils"):
        mod = sys.modules.get(name)
        if mod is None:
            continue
        # a package of this checkout (an earlier call's) is no clash; the original's folders
        # have no __init__.py, so a package is told by its __path__
        where = [str(p) for p in getattr(mod, "__path__", [])] or [str(mod.__file__)]
        if not any(Path(p).resolve().is_relative_to(root) for p in where):
            raise ImportError(
                f"--original {checkout}: a package {name!r} from {where[0]} is imported "
                "already; the original's would clash with it"
            )
    for name in ("algorithms", "utils"):
        if name not in sys.modules:
            # the checkout's folders as packages, so that its own `from utils.misc import ...`
            # resolves there, without putting the checkout on the import path
            package = types.ModuleType(name)
            package.__path__ = [str(root / name)]
            sys.modules[name] = package
    return importlib.import_module("algorithms.attention_sac").AttentionSAC


def checkout_commit(checkout: str | Path) -> str | None:
    """The checkout's commit (``git rev-parse HEAD``), or ``None`` where git cannot say."""
    try:
        out = subprocess.run(
            ["git", "-C", str(checkout), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


class OriginalUpdate:
    """One update of the original code on random transitions of ``groups``' agents.

    Args:
        checkout: a checkout of shariqiqbal2810/MAAC.
        groups: ``{group: (n_agents, obs_dim, n_actions)}``, agents in this order.
        batch: transitions per update.
        seed: of the networks and the transitions.

    Calling it runs one update and returns its wall seconds.
    """

    def __init__(self, checkout: str | Path, groups: dict, batch: int, seed: int = 1):
        attention_sac = load_attention_sac(checkout)
        torch.manual_seed(seed)
        sizes = [(obs, act) for n, obs, act in groups.values() for _ in range(n)]
        self.model = attention_sac(
            agent_init_params=[{"num_in_pol": o, "num_out_pol": a} for o, a in sizes],
            sa_size=sizes,
            gamma=0.99,
            tau=0.001,
            pi_lr=0.001,
            q_lr=0.001,
            reward_scale=100.0,
            pol_hidden_dim=128,
            critic_hidden_dim=128,
            attend_heads=4,
        )
        self.model.prep_training(device="cpu")
        gen = torch.Generator().manual_seed(seed)

        def one_hot(a):
            return torch.eye(a)[torch.randint(0, a, (batch,), generator=gen)]

        obs = [torch.randn(batch, o, generator=gen) for o, _ in sizes]
        acs = [one_hot(a) for _, a in sizes]
        rews = [torch.randn(batch, generator=gen) for _ in sizes]
        next_obs = [torch.randn(batch, o, generator=gen) for o, _ in sizes]
        dones = [torch.zeros(batch) for _ in sizes]
        self.sample = (obs, acs, rews, next_obs, dones)
        self._logger = _NoLogger()

    def __call__(self) -> float:
        t = time.perf_counter()
        self.model.update_critic(self.sample, logger=self._logger)
        self.model.update_policies(self.sample, logger=self._logger)
        self.model.update_all_targets()
        return time.perf_counter() - t

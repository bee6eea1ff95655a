"""Collection by Ray workers for :class:`~.trainer.MAACTrainer`: TorchRL's
``Collector(backend="ray")``.

:class:`RayCollection` describes ``workers`` Ray actors, each running a TorchRL ``Collector``
over its own share of the worlds (``make_env(share)``, ``num_envs / workers`` worlds) with its
own copy of the policies. MAAC's schedule is kept: every batch is one step of all the worlds
(the workers' steps joined in world order), and after every round of updates the trainer sends
the new weights, the policies' running BatchNorm statistics included
(``update_policy_weights_()``), so each step is drawn from the policies the serial loop would
use. What differs from the local collector: the workers draw the actions with their own
generators (worker ``w`` seeded ``seed + 1_000_003 (w + 1)`` when it builds its env), so the
trajectories are not the serial ones, and the worlds' random streams live in the workers, so a
checkpoint cannot hold them (a resumed run is not an exact continuation).

"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType

__all__ = ["RayCollection", "WORKER_SEED_STRIDE"]

#: worker ``w`` seeds its generator ``seed + WORKER_SEED_STRIDE * (w + 1)``
WORKER_SEED_STRIDE = 1_000_003
# RayCollector's iterator runs while collected < total_frames: -1 ("no limit", as for the
# local Collector) would end it at once; the trainer's own budget stops the loop
_NO_LIMIT = 2**62


def _seeded_share(make_env: Callable[[int], EnvBase], share: int, seed: int) -> EnvBase:
    """Runs in the Ray worker: its generator seeded, then its share of the worlds built."""
    torch.manual_seed(seed + WORKER_SEED_STRIDE * (share + 1))
    torch.set_num_threads(1)
    return make_env(share)


@dataclass
class RayCollection:
    """How :class:`~.trainer.MAACTrainer` collects through Ray workers.

    Args:
        make_env (callable): ``make_env(share) -> EnvBase``, the ``share``-th worker's worlds
            (a batch of ``num_envs / workers``); picklable, it runs in the worker.
        workers (int): Ray actors, one CPU each. Defaults to ``2``.
        seed (int): the workers' generators: ``seed + 1_000_003 (w + 1)``. Defaults to ``0``.
        ray_init (Mapping): ``ray.init`` keyword arguments, used when Ray is not running yet
            (the driver's ``sys.path`` and one OpenMP thread are given to the workers unless
            ``runtime_env`` is set). Defaults to this machine: a CPU per worker, no dashboard.

    Example:
        >>> collection = RayCollection(lambda share: None, workers=3)
        >>> collection.ray_options()["ray_init_config"]["num_cpus"]
        3
        >>> RayCollection(lambda share: None, workers=0)
        Traceback (most recent call last):
        ...
        ValueError: workers=0: expected an integer >= 1
    """

    make_env: Callable[[int], EnvBase]
    workers: int = 2
    seed: int = 0
    ray_init: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.workers, bool) or not isinstance(self.workers, int):
            raise ValueError(f"workers={self.workers!r}: expected an integer >= 1")
        if self.workers < 1:
            raise ValueError(f"workers={self.workers!r}: expected an integer >= 1")

    def ray_options(self) -> dict:
        """The ``backend_options`` of ``Collector(backend="ray")``."""
        init = {
            "num_cpus": self.workers,
            "include_dashboard": False,
            "object_store_memory": 80 << 20,
            "runtime_env": {
                "env_vars": {
                    "PYTHONPATH": os.pathsep.join(p for p in sys.path if p),
                    "OMP_NUM_THREADS": "1",
                }
            },
            **dict(self.ray_init),
        }
        return {
            "ray_init_config": init,
            "remote_configs": {"num_cpus": 1, "memory": 1 << 30},
            "collector_kwargs": {
                "auto_register_policy_transforms": False,
                # as the local collector: ("collector", "traj_ids") would clash with a group
                # named "collector" (Treasure Collection)
                "track_traj_ids": False,
            },
        }

    def collector(
        self,
        policy: torch.nn.Module,
        *,
        frames_per_batch: int,
        exploration_type: ExplorationType = ExplorationType.RANDOM,
    ):
        """TorchRL's Ray collector: ``frames_per_batch`` frames a batch over all workers."""
        import functools

        from torchrl.collectors import Collector

        if frames_per_batch % self.workers:
            raise ValueError(
                f"frames_per_batch={frames_per_batch} must divide among workers={self.workers}"
            )
        collector = Collector(
            [
                functools.partial(_seeded_share, self.make_env, share, self.seed)
                for share in range(self.workers)
            ],
            policy,
            backend="ray",
            sync=True,  # one step of every world per batch, in world order (MAAC's rounds)
            frames_per_batch=frames_per_batch,
            total_frames=_NO_LIMIT,
            exploration_type=exploration_type,
            storing_device="cpu",
            backend_options=self.ray_options(),
        )
        # The first weight update connects the workers' receivers, and gives up after 60 s:
        # on a loaded machine a worker may still be importing torch by then. Wait for every
        # worker to be built first.
        import ray

        ray.get([worker.__ray_ready__.remote() for worker in collector.remote_collectors])
        collector.update_policy_weights_(policy)
        return collector

"""The worlds of a batched env stepped in worker processes, a share of the worlds each.

:func:`batched_worlds` builds ``len(worlds)`` worlds either in this process (TorchRL's
``SerialEnv``, ``workers=1``) or in ``workers`` processes (TorchRL's ``ParallelEnv``), each
process stepping ``len(worlds) / workers`` of them one after the other in a
:class:`WorldBatch`. The worker envs' batch ``[workers, worlds per worker]`` is flattened back
to ``[len(worlds)]`` (TorchRL's ``BatchSizeTransform``), world ``k`` at index ``k`` as in the
serial env, so the policy, which stays in this process, sees the same batch: with worlds that
draw their randomness from their own seeds, the transitions are the serial env's. Wrap it in
further transforms with ``TransformedEnv(env, transform, auto_unwrap=False)``: TorchRL would
otherwise merge the transforms into one list, where those after the batch merge receive the
workers' unmerged input.

Each :class:`WorldBatch` knows where its worlds sit in the batch (``first``), so that one call
from this process (dispatched to every worker by ``ParallelEnv``) can read or set every world's
random streams: :func:`world_rng_states` and :func:`repeat_world_resets`, what
``envs.torchrl.env_rng_state`` uses for checkpoints.

Example:
    >>> from envs.torchrl import world_seeds
    >>> from envs.external import _make_world
    >>> worlds = [dict(factory="mpe2.simple_spread_v3:parallel_env", kwargs={"N": 2},
    ...                seed=s, group_map=None, device="cpu") for s in world_seeds(0, 4)]
    >>> env = batched_worlds(_make_world, worlds, workers=2, mp_start_method="fork")
    >>> env.batch_size, env.rollout(3)["agent", "observation"].shape
    (torch.Size([4]), torch.Size([4, 3, 2, 12]))
    >>> env.close()
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Optional

from tensordict import TensorDictBase
from torchrl.envs import BatchSizeTransform, EnvBase, ParallelEnv, SerialEnv, TransformedEnv

__all__ = [
    "WorldBatch",
    "batched_worlds",
    "check_workers",
    "repeat_world_resets",
    "world_rng_states",
    "workers_of",
]


def check_workers(workers: Any, num_envs: int) -> int:
    """``workers`` as an int: at least 1 and a divisor of ``num_envs`` (equal shares).

    Raises:
        ValueError: one line naming the value and what was expected.

    Examples:
        >>> check_workers(3, 12)
        3
        >>> check_workers(5, 12)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: workers=5 must divide the 12 worlds into equal shares: expected one of [1, ...]
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers={workers!r}: expected an integer >= 1")
    if num_envs % workers:
        divisors = [d for d in range(1, num_envs + 1) if num_envs % d == 0]
        raise ValueError(
            f"workers={workers} must divide the {num_envs} worlds into equal shares: "
            f"expected one of {divisors}"
        )
    return workers


class WorldBatch(SerialEnv):
    """A worker's share of the worlds, stepped one after the other (a ``SerialEnv``).

    Args:
        make_world (callable): builds one world from one entry of ``worlds``.
        worlds (sequence of dicts): each world's keyword arguments.

    Keyword Args:
        first (int): the index of this share's first world in the whole batch.
            Defaults to ``0``.
        device (str): Defaults to ``"cpu"``.

    Example:
        >>> from envs.torchrl import _make_world
        >>> import torch
        >>> kwargs = dict(name="rover_tower", observation_dtype=torch.float32, device="cpu",
        ...               env_kwargs={})
        >>> share = WorldBatch(_make_world, [dict(kwargs, seed=0), dict(kwargs, seed=1000)],
        ...                    first=2)
        >>> share.reset()["rover", "observation"].shape, share.first
        (torch.Size([2, 4, 13]), 2)
    """

    def __init__(
        self,
        make_world: Callable[..., EnvBase],
        worlds: Sequence[dict],
        *,
        first: int = 0,
        device: str = "cpu",
    ) -> None:
        super().__init__(len(worlds), make_world, create_env_kwargs=list(worlds), device=device)
        self.first = int(first)

    def _started_worlds(self) -> list:
        if self.is_closed:
            self.start()
        return list(self._envs)

    def world_rng_states(self) -> list:
        """Each world's random state before its latest reset (``world.reset_rng_state()``)."""
        return [world.reset_rng_state() for world in self._started_worlds()]

    def repeat_world_resets(self, states: Sequence) -> None:
        """``states`` holds every world of the batch: this share's are from ``first`` on."""
        worlds = self._started_worlds()
        own = list(states)[self.first : self.first + len(worlds)]
        if len(own) != len(worlds):
            raise ValueError(
                f"states hold {len(states)} worlds: too few for worlds {self.first}.."
                f"{self.first + len(worlds) - 1}"
            )
        for world, state in zip(worlds, own):
            world.repeat_reset(state)


def _world_batch(make_world, worlds, first, device) -> WorldBatch:
    # module-level so that every start method can send it to the workers
    return WorldBatch(make_world, worlds, first=first, device=device)


def _merge_workers(data: TensorDictBase) -> TensorDictBase:
    """``[workers, worlds per worker]`` -> ``[worlds]`` (data and specs alike)."""
    return data.flatten(0, 1)


def batched_worlds(
    make_world: Callable[..., EnvBase],
    worlds: Sequence[dict],
    *,
    workers: int = 1,
    device: str = "cpu",
    mp_start_method: Optional[str] = None,
) -> EnvBase:
    """``len(worlds)`` worlds as one env of batch size ``[len(worlds)]``.

    Args:
        make_world (callable): builds one world from one entry of ``worlds``; module-level (a
            worker process receives it by pickling).
        worlds (sequence of dicts): each world's keyword arguments, in batch order.

    Keyword Args:
        workers (int): ``1``: a ``SerialEnv`` in this process; more: a ``ParallelEnv`` of that
            many processes, ``len(worlds) / workers`` worlds each. Defaults to ``1``.
        device (str): Defaults to ``"cpu"``.
        mp_start_method (str, optional): the workers' start method (``"fork"`` starts them in
            a fraction of the time of TorchRL's default, ``"spawn"``). Defaults to ``None``.

    Raises:
        ValueError: ``workers`` does not divide the worlds into equal shares, or a start
            method is given without workers.
    """
    worlds = list(worlds)
    workers = check_workers(workers, len(worlds))
    if workers == 1:
        if mp_start_method is not None:
            raise ValueError(
                f"mp_start_method={mp_start_method!r} needs worker processes (workers > 1)"
            )
        return SerialEnv(len(worlds), make_world, create_env_kwargs=worlds, device=device)
    share = len(worlds) // workers
    processes = ParallelEnv(
        workers,
        _world_batch,
        create_env_kwargs=[
            dict(
                make_world=make_world,
                worlds=worlds[w * share : (w + 1) * share],
                first=w * share,
                device=device,
            )
            for w in range(workers)
        ],
        device=device,
        mp_start_method=mp_start_method,
    )
    return TransformedEnv(processes, BatchSizeTransform(reshape_fn=_merge_workers))


def workers_of(env: EnvBase) -> Optional[ParallelEnv]:
    """The ``ParallelEnv`` of :func:`batched_worlds` under ``env`` (through transforms, nested
    ones included), else ``None``."""
    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    if not isinstance(base, ParallelEnv):
        return None
    makers = base.create_env_fn if isinstance(base.create_env_fn, list) else [base.create_env_fn]
    return base if all(make is _world_batch for make in makers) else None


def world_rng_states(processes: ParallelEnv) -> list:
    """Every world's random state before its latest reset, in batch order."""
    if processes.is_closed:
        processes.start()
    shares = processes.world_rng_states()  # dispatched to every worker, in worker order
    return [state for share in shares for state in share]


def repeat_world_resets(processes: ParallelEnv, states: Sequence) -> None:
    """Make every world's next reset repeat the one recorded in ``states`` (batch order)."""
    if processes.is_closed:
        processes.start()
    processes.repeat_world_resets(list(states))

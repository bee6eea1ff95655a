# Copyright (c) torchrl-sparse-attn contributors.
#
# This source code is licensed under the MIT license.
"""Replay-buffer pieces for MAAC: per-agent reward standardization over the stored data."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.utils import unravel_key
from torchrl.data import (
    LazyTensorStorage,
    RandomSampler,
    RoundRobinWriter,
    TensorDictReplayBuffer,
)
from torchrl.data.replay_buffers.storages import Storage
from torchrl.envs.transforms import Transform

__all__ = ["RewardStandardization", "make_standardized_replay_buffer"]


def _group_reward_keys(groups: Sequence[str], reward_key: NestedKey) -> list[NestedKey]:
    reward_key = unravel_key(reward_key)
    if not isinstance(reward_key, tuple):
        reward_key = (reward_key,)
    return [unravel_key(("next", group, *reward_key)) for group in groups]


def _batch_moments(x: torch.Tensor, n_dims: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and sum of squared deviations over the leading ``n_dims`` dims, two-pass."""
    dims = tuple(range(n_dims))
    mean = x.mean(dims)
    m2 = (x - mean).square().sum(dims)
    return mean, m2


class RewardStandardization(Transform):
    """Standardizes rewards per agent by the mean and std of everything stored in the buffer.

    MAAC (Iqbal & Sha, 2019, https://arxiv.org/abs/1810.02912) samples its replay buffer with
    ``norm_rews=True``: at every sample, the reward of agent ``i`` is replaced by
    ``(r_i - mean_i) / std_i``, where ``mean_i`` and ``std_i`` (population std, as
    ``numpy.std``) run over *all* rewards of agent ``i`` currently stored in the buffer, not
    over the sampled batch. This transform does the same for a TorchRL replay buffer without
    rescanning the storage: the inverse pass (run by :meth:`~torchrl.data.ReplayBuffer.extend`
    and :meth:`~torchrl.data.ReplayBuffer.add`) folds every written batch into running
    float64 moments, and removes the batch it evicts; the forward pass (run by
    :meth:`~torchrl.data.ReplayBuffer.sample`) only applies the current moments.

    The evicted rewards are known because the transform keeps a float64 ring of the stored
    rewards with the same capacity and the same first-in-first-out order as a
    :class:`~torchrl.data.RoundRobinWriter` on a one-dimensional storage, which is what the
    buffer holds then (MAAC's buffer is the same: the latest ``capacity`` transitions).
    The ring costs ``capacity × n_agents`` doubles per group, small next to the observations.
    Moments are merged and removed with Chan et al.'s pairwise formulas, and recomputed
    exactly from the ring once every ``capacity`` written elements so that rounding cannot
    drift over a long run (amortized constant cost per element).

    Statistics are per entry of the reward's trailing shape: for a group reward of shape
    ``[*B, n_agents, 1]`` they have shape ``[n_agents, 1]`` and reduce over all batch
    dimensions of the written data. Each group has its own statistics.

    Args:
        capacity (int): the number of elements the storage holds, i.e. its ``max_size``
            along the first dimension. Must match the buffer's storage; use
            :func:`make_standardized_replay_buffer` to build both together.

    Keyword Args:
        groups (sequence of str, optional): agent groups; the reward keys are then
            ``("next", group, "reward")``. Exclusive with ``reward_keys``.
        reward_keys (sequence of NestedKey, optional): the reward keys themselves.
            Exclusive with ``groups``; one of the two must be given.
        out_keys (sequence of NestedKey, optional): where the standardized rewards are
            written on sample. Defaults to the reward keys (rewards are replaced, as in MAAC).
        eps (float, optional): lower bound on the std used as the divisor, so that constant
            rewards give zeros instead of NaN (MAAC divides by the raw std). Identical to
            MAAC whenever the std exceeds ``eps``. Defaults to ``1e-8``.

    .. note:: The statistics follow what is *written through this buffer*. Emptying the
        buffer with :meth:`~torchrl.data.ReplayBuffer.empty` does not reach the transform:
        call :meth:`clear` as well. Writers other than round-robin (e.g.
        :class:`~torchrl.data.TensorDictMaxValueWriter`) and multi-dimensional storages do
        not evict in first-in-first-out order and are not supported.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(6),
        ...     transform=RewardStandardization(6, groups=["rover"]),
        ...     batch_size=4,
        ... )
        >>> reward = torch.arange(8.0).view(4, 2, 1)  # 4 transitions, 2 agents
        >>> _ = rb.extend(TensorDict({("next", "rover", "reward"): reward}, batch_size=[4]))
        >>> rb.transform[0].loc.squeeze(-1)
        tensor([3., 4.], dtype=torch.float64)
        >>> rb.sample()["next", "rover", "reward"].shape
        torch.Size([4, 2, 1])
    """

    # The moments follow the writes made in this process: a buffer shared across processes
    # would write behind the transform's back, so TorchRL must refuse to share it.
    requires_shared_write_state = True

    def __init__(
        self,
        capacity: int,
        *,
        groups: Sequence[str] | None = None,
        reward_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        eps: float = 1e-8,
    ) -> None:
        if not isinstance(capacity, int) or isinstance(capacity, bool) or capacity < 1:
            raise ValueError(f"capacity must be a positive int, got {capacity!r}")
        if (groups is None) == (reward_keys is None):
            raise ValueError("Pass exactly one of `groups` and `reward_keys`")
        if groups is not None:
            if isinstance(groups, str):
                raise ValueError(
                    f"groups must be a sequence of group names, got the string {groups!r}"
                )
            reward_keys = _group_reward_keys(groups, "reward")
        reward_keys = [unravel_key(key) for key in reward_keys]
        if not reward_keys:
            raise ValueError("At least one reward key is needed")
        if len(set(reward_keys)) != len(reward_keys):
            raise ValueError(f"Duplicate reward keys: {reward_keys}")
        if out_keys is None:
            out_keys = list(reward_keys)
        out_keys = [unravel_key(key) for key in out_keys]
        if len(out_keys) != len(reward_keys):
            raise ValueError(
                f"out_keys must have one key per reward key, got {len(out_keys)} for "
                f"{len(reward_keys)}"
            )
        if not eps >= 0:
            raise ValueError(f"eps must be >= 0, got {eps}")
        super().__init__(in_keys=reward_keys, out_keys=out_keys, in_keys_inv=[], out_keys_inv=[])
        self.capacity = capacity
        self.eps = float(eps)
        # Scalars as buffers so that state_dict/load_state_dict carry them.
        self.register_buffer("_cursor", torch.zeros((), dtype=torch.long))
        self.register_buffer("_filled", torch.zeros((), dtype=torch.long))
        self.register_buffer("_since_refresh", torch.zeros((), dtype=torch.long))
        # Per-key tensors are allocated on the first write, once the shapes are known.
        for i in range(len(reward_keys)):
            for name in self._lazy_names(i):
                self.register_buffer(name, None)

    @staticmethod
    def _lazy_names(i: int) -> tuple[str, str, str]:
        return f"_ring_{i}", f"_mean_{i}", f"_m2_{i}"

    def _get(self, kind: str, i: int) -> torch.Tensor | None:
        return getattr(self, f"_{kind}_{i}")

    @property
    def reward_keys(self) -> list[NestedKey]:
        """The reward keys read on write and standardized on sample."""
        return list(self.in_keys)

    def __len__(self) -> int:
        """The number of elements currently accounted for (the storage's length)."""
        return int(self._filled)

    def _check_started(self) -> None:
        if int(self._filled) == 0:
            raise RuntimeError(
                "RewardStandardization has seen no data: extend the buffer through this "
                "transform before sampling"
            )

    def _count(self, i: int) -> int:
        ring = self._get("ring", i)
        inner = ring[0, ...].numel() // self._get("mean", i).numel()
        return int(self._filled) * inner

    @property
    def loc(self) -> torch.Tensor:
        """Mean of the stored rewards of the first reward key (float64, trailing shape)."""
        self._check_started()
        return self._get("mean", 0).clone()

    @property
    def scale(self) -> torch.Tensor:
        """Population std of the stored rewards of the first reward key (float64)."""
        return self.stats(self.reward_keys[0])[1]

    def stats(self, key: NestedKey) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and population std (float64) of the stored rewards under ``key``.

        Args:
            key (NestedKey): one of :attr:`reward_keys`.

        Returns:
            ``(mean, std)``, each of the reward's trailing shape (``[n_agents, 1]``).
        """
        i = self._index(key)
        self._check_started()
        var = (self._get("m2", i) / self._count(i)).clamp_min(0)
        return self._get("mean", i).clone(), var.sqrt()

    def _index(self, key: NestedKey) -> int:
        key = unravel_key(key)
        try:
            return self.reward_keys.index(key)
        except ValueError:
            raise ValueError(
                f"Unknown reward key {key!r}; known keys: {self.reward_keys}"
            ) from None

    def clear(self) -> None:
        """Forgets everything written so far (call it with ``rb.empty()``)."""
        self._cursor.zero_()
        self._filled.zero_()
        self._since_refresh.zero_()
        for i in range(len(self.reward_keys)):
            for name in self._lazy_names(i):
                setattr(self, name, None)

    # Checkpoints ---------------------------------------------------------------------

    def storage_derived_state(self) -> list[str]:
        """The state entries a checkpoint may leave out: each reward ring copies the rewards
        the buffer's storage holds (row ``k`` of the ring is row ``k`` of the storage, both
        written round-robin from 0), so :meth:`derived_state_from_storage` rebuilds it."""
        return [self._lazy_names(i)[0] for i in range(len(self.reward_keys))]

    def derived_state_from_storage(self, storage) -> dict[str, torch.Tensor]:
        """The reward rings rebuilt from a restored storage (rows past the filled ones zero)."""
        filled = int(self._filled)
        out = {}
        for i, key in enumerate(self.reward_keys):
            stored = storage._storage.get(key)
            ring = stored.to(torch.float64)
            ring[filled:] = 0.0
            out[self._lazy_names(i)[0]] = ring
        return out

    # Writing -------------------------------------------------------------------------

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_dims = tensordict.batch_dims
        # `add` writes a single element with an empty batch size; treat it as a batch of one.
        data = tensordict.unsqueeze(0) if batch_dims == 0 else tensordict
        n_new = data.batch_size[0]
        if n_new == 0:
            return tensordict
        if n_new > self.capacity:
            raise ValueError(
                f"A single write of {n_new} elements exceeds the capacity {self.capacity}: "
                "the storage would receive duplicate indices and its contents are undefined"
            )
        values = []
        for key in self.reward_keys:
            value = data.get(key, None)
            if value is None:
                raise KeyError(
                    f"RewardStandardization: reward key {key!r} not found in the data written "
                    f"to the buffer (keys: {list(data.keys(True, True))})"
                )
            values.append(value)
        cursor = int(self._cursor)
        filled = int(self._filled)
        index = torch.arange(cursor, cursor + n_new) % self.capacity
        # Slots below `filled` hold data: the round-robin cursor fills [0, capacity) in order.
        evicted = index[index < filled]
        for i, value in enumerate(values):
            self._write_key(i, value, index, evicted, data.batch_dims)
        self._cursor.fill_((cursor + n_new) % self.capacity)
        self._filled.fill_(min(filled + n_new, self.capacity))
        self._since_refresh.add_(n_new)
        if int(self._since_refresh) >= self.capacity:
            self._refresh()
        return tensordict

    def _write_key(
        self,
        i: int,
        value: torch.Tensor,
        index: torch.Tensor,
        evicted: torch.Tensor,
        batch_dims: int,
    ) -> None:
        ring, mean, m2 = (self._get(kind, i) for kind in ("ring", "mean", "m2"))
        if ring is None:
            ring = torch.zeros(
                (self.capacity, *value.shape[1:]), dtype=torch.float64, device=value.device
            )
            mean = torch.zeros(value.shape[batch_dims:], dtype=torch.float64, device=value.device)
            m2 = torch.zeros_like(mean)
        elif value.shape[1:] != ring.shape[1:]:
            raise ValueError(
                f"Reward {self.reward_keys[i]!r} has per-element shape {tuple(value.shape[1:])}, "
                f"but earlier writes had {tuple(ring.shape[1:])}"
            )
        value = value.to(device=ring.device, dtype=torch.float64)
        index = index.to(ring.device)
        evicted = evicted.to(ring.device)
        inner = ring[0, ...].numel() // mean.numel()
        count = int(self._filled) * inner
        if evicted.numel():
            old = ring[evicted]
            n_old = evicted.numel() * inner
            mean, m2, count = self._remove(mean, m2, count, *_batch_moments(old, batch_dims), n_old)
        n_new = value.shape[0] * inner
        mean, m2, count = self._merge(mean, m2, count, *_batch_moments(value, batch_dims), n_new)
        ring[index] = value
        setattr(self, f"_ring_{i}", ring)
        setattr(self, f"_mean_{i}", mean)
        setattr(self, f"_m2_{i}", m2)

    @staticmethod
    def _merge(mean, m2, count, mean_b, m2_b, count_b):
        total = count + count_b
        delta = mean_b - mean
        mean = mean + delta * (count_b / total)
        m2 = m2 + m2_b + delta.square() * (count * count_b / total)
        return mean, m2, total

    @staticmethod
    def _remove(mean, m2, count, mean_b, m2_b, count_b):
        rest = count - count_b
        if rest == 0:
            return torch.zeros_like(mean), torch.zeros_like(m2), 0
        # The inverse of `_merge`: solve its two equations for the remaining part.
        mean_rest = (mean * count - mean_b * count_b) / rest
        delta = mean_b - mean_rest
        m2 = m2 - m2_b - delta.square() * (rest * count_b / count)
        return mean_rest, m2.clamp_min(0), rest

    def _refresh(self) -> None:
        filled = int(self._filled)
        for i in range(len(self.reward_keys)):
            ring = self._get("ring", i)
            batch_dims = ring.ndim - self._get("mean", i).ndim
            mean, m2 = _batch_moments(ring[:filled], batch_dims)
            setattr(self, f"_mean_{i}", mean)
            setattr(self, f"_m2_{i}", m2)
        self._since_refresh.zero_()

    # Sampling ------------------------------------------------------------------------

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Replaces the rewards of a sampled batch by their standardized values."""
        self._check_started()
        for i, (in_key, out_key) in enumerate(zip(self.in_keys, self.out_keys)):
            reward = tensordict.get(in_key, None)
            if reward is None:
                raise KeyError(f"RewardStandardization: {in_key!r} not found in the sampled data")
            mean, std = self.stats(in_key)
            std = std.clamp_min(self.eps) if self.eps > 0 else std
            out = (reward.to(mean.device, torch.float64) - mean) / std
            tensordict.set(out_key, out.to(device=reward.device, dtype=reward.dtype))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "RewardStandardization is a replay-buffer transform: append it to a replay buffer, "
            "not to an environment"
        )

    # Checkpointing -------------------------------------------------------------------

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):
        # The per-key tensors are allocated lazily; give them the checkpoint's shapes first so
        # that a fresh transform can load a checkpoint (and a used one can load a fresh one).
        for i in range(len(self.reward_keys)):
            for name in self._lazy_names(i):
                saved = state_dict.get(prefix + name)
                if saved is None:
                    setattr(self, name, None)
                else:
                    setattr(self, name, torch.empty_like(saved))
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(capacity={self.capacity}, "
            f"reward_keys={self.reward_keys}, filled={int(self._filled)})"
        )


def make_standardized_replay_buffer(
    capacity: int,
    *,
    groups: Sequence[str] | None = None,
    reward_keys: Sequence[NestedKey] | None = None,
    batch_size: int | None = None,
    storage: Storage | None = None,
    eps: float = 1e-8,
    **kwargs,
) -> TensorDictReplayBuffer:
    """A :class:`~torchrl.data.TensorDictReplayBuffer` with MAAC's reward standardization.

    Uniform sampling with replacement (MAAC's ``np.random.choice(..., replace=True)``),
    round-robin writing, and a :class:`RewardStandardization` whose capacity matches the
    storage's.

    Args:
        capacity (int): the number of transitions kept.

    Keyword Args:
        groups (sequence of str, optional): agent groups, see :class:`RewardStandardization`.
        reward_keys (sequence of NestedKey, optional): explicit reward keys instead of groups.
        batch_size (int, optional): the default sample size.
        storage (Storage, optional): a one-dimensional storage of ``max_size == capacity``.
            Defaults to ``LazyTensorStorage(capacity)``.
        eps (float, optional): see :class:`RewardStandardization`. Defaults to ``1e-8``.
        **kwargs: passed on to :class:`~torchrl.data.TensorDictReplayBuffer` (not ``writer``,
            ``sampler`` or ``transform``).

    Returns:
        the replay buffer; its transform is ``rb.transform[0]``.

    Examples:
        >>> rb = make_standardized_replay_buffer(100, groups=["agents"], batch_size=8)
        >>> rb.transform[0].reward_keys
        [('next', 'agents', 'reward')]
    """
    for name in ("writer", "sampler", "transform", "transform_factory"):
        if name in kwargs:
            raise ValueError(f"make_standardized_replay_buffer sets `{name}` itself")
    if storage is None:
        storage = LazyTensorStorage(capacity)
    if getattr(storage, "ndim", 1) != 1:
        raise ValueError("Reward standardization needs a one-dimensional storage (ndim=1)")
    if storage.max_size != capacity:
        raise ValueError(
            f"The storage holds {storage.max_size} elements but capacity={capacity}: the "
            "standardization would evict different transitions than the storage"
        )
    transform = RewardStandardization(capacity, groups=groups, reward_keys=reward_keys, eps=eps)
    return TensorDictReplayBuffer(
        storage=storage,
        writer=RoundRobinWriter(),
        sampler=RandomSampler(),
        transform=transform,
        batch_size=batch_size,
        **kwargs,
    )

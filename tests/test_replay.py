"""Tests for MAAC's per-agent reward standardization over the replay buffer."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ListStorage, TensorDictReplayBuffer

from torchrl_sparse_attn.replay import RewardStandardization, make_standardized_replay_buffer

GROUPS = {"rover": 3, "tower": 2}


def _batch(n, generator, offset=0.0, scale=1.0, inner=()):
    data = {}
    for group, n_agents in GROUPS.items():
        shape = (n, *inner, n_agents, 1)
        reward = torch.randn(shape, generator=generator) * scale + offset
        # Different per-agent means, so that a statistic pooled over agents would be caught.
        reward = reward + torch.arange(n_agents, dtype=torch.float32).view(n_agents, 1)
        data[("next", group, "reward")] = reward
        data[(group, "observation")] = torch.randn((n, *inner, n_agents, 4), generator=generator)
    return TensorDict(data, batch_size=[n, *inner])


class _MAACStyleBuffer:
    """An independent numpy model of MAAC's buffer: latest `capacity` rows, np.mean/np.std."""

    def __init__(self, capacity):
        self.capacity = capacity
        self.rows = {
            group: np.zeros((capacity, n, 1), dtype=np.float64) for group, n in GROUPS.items()
        }
        self.cursor = 0
        self.filled = 0

    def push(self, td):
        n = td.batch_size[0]
        for group in GROUPS:
            new = td["next", group, "reward"].double().numpy()
            if self.cursor + n > self.capacity:
                # Move the tail to the front so that the oldest rows are the ones overwritten.
                shift = self.capacity - self.cursor
                self.rows[group] = np.roll(self.rows[group], shift, axis=0)
            start = 0 if self.cursor + n > self.capacity else self.cursor
            self.rows[group][start : start + n] = new
        if self.cursor + n > self.capacity:
            self.cursor, self.filled = n, self.capacity
        else:
            self.cursor += n
            self.filled = min(self.capacity, self.filled + n)
        if self.cursor == self.capacity:
            self.cursor = 0

    def stats(self, group):
        rows = self.rows[group][: self.filled]
        return rows.mean(0), rows.std(0)


def _storage_stats(rb, group):
    stored = rb.storage[: len(rb.storage)]["next", group, "reward"].double()
    flat = stored.reshape(-1, *stored.shape[-2:])
    return flat.mean(0), flat.std(0, unbiased=False)


def test_matches_full_recomputation_after_wraparound():
    generator = torch.Generator().manual_seed(0)
    capacity = 37
    rb = make_standardized_replay_buffer(capacity, groups=list(GROUPS), batch_size=64)
    transform = rb.transform[0]
    maac = _MAACStyleBuffer(capacity)
    written = 0
    for step in range(40):
        n = int(torch.randint(1, 15, (1,), generator=generator))
        td = _batch(n, generator, offset=3.0 * step, scale=1.0 + step % 4)
        rb.extend(td)
        maac.push(td)
        written += n
        assert len(transform) == len(rb)
        for group in GROUPS:
            mean, std = transform.stats(("next", group, "reward"))
            ref_mean, ref_std = _storage_stats(rb, group)
            torch.testing.assert_close(mean, ref_mean, rtol=1e-10, atol=1e-10)
            torch.testing.assert_close(std, ref_std, rtol=1e-10, atol=1e-10)
            maac_mean, maac_std = maac.stats(group)
            np.testing.assert_allclose(mean.numpy(), maac_mean, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(std.numpy(), maac_std, rtol=1e-10, atol=1e-10)
    assert len(rb) == capacity and written > 5 * capacity

    sample, info = rb.sample(return_info=True)
    raw = rb.storage[info["index"]]
    for group in GROUPS:
        ref_mean, ref_std = _storage_stats(rb, group)
        expected = ((raw["next", group, "reward"].double() - ref_mean) / ref_std).float()
        torch.testing.assert_close(sample["next", group, "reward"], expected, rtol=1e-5, atol=1e-5)
        # Other entries pass through and the storage keeps the raw rewards.
        torch.testing.assert_close(sample[group, "observation"], raw[group, "observation"])
    assert not torch.allclose(raw["next", "rover", "reward"], sample["next", "rover", "reward"])


def test_moments_exact_between_refreshes():
    # With capacity 1000 and small writes no refresh happens for a long stretch, so the
    # removal formula alone must track the storage across the wrap.
    generator = torch.Generator().manual_seed(1)
    capacity = 1000
    rb = make_standardized_replay_buffer(capacity, groups=list(GROUPS))
    transform = rb.transform[0]
    for _ in range(8):
        rb.extend(_batch(150, generator, offset=50.0))
    assert len(rb) == capacity and 0 < int(transform._since_refresh) < capacity
    for group in GROUPS:
        mean, std = transform.stats(("next", group, "reward"))
        ref_mean, ref_std = _storage_stats(rb, group)
        torch.testing.assert_close(mean, ref_mean, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(std, ref_std, rtol=1e-9, atol=1e-12)


def test_large_offset_is_stable_over_many_wraps():
    generator = torch.Generator().manual_seed(2)
    capacity = 64
    rb = make_standardized_replay_buffer(capacity, groups=list(GROUPS))
    transform = rb.transform[0]
    for _ in range(300):
        rb.extend(
            _batch(
                int(torch.randint(1, 20, (1,), generator=generator)),
                generator,
                offset=1e5,
                scale=1e-2,
            )
        )
    for group in GROUPS:
        _, std = transform.stats(("next", group, "reward"))
        _, ref_std = _storage_stats(rb, group)
        torch.testing.assert_close(std, ref_std, rtol=1e-6, atol=0)


def test_batched_elements_and_single_adds():
    # A one-dimensional storage of [T]-shaped elements: the statistics pool over T as well.
    generator = torch.Generator().manual_seed(3)
    capacity = 9
    rb = make_standardized_replay_buffer(capacity, groups=list(GROUPS))
    transform = rb.transform[0]
    for n in (4, 3, 5, 2, 6):
        rb.extend(_batch(n, generator, inner=(5,), offset=n))
        for group in GROUPS:
            mean, std = transform.stats(("next", group, "reward"))
            ref_mean, ref_std = _storage_stats(rb, group)
            assert mean.shape == (GROUPS[group], 1)
            torch.testing.assert_close(mean, ref_mean)
            torch.testing.assert_close(std, ref_std)

    rb = make_standardized_replay_buffer(4, groups=list(GROUPS))
    transform = rb.transform[0]
    for i in range(7):
        rb.add(_batch(1, generator, offset=float(i))[0])
        for group in GROUPS:
            mean, std = transform.stats(("next", group, "reward"))
            ref_mean, ref_std = _storage_stats(rb, group)
            torch.testing.assert_close(mean, ref_mean)
            torch.testing.assert_close(std, ref_std)
    assert len(transform) == len(rb) == 4


def test_composes_with_plain_buffer_and_custom_keys():
    generator = torch.Generator().manual_seed(4)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=6)
    rb.append_transform(
        RewardStandardization(
            10,
            reward_keys=[("next", "rover", "reward")],
            out_keys=[("next", "rover", "std_reward")],
        )
    )
    rb.extend(_batch(8, generator))
    sample, info = rb.sample(return_info=True)
    raw = rb.storage[info["index"]]["next", "rover", "reward"]
    torch.testing.assert_close(sample["next", "rover", "reward"], raw)
    ref_mean, ref_std = _storage_stats(rb, "rover")
    torch.testing.assert_close(
        sample["next", "rover", "std_reward"], ((raw.double() - ref_mean) / ref_std).float()
    )
    # Only the configured group is standardized.
    torch.testing.assert_close(
        sample["next", "tower", "reward"], rb.storage[info["index"]]["next", "tower", "reward"]
    )


def test_state_dict_roundtrip():
    generator = torch.Generator().manual_seed(5)
    rb = make_standardized_replay_buffer(20, groups=list(GROUPS))
    for n in (7, 9, 8):
        rb.extend(_batch(n, generator))
    state = rb.state_dict()
    restored = make_standardized_replay_buffer(20, groups=list(GROUPS))
    restored.load_state_dict(state)
    fresh = RewardStandardization(20, groups=list(GROUPS))
    fresh.load_state_dict(rb.transform[0].state_dict())
    more = _batch(11, generator)
    for buffer in (rb, restored):
        buffer.extend(more)
    fresh.inv(more)
    for group in GROUPS:
        key = ("next", group, "reward")
        mean, std = rb.transform[0].stats(key)
        for other in (restored.transform[0], fresh):
            other_mean, other_std = other.stats(key)
            torch.testing.assert_close(other_mean, mean, rtol=0, atol=0)
            torch.testing.assert_close(other_std, std, rtol=0, atol=0)
        ref_mean, ref_std = _storage_stats(restored, group)
        torch.testing.assert_close(mean, ref_mean)
    # Loading an empty transform's state resets a used one.
    used = rb.transform[0]
    used.load_state_dict(RewardStandardization(20, groups=list(GROUPS)).state_dict())
    assert len(used) == 0


def test_constant_rewards_give_zeros_and_clear():
    transform = RewardStandardization(5, groups=["rover"])
    td = TensorDict({("next", "rover", "reward"): torch.full((4, 3, 1), 2.0)}, batch_size=[4])
    transform.inv(td)
    out = transform(td.clone())
    assert torch.equal(out["next", "rover", "reward"], torch.zeros(4, 3, 1))
    transform.clear()
    assert len(transform) == 0
    with pytest.raises(RuntimeError, match="seen no data"):
        transform(td.clone())


def test_bad_input():
    with pytest.raises(ValueError, match="capacity"):
        RewardStandardization(0, groups=["a"])
    with pytest.raises(ValueError, match="exactly one"):
        RewardStandardization(5)
    with pytest.raises(ValueError, match="exactly one"):
        RewardStandardization(5, groups=["a"], reward_keys=[("next", "a", "reward")])
    with pytest.raises(ValueError, match="sequence of group names"):
        RewardStandardization(5, groups="a")
    with pytest.raises(ValueError, match="one key per reward key"):
        RewardStandardization(5, groups=["a", "b"], out_keys=["x"])
    with pytest.raises(ValueError, match="eps"):
        RewardStandardization(5, groups=["a"], eps=-1.0)
    transform = RewardStandardization(5, groups=["a"])
    with pytest.raises(KeyError, match="not found"):
        transform.inv(TensorDict({("next", "b", "reward"): torch.zeros(2, 1, 1)}, batch_size=[2]))
    with pytest.raises(ValueError, match="exceeds the capacity"):
        transform.inv(TensorDict({("next", "a", "reward"): torch.zeros(6, 1, 1)}, batch_size=[6]))
    transform.inv(TensorDict({("next", "a", "reward"): torch.zeros(2, 1, 1)}, batch_size=[2]))
    with pytest.raises(ValueError, match="per-element shape"):
        transform.inv(TensorDict({("next", "a", "reward"): torch.zeros(2, 3, 1)}, batch_size=[2]))
    with pytest.raises(ValueError, match="Unknown reward key"):
        transform.stats(("next", "b", "reward"))
    with pytest.raises(ValueError, match="holds 7 elements"):
        make_standardized_replay_buffer(5, groups=["a"], storage=LazyTensorStorage(7))
    with pytest.raises(ValueError, match="sets `sampler`"):
        make_standardized_replay_buffer(5, groups=["a"], sampler=None)
    with pytest.raises(ValueError, match="one-dimensional"):
        make_standardized_replay_buffer(5, groups=["a"], storage=LazyTensorStorage(5, ndim=2))
    # A ListStorage of the right size is accepted: the transform only needs FIFO order.
    make_standardized_replay_buffer(5, groups=["a"], storage=ListStorage(5))


if __name__ == "__main__":
    pytest.main([__file__, "-q"])

"""training.collection: MAAC's trainer collecting through TorchRL's Ray collector (two CPU
workers): every step of every world stored, and the workers' policies those of the trainer
after each round of updates (weights and BatchNorm statistics)."""

from __future__ import annotations

import functools
import importlib.util

import pytest
import torch
from torchrl.envs import SerialEnv

from torchrl_sparse_attn import MAACLoss, SparseAttentionCritic, make_maac_actor
from torchrl_sparse_attn.testing import make_random_teams_env
from torchrl_sparse_attn.training.collection import RayCollection
from torchrl_sparse_attn.training.schedule import MAACSchedule
from torchrl_sparse_attn.training.trainer import Intervals, MAACTrainer

pytestmark = [
    pytest.mark.skipif(
        importlib.util.find_spec("ray") is None, reason="ray is not installed (the ray extra)"
    ),
    # a Ray cluster's workers must not starve: run alone, after the parallel part
    pytest.mark.solo,
]
LENGTH = 5


def share_env(share: int, worlds: int = 1):
    """A Ray worker's worlds (module-level: the worker imports it)."""
    return SerialEnv(
        worlds,
        functools.partial(make_random_teams_env, max_cycles=LENGTH),
        create_env_kwargs=[{"seed": 1000 * (share * worlds + k)} for k in range(worlds)],
    )


def test_ray_workers_collect_every_world_with_the_trainers_policies():
    torch.manual_seed(0)
    probe = make_random_teams_env()
    critic = SparseAttentionCritic.from_env(probe, hidden_dim=8, n_heads=2, return_attention=True)
    actor = make_maac_actor(probe, hidden_dim=8)
    schedule = MAACSchedule(
        episodes=8, episode_length=LENGTH, num_envs=4, batch_size=8, steps_per_update=12
    )
    trainer = MAACTrainer(
        SerialEnv(4, functools.partial(make_random_teams_env, max_cycles=LENGTH)),
        MAACLoss(actor, critic),
        schedule,
        buffer_size=100,
        intervals=Intervals(log_every_episodes=4),
        collection=RayCollection(functools.partial(share_env, worlds=2), workers=2, seed=3),
    )
    seen = []
    trainer.register_op(
        "batch_process", lambda batch: seen.append((trainer.counters["update_rounds"], batch))
    )
    row = trainer.train()
    c = trainer.counters
    assert row["episodes"] == 8 and trainer.finished
    assert c["transitions"] == 40 and len(trainer.replay_buffer) == 40 and c["updates"] > 0
    assert len(seen) == 10 and all(batch.shape == (4,) for _, batch in seen)  # worlds joined
    # the steps collected after the last round of updates: drawn by the workers from the
    # trainer's final policies (running BatchNorm statistics included)
    last = [batch.reshape(-1) for rounds, batch in seen if rounds == c["update_rounds"]]
    assert last and c["update_rounds"] > 0
    actor.eval()
    groups = critic.group_names
    for batch in last:
        with torch.no_grad():
            mine = actor(batch.select(*[(g, "observation") for g in groups]).clone())
        for group in groups:
            assert torch.allclose(mine[group, "logits"], batch[group, "logits"], atol=1e-6)


def test_env_streams_and_ray_workers_are_refused_together():
    probe = make_random_teams_env()
    critic = SparseAttentionCritic.from_env(probe, hidden_dim=8, n_heads=2, return_attention=True)
    loss = MAACLoss(make_maac_actor(probe, hidden_dim=8), critic)
    schedule = MAACSchedule(episodes=2, episode_length=LENGTH, num_envs=2, batch_size=4)
    with pytest.raises(ValueError, match="the Ray workers hold the worlds' random streams"):
        MAACTrainer(
            SerialEnv(2, functools.partial(make_random_teams_env, max_cycles=LENGTH)),
            loss,
            schedule,
            buffer_size=10,
            env_streams=(lambda env: [], lambda env, state: None),
            collection=RayCollection(share_env, workers=2),
        )

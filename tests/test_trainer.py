"""Unit tests of the trainer's pieces: policy groups, schedule, episode checks, checkpoints."""

from __future__ import annotations

import pytest
import torch

from envs.torchrl import make_torchrl_env
from torchrl_sparse_attn import MAACLoss, SparseAttentionCritic, make_maac_actor
from torchrl_sparse_attn.trainer import MAACSchedule, MAACTrainer


@pytest.mark.parametrize(
    "field,value", [("episodes", 0), ("num_envs", -1), ("batch_size", 0), ("steps_per_update", 1.5)]
)
def test_schedule_rejects_bad_values(field, value):
    kwargs = dict(episodes=10, episode_length=5, num_envs=2)
    kwargs[field] = value
    with pytest.raises(ValueError, match=field):
        MAACSchedule(**kwargs)


def _trainer(env, **kw):
    critic = SparseAttentionCritic.from_env(env, hidden_dim=16, return_attention=True)
    actor = make_maac_actor(env, hidden_dim=16)
    loss = MAACLoss(actor, critic)
    loss.make_value_estimator(gamma=0.99)
    sched = MAACSchedule(episodes=4, episode_length=25, num_envs=env.batch_size[0], batch_size=32)
    return MAACTrainer(env, actor, critic, loss, sched, buffer_size=1000, **kw), actor, critic


def test_an_env_whose_episodes_do_not_match_the_schedule_is_refused():
    env = make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=0, max_cycles=10)
    trainer, _, _ = _trainer(env)  # the schedule says 25 steps per episode
    with pytest.raises(RuntimeError, match="episode_length=25"):
        trainer.train()


def test_checkpoints_hold_only_the_filled_part_of_the_buffer_and_restore_it(tmp_path):
    from torchrl_sparse_attn.checkpoint import load_checkpoint

    env = make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=0)
    trainer, _, _ = _trainer(env, out_dir=str(tmp_path))
    data = env.rollout(25, break_when_any_done=False).reshape(-1)
    trainer.replay_buffer.extend(data.select(*trainer._stored_keys))
    trainer.save()
    saved = load_checkpoint(str(tmp_path / "checkpoint.pt"))["replay_buffer"]["_storage"]
    assert saved["_capacity"] == 1000
    assert saved["_storage"]["rover.observation"].shape[0] == 50
    fresh, _, _ = _trainer(
        make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=0)
    )
    fresh.resume(str(tmp_path))
    assert len(fresh.replay_buffer) == 50
    stored = fresh.replay_buffer.storage[:50]
    assert torch.equal(stored["rover", "observation"], data["rover", "observation"])
    # the restored storage has its full capacity again: it can keep filling up
    fresh.replay_buffer.extend(data.select(*trainer._stored_keys))
    assert len(fresh.replay_buffer) == 100


def _renamed_teams_env():
    """The foreign test env with every observation under "obs" and every reward under "rew"."""
    from torchrl.envs import RenameTransform, TransformedEnv

    from torchrl_sparse_attn.testing import make_random_teams_env

    env = make_random_teams_env(max_cycles=5, use_mask=True)
    groups = ("scout", "base")
    return TransformedEnv(
        env,
        RenameTransform(
            in_keys=[(g, "observation") for g in groups] + [(g, "reward") for g in groups],
            out_keys=[(g, "obs") for g in groups] + [(g, "rew") for g in groups],
        ),
    )


def test_the_trainer_stores_and_reads_the_keys_of_the_loss_and_specs(tmp_path):
    from torchrl.envs import SerialEnv

    from torchrl_sparse_attn.analysis import load_attention_snapshots

    probe = _renamed_teams_env()
    critic = SparseAttentionCritic.from_env(
        probe, obs_key="obs", hidden_dim=8, n_heads=2, return_attention=True
    )
    assert critic.group_specs["scout"].mask_key == ("scout", "mask")
    actor = make_maac_actor(probe, obs_key="obs", hidden_dim=8)
    loss = MAACLoss(actor, critic)
    loss.set_keys(reward=("{group}", "rew"))
    sched = MAACSchedule(episodes=4, episode_length=5, num_envs=2, batch_size=8, steps_per_update=4)
    trainer = MAACTrainer(
        SerialEnv(2, _renamed_teams_env),
        actor,
        critic,
        loss,
        sched,
        buffer_size=100,
        eval_env=SerialEnv(2, _renamed_teams_env),
        log_every_episodes=2,
        attention_every_episodes=2,
        attention_samples=4,
        out_dir=str(tmp_path),
    )
    row = trainer.train()
    assert row["episodes"] == 4 and trainer.counters["updates"] > 0
    stored = set(trainer.replay_buffer[:1].keys(True, True))
    assert {("scout", "obs"), ("scout", "mask"), ("next", "base", "rew")} <= stored
    assert not any("observation" in k or "reward" in k for k in map(str, stored))
    assert row["eval_greedy_return"] == 0.0  # the env's rewards are all 0, read under "rew"
    snaps = load_attention_snapshots(str(tmp_path))
    assert snaps and snaps[-1]["observation"]["scout"].shape[-2:] == (2, 6)
    # 2 scouts + 1 base, all present: each row attends the 2 others
    assert row["attn_support/scout"] == pytest.approx(2.0)

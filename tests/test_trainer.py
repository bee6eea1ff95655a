"""Unit tests of the trainer's pieces: policy groups, schedule, episode checks, checkpoints."""

from __future__ import annotations

import os

import pytest
import torch

from envs.torchrl import make_torchrl_env
from torchrl_sparse_attn import MAACLoss, SparseAttentionCritic, make_maac_actor
from torchrl_sparse_attn.training.hooks import Evaluator
from torchrl_sparse_attn.training.trainer import Intervals, MAACSchedule, MAACTrainer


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
    return MAACTrainer(env, loss, sched, buffer_size=1000, **kw), actor, critic


def test_an_env_whose_episodes_do_not_match_the_schedule_is_refused():
    env = make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=0, max_cycles=10)
    trainer, _, _ = _trainer(env)  # the schedule says 25 steps per episode
    with pytest.raises(RuntimeError, match="episode_length=25"):
        trainer.train()


def test_checkpoints_hold_only_the_rows_written_since_the_previous_one(tmp_path):
    from torchrl.checkpoint import Checkpoint

    env = make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=0)
    trainer, _, _ = _trainer(env, out_dir=str(tmp_path))
    data = env.rollout(25, break_when_any_done=False).reshape(-1)  # 50 transitions
    trainer.replay_buffer.extend(data.select(*trainer._stored_keys))
    trainer.counters["transitions"] = 50
    trainer.save()
    trainer.replay_buffer.extend(data[:10].select(*trainer._stored_keys))
    trainer.counters["transitions"] = 60
    trainer.counters["episodes"] = 2  # a later step of the rotation
    trainer.save()
    latest = trainer.checkpointer.latest()
    # a TorchRL checkpoint: its manifest names the project's components and format
    manifest = Checkpoint.manifest(latest)
    assert {"trainer", "replay_buffer", "rng"} <= set(manifest["components"])
    assert manifest["metadata"]["format"] == "torchrl_sparse_attn.run_checkpoint.v3"
    saved = trainer.checkpointer.component_state(latest, "replay_buffer")
    assert saved["capacity"] == 1000 and saved["length"] == 60
    assert [c["count"] for c in saved["chunks"]] == [50, 10]  # not the 1000-row storage
    chunk_files = sorted(os.listdir(tmp_path / "buffer"))
    assert len(chunk_files) == 2
    fresh, _, _ = _trainer(
        make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=0),
        out_dir=str(tmp_path),
    )
    fresh.resume()
    assert len(fresh.replay_buffer) == 60
    stored = fresh.replay_buffer.storage[:60]
    assert torch.equal(stored["rover", "observation"][:50], data["rover", "observation"])
    assert torch.equal(stored["rover", "observation"][50:], data["rover", "observation"][:10])
    # the same reward statistics and sampler state: the same next batch
    torch.manual_seed(0)
    a = trainer.replay_buffer.sample()
    torch.manual_seed(0)
    b = fresh.replay_buffer.sample()
    assert torch.equal(a["next", "rover", "reward"], b["next", "rover", "reward"])
    # the restored storage has its full capacity again: it can keep filling up
    fresh.replay_buffer.extend(data.select(*trainer._stored_keys))
    assert len(fresh.replay_buffer) == 110


def test_replay_chunks_wrap_around_and_obsolete_ones_are_deleted(tmp_path):
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from torchrl_sparse_attn.training.replay_store import ReplayCheckpointer

    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=2)
    saver = ReplayCheckpointer(str(tmp_path))
    states, written = [], 0
    for _ in range(6):  # 6 checkpoints of 4 new rows each: 24 rows into a 10-row ring
        rb.extend(TensorDict({"x": torch.arange(written, written + 4.0)}, batch_size=[4]))
        written += 4
        states.append(saver.save(rb, written=written))
        saver.commit(states[-1])
        saver.collect_garbage(states[-2:])
    # rows of the last 10 transitions only; chunks entirely overwritten are gone from disk
    assert all(c["stop"] > written - 10 for c in states[-1]["chunks"])
    names = {c["file"].split("/")[-1] for s in states[-2:] for c in s["chunks"]}
    assert set(os.listdir(tmp_path / "buffer")) == names
    fresh = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=2)
    ReplayCheckpointer(str(tmp_path)).load(fresh, states[-1])
    assert torch.equal(fresh.storage[:10]["x"], rb.storage[:10]["x"])
    # the previous checkpoint's state still loads (its chunks were kept)
    older = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=2)
    ReplayCheckpointer(str(tmp_path)).load(older, states[-2])
    assert sorted(older.storage[:10]["x"].tolist()) == list(range(10, 20))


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
        loss,
        sched,
        buffer_size=100,
        evaluator=Evaluator(
            SerialEnv(2, _renamed_teams_env), actor, loss, episode_length=5, seed=0
        ),
        intervals=Intervals(log_every_episodes=2, attention_every_episodes=2),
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


def test_reward_statistics_resume_exactly_past_evictions(tmp_path):
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage

    from torchrl_sparse_attn.replay import make_standardized_replay_buffer
    from torchrl_sparse_attn.training.replay_store import ReplayCheckpointer

    def make():
        return make_standardized_replay_buffer(
            10, groups=["a"], batch_size=4, storage=LazyTensorStorage(10)
        )

    def batch(k):
        gen = torch.Generator().manual_seed(k)
        return TensorDict(
            {("next", "a", "reward"): torch.randn(4, 2, 1, generator=gen) * (k + 1)},
            batch_size=[4],
        )

    rb, saver = make(), ReplayCheckpointer(str(tmp_path))
    for k in range(4):  # 16 rows through a 10-row ring: evictions happened
        rb.extend(batch(k))
    state = saver.save(rb, written=16)
    saver.commit(state)
    assert not any("_ring_" in k for k in state["rest"]["_transforms"])  # rebuilt, not saved
    resumed = make()
    ReplayCheckpointer(str(tmp_path)).load(resumed, state)
    for k in range(4, 7):  # more evictions on both
        rb.extend(batch(k))
        resumed.extend(batch(k))
    a, b = rb.transform[0], resumed.transform[0]
    assert torch.equal(a._mean_0, b._mean_0) and torch.equal(a._m2_0, b._m2_0)
    assert torch.equal(a._ring_0, b._ring_0)


def _teams_trainer(tmp_path=None, episodes=8, **kw):
    from torchrl.envs import SerialEnv

    from torchrl_sparse_attn.testing import make_random_teams_env

    probe = make_random_teams_env()
    critic = SparseAttentionCritic.from_env(probe, hidden_dim=8, n_heads=2, return_attention=True)
    actor = make_maac_actor(probe, hidden_dim=8)
    sched = MAACSchedule(
        episodes=episodes, episode_length=5, num_envs=2, batch_size=8, steps_per_update=4
    )
    env = SerialEnv(2, lambda: make_random_teams_env(max_cycles=5))
    out = None if tmp_path is None else str(tmp_path)
    return MAACTrainer(env, MAACLoss(actor, critic), sched, buffer_size=100, out_dir=out, **kw)


def test_a_user_hook_runs_inside_maacs_schedule():
    """A hook on TorchRL's stages sees MAAC's rounds: post_optim after every update (never
    during warm-up or between rounds), post_steps after every env step."""
    from torchrl.trainers import Trainer

    trainer = _teams_trainer(intervals=Intervals(log_every_episodes=2))
    assert isinstance(trainer, Trainer)
    after_update, after_step = [], []
    trainer.register_op("post_optim", lambda: after_update.append(dict(trainer.counters)))
    trainer.register_op("post_steps", lambda: after_step.append(trainer.counters["env_steps"]))
    trainer.train()
    c = trainer.counters
    assert c["updates"] == trainer.schedule.counts()["updates"] > 0
    assert [u["updates"] for u in after_update] == list(range(1, c["updates"] + 1))
    # every update ran once the buffer held a batch, at a step where MAAC updates
    s = trainer.schedule
    assert all(u["transitions"] >= s.batch_size for u in after_update)
    assert all(s.update_due(u["transitions"], u["transitions"]) for u in after_update)
    assert after_step == list(range(1, s.env_steps + 1))


def test_a_stop_request_stops_at_the_next_episode_boundary_after_a_checkpoint(tmp_path):
    """What Trainer.stop_on_signal calls: the run ends at an episode boundary, checkpointed
    there, and is not finished; resumed, it completes the schedule."""
    trainer = _teams_trainer(tmp_path, episodes=12, intervals=Intervals(checkpoint_every_updates=0))

    def stop_mid_episode():
        if trainer.counters["env_steps"] == 7:  # step 2 of the second episode round
            trainer.request_stop("test")

    trainer.register_op("post_steps", stop_mid_episode)
    trainer.train()
    assert not trainer.finished
    assert trainer.counters["env_steps"] == 10  # the end of that round, not step 7
    assert trainer.last_checkpoint == 4 and trainer.checkpointer.latest().name.endswith("4")
    resumed = _teams_trainer(tmp_path, episodes=12)
    resumed.resume()
    assert resumed.counters["env_steps"] == 10
    resumed.train()
    assert resumed.finished and resumed.counters["episodes"] == 12

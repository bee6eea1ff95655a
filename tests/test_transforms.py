"""SynchronousEpisodes: early terminations kept as a flag, rounds kept together, and the trainer
storing only the steps that belong to an episode."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

from torchrl_sparse_attn.specs import termination_key
from torchrl_sparse_attn.testing import EarlyTerminationEnv, make_random_teams_env
from torchrl_sparse_attn.training.build import build_modules
from torchrl_sparse_attn.training.config import AlgoConfig, AttentionConfig
from torchrl_sparse_attn.training.trainer import MAACSchedule, MAACTrainer
from torchrl_sparse_attn.transforms import EPISODE_TERMINATED, ROUND_STEP, SynchronousEpisodes

# world 0 terminates at step 2, world 1 at step 5, world 2 never (episode length 6)
TERMINATE_AT = [2, 5, 0]
T = 6


def _env(**kw):
    return TransformedEnv(EarlyTerminationEnv(TERMINATE_AT, **kw), SynchronousEpisodes(T))


def test_rounds_end_together_and_terminations_are_latched_flags():
    env = _env()
    rollout = env.rollout(T, break_when_any_done=False)
    done = rollout["next", "done"].squeeze(-1)
    assert done[:, :-1].sum() == 0 and done[:, -1].all()  # only at step T, in every world
    assert not rollout["next", "terminated"].any()  # terminations never reach the done spec
    ended = rollout["next", EPISODE_TERMINATED].squeeze(-1)
    for world, at in enumerate(TERMINATE_AT):
        expected = [at > 0 and step + 1 >= at for step in range(T)]
        assert ended[world].tolist() == expected
    # reward up to and including the terminating step, none after
    reward = rollout["next", "agent", "reward"][..., 0, 0]
    for world, at in enumerate(TERMINATE_AT):
        kept = at if at else T
        assert reward[world].tolist() == [1.0] * kept + [0.0] * (T - kept)
    # the step counter counts from the round's start in every world
    assert rollout["next", ROUND_STEP][0].squeeze(-1).tolist() == list(range(1, T + 1))


def test_the_collector_resets_all_worlds_at_the_round_end_and_clears_the_flags():
    env = _env()
    collector = Collector(env, None, frames_per_batch=3, total_frames=3 * (T + 2))
    steps = [data.reshape(-1) for data in collector]
    collector.shutdown()
    # step T+1 starts a new round in every world: counters and flags back to zero
    assert steps[T][ROUND_STEP].squeeze(-1).tolist() == [0, 0, 0]
    assert not steps[T][EPISODE_TERMINATED].any()
    assert steps[T - 1][EPISODE_TERMINATED].squeeze(-1).tolist() == [True, True, False]


def test_an_early_truncation_of_the_base_env_is_an_error():
    env = TransformedEnv(EarlyTerminationEnv([0, 0], truncate_at=3), SynchronousEpisodes(T))
    with pytest.raises(ValueError, match="truncated a world at round step 3 < episode_length=6"):
        env.rollout(T, break_when_any_done=False)


@pytest.mark.parametrize("bad", [0, -2, 2.5, True])
def test_episode_length_must_be_a_positive_integer(bad):
    with pytest.raises(ValueError, match="episode_length must be a positive integer"):
        SynchronousEpisodes(bad)


def test_group_level_done_entries_are_refused():
    env = TransformedEnv(make_random_teams_env(), SynchronousEpisodes(T))
    with pytest.raises(ValueError, match="root-level done entries only"):
        env.rollout(2)


def test_the_loss_reads_the_flag_as_its_termination():
    env = _env()
    assert termination_key(env) == EPISODE_TERMINATED
    assert termination_key(EarlyTerminationEnv(TERMINATE_AT)) == "terminated"
    assert termination_key(make_random_teams_env()) == ("{group}", "terminated")


def _small_config():
    cfg = OmegaConf.create(
        {"algo": OmegaConf.structured(AlgoConfig), "attn": OmegaConf.structured(AttentionConfig)}
    )
    cfg.algo.critic_hidden_dim = 16
    cfg.algo.policy_hidden_dim = 16
    return cfg


def test_the_trainer_stores_only_the_steps_inside_an_episode():
    env = _env()
    actor, critic, loss = build_modules(_small_config(), env)
    assert ("next", EPISODE_TERMINATED) in set(loss.in_keys)
    rounds = 2
    schedule = MAACSchedule(
        episodes=3 * rounds, episode_length=T, num_envs=3, batch_size=8, steps_per_update=6
    )
    trainer = MAACTrainer(env, loss, schedule, buffer_size=1000)
    trainer.train()
    # per round: 2 + 5 + 6 steps belong to an episode
    assert len(trainer.replay_buffer) == rounds * (2 + 5 + 6)
    stored = trainer.replay_buffer.storage[: len(trainer.replay_buffer)]
    # each terminating step is stored once, flagged, and is not bootstrapped by the loss
    assert int(stored["next", EPISODE_TERMINATED].sum()) == rounds * 2
    assert trainer.counters["updates"] > 0
    # episode returns end at the termination: (2 + 5 + 6) / 3 worlds per round
    assert list(trainer._episode_returns["agent"])[-3:] == [2.0, 5.0, 6.0]


def test_a_terminal_transition_is_not_bootstrapped():
    env = _env()
    actor, critic, loss = build_modules(_small_config(), env)
    data = env.rollout(T, break_when_any_done=False, policy=actor).reshape(-1)
    live = ~data[EPISODE_TERMINATED].squeeze(-1)  # the rows the trainer stores
    td = data.select(*loss.in_keys, strict=True)[live]
    flagged = td["next", EPISODE_TERMINATED].squeeze(-1)
    assert flagged.sum() == 2  # worlds 0 and 1 terminate once each
    with torch.no_grad():
        torch.manual_seed(0)
        before = loss._compute_target(td)["agent"]
        for p in loss.target_critic_network_params.values(True, True):
            p.data.add_(0.5)  # another next-state value everywhere
        torch.manual_seed(0)
        after = loss._compute_target(td)["agent"]
    assert torch.equal(before[flagged], after[flagged])  # y = r - α log π, no bootstrap
    assert not torch.allclose(before[~flagged], after[~flagged])


def test_the_flag_is_latched_by_the_transform_when_the_base_env_does_not_keep_it():
    """A base env whose ``terminated`` is true at the terminating step only (not after): the
    transform itself must keep the world ended until the round's end."""
    base = EarlyTerminationEnv(TERMINATE_AT, latched=False)
    td, flags = base.reset(), []
    for _ in range(3):
        td = base.step(td.update(base.full_action_spec.zero()))
        flags.append(bool(td["next", "terminated"][0]))
        td = step_mdp(td)
    assert flags == [False, True, False]  # world 0's flag is not kept after its termination
    base = EarlyTerminationEnv(TERMINATE_AT, latched=False)
    rollout = TransformedEnv(base, SynchronousEpisodes(T)).rollout(T, break_when_any_done=False)
    ended = rollout["next", EPISODE_TERMINATED].squeeze(-1)
    for world, at in enumerate(TERMINATE_AT):
        assert ended[world].tolist() == [at > 0 and step + 1 >= at for step in range(T)]
    reward = rollout["next", "agent", "reward"][..., 0, 0]
    for world, at in enumerate(TERMINATE_AT):
        kept = at if at else T
        assert reward[world].tolist() == [1.0] * kept + [0.0] * (T - kept)
    assert not rollout["next", "done"][:, :-1].any() and rollout["next", "done"][:, -1].all()


def test_pettingzoo_worlds_that_end_early_wait_for_the_round_with_group_done_entries():
    """A batch of PettingZoo worlds whose agents all terminate at step 3 (SISL pursuit's caught
    evaders), with per-group done entries: rounds end together, the flag is latched, later
    steps carry no reward; the trainer stores the steps up to the termination only."""
    from envs.external import make_pettingzoo_env

    factory = "torchrl_sparse_attn.testing.envs:RandomTeamsEnv"
    base = make_pettingzoo_env(factory, kwargs={"terminate_at": 3}, num_envs=2, seed=0)
    with pytest.raises(ValueError, match="group_done=True"):
        TransformedEnv(base, SynchronousEpisodes(5)).rollout(5, break_when_any_done=False)
    env = TransformedEnv(base, SynchronousEpisodes(5, group_done=True))
    rollout = env.rollout(5, break_when_any_done=False)
    assert (
        rollout["next", EPISODE_TERMINATED].squeeze(-1).tolist()
        == [[False, False, True, True, True]] * 2
    )
    for group, n in (("scout", 2), ("base", 1)):
        reward = rollout["next", group, "reward"].squeeze(-1)
        assert reward.tolist() == [[[1.0] * n] * 3 + [[0.0] * n] * 2] * 2
        done = rollout["next", group, "done"].squeeze(-1).any(-1)
        assert done.tolist() == [[False] * 4 + [True]] * 2
        assert not rollout["next", group, "terminated"].any()
    assert termination_key(env) == EPISODE_TERMINATED


def test_observations_of_any_shape_are_flattened_with_their_shape_kept():
    from torchrl_sparse_attn.specs import group_specs_from_env
    from torchrl_sparse_attn.transforms import (
        FlattenAgentObservations,
        flatten_agent_observations,
    )

    env = make_random_teams_env({"cam": (2, (4, 5, 3), 5), "pos": (1, 6, 2)})
    with pytest.raises(ValueError, match="FlattenAgentObservations"):
        group_specs_from_env(env)
    flat = flatten_agent_observations(env)
    assert isinstance(flat.transform, FlattenAgentObservations)
    assert flat.transform.shapes == {("cam", "observation"): (4, 5, 3)}
    specs = group_specs_from_env(flat)
    assert (specs["cam"].obs_dim, specs["cam"].obs_shape) == (60, (4, 5, 3))
    assert specs["pos"].obs_shape is None and specs["pos"].observation_shape == (6,)
    rollout = flat.rollout(3)
    assert rollout["cam", "observation"].shape == (3, 2, 60)
    assert rollout["next", "cam", "observation"].shape == (3, 2, 60)
    # row-major: the flat observation is the image's reshape
    td = env.reset()
    image = td["cam", "observation"].clone()
    flat_td = flat.transform._call(td)
    assert torch.equal(flat_td["cam", "observation"], image.reshape(2, 60))

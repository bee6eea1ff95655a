"""Group specs from any TorchRL multi-agent env, batched foreign PettingZoo envs included."""

from __future__ import annotations

import warnings

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv, SerialEnv

from torchrl_sparse_attn import (
    MAACLoss,
    MAACUpdater,
    SparseAttentionCritic,
    make_maac_actor,
    make_standardized_replay_buffer,
)
from torchrl_sparse_attn.specs import env_group_map, group_specs_from_env
from torchrl_sparse_attn.testing import make_random_teams_env

TEAMS = {"scout": ["scout_0", "scout_1"], "base": ["base_0"]}


def _make():
    return make_random_teams_env(max_cycles=5)


@pytest.mark.parametrize("started", [False, True])
def test_group_map_of_a_serial_env_of_a_foreign_pettingzoo_env(started):
    env = SerialEnv(3, _make)
    if started:
        env.start()
    assert env_group_map(env) == TEAMS
    specs = group_specs_from_env(env)
    assert {g: (s.n_agents, s.obs_dim, s.n_actions) for g, s in specs.items()} == {
        "scout": (2, 6, 4),
        "base": (1, 3, 2),
    }


def test_group_map_of_an_unstarted_parallel_env():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = ParallelEnv(2, _make)
    assert env_group_map(env) == TEAMS


def test_an_env_without_agent_groups_is_refused_clearly():
    from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv  # single-agent

    with pytest.raises(ValueError, match="no agent groups"):
        env_group_map(ContinuousActionVecMockEnv())


@pytest.mark.parametrize("started", [False, True])
def test_actor_critic_and_loss_from_a_batched_foreign_env_train_with_a_collector(started):
    torch.manual_seed(0)
    env = SerialEnv(3, _make)
    if started:
        env.start()
    actor = make_maac_actor(env, hidden_dim=16)
    critic = SparseAttentionCritic.from_env(env, hidden_dim=16, n_heads=2, return_attention=True)
    loss = MAACLoss(actor, critic)
    loss.make_value_estimator(gamma=0.99)
    updater = MAACUpdater(loss)
    buffer = make_standardized_replay_buffer(300, groups=critic.group_names, batch_size=16)
    collector = Collector(env, actor.eval(), frames_per_batch=15, total_frames=60)
    updates = 0
    for data in collector:
        buffer.extend(data.reshape(-1))
        out = updater.update(buffer.sample())
        actor.eval()
        updates += 1
        assert all(torch.isfinite(torch.tensor(v)) for v in out.values())
    collector.shutdown()
    assert updates == 4


def test_actor_critic_and_loss_from_a_vmas_env():
    pytest.importorskip("vmas", reason="VMAS is not installed (the `vmas` extra)")
    from torchrl.envs.libs.vmas import VmasEnv

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = VmasEnv("navigation", num_envs=8, continuous_actions=False, n_agents=3, max_steps=5)
    assert env_group_map(env) == {"agents": ["agent_0", "agent_1", "agent_2"]}
    actor = make_maac_actor(env, hidden_dim=16)
    critic = SparseAttentionCritic.from_env(env, hidden_dim=16, n_heads=2, return_attention=True)
    spec = critic.group_specs["agents"]
    assert (spec.n_agents, spec.obs_dim, spec.n_actions) == (3, 18, 9)  # 9 discrete actions
    loss = MAACLoss(actor, critic)
    loss.set_keys(terminated="terminated")  # VMAS flags termination per world, not per agent
    loss.make_value_estimator(gamma=0.99)
    updater = MAACUpdater(loss)
    buffer = make_standardized_replay_buffer(200, groups=["agents"], batch_size=16)
    collector = Collector(env, actor.eval(), frames_per_batch=40, total_frames=80)
    for data in collector:
        buffer.extend(data.reshape(-1))
        out = updater.update(buffer.sample())
        actor.eval()
        assert all(torch.isfinite(torch.tensor(v)) for v in out.values())
    collector.shutdown()


def test_continuous_groups_are_read_and_what_maac_cannot_take_is_refused_in_one_line():
    from gymnasium.spaces import Box
    from torchrl.data import MultiCategorical

    from torchrl_sparse_attn.specs import action_kind, check_env

    env = make_random_teams_env({"a": (2, 3, Box(0.0, 1.0, (4,)))})
    spec = group_specs_from_env(env)["a"]
    assert spec.continuous and spec.n_actions == 4 and spec.value_key == ("a", "state_action_value")
    with pytest.raises(ValueError, match="MultiCategorical actions .a MultiDiscrete space."):
        action_kind(MultiCategorical([3, 2], shape=(2, 2)), "a")
    mixed = make_random_teams_env({"a": (2, 3, Box(0.0, 1.0, (4,))), "b": (1, 3, 5)})
    with pytest.raises(ValueError, match="mix action kinds"):
        group_specs_from_env(mixed)
    # 120 B a transition (2 x (2 x 6 + 1 x 3) x 4 B): 120 MB at 10^6, refused with 1 MB
    with pytest.raises(ValueError) as err:
        check_env(make_random_teams_env(), buffer_size=10**6, memory_bytes=10**6)
    message = str(err.value)
    assert "needs 120 MB" in message and "algo.buffer_size" in message and "\n" not in message
    assert "at most 8333" in message  # the largest buffer that fits

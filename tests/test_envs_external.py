"""Foreign PettingZoo envs by import path: checks, grouping, seeding, exact random streams."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium.spaces import Box, Dict, MultiDiscrete

from envs.external import group_by_name, load_factory, make_pettingzoo_env
from envs.torchrl import env_rng_state, set_env_rng_state
from torchrl_sparse_attn.testing import RandomTeamsEnv

TEAMS = "torchrl_sparse_attn.testing.envs:RandomTeamsEnv"


class _ContinuousTeams(RandomTeamsEnv):
    def action_space(self, agent):
        return Box(-1.0, 1.0, (2,))


class _MultiDiscreteTeams(RandomTeamsEnv):
    def action_space(self, agent):
        return MultiDiscrete([3, 2])


class _MixedTeams(RandomTeamsEnv):
    def action_space(self, agent):
        return Box(-1.0, 1.0, (2,)) if agent.startswith("base") else super().action_space(agent)


class _DictObservations(RandomTeamsEnv):
    def observation_space(self, agent):
        return Dict({"pos": Box(-1.0, 1.0, (2,))})


def not_an_env():
    return object()


def continuous():
    return _ContinuousTeams()


def multi_discrete():
    return _MultiDiscreteTeams()


def mixed():
    return _MixedTeams()


def dict_observations():
    return _DictObservations()


def big_images():
    """Two agents observing 280 x 480 x 3 images: 6.45 MB a transition of the replay buffer."""
    return RandomTeamsEnv({"cam": (2, (280, 480, 3), 5)})


def unbounded():
    class _Unbounded(RandomTeamsEnv):
        def action_space(self, agent):
            return Box(-np.inf, np.inf, (2,))

    return _Unbounded()


@pytest.mark.parametrize(
    "path,error,needle",
    [
        ("no_such_pkg_xyz:make", ValueError, "cannot import module 'no_such_pkg_xyz'"),
        ("torchrl_sparse_attn.testing.envs:nothing", ValueError, "has no 'nothing'"),
        ("torchrl_sparse_attn.testing.envs:DEFAULT_TEAMS", ValueError, "not callable"),
        ("justonename", ValueError, "expected 'module:callable'"),
        ("tests.test_envs_external:not_an_env", TypeError, "expected a PettingZoo ParallelEnv"),
        ("tests.test_envs_external:multi_discrete", ValueError, "acts in MultiDiscrete([3 2])"),
        ("tests.test_envs_external:mixed", ValueError, "the agents mix action kinds"),
        ("tests.test_envs_external:dict_observations", ValueError, "observes Dict("),
        ("tests.test_envs_external:unbounded", ValueError, "squash into finite bounds"),
        ("mpe2.simple_spread_v3", ValueError, "did you mean env.factory=mpe2.simple_spread_v3:par"),
    ],
)
def test_bad_factories_are_refused_clearly(path, error, needle):
    with pytest.raises(error, match=None) as err:
        make_pettingzoo_env(path, num_envs=1)
    assert needle in str(err.value) and repr(path) in str(err.value)


def test_box_actions_are_accepted_as_continuous():
    env = make_pettingzoo_env("tests.test_envs_external:continuous", num_envs=2)
    spec = env.full_action_spec_unbatched["scout", "action"]
    assert spec.shape == (2, 2) and spec.dtype.is_floating_point


def test_a_world_that_ended_waits_with_its_agents_listed_and_no_reward():
    """After every agent terminated (SISL pursuit's caught evaders) a further step returns the
    last observation, reward 0 and the termination, without stepping the ended env."""
    from envs.external import EpisodeSeeded

    env = EpisodeSeeded(RandomTeamsEnv(terminate_at=2))
    env.reset(seed=0)
    env.step({a: 0 for a in env.agents})
    obs, rewards, terms, _, _ = env.step({a: 0 for a in env.agents})
    assert all(terms.values()) and env.agents == env.possible_agents
    again, rewards2, terms2, _, _ = env.step({a: 0 for a in env.agents})
    assert all(np.array_equal(again[a], obs[a]) for a in obs)
    assert set(rewards2.values()) == {0.0} and all(terms2.values())
    env.reset()
    assert env.agents == env.possible_agents and env.env.agents == env.possible_agents


def test_groups_by_name_and_an_explicit_group_map():
    assert group_by_name(["a_0", "a_1", "b_10"]) == {"a": ["a_0", "a_1"], "b": ["b_10"]}
    env = make_pettingzoo_env(TEAMS, num_envs=2)
    assert env.group_map == {"scout": ["scout_0", "scout_1"], "base": ["base_0"]}
    mixed = make_pettingzoo_env(
        TEAMS, num_envs=1, group_map={"all": ["scout_0", "scout_1", "base_0"]}
    )
    assert mixed.group_map == {"all": ["scout_0", "scout_1", "base_0"]}
    with pytest.raises(ValueError, match="each of the env's agents"):
        make_pettingzoo_env(TEAMS, group_map={"x": ["scout_0"]})
    assert callable(load_factory("torchrl_sparse_attn.testing.envs.RandomTeamsEnv"))


def test_worlds_are_seeded_and_their_streams_restore_exactly():
    kwargs = {"max_cycles": 3}
    a = make_pettingzoo_env(TEAMS, kwargs=kwargs, num_envs=2, seed=7)
    first = a.rollout(3, break_when_any_done=False)
    # the two worlds differ; the same seed gives the same episode
    obs = first["scout", "observation"]
    assert not torch.equal(obs[0], obs[1])
    again = make_pettingzoo_env(TEAMS, kwargs=kwargs, num_envs=2, seed=7)
    assert torch.equal(again.rollout(3, break_when_any_done=False)["scout", "observation"], obs)
    # the next episode (a reset without a seed) is seeded too, from the episode counter
    second = a.rollout(3, break_when_any_done=False)
    state = env_rng_state(a)
    third = a.rollout(3, break_when_any_done=False)["scout", "observation"]
    b = make_pettingzoo_env(TEAMS, kwargs=kwargs, num_envs=2, seed=99)
    set_env_rng_state(b, state)
    assert torch.equal(
        b.rollout(3, break_when_any_done=False)["scout", "observation"],
        second["scout", "observation"],
    )
    assert not torch.equal(third, second["scout", "observation"])


def test_the_episode_length_is_given_once_and_sets_the_factorys_max_cycles():
    """``env.episode_length`` alone truncates a factory that takes PettingZoo's max_cycles
    (declared, or through **kwargs); a different env.kwargs.max_cycles is refused."""
    from envs.external import make_pettingzoo_env, with_step_limit

    env = make_pettingzoo_env(
        "torchrl_sparse_attn.testing.envs:RandomTeamsEnv", num_envs=2, seed=0, episode_length=7
    )
    done = env.rollout(7, break_when_any_done=False)["next", "done"].reshape(2, 7)  # worlds, t
    assert not done[:, :-1].any() and done[:, -1].all()
    # PettingZoo's parallel_env wrappers take **kwargs only: asked, they take max_cycles
    from mpe2 import simple_spread_v3

    assert with_step_limit(simple_spread_v3.parallel_env, {"N": 3}, 9) == {"N": 3, "max_cycles": 9}
    with pytest.raises(ValueError, match="give the episode length once"):
        with_step_limit(simple_spread_v3.parallel_env, {"max_cycles": 5}, 9)

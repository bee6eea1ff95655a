"""Foreign PettingZoo envs by import path: checks, grouping, seeding, exact random streams."""

from __future__ import annotations

import pytest
import torch
from gymnasium.spaces import Box

from envs.external import group_by_name, load_factory, make_pettingzoo_env
from envs.torchrl import env_rng_state, set_env_rng_state
from torchrl_sparse_attn.testing import RandomTeamsEnv

TEAMS = "torchrl_sparse_attn.testing.envs:RandomTeamsEnv"


class _ContinuousTeams(RandomTeamsEnv):
    def action_space(self, agent):
        return Box(-1.0, 1.0, (2,))


def not_an_env():
    return object()


def continuous():
    return _ContinuousTeams()


@pytest.mark.parametrize(
    "path,error,needle",
    [
        ("no_such_pkg_xyz:make", ValueError, "cannot import module 'no_such_pkg_xyz'"),
        ("torchrl_sparse_attn.testing.envs:nothing", ValueError, "has no 'nothing'"),
        ("torchrl_sparse_attn.testing.envs:DEFAULT_TEAMS", ValueError, "not callable"),
        ("justonename", ValueError, "expected 'module:callable'"),
        ("tests.test_envs_external:not_an_env", TypeError, "expected a PettingZoo ParallelEnv"),
        ("tests.test_envs_external:continuous", ValueError, "needs discrete actions"),
    ],
)
def test_bad_factories_are_refused_clearly(path, error, needle):
    with pytest.raises(error, match=None) as err:
        make_pettingzoo_env(path, num_envs=1)
    assert needle in str(err.value) and repr(path) in str(err.value)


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

"""TorchRL backends of the three envs: specs, truncation, seeding, backend identity, collectors."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import Categorical, Unbounded
from torchrl.envs.utils import check_env_specs

from envs import make_env
from envs.torchrl import (
    SEED_STRIDE,
    MAACPettingZooWrapper,
    VectorizedParticleEnv,
    make_torchrl_env,
    world_seeds,
)

NAMES = ("rover_tower", "treasure_collection", "grouped_treasure_collection")
BACKENDS = ("pettingzoo", "vectorized")
# role -> (n_agents, obs_dim, n_actions), from the spec.
LAYOUT = {
    "rover_tower": {"rover": (4, 13, 5), "tower": (4, 8, 5)},
    "treasure_collection": {"collector": (6, 86, 5), "deposit": (2, 84, 5)},
    "grouped_treasure_collection": {"collector": (4, 104, 5), "deposit": (4, 104, 5)},
}
EPISODE = {"rover_tower": 25, "treasure_collection": 100, "grouped_treasure_collection": 100}


def fixed_actions(env, steps: int, seed: int = 1) -> dict[str, torch.Tensor]:
    """A reproducible action sequence: role -> [steps, B, n_role] int64."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for role in env.group_map:
        spec = env.full_action_spec_unbatched[role, "action"]
        shape = (steps, *env.batch_size, *spec.shape)
        out[role] = torch.randint(0, spec.space.n, shape, generator=g)
    return out


def replay(actions: dict[str, torch.Tensor]):
    """A rollout policy that plays back ``actions`` one step per call."""
    step = [0]

    def policy(td):
        for role, a in actions.items():
            td.set((role, "action"), a[step[0]])
        step[0] += 1
        return td

    return policy


def as_f32(array: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(array, dtype=torch.float32)


def lone_obs(name: str, seed: int, **kwargs) -> dict[str, np.ndarray]:
    """Role -> [n_role, obs_dim] reset observations of a lone PettingZoo env."""
    env = make_env(name, **kwargs)
    obs, _ = env.reset(seed=seed)
    return {role: np.stack([obs[a] for a in names]) for role, names in env.scenario.groups.items()}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", NAMES)
def test_specs_keys_and_shapes(name, backend):
    env = make_torchrl_env(name, num_envs=3, backend=backend, seed=0)
    assert env.batch_size == torch.Size([3])
    assert set(env.group_map) == set(LAYOUT[name])
    td = env.reset()
    for role, (n, obs_dim, n_act) in LAYOUT[name].items():
        assert env.group_map[role] == [f"{role}_{i}" for i in range(n)]
        obs_spec = env.full_observation_spec[role, "observation"]
        assert isinstance(obs_spec, Unbounded) and obs_spec.shape == (3, n, obs_dim)
        assert obs_spec.dtype == torch.float32
        act_spec = env.full_action_spec[role, "action"]
        assert isinstance(act_spec, Categorical) and act_spec.space.n == n_act
        assert act_spec.shape == (3, n) and act_spec.dtype == torch.int64
        assert env.full_reward_spec[role, "reward"].shape == (3, n, 1)
        assert env.full_reward_spec[role, "reward"].dtype == torch.float32
        for flag in ("done", "terminated", "truncated"):
            assert env.full_done_spec[role, flag].shape == (3, n, 1)
            assert env.full_done_spec[role, flag].dtype == torch.bool
        assert td[role, "observation"].shape == (3, n, obs_dim)
        assert td[role, "observation"].dtype == torch.float32
    for flag in ("done", "terminated", "truncated"):
        assert env.full_done_spec[flag].shape == (3, 1)
    assert set(env.reward_keys) == {(role, "reward") for role in LAYOUT[name]}
    assert set(env.action_keys) == {(role, "action") for role in LAYOUT[name]}
    nxt = env.rand_step(td)["next"]
    for role, (n, _, _) in LAYOUT[name].items():
        assert nxt[role, "reward"].shape == (3, n, 1)
        assert nxt[role, "truncated"].shape == (3, n, 1)
    assert nxt["done"].shape == (3, 1)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", NAMES)
def test_check_env_specs(name, backend):
    check_env_specs(make_torchrl_env(name, num_envs=2, backend=backend, seed=3), seed=3)


@pytest.mark.parametrize("name", NAMES)
def test_backends_have_equal_specs(name):
    pz = make_torchrl_env(name, num_envs=2, backend="pettingzoo")
    vec = make_torchrl_env(name, num_envs=2, backend="vectorized")
    assert pz.full_observation_spec == vec.full_observation_spec
    assert pz.full_action_spec == vec.full_action_spec
    assert pz.full_reward_spec == vec.full_reward_spec
    assert pz.full_done_spec == vec.full_done_spec
    assert pz.group_map == vec.group_map and pz.max_cycles == vec.max_cycles


@pytest.mark.parametrize("name", NAMES)
def test_backends_identical_over_auto_resets(name):
    """Same seed, same actions: the same data, key for key, over two episodes and a bit."""
    steps = 2 * EPISODE[name] + 5
    data = {}
    for backend in BACKENDS:
        env = make_torchrl_env(name, num_envs=2, backend=backend, seed=11)
        data[backend] = env.rollout(
            steps, policy=replay(fixed_actions(env, steps)), break_when_any_done=False
        )
    pz, vec = data["pettingzoo"], data["vectorized"]
    assert set(pz.keys(True, True)) == set(vec.keys(True, True))
    for key in pz.keys(True, True):
        assert torch.equal(pz[key], vec[key]), key
    # Done exactly at the episode length, by truncation; never terminated.
    t = torch.arange(steps)
    expected = ((t + 1) % EPISODE[name] == 0).expand(2, steps)
    assert torch.equal(vec["next", "done"][..., 0], expected)
    assert torch.equal(vec["next", "truncated"][..., 0], expected)
    assert not vec["next", "terminated"].any()
    for role in LAYOUT[name]:
        assert torch.equal(
            vec["next", role, "truncated"][..., 0],
            expected[..., None].expand_as(vec["next", role, "truncated"][..., 0]),
        )
        assert not vec["next", role, "terminated"].any()
    # The step after a truncation starts a new episode: a reset observation, not a continuation.
    role = next(iter(LAYOUT[name]))
    first = EPISODE[name]
    assert not torch.equal(
        vec[role, "observation"][:, first], vec["next", role, "observation"][:, first - 1]
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_custom_episode_length_truncates(backend):
    env = make_torchrl_env("treasure_collection", num_envs=2, backend=backend, max_cycles=7)
    td = env.rollout(15, break_when_any_done=False)
    done_at = td["next", "done"][0, :, 0].nonzero().flatten().tolist()
    assert done_at == [6, 13]
    assert not td["next", "terminated"].any()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", NAMES)
def test_world_k_is_a_lone_env_seeded_seed_plus_1000k(name, backend):
    env = make_torchrl_env(name, num_envs=3, backend=backend, seed=42)
    td = env.reset()
    for k in range(3):
        lone = lone_obs(name, 42 + SEED_STRIDE * k)
        for role, obs in lone.items():
            assert torch.equal(td[role, "observation"][k], as_f32(obs))
    # set_seed re-seeds the same way and returns the seed a following batch would use.
    assert env.set_seed(5) == 5 + 3 * SEED_STRIDE
    td = env.reset()
    for k in range(3):
        for role, obs in lone_obs(name, 5 + SEED_STRIDE * k).items():
            assert torch.equal(td[role, "observation"][k], as_f32(obs))


@pytest.mark.parametrize("backend", BACKENDS)
def test_set_seed_reproduces_and_seeds_differ(backend):
    env = make_torchrl_env("treasure_collection", num_envs=2, backend=backend, seed=0)
    actions = fixed_actions(env, 30)
    runs = []
    for seed in (9, 9, 10):
        env.set_seed(seed)
        runs.append(env.rollout(30, policy=replay(actions), break_when_any_done=False))
    for key in (("next", "collector", "observation"), ("next", "collector", "reward")):
        assert torch.equal(runs[0][key], runs[1][key])
    assert not torch.equal(runs[0]["collector", "observation"], runs[2]["collector", "observation"])


def test_world_seeds():
    assert world_seeds(3, 4) == [3, 1003, 2003, 3003]
    assert world_seeds(None, 2) == [None, None]
    with pytest.raises(ValueError):
        world_seeds(1.5, 2)


@pytest.mark.parametrize("name", ["rover_tower", "grouped_treasure_collection"])
def test_partial_reset_matches_between_backends(name):
    """Resetting one world via "_reset" leaves the others alone, identically in both backends."""
    out = {}
    for backend in BACKENDS:
        env = make_torchrl_env(name, num_envs=3, backend=backend, seed=2)
        td = env.rollout(6, policy=replay(fixed_actions(env, 6)), break_when_any_done=False)
        last = td[:, -1]["next"].clone()
        last.set("_reset", torch.tensor([[False], [True], [False]]))
        reset = env.reset(last)
        out[backend] = (td, reset)
        role = next(iter(env.group_map))
        before = td["next", role, "observation"][:, -1]
        assert torch.equal(reset[role, "observation"][[0, 2]], before[[0, 2]])
        assert not torch.equal(reset[role, "observation"][1], before[1])
        # The reset world starts the next episode of its own stream: reset() without a seed.
        lone = make_env(name)
        lone.reset(seed=2 + SEED_STRIDE)
        obs, _ = lone.reset()
        expected = np.stack([obs[a] for a in env.group_map[role]])
        assert torch.equal(reset[role, "observation"][1], as_f32(expected))
    for key in out["pettingzoo"][1].keys(True, True):
        assert torch.equal(out["pettingzoo"][1][key], out["vectorized"][1][key]), key


def test_vectorized_group_level_reset_key():
    env = make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=0)
    td = env.rollout(3, break_when_any_done=False)[:, -1]["next"].clone()
    before = td["rover", "observation"].clone()
    td.set(("tower", "_reset"), torch.tensor([[[True]] * 4, [[False]] * 4]))
    reset = env.reset(td)
    # A world resets as a whole: the tower-level signal resets world 0's rovers too.
    assert not torch.equal(reset["rover", "observation"][0], before[0])
    assert torch.equal(reset["rover", "observation"][1], before[1])


@pytest.mark.parametrize("backend", BACKENDS)
def test_collector_rollout(backend):
    env = make_torchrl_env("rover_tower", num_envs=2, backend=backend, seed=0)
    collector = Collector(env, None, frames_per_batch=60, total_frames=120)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    batch = batches[0]
    assert batch.batch_size == torch.Size([2, 30])
    assert batch["next", "rover", "reward"].shape == (2, 30, 4, 1)
    assert batch["next", "done"][:, 24].all() and not batch["next", "done"][:, :24].any()
    # After the truncation at step 25 the collector reset the worlds and carried on.
    assert (batch["collector", "traj_ids"][:, 25] != batch["collector", "traj_ids"][:, 24]).all()


def test_float64_observations_are_the_pettingzoo_values():
    for backend in BACKENDS:
        env = make_torchrl_env(
            "treasure_collection",
            num_envs=2,
            backend=backend,
            seed=4,
            observation_dtype=torch.float64,
        )
        td = env.reset()
        assert td["deposit", "observation"].dtype == torch.float64
        for k in range(2):
            assert np.array_equal(
                td["deposit", "observation"][k].numpy(),
                lone_obs("treasure_collection", 4 + SEED_STRIDE * k)["deposit"],
            )


def test_env_options_reach_both_backends():
    for backend in BACKENDS:
        ctc = make_torchrl_env("treasure_collection", num_envs=1, backend=backend, n_collectors=3)
        assert ctc.full_observation_spec["collector", "observation"].shape[1] == 3
        gctc = make_torchrl_env(
            "grouped_treasure_collection", num_envs=1, backend=backend, n_teams=3
        )
        assert gctc.full_observation_spec["deposit", "observation"].shape[1] == 6


def test_torchrl_parallel_env_backend_matches_vectorized():
    steps = 28
    data = []
    for kwargs in (
        {"backend": "pettingzoo", "parallel": True, "mp_start_method": "fork"},
        {"backend": "vectorized"},
    ):
        env = make_torchrl_env("rover_tower", num_envs=2, seed=8, **kwargs)
        data.append(
            env.rollout(steps, policy=replay(fixed_actions(env, steps)), break_when_any_done=False)
        )
        env.close()
    for key in data[1].keys(True, True):
        assert torch.equal(data[0][key], data[1][key]), key


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"name": "simple_spread"}, "unknown env"),
        ({"name": "rover_tower", "backend": "vmas"}, "unknown backend"),
        ({"name": "rover_tower", "num_envs": 0}, "num_envs"),
        ({"name": "rover_tower", "num_envs": 2.0}, "num_envs"),
        ({"name": "rover_tower", "num_envs": True}, "num_envs"),
        ({"name": "rover_tower", "backend": "vectorized", "num_envs": -3}, "num_envs"),
        ({"name": "rover_tower", "seed": "0"}, "seed"),
        ({"name": "rover_tower", "backend": "vectorized", "parallel": True}, "parallel"),
        ({"name": "rover_tower", "mp_start_method": "fork"}, "parallel=True"),
        ({"name": "rover_tower", "observation_dtype": torch.int64}, "observation_dtype"),
        ({"name": "rover_tower", "backend": "vectorized", "max_cycles": 0}, "max_cycles"),
        ({"name": "treasure_collection", "colours": 3}, "bad option"),
    ],
)
def test_bad_arguments_raise_value_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_torchrl_env(**kwargs)


def test_vectorized_rejects_out_of_range_actions():
    env = VectorizedParticleEnv("rover_tower", 2)
    td = env.reset()
    td["rover", "action"] = torch.full((2, 4), 5)
    td["tower", "action"] = torch.zeros((2, 4), dtype=torch.int64)
    with pytest.raises(ValueError, match="out of range"):
        env.step(td)


def test_world_state_of_vectorized_env_is_the_lone_env_state():
    vec = VectorizedParticleEnv("grouped_treasure_collection", 2, seed=6)
    vec.reset()
    lone = make_env("grouped_treasure_collection")
    lone.reset(seed=6 + SEED_STRIDE)
    for key, value in lone.world_state().items():
        assert np.array_equal(vec.world_state(1)[key], value), key
    with pytest.raises(ValueError):
        vec.world_state(2)


def test_wrapper_seed_chain():
    env = MAACPettingZooWrapper(make_env("rover_tower"), seed=0)
    assert env.set_seed(7) == 7 + SEED_STRIDE
    assert env.set_seed(7, static_seed=True) == 7


def test_module_name_does_not_shadow_torchrl_and_envs_does_not_import_it():
    import torchrl

    import envs.torchrl as ours

    assert torchrl.__file__ != ours.__file__ and "site-packages" in torchrl.__file__
    code = "import sys, envs, envs.render; sys.exit('torchrl' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0

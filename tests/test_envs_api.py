"""The envs' public API: PettingZoo conformance, options, state injection, seeding, batching."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test
from pettingzoo.test.seed_test import parallel_seed_test

import envs
from envs.streams import RandomStreams
from envs.treasure_collection import first_claims

NAMES = list(envs.ENV_NAMES)


# ---- PettingZoo ------------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_parallel_api(name):
    parallel_api_test(envs.make_env(name), num_cycles=300)


@pytest.mark.parametrize("name", NAMES)
def test_parallel_seed(name):
    parallel_seed_test(lambda: envs.make_env(name))


@pytest.mark.parametrize("name", NAMES)
def test_seeded_episodes_repeat_and_differ_across_seeds(name):
    def episode(seed):
        env = envs.make_env(name)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        trace = [np.concatenate([obs[a] for a in env.possible_agents])]
        while env.agents:
            obs, rew, _, _, _ = env.step({a: int(rng.integers(5)) for a in env.agents})
            trace.append(
                np.concatenate(
                    [obs[a] for a in env.possible_agents] + [np.array(list(rew.values()))]
                )
            )
        return np.concatenate(trace)

    np.testing.assert_array_equal(episode(11), episode(11))
    assert not np.array_equal(episode(11), episode(12))


@pytest.mark.parametrize(
    "name, max_cycles",
    [("rover_tower", 25), ("treasure_collection", 100), ("grouped_treasure_collection", 100)],
)
def test_truncation_at_the_episode_length_and_no_termination(name, max_cycles):
    env = envs.make_env(name)
    assert env.max_cycles == max_cycles
    env.reset(seed=0)
    for t in range(1, max_cycles + 1):
        obs, rew, term, trunc, info = env.step({a: 1 for a in env.agents})
        assert (
            set(obs) == set(rew) == set(term) == set(trunc) == set(info) == set(env.possible_agents)
        )
        assert not any(term.values())
        assert all(trunc.values()) == (t == max_cycles)
        for a, o in obs.items():
            assert env.observation_space(a).contains(o)
            assert isinstance(rew[a], float)
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    assert env.agents == env.possible_agents


def test_custom_episode_length():
    env = envs.make_env("treasure_collection", max_cycles=3)
    env.reset(seed=0)
    for _ in range(3):
        _, _, _, trunc, _ = env.step({})
    assert all(trunc.values()) and not env.agents
    with pytest.raises(ValueError, match="max_cycles"):
        env.max_cycles = 0


# ---- options ---------------------------------------------------------------------------


def test_make_env_unknown_name_lists_the_valid_ones():
    with pytest.raises(ValueError) as err:
        envs.make_env("simple_spread")
    for name in NAMES:
        assert name in str(err.value)


@pytest.mark.parametrize(
    "name, kwargs, word",
    [
        ("rover_tower", {"max_cycles": 0}, "max_cycles"),
        ("rover_tower", {"max_cycles": 2.5}, "max_cycles"),
        ("rover_tower", {"render_mode": "human"}, "human"),
        ("rover_tower", {"n_teams": 2}, "n_teams"),
        ("treasure_collection", {"n_collectors": 0}, "n_collectors"),
        ("treasure_collection", {"n_deposits": "2"}, "n_deposits"),
        ("treasure_collection", {"n_treasures": True}, "n_treasures"),
        ("treasure_collection", {"max_cycles": -1}, "max_cycles"),
        ("grouped_treasure_collection", {"n_teams": 0}, "n_teams"),
        ("grouped_treasure_collection", {"n_collectors": 4}, "n_collectors"),
    ],
)
def test_bad_options_are_refused_by_name(name, kwargs, word):
    with pytest.raises(ValueError, match=word):
        envs.make_env(name, **kwargs)


def test_generalized_counts():
    env = envs.make_env("treasure_collection", n_collectors=3, n_deposits=3, n_treasures=4)
    assert env.possible_agents == [
        "collector_0",
        "collector_1",
        "collector_2",
        "deposit_0",
        "deposit_1",
        "deposit_2",
    ]
    # own 4 + holding 3 | 5 others x (4 + 3 + 3) | 4 treasures x (2 + 3)
    assert env.observation_space("collector_0").shape == (77,)
    assert env.observation_space("deposit_2").shape == (74,)
    parallel_api_test(env, num_cycles=150)
    env.reset(seed=1)
    seen = set()
    for _ in range(150):
        env.step({a: int(np.random.default_rng(len(seen)).integers(5)) for a in env.agents})
        seen |= set(env.world_state()["treasure_type"].tolist())
        if not env.agents:
            env.reset()
    assert seen <= {0, 1, 2}

    g = envs.make_env("grouped_treasure_collection", n_teams=3)
    assert len(g.possible_agents) == 12 and g.possible_agents[6] == "deposit_0"
    # own 4 + 7 | 11 others x (4 + 7) | 6 treasures x (2 + 3 + 2)
    assert g.observation_space("deposit_5").shape == (174,)
    obs, _ = g.reset(seed=0)
    assert g.world_state()["treasure_team"].tolist() == [0, 0, 1, 1, 2, 2]
    np.testing.assert_array_equal(obs["deposit_5"][4:11], [0, 0, 1, 0, 1, 0, 0])


# ---- world states ----------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_world_state_layout_round_trip_and_copies(name):
    env = envs.make_env(name)
    env.reset(seed=4)
    for _ in range(7):
        env.step({a: 3 for a in env.agents})
    ws = env.world_state()
    assert list(ws) == list(env.scenario.state_fields)
    for key, (shape, dtype) in env.scenario.state_fields.items():
        assert ws[key].shape == shape and ws[key].dtype == np.dtype(dtype), key
    ws["agent_pos"][:] = 123.0  # a copy: the env is unaffected
    assert not (env.world_state()["agent_pos"] == 123.0).any()

    ws = env.world_state()
    other = envs.make_env(name)
    obs, _ = other.reset(options={"world_state": ws})
    want = env.scenario.observe({k: v[None] for k, v in ws.items()})
    for role, names in env.scenario.groups.items():
        for k, a in enumerate(names):
            np.testing.assert_array_equal(obs[a], want[role][0, k])
    a1 = env.step({a: 2 for a in env.agents})
    a2 = other.step({a: 2 for a in other.agents})
    for x, y in zip(a1[:2], a2[:2]):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


def _bad_states(name):
    env = envs.make_env(name)
    env.reset(seed=0)
    good = env.world_state()
    missing = dict(good)
    missing.pop("agent_vel")
    yield "agent_vel", missing
    yield "bogus", dict(good, bogus=np.zeros(3))
    yield "agent_pos", dict(good, agent_pos=good["agent_pos"][:-1])
    yield "agent_pos", dict(good, agent_pos=np.full_like(good["agent_pos"], np.nan))
    yield "agent_vel", dict(good, agent_vel=np.zeros(good["agent_vel"].shape, bool))
    if name == "rover_tower":
        yield "tower_rover", dict(good, tower_rover=good["tower_rover"].astype(np.float64))
        yield "tower_rover", dict(good, tower_rover=np.array([0, 0, 1, 2]))
        yield "tower_goal", dict(good, tower_goal=np.array([0, 6, 1, 2]))
        yield "agent_comm", dict(good, agent_comm=np.zeros((8, 4)))
    else:
        yield "treasure_alive", dict(good, treasure_alive=good["treasure_alive"].astype(float))
        yield "treasure_type", dict(good, treasure_type=np.full_like(good["treasure_type"], 2))
        yield "holding", dict(good, holding=np.full_like(good["holding"], -2))
        yield "holding", dict(good, holding=good["holding"][:-1])
    if name == "grouped_treasure_collection":
        yield "treasure_team", dict(good, treasure_team=np.full(4, 2))


@pytest.mark.parametrize("name", NAMES)
def test_bad_world_state_is_refused_naming_the_field(name):
    env = envs.make_env(name)
    for field, ws in _bad_states(name):
        with pytest.raises(ValueError, match=field):
            env.reset(options={"world_state": ws})
    with pytest.raises(ValueError, match="dict"):
        env.reset(options={"world_state": [1, 2, 3]})


def test_world_state_accepts_lists_and_ints_for_floats():
    env = envs.make_env("rover_tower")
    env.reset(seed=0)
    ws = {k: v.tolist() for k, v in env.world_state().items()}
    ws["agent_vel"] = np.zeros((8, 2), np.int64)
    env.reset(options={"world_state": ws})
    assert env.world_state()["agent_vel"].dtype == np.float64


# ---- stepping --------------------------------------------------------------------------


def test_step_checks_its_actions():
    env = envs.make_env("rover_tower")
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=0)
    for bad in (5, -1, 1.5, "a", [1, 2], np.array([0.5])):
        with pytest.raises(ValueError, match="rover_0"):
            env.step({"rover_0": bad})
    with pytest.raises(ValueError, match="rover_9"):
        env.step({"rover_9": 0})
    env.step({"rover_0": np.int64(1), "rover_1": np.array(2), "tower_0": np.array([4])})
    st = env.world_state()
    assert st["agent_vel"][0, 0] > 0 and st["agent_vel"][1, 0] < 0
    # Missing agents take action 0: rover 2 stays put, tower 1 says symbol 0.
    np.testing.assert_array_equal(st["agent_vel"][2], 0.0)
    np.testing.assert_array_equal(st["agent_comm"][5], np.eye(5)[0])
    np.testing.assert_array_equal(st["agent_comm"][4], np.eye(5)[4])


def test_render_modes():
    env = envs.make_env("treasure_collection", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.std() > 0
    quiet = envs.make_env("treasure_collection")
    quiet.reset(seed=0)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        assert quiet.render() is None


# ---- the batched core ------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_batched_core_equals_single_worlds_with_staggered_resets(name):
    """World k of a batch behaves exactly like a lone env seeded seed + 1000 k, also when the
    worlds reset at different times and CTC treasures respawn mid-episode."""
    n_worlds, seed, steps = 4, 7, 260
    lengths = [25 + 9 * k for k in range(n_worlds)]
    singles = [envs.make_env(name, max_cycles=L) for L in lengths]
    first = [s.reset(seed=seed + 1000 * k)[0] for k, s in enumerate(singles)]
    sc = envs.SCENARIOS[name]()
    streams = RandomStreams([seed + 1000 * k for k in range(n_worlds)])
    state = sc.new_state(n_worlds)
    sc.reset_worlds(state, streams)
    obs = sc.observe(state)
    for k in range(n_worlds):
        for role, names in sc.groups.items():
            for i, a in enumerate(names):
                np.testing.assert_array_equal(obs[role][k, i], first[k][a])
    rng = np.random.default_rng(0)
    t = np.zeros(n_worlds, int)
    respawns = 0
    for _ in range(steps):
        actions = rng.integers(0, 5, (n_worlds, sc.n_agents))
        if "treasure_alive" in state:
            respawns += int((~state["treasure_alive"]).sum())
        state, obs, rew = sc.step(state, actions, streams)
        t += 1
        for k, env in enumerate(singles):
            o, r, _, trunc, _ = env.step(dict(zip(env.possible_agents, actions[k].tolist())))
            np.testing.assert_array_equal(rew[k], [r[a] for a in env.possible_agents])
            for role, names in sc.groups.items():
                for i, a in enumerate(names):
                    np.testing.assert_array_equal(obs[role][k, i], o[a])
            ws = env.world_state()
            for key in sc.state_fields:
                np.testing.assert_array_equal(state[key][k], ws[key])
        done = t >= np.array(lengths)
        if done.any():
            sc.reset_worlds(state, streams, done)
            obs = sc.observe(state)
            t[done] = 0
            for k in np.flatnonzero(done):
                o, _ = singles[k].reset()
                for role, names in sc.groups.items():
                    for i, a in enumerate(names):
                        np.testing.assert_array_equal(obs[role][k, i], o[a])
    if name != "rover_tower":
        assert respawns > 0


def test_scenario_metadata_is_consistent():
    for name, cls in envs.SCENARIOS.items():
        sc = cls()
        assert sc.name == name
        flat = [a for names in sc.groups.values() for a in names]
        assert tuple(flat) == sc.agents
        for role, sl in sc.group_slices.items():
            assert sc.agents[sl] == sc.groups[role]
        assert set(sc.obs_dims) == set(sc.n_actions) == set(sc.groups)
        assert sc.agent_group(sc.agents[-1]) == list(sc.groups)[-1]
        with pytest.raises(ValueError, match="nobody"):
            sc.agent_group("nobody")


# ---- random streams --------------------------------------------------------------------


def test_streams_serve_each_worlds_own_sequence_whatever_the_blocks():
    rng = np.random.default_rng(3)
    masks = rng.random((60, 3, 7)) < 0.4
    for block in (1, 3, 1024):
        streams = RandomStreams([5, 6, 7], block_size=block)
        got = [[] for _ in range(3)]
        for m in masks:
            u = streams.uniform(m)
            assert (u[~m] == 0).all()
            for k in range(3):
                got[k].extend(u[k][m[k]].tolist())
        for k, s in enumerate((5, 6, 7)):
            np.testing.assert_array_equal(got[k], np.random.default_rng(s).random(len(got[k])))


def test_streams_batched_equals_alone_and_reseed():
    batch = RandomStreams([1, 2, 3])
    alone = RandomStreams([2])
    mask = np.array([[True, False], [True, True], [False, False]])
    a = batch.uniform(mask)
    b = alone.uniform(mask[1:2])
    np.testing.assert_array_equal(a[1], b[0])
    batch.reseed([2], worlds=[0])
    np.testing.assert_array_equal(
        batch.uniform_rows(np.array([True, False, False]), 2)[0], np.random.default_rng(2).random(2)
    )
    with pytest.raises(ValueError, match="leading axis"):
        batch.uniform(np.ones((2, 2), bool))
    with pytest.raises(ValueError, match="seed"):
        batch.reseed([1.5], worlds=[0])
    with pytest.raises(ValueError, match="range"):
        batch.reseed([1], worlds=[3])
    with pytest.raises(ValueError, match="empty"):
        RandomStreams([])


def test_streams_state_dict_round_trip():
    streams = RandomStreams([8, 9], block_size=4)
    streams.uniform(np.ones((2, 3), bool))
    saved = streams.state_dict()
    ahead = streams.uniform(np.ones((2, 11), bool))
    other = RandomStreams([0, 0], block_size=4)
    other.load_state_dict(saved)
    np.testing.assert_array_equal(other.uniform(np.ones((2, 11), bool)), ahead)
    with pytest.raises(ValueError, match="worlds"):
        RandomStreams([1]).load_state_dict(saved)


def _claims_one_by_one(cand):
    out = np.full(cand.shape[:2], -1)
    for b in range(cand.shape[0]):
        taken = set()
        for j in range(cand.shape[1]):
            for c in range(cand.shape[2]):
                if cand[b, j, c] and c not in taken:
                    out[b, j] = c
                    taken.add(c)
                    break
    return out


def test_first_claims_is_the_sequential_rule():
    rng = np.random.default_rng(0)
    for density in (0.1, 0.3, 0.6, 0.9):
        cand = rng.random((300, 6, 6)) < density
        np.testing.assert_array_equal(first_claims(cand), _claims_one_by_one(cand))

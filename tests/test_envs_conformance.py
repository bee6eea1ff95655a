"""Conformance with transitions recorded from the original MAAC environments.

Every recorded transition is replayed twice: through the PettingZoo env (reset to the recorded
state-before, one step with the recorded actions) and through the batched core (all transitions
of a file as one batch of worlds). Rewards, observations and the state-after must match to 1e-9,
except the respawned treasures' random position and colour (``after_random``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import envs
from envs.streams import RandomStreams
from envs.treasure_collection import first_claims

DATA = Path(__file__).parent / "data" / "maac_reference"
TOL = 1e-9
FILES = {
    "rover_tower_random": "rover_tower",
    "treasure_collection_random": "treasure_collection",
    "treasure_collection_scripted": "treasure_collection",
}


def _load(name):
    with np.load(DATA / f"{name}.npz") as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="module", params=sorted(FILES))
def recording(request):
    return request.param, FILES[request.param], _load(request.param)


@pytest.fixture(scope="module", params=[k for k, v in sorted(FILES.items()) if v != "rover_tower"])
def ctc_recording(request):
    return request.param, FILES[request.param], _load(request.param)


def _state(scenario, data, prefix, index):
    return {k: data[f"{prefix}_{k}"][index] for k in scenario.state_fields}


def _random_mask(data, key, shape):
    """True where a field of the state-after may differ (a respawned treasure's draw)."""
    if "after_random" not in data or key not in ("treasure_pos", "treasure_type"):
        return np.zeros(shape, bool)
    mask = data["after_random"]
    return np.broadcast_to(mask[..., None], shape) if key == "treasure_pos" else mask


def _assert_after(scenario, data, got, index=slice(None)):
    for key in scenario.state_fields:
        want = data[f"after_{key}"][index]
        have = np.asarray(got[key])
        assert have.shape == want.shape, key
        free = _random_mask(data, key, data[f"after_{key}"].shape)[index]
        err = np.abs(have.astype(np.float64) - want.astype(np.float64))[~free]
        assert err.size == 0 or err.max() <= TOL, (key, float(err.max()))


def test_every_transition_through_the_parallel_env(recording):
    name, env_name, data = recording
    env = envs.make_env(env_name)
    sc = env.scenario
    worst_obs = worst_rew = 0.0
    for i in range(len(data["t"])):
        env.reset(seed=i, options={"world_state": _state(sc, data, "before", i)})
        actions = dict(zip(env.possible_agents, data["action"][i].tolist()))
        obs, rew, term, trunc, _ = env.step(actions)
        worst_rew = max(
            worst_rew,
            max(abs(rew[a] - data["reward"][i, k]) for k, a in enumerate(env.possible_agents)),
        )
        worst_obs = max(
            worst_obs, max(np.abs(obs[a] - data[f"obs_{a}"][i]).max() for a in env.possible_agents)
        )
        after = env.world_state()
        for key in sc.state_fields:
            free = _random_mask(data, key, data[f"after_{key}"].shape)[i]
            err = np.abs(after[key].astype(float) - data[f"after_{key}"][i].astype(float))[~free]
            assert err.size == 0 or err.max() <= TOL, (name, i, key)
        assert not any(term.values()) and not any(trunc.values())
    assert worst_rew <= TOL, worst_rew
    assert worst_obs <= TOL, worst_obs


def test_every_transition_through_the_batched_core(recording):
    name, env_name, data = recording
    sc = envs.SCENARIOS[env_name]()
    n = len(data["t"])
    state = {k: v.copy() for k, v in _state(sc, data, "before", slice(None)).items()}
    state, obs, rew = sc.step(state, data["action"], RandomStreams(range(n)))
    assert np.abs(rew - data["reward"]).max() <= TOL
    for role, names in sc.groups.items():
        assert obs[role].dtype == np.float64
        for k, agent in enumerate(names):
            assert np.abs(obs[role][:, k] - data[f"obs_{agent}"]).max() <= TOL, agent
    _assert_after(sc, data, state)


def test_reset_observations(recording):
    name, env_name, data = recording
    env = envs.make_env(env_name)
    for e, i in enumerate(data["reset_index"]):
        assert data["t"][i] == 0
        obs, _ = env.reset(options={"world_state": _state(env.scenario, data, "before", i)})
        for agent in env.possible_agents:
            np.testing.assert_allclose(obs[agent], data[f"reset_obs_{agent}"][e], rtol=0, atol=TOL)


def test_recorded_respawns_are_exactly_the_dead_treasures(ctc_recording):
    name, env_name, data = ctc_recording
    # The only randomness of a step: treasures dead before the post-step, i.e. picked up in
    # the previous step; a fixed number of draws per respawn is what the streams rely on.
    np.testing.assert_array_equal(data["after_random"], ~data["before_treasure_alive"])
    assert data["after_random"].any()


def test_pickup_and_delivery_events(ctc_recording):
    name, env_name, data = ctc_recording
    sc = envs.SCENARIOS[env_name]()
    state = {k: v.copy() for k, v in _state(sc, data, "before", slice(None)).items()}
    state["agent_pos"], state["agent_vel"] = sc.physics.step(
        state["agent_pos"], state["agent_vel"], data["action"]
    )
    dist_aa, dist_at = sc._geometry(state)
    _, can_pick, d_cd, _ = sc._rewards(state, dist_aa, dist_at)
    claims = first_claims(can_pick.transpose(0, 2, 1))
    np.testing.assert_array_equal(claims, data["event_collected_by"])
    assert (claims >= 0).sum() > 0
    # A delivery empties the hand; a collector that delivered and picked up in the same step
    # ends empty too, so deliveries are the held-after-pickup hands that end empty.
    held = data["before_holding"].copy()
    rows, tr = np.nonzero(claims >= 0)
    held[rows, claims[rows, tr]] = data["before_treasure_type"][rows, tr]
    delivered = (held >= 0) & (data["after_holding"] < 0)
    np.testing.assert_array_equal(delivered, data["event_deposited"])


def _random_policy_returns(name, n_episodes, seed):
    """Per-agent return of each episode under uniform random actions, on the batched core."""
    sc = envs.SCENARIOS[name]()
    streams = RandomStreams([seed + 1000 * k for k in range(n_episodes)])
    state = sc.new_state(n_episodes)
    sc.reset_worlds(state, streams)
    rng = np.random.default_rng(seed)
    ret = np.zeros((n_episodes, sc.n_agents))
    highs = np.array([sc.n_actions[sc.agent_group(a)] for a in sc.agents])
    for _ in range(sc.episode_length):
        actions = rng.integers(0, highs, size=(n_episodes, sc.n_agents))
        state, _, rew = sc.step(state, actions, streams)
        ret += rew
    return ret.mean(axis=1)


@pytest.mark.parametrize(
    "name, n_episodes, original_mean, original_se",
    [
        ("rover_tower", 2000, -6.3, 1.0),
        ("treasure_collection", 3000, -0.65, 0.54),
        # Our CTC mean sits about 2.4 of the original's standard errors below its figure, so
        # the 3,000-episode check has little margin; 10,000 episodes pin our mean down.
        pytest.param("rover_tower", 20000, -6.3, 1.0, marks=pytest.mark.benchmark),
        pytest.param("treasure_collection", 10000, -0.65, 0.54, marks=pytest.mark.benchmark),
    ],
)
def test_random_policy_return_matches_the_original(name, n_episodes, original_mean, original_se):
    """Uniform random actions: the mean per-agent episode return is within three combined
    standard errors of the original's (measured on the MAAC code, see the spec)."""
    per_episode = _random_policy_returns(name, n_episodes, seed=0)
    mean = per_episode.mean()
    se = per_episode.std(ddof=1) / np.sqrt(n_episodes)
    combined = np.hypot(se, original_se)
    assert abs(mean - original_mean) < 3 * combined, (mean, se, original_mean, original_se)

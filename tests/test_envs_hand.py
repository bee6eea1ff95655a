"""Hand-built situations checking the spec's rules one at a time (numbers worked out by hand)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import envs
from envs.physics import ParticlePhysics

K = 1e-3  # contact margin


def _spread(n, y):
    """n points on a horizontal line, 0.5 apart (exact in binary, so distance ties are exact
    ties): no touches and no contact forces."""
    return np.stack([np.arange(n) * 0.5 - 3.0, np.full(n, y)], axis=1)


def ctc_state(n_agents=8, n_treasures=6, n_collectors=6):
    return {
        "agent_pos": _spread(n_agents, 0.0),
        "agent_vel": np.zeros((n_agents, 2)),
        "treasure_pos": _spread(n_treasures, 3.0),
        "treasure_type": np.zeros(n_treasures, np.int64),
        "treasure_alive": np.ones(n_treasures, bool),
        "holding": np.full(n_collectors, -1, np.int64),
    }


def gctc_state():
    ws = ctc_state(8, 4, 4)
    ws["treasure_team"] = np.array([0, 0, 1, 1])
    return ws


def rt_state():
    return {
        "agent_pos": _spread(8, 0.0),
        "agent_vel": np.zeros((8, 2)),
        "agent_comm": np.zeros((8, 5)),
        "landmark_pos": _spread(6, 3.0),
        "tower_rover": np.array([2, 0, 3, 1]),
        "tower_goal": np.array([5, 0, 0, 3]),
    }


def start(name, ws, seed=0):
    env = envs.make_env(name)
    obs, _ = env.reset(seed=seed, options={"world_state": ws})
    return env, obs


def idle(env):
    return {a: 0 for a in env.agents}


# ---- physics ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, agent",
    [
        ("rover_tower", "rover_1"),
        ("treasure_collection", "collector_2"),
        ("treasure_collection", "deposit_1"),
        ("grouped_treasure_collection", "deposit_3"),
    ],
)
@pytest.mark.parametrize("action, axis, sign", [(1, 0, 1), (2, 0, -1), (3, 1, 1), (4, 1, -1)])
def test_velocity_from_rest_whatever_the_mass(name, agent, action, axis, sign):
    ws = {
        "rover_tower": rt_state,
        "treasure_collection": ctc_state,
        "grouped_treasure_collection": gctc_state,
    }[name]()
    i = envs.make_env(name).possible_agents.index(agent)
    ws["agent_pos"][i] = [0.0, 10.0]  # alone: nothing to bump into on the way
    env = envs.make_env(name, max_cycles=100)
    env.reset(options={"world_state": ws})
    p0 = ws["agent_pos"][i].copy()
    expected_v, v, p = [0.225, 0.39375, 0.5203125], 0.0, p0[axis]
    for want in expected_v:
        env.step(dict(idle(env), **{agent: action}))
        v = 0.75 * v + 0.225
        p = p + sign * v * 0.1
        st = env.world_state()
        assert st["agent_vel"][i, axis] == pytest.approx(sign * want, abs=1e-15)
        assert st["agent_vel"][i, 1 - axis] == 0.0
        assert st["agent_pos"][i, axis] == pytest.approx(p, abs=1e-12)
    for _ in range(60):
        env.step(dict(idle(env), **{agent: action}))
    assert env.world_state()["agent_vel"][i, axis] == pytest.approx(sign * 0.9, abs=1e-6)


def test_towers_never_move():
    env, _ = start("rover_tower", rt_state())
    for _ in range(5):
        env.step({a: 1 for a in env.agents})
    st = env.world_state()
    np.testing.assert_array_equal(st["agent_pos"][4:], rt_state()["agent_pos"][4:])
    np.testing.assert_array_equal(st["agent_vel"][4:], 0.0)


def test_speed_is_rescaled_to_max_speed():
    phys = ParticlePhysics(
        size=[0.05], mass=1.0, accel=1.5, max_speed=1.0, movable=True, collide=False
    )
    pos, vel = phys.step(np.zeros((1, 1, 2)), np.array([[[1.2, 1.6]]]), np.array([[0]]))
    # 0.75 * (1.2, 1.6) has speed 1.5 > 1, rescaled to unit speed in the same direction.
    np.testing.assert_allclose(vel[0, 0], [0.6, 0.8], atol=1e-15)
    np.testing.assert_allclose(pos[0, 0], [0.06, 0.08], atol=1e-15)
    _, slow = phys.step(np.zeros((1, 1, 2)), np.array([[[0.6, 0.8]]]), np.array([[0]]))
    np.testing.assert_allclose(slow[0, 0], [0.45, 0.6], atol=1e-15)


def test_contact_force_with_mass_ratio():
    ws = ctc_state()
    ws["agent_pos"][0] = [5.0, 5.0]  # collector, mass 1, size 0.05
    ws["agent_pos"][7] = [5.1, 5.0]  # deposit, mass 2.25, size 0.075: overlap 0.025
    env, _ = start("treasure_collection", ws)
    env.step(idle(env))
    st = env.world_state()
    pen = K * math.log(1 + math.exp(-(0.1 - 0.125) / K))
    force = 100.0 * (-0.1) / 0.1 * pen  # on the collector, along x
    v_collector = (2.25 / 1.0) * force / 1.0 * 0.1
    v_deposit = -(1.0 / 2.25) * force / 2.25 * 0.1
    assert st["agent_vel"][0, 0] == pytest.approx(v_collector, rel=1e-12)
    assert st["agent_vel"][7, 0] == pytest.approx(v_deposit, rel=1e-12)
    assert st["agent_vel"][0, 1] == 0.0 and st["agent_vel"][7, 1] == 0.0
    # Equal and opposite momentum is *not* conserved: the fork scales by the mass ratio.
    assert 1.0 * v_collector + 2.25 * v_deposit != pytest.approx(0.0)


def test_coincident_bodies_exert_no_force():
    ws = ctc_state()
    ws["agent_pos"][1] = ws["agent_pos"][0]
    env, _ = start("treasure_collection", ws)
    env.step(idle(env))
    st = env.world_state()
    assert np.isfinite(st["agent_pos"]).all()
    np.testing.assert_array_equal(st["agent_vel"][:2], 0.0)


def test_rover_tower_has_no_collisions():
    ws = rt_state()
    ws["agent_pos"][1] = ws["agent_pos"][0] + [0.01, 0.0]
    env, _ = start("rover_tower", ws)
    env.step(idle(env))
    np.testing.assert_array_equal(env.world_state()["agent_vel"], 0.0)


# ---- Rover-Tower -----------------------------------------------------------------------


@pytest.mark.parametrize("d", [0.1, 0.3, math.sqrt(0.1724), math.sqrt(0.1726), 0.42])
def test_rover_tower_squared_distance_threshold(d):
    ws = rt_state()
    # Tower 1 pairs rover 0 with landmark 0; the rover sits at distance d, at rest.
    ws["agent_pos"][0] = ws["landmark_pos"][0] + [d, 0.0]
    env, _ = start("rover_tower", ws)
    _, rew, _, _, _ = env.step(idle(env))
    d2 = d * d
    want = -d2 + (10.0 if d2 < 0.1725 else 0.0)
    assert rew["rover_0"] == pytest.approx(want, abs=1e-12)
    assert rew["tower_1"] == rew["rover_0"]
    # Another pair (tower 2, rover 3, landmark 0 too) is far away and does not share it.
    assert rew["tower_2"] == rew["rover_3"] < -1.0


def test_rover_tower_message_reaches_its_rover_in_the_same_step():
    env, _ = start("rover_tower", rt_state())
    obs, _, _, _, _ = env.step(dict(idle(env), tower_0=3, tower_1=4))
    np.testing.assert_array_equal(obs["rover_2"][4:9], np.eye(5)[3])  # tower 0 -> rover 2
    np.testing.assert_array_equal(obs["rover_0"][4:9], np.eye(5)[4])  # tower 1 -> rover 0
    np.testing.assert_array_equal(obs["rover_2"][:4], np.eye(4)[0])
    np.testing.assert_array_equal(obs["rover_0"][:4], np.eye(4)[1])
    comm = env.world_state()["agent_comm"]
    np.testing.assert_array_equal(comm[4], np.eye(5)[3])
    np.testing.assert_array_equal(comm[:4], 0.0)


def test_rover_tower_observation_layout():
    ws = rt_state()
    ws["agent_vel"][3] = [0.2, -0.4]
    env, obs = start("rover_tower", ws)
    # tower 2 pairs rover 3 with landmark 0
    np.testing.assert_array_equal(
        obs["tower_2"], np.r_[np.eye(4)[3], ws["agent_pos"][3], ws["landmark_pos"][0]]
    )
    np.testing.assert_array_equal(
        obs["rover_3"], np.r_[np.eye(4)[2], np.zeros(5), ws["agent_pos"][3], [0.2, -0.4]]
    )


# ---- CTC -------------------------------------------------------------------------------


def test_ctc_pickup_parks_the_treasure_for_one_step_then_respawns():
    ws = ctc_state()
    ws["treasure_type"][:] = [1, 0, 0, 1, 0, 1]
    ws["agent_pos"][3] = ws["treasure_pos"][0] + [0.07, 0.0]  # 0.07 < 0.05 + 0.025
    seed = 123
    env, _ = start("treasure_collection", ws, seed=seed)
    obs, rew, _, _, _ = env.step(idle(env))
    st = env.world_state()
    pos = ws["agent_pos"]
    centroid = pos[:6].mean(axis=0)
    for k, agent in enumerate(env.possible_agents):
        if k < 6:
            nearest = np.linalg.norm(ws["treasure_pos"] - pos[k], axis=1).min()
            assert rew[agent] == pytest.approx(5.0 - 0.1 * nearest, abs=1e-12), agent
        else:
            dist = np.linalg.norm(pos[k] - centroid)
            assert rew[agent] == pytest.approx(5.0 - 0.1 * dist, abs=1e-12), agent
    assert not st["treasure_alive"][0] and st["treasure_alive"][1:].all()
    np.testing.assert_array_equal(st["treasure_pos"][0], [-999.0, -999.0])
    assert st["holding"].tolist() == [-1, -1, -1, 1, -1, -1]
    # Observations come before the post-step: the treasure was still in place.
    np.testing.assert_allclose(obs["collector_3"][62:64], [-0.07, 0.0], atol=1e-12)

    obs, rew, _, _, _ = env.step(idle(env))
    # The parked treasure shows at about -999 relative position, last (farthest).
    for agent in env.possible_agents:
        tail = obs[agent][-4:]
        np.testing.assert_allclose(
            tail[:2], -999.0 - pos[env.possible_agents.index(agent)], atol=1e-12
        )
        np.testing.assert_array_equal(tail[2:], [0.0, 1.0])
    # No more pickup reward: the collector is full; it is shaped towards deposit 1.
    to_deposit = np.linalg.norm(pos[7] - pos[3])
    assert rew["collector_3"] == pytest.approx(-0.1 * to_deposit, abs=1e-12)
    st = env.world_state()
    assert st["treasure_alive"].all()
    u = np.random.default_rng(seed).random(3)
    np.testing.assert_allclose(st["treasure_pos"][0], -0.95 + 1.9 * u[:2], rtol=0, atol=1e-15)
    assert st["treasure_type"][0] == int(u[2] * 2)
    assert st["holding"][3] == 1


def test_ctc_two_collectors_on_one_treasure_and_two_treasures_on_one_collector():
    ws = ctc_state()
    ws["agent_pos"][2] = ws["treasure_pos"][4] + [0.0, 0.06]
    ws["agent_pos"][1] = ws["treasure_pos"][4] + [0.0, -0.06]
    ws["treasure_pos"][5] = ws["agent_pos"][0] + [0.01, 0.0]
    ws["treasure_pos"][3] = ws["agent_pos"][0] + [-0.01, 0.0]
    ws["treasure_type"][:] = [0, 0, 0, 1, 1, 0]
    env, _ = start("treasure_collection", ws)
    _, rew, _, _, _ = env.step(idle(env))
    # Four touching (empty collector, alive treasure) pairs: 20 for everyone.
    assert rew["deposit_0"] == pytest.approx(
        20.0 - 0.1 * np.linalg.norm(ws["agent_pos"][6] - ws["agent_pos"][:6].mean(0)), abs=1e-12
    )
    st = env.world_state()
    # Treasure 3 (before 5) goes to collector 0; treasure 4 to collector 1, the lower index.
    assert st["holding"].tolist() == [1, 1, -1, -1, -1, -1]
    assert st["treasure_alive"].tolist() == [True, True, True, False, False, True]


def test_ctc_delivery_to_the_deposit_of_its_type_only():
    ws = ctc_state()
    ws["holding"][:] = [1, 0, -1, -1, -1, -1]
    # Collector 0 glides into deposit 1 (type 1); collector 1 (type 0) into deposit 1 too.
    ws["agent_pos"][0] = ws["agent_pos"][7] + [-0.13, 0.0]
    ws["agent_vel"][0] = [0.2, 0.0]
    ws["agent_pos"][1] = ws["agent_pos"][7] + [0.0, 0.13]
    ws["agent_vel"][1] = [0.0, -0.2]
    env, _ = start("treasure_collection", ws)
    _, rew, _, _, _ = env.step(idle(env))
    st = env.world_state()
    assert np.linalg.norm(st["agent_pos"][0] - st["agent_pos"][7]) < 0.125
    assert np.linalg.norm(st["agent_pos"][1] - st["agent_pos"][7]) < 0.125
    assert st["holding"].tolist() == [-1, 0, -1, -1, -1, -1]
    pos = st["agent_pos"]
    # Deposit 1 had collector 0 (holding type 1) nearest; deposit 0 had collector 1.
    assert rew["deposit_1"] == pytest.approx(5.0 - 0.1 * np.linalg.norm(pos[7] - pos[0]), abs=1e-12)
    assert rew["deposit_0"] == pytest.approx(5.0 - 0.1 * np.linalg.norm(pos[6] - pos[1]), abs=1e-12)
    # Collector 1 (type 0) touches deposit 1 without delivering; it is shaped to deposit 0.
    assert np.linalg.norm(pos[0] - pos[1]) > 0.1
    assert rew["collector_1"] == pytest.approx(
        5.0 - 0.1 * np.linalg.norm(pos[1] - pos[6]), abs=1e-12
    )


def test_ctc_pickup_and_delivery_in_the_same_step():
    ws = ctc_state()
    ws["treasure_type"][2] = 1
    ws["agent_pos"][4] = ws["agent_pos"][7] + [-0.13, 0.0]
    ws["agent_vel"][4] = [0.2, 0.0]
    env, _ = start("treasure_collection", ws)
    # After the physics step collector 4 is at x + 0.015; put treasure 2 right there.
    env.reset(
        options={
            "world_state": dict(
                ws,
                treasure_pos=np.vstack(
                    [
                        ws["treasure_pos"][:2],
                        ws["agent_pos"][4] + [0.015, 0.0],
                        ws["treasure_pos"][3:],
                    ]
                ),
            )
        }
    )
    _, rew, _, _, _ = env.step(idle(env))
    st = env.world_state()
    assert st["holding"][4] == -1 and not st["treasure_alive"][2]
    # Only the pickup pays this step: the collector was empty when rewards were computed.
    pos = st["agent_pos"]
    assert rew["deposit_0"] == pytest.approx(
        5.0 - 0.1 * np.linalg.norm(pos[6] - pos[:6].mean(0)), abs=1e-12
    )


def test_ctc_collisions_between_collectors_cost_five_each():
    ws = ctc_state()
    ws["agent_pos"][5] = ws["agent_pos"][4] + [0.105, 0.0]
    ws["agent_vel"][4] = [0.1, 0.0]
    ws["agent_vel"][5] = [-0.1, 0.0]
    ws["agent_pos"][6] = ws["agent_pos"][4] + [0.0, 0.13]  # a deposit, gliding in
    ws["agent_vel"][6] = [0.0, -0.2]
    env, _ = start("treasure_collection", ws)
    _, rew, _, _, _ = env.step(idle(env))
    st = env.world_state()
    pos = st["agent_pos"]
    assert np.linalg.norm(pos[4] - pos[5]) < 0.1 and np.linalg.norm(pos[4] - pos[6]) < 0.125
    for k in (4, 5):
        nearest = np.linalg.norm(st["treasure_pos"] - pos[k], axis=1).min()
        # Touching a deposit costs nothing; the other collector costs 5.
        assert rew[f"collector_{k}"] == pytest.approx(-5.0 - 0.1 * nearest, abs=1e-12)
    assert rew["deposit_0"] == pytest.approx(
        -0.1 * np.linalg.norm(pos[6] - pos[:6].mean(0)), abs=1e-12
    )


def test_ctc_shaping_targets():
    ws = ctc_state()
    ws["holding"][:] = [0, 1, -1, 1, -1, -1]
    env, _ = start("treasure_collection", ws)
    _, rew, _, _, _ = env.step(idle(env))
    pos, tp = ws["agent_pos"], ws["treasure_pos"]
    d = lambda a, b: float(np.linalg.norm(a - b))  # noqa: E731
    assert rew["collector_0"] == pytest.approx(-0.1 * d(pos[0], pos[6]), abs=1e-12)
    assert rew["collector_1"] == pytest.approx(-0.1 * d(pos[1], pos[7]), abs=1e-12)
    assert rew["collector_2"] == pytest.approx(-0.1 * min(d(pos[2], t) for t in tp), abs=1e-12)
    assert rew["deposit_0"] == pytest.approx(-0.1 * d(pos[6], pos[0]), abs=1e-12)
    assert rew["deposit_1"] == pytest.approx(
        -0.1 * min(d(pos[7], pos[1]), d(pos[7], pos[3])), abs=1e-12
    )


def test_ctc_observation_layout_and_sorting():
    ws = ctc_state()
    ws["holding"][:] = [-1, 1, -1, -1, -1, -1]
    ws["treasure_type"][:] = [0, 1, 0, 1, 0, 1]
    ws["agent_vel"][1] = [0.1, 0.2]
    env, obs = start("treasure_collection", ws)
    o = obs["collector_1"]
    assert o.shape == (86,)
    pos = ws["agent_pos"]
    np.testing.assert_array_equal(o[:6], np.r_[pos[1], [0.1, 0.2], [0.0, 1.0]])
    # Nearest others of collector 1 on the line: 0 and 2 tie at 0.5 (index breaks it), then 3.
    np.testing.assert_allclose(o[6:14], np.r_[pos[0] - pos[1], [0, 0], [0, 0, 0, 0]])
    np.testing.assert_allclose(o[14:22], np.r_[pos[2] - pos[1], [0, 0], [0, 0, 0, 0]])
    np.testing.assert_allclose(o[22:24], pos[3] - pos[1], atol=1e-15)
    d = obs["deposit_0"]
    assert d.shape == (84,)
    # Deposit 0 (index 6): nearest are collector 5 and deposit 1 (tie, index order).
    np.testing.assert_allclose(d[4:12], np.r_[pos[5] - pos[6], [0, 0], [0, 0, 0, 0]])
    np.testing.assert_allclose(d[12:20], np.r_[pos[7] - pos[6], [0, 0], [0, 1, 0, 0]])
    # Another agent's view of collector 1 carries its holding.
    np.testing.assert_allclose(
        obs["collector_0"][6:14], np.r_[pos[1] - pos[0], [0.1, 0.2], [0, 0, 0, 1]]
    )
    # Treasures: nearest first with type one-hots; all 6 listed.
    tr = o[-24:].reshape(6, 4)
    dists = np.linalg.norm(tr[:, :2], axis=1)
    assert (np.diff(dists) >= 0).all()
    assert tr[:, 2:].sum() == 6


@pytest.mark.parametrize(
    "name, sizes",
    [
        ("rover_tower", {"rover": 13, "tower": 8}),
        ("treasure_collection", {"collector": 86, "deposit": 84}),
        ("grouped_treasure_collection", {"collector": 104, "deposit": 104}),
    ],
)
def test_observation_sizes(name, sizes):
    env = envs.make_env(name)
    obs, _ = env.reset(seed=3)
    for agent in env.possible_agents:
        role = agent.split("_")[0]
        assert env.observation_space(agent).shape == (sizes[role],)
        assert env.observation_space(agent).dtype == np.float64
        assert obs[agent].shape == (sizes[role],) and obs[agent].dtype == np.float64
        assert env.action_space(agent).n == 5


# ---- Grouped CTC -----------------------------------------------------------------------


def _team_rewards(ws, team):
    env, _ = start("grouped_treasure_collection", ws)
    _, rew, _, _, _ = env.step(idle(env))
    agents = [
        f"collector_{2 * team}",
        f"collector_{2 * team + 1}",
        f"deposit_{2 * team}",
        f"deposit_{2 * team + 1}",
    ]
    return np.array([rew[a] for a in agents]), env.world_state()


def _busy_team0():
    """Team 0 picking up and delivering, far left of where team 1 will be put."""
    ws = gctc_state()
    ws["treasure_type"][:] = [1, 0, 1, 0]
    ws["agent_pos"][0] = ws["treasure_pos"][1] = [-2.0, 0.0]
    ws["holding"][:] = [-1, 1, -1, -1]
    ws["agent_pos"][5] = [-2.4, 0.0]  # deposit 1 (team 0, colour 1)
    ws["agent_pos"][1] = [-2.27, 0.0]  # collector 1 holding colour 1, gliding into it
    ws["agent_vel"][1] = [-0.2, 0.0]
    ws["agent_pos"][4] = [-2.0, 0.7]
    ws["treasure_pos"][0] = [-2.5, 0.5]
    return ws


def test_gctc_team_reward_ignores_the_other_team():
    rng = np.random.default_rng(0)
    base_r, base_st = _team_rewards(_busy_team0(), team=0)
    assert base_r[2] > 4.0 and base_r[3] > 4.0  # the events paid the team's deposits
    for _ in range(20):
        ws = _busy_team0()
        # Team 1's agents and treasures anywhere in the right half, any holding or colour.
        ws["agent_pos"][[2, 3, 6, 7]] = rng.uniform([0.0, -1.0], [1.0, 1.0], (4, 2))
        ws["agent_vel"][[2, 3, 6, 7]] = rng.uniform(-1, 1, (4, 2))
        ws["treasure_pos"][2:] = rng.uniform([0.0, -1.0], [1.0, 1.0], (2, 2))
        ws["treasure_type"][2:] = rng.integers(0, 2, 2)
        ws["treasure_alive"][2:] = rng.random(2) < 0.5
        ws["holding"][2:] = rng.integers(-1, 2, 2)
        rew, st = _team_rewards(ws, team=0)
        np.testing.assert_array_equal(rew, base_r)
        np.testing.assert_array_equal(st["holding"][:2], base_st["holding"][:2])


def test_gctc_reward_function_ignores_the_other_team_even_when_mixed():
    # Where teams overlap, the physics may push agents around; the reward, as a function of
    # the state after the physics step, must still not see the other team.
    sc = envs.SCENARIOS["grouped_treasure_collection"]()
    rng = np.random.default_rng(1)
    streams = envs.RandomStreams(range(64))
    state = sc.new_state(64)
    sc.reset_worlds(state, streams)
    state["holding"][:] = rng.integers(-1, 2, (64, 4))
    state["treasure_alive"][:] = rng.random((64, 4)) < 0.7
    state["agent_pos"][:] = rng.uniform(-0.3, 0.3, (64, 8, 2))  # crowded: many touches
    state["treasure_pos"][:] = rng.uniform(-0.3, 0.3, (64, 4, 2))
    base, _, _, _ = sc._rewards(state, *sc._geometry(state))
    team1_agents, team1_treasures = [2, 3, 6, 7], [2, 3]
    moved = {k: v.copy() for k, v in state.items()}
    moved["agent_pos"][:, team1_agents] = rng.uniform(-0.3, 0.3, (64, 4, 2))
    moved["treasure_pos"][:, team1_treasures] = rng.uniform(-0.3, 0.3, (64, 2, 2))
    moved["treasure_type"][:, team1_treasures] = rng.integers(0, 2, (64, 2))
    moved["holding"][:, 2:] = rng.integers(-1, 2, (64, 2))
    again, _, _, _ = sc._rewards(moved, *sc._geometry(moved))
    team0_agents = [0, 1, 4, 5]
    np.testing.assert_array_equal(again[:, team0_agents], base[:, team0_agents])
    assert (again[:, team1_agents] != base[:, team1_agents]).any()
    assert (base[:, team0_agents] > 1.0).any()  # events happened in team 0


def test_gctc_only_own_team_picks_up_and_delivers():
    ws = gctc_state()
    ws["treasure_type"][:] = [0, 0, 1, 1]
    ws["agent_pos"][2] = ws["treasure_pos"][0] + [0.02, 0.0]  # team-1 collector on team-0 treasure
    ws["holding"][3] = 1
    # Collector 3 (team 1, colour 1) glides into team 0's deposit of colour 1.
    ws["agent_pos"][3] = ws["agent_pos"][5] + [-0.13, 0.0]
    ws["agent_vel"][3] = [0.2, 0.0]
    env, _ = start("grouped_treasure_collection", ws)
    _, rew, _, _, _ = env.step(idle(env))
    st = env.world_state()
    assert st["treasure_alive"].all() and st["holding"].tolist() == [-1, -1, -1, 1]
    assert all(r < 0 for r in rew.values())
    # The same collector on its own team's treasure picks it up and pays its team only.
    ws2 = gctc_state()
    ws2["agent_pos"][2] = ws2["treasure_pos"][3] + [0.02, 0.0]
    env, _ = start("grouped_treasure_collection", ws2)
    _, rew, _, _, _ = env.step(idle(env))
    assert env.world_state()["holding"].tolist() == [-1, -1, 0, -1]
    assert all(rew[a] > 4.0 for a in ("collector_3", "deposit_2", "deposit_3"))
    assert all(rew[a] < 0 for a in ("collector_0", "collector_1", "deposit_0", "deposit_1"))


def test_gctc_no_shaping_while_none_of_the_team_treasures_is_alive():
    ws = gctc_state()
    ws["treasure_alive"][:2] = False
    ws["treasure_pos"][:2] = -999.0
    env, _ = start("grouped_treasure_collection", ws)
    _, rew, _, _, _ = env.step(idle(env))
    assert rew["collector_0"] == 0.0 and rew["collector_1"] == 0.0
    pos = ws["agent_pos"]
    nearest = np.linalg.norm(ws["treasure_pos"][2:] - pos[2], axis=1).min()
    assert rew["collector_2"] == pytest.approx(-0.1 * nearest, abs=1e-12)
    # Team-0 deposits fall back to their collectors' centroid.
    assert rew["deposit_1"] == pytest.approx(
        -0.1 * np.linalg.norm(pos[5] - pos[:2].mean(0)), abs=1e-12
    )


def test_gctc_observation_layout():
    ws = gctc_state()
    ws["holding"][1] = 1
    ws["treasure_type"][:] = [1, 0, 0, 1]
    env, obs = start("grouped_treasure_collection", ws)
    pos = ws["agent_pos"]
    # collector 1: team 0, no deposit colour, holds colour 1.
    o = obs["collector_1"]
    np.testing.assert_array_equal(o[:10], np.r_[pos[1], [0, 0], [1, 0], [0, 0], [0, 1]])
    # its nearest: collector 0 and collector 2 tie (index order), both empty.
    np.testing.assert_allclose(o[10:20], np.r_[pos[0] - pos[1], [0, 0], [1, 0, 0, 0, 0, 0]])
    np.testing.assert_allclose(o[20:30], np.r_[pos[2] - pos[1], [0, 0], [0, 1, 0, 0, 0, 0]])
    # deposit 3 (team 1, colour 1) ends the line: its nearest is deposit 2 (team 1, colour 0).
    d = obs["deposit_3"]
    np.testing.assert_array_equal(d[:10], np.r_[pos[7], [0, 0], [0, 1], [0, 1], [0, 0]])
    np.testing.assert_allclose(d[10:20], np.r_[pos[6] - pos[7], [0, 0], [0, 1, 1, 0, 0, 0]])
    tr = d[-24:].reshape(4, 6)
    # Treasures on the y = 3 line, farthest last; treasure 3 (team 1, colour 1) is nearest.
    np.testing.assert_allclose(tr[0], np.r_[ws["treasure_pos"][3] - pos[7], [0, 1], [0, 1]])
    assert (np.diff(np.linalg.norm(tr[:, :2], axis=1)) >= 0).all()


def test_gctc_relevance_is_the_own_team():
    sc = envs.SCENARIOS["grouped_treasure_collection"]()
    rel = sc.relevance(sc.new_state(2))
    assert rel.shape == (2, 8, 8)
    assert sorted(np.flatnonzero(rel[0, 0]).tolist()) == [1, 4, 5]
    assert sorted(np.flatnonzero(rel[1, 7]).tolist()) == [2, 3, 6]


def test_rover_tower_relevance_is_the_partner():
    sc = envs.SCENARIOS["rover_tower"]()
    state = sc.new_state(1)
    state["tower_rover"][0] = [2, 0, 3, 1]
    rel = sc.relevance(state)[0]
    assert np.flatnonzero(rel[2]).tolist() == [4] and np.flatnonzero(rel[4]).tolist() == [2]
    assert rel.sum() == 8

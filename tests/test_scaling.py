"""Scaled-up environments (Rover-Tower n_pairs, Grouped CTC n_teams) and MAAC's counterfactual
baseline at any size: Q_i(o, ·) does not depend on agent i's own action, with shared or
unshared parameters, batch statistics (train mode) or running ones (eval mode), and masks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from envs.ground_truth import attention_ground_truth
from envs.registry import scenario_class
from envs.streams import RandomStreams
from envs.torchrl import make_torchrl_env
from torchrl_sparse_attn import SparseAttentionCritic
from torchrl_sparse_attn.specs import AttentionCriticGroupSpec


def _reset(scenario, n_worlds=3, seed=0):
    state = scenario.new_state(n_worlds)
    scenario.reset_worlds(state, RandomStreams([seed + 1000 * k for k in range(n_worlds)]))
    return state


@pytest.mark.parametrize("n_pairs", [1, 8, 16, 32])
def test_rover_tower_layout_generalizes_to_any_number_of_pairs(n_pairs):
    sc = scenario_class("rover_tower")(n_pairs=n_pairs)
    assert len(sc.groups["rover"]) == len(sc.groups["tower"]) == n_pairs
    assert sc.obs_dims == {"rover": n_pairs + 9, "tower": n_pairs + 4}
    state = _reset(sc)
    rng = np.random.default_rng(0)
    actions = np.concatenate(
        [rng.integers(0, 5, (3, n_pairs)), rng.integers(0, 5, (3, n_pairs))], axis=1
    )
    state, obs, rew = sc.step(state, actions, RandomStreams([0, 1000, 2000]))
    assert obs["rover"].shape == (3, n_pairs, n_pairs + 9)
    # the ground truth read back from the observations is the state's pairing
    assert (
        attention_ground_truth("rover_tower", obs, n_pairs=n_pairs) == sc.relevance(state)
    ).all()
    # a rover and its tower share their reward
    rover_of_tower = state["tower_rover"]
    assert np.allclose(rew[np.arange(3)[:, None], rover_of_tower], rew[:, n_pairs:])


@pytest.mark.parametrize("n_teams", [1, 4, 8])
def test_grouped_ctc_layout_generalizes_to_any_number_of_teams(n_teams):
    sc = scenario_class("grouped_treasure_collection")(n_teams=n_teams)
    n_agents = 4 * n_teams  # 2 collectors + 2 deposits per team
    assert len(sc.agents) == n_agents
    state = _reset(sc, n_worlds=2)
    obs = sc.observe(state)
    assert all(o.shape[1] == 2 * n_teams for o in obs.values())
    size = 4 * n_teams * (n_teams + 8) + 2 * n_teams * (n_teams + 4)  # the docstring's formula
    assert sc.obs_dims == {"collector": size, "deposit": size}
    assert all(o.shape[-1] == size for o in obs.values())
    gt = attention_ground_truth("grouped_treasure_collection", obs, n_teams=n_teams)
    assert (gt == sc.relevance(state)).all()
    assert gt.sum(-1).tolist() == [[3] * n_agents] * 2  # the three team-mates


def test_the_default_rover_tower_is_the_original():
    default, explicit = scenario_class("rover_tower")(), scenario_class("rover_tower")(n_pairs=4)
    a, b = _reset(default, seed=7), _reset(explicit, seed=7)
    assert all(np.array_equal(a[k], b[k]) for k in a) and default.n_landmarks == 6


def test_scaled_rover_tower_backends_agree():
    kw = dict(num_envs=2, seed=3, n_pairs=8)
    pz = make_torchrl_env("rover_tower", backend="pettingzoo", **kw)
    vec = make_torchrl_env("rover_tower", backend="vectorized", **kw)
    torch.manual_seed(0)
    actions = [pz.full_action_spec.rand() for _ in range(5)]
    for env in (pz, vec):
        env.set_seed(3)
    ta, tb = pz.reset(), vec.reset()
    for act in actions:
        ta.update(act)
        tb.update(act)
        ta, tb = pz.step(ta), vec.step(tb)
        for g in ("rover", "tower"):
            assert torch.allclose(ta["next", g, "observation"], tb["next", g, "observation"])
        ta, tb = ta["next"].clone(), tb["next"].clone()
    pz.close()


def _critic(specs, shared, normalizer):
    kw = {"gamma": 0.1} if normalizer == "sparsemax" else {}
    return SparseAttentionCritic(
        specs, normalizer=normalizer, hidden_dim=32, n_heads=4, share_params=shared, **kw
    )


def _inputs(specs, batch, masks, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = {k: torch.randn(batch, s.n_agents, s.obs_dim, generator=g) for k, s in specs.items()}
    act = {
        k: torch.randint(0, s.n_actions, (batch, s.n_agents), generator=g) for k, s in specs.items()
    }
    mask = None
    if masks:
        mask = {k: torch.rand(batch, s.n_agents, generator=g) > 0.2 for k, s in specs.items()}
    return obs, act, mask


def _q(critic, obs, act, mask):
    net = critic.module
    groups = list(obs)
    values, _, _ = net.compute(
        [obs[k] for k in groups],
        [act[k] for k in groups],
        None if mask is None else [mask[k] for k in groups],
    )
    return dict(zip(groups, values))


TEAMS = {
    "rover": AttentionCriticGroupSpec(n_agents=6, obs_dim=15, n_actions=5),
    "tower": AttentionCriticGroupSpec(n_agents=6, obs_dim=10, n_actions=5),
}


@pytest.mark.parametrize("normalizer", ["softmax", "sparsemax"])
@pytest.mark.parametrize("shared", [False, True], ids=["unshared", "shared"])
@pytest.mark.parametrize("mode", ["train", "eval"])
@pytest.mark.parametrize("masks", [False, True], ids=["dense", "masked"])
def test_q_i_does_not_depend_on_agent_i_own_action(normalizer, shared, mode, masks):
    torch.manual_seed(0)
    critic = _critic(TEAMS, shared, normalizer)
    obs, act, mask = _inputs(TEAMS, batch=64, masks=masks)
    if mode == "eval":
        critic.train()
        with torch.no_grad():
            _q(critic, obs, act, mask)  # running statistics away from their initial values
        critic.eval()
    else:
        critic.train()
    with torch.no_grad():
        base = _q(critic, obs, act, mask)
        g = torch.Generator().manual_seed(1)
        for group, spec in TEAMS.items():
            for i in range(spec.n_agents):
                changed = {k: v.clone() for k, v in act.items()}
                # every sample's action of agent i: batch statistics see the change too
                changed[group][:, i] = torch.randint(0, spec.n_actions, (64,), generator=g)
                out = _q(critic, obs, changed, mask)
                assert torch.equal(out[group][:, i], base[group][:, i]), (group, i)
                # ... while the other agents' Q-values do see it (the test can fail)
                others = [j for j in range(spec.n_agents) if j != i]
                assert not torch.equal(out[group][:, others], base[group][:, others])

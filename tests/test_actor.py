"""Tests of MAAC's policies (make_maac_actor / MAACActor): keys and shapes, sampling modes,
log-probabilities, agreement with per-agent torch layers, parameter sharing, from_env, errors."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_sparse_attn.actor import MAACActor, MAACActorGroupSpec, make_maac_actor
from torchrl_sparse_attn.critic import AttentionCriticGroupSpec, SparseAttentionCritic
from torchrl_sparse_attn.testing import make_random_teams_env

LAYOUTS = {
    "rover_tower": {"rover": (4, 13, 5), "tower": (4, 8, 5)},
    "ctc": {"collector": (6, 86, 5), "deposit": (2, 84, 5)},
    "gctc": {"collector": (4, 104, 5), "deposit": (4, 104, 5)},
    "single": {"agent": (3, 10, 4)},
}


def make_specs(layout, one_hot=False):
    return {g: MAACActorGroupSpec(n, d, a, one_hot=one_hot) for g, (n, d, a) in layout.items()}


def make_td(specs, batch=(6,), seed=0):
    gen = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            g: {"observation": torch.randn(*batch, s.n_agents, s.obs_dim, generator=gen)}
            for g, s in specs.items()
        },
        batch_size=batch,
    )


@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
@pytest.mark.parametrize("one_hot", [False, True])
def test_keys_and_shapes(layout, batch, one_hot):
    specs = make_specs(LAYOUTS[layout], one_hot=one_hot)
    actor = make_maac_actor(specs)
    with set_exploration_type(ExplorationType.RANDOM):
        td = actor(make_td(specs, batch=batch))
    for g, s in specs.items():
        assert td[g, "logits"].shape == (*batch, s.n_agents, s.n_actions)
        assert td[g, "action_log_prob"].shape == (*batch, s.n_agents)
        action = td[g, "action"]
        assert action.dtype == torch.int64
        if one_hot:
            assert action.shape == (*batch, s.n_agents, s.n_actions)
            assert (action.sum(-1) == 1).all()
        else:
            assert action.shape == (*batch, s.n_agents)
            assert ((action >= 0) & (action < s.n_actions)).all()
    assert set(actor.out_keys) == {
        (g, k) for g in specs for k in ("logits", "action", "action_log_prob")
    }
    assert actor.group_names == list(specs)


@pytest.mark.parametrize("one_hot", [False, True])
def test_deterministic_mode_is_argmax(one_hot):
    specs = make_specs(LAYOUTS["ctc"], one_hot=one_hot)
    actor = make_maac_actor(specs, hidden_dim=32)
    td = make_td(specs, batch=(50,), seed=1)
    for context in (set_exploration_type(ExplorationType.DETERMINISTIC), _no_context()):
        with context:
            out = actor(td.clone())
        for g in specs:
            greedy = out[g, "logits"].argmax(-1)
            action = out[g, "action"].argmax(-1) if one_hot else out[g, "action"]
            assert torch.equal(action, greedy)


class _no_context:
    """No exploration type set: TorchRL's probabilistic actors then act deterministically."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_random_mode_samples_from_the_softmax():
    specs = {"agent": MAACActorGroupSpec(2, 3, 4)}
    actor = make_maac_actor(specs, hidden_dim=16).eval()
    obs = torch.randn(1, 2, 3).expand(4000, 2, 3)
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.RANDOM):
        out = actor(TensorDict({"agent": {"observation": obs}}, batch_size=[4000]))
    probs = out["agent", "logits"][0].softmax(-1)  # [2, 4]
    freq = torch.nn.functional.one_hot(out["agent", "action"], 4).float().mean(0)
    torch.testing.assert_close(freq, probs, atol=0.04, rtol=0)
    assert (out["agent", "action"] != out["agent", "logits"].argmax(-1)).any()


@pytest.mark.parametrize("one_hot", [False, True])
def test_log_prob_matches_log_softmax_of_the_logits(one_hot):
    specs = make_specs(LAYOUTS["rover_tower"], one_hot=one_hot)
    actor = make_maac_actor(specs, hidden_dim=32)
    with set_exploration_type(ExplorationType.RANDOM):
        out = actor(make_td(specs, batch=(64,), seed=2))
    for g in specs:
        logp = out[g, "logits"].log_softmax(-1)
        action = out[g, "action"].argmax(-1) if one_hot else out[g, "action"]
        expected = logp.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(out[g, "action_log_prob"], expected)
        dist = actor.group_actor(g).get_dist(out)
        torch.testing.assert_close(dist.log_prob(out[g, "action"]), expected)


def _torch_policy(obs_dim, n_actions, hidden, id_dim):
    """One agent's policy with torch's own layers: BN on the observation, then the MLP."""
    return nn.ModuleDict(
        {
            "norm": nn.BatchNorm1d(obs_dim, affine=False),
            "mlp": nn.Sequential(
                nn.Linear(obs_dim + id_dim, hidden),
                nn.LeakyReLU(),
                nn.Linear(hidden, hidden),
                nn.LeakyReLU(),
                nn.Linear(hidden, n_actions),
            ),
        }
    )


@pytest.mark.parametrize("share", [False, True])
def test_agrees_with_per_agent_torch_layers(share):
    spec = MAACActorGroupSpec(3, 7, 4)
    actor = make_maac_actor({"team": spec}, hidden_dim=16, share_params=share)
    net = actor.group_actor("team").module[0].module
    id_dim = 3 if share else 0
    policies = [_torch_policy(7, 4, 16, id_dim) for _ in range(3)]
    with torch.no_grad():
        for k, pol in enumerate(policies):
            w = 0 if share else k
            for layer, lin in zip((net.fc1, net.fc2, net.fc3), pol["mlp"][::2]):
                lin.weight.copy_(layer.weight[w].T)
                lin.bias.copy_(layer.bias[w, 0])
    for step, train in enumerate((True, True, False)):
        actor.train(train)
        for pol in policies:
            pol.train(train)
        obs = torch.randn(2, 9, 3, 7) * (step + 1)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            td = TensorDict({"team": {"observation": obs}}, batch_size=[2, 9])
            logits = actor(td)["team", "logits"]
        for k, pol in enumerate(policies):
            x = pol["norm"](obs[:, :, k].reshape(18, 7))
            if share:
                x = torch.cat([x, torch.eye(3)[k].expand(18, 3)], -1)
            expected = pol["mlp"](x).reshape(2, 9, 4)
            torch.testing.assert_close(logits[:, :, k], expected, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(net.norm.running_mean[k], pol["norm"].running_mean)
            torch.testing.assert_close(net.norm.running_var[k], pol["norm"].running_var)


def test_shared_and_unshared_parameters():
    specs = make_specs(LAYOUTS["ctc"])
    unshared = make_maac_actor(specs, hidden_dim=16)
    shared = make_maac_actor(specs, hidden_dim=16, share_params=True)
    mixed = make_maac_actor(specs, hidden_dim=16, share_params={"deposit": True})

    def n_params(actor, group):
        return sum(p.numel() for p in actor.group_actor(group).parameters())

    fc = lambda d, n: (d + n) * 16 + 16 + 16 * 16 + 16 + 16 * 5 + 5  # noqa: E731
    assert n_params(unshared, "collector") == 6 * fc(86, 0)
    assert n_params(shared, "collector") == fc(86, 6)
    assert n_params(mixed, "collector") == 6 * fc(86, 0)
    assert n_params(mixed, "deposit") == fc(84, 2)
    td = make_td(specs, batch=(8,), seed=3)
    unshared.eval()
    shared.eval()
    base_u, base_s = unshared(td.clone()), shared(td.clone())
    with torch.no_grad():
        unshared.group_actor("collector").module[0].module.fc3.bias[0] += 1.0
        shared.group_actor("collector").module[0].module.fc3.bias[0] += 1.0
    new_u, new_s = unshared(td.clone()), shared(td.clone())
    # Unshared: only agent 0's logits move; shared: every agent's do.
    diff_u = (new_u["collector", "logits"] - base_u["collector", "logits"]).abs().sum((0, 2))
    diff_s = (new_s["collector", "logits"] - base_s["collector", "logits"]).abs().sum((0, 2))
    assert diff_u[0] > 0 and (diff_u[1:] == 0).all()
    assert (diff_s > 0).all()
    # The agent index keeps identical observations apart under shared weights.
    same = td.clone()
    same["collector", "observation"][:] = same["collector", "observation"][:, :1]
    logits = shared(same)["collector", "logits"]
    assert not torch.allclose(logits[:, 0], logits[:, 1])


def test_gradients_reach_every_parameter():
    specs = make_specs(LAYOUTS["rover_tower"])
    actor = make_maac_actor(specs, hidden_dim=16, share_params={"tower": True})
    with set_exploration_type(ExplorationType.RANDOM):
        out = actor(make_td(specs, batch=(32,), seed=4))
    loss = sum(out[g, "action_log_prob"].sum() + out[g, "logits"].square().mean() for g in specs)
    loss.backward()
    for name, p in actor.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_input_norm_off_has_no_buffers_and_is_mode_independent():
    specs = make_specs(LAYOUTS["single"])
    actor = make_maac_actor(specs, hidden_dim=16, input_norm=False)
    assert not list(actor.buffers())
    td = make_td(specs, batch=(5,), seed=5)
    a = actor.train()(td.clone())["agent", "logits"]
    b = actor.eval()(td.clone())["agent", "logits"]
    torch.testing.assert_close(a, b)


def test_built_from_critic_group_specs_uses_the_same_keys():
    critic_specs = {
        "rover": AttentionCriticGroupSpec(4, 13, 5, obs_key=("rover", "obs")),
        "tower": AttentionCriticGroupSpec(4, 8, 5),
    }
    critic = SparseAttentionCritic(critic_specs, hidden_dim=16, n_heads=2)
    actor = make_maac_actor(critic.group_specs, hidden_dim=16)
    assert actor.group_specs["rover"].obs_key == ("rover", "obs")
    td = TensorDict(
        {"rover": {"obs": torch.randn(7, 4, 13)}, "tower": {"observation": torch.randn(7, 4, 8)}},
        batch_size=[7],
    )
    with set_exploration_type(ExplorationType.RANDOM):
        td = actor(td)
    td = critic(td)
    assert td["rover", "action_value"].shape == (7, 4, 5)


# --------------------------------------------------------------------------------------------
# from_env


@pytest.mark.parametrize("categorical", [True, False])
def test_from_env_rollout(categorical):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = make_random_teams_env(categorical_actions=categorical)
    actor = make_maac_actor(env, hidden_dim=16).eval()
    assert actor.group_names == ["scout", "base"]
    assert actor.group_specs["scout"].one_hot == (not categorical)
    with set_exploration_type(ExplorationType.RANDOM):
        td = env.rollout(5, policy=actor)
    assert td["scout", "logits"].shape == (5, 2, 4)
    assert td["base", "action_log_prob"].shape == (5, 1)
    for g in ("scout", "base"):
        assert env.full_action_spec_unbatched[g, "action"].is_in(td[g, "action"][0])
    critic = SparseAttentionCritic.from_env(env, hidden_dim=16, n_heads=2)
    assert critic(td)["scout", "action_value"].shape == (5, 2, 4)


# --------------------------------------------------------------------------------------------
# errors


def test_bad_inputs_raise_clear_errors():
    specs = make_specs(LAYOUTS["rover_tower"])
    actor = make_maac_actor(specs, hidden_dim=16)
    td = make_td(specs)
    td["rover", "observation"] = torch.randn(6, 4, 12)
    with pytest.raises(ValueError, match=r"observations of shape \[\*B, 4, 13\]"):
        actor(td)
    with pytest.raises(ValueError, match="Unknown group 'medic'"):
        actor.group_actor("medic")
    with pytest.raises(ValueError, match="unknown group"):
        make_maac_actor(specs, share_params={"medic": True})
    with pytest.raises(ValueError, match="unknown group"):
        MAACActor(specs, action_specs={"medic": None})
    with pytest.raises(TypeError, match="MAACActorGroupSpec or an AttentionCriticGroupSpec"):
        make_maac_actor({"rover": (4, 13, 5)})
    with pytest.raises(TypeError, match="TorchRL multi-agent env or a mapping"):
        make_maac_actor([("rover", 4, 13, 5)])
    with pytest.raises(ValueError, match="n_actions must be >= 1"):
        make_maac_actor({"rover": MAACActorGroupSpec(4, 13, 0)})


if __name__ == "__main__":
    pytest.main([__file__, "-q"])

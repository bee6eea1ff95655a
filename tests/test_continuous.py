"""Continuous actions: the critic's action-input mode against a per-agent loop, how Q_i depends
on the actions, the reparameterized policy gradient reaching each agent's own policy only, the
tanh-Gaussian policies' bounds and log-densities, and the learned temperature."""

from __future__ import annotations

import contextlib
import math

import pytest
import torch
from gymnasium.spaces import Box
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_sparse_attn import (
    AttentionCriticGroupSpec,
    MAACActorGroupSpec,
    MAACLoss,
    MAACUpdater,
    SparseAttentionCritic,
    make_maac_actor,
)
from torchrl_sparse_attn.loss import _squashed_sample
from torchrl_sparse_attn.testing import ReferenceLoopAttentionCritic, make_random_teams_env

SIZES = {"a": (3, 5, 2), "b": (2, 4, 3)}  # n_agents, obs_dim, action dims
SMALL = {"hidden_dim": 16, "n_heads": 2}


def _critic_specs(mask=False):
    return {
        g: AttentionCriticGroupSpec(
            n, d, a, continuous=True, mask_key=(g, "mask") if mask else None
        )
        for g, (n, d, a) in SIZES.items()
    }


def _inputs(batch=7, seed=0):
    gen = torch.Generator().manual_seed(seed)
    obs = [torch.randn(batch, n, d, generator=gen) for n, d, _ in SIZES.values()]
    act = [torch.rand(batch, n, a, generator=gen) * 2 - 1 for n, _, a in SIZES.values()]
    return obs, act


@pytest.mark.parametrize(
    "normalizer,kwargs",
    [("softmax", {}), ("sparsemax", {"gamma": 0.1}), ("entmax15", {})],
    ids=["softmax", "sparsemax-g0.1", "entmax15"],
)
@pytest.mark.parametrize("mode", ["eval", "train"])
def test_action_input_critic_equals_a_per_agent_loop(normalizer, kwargs, mode):
    torch.manual_seed(0)
    critic = SparseAttentionCritic(
        _critic_specs(), normalizer=normalizer, return_attention=True, **SMALL, **kwargs
    )
    critic.train(mode == "train")
    ref = ReferenceLoopAttentionCritic.from_net(critic.module)
    obs, act = _inputs()
    values, attention, regs = critic.module.compute(obs, act)
    ref_values, ref_attention, ref_regs = ref.compute(obs, act)
    for got, want in zip(values, ref_values):
        assert got.shape == want.shape and got.shape[-1] == 1
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    for got, want in zip(attention, ref_attention):
        torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)
    for got, want in zip(regs, ref_regs):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_a_scheduled_and_a_learned_gamma_act_on_the_action_input_critic():
    torch.manual_seed(0)
    obs, act = _inputs()
    critic = SparseAttentionCritic(_critic_specs(), normalizer="sparsemax", **SMALL).eval()
    before = critic.module.compute(obs, act)[0][0]
    critic.set_gamma(0.01)
    assert not torch.allclose(before, critic.module.compute(obs, act)[0][0])
    learned = SparseAttentionCritic(
        _critic_specs(), normalizer="sparsemax", gamma=0.5, learn_gamma=True, **SMALL
    )
    q = learned.module.compute(obs, act)[0]
    sum(v.sum() for v in q).backward()
    (log_gamma,) = learned.gamma_parameters()
    assert log_gamma.grad is not None and bool((log_gamma.grad != 0).any())


def _q(critic, obs, act, mask=None):
    return critic.module.compute(obs, act, mask)[0]


def test_q_i_depends_on_its_own_action_and_on_the_others_only_through_attention():
    """Changing a_i moves Q_i; changing a_j moves Q_i while i attends to j, and not at all when
    j is masked out of i's attention (the only way a_j reaches Q_i is the attention)."""
    torch.manual_seed(0)
    critic = SparseAttentionCritic(_critic_specs(mask=True), **SMALL).eval()
    obs, act = _inputs(batch=5)
    present = [torch.ones(5, n, dtype=torch.bool) for n, _, _ in SIZES.values()]
    base = _q(critic, obs, act, present)
    # a_i of agent a_0 alone moves Q of a_0
    moved = [a.clone() for a in act]
    moved[0][:, 0] += 0.5
    changed = _q(critic, obs, moved, present)
    assert not torch.allclose(changed[0][:, 0], base[0][:, 0])
    # b_1's action moves a_0's Q while a_0 attends to b_1 ...
    other = [a.clone() for a in act]
    other[1][:, 1] += 0.5
    assert not torch.allclose(_q(critic, obs, other, present)[0][:, 0], base[0][:, 0])
    # ... and leaves it exactly as it was once b_1 is out of everybody's attention
    absent = [p.clone() for p in present]
    absent[1][:, 1] = False
    without = _q(critic, obs, act, absent)
    assert torch.equal(_q(critic, obs, other, absent)[0], without[0])
    assert torch.equal(_q(critic, obs, other, absent)[1][:, 0], without[1][:, 0])


def test_own_action_gradients_give_each_q_the_gradient_of_its_own_action_only():
    torch.manual_seed(0)
    critic = SparseAttentionCritic(_critic_specs(), **SMALL).train()
    obs, act = _inputs()
    for split in (False, True):
        leaves = [a.clone().requires_grad_(True) for a in act]
        ctx = critic.own_action_gradients() if split else contextlib.nullcontext()
        with ctx:
            values = critic.module.compute(obs, leaves)[0]
        values[0][:, 1].sum().backward()  # agent a_1's Q
        b_grad = leaves[1].grad if leaves[1].grad is not None else torch.zeros_like(leaves[1])
        others = torch.cat([leaves[0].grad[:, [0, 2]].flatten(), b_grad.flatten()])
        assert bool((leaves[0].grad[:, 1] != 0).any())
        assert bool((others == 0).all()) == split  # the others' actions: through attention
    # the values themselves are the same with and without the split
    with critic.own_action_gradients():
        split_values = critic.module.compute(obs, act)[0]
    critic.eval()
    for got, want in zip(split_values, critic.train().module.compute(obs, act)[0]):
        torch.testing.assert_close(got, want)


def _continuous_setup(seed=0, learn_alpha=False):
    torch.manual_seed(seed)
    critic = SparseAttentionCritic(_critic_specs(), return_attention=True, **SMALL)
    actor = make_maac_actor(
        {
            g: MAACActorGroupSpec(n, d, a, continuous=True, action_low=-2.0, action_high=3.0)
            for g, (n, d, a) in SIZES.items()
        },
        hidden_dim=16,
    )
    loss = MAACLoss(actor, critic, alpha=0.1, learn_alpha=learn_alpha)
    return actor, critic, loss


def _batch(batch=16, seed=1):
    gen = torch.Generator().manual_seed(seed)
    data = {}
    for g, (n, d, a) in SIZES.items():
        data[g, "observation"] = torch.randn(batch, n, d, generator=gen)
        data[g, "action"] = torch.rand(batch, n, a, generator=gen) * 5 - 2
        data["next", g, "observation"] = torch.randn(batch, n, d, generator=gen)
        data["next", g, "reward"] = torch.randn(batch, n, 1, generator=gen)
        data["next", g, "terminated"] = torch.zeros(batch, n, 1, dtype=torch.bool)
    return TensorDict(data, batch_size=[batch])


def _policy_grads(loss, actor, batch, seed):
    actor.zero_grad(set_to_none=True)
    torch.manual_seed(seed)
    value, _ = loss.actor_loss(batch)
    value.backward()
    return {name: p.grad.clone() for name, p in actor.named_parameters()}


def test_reparameterized_policy_gradients_reach_each_agents_own_policy_only(monkeypatch):
    """Agent k's policy gradient comes from Q_k alone: changing another agent's Q head leaves
    it as it was (bit for bit), while it changes that agent's own; without the critic's
    own-action split it would not (the check can fail)."""
    actor, critic, loss = _continuous_setup()
    batch = _batch()
    before = _policy_grads(loss, actor, batch, seed=3)
    group = critic.module.groups[0]  # agents a_0, a_1, a_2
    with torch.no_grad():
        group.q_out.weight[2].mul_(-3.0)  # agent a_2's Q head only
        group.q_out.bias[2].add_(1.0)
    after = _policy_grads(loss, actor, batch, seed=3)
    stacked = [n for n, p in actor.named_parameters() if p.shape[0] == 3]  # group a's policies
    assert stacked
    for name in stacked:
        assert torch.equal(before[name][:2], after[name][:2]), name  # a_0 and a_1 unchanged
    assert any(not torch.equal(before[n][2], after[n][2]) for n in stacked)  # a_2 changed
    for name in (n for n, p in actor.named_parameters() if p.shape[0] == 2):  # group b
        assert torch.equal(before[name], after[name]), name

    # the same check on a loss whose critic lets every action into every Q fails
    monkeypatch.setattr(type(critic), "own_action_gradients", lambda self: contextlib.nullcontext())
    naive_before = _policy_grads(loss, actor, batch, seed=3)
    with torch.no_grad():
        group.q_out.weight[2].mul_(-3.0)
    naive_after = _policy_grads(loss, actor, batch, seed=3)
    assert any(not torch.equal(naive_before[n][:2], naive_after[n][:2]) for n in stacked)


def test_the_policy_loss_leaves_the_critic_and_the_critic_loss_leaves_the_policies():
    actor, critic, loss = _continuous_setup()
    batch = _batch()
    loss.actor_loss(batch)[0].backward()
    assert all(p.grad is None for p in critic.parameters())
    actor.zero_grad(set_to_none=True)
    loss.qvalue_loss(batch)[0].backward()
    assert all(p.grad is None for p in actor.parameters())
    assert any(p.grad is not None for p in critic.parameters())


def test_squashed_samples_stay_in_bounds_and_their_log_density_is_torchrls():
    from torchrl.modules import TanhNormal

    torch.manual_seed(0)
    loc, scale = torch.randn(2000, 3) * 2, torch.rand(2000, 3) + 0.1
    low, high = torch.tensor([-2.0, 0.0, -1.0]), torch.tensor([3.0, 1.0, 1.0])
    action, log_pi = _squashed_sample(loc, scale, low, high)
    assert bool(((action >= low) & (action <= high)).all())
    inner = action[(action > low + 1e-3).all(-1) & (action < high - 1e-3).all(-1)]
    dist = TanhNormal(loc, scale, low=low, high=high)
    keep = (action > low + 1e-3).all(-1) & (action < high - 1e-3).all(-1)
    assert inner.shape[0] > 500
    torch.testing.assert_close(log_pi[keep], dist.log_prob(action)[keep], atol=2e-3, rtol=1e-3)


def test_the_actor_acts_in_each_envs_own_bounds_and_greedy_is_the_squashed_mean():
    env = make_random_teams_env(
        {"rover": (2, 4, Box(0.0, 1.0, (2,))), "drone": (1, 3, Box(-5.0, -1.0, (3,)))}
    )
    actor = make_maac_actor(env, hidden_dim=8)
    specs = actor.group_specs
    assert specs["rover"].continuous and specs["drone"].n_actions == 3
    td = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        sampled = actor(td.clone())
    assert bool(((sampled["rover", "action"] >= 0) & (sampled["rover", "action"] <= 1)).all())
    drone = sampled["drone", "action"]
    assert bool(((drone >= -5) & (drone <= -1)).all())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = actor(td.clone())
    loc = greedy["drone", "loc"]
    torch.testing.assert_close(greedy["drone", "action"], -3.0 + 2.0 * torch.tanh(loc))


def test_the_learned_temperature_moves_toward_its_target_entropy():
    actor, critic, loss = _continuous_setup(learn_alpha=True)
    assert loss.target_entropy == {"a": -2.0, "b": -3.0}
    updater = MAACUpdater(loss)
    batch = _batch()
    alpha0 = float(loss.alpha)
    out = updater.update(batch)
    # the untrained policies' entropy is far above -dims: alpha falls
    assert out["alpha"] < alpha0 and math.isclose(out["alpha"], float(loss.log_alpha.exp()))
    assert "alpha_optim" in updater.state_dict()
    with pytest.raises(ValueError, match="tunes the temperature of continuous policies"):
        discrete = {"x": AttentionCriticGroupSpec(2, 3, 4)}
        MAACLoss(
            make_maac_actor(discrete),
            SparseAttentionCritic(discrete),
            attention_reg=0,
            learn_alpha=True,
        )


def test_a_critic_of_mixed_action_kinds_is_refused_by_the_loss():
    specs = {
        "x": AttentionCriticGroupSpec(2, 3, 4),
        "y": AttentionCriticGroupSpec(1, 3, 2, continuous=True),
    }
    actor = make_maac_actor(
        {"x": MAACActorGroupSpec(2, 3, 4), "y": MAACActorGroupSpec(1, 3, 2, continuous=True)}
    )
    with pytest.raises(ValueError, match="mix discrete and continuous actions"):
        MAACLoss(actor, SparseAttentionCritic(specs), attention_reg=0)

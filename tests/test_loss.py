"""Tests for MAACLoss: the formulas, gradient isolation, targets, keys, and a small learning run."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torch.nn import functional as F
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate
from torchrl.objectives.utils import ValueEstimators

from torchrl_sparse_attn.actor import MAACActorGroupSpec, make_maac_actor
from torchrl_sparse_attn.critic import AttentionCriticGroupSpec, SparseAttentionCritic
from torchrl_sparse_attn.loss import MAACLoss
from torchrl_sparse_attn.replay import make_standardized_replay_buffer
from torchrl_sparse_attn.updater import MAACUpdater

# group -> (n_agents, obs_dim, n_actions)
ONE_GROUP = {"agents": (3, 5, 4)}
TWO_GROUPS = {"rover": (2, 6, 5), "tower": (3, 4, 3)}


def _nets(sizes, normalizer="softmax", gamma=1.0, hidden=8, heads=2, seed=0, **critic_kwargs):
    torch.manual_seed(seed)
    critic = SparseAttentionCritic(
        {g: AttentionCriticGroupSpec(*s) for g, s in sizes.items()},
        normalizer=normalizer,
        gamma=gamma,
        hidden_dim=hidden,
        n_heads=heads,
        return_attention=critic_kwargs.pop("return_attention", True),
        **critic_kwargs,
    )
    actor = make_maac_actor(
        {g: MAACActorGroupSpec(*s) for g, s in sizes.items()}, hidden_dim=hidden
    )
    return actor, critic


def _batch(sizes, batch=16, seed=1, one_hot=False, terminated=None, truncated=None):
    gen = torch.Generator().manual_seed(seed)
    data = {}
    for g, (n, d, a) in sizes.items():
        action = torch.randint(a, (batch, n), generator=gen)
        data[g, "observation"] = torch.randn(batch, n, d, generator=gen)
        data[g, "action"] = F.one_hot(action, a) if one_hot else action
        data["next", g, "observation"] = torch.randn(batch, n, d, generator=gen)
        data["next", g, "reward"] = torch.randn(batch, n, 1, generator=gen)
        term = torch.zeros(batch, n, 1, dtype=torch.bool) if terminated is None else terminated[g]
        trunc = torch.zeros(batch, n, 1, dtype=torch.bool) if truncated is None else truncated[g]
        data["next", g, "terminated"] = term
        data["next", g, "truncated"] = trunc
        data["next", g, "done"] = term | trunc
    return TensorDict(data, batch_size=[batch])


def _random_flags(sizes, batch, seed):
    gen = torch.Generator().manual_seed(seed)
    return {g: torch.rand(batch, n, 1, generator=gen) < 0.4 for g, (n, _, _) in sizes.items()}


def _perturb_(params, scale=0.3, seed=5):
    # Targets equal to the live networks would hide a loss that uses the wrong one.
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for key, p in params.items(True, True):
            if key[-1] in ("weight", "bias"):
                p.add_(scale * torch.randn(p.shape, generator=gen))


def _with_params(module, params):
    clone = copy.deepcopy(module)
    TensorDict.from_module(clone).data.update_(params.data)
    return clone


def _make_loss(sizes, normalizer="softmax", gamma=0.1, fused="off", **loss_kwargs):
    actor, critic = _nets(sizes, normalizer=normalizer, gamma=gamma, fused=fused)
    loss = MAACLoss(actor, critic, **loss_kwargs)
    SoftUpdate(loss, tau=0.001)  # registers an updater (silences TorchRL's missing-updater warning)
    _perturb_(loss.target_critic_network_params, seed=5)
    _perturb_(loss.target_actor_network_params, seed=6)
    return loss, actor, critic


def _draw(logits):
    """The spec's sampling: a ~ softmax(logits) with the global RNG, as the loss documents."""
    log_probs = F.log_softmax(logits, -1)
    a = torch.multinomial(log_probs.detach().exp().reshape(-1, logits.shape[-1]), 1)
    a = a.reshape(logits.shape[:-1])
    return a, log_probs.gather(-1, a.unsqueeze(-1)).squeeze(-1), log_probs


def _reference_qvalue(sizes, batch, actor, critic, actor_t, critic_t, *, alpha, gamma, att_coef):
    """L_Q written from ALGORITHM.md, with networks called as black boxes."""
    with torch.no_grad():
        nxt = batch["next"].select(*[(g, "observation") for g in sizes])
        logits_t = actor_t(nxt.clone())
        log_pi_next = {}
        for g in sizes:
            a_next, log_pi_next[g], _ = _draw(logits_t[g, "logits"])
            nxt[g, "action"] = a_next
        q_next_all = critic_t(nxt)
        targets = {}
        for g in sizes:
            a_next = nxt[g, "action"].unsqueeze(-1)
            q_next = q_next_all[g, "action_value"].gather(-1, a_next).squeeze(-1)
            r = batch["next", g, "reward"].squeeze(-1)
            not_term = 1.0 - batch["next", g, "terminated"].squeeze(-1).float()
            targets[g] = r + gamma * not_term * q_next - alpha * log_pi_next[g]
    cur = critic(batch.select(*[(g, k) for g in sizes for k in ("observation", "action")]))
    total = 0.0
    for g, (n, _, a) in sizes.items():
        action = batch[g, "action"]
        if action.shape[-1:] == (a,) and action.ndim == 3:
            action = action.argmax(-1)
        q = cur[g, "action_value"].gather(-1, action.unsqueeze(-1)).squeeze(-1)
        for i in range(n):
            total = total + ((q[:, i] - targets[g][:, i]) ** 2).mean()
            total = total + att_coef * cur[g, "attention_reg"][:, i].mean()
    return total, targets


def _reference_actor(sizes, batch, actor, critic, *, alpha, logit_coef):
    """L_π written from ALGORITHM.md."""
    logits = actor(batch.select(*[(g, "observation") for g in sizes]).clone())
    fresh = batch.select(*[(g, "observation") for g in sizes])
    drawn = {}
    for g in sizes:
        drawn[g] = _draw(logits[g, "logits"])
        fresh[g, "action"] = drawn[g][0]
    with torch.no_grad():
        q_all = critic(fresh)
    total = 0.0
    for g, (n, _, _) in sizes.items():
        a, log_pi, log_probs = drawn[g]
        all_q = q_all[g, "action_value"]
        for i in range(n):
            pi_i = log_probs[:, i].exp()
            baseline = (pi_i * all_q[:, i]).sum(-1)  # Σ_a π_i(a|o_i) Q_i(o, a, a_-i)
            q_i = all_q[:, i].gather(-1, a[:, i : i + 1]).squeeze(-1)
            advantage = q_i - baseline
            total = total + (log_pi[:, i] * (alpha * log_pi[:, i] - advantage).detach()).mean()
            total = total + logit_coef * (logits[g, "logits"][:, i] ** 2).mean()
    return total


@pytest.mark.parametrize("sizes", [ONE_GROUP, TWO_GROUPS], ids=["one_group", "two_groups"])
@pytest.mark.parametrize("one_hot", [False, True], ids=["categorical", "one_hot"])
@pytest.mark.parametrize(
    "normalizer,fused",
    [("softmax", "off"), ("sparsemax", "off"), ("softmax", "cpp"), ("sparsemax", "cpp")],
)
def test_losses_match_the_spec(sizes, one_hot, normalizer, fused):
    # The fused attention chain (fused="cpp", today's path where no compiler is found) keeps
    # the counterfactual baseline and every loss term exact.
    alpha, gamma = 0.05, 0.9
    loss, actor, critic = _make_loss(
        sizes, normalizer, fused=fused, alpha=alpha, attention_reg=0.02, policy_logit_reg=0.03
    )
    loss.make_value_estimator(gamma=gamma)
    batch = _batch(sizes, one_hot=one_hot, terminated=_random_flags(sizes, 16, 3))
    actor_t = _with_params(actor, loss.target_actor_network_params)
    critic_t = _with_params(critic, loss.target_critic_network_params)
    critic_params = list(loss.critic_network_params.values(True, True))
    critic_params = [p for p in critic_params if p.requires_grad]
    actor_params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]

    torch.manual_seed(11)
    loss_q, meta_q = loss.qvalue_loss(batch)
    torch.manual_seed(11)
    ref_q, targets = _reference_qvalue(
        sizes, batch, actor, critic, actor_t, critic_t, alpha=alpha, gamma=gamma, att_coef=0.02
    )
    torch.testing.assert_close(loss_q, ref_q, rtol=1e-5, atol=1e-6)
    for got, want in zip(
        torch.autograd.grad(loss_q, critic_params, allow_unused=True),
        torch.autograd.grad(ref_q, critic_params, allow_unused=True),
    ):
        if want is None:
            assert got is None or not got.any()
        else:
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
    cur = critic(batch.select(*critic.in_keys))
    for g, (_, _, a) in sizes.items():
        action = batch[g, "action"].argmax(-1) if one_hot else batch[g, "action"]
        q = cur[g, "action_value"].gather(-1, action.unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(
            meta_q[g, "td_error"], (q - targets[g]).abs().detach(), rtol=1e-5, atol=1e-6
        )

    torch.manual_seed(12)
    loss_pi, meta_pi = loss.actor_loss(batch)
    torch.manual_seed(12)
    ref_pi = _reference_actor(sizes, batch, actor, critic, alpha=alpha, logit_coef=0.03)
    torch.testing.assert_close(loss_pi, ref_pi, rtol=1e-5, atol=1e-6)
    for got, want in zip(
        torch.autograd.grad(loss_pi, actor_params), torch.autograd.grad(ref_pi, actor_params)
    ):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
    assert all(torch.isfinite(v).all() for v in meta_pi.values(True, True))


def test_fast_path_equals_functional_calls():
    # Live networks are called directly (their tensors are the loss's parameters) and only
    # the logits part of the actor runs; both must give what swapping the parameters gives.
    loss, _, _ = _make_loss(TWO_GROUPS, "sparsemax")
    assert loss._direct == {"actor_network": True, "critic_network": True}
    batch = _batch(TWO_GROUPS)
    results = []
    for direct in (True, False):
        loss.__dict__["_direct"] = {"actor_network": direct, "critic_network": direct}
        torch.manual_seed(2)
        out = loss(batch.clone())
        grads = torch.autograd.grad(
            out["loss_qvalue"] + out["loss_actor"],
            [p for p in loss.parameters() if p.requires_grad],
        )
        results.append((out, grads))
    (out_a, grads_a), (out_b, grads_b) = results
    for key in out_a.keys(True, True):
        torch.testing.assert_close(out_a[key], out_b[key], rtol=0, atol=0)
    for a, b in zip(grads_a, grads_b):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_without_target_networks():
    actor, critic = _nets(ONE_GROUP)
    loss = MAACLoss(actor, critic, delay_actor=False, delay_critic=False, alpha=0.05)
    batch = _batch(ONE_GROUP, terminated=_random_flags(ONE_GROUP, 16, 4))
    torch.manual_seed(7)
    loss_q, _ = loss.qvalue_loss(batch)
    torch.manual_seed(7)
    ref, _ = _reference_qvalue(
        ONE_GROUP, batch, actor, critic, actor, critic, alpha=0.05, gamma=0.99, att_coef=1e-3
    )
    torch.testing.assert_close(loss_q, ref, rtol=1e-5, atol=1e-6)


def test_gradient_isolation_and_untouched_targets():
    loss, actor, critic = _make_loss(TWO_GROUPS, "sparsemax")
    batch = _batch(TWO_GROUPS)
    target_before = (
        loss.target_critic_network_params.clone(),
        loss.target_actor_network_params.clone(),
    )
    loss_q, _ = loss.qvalue_loss(batch)
    loss_q.backward()
    assert all(p.grad is None for p in actor.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in critic.parameters())
    critic.zero_grad(set_to_none=True)

    loss_pi, _ = loss.actor_loss(batch)
    loss_pi.backward()
    assert all(p.grad is None for p in critic.parameters())
    assert all(p.grad is not None for p in actor.parameters())

    # forward: summing both losses still gives each network only its own gradient.
    actor.zero_grad(set_to_none=True)
    torch.manual_seed(0)
    out = loss(batch)
    (out["loss_qvalue"] + out["loss_actor"]).backward()
    combined = {id(p): p.grad.clone() for p in critic.parameters() if p.grad is not None}
    critic.zero_grad(set_to_none=True)
    torch.manual_seed(0)
    loss.qvalue_loss(batch)[0].backward()
    for p in critic.parameters():
        if p.grad is not None:
            torch.testing.assert_close(combined[id(p)], p.grad)
    for before, params in zip(
        target_before, (loss.target_critic_network_params, loss.target_actor_network_params)
    ):
        for key, value in params.items(True, True):
            assert not value.requires_grad and value.grad is None
            if key[-1] in ("weight", "bias"):
                assert torch.equal(value, before[key])
    assert batch["rover", "td_error"].shape == (16, 2)


def test_soft_update_moves_targets_by_tau():
    loss, actor, critic = _make_loss(ONE_GROUP)
    tau = 0.001
    updater = SoftUpdate(loss, tau=tau)
    batch = _batch(ONE_GROUP)
    optim = torch.optim.SGD(list(loss.parameters()), lr=0.5)
    out = loss(batch)
    (out["loss_qvalue"] + out["loss_actor"]).backward()
    optim.step()
    pairs = (
        (loss.critic_network_params, loss.target_critic_network_params),
        (loss.actor_network_params, loss.target_actor_network_params),
    )
    befores = [target.clone() for _, target in pairs]
    updater.step()
    for (live, target), before in zip(pairs, befores):
        moved = 0
        for key, value in target.items(True, True):
            if key[-1] not in ("weight", "bias"):
                continue
            expected = before[key] + tau * (live[key].detach() - before[key])
            torch.testing.assert_close(value, expected, rtol=0, atol=1e-7)
            moved += int(not torch.equal(value, before[key]))
        assert moved > 0


def test_truncation_bootstraps_termination_does_not():
    sizes = TWO_GROUPS
    loss, _, _ = _make_loss(sizes)
    none = {g: torch.zeros(16, n, 1, dtype=torch.bool) for g, (n, _, _) in sizes.items()}
    every = {g: torch.ones(16, n, 1, dtype=torch.bool) for g, (n, _, _) in sizes.items()}

    def td_errors(**flags):
        torch.manual_seed(3)
        _, meta = loss.qvalue_loss(_batch(sizes, **flags))
        return {g: meta[g, "td_error"] for g in sizes}

    plain = td_errors(terminated=none, truncated=none)
    truncated = td_errors(terminated=none, truncated=every)
    terminated = td_errors(terminated=every, truncated=none)
    for g in sizes:
        torch.testing.assert_close(truncated[g], plain[g], rtol=0, atol=0)
        assert not torch.allclose(terminated[g], plain[g])

    # With every transition terminal, y = r - α log π̄(a'|o'): the target critic is irrelevant.
    batch = _batch(sizes, terminated=every)
    torch.manual_seed(3)
    _, before = loss.qvalue_loss(batch)
    _perturb_(loss.target_critic_network_params, scale=1.0, seed=9)
    torch.manual_seed(3)
    _, after = loss.qvalue_loss(batch)
    for g in sizes:
        torch.testing.assert_close(after[g, "td_error"], before[g, "td_error"])


def test_entropy_term_is_outside_the_discount():
    # With γ = 0 nothing is bootstrapped, yet the entropy bonus of the next action remains.
    sizes = ONE_GROUP
    loss, actor, critic = _make_loss(sizes, alpha=0.5, attention_reg=0.0)
    loss.make_value_estimator(gamma=0.0)
    batch = _batch(sizes)
    actor_t = _with_params(actor, loss.target_actor_network_params)
    torch.manual_seed(4)
    loss_q, meta = loss.qvalue_loss(batch)
    torch.manual_seed(4)
    with torch.no_grad():
        nxt = batch["next"].select(("agents", "observation")).clone()
        logits = actor_t(nxt)["agents", "logits"]
        _, log_pi_next, _ = _draw(logits)
        q = critic(batch.select(*critic.in_keys))["agents", "action_value"]
    q = q.gather(-1, batch["agents", "action"].unsqueeze(-1)).squeeze(-1)
    y = batch["next", "agents", "reward"].squeeze(-1) - 0.5 * log_pi_next
    torch.testing.assert_close(meta["agents", "td_error"], (q - y).abs(), rtol=1e-5, atol=1e-6)


def test_shared_parameters_and_counts():
    loss, actor, critic = _make_loss(TWO_GROUPS)
    shared = loss.critic_shared_parameters()
    ids = {id(p) for p in loss.critic_network_params.values(True, True)}
    assert shared and all(id(p) in ids for p in shared)
    assert {id(p) for p in shared} == {id(p) for p in critic.shared_parameters()}
    assert loss.n_agents == 5 and loss.group_names == ["rover", "tower"]
    # Scaling the shared grads after backward scales exactly those entries of the loss params.
    loss_q, _ = loss.qvalue_loss(_batch(TWO_GROUPS))
    loss_q.backward()
    grads = {id(p): p.grad.clone() for p in critic.parameters() if p.grad is not None}
    for p in shared:
        p.grad.mul_(1.0 / loss.n_agents)
    for p in loss.critic_network_params.values(True, True):
        if id(p) in grads:
            factor = 1.0 / loss.n_agents if id(p) in {id(s) for s in shared} else 1.0
            torch.testing.assert_close(p.grad, grads[id(p)] * factor)


def test_diagnostics():
    sizes = TWO_GROUPS
    for normalizer, gamma in (("softmax", 1.0), ("sparsemax", 0.01)):
        loss, _, _ = _make_loss(sizes, normalizer, gamma=gamma)
        out = loss(_batch(sizes, batch=64))
        assert set(loss.out_keys) <= set(out.keys(True, True))
        n_others = sum(n for n, _, _ in sizes.values()) - 1
        for g in sizes:
            support = out[g, "attention_support"]
            if normalizer == "softmax":
                torch.testing.assert_close(support, torch.tensor(float(n_others)))
            else:
                assert 1.0 <= support < n_others
            assert out[g, "entropy"] > 0
        assert torch.isfinite(torch.stack([v for v in out.values(True, True)])).all()
        torch.testing.assert_close(out["alpha"], torch.tensor(0.01))
    # Softmax over 4 others: entropy close to log 4 for near-uniform logits, below it otherwise.
    loss, _, _ = _make_loss(sizes, "softmax")
    out = loss(_batch(sizes, batch=64))
    assert 0 < out["attention_entropy"] <= torch.log(torch.tensor(4.0)) + 1e-5


@pytest.mark.parametrize("samples", [None, 10])
def test_attention_diagnostics_match_the_weights(samples):
    sizes = TWO_GROUPS
    loss, _, critic = _make_loss(sizes, "sparsemax", gamma=0.3, diagnostic_samples=samples)
    batch = _batch(sizes, batch=32)
    _, meta = loss.qvalue_loss(batch)
    attention = critic(batch.select(*critic.in_keys))
    rows = 32 if samples is None else samples
    ent_all, sup_all, count = 0.0, 0.0, 0
    for g, (n, _, _) in sizes.items():
        w = attention[g, "attention"][:rows].double()  # [rows, n, H, N]
        plogp = torch.where(w > 0, w * w.log(), torch.zeros_like(w))
        entropy = -plogp.sum(-1).mean()
        support = (w > 0).double().sum(-1).mean()
        torch.testing.assert_close(
            meta[g, "attention_entropy"].double(), entropy, rtol=1e-5, atol=1e-6
        )
        torch.testing.assert_close(meta[g, "attention_support"].double(), support)
        ent_all, sup_all, count = ent_all + entropy * n, sup_all + support * n, count + n
    torch.testing.assert_close(
        meta["attention_entropy"].double(), ent_all / count, rtol=1e-5, atol=1e-6
    )
    torch.testing.assert_close(meta["attention_support"].double(), sup_all / count)


def test_keys_templates_and_shared_reward():
    sizes = TWO_GROUPS
    loss, _, _ = _make_loss(sizes)
    batch = _batch(sizes)
    torch.manual_seed(0)
    base, _ = loss.qvalue_loss(batch)

    # Per-group templates: the same data under other names gives the same loss.
    renamed = batch.clone()
    for g in sizes:
        renamed["next", g, "r"] = renamed["next", g].pop("reward")
        renamed["next", g, "term"] = renamed["next", g].pop("terminated")
    loss.set_keys(reward=("{group}", "r"), terminated=("{group}", "term"))
    torch.manual_seed(0)
    torch.testing.assert_close(loss.qvalue_loss(renamed)[0], base)
    assert ("next", "rover", "r") in loss.in_keys
    with pytest.raises(ValueError, match="lacks"):
        loss.qvalue_loss(batch)

    # A root-level reward shared by all agents broadcasts over them.
    shared = batch.clone()
    shared["next", "reward"] = torch.randn(16, 1)
    for g, (n, _, _) in sizes.items():
        shared["next", g, "r"] = shared["next", "reward"].unsqueeze(-1).expand(16, n, 1).clone()
        shared["next", g, "term"] = shared["next", g, "terminated"]
    torch.manual_seed(0)
    per_agent, _ = loss.qvalue_loss(shared)
    loss.set_keys(reward="reward")
    torch.manual_seed(0)
    torch.testing.assert_close(loss.qvalue_loss(shared)[0], per_agent)
    loss.set_keys(reward=None, terminated=None)
    assert loss.group_key("reward", "tower") == ("tower", "reward")
    torch.manual_seed(0)
    torch.testing.assert_close(loss.qvalue_loss(batch)[0], base)


def test_keyword_call():
    # TorchRL's dispatch: tensors by name in, the out_keys' values out.
    loss, _, _ = _make_loss(ONE_GROUP)
    batch = _batch(ONE_GROUP)
    kwargs = {"_".join(key): batch.get(key) for key in loss.in_keys}
    torch.manual_seed(0)
    values = loss(**kwargs)
    torch.manual_seed(0)
    out = loss(batch)
    assert len(values) == len(loss.out_keys)
    for value, key in zip(values, loss.out_keys):
        torch.testing.assert_close(value, out[key], rtol=0, atol=0)


def test_absent_agents_do_not_count():
    sizes = {"rover": (3, 5, 4), "tower": (2, 4, 3)}
    torch.manual_seed(0)
    specs = {g: AttentionCriticGroupSpec(*s, mask_key=(g, "mask")) for g, s in sizes.items()}
    critic = SparseAttentionCritic(specs, hidden_dim=8, n_heads=2, return_attention=True)
    actor = make_maac_actor({g: MAACActorGroupSpec(*s) for g, s in sizes.items()}, hidden_dim=8)
    loss = MAACLoss(actor, critic)
    SoftUpdate(loss, tau=0.001)
    batch = _batch(sizes, batch=32)
    gen = torch.Generator().manual_seed(3)
    for g, (n, _, _) in sizes.items():
        present = torch.rand(32, n, generator=gen) > 0.3
        batch[g, "mask"] = present
        batch["next", g, "mask"] = present
    results = []
    for fill in (0.0, 1e6):
        data = batch.clone()
        for g in sizes:
            absent = ~data[g, "mask"]
            data["next", g, "reward"][absent] = fill
        torch.manual_seed(1)
        out = loss(data)
        results.append(out)
        assert torch.isfinite(torch.stack(list(out.values(True, True)))).all()
    for key in ("loss_qvalue", "loss_actor", "td_error", ("rover", "td_error")):
        torch.testing.assert_close(results[0][key], results[1][key])
    # An absent agent's reward does enter when it is marked present.
    data = batch.clone()
    data["next", "rover", "reward"][~data["rover", "mask"]] = 1e6
    data["rover", "mask"] = torch.ones(32, 3, dtype=torch.bool)
    data["next", "rover", "mask"] = data["rover", "mask"]
    torch.manual_seed(1)
    assert loss(data)["loss_qvalue"] > 1e9
    # A fully absent agent contributes nothing: zero weight, not NaN.
    data = batch.clone()
    data["rover", "mask"][:, 0] = False
    data["next", "rover", "mask"][:, 0] = False
    assert torch.isfinite(loss(data)["loss_qvalue"])


def test_discount_through_value_estimator():
    loss, _, _ = _make_loss(ONE_GROUP)
    assert float(loss.value_estimator.gamma) == pytest.approx(0.99)
    batch = _batch(ONE_GROUP)
    errs = []
    for gamma in (0.0, 0.5):
        loss.make_value_estimator(gamma=gamma)
        torch.manual_seed(0)
        errs.append(loss.qvalue_loss(batch)[1]["agents", "td_error"])
    assert not torch.allclose(errs[0], errs[1])
    with pytest.raises(NotImplementedError):
        loss.make_value_estimator(ValueEstimators.TD1)


def test_state_dict_roundtrip():
    loss, _, _ = _make_loss(TWO_GROUPS)
    loss.alpha = 0.2  # schedulable buffer
    assert float(loss.alpha) == pytest.approx(0.2)
    other, _, _ = _make_loss(TWO_GROUPS)
    other.load_state_dict(loss.state_dict())
    assert float(other.alpha) == pytest.approx(0.2)
    for key, value in loss.target_critic_network_params.items(True, True):
        assert torch.equal(other.target_critic_network_params[key], value)


def test_bad_input():
    actor, critic = _nets(ONE_GROUP)
    for bad in (-0.1, float("nan"), float("inf"), True, "0.1"):
        with pytest.raises(ValueError, match="alpha"):
            MAACLoss(actor, critic, alpha=bad)
    with pytest.raises(ValueError, match="attention_reg"):
        MAACLoss(actor, critic, attention_reg=-1.0)
    with pytest.raises(ValueError, match="policy_logit_reg"):
        MAACLoss(actor, critic, policy_logit_reg=-1.0)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="diagnostic_samples"):
            MAACLoss(actor, critic, diagnostic_samples=bad)
    with pytest.raises(ValueError, match="actor_network"):
        MAACLoss(torch.nn.Linear(2, 2), critic)
    with pytest.raises(ValueError, match="SparseAttentionCritic"):
        MAACLoss(actor, actor)
    _, quiet_critic = _nets(ONE_GROUP, return_attention=False)
    with pytest.raises(ValueError, match="return_attention"):
        MAACLoss(actor, quiet_critic)
    MAACLoss(actor, quiet_critic, attention_reg=0.0)  # allowed: nothing to regularize
    other_actor, _ = _nets({"scouts": (3, 5, 4)})
    with pytest.raises(ValueError, match="unknown group"):
        MAACLoss(other_actor, critic)

    loss, _, _ = _make_loss(ONE_GROUP)
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(observation="obs")
    with pytest.raises(ValueError, match="does not write the logits"):
        loss.set_keys(logits=("{group}", "scores"))
    loss.set_keys(logits=None)
    with pytest.raises(ValueError, match="Unknown group"):
        loss.group_key("reward", "scouts")
    batch = _batch(ONE_GROUP)
    missing = batch.exclude(("next", "agents", "terminated"))
    with pytest.raises(ValueError, match="terminated"):
        loss.qvalue_loss(missing)
    with pytest.raises(ValueError, match="lacks"):
        loss.actor_loss(batch.exclude(("agents", "observation")))
    wrong = batch.clone()
    wrong["next", "agents", "reward"] = torch.zeros(16, 2, 1)
    with pytest.raises(ValueError, match="reward"):
        loss.qvalue_loss(wrong)
    wrong = batch.clone()
    wrong["agents", "action"] = torch.zeros(16, 3, 2, dtype=torch.long)
    with pytest.raises(ValueError):
        loss.qvalue_loss(wrong)


# A small cooperative task -------------------------------------------------------------------
#
# Three agents in two groups see a shared context k ∈ {0, 1, 2} (one-hot, plus private noise)
# and act once. The team reward, given to every agent, is half the fraction of agents whose
# action is (k + agent index) mod 3 plus half a bonus when all of them are right. Uniformly
# random play earns 0.5/3 + 0.5/27 ≈ 0.185; the best play earns 1.

GAME = {"scout": (2, 4, 3), "guard": (1, 4, 3)}
N_GAME = 3


def _game_obs(n_samples, gen):
    k = torch.randint(3, (n_samples,), generator=gen)
    ctx = F.one_hot(k, 3).float()
    obs = {}
    for g, (n, d, _) in GAME.items():
        noise = 0.1 * torch.randn(n_samples, n, d - 3, generator=gen)
        obs[g] = torch.cat([ctx.unsqueeze(1).expand(n_samples, n, 3), noise], -1)
    return k, obs


def _game_reward(k, actions):
    correct = []
    i = 0
    for g, (n, _, _) in GAME.items():
        for j in range(n):
            correct.append(actions[g][:, j] == (k + i) % 3)
            i += 1
    correct = torch.stack(correct, -1).float()
    return 0.5 * correct.mean(-1) + 0.5 * correct.prod(-1)


def _play(actor, n_samples, gen, greedy):
    k, obs = _game_obs(n_samples, gen)
    td = TensorDict({(g, "observation"): o for g, o in obs.items()}, batch_size=[n_samples])
    mode = ExplorationType.DETERMINISTIC if greedy else ExplorationType.RANDOM
    with torch.no_grad(), set_exploration_type(mode):
        td = actor(td)
    actions = {g: td[g, "action"] for g in GAME}
    return k, obs, actions, _game_reward(k, actions)


@pytest.mark.parametrize("normalizer,gamma", [("softmax", 1.0), ("sparsemax", 0.5)])
def test_learns_a_cooperative_game(normalizer, gamma):
    torch.manual_seed(0)
    specs = {g: AttentionCriticGroupSpec(*s) for g, s in GAME.items()}
    critic = SparseAttentionCritic(
        specs, normalizer=normalizer, gamma=gamma, hidden_dim=32, n_heads=2, return_attention=True
    )
    actor = make_maac_actor({g: MAACActorGroupSpec(*s) for g, s in GAME.items()}, hidden_dim=32)
    loss = MAACLoss(actor, critic)
    # MAAC's update as the trainer runs it: 1/N scaling, both clips, Adam, soft targets
    updater = MAACUpdater(loss)
    rb = make_standardized_replay_buffer(4096, groups=list(GAME), batch_size=256)
    rb.set_rng(torch.Generator().manual_seed(0))
    gen = torch.Generator().manual_seed(1)

    actor.eval()
    random_return = _play(actor, 2000, torch.Generator().manual_seed(2), greedy=False)[3].mean()
    for step in range(300):
        actor.eval()
        k, obs, actions, reward = _play(actor, 32, gen, greedy=False)
        data = {}
        for g, (n, d, _) in GAME.items():
            data[g, "observation"] = obs[g]
            data[g, "action"] = actions[g]
            data["next", g, "observation"] = torch.zeros(32, n, d)
            data["next", g, "reward"] = reward.view(32, 1, 1).expand(32, n, 1).clone()
            data["next", g, "terminated"] = torch.ones(32, n, 1, dtype=torch.bool)
        rb.extend(TensorDict(data, batch_size=[32]))
        if len(rb) < 256:
            continue
        updater.update(rb.sample())
    actor.eval()
    greedy_return = _play(actor, 2000, torch.Generator().manual_seed(3), greedy=True)[3].mean()
    assert random_return < 0.25
    assert greedy_return > 0.7, (normalizer, float(random_return), float(greedy_return))


if __name__ == "__main__":
    pytest.main([__file__, "-q"])

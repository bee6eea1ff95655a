"""Tests of SparseAttentionCritic: keys and shapes, attention properties, MAAC invariances,
agreement with a per-agent per-head loop, gradients, vmap, from_env and input errors."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_sparse_attn.critic import AttentionCriticGroupSpec, SparseAttentionCritic
from torchrl_sparse_attn.layers import AgentBatchNorm
from torchrl_sparse_attn.testing import ReferenceLoopAttentionCritic, make_random_teams_env

# The three environments' group layouts (n_agents, obs_dim, n_actions) and one single group.
LAYOUTS = {
    "rover_tower": {"rover": (4, 13, 5), "tower": (4, 8, 5)},
    "ctc": {"collector": (6, 86, 5), "deposit": (2, 84, 5)},
    "gctc": {"collector": (4, 104, 5), "deposit": (4, 104, 5)},
    "single": {"agent": (3, 10, 4)},
}
# Small sizes keep the suite fast; MAAC's 128/4 is exercised by the layout tests.
SMALL = {"hidden_dim": 16, "n_heads": 2}


def make_specs(layout, masked=()):
    return {
        g: AttentionCriticGroupSpec(n, d, a, mask_key=(g, "mask") if g in masked else None)
        for g, (n, d, a) in layout.items()
    }


def make_td(specs, batch=(6,), seed=0, mask_p=0.3, one_hot=False):
    gen = torch.Generator().manual_seed(seed)
    data = {}
    for g, s in specs.items():
        act = torch.randint(s.n_actions, (*batch, s.n_agents), generator=gen)
        if one_hot:
            act = torch.nn.functional.one_hot(act, s.n_actions)
        obs = torch.randn(*batch, s.n_agents, s.obs_dim, generator=gen)
        entry = {"observation": obs, "action": act}
        if s.mask_key is not None:
            mask = torch.rand(*batch, s.n_agents, generator=gen) > mask_p
            entry["mask"] = mask
        data[g] = entry
    return TensorDict(data, batch_size=batch)


def inputs_of(critic, td):
    obs = [td[s.obs_key] for s in critic.group_specs.values()]
    act = [td[s.action_key] for s in critic.group_specs.values()]
    masks = [None if s.mask_key is None else td[s.mask_key] for s in critic.group_specs.values()]
    return obs, act, masks


# --------------------------------------------------------------------------------------------
# keys and shapes


@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_keys_and_shapes(layout, batch):
    specs = make_specs(LAYOUTS[layout])
    critic = SparseAttentionCritic(specs, return_attention=True)
    n_total = sum(s.n_agents for s in specs.values())
    td = critic(make_td(specs, batch=batch))
    for g, s in specs.items():
        assert td[g, "action_value"].shape == (*batch, s.n_agents, s.n_actions)
        assert td[g, "attention"].shape == (*batch, s.n_agents, 4, n_total)
        assert td[g, "attention_reg"].shape == (*batch, s.n_agents)
        assert torch.isfinite(td[g, "action_value"]).all()
    assert critic.group_names == list(specs)
    assert critic.n_agents == n_total


def test_no_attention_keys_by_default():
    specs = make_specs(LAYOUTS["rover_tower"])
    critic = SparseAttentionCritic(specs, **SMALL)
    td = critic(make_td(specs))
    assert ("rover", "action_value") in td.keys(True)
    assert ("rover", "attention") not in td.keys(True)
    assert ("rover", "attention_reg") not in td.keys(True)
    assert set(critic.out_keys) == {("rover", "action_value"), ("tower", "action_value")}


def test_custom_keys():
    spec = AttentionCriticGroupSpec(
        3,
        5,
        4,
        obs_key="obs",
        action_key=("a", "act"),
        value_key="q",
        attention_key=("w", "attn"),
        attention_reg_key="reg",
        mask_key="alive",
    )
    critic = SparseAttentionCritic({"team": spec}, return_attention=True, **SMALL)
    td = TensorDict(
        {
            "obs": torch.randn(7, 3, 5),
            "a": {"act": torch.randint(4, (7, 3))},
            "alive": torch.ones(7, 3, dtype=torch.bool),
        },
        batch_size=[7],
    )
    critic(td)
    assert td["q"].shape == (7, 3, 4)
    assert td["w", "attn"].shape == (7, 3, 2, 3)
    assert td["reg"].shape == (7, 3)
    assert critic.group_specs["team"].obs_key == "obs"


def test_sixty_four_agents():
    specs = {"swarm": AttentionCriticGroupSpec(64, 6, 3)}
    critic = SparseAttentionCritic(
        specs, normalizer="sparsemax", gamma=0.5, return_attention=True, **SMALL
    )
    td = critic(make_td(specs, batch=(4,)))
    assert td["swarm", "action_value"].shape == (4, 64, 3)
    assert td["swarm", "attention"].shape == (4, 64, 2, 64)


@pytest.mark.parametrize("eval_mode", [False, True])
def test_categorical_and_one_hot_actions_give_the_same_q(eval_mode):
    specs = make_specs(LAYOUTS["ctc"])
    critic = SparseAttentionCritic(specs, **SMALL)
    critic.train(not eval_mode)
    td_cat = make_td(specs, seed=3)
    td_oh = td_cat.clone()
    for g in specs:
        td_oh[g, "action"] = torch.nn.functional.one_hot(td_cat[g, "action"], 5)
    td_float = td_oh.clone()
    for g in specs:
        td_float[g, "action"] = td_oh[g, "action"].float()
    out = [critic(t)["collector", "action_value"] for t in (td_cat, td_oh, td_float)]
    torch.testing.assert_close(out[0], out[1], rtol=0, atol=0)
    torch.testing.assert_close(out[0], out[2], rtol=0, atol=0)


# --------------------------------------------------------------------------------------------
# attention


@pytest.mark.parametrize(
    "normalizer,gamma",
    [("softmax", 1.0), ("sparsemax", 1.0), ("sparsemax", 0.1), ("entmax15", 1.0)],
)
def test_attention_rows_are_distributions_over_present_others(normalizer, gamma):
    specs = make_specs(LAYOUTS["rover_tower"], masked=("rover", "tower"))
    critic = SparseAttentionCritic(
        specs, normalizer=normalizer, gamma=gamma, return_attention=True, **SMALL
    )
    td = critic(make_td(specs, batch=(40,), mask_p=0.3, seed=1))
    present = torch.cat([td["rover", "mask"], td["tower", "mask"]], dim=-1)  # [B, N]
    attn = torch.cat([td["rover", "attention"], td["tower", "attention"]], dim=1)  # [B, N, H, N]
    attn = attn.transpose(1, 2)  # [B, H, N(query), N(key)]
    n = present.shape[-1]
    assert (attn >= 0).all()
    eye = torch.eye(n, dtype=torch.bool)
    assert (attn[:, :, eye] == 0).all()  # every head, the agent itself
    absent = (~present)[:, None, None, :].expand_as(attn)
    assert (attn[absent] == 0).all()
    others = (present[:, None, :] & ~eye).sum(-1)  # [B, N]
    sums = attn.sum(-1)  # [B, H, N]
    has_others = (others > 0)[:, None, :].expand_as(sums)
    torch.testing.assert_close(sums[has_others], torch.ones_like(sums[has_others]))
    # A row with nobody to attend to is all zeros, not NaN.
    assert (sums[~has_others] == 0).all()
    assert has_others.any()


def test_small_gamma_sparsemax_has_exact_zeros_softmax_none():
    specs = make_specs(LAYOUTS["ctc"])
    td = make_td(specs, batch=(32,), seed=2)
    n = 8
    off_diag = ~torch.eye(n, dtype=torch.bool)
    torch.manual_seed(0)
    soft = SparseAttentionCritic(specs, normalizer="softmax", return_attention=True)
    sparse = SparseAttentionCritic(specs, normalizer="sparsemax", gamma=0.01, return_attention=True)
    sparse.load_state_dict(soft.state_dict())
    for critic, expect_zeros in ((soft, False), (sparse, True)):
        out = critic(td.clone())
        attn = torch.cat([out["collector", "attention"], out["deposit", "attention"]], dim=1)
        attn_others = attn.transpose(-1, -2)[:, off_diag]  # [B, N*(N-1), H]
        zero_fraction = (attn_others == 0).float().mean().item()
        if expect_zeros:
            assert zero_fraction > 0.5
        else:
            assert zero_fraction == 0.0


def test_attention_reg_is_mean_squared_raw_logit_summed_over_heads():
    specs = make_specs(LAYOUTS["single"], masked=("agent",))
    critic = SparseAttentionCritic(specs, return_attention=True, **SMALL).eval()
    td = critic(make_td(specs, batch=(9,), seed=4))
    net = critic.module
    obs, act, masks = inputs_of(critic, td)
    # Rebuild the raw logits q_i . k_j from the module's own layers.
    g = net.groups[0]
    one_hot = torch.nn.functional.one_hot(act[0], 4).float().transpose(0, 1)
    e, s = g.encode(obs[0].transpose(0, 1), one_hot, masks[0].T, net.negative_slope)
    q = net.query(s).reshape(3, 9, 2, 8)
    k = net.key(e).reshape(3, 9, 2, 8)
    logits = torch.einsum("imhd,jmhd->mhij", q, k)
    allowed = masks[0][:, None, None, :] & ~torch.eye(3, dtype=torch.bool)
    sq = torch.where(allowed, logits.square(), 0.0)
    expected = (sq.sum(-1) / allowed.sum(-1).clamp_min(1)).sum(1)
    torch.testing.assert_close(td["agent", "attention_reg"], expected)


# --------------------------------------------------------------------------------------------
# MAAC's invariances


@pytest.mark.parametrize("train", [True, False])
@pytest.mark.parametrize("share", [False, True])
@pytest.mark.parametrize(
    "normalizer,fused", [("softmax", "off"), ("softmax", "cpp"), ("sparsemax", "cpp")]
)
def test_own_action_never_changes_own_q_row(train, share, normalizer, fused):
    # MAAC's counterfactual baseline needs Q_i(o, ·) independent of agent i's own action, on
    # today's path and on the fused attention chain alike.
    specs = make_specs(LAYOUTS["rover_tower"])
    critic = SparseAttentionCritic(
        specs, share_params=share, normalizer=normalizer, gamma=0.2, fused=fused, **SMALL
    ).train(train)
    td = make_td(specs, batch=(12,), seed=5)
    q0 = critic(td.clone())
    for agent in range(4):
        td2 = td.clone()
        td2["rover", "action"][:, agent] = (td["rover", "action"][:, agent] + 1) % 5
        q1 = critic(td2)
        same = q0["rover", "action_value"][:, agent]
        assert torch.equal(q1["rover", "action_value"][:, agent], same)
        # ... while the other agents' Q-values do see it.
        others = [i for i in range(4) if i != agent]
        assert not torch.equal(
            q1["rover", "action_value"][:, others], q0["rover", "action_value"][:, others]
        )


@pytest.mark.parametrize("train", [True, False])
@pytest.mark.parametrize("fused", ["off", "cpp"])
def test_masked_agent_inputs_do_not_change_anyone_else(train, fused):
    specs = make_specs(LAYOUTS["ctc"], masked=("collector", "deposit"))
    critic = SparseAttentionCritic(specs, return_attention=True, fused=fused, **SMALL).train(train)
    td = make_td(specs, batch=(16,), seed=6, mask_p=0.25)
    absent = ~td["deposit", "mask"][:, 1]
    assert absent.any() and (~absent).any()
    out0 = critic(td.clone())
    td2 = td.clone()
    td2["deposit", "observation"][absent, 1] = 100 * torch.randn(int(absent.sum()), 84)
    td2["deposit", "action"][absent, 1] = (td["deposit", "action"][absent, 1] + 2) % 5
    out1 = critic(td2)
    # Everybody but deposit agent 1 itself in the samples where it is absent.
    for key in ("action_value", "attention", "attention_reg"):
        torch.testing.assert_close(out1["collector", key], out0["collector", key], rtol=0, atol=0)
        torch.testing.assert_close(
            out1["deposit", key][:, 0], out0["deposit", key][:, 0], rtol=0, atol=0
        )
        torch.testing.assert_close(
            out1["deposit", key][~absent, 1], out0["deposit", key][~absent, 1], rtol=0, atol=0
        )
    # The same change to a present agent does move the others (the test can fail).
    td3 = td.clone()
    td3["deposit", "observation"][:, 1] += 1.0
    td3["deposit", "mask"][:, 1] = True
    td4 = td3.clone()
    td4["deposit", "observation"][:, 1] = 100 * torch.randn(16, 84)
    q3, q4 = critic(td3)["collector", "action_value"], critic(td4)["collector", "action_value"]
    assert not torch.equal(q3, q4)


# --------------------------------------------------------------------------------------------
# agreement with the per-agent per-head loop


@pytest.mark.parametrize(
    "layout,normalizer,gamma,share,masked",
    [
        ("rover_tower", "softmax", 1.0, False, ()),
        ("rover_tower", "sparsemax", 0.3, {"tower": True}, ("rover",)),
        ("ctc", "entmax15", 1.0, False, ("collector", "deposit")),
        ("gctc", "sparsemax", 1.0, True, ()),
        ("single", "softmax", 1.0, False, ("agent",)),
    ],
)
@pytest.mark.parametrize("train", [True, False])
@pytest.mark.parametrize("fused", ["off", "cpp", "compile"])
def test_agrees_with_per_agent_per_head_loop(
    layout, normalizer, gamma, share, masked, train, fused
):
    specs = make_specs(LAYOUTS[layout], masked=masked)
    critic = SparseAttentionCritic(
        specs,
        normalizer=normalizer,
        gamma=gamma,
        share_params=share,
        return_attention=True,
        fused=fused,
        **SMALL,
    )
    # Non-trivial running statistics, so that eval mode is checked on them too.
    critic.train()
    critic(make_td(specs, batch=(20,), seed=11))
    critic.train(train)
    ref = ReferenceLoopAttentionCritic.from_net(critic.module)
    td = make_td(specs, batch=(4, 5), seed=12)
    obs, act, masks = inputs_of(critic, td)
    got = critic.module.compute(obs, act, masks)
    want = ref.compute(obs, act, masks)
    for got_list, want_list in zip(got, want):
        for g_t, w_t in zip(got_list, want_list):
            torch.testing.assert_close(g_t, w_t, rtol=1e-5, atol=1e-5)
    # torch's F.batch_norm in the loop updated its buffers the same way.
    k = 0
    for group in critic.module.groups:
        for i in range(group.n_agents):
            torch.testing.assert_close(group.sa_norm.running_mean[i], ref.agents[k].sa_mean)
            torch.testing.assert_close(group.s_norm.running_var[i], ref.agents[k].s_var)
            k += 1


def test_agrees_with_loop_without_input_norm_and_without_running_stats():
    specs = make_specs(LAYOUTS["rover_tower"], masked=("tower",))
    td = make_td(specs, batch=(10,), seed=13)
    for kwargs in ({"input_norm": False}, {"norm_track_running_stats": False}):
        critic = SparseAttentionCritic(specs, return_attention=True, **SMALL, **kwargs)
        for mode in (True, False):
            critic.train(mode)
            ref = ReferenceLoopAttentionCritic.from_net(critic.module)
            obs, act, masks = inputs_of(critic, td)
            got, want = critic.module.compute(obs, act, masks), ref.compute(obs, act, masks)
            for g_t, w_t in zip(got[0] + got[1] + got[2], want[0] + want[1] + want[2]):
                torch.testing.assert_close(g_t, w_t, rtol=1e-5, atol=1e-5)
        assert not list(critic.buffers())


def test_batch_norm_matches_torch_batchnorm1d_per_agent():
    bn = AgentBatchNorm(3, 5)
    torch_bns = [torch.nn.BatchNorm1d(5, affine=False) for _ in range(3)]
    for step in range(3):
        x = torch.randn(3, 17, 5) * (step + 1) + step
        y = bn(x)
        for i, tb in enumerate(torch_bns):
            torch.testing.assert_close(y[i], tb(x[i]))
            torch.testing.assert_close(bn.running_var[i], tb.running_var)
    bn.eval()
    x = torch.randn(3, 4, 5)
    for i, tb in enumerate(torch_bns):
        torch.testing.assert_close(bn(x)[i], tb.eval()(x[i]))


def test_single_sample_in_train_mode_uses_running_stats():
    specs = make_specs(LAYOUTS["rover_tower"])
    critic = SparseAttentionCritic(specs, **SMALL)
    critic(make_td(specs, batch=(30,), seed=14))  # some running statistics
    state = {k: v.clone() for k, v in critic.state_dict().items()}
    td = make_td(specs, batch=(), seed=15)
    q_train = critic.train()(td.clone())["rover", "action_value"]
    for k, v in critic.state_dict().items():
        assert torch.equal(v, state[k]), k  # nothing was updated from one sample
    q_eval = critic.eval()(td.clone())["rover", "action_value"]
    torch.testing.assert_close(q_train, q_eval)
    assert q_train.shape == (4, 5)


# --------------------------------------------------------------------------------------------
# gradients, shared parameters, vmap


@pytest.mark.parametrize("share", [False, True])
def test_gradients_reach_every_parameter(share):
    specs = make_specs(LAYOUTS["rover_tower"], masked=("tower",))
    critic = SparseAttentionCritic(
        specs, normalizer="sparsemax", gamma=1.0, share_params=share, return_attention=True, **SMALL
    )
    td = critic(make_td(specs, batch=(16,), seed=16, mask_p=0.2))
    loss = sum(td[g, "action_value"].square().sum() + td[g, "attention_reg"].sum() for g in specs)
    loss.backward()
    for name, p in critic.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_shared_parameters_are_attention_and_state_action_encoders():
    specs = make_specs(LAYOUTS["ctc"])
    critic = SparseAttentionCritic(specs, **SMALL)
    names = critic.shared_parameter_names()
    assert set(names) == {
        "module.query.weight",
        "module.key.weight",
        "module.value.weight",
        "module.value.bias",
        "module.groups.0.sa_encoder.weight",
        "module.groups.0.sa_encoder.bias",
        "module.groups.1.sa_encoder.weight",
        "module.groups.1.sa_encoder.bias",
    }
    params = dict(critic.named_parameters())
    assert [id(p) for p in critic.shared_parameters()] == [id(params[n]) for n in names]


def test_share_params_shares_per_group():
    specs = make_specs(LAYOUTS["ctc"])
    unshared = SparseAttentionCritic(specs, **SMALL)
    shared = SparseAttentionCritic(specs, share_params={"collector": True}, **SMALL)
    assert unshared.module.groups[0].q_hidden.weight.shape[0] == 6
    assert shared.module.groups[0].q_hidden.weight.shape[0] == 1
    assert shared.module.groups[1].q_hidden.weight.shape[0] == 2
    # The agent index keeps identical agents apart under shared weights.
    td = make_td(specs, batch=(8,), seed=17)
    td["collector", "observation"][:] = td["collector", "observation"][:, :1]
    td["collector", "action"][:] = td["collector", "action"][:, :1]
    q = shared.eval()(td)["collector", "action_value"]
    assert not torch.allclose(q[:, 0], q[:, 1])


def _stacked_params(critic, n_copies=2, seed=0):
    params = TensorDict.from_module(critic)
    gen = torch.Generator().manual_seed(seed)

    def perturb(x):
        if not x.is_floating_point():
            return x.clone()
        return x + 0.1 * torch.randn(x.shape, generator=gen)

    copies = [params.data.clone()] + [params.data.apply(perturb) for _ in range(n_copies - 1)]
    return torch.stack(copies, 0)


def _call_with(critic, td, params):
    with params.to_module(critic, preserve_module_state=False):
        return critic(td.clone())


@pytest.mark.parametrize("train", [False, True])
def test_vmap_over_two_parameter_copies_equals_two_calls(train):
    specs = make_specs(LAYOUTS["rover_tower"], masked=("tower",))
    critic = SparseAttentionCritic(
        specs, normalizer="sparsemax", gamma=0.5, return_attention=True, **SMALL
    )
    critic(make_td(specs, batch=(12,), seed=18))
    critic.train(train)
    td = make_td(specs, batch=(10,), seed=19)
    stacked = _stacked_params(critic)
    vmapped_params = stacked.clone()
    out = torch.vmap(lambda p: _call_with(critic, td, p))(vmapped_params)
    for i in range(2):
        single_params = stacked[i].clone()
        ref = _call_with(critic, td, single_params)
        for g in specs:
            for key in ("action_value", "attention", "attention_reg"):
                torch.testing.assert_close(out[g, key][i], ref[g, key], rtol=1e-5, atol=1e-6)
        # In train mode each copy updated its own running statistics, as a plain call does.
        torch.testing.assert_close(vmapped_params[i], single_params)
    changed = not torch.equal(
        vmapped_params["module", "groups", "0", "sa_norm", "running_mean"],
        stacked["module", "groups", "0", "sa_norm", "running_mean"],
    )
    assert changed == train


def test_vmap_in_train_mode_with_shared_buffers_and_over_inputs():
    specs = make_specs(LAYOUTS["single"])
    td = make_td(specs, batch=(8,), seed=20)
    critic = SparseAttentionCritic(specs, **SMALL).train()
    expected_critic = SparseAttentionCritic(specs, **SMALL).train()
    expected_critic.load_state_dict(critic.state_dict())
    # Only the parameters are vmapped: the statistics come from the (unbatched) inputs, so the
    # one set of buffers takes the update of a single plain call.
    buffer_keys = [tuple(name.split(".")) for name, _ in critic.named_buffers()]
    params = TensorDict.from_module(critic).exclude(*buffer_keys)
    only_params = torch.stack([params.data.clone(), params.data.clone()], 0)
    out = torch.vmap(lambda p: _call_with(critic, td, p))(only_params)
    ref = expected_critic(td.clone())
    torch.testing.assert_close(out["agent", "action_value"][1], ref["agent", "action_value"])
    torch.testing.assert_close(critic.state_dict(), expected_critic.state_dict())
    # Vmapping over the inputs in train mode cannot update one set of buffers per sample...
    obs, act, _ = inputs_of(critic, make_td(specs, batch=(2, 8), seed=21))
    with pytest.raises(RuntimeError, match="doesn't match the broadcast shape"):
        torch.vmap(critic.module)(obs[0], act[0])
    # ... but works without running statistics, as separate calls.
    stateless = SparseAttentionCritic(specs, norm_track_running_stats=False, **SMALL).train()
    out = torch.vmap(stateless.module)(obs[0], act[0])[0]
    for i in range(2):
        torch.testing.assert_close(out[i], stateless.module(obs[0][i], act[0][i])[0])


def test_vmap_over_data_in_eval_mode():
    specs = make_specs(LAYOUTS["ctc"])
    critic = SparseAttentionCritic(specs, normalizer="sparsemax", gamma=0.2, **SMALL).eval()
    td = make_td(specs, batch=(3, 4), seed=21)
    obs, act, _ = inputs_of(critic, td)
    out = torch.vmap(critic.module)(obs[0], act[0], obs[1], act[1])
    ref = critic.module(obs[0], act[0], obs[1], act[1])
    for o, r in zip(out, ref):
        torch.testing.assert_close(o, r, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------------------------
# from_env


# Two rovers (13-d observations, 5 actions) and three towers (8-d, 3 actions), random obs.
TINY_ROVER_TOWER = {"rover": (2, 13, 5), "tower": (3, 8, 3)}


def make_tiny_env(**kwargs):
    return make_random_teams_env(TINY_ROVER_TOWER, **kwargs)


@pytest.mark.parametrize("categorical", [True, False])
@pytest.mark.parametrize("use_mask", [False, True])
def test_from_env(categorical, use_mask):
    env = make_tiny_env(categorical_actions=categorical, use_mask=use_mask)
    critic = SparseAttentionCritic.from_env(env, return_attention=True, **SMALL)
    specs = critic.group_specs
    assert list(specs) == ["rover", "tower"]
    assert (specs["rover"].n_agents, specs["rover"].obs_dim, specs["rover"].n_actions) == (2, 13, 5)
    assert (specs["tower"].n_agents, specs["tower"].obs_dim, specs["tower"].n_actions) == (3, 8, 3)
    assert (specs["tower"].mask_key == ("tower", "mask")) == use_mask
    td = env.rollout(4)
    td = critic(td)
    assert td["rover", "action_value"].shape == (4, 2, 5)
    assert td["tower", "action_value"].shape == (4, 3, 3)
    assert td["tower", "attention"].shape == (4, 3, 2, 5)
    # Categorical and one-hot env layouts are read the same way.
    assert td["rover", "action"].shape == ((4, 2) if categorical else (4, 2, 5))


def test_from_env_group_subset_and_unknown_group():
    env = make_tiny_env()
    critic = SparseAttentionCritic.from_env(env, groups=["tower"], **SMALL)
    assert critic.group_names == ["tower"]
    with pytest.raises(ValueError, match="Unknown group"):
        SparseAttentionCritic.from_env(env, groups=["rover", "medic"])


# --------------------------------------------------------------------------------------------
# errors


def test_bad_inputs_raise_clear_errors():
    specs = make_specs(LAYOUTS["rover_tower"], masked=("tower",))
    critic = SparseAttentionCritic(specs, **SMALL)
    td = make_td(specs)
    bad = td.clone()
    bad["rover", "observation"] = torch.randn(6, 4, 12)
    with pytest.raises(ValueError, match=r"'rover'.*observations of shape \[\*B, 4, 13\]"):
        critic(bad)
    bad = td.clone()
    bad["rover", "action"] = torch.randint(5, (6, 4, 3))
    with pytest.raises(ValueError, match="categorical indices .* or one-hot"):
        critic(bad)
    bad = td.clone()
    bad["rover", "action"] = torch.rand(6, 4)
    with pytest.raises(ValueError, match="must be integer indices"):
        critic(bad)
    bad = td.clone()
    bad["tower", "mask"] = torch.ones(6, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match="mask of shape"):
        critic(bad)
    obs, act, masks = inputs_of(critic, td)
    with pytest.raises(ValueError, match="batch shape"):
        critic.module.compute([obs[0], obs[1][:3]], act, masks)


def test_bad_construction_raises_clear_errors():
    specs = make_specs(LAYOUTS["rover_tower"])
    with pytest.raises(ValueError, match="unknown normalizer"):
        SparseAttentionCritic(specs, normalizer="sparsemux")
    for gamma in (0.0, -0.5):
        with pytest.raises(ValueError, match="gamma must be a positive number"):
            SparseAttentionCritic(specs, normalizer="sparsemax", gamma=gamma)
    with pytest.raises(ValueError, match="unknown group"):
        SparseAttentionCritic(specs, share_params={"medic": True})
    with pytest.raises(ValueError, match="multiple of n_heads"):
        SparseAttentionCritic(specs, hidden_dim=30, n_heads=4)
    with pytest.raises(ValueError, match="non-empty mapping"):
        SparseAttentionCritic({})
    with pytest.raises(TypeError, match="AttentionCriticGroupSpec"):
        SparseAttentionCritic({"rover": (4, 13, 5)})
    with pytest.raises(ValueError, match="n_agents must be >= 1"):
        SparseAttentionCritic({"rover": AttentionCriticGroupSpec(0, 13, 5)})


def test_callable_normalizer_is_used():
    calls = []

    def uniform(z, dim=-1, mask=None):
        calls.append(z.shape)
        w = mask.to(z.dtype)
        return w / w.sum(dim, keepdim=True).clamp_min(1.0)

    specs = make_specs(LAYOUTS["single"])
    critic = SparseAttentionCritic(specs, normalizer=uniform, return_attention=True, **SMALL)
    td = critic(make_td(specs, batch=(5,)))
    assert calls
    off = ~torch.eye(3, dtype=torch.bool)
    assert torch.allclose(td["agent", "attention"].transpose(-1, -2)[:, off], torch.tensor(0.5))


if __name__ == "__main__":
    pytest.main([__file__, "-q"])

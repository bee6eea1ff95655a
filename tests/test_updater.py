"""MAACUpdater: the 1/N scaling, the critic's clip, each policy's own clip, the target update."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from envs.torchrl import make_torchrl_env
from torchrl_sparse_attn import MAACLoss, SparseAttentionCritic, make_maac_actor
from torchrl_sparse_attn.hardware import bf16_matmul_native
from torchrl_sparse_attn.replay import make_standardized_replay_buffer
from torchrl_sparse_attn.testing import clip_each_agent_separately_
from torchrl_sparse_attn.updater import MAACOptimConfig, MAACUpdater, clip_grad_norm_per_agent


def test_clip_per_agent_equals_clipping_separate_policies():
    torch.manual_seed(0)
    w = torch.nn.Parameter(torch.randn(3, 4, 5))
    b = torch.nn.Parameter(torch.randn(3, 1, 5))
    w.grad = torch.randn(3, 4, 5) * torch.tensor([0.01, 1.0, 10.0]).view(3, 1, 1)
    b.grad = torch.randn(3, 1, 5)
    ref_w = torch.nn.Parameter(w.detach().clone())
    ref_b = torch.nn.Parameter(b.detach().clone())
    ref_w.grad, ref_b.grad = w.grad.clone(), b.grad.clone()
    expected = clip_each_agent_separately_([ref_w, ref_b], 3, 0.5)
    norms = clip_grad_norm_per_agent([w, b], 3, 0.5)
    for k in range(3):
        assert torch.allclose(w.grad[k], ref_w.grad[k], atol=1e-6)
        assert torch.allclose(b.grad[k], ref_b.grad[k], atol=1e-6)
        assert norms[k] == pytest.approx(float(expected[k]), rel=1e-5)
    with pytest.raises(ValueError, match="leading shape"):
        clip_grad_norm_per_agent([w], 4, 0.5)


@pytest.mark.parametrize(
    "field,value",
    [
        ("policy_lr", 0.0),
        ("critic_lr", -1.0),
        ("tau", 1.5),
        ("critic_weight_decay", -0.1),
        ("policy_grad_clip", float("nan")),
        ("scale_shared_grads", 1),
    ],
)
def test_optim_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=f"MAACOptimConfig.{field}="):
        MAACOptimConfig(**{field: value})


def _setup(share_policy=False, seed=0, **optim):
    torch.manual_seed(seed)
    env = make_torchrl_env("rover_tower", num_envs=4, backend="vectorized", seed=0)
    critic = SparseAttentionCritic.from_env(env, hidden_dim=16, return_attention=True)
    actor = make_maac_actor(env, hidden_dim=16, share_params={"tower": share_policy})
    loss = MAACLoss(actor, critic)
    loss.make_value_estimator(gamma=0.99)
    updater = MAACUpdater(loss, optim=MAACOptimConfig(**optim))
    rb = make_standardized_replay_buffer(1000, groups=["rover", "tower"], batch_size=32)
    rb.set_rng(torch.Generator().manual_seed(seed))
    data = env.rollout(25, break_when_any_done=False).reshape(-1)
    rb.extend(data.select(*loss.in_keys))
    actor.train()
    critic.train()
    return updater, actor, critic, rb.sample()


def _grads(module):
    return {n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None}


def _capture_step(optimizer, module):
    """Replaces ``optimizer.step`` by one that records the gradients it is handed first."""
    captured = {}
    step = optimizer.step

    def capture_then_step():
        captured.update(_grads(module))
        return step()

    optimizer.step = capture_then_step
    return captured


def test_update_scales_shared_grads_clips_and_moves_targets():
    updater, actor, critic, batch = _setup(policy_grad_clip=1e-3, critic_grad_clip_per_agent=1e-4)
    before = {n: p.detach().clone() for n, p in critic.named_parameters()}
    before_actor = {n: p.detach().clone() for n, p in actor.named_parameters()}
    target_before = updater.loss.target_critic_network_params.clone()
    out = updater.update(batch)
    assert torch.isfinite(torch.tensor(out["loss_qvalue"])) and torch.isfinite(
        torch.tensor(out["loss_actor"])
    )
    # Adam's first step is lr-sized: every parameter with a gradient moved, by at most lr
    # (plus weight decay). This holds with or without a clip; the clips are checked below.
    moved = [n for n, p in critic.named_parameters() if not torch.equal(p.detach(), before[n])]
    assert moved
    for n, p in critic.named_parameters():
        assert (p.detach() - before[n]).abs().max() <= 1e-3 * 1.01 + 1e-6
    assert any(not torch.equal(p.detach(), before_actor[n]) for n, p in actor.named_parameters())
    after = updater.loss.target_critic_network_params
    diffs = [
        (a - b).abs().max()
        for a, b in zip(after.values(True, True), target_before.values(True, True))
        if a.dtype.is_floating_point
    ]
    assert max(diffs) > 0, "the soft update did not move the targets"


def test_shared_critic_gradients_are_scaled_by_one_over_n():
    grads = {}
    for flag in (True, False):
        updater, _, critic, batch = _setup(scale_shared_grads=flag, critic_grad_clip_per_agent=1e9)
        captured = _capture_step(updater.critic_optim, critic)
        torch.manual_seed(2)
        updater.update(batch)
        grads[flag] = captured
    shared = set(critic.shared_parameter_names())
    assert shared and set(grads[True]) == set(grads[False])
    for name, g in grads[True].items():
        factor = 1.0 / 8 if name in shared else 1.0
        assert torch.allclose(g, grads[False][name] * factor, rtol=1e-4, atol=1e-7), name


def _total_norm(grads):
    return float(torch.stack([g.norm() for g in grads.values()]).norm())


def test_critic_gradient_norm_is_clipped_at_the_clip_times_n():
    updater, _, critic, batch = _setup(critic_grad_clip_per_agent=1e-4)
    # the raw gradient, computed the same way (same sampled next actions) without the update
    torch.manual_seed(5)
    loss_q, _ = updater.loss.qvalue_loss(batch)
    loss_q.backward()
    for p in updater.loss.critic_shared_parameters():
        p.grad.mul_(1.0 / 8)
    raw = _grads(critic)
    critic.zero_grad(set_to_none=True)
    captured = _capture_step(updater.critic_optim, critic)
    torch.manual_seed(5)
    _, _, reported = updater.critic_step(batch)
    assert float(reported) == pytest.approx(_total_norm(raw), rel=1e-4)
    assert _total_norm(raw) > 1e-2  # far above the clip: the clip has work to do
    assert _total_norm(captured) == pytest.approx(1e-4 * 8, rel=1e-3)
    for name, g in captured.items():  # clipping rescales, it does not change directions
        assert torch.allclose(g, raw[name] * (8e-4 / _total_norm(raw)), rtol=1e-3, atol=1e-12)


def _policy_norms(updater, grads):
    """Per-policy gradient norms: one per agent of an unshared group, one for a shared group."""
    names = {id(p): n for n, p in updater.actor.named_parameters()}
    norms = []
    for params, n in updater.policy_clip_groups:
        sq = sum(grads[names[id(p)]].reshape(n, -1).square().sum(-1) for p in params)
        norms += sq.sqrt().tolist()
    return norms


@pytest.mark.parametrize("share_tower_policy", [False, True])
def test_each_policy_gradient_is_clipped_on_its_own(share_tower_policy):
    updater, actor, _, batch = _setup(share_policy=share_tower_policy)
    torch.manual_seed(7)
    loss_pi, _ = updater.loss.actor_loss(batch)
    loss_pi.backward()
    raw = _policy_norms(updater, _grads(actor))
    actor.zero_grad(set_to_none=True)
    assert len(raw) == (5 if share_tower_policy else 8)
    # a clip between the policies' norms: some are clipped to it, the others left alone
    clip = sorted(raw)[len(raw) // 2]
    updater.optim_cfg.policy_grad_clip = clip
    captured = _capture_step(updater.actor_optim, actor)
    torch.manual_seed(7)
    updater.policy_step(batch)
    clipped = _policy_norms(updater, captured)
    for before, after in zip(raw, clipped):
        assert after == pytest.approx(min(before, clip), rel=1e-4), (raw, clipped)
    assert min(raw) < clip < max(raw)


def test_state_dict_round_trip_continues_identically():
    updater, _, _, batch = _setup()
    updater.update(batch)
    # deep copies, as a checkpoint on disk would be: optimizer states hold live tensors
    state = copy.deepcopy(updater.state_dict())
    twin, _, _, _ = _setup()
    twin.loss.load_state_dict(copy.deepcopy(updater.loss.state_dict()))
    twin.load_state_dict(state)
    torch.manual_seed(11)
    a = updater.update(batch)
    torch.manual_seed(11)
    b = twin.update(batch)
    assert a == b


needs_bf16 = pytest.mark.skipif(
    not bf16_matmul_native("cpu"), reason="bf16 matmul is not native on this CPU"
)


@needs_bf16
def test_bf16_update_keeps_float32_master_weights_and_tracks_fp32():
    updater, actor, critic, batch = _setup()
    twin, twin_actor, twin_critic, _ = _setup()
    twin.precision = "bf16"
    captured = _capture_step(twin.critic_optim, twin_critic)
    torch.manual_seed(3)
    ref = updater.update(batch)
    torch.manual_seed(3)
    out = twin.update(batch)
    for name in ("loss_qvalue", "loss_actor", "critic_grad_norm"):
        assert math.isfinite(out[name])
    # bf16 forward passes, float32 everything that accumulates
    assert all(p.dtype == torch.float32 for p in twin_critic.parameters())
    assert all(p.dtype == torch.float32 for p in twin_actor.parameters())
    assert all(g.dtype == torch.float32 for g in captured.values())
    for state in twin.critic_optim.state.values():
        assert state["exp_avg"].dtype == torch.float32
    # the same update, up to bf16 rounding of the hidden activations
    assert out["loss_qvalue"] == pytest.approx(ref["loss_qvalue"], rel=0.05)
    assert out["critic_grad_norm"] == pytest.approx(ref["critic_grad_norm"], rel=0.1)
    # under autocast the networks compute in bf16, the losses and their targets in float32
    with torch.autocast("cpu", dtype=torch.bfloat16):
        values = twin_critic(batch.select(*twin_critic.in_keys).clone(False))
        loss_q, meta_q = twin.loss.qvalue_loss(batch)
        loss_pi, _ = twin.loss.actor_loss(batch)
    assert values["rover", "action_value"].dtype == torch.bfloat16
    assert values["rover", "attention_reg"].dtype == torch.float32
    assert loss_q.dtype == loss_pi.dtype == meta_q["rover", "td_error"].dtype == torch.float32


def test_bf16_is_refused_where_it_is_not_native(monkeypatch):
    from torchrl_sparse_attn import hardware

    loss = _setup()[0].loss
    monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset({"avx2"}))
    with pytest.raises(ValueError, match="bf16 matmul is not native"):
        MAACUpdater(loss, precision="bf16")
    with pytest.raises(ValueError, match="precision='fp16' is invalid"):
        MAACUpdater(loss, precision="fp16")


def test_cuda_graph_is_refused_on_the_cpu():
    loss = _setup()[0].loss
    with pytest.raises(ValueError, match="cuda_graph=True needs a CUDA device"):
        MAACUpdater(loss, cuda_graph=True)


def test_cuda_graph_needs_a_capturable_normalizer():
    from torchrl_sparse_attn.updater import _check_capturable

    updater = _setup()[0]
    _check_capturable(updater.critic)  # softmax: fine
    sparse = SparseAttentionCritic.from_env(
        make_torchrl_env("rover_tower", num_envs=2, backend="vectorized"),
        normalizer="sparsemax",
        hidden_dim=8,
        n_heads=2,
    )
    with pytest.raises(ValueError, match="'sparsemax' normalizer"):
        _check_capturable(sparse)

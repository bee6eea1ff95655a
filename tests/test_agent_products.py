"""The attention's products on agent-major tensors (C++ route) against ``bmm`` in the heads
layout: values and gradients, shapes, refusals, and the critic taking them exactly."""

from __future__ import annotations

import pytest
import torch

from torchrl_sparse_attn.critic import AttentionCriticGroupSpec, SparseAttentionCritic
from torchrl_sparse_attn.fused import products

pytestmark = pytest.mark.skipif(not products.available(), reason="no C++ compiler here")


def _heads(t, h):  # [N, M, H*dh] -> [M, H, N, dh]
    n, m, c = t.shape
    return t.reshape(n, m, h, c // h).permute(1, 2, 0, 3)


@pytest.mark.parametrize(
    "n_a,n_b,m,h,dh", [(8, 8, 33, 4, 32), (1, 1, 5, 1, 3), (3, 7, 4, 2, 5), (16, 16, 6, 4, 8)]
)
def test_values_and_gradients_equal_bmm(n_a, n_b, m, h, dh):
    g = torch.Generator().manual_seed(n_a * 100 + n_b)
    a, b = (torch.randn(n, m, h * dh, generator=g, dtype=torch.float64) for n in (n_a, n_b))
    x = torch.randn(n_b, m, h * dh, generator=g, dtype=torch.float64)
    a.requires_grad_(), b.requires_grad_(), x.requires_grad_()
    logits = products.pair_dots(a, b, h)
    ref_logits = _heads(a, h) @ _heads(b, h).transpose(-1, -2)
    torch.testing.assert_close(logits, ref_logits, rtol=0, atol=1e-12)
    w = torch.softmax(logits, -1)
    out = products.weighted_sum(w, x)
    ref_out = (torch.softmax(ref_logits, -1) @ _heads(x, h)).permute(2, 0, 1, 3)
    ref_out = ref_out.reshape(n_a, m, h * dh)
    torch.testing.assert_close(out, ref_out, rtol=0, atol=1e-12)
    grad = torch.randn(out.shape, generator=g, dtype=torch.float64)
    got = torch.autograd.grad((out * grad).sum() + logits.square().sum(), (a, b, x))
    want = torch.autograd.grad((ref_out * grad).sum() + ref_logits.square().sum(), (a, b, x))
    for name, u, v in zip("abx", got, want):
        torch.testing.assert_close(u, v, rtol=0, atol=1e-10, msg=name)


def test_gradcheck():
    g = torch.Generator().manual_seed(0)
    a, b = (
        torch.randn(3, 2, 4, generator=g, dtype=torch.float64, requires_grad=True) for _ in "ab"
    )
    w = torch.rand(2, 2, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: products.pair_dots(a, b, 2), (a, b))
    assert torch.autograd.gradcheck(products.weighted_sum, (w, b))


def test_non_contiguous_float32_inputs_are_taken_as_their_values():
    g = torch.Generator().manual_seed(1)
    a = torch.randn(5, 8, 6, generator=g).transpose(0, 1)  # [8, 5, 6], not contiguous
    torch.testing.assert_close(
        products.pair_dots(a, a, 3), products.pair_dots(a.contiguous(), a.contiguous(), 3)
    )


def test_bad_shapes_are_refused_naming_them():
    a = torch.randn(3, 4, 6)
    with pytest.raises(ValueError, match=r"must share \[M, H \* dh\].*heads=4"):
        products.pair_dots(a, a, 4)
    with pytest.raises(ValueError, match="agent-major"):
        products.pair_dots(torch.randn(4, 6), a, 2)
    with pytest.raises(ValueError, match=r"\[M, H, N_out, N_in\]"):
        products.weighted_sum(torch.randn(4, 2, 3, 5), a)


def test_the_critic_takes_them_up_to_max_agents_and_equals_bmm(monkeypatch):
    """The fused critic at 4 agents (products) and with the products switched off (bmm):
    the same Q-values, attention and gradients of every parameter, in float64."""
    spec = {"a": AttentionCriticGroupSpec(n_agents=4, obs_dim=5, n_actions=3)}
    calls = []
    real = products.pair_dots
    monkeypatch.setattr(products, "pair_dots", lambda *a: calls.append(1) or real(*a))
    g = torch.Generator().manual_seed(2)
    obs = torch.randn(6, 4, 5, generator=g, dtype=torch.float64)
    act = torch.randint(0, 3, (6, 4), generator=g)

    def run(max_agents):
        monkeypatch.setattr(products, "MAX_AGENTS", max_agents)
        torch.manual_seed(0)
        critic = SparseAttentionCritic(
            spec, hidden_dim=16, n_heads=2, normalizer="sparsemax", gamma=0.3, fused="cpp",
            return_attention=True,
        ).double()  # fmt: skip
        q, attn, reg = critic.module.compute([obs], [act])
        (q[0].square().sum() + reg[0].sum()).backward()
        return q[0], attn[0], {n: p.grad for n, p in critic.named_parameters()}

    q1, a1, g1 = run(8)
    assert calls, "the critic did not take the products at 4 agents"
    calls.clear()
    q0, a0, g0 = run(0)
    assert not calls
    torch.testing.assert_close(q1, q0, rtol=0, atol=1e-12)
    torch.testing.assert_close(a1, a0, rtol=0, atol=1e-12)
    for name in g0:
        torch.testing.assert_close(g1[name], g0[name], rtol=0, atol=1e-10, msg=name)


@pytest.mark.parametrize("n_a,n_b,dh", [(8, 8, 32), (12, 12, 16), (5, 3, 48), (8, 8, 7)])
def test_float32_kernels_equal_float64_bmm(n_a, n_b, dh):
    # the float32 instantiation (the critic's) on shapes of whole and partial vectors over d,
    # forward and every gradient, against bmm in float64
    g = torch.Generator().manual_seed(n_a + 10 * dh)
    m, h = 9, 2
    a, b, x = (torch.randn(n, m, h * dh, generator=g) for n in (n_a, n_b, n_b))
    w = torch.rand(m, h, n_a, n_b, generator=g)
    for t in (a, b, x, w):
        t.requires_grad_()
    logits, out = products.pair_dots(a, b, h), products.weighted_sum(w, x)
    a64, b64, x64, w64 = (t.detach().double().requires_grad_() for t in (a, b, x, w))
    ref_logits = _heads(a64, h) @ _heads(b64, h).transpose(-1, -2)
    ref_out = (w64 @ _heads(x64, h)).permute(2, 0, 1, 3).reshape(n_a, m, h * dh)
    torch.testing.assert_close(logits.double(), ref_logits, rtol=0, atol=1e-4)
    torch.testing.assert_close(out.double(), ref_out, rtol=0, atol=1e-4)
    gl, go = torch.randn(logits.shape, generator=g), torch.randn(out.shape, generator=g)
    got = torch.autograd.grad((logits * gl).sum() + (out * go).sum(), (a, b, x, w))
    want = torch.autograd.grad(
        (ref_logits * gl.double()).sum() + (ref_out * go.double()).sum(), (a64, b64, x64, w64)
    )
    for name, u, v in zip("abxw", got, want):
        torch.testing.assert_close(u.double(), v, rtol=0, atol=1e-4, msg=name)

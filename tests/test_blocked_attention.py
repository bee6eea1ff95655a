"""The blocked attention (C++ route, large agent counts) against the op-by-op path: values and
every gradient (γ's included) on random and adversarial inputs, any block size, refusals, and
the critic taking it exactly, its counterfactual baseline unchanged."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_sparse_attn.critic import AttentionCriticGroupSpec, SparseAttentionCritic
from torchrl_sparse_attn.fused import attention_chain, blocked

pytestmark = pytest.mark.skipif(not blocked.available(), reason="no C++ compiler here")


def _op_by_op(q, k, v, heads, normalizer, gamma, present):
    """bmm, the reference chain (the normalizers op by op), bmm."""
    n, m, c = q.shape
    dh = c // heads

    def hd(t):
        return t.reshape(n, m, heads, dh).permute(1, 2, 0, 3)

    logits = hd(q) @ hd(k).transpose(-1, -2)
    w, reg = attention_chain(
        logits, present, normalizer=normalizer, gamma=gamma, head_dim=dh, route="reference"
    )
    x = (w @ hd(v)).permute(2, 0, 1, 3).reshape(n, m, c)
    return w, x, reg


def _both(q, k, v, heads, normalizer, gamma, present, cache_bytes):
    g = torch.Generator().manual_seed(7)
    results = []
    for fn in (
        lambda *a: _op_by_op(*a),
        lambda q, k, v, h, nz, gm, pr: blocked.attention(
            q, k, v, heads=h, normalizer=nz, gamma=gm, present=pr, cache_bytes=cache_bytes
        ),
    ):
        leaves = [t.detach().clone().requires_grad_() for t in (q, k, v)]
        gam = gamma.detach().clone().requires_grad_() if isinstance(gamma, torch.Tensor) else gamma
        w, x, reg = fn(*leaves, heads, normalizer, gam, present)
        g.manual_seed(7)
        cot_x = torch.randn(x.shape, generator=g, dtype=x.dtype)
        cot_w = torch.randn(w.shape, generator=g, dtype=w.dtype)
        loss = (x * cot_x).sum() + reg.square().sum() + (w * cot_w).sum()
        learned = isinstance(gam, torch.Tensor) and normalizer == "sparsemax"
        wrt = leaves + ([gam] if learned else [])
        results.append((w, x, reg, *torch.autograd.grad(loss, wrt)))
    return results


@pytest.mark.parametrize("normalizer", ["softmax", "sparsemax", "entmax15"])
@pytest.mark.parametrize("cache_bytes", [1, 3 * 4 * 9 * 9 * 8, 1 << 30])  # 1 / 3 / all samples
def test_values_and_gradients_equal_the_op_by_op_path(normalizer, cache_bytes):
    g = torch.Generator().manual_seed(0)
    n, m, heads, dh = 9, 7, 4, 5
    q, k, v = (3 * torch.randn(n, m, heads * dh, generator=g, dtype=torch.float64) for _ in "qkv")
    present = torch.rand(m, n, generator=g) > 0.3
    present[0] = False  # nobody present: every row of sample 0 attends to no one
    present[1] = False
    present[1, 4] = True  # one agent alone: its rows are empty, the others' hold one weight
    gamma = torch.tensor([0.05, 0.5, 1.0, 3.0], dtype=torch.float64)
    got, want = _both(q, k, v, heads, normalizer, gamma, present, cache_bytes)
    for name, a, b in zip(["weights", "x", "reg", "dq", "dk", "dv", "dgamma"], got, want):
        # float64 rounding, the products' summation order aside (dq reaches ~7e6 here)
        scale = max(1.0, float(b.detach().abs().max()))
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12 * scale, msg=name)


@pytest.mark.parametrize("normalizer", ["softmax", "sparsemax", "entmax15"])
def test_ties_and_huge_logits_float32(normalizer):
    # equal keys tie every logit of a row; a huge query makes logits of ~1e6: the float32
    # kernels, whose reference is the same chain op by op in float32, within 1e-6 relative
    n, m, heads, dh = 6, 5, 2, 4
    g = torch.Generator().manual_seed(3)
    q = torch.randn(n, m, heads * dh, generator=g)
    k = torch.randn(n, m, heads * dh, generator=g)
    v = torch.randn(n, m, heads * dh, generator=g)
    k[:, 0] = k[0, 0]  # sample 0: every key the same, every row a tie
    q[:, 1] *= 3e3  # sample 1: logits ~1e6, one-hot weights
    got, want = _both(q, k, v, heads, normalizer, 0.7, None, 1)
    for name, a, b in zip(["weights", "x", "reg", "dq", "dk", "dv"], got, want):
        scale = max(1.0, float(b.detach().abs().max()))
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6 * scale, msg=name)
    assert torch.isfinite(got[0]).all() and torch.isfinite(got[3]).all()


def test_gradcheck_with_a_learned_gamma():
    g = torch.Generator().manual_seed(1)
    q, k, v = (torch.randn(4, 3, 6, generator=g, dtype=torch.float64) for _ in "qkv")
    gamma = torch.tensor([0.4, 1.3], dtype=torch.float64)
    leaves = [t.requires_grad_() for t in (q, k, v, gamma)]

    def fn(q, k, v, gamma):
        return blocked.attention(
            q, k, v, heads=2, normalizer="sparsemax", gamma=gamma, cache_bytes=1
        )

    assert torch.autograd.gradcheck(fn, leaves)


def test_nan_and_inf_are_refused_as_the_chain_refuses_them():
    q, k, v = (torch.randn(4, 3, 8) for _ in "qkv")
    q[1, 2, 0] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        blocked.attention(q, k, v, heads=2, normalizer="sparsemax", gamma=1.0)


def test_bad_inputs_are_refused_naming_them():
    q = torch.randn(4, 3, 8)
    with pytest.raises(ValueError, match=r"k must be agent-major.*\(4, 3, 8\).*\(4, 3, 6\)"):
        blocked.attention(q, torch.randn(4, 3, 6), q, heads=2)
    with pytest.raises(ValueError, match="not a multiple of heads=3"):
        blocked.attention(q, q, q, heads=3)
    with pytest.raises(ValueError, match=r"present must be \[M, N\] = \(3, 4\)"):
        blocked.attention(q, q, q, heads=2, present=torch.ones(4, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="normalizer='relu'"):
        blocked.attention(q, q, q, heads=2, normalizer="relu")
    with pytest.raises(ValueError, match="float32/float64 CPU"):
        blocked.attention(q.bfloat16(), q.bfloat16(), q.bfloat16(), heads=2)


def test_block_size_fills_the_cache_budget():
    assert blocked.block_size(1024, 4, 64, 4, 1 << 20) == 16  # 64 KiB a sample
    assert blocked.block_size(1024, 4, 256, 4, 1 << 20) == 1  # 1 MiB a sample
    assert blocked.block_size(1024, 4, 512, 4, 1 << 20) == 1  # never fewer than one
    assert blocked.block_size(5, 4, 8, 4, 1 << 20) == 5  # never more than the batch


def _critic(n_agents, normalizer="sparsemax"):
    spec = {
        "a": AttentionCriticGroupSpec(n_agents=n_agents - 2, obs_dim=5, n_actions=3),
        "b": AttentionCriticGroupSpec(n_agents=2, obs_dim=4, n_actions=2),
    }
    torch.manual_seed(0)
    return SparseAttentionCritic(
        spec, hidden_dim=16, n_heads=2, normalizer=normalizer, gamma=0.3, fused="cpp",
        return_attention=True,
    ).double()  # fmt: skip


@pytest.mark.parametrize("normalizer", ["softmax", "sparsemax"])
def test_the_critic_takes_it_from_min_agents_and_equals_the_op_by_op_critic(
    monkeypatch, normalizer
):
    """Two groups, absent agents: blocked (the threshold lowered to 6 agents) and not (raised):
    the same Q-values, attention, regularizers and gradients of every parameter, in float64."""
    calls = []
    real = blocked.attention
    monkeypatch.setattr(blocked, "attention", lambda *a, **kw: calls.append(1) or real(*a, **kw))
    g = torch.Generator().manual_seed(2)
    obs = [torch.randn(5, 4, 5, generator=g, dtype=torch.float64),
           torch.randn(5, 2, 4, generator=g, dtype=torch.float64)]  # fmt: skip
    act = [torch.randint(0, 3, (5, 4), generator=g), torch.randint(0, 2, (5, 2), generator=g)]
    masks = [torch.rand(5, 4, generator=g) > 0.3, None]

    def run(min_agents):
        monkeypatch.setattr(blocked, "MIN_AGENTS", min_agents)
        critic = _critic(6, normalizer)
        q, attn, reg = critic.module.compute(obs, act, masks)
        (sum(t.square().sum() for t in q) + sum(r.sum() for r in reg)).backward()
        return q, attn, reg, {n: p.grad for n, p in critic.named_parameters()}

    got = run(6)
    assert calls, "the critic did not take the blocked attention at 6 agents"
    calls.clear()
    want = run(10_000)
    assert not calls
    for a, b in zip(got[:3], want[:3]):
        for u, w in zip(a, b):
            torch.testing.assert_close(u, w, rtol=0, atol=1e-12)
    for name in want[3]:
        torch.testing.assert_close(got[3][name], want[3][name], rtol=0, atol=1e-10, msg=name)


def test_the_counterfactual_baseline_stays_independent_of_the_own_action(monkeypatch):
    # Q_i(o, ·) from the blocked critic does not move when agent i's own action changes
    monkeypatch.setattr(blocked, "MIN_AGENTS", 2)
    critic = _critic(6)
    g = torch.Generator().manual_seed(4)
    obs = [torch.randn(8, 4, 5, generator=g, dtype=torch.float64),
           torch.randn(8, 2, 4, generator=g, dtype=torch.float64)]  # fmt: skip
    act = [torch.randint(0, 3, (8, 4), generator=g), torch.randint(0, 2, (8, 2), generator=g)]
    q0 = critic.module.compute(obs, act)[0]
    for agent in range(4):
        moved = [act[0].clone(), act[1]]
        moved[0][:, agent] = (moved[0][:, agent] + 1) % 3
        q1 = critic.module.compute(obs, moved)[0]
        torch.testing.assert_close(q1[0][:, agent], q0[0][:, agent], rtol=0, atol=1e-12)
        assert not torch.allclose(q1[0][:, (agent + 1) % 4], q0[0][:, (agent + 1) % 4])


def test_the_benchmark_times_both_routes_on_the_same_work_and_renders_them():
    from benchmarks import attention_chain as bench

    g = torch.Generator().manual_seed(5)
    q, k, v = (torch.randn(6, 3, 8, generator=g, dtype=torch.float64) for _ in range(3))
    want = bench._op_by_op_attention(q, k, v, 2, "sparsemax", 0.5)
    got = blocked.attention(q, k, v, heads=2, normalizer="sparsemax", gamma=0.5)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    rows = bench.blocks_section(repeats=1, threads=1, sizes=(6,))
    routes = ["op by op"] + [f"blocked {b >> 10} KiB" for b in bench.BLOCK_BUDGETS]
    assert [(r["normalizer"], r["route"]) for r in rows] == [
        (n, r) for n in ("softmax", "sparsemax") for r in routes
    ]
    assert all(r["ms"] > 0 for r in rows)
    assert [r["vs_op_by_op"] for r in rows if r["route"] == "op by op"] == [1.0, 1.0]
    text = bench.markdown({"machine": "m", "command": "c", "date": "d", "note": "",
                           "load_before": [0], "load_after": [0], "blocks": rows})  # fmt: skip
    assert "op by op vs blocked" in text and "| 6 | 1 | sparsemax | blocked 256 KiB |" in text

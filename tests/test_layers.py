"""torchrl_sparse_attn/layers.py: the stacked per-agent layers, and the narrow layers' products
taken transposed (the critic's Q output, the policies' logits)."""

from __future__ import annotations

import pytest
import torch

from torchrl_sparse_attn.layers import NARROW_OUT, StackedLinear, _NarrowProduct


def _reference(layer: StackedLinear, x: torch.Tensor) -> torch.Tensor:
    """The layer as MAAC writes it: one ``nn.Linear``-style map per agent, in a loop."""
    outs = []
    for i in range(x.shape[0]):
        w = layer.weight[0 if layer.shared else i]
        b = 0 if layer.bias is None else layer.bias[0 if layer.shared else i, 0]
        outs.append(x[i] @ w + b)
    return torch.stack(outs)


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("out", [1, 5, NARROW_OUT - 1, NARROW_OUT, 40])
@pytest.mark.parametrize("bias", [True, False])
def test_values_and_gradients_equal_a_per_agent_loop(shared, out, bias):
    torch.manual_seed(out)
    layer = StackedLinear(3, 7, out, shared=shared, bias=bias).double()
    x = torch.randn(3, 11, 7, dtype=torch.float64, requires_grad=True)
    y = layer(x)
    assert y.shape == (3, 11, out) and y.is_contiguous()
    cot = torch.randn_like(y)
    grads = torch.autograd.grad(y, [x, *layer.parameters()], cot)
    ref = _reference(layer, x)
    ref_grads = torch.autograd.grad(ref, [x, *layer.parameters()], cot)
    torch.testing.assert_close(y, ref, rtol=0, atol=1e-12)
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=0, atol=1e-12)


def test_the_narrow_product_passes_gradcheck_with_and_without_bias():
    torch.manual_seed(0)
    x = torch.randn(2, 6, 4, dtype=torch.float64, requires_grad=True)
    w = torch.randn(2, 4, 3, dtype=torch.float64, requires_grad=True)
    b = torch.randn(2, 1, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(_NarrowProduct.apply, (x, w, b))
    assert torch.autograd.gradcheck(_NarrowProduct.apply, (x, w, None))
    # a strided input (a transposed view) and gradients asked for one input only
    xt = torch.randn(2, 4, 6, dtype=torch.float64).transpose(1, 2).requires_grad_(True)
    (gw,) = torch.autograd.grad(_NarrowProduct.apply(xt, w, b).sum(), [w])
    torch.testing.assert_close(gw, torch.autograd.grad((xt @ w + b).sum(), [w])[0])


def test_the_narrow_product_runs_under_vmap():
    w = torch.randn(2, 7, 5, dtype=torch.float64)
    xs = torch.randn(4, 2, 3, 7, dtype=torch.float64)
    out = torch.vmap(lambda x: _NarrowProduct.apply(x, w, None))(xs)
    torch.testing.assert_close(out, xs @ w, rtol=0, atol=1e-12)


def test_under_autocast_a_narrow_layer_keeps_the_autocast_dtype():
    layer = StackedLinear(2, 8, 5, shared=False)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = layer(torch.randn(2, 3, 8))
    assert y.dtype == torch.bfloat16


@pytest.mark.parametrize("out", [5, 40])
def test_a_shared_layer_with_the_agent_index_equals_the_concatenated_one_hot(out):
    from torchrl_sparse_attn.layers import append_agent_id

    torch.manual_seed(out)
    with_id = StackedLinear(4, 6 + 4, out, shared=True, agent_id=True).double()
    plain = StackedLinear(4, 6 + 4, out, shared=True).double()
    plain.load_state_dict(with_id.state_dict())  # same parameters, same state dict keys
    x = torch.randn(4, 9, 6, dtype=torch.float64, requires_grad=True)
    y, ref = with_id(x), plain(append_agent_id(x))
    torch.testing.assert_close(y, ref, rtol=0, atol=1e-12)
    cot = torch.randn_like(y)
    grads = torch.autograd.grad(y, [x, *with_id.parameters()], cot)
    ref_grads = torch.autograd.grad(ref, [x, *plain.parameters()], cot)
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=0, atol=1e-12)


def test_the_agent_index_option_refuses_what_it_cannot_take():
    with pytest.raises(ValueError, match="shared"):
        StackedLinear(3, 8, 4, shared=False, agent_id=True)
    layer = StackedLinear(3, 8, 4, shared=True, agent_id=True)
    with pytest.raises(ValueError, match=r"expected 5 \(the agent index's 3 columns"):
        layer(torch.randn(3, 2, 8))  # the index appended by the caller as well


@pytest.mark.parametrize("layout", ["contiguous", "batch-major view"])
def test_batch_norm_statistics_and_gradients_equal_a_per_agent_reference(layout):
    from torchrl_sparse_attn.layers import AgentBatchNorm

    torch.manual_seed(0)
    bn = AgentBatchNorm(3, 5).double()
    run_mean, run_var = (
        torch.zeros(3, 5, dtype=torch.float64),
        torch.ones(3, 5, dtype=torch.float64),
    )
    for step in range(3):
        raw = torch.randn(17, 3, 5, dtype=torch.float64) * (step + 2) + 1e3 * step  # offsets
        x = raw.transpose(0, 1) if layout != "contiguous" else raw.transpose(0, 1).contiguous()
        x.requires_grad_(True)
        y = bn(x)
        # the textbook batch norm per agent: Welford-free, biased variance, eps inside
        mu = x.mean(1, keepdim=True)
        sd = ((x - mu) ** 2).mean(1, keepdim=True).add(bn.eps).sqrt()
        ref = (x - mu) / sd
        torch.testing.assert_close(y, ref, rtol=0, atol=1e-10)
        cot = torch.randn_like(y)
        (g,) = torch.autograd.grad(y, x, cot)
        (g_ref,) = torch.autograd.grad(ref, x, cot)
        torch.testing.assert_close(g, g_ref, rtol=0, atol=1e-9)
        run_mean = 0.9 * run_mean + 0.1 * mu.squeeze(1).detach()
        run_var = 0.9 * run_var + 0.1 * x.detach().var(1, unbiased=True)
        torch.testing.assert_close(bn.running_mean, run_mean)
        torch.testing.assert_close(bn.running_var, run_var)


def test_batch_norm_results_do_not_depend_on_the_thread_count():
    # a run resumed, or its collection moved to worker processes, with another thread count
    # reproduces its networks bit for bit (torch's own batch norm does not: its statistics
    # change with the thread count, measured with F.batch_norm at [1024, 516])
    from torchrl_sparse_attn.layers import AgentBatchNorm

    x = torch.randn(1024, 6, 86).transpose(0, 1).requires_grad_(True)
    cot = torch.randn(6, 1024, 86)
    before = torch.get_num_threads()
    out = {}
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            bn = AgentBatchNorm(6, 86)
            y = bn(x)
            out[threads] = (y, torch.autograd.grad(y, x, cot)[0], bn.running_mean, bn.running_var)
    finally:
        torch.set_num_threads(before)
    for a, b in zip(out[1], out[2]):
        assert torch.equal(a, b)

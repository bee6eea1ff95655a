"""The matmul bound at the work's own shapes (benchmarks/matmul_bound.py): what it records,
what it counts, what it times."""

from __future__ import annotations

import collections

import pytest
import torch

from benchmarks.matmul_bound import (
    CallTimer,
    attention_product_calls,
    record_matmuls,
    recorded_flops,
)
from benchmarks.update import CONFIGS, HEADS, HIDDEN, Update, make_batch, update_flops
from torchrl_sparse_attn.fused import _cpp


def test_a_linear_layer_forward_and_backward_is_three_matmuls():
    lin = torch.nn.Linear(16, 8)
    x = torch.randn(4, 16, requires_grad=True)
    calls = record_matmuls(lambda: lin(x).sum().backward())
    names = sorted(c.describe() for c in calls.elements())
    # forward (bias added), input gradient, weight gradient (the transposed views' shapes)
    assert names == ["addmm [4, 16]×[16, 8]", "mm [4, 8]×[8, 16]", "mm [8, 4]×[4, 16]"]
    assert recorded_flops(calls) == 3 * 2 * 4 * 16 * 8


def test_in_place_and_batched_forms_are_recorded_with_their_strides():
    a = torch.randn(3, 5, 7)
    b = torch.randn(3, 2, 7).transpose(1, 2)  # a strided view: [3, 7, 2]
    out = torch.zeros(3, 5, 2)
    calls = record_matmuls(lambda: (out.baddbmm_(a, b), torch.bmm(a, b)))
    assert {c.name for c in calls} == {"aten::baddbmm_", "aten::bmm"}
    for c in calls:
        assert c.operands[1].shape == (3, 7, 2) and c.operands[1].stride == (14, 1, 7)
        assert c.flops == 2 * 3 * 5 * 7 * 2


@pytest.mark.parametrize("config", ["rover_tower", "ctc"])
def test_the_updates_recorded_flops_are_the_analytic_count_less_the_unused_input_grads(config):
    # benchmarks.update.update_flops counts a differentiated call as 3x its forward; the
    # critic's two encoders and each policy's first layer take the (non-differentiable)
    # observations, so their input gradients are never computed: exactly that difference
    groups = CONFIGS[config]
    batch = 64
    data = make_batch(groups, batch, torch.Generator().manual_seed(0))
    upd = Update(groups, "softmax", fused="off")
    upd(data)
    calls = record_matmuls(lambda: upd(data))
    unused = sum(
        n * batch * (2 * (d + a) * HIDDEN + 2 * d * HIDDEN + 2 * d * HIDDEN)
        for n, d, a in groups.values()
    )
    assert recorded_flops(calls) == update_flops(groups, batch)["update"] - unused


def test_the_attention_products_are_found_and_the_cpp_route_makes_every_other_call():
    groups = CONFIGS["rover_tower"]
    batch = 32
    n_total = sum(n for n, _, _ in groups.values())
    data = make_batch(groups, batch, torch.Generator().manual_seed(0))
    off = Update(groups, "softmax", fused="off")
    off(data)
    calls = record_matmuls(lambda: off(data))
    products = attention_product_calls(calls, batch, HEADS)
    # the logits and the weighted sum: in the target, live and policy-step forwards (5
    # forward-equivalents with the live backward's two products each), 2·N·N·hidden apiece
    flops = sum(n * c.flops for c, n in calls.items() if c in products)
    assert flops == 5 * batch * 2 * (2 * n_total * n_total * HIDDEN)
    assert all(c.operands[0].shape[0] == batch * HEADS for c in products)
    if not _cpp.available():
        pytest.skip("no C++ toolchain: the cpp route falls back")
    cpp = Update(groups, "softmax", fused="cpp")
    cpp(data)
    rest = collections.Counter({c: n for c, n in calls.items() if c not in products})
    assert record_matmuls(lambda: cpp(data)) == rest


def test_the_timer_rebuilds_each_call_and_sums_the_counted_calls():
    lin = torch.nn.Linear(64, 32)
    x = torch.randn(128, 64, requires_grad=True)
    calls = record_matmuls(lambda: lin(x).sum().backward())
    calls[next(iter(calls))] += 2  # one call counted three times
    timer = CallTimer(calls)
    for c in calls:
        args, _ = timer._inputs[c]
        for want, got in zip(c.args, args):
            if isinstance(got, torch.Tensor):
                assert tuple(got.shape) == want.shape and got.stride() == want.stride
    each = {c: timer.best_seconds(c, 3) for c in calls}
    assert all(0 < s < 1 for s in each.values())
    assert timer.bound_seconds(3, exclude=set(calls)) == 0
    rows = timer.rows(3)
    assert sorted(r["count"] for r in rows) == [1, 1, 3]
    assert rows == sorted(rows, key=lambda r: -r["ms"])


def test_the_update_section_samples_bounds_in_turn_and_renders_both(monkeypatch):
    from benchmarks import attention_chain
    from benchmarks.matmul_bound import UpdateBound

    order = []
    lin = torch.nn.Linear(32, 32)
    x = torch.randn(64, 32, requires_grad=True)

    def work():
        lin(x).sum().backward()

    bound = UpdateBound(work, batch=64, heads=4)
    sample = bound.layers_ms

    def layers_ms():
        order.append("bound")
        return sample()

    monkeypatch.setattr(bound, "layers_ms", layers_ms)
    upds = {"off": lambda d: order.append("off"), "cpp": lambda d: order.append("cpp")}
    ms, layers, rate = attention_chain._timed_with_bound(upds, None, bound, repeats=2)
    # a warm-up of each, then update, update, bound in every repeat
    assert order == ["off", "cpp", "off", "cpp", "bound", "off", "cpp", "bound"]
    assert set(ms) == {"off", "cpp"} and layers > 0 and rate > 0
    row = {"config": "rover_tower", "agents": 8, "normalizer": "softmax", "fused": "cpp",
           "threads": 1, "ms": 200.0, "matmul_bound_ms": 100.0, "of_matmul_bound": 0.5,
           "shape_bound_ms": 130.0, "of_shape_bound": 0.65}  # fmt: skip
    calls = {"config": "rover_tower", "threads": 1, "calls": bound.timer.rows(1),
             "products_ms_at_peak": 2.0}  # fmt: skip
    text = attention_chain.markdown(
        {
            "machine": "m",
            "command": "c",
            "date": "d",
            "note": "",
            "load_before": [0],
            "load_after": [0],
            "update": [row, calls],
        }  # fmt: skip
    )
    assert "| rover_tower | softmax | cpp | 1 | 200.0 | 130.0 | 65% | 100.0 | 50% |" in text
    assert "`addmm [64, 32]×[32, 32]`" in text and "products at the large mm's rate: 2.0" in text

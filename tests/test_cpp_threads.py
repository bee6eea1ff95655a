"""The C++ kernels run on torch's threads (OpenMP, where torch's ATen uses it) and give the same
bits at any thread count: every task writes its own rows, no sum crosses a task."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest
import torch

from torchrl_sparse_attn.fused import _cpp, attention_chain, blocked, products

pytestmark = pytest.mark.skipif(not _cpp.available(), reason="no C++ compiler here")


@pytest.mark.skipif(
    not (sys.platform.startswith("linux") and shutil.which("nm")), reason="Linux with nm only"
)
def test_the_extension_is_built_with_openmp_where_torch_uses_it():
    uses_openmp = "parallel backend: OpenMP" in torch.__config__.parallel_info()
    assert _cpp.openmp_flags() == (("-fopenmp",) if uses_openmp else ())
    symbols = subprocess.run(
        ["nm", "-D", _cpp.load().__file__], capture_output=True, text=True, check=True
    ).stdout
    # without -fopenmp at::parallel_for's pragma is dropped and no GOMP call is made
    assert ("GOMP_parallel" in symbols) == uses_openmp


def _every_kernel():
    """Outputs and gradients of the chain, the agent-major products and the blocked attention,
    on inputs with masks, empty rows and a learned γ per head."""
    g = torch.Generator().manual_seed(11)
    n, m, heads, dh = 50, 37, 4, 8  # 37 · 4 · 50 rows: many tasks and a short last block
    q, k, v = (torch.randn(n, m, heads * dh, generator=g) for _ in "qkv")
    present = torch.rand(m, n, generator=g) > 0.2
    present[0] = False
    out = []
    for normalizer in ("softmax", "sparsemax", "entmax15"):
        leaves = [t.clone().requires_grad_() for t in (q, k, v)]
        gamma = torch.tensor([0.1, 0.5, 1.0, 2.0], requires_grad=True)
        logits = products.pair_dots(leaves[0], leaves[1], heads)
        w, reg = attention_chain(
            logits, present, normalizer=normalizer, gamma=gamma, head_dim=dh, route="cpp"
        )
        x = products.weighted_sum(w, leaves[2])
        wb, xb, rb = blocked.attention(
            *leaves, heads=heads, normalizer=normalizer, gamma=gamma, present=present
        )
        loss = x.square().sum() + reg.sum() + xb.square().sum() + rb.sum() + (w * wb).sum()
        wrt = [*leaves, gamma] if normalizer == "sparsemax" else leaves
        grads = torch.autograd.grad(loss, wrt)
        out += [t.detach() for t in (w, reg, x, wb, xb, rb, *grads)]
    return out


def test_one_and_two_threads_give_the_same_bits():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = _every_kernel()
        torch.set_num_threads(2)
        two = _every_kernel()
    finally:
        torch.set_num_threads(before)
    for i, (a, b) in enumerate(zip(one, two)):
        assert torch.equal(a, b), f"output {i} differs between 1 and 2 threads"

"""Tests of the C++ route's block kernels (torchrl_sparse_attn/fused/csrc): the forward takes
as many rows at a time as a vector register has lanes (L: 16 floats or 8 doubles with AVX-512,
8 or 4 with AVX2), one per lane, and the backward reads rows of L keys or more in L-entry chunks,
so the cases here are those that layout makes special: row counts that are not a multiple of L
(a short last block), rows of 2 to 256 keys (entry-by-entry copies below L, chunks that overlap
at the row's end above), masked, single-key and empty rows, γ from 0.01 to 10 per head with
its gradient (learned, as exp(log γ)), ties at the threshold in chunked rows, and 1.5-entmax's
sort-based fallback. Values and gradients against the reference normalizers, within the
tolerances of tests/test_attention_chain.py."""

from __future__ import annotations

import pytest
import torch
from test_attention_chain import TOL, assert_same, reference

from torchrl_sparse_attn.fused import _cpp, attention_chain, normalize_rows
from torchrl_sparse_attn.normalizers import entmax15, gamma_sparsemax, masked_softmax

pytestmark = pytest.mark.skipif(not _cpp.available(), reason="no C++ compiler here")

NORMS = ["softmax", "sparsemax", "entmax15"]
KIND = {"softmax": 0, "sparsemax": 1, "entmax15": 2}
REFERENCE = {"softmax": masked_softmax, "sparsemax": gamma_sparsemax, "entmax15": entmax15}
# keys per row, for L = 16 (8): the tile's entry-by-entry copy (< 16; < 8), one chunk (16; 8),
# overlapping chunks (17..31; 15, 17, ...), whole chunks (32, 64, 256) and overlapping ones
# past them (33, 100, 255)
KEYS = [2, 3, 7, 15, 16, 17, 31, 32, 33, 64, 100, 255, 256]


def close(got, want, dtype, what):
    scale = float(want.abs().max().clamp_min(1.0))
    err = float((got - want).abs().max())
    assert err <= TOL[dtype] * scale, f"{what}: {err:.3g} (scale {scale:.3g})"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("normalizer", NORMS)
@pytest.mark.parametrize("k", KEYS)
@pytest.mark.parametrize("rows", [1, 7, 15, 17, 40])
def test_rows_of_any_length_and_count_equal_the_reference(normalizer, k, rows, dtype):
    gen = torch.Generator().manual_seed(1000 * k + rows)
    z = 3 * torch.randn(rows, k, generator=gen, dtype=dtype)
    cot = torch.randn(rows, k, generator=gen, dtype=dtype)
    kw = {"gamma": 0.3} if normalizer == "sparsemax" else {}
    zz, zr = z.clone().requires_grad_(True), z.clone().requires_grad_(True)
    p = normalize_rows(zz, normalizer, kw.get("gamma"))
    q = REFERENCE[normalizer](zr, **kw)
    p.backward(cot)
    q.backward(cot)
    close(p.detach(), q.detach(), dtype, f"{normalizer} weights")
    close(zz.grad, zr.grad, dtype, f"{normalizer} gradient")


def chain_case(n, dtype, seed):
    """[5, 4, n, n] logits (5 * 4 * n rows: a short last block unless 4 divides n), samples with
    nobody, one agent and everybody present, and one γ per head from 0.01 to 10."""
    gen = torch.Generator().manual_seed(seed)
    logits = 4.0 * torch.randn(5, 4, n, n, generator=gen, dtype=dtype)
    present = torch.rand(5, n, generator=gen) > 0.3
    present[0] = False
    present[1] = False
    present[1, n // 2] = True
    present[2] = True
    log_gamma = torch.tensor([0.01, 0.3, 1.0, 10.0], dtype=dtype).log()
    return logits, present, log_gamma


def run_learned_gamma(fn, logits, log_gamma, seed=1):
    """Values and gradients (logits, log γ) of ``fn(z, exp(log γ))`` under a random cotangent."""
    z = logits.clone().requires_grad_(True)
    lg = log_gamma.clone().requires_grad_(True)
    w, reg = fn(z, lg.exp())
    gen = torch.Generator().manual_seed(seed)
    cw = torch.randn(w.shape, generator=gen, dtype=w.dtype)
    cr = torch.randn(reg.shape, generator=gen, dtype=reg.dtype)
    ((w * cw).sum() + (reg * cr).sum()).backward()
    return [w.detach(), reg.detach(), z.grad, lg.grad]


CHAIN_CASES = [(n, torch.float64) for n in KEYS] + [
    (n, torch.float32) for n in (5, 17, 31, 32, 33, 256)
]


@pytest.mark.parametrize("normalizer", NORMS)
@pytest.mark.parametrize("n,dtype", CHAIN_CASES)
def test_the_chain_with_masks_and_learned_gammas_equals_the_reference(normalizer, n, dtype):
    logits, present, log_gamma = chain_case(n, dtype, seed=n)
    head_dim = 16 if n % 2 else 8  # 1 / sqrt(d) a power of two (a product) or not (a division)

    def fused(z, g):
        return attention_chain(
            z, present, normalizer=normalizer, gamma=g, head_dim=head_dim, route="cpp"
        )

    got = run_learned_gamma(fused, logits, log_gamma)
    want = run_learned_gamma(
        lambda z, g: reference(z, present, normalizer, g, head_dim), logits, log_gamma
    )
    if normalizer != "sparsemax":
        want[3] = None  # γ is sparsemax's alone
    assert_same(got, want, dtype, f"{normalizer} n={n}")
    w = got[0]
    assert not w[0].any() and not w[1, :, n // 2].any()  # nobody to attend
    if n > 1:
        assert w[1, :, (n // 2 + 1) % n, n // 2].eq(1).all()  # a single key: all of it


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_a_tie_at_the_threshold_in_a_chunked_row_has_no_weight_and_no_gradient(dtype):
    # Rows of 20 keys (two overlapping chunks): u = z - max is 0 at key 3 and exactly -1 at
    # key 17, which is γ-sparsemax's threshold on the support {key 3} (γ = 1, sqrt(d) = 1).
    logits = torch.full((1, 1, 20, 20), -30.0, dtype=dtype)
    logits[0, 0, :, 3] = 5.0
    logits[0, 0, :, 17] = 4.0
    z = logits.clone().requires_grad_(True)
    w, _ = attention_chain(z, None, normalizer="sparsemax", gamma=1.0, head_dim=1, route="cpp")
    one_hot = torch.zeros(20, dtype=dtype)
    one_hot[3] = 1.0
    assert torch.equal(w[0, 0, 0], one_hot)
    cot = torch.zeros(20, dtype=dtype)
    cot[3], cot[17] = 1.0, 3.0
    (w[0, 0, 0] * cot).sum().backward()
    assert not z.grad[0, 0, 0].any()  # the support {key 3} alone: J g = g - mean = 0
    want, _ = reference(logits, None, "sparsemax", 1.0, 1)
    torch.testing.assert_close(w.detach(), want, rtol=0, atol=TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [2, 7, 31, 33, 100])
@pytest.mark.parametrize("evals", [1, 2])
def test_entmax_rows_left_to_the_sort_equal_the_reference(dtype, n, evals):
    # entmax_evals=1 leaves every row with more than one entry in reach to the sort-based
    # threshold; 2 those still open after one step of the search.
    gen = torch.Generator().manual_seed(n)
    logits = 3 * torch.randn(3, 2, n, n, generator=gen, dtype=dtype)
    present = torch.rand(3, n, generator=gen) > 0.2
    weights, reg, flags = _cpp.load().chain_forward(
        logits, present, None, 1.0, KIND["entmax15"], True, True, entmax_evals=evals
    )
    want_w, want_reg = reference(logits, present, "entmax15", None, 1)
    assert int(flags) == 0
    close(weights, want_w, dtype, f"weights evals={evals}")
    close(reg, want_reg, dtype, "regularizer")


@pytest.mark.parametrize("n", [5, 33])
def test_results_do_not_depend_on_the_thread_count(n):
    # Blocks are fixed runs of rows whatever the threads' shares (each thread its own scratch),
    # so two threads give the very bits of one.
    logits, present, log_gamma = chain_case(n, torch.float32, seed=7)
    logits = logits.repeat(8, 1, 1, 1)  # enough rows for several tasks
    present = present.repeat(8, 1)
    outs = []
    threads = torch.get_num_threads()
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            for normalizer in NORMS:
                outs.append(
                    run_learned_gamma(
                        lambda z, g, nm=normalizer: attention_chain(
                            z, present, normalizer=nm, gamma=g, head_dim=32, route="cpp"
                        ),
                        logits,
                        log_gamma,
                    )
                )
    finally:
        torch.set_num_threads(threads)
    for one, two in zip(outs[: len(NORMS)], outs[len(NORMS) :]):
        for a, b in zip(one, two):
            assert (a is None and b is None) or torch.equal(a, b)


@pytest.mark.parametrize("normalizer", NORMS)
def test_bad_huge_and_infinite_scores_in_chunked_rows(normalizer):
    for bad, message in ((float("nan"), "NaN"), (float("inf"), r"\+inf")):
        logits = torch.randn(1, 1, 20, 20)
        logits[0, 0, 3, 11] = bad
        with pytest.raises(ValueError, match=message):
            attention_chain(logits, None, normalizer=normalizer, gamma=1.0, head_dim=4, route="cpp")
    z = 1e15 * torch.randn(40, 33, generator=torch.Generator().manual_seed(3))
    z[3, 5] = -float("inf")
    z[7] = 1e30
    z[7, 3] = 1e30 + 1e24
    gamma = 0.5 if normalizer == "sparsemax" else None
    p = normalize_rows(z, normalizer, gamma)
    kw = {"gamma": gamma} if gamma else {}
    torch.testing.assert_close(p, REFERENCE[normalizer](z, **kw), rtol=0, atol=TOL[torch.float32])
    assert p[3, 5] == 0

"""Tests of the attention normalizers against independent float64 references.

The references are plain bisections on the defining equations, written here and sharing
nothing with the implementation (which uses Michelot's iteration for γ-sparsemax and the
sort-based prefix formula for 1.5-entmax):

* γ-sparsemax: ``p_i = max(z_i / gamma - tau, 0)`` with ``sum(p) = 1``;
* 1.5-entmax, as defined by Peters et al. (2019): ``p_i = [(alpha - 1) z_i - tau]_+ **
  (1 / (alpha - 1))`` with ``alpha = 1.5`` and ``sum(p) = 1``.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import pkgutil

import pytest
import torch
from torch.func import grad, jacfwd, jacrev, vmap

from torchrl_sparse_attn import normalizers as nz
from torchrl_sparse_attn.normalizers import (
    NormalizerSpec,
    entmax15,
    gamma_sparsemax,
    make_normalizer,
    masked_softmax,
    normalizer_names,
    normalizer_spec,
    register_normalizer,
    sparsemax,
    unregister_normalizer,
)

# forward-mode gradcheck makes torch load its TorchScript jvp decompositions, which warn
pytestmark = pytest.mark.filterwarnings(
    "ignore:`torch.jit.script` is deprecated:DeprecationWarning"
)

F64 = torch.float64
NEG_INF = float("-inf")


# --------------------------------------------------------------------------------------------
# independent references (float64 bisection)


def _bisect_tau(x: torch.Tensor, mass) -> torch.Tensor:
    """tau with sum(mass(x - tau)) = 1 along the last dim; x uses -inf for excluded entries.

    ``mass`` is increasing on [0, inf) with mass(1) = 1 and mass(0) = 0, so the root lies in
    [max - 1, max]: the top entry alone has mass 1 at tau = max - 1 and nothing has mass at max.
    """
    top = x.amax(-1, keepdim=True)
    top = torch.where(top > NEG_INF, top, torch.zeros_like(top))
    lo, hi = top - 1.0, top.clone()
    for _ in range(120):
        mid = 0.5 * (lo + hi)
        f = mass((x - mid).clamp_min(0.0)).sum(-1, keepdim=True) - 1.0
        lo = torch.where(f > 0, mid, lo)
        hi = torch.where(f > 0, hi, mid)
    return 0.5 * (lo + hi)


def _prepare(z, dim, mask):
    x = z.to(F64).movedim(dim, -1)
    keep = torch.ones_like(z, dtype=torch.bool) if mask is None else mask.expand(z.shape)
    keep = keep.movedim(dim, -1) & (x > NEG_INF)
    return x, keep


def ref_gamma_sparsemax(z, gamma=1.0, dim=-1, mask=None):
    x, keep = _prepare(z, dim, mask)
    g = torch.as_tensor(gamma, dtype=F64)
    if g.dim():
        g = g.expand(z.shape).movedim(dim, -1)
    x = torch.where(keep, x / g, torch.full_like(x, NEG_INF))
    tau = _bisect_tau(x, lambda t: t)
    p = (x - tau).clamp_min(0.0)
    p = torch.where(keep.any(-1, keepdim=True), p, torch.zeros_like(p))
    return p.movedim(-1, dim)


def ref_entmax(z, alpha=1.5, dim=-1, mask=None):
    x, keep = _prepare(z, dim, mask)
    x = torch.where(keep, (alpha - 1.0) * x, torch.full_like(x, NEG_INF))
    power = 1.0 / (alpha - 1.0)
    tau = _bisect_tau(x, lambda t: t**power)
    p = (x - tau).clamp_min(0.0) ** power
    p = torch.where(keep.any(-1, keepdim=True), p, torch.zeros_like(p))
    return p.movedim(-1, dim)


def ref_entmax15(z, dim=-1, mask=None):
    return ref_entmax(z, 1.5, dim, mask)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _scores(rows, k, seed, scale=1.0, dtype=F64):
    return (torch.randn(rows, k, generator=_gen(seed), dtype=F64) * scale).to(dtype)


def _random_mask(rows, k, seed, dead_rows=2):
    mask = torch.rand(rows, k, generator=_gen(seed)) < 0.7
    mask[:dead_rows] = False
    return mask


def _with_gamma(gamma):
    return lambda z, dim=-1, mask=None: gamma_sparsemax(z, gamma, dim=dim, mask=mask)


# (implementation, reference, id): sparsemax, γ-sparsemax at gamma = 0.3, and 1.5-entmax
SPARSE = [
    (sparsemax, lambda z, dim=-1, mask=None: ref_gamma_sparsemax(z, 1.0, dim, mask), "sparsemax"),
    (
        _with_gamma(0.3),
        lambda z, dim=-1, mask=None: ref_gamma_sparsemax(z, 0.3, dim, mask),
        "gamma_sparsemax(0.3)",
    ),
    (entmax15, ref_entmax15, "entmax15"),
]
ALL = SPARSE + [
    (masked_softmax, lambda z, dim=-1, mask=None: _ref_softmax(z, dim, mask), "masked_softmax"),
]


def _ref_softmax(z, dim=-1, mask=None):
    x, keep = _prepare(z, dim, mask)
    x = torch.where(keep, x, torch.full_like(x, NEG_INF))
    p = torch.softmax(torch.where(keep.any(-1, keepdim=True), x, torch.zeros_like(x)), -1)
    p = torch.where(keep, p, torch.zeros_like(p))
    return p.movedim(-1, dim)


def _ids(cases):
    return [c[2] for c in cases]


def _tau_margin(z, gamma=1.0):
    """Smallest distance, in units of z, between an entry and the sparsemax threshold."""
    x = z.to(F64) / gamma
    tau = _bisect_tau(x, lambda t: t)
    return float(((x - tau).abs() * gamma).min())


def _entmax_margin(z):
    x = z.to(F64) / 2
    tau = _bisect_tau(x, lambda t: t * t)
    return float(((x - tau).abs() * 2).min())


def _kink_free(k, seed, margin_fn, rows=3):
    """Rows whose entries all stay 1e-3 away from the support boundary (finite differences
    there see a single linear piece)."""
    out = []
    while len(out) < rows:
        seed += 1
        z = _scores(1, k, seed, scale=1.5)
        if margin_fn(z) > 1e-3:
            out.append(z)
    return torch.cat(out)


# --------------------------------------------------------------------------------------------
# agreement with the references


@pytest.mark.parametrize("k", [1, 2, 3, 7, 16, 31, 64])
@pytest.mark.parametrize("gamma", [1e-3, 0.05, 1.0, 10.0, 1e3])
@pytest.mark.parametrize("masked", [False, True])
def test_gamma_sparsemax_matches_reference(k, gamma, masked):
    z = _scores(40, k, seed=k * 7 + int(gamma * 1000) % 97, scale=2.0)
    mask = _random_mask(40, k, seed=k) if masked else None
    p = gamma_sparsemax(z, gamma, mask=mask)
    torch.testing.assert_close(p, ref_gamma_sparsemax(z, gamma, mask=mask), atol=1e-9, rtol=0)
    p32 = gamma_sparsemax(z.float(), gamma, mask=mask)
    torch.testing.assert_close(
        p32.double(), ref_gamma_sparsemax(z.float(), gamma, mask=mask), atol=2e-5, rtol=0
    )


@pytest.mark.parametrize("k", [1, 2, 3, 7, 16, 31, 64])
@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("scale", [0.1, 1.0, 5.0])
def test_entmax15_matches_reference(k, masked, scale):
    z = _scores(40, k, seed=100 + k, scale=scale)
    mask = _random_mask(40, k, seed=k) if masked else None
    p = entmax15(z, mask=mask)
    torch.testing.assert_close(p, ref_entmax15(z, mask=mask), atol=1e-9, rtol=0)
    p32 = entmax15(z.float(), mask=mask)
    torch.testing.assert_close(p32.double(), ref_entmax15(z.float(), mask=mask), atol=2e-5, rtol=0)


def test_entmax15_reference_is_the_paper_definition():
    """The reference is the general alpha-entmax formula; at alpha = 2 it must be sparsemax and
    its 1.5 case must have the z/2 scaling, p = (z/2 - tau)^2 (checked on a hand example)."""
    z = _scores(20, 9, seed=3)
    torch.testing.assert_close(ref_entmax(z, 2.0), ref_gamma_sparsemax(z), atol=1e-12, rtol=0)
    # z = (t, 0): both in the support iff (t/2 - tau)^2 + tau^2 = 1 has tau < 0 < t/2 ...
    t = 0.5
    tau = (t / 2 - math.sqrt(2 - t * t / 4)) / 2  # smaller root of 2 tau^2 - t tau + t^2/4 - 1
    expected = torch.tensor([(t / 2 - tau) ** 2, tau**2], dtype=F64)
    torch.testing.assert_close(ref_entmax15(torch.tensor([t, 0.0], dtype=F64)), expected)
    torch.testing.assert_close(entmax15(torch.tensor([t, 0.0], dtype=F64)), expected)
    # ... and the second one drops out exactly at t = 2 (z/2 gap of 1).
    assert entmax15(torch.tensor([2.0, 0.0], dtype=F64)).tolist() == [1.0, 0.0]
    assert entmax15(torch.tensor([1.99, 0.0], dtype=F64))[1] > 0


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_ties(fn, ref, name):
    z = torch.tensor(
        [
            [1.0, 1.0, 1.0, 0.0],
            [2.0, 2.0, 0.0, 0.0],
            [0.3, 0.3, 0.3, 0.3],
            [5.0, -1.0, 5.0, -1.0],
            [0.0, 0.0, -0.4, -0.4],
        ],
        dtype=F64,
    )
    p = fn(z)
    torch.testing.assert_close(p, ref(z), atol=1e-10, rtol=0)
    rows = [0, 1, 2, 4]
    assert torch.equal(p[rows, 0], p[rows, 1])  # tied scores get bitwise equal weights
    assert torch.equal(p[2], torch.full((4,), 0.25, dtype=F64))
    assert p[3, 0] == p[3, 2]


# the Michelot iteration can need many steps when each step removes one entry
def _staircases(k):
    steps = torch.arange(k, dtype=F64)
    return torch.stack([-(steps**2) * 0.02, -torch.log1p(steps) * 0.3, -(1.3**steps - 1) * 0.05])


@pytest.mark.parametrize("k", [4, 16, 64])
@pytest.mark.parametrize("gamma", [0.1, 1.0, 30.0])
def test_gamma_sparsemax_slowly_converging_rows(k, gamma):
    z = _staircases(k)
    torch.testing.assert_close(
        gamma_sparsemax(z, gamma), ref_gamma_sparsemax(z, gamma), atol=1e-10, rtol=0
    )


@pytest.mark.parametrize("fn,ref,name", SPARSE, ids=_ids(SPARSE))
def test_huge_values(fn, ref, name):
    g = _gen(5)
    near = 1e4 + torch.randn(30, 7, generator=g, dtype=F64)
    spread = 1e4 * torch.randn(30, 7, generator=g, dtype=F64)
    mixed = torch.tensor([[1e4, -1e4, 0.0, 1e4 - 0.5, -3.0, 9999.9, 1e4]], dtype=F64)
    for z in (near, spread, -near, mixed):
        p = fn(z)
        assert torch.isfinite(p).all()
        torch.testing.assert_close(p, ref(z), atol=1e-8, rtol=0)
        p32 = fn(z.float())
        assert torch.isfinite(p32).all()
        torch.testing.assert_close(p32.double(), ref(z.float()), atol=1e-4, rtol=0)
    fp16 = fn(near.half())
    torch.testing.assert_close(fp16.double(), ref(near.half()), atol=2e-3, rtol=0)


@pytest.mark.parametrize("gamma", [1e-3, 1.0, 1e3])
def test_gamma_sparsemax_huge_values_every_gamma(gamma):
    z = 1e4 + torch.randn(30, 7, generator=_gen(8), dtype=F64)
    torch.testing.assert_close(
        gamma_sparsemax(z, gamma), ref_gamma_sparsemax(z, gamma), atol=1e-8, rtol=0
    )


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_tiny_values(fn, ref, name):
    for dtype, scale in ((F64, 1e-300), (F64, 1e-30), (torch.float32, 1e-30)):
        z = _scores(20, 7, seed=11, scale=scale, dtype=dtype)
        p = fn(z)
        torch.testing.assert_close(p.double(), ref(z), atol=1e-6, rtol=0)
        torch.testing.assert_close(
            p.double(), torch.full_like(p, 1 / 7, dtype=F64), atol=1e-6, rtol=0
        )


# --------------------------------------------------------------------------------------------
# properties


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_output_on_simplex(fn, ref, name, dtype):
    z = _scores(200, 9, seed=1, scale=3.0, dtype=dtype)
    mask = _random_mask(200, 9, seed=2, dead_rows=5)
    for m in (None, mask):
        p = fn(z, mask=m)
        assert p.shape == z.shape and p.dtype == dtype
        assert (p >= 0).all() and (p <= 1).all()
        alive = torch.ones(200, dtype=torch.bool) if m is None else m.any(-1)
        sums = p.sum(-1)
        tol = 1e-12 if dtype == F64 else 1e-5
        assert ((sums[alive] - 1).abs() < tol).all()
        assert (sums[~alive] == 0).all()
        if m is not None:
            assert (p[~m] == 0).all()


def test_support_grows_with_gamma():
    z = _scores(300, 12, seed=4, scale=2.0)
    gammas = torch.logspace(-3, 3, 40).tolist()
    prev = None
    for gamma in gammas:
        supp = gamma_sparsemax(z, gamma) > 0
        if prev is not None:
            assert (supp | ~prev).all(), "an entry left the support as gamma grew"
        prev = supp
    assert prev.all()  # gamma = 1e3 is dense for these scores
    top2 = z.topk(2, dim=-1).values
    far = (top2[:, 0] - top2[:, 1]) >= 1e-3
    assert torch.equal((gamma_sparsemax(z, 1e-3) > 0).sum(-1) == 1, far)


def test_one_hot_iff_gamma_at_most_gap():
    z = _scores(200, 6, seed=6, scale=2.0)
    top2 = z.topk(2, dim=-1).values
    gap = (top2[:, 0] - top2[:, 1]).unsqueeze(-1)
    for factor, one_hot in ((0.5, True), (0.999, True), (1.001, False), (2.0, False)):
        p = gamma_sparsemax(z, gap * factor)
        assert ((p.max(-1).values == 1.0) == one_hot).all(), factor
    # exactly at the gap, with values where every step is exact in binary
    z = torch.tensor([1.0, 0.5, -1.0, 0.25], dtype=F64)
    assert gamma_sparsemax(z, 0.5).tolist() == [1.0, 0.0, 0.0, 0.0]
    assert gamma_sparsemax(z, 0.5 + 1e-9)[1] > 0


def test_entmax15_support_grows_with_temperature():
    """The top k are the 1.5-entmax support of z / t iff sum_{j<=k} (z_(j) - z_(k))^2 < 4 t^2,
    whose left side grows with k: the support grows with t, as for gamma in sparsemax."""
    z = _scores(300, 12, seed=14, scale=2.0)
    prev = None
    for t in torch.logspace(-3, 3, 40).tolist():
        supp = entmax15(z / t) > 0
        if prev is not None:
            assert (supp | ~prev).all(), "an entry left the support as the temperature grew"
        prev = supp
    assert prev.all()
    top2 = z.topk(2, dim=-1).values
    far = (top2[:, 0] - top2[:, 1]) >= 2e-3
    assert torch.equal((entmax15(z / 1e-3) > 0).sum(-1) == 1, far)


def test_entmax15_one_hot_iff_gap_at_least_two():
    z = _scores(200, 6, seed=15, scale=2.0)
    top2 = z.topk(2, dim=-1).values
    gap = (top2[:, 0] - top2[:, 1]).unsqueeze(-1)
    for factor, one_hot in ((0.5, False), (0.999, False), (1.001, True), (3.0, True)):
        # rescale every row so that its gap is 2 * factor
        p = entmax15(z * (2 * factor / gap))
        assert ((p.max(-1).values == 1.0) == one_hot).all(), factor


@pytest.mark.parametrize("k", [2, 7, 31])
def test_large_gamma_affine_regime(k):
    z = _scores(50, k, seed=k, scale=2.0)
    mean = z.mean(-1, keepdim=True)
    # With the full support, p = z/gamma - tau and sum(p) = 1 give p = 1/K + (z - mean z)/gamma,
    # which is the answer exactly when it is positive everywhere: gamma > K (mean - min).
    threshold = k * (mean - z.min(-1, keepdim=True).values)
    expected = 1.0 / k + (z - mean) / (threshold * 1.01)
    assert (expected > 0).all()
    torch.testing.assert_close(gamma_sparsemax(z, threshold * 1.01), expected, atol=1e-12, rtol=0)
    p = gamma_sparsemax(z, 1e6)
    torch.testing.assert_close(p, 1.0 / k + (z - mean) / 1e6, atol=1e-12, rtol=0)
    # just below the threshold the smallest entry has left the support
    below = gamma_sparsemax(z, threshold * 0.99)
    assert (below.min(-1).values == 0).all()


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_translation_invariance(fn, ref, name):
    z = _scores(50, 7, seed=9, scale=2.0)
    mask = _random_mask(50, 7, seed=3)
    p = fn(z, mask=mask)
    for shift in (-100.0, 3.7, 1e3):
        torch.testing.assert_close(fn(z + shift, mask=mask), p, atol=1e-10, rtol=0)
    per_row = _scores(50, 1, seed=10, scale=50.0)
    torch.testing.assert_close(fn(z + per_row, mask=mask), p, atol=1e-10, rtol=0)


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_any_dim_and_leading_shape(fn, ref, name):
    z = torch.randn(2, 5, 3, 4, generator=_gen(12), dtype=F64)
    mask = torch.rand(2, 5, 3, 4, generator=_gen(13)) < 0.8
    for dim in range(-4, 4):
        p = fn(z, dim=dim, mask=mask)
        torch.testing.assert_close(p, ref(z, dim=dim, mask=mask), atol=1e-9, rtol=0)
        moved = fn(z.movedim(dim, -1), mask=mask.movedim(dim, -1)).movedim(-1, dim)
        torch.testing.assert_close(p, moved, atol=1e-12, rtol=0)
    # a 1-d input, a non-contiguous view, a mask that broadcasts
    torch.testing.assert_close(fn(z[0, 0, 0]), ref(z[0, 0, 0]), atol=1e-9, rtol=0)
    zt = z.transpose(1, 3)
    torch.testing.assert_close(fn(zt), ref(zt), atol=1e-9, rtol=0)
    row_mask = torch.tensor([True, False, True, True])
    torch.testing.assert_close(fn(z, mask=row_mask), ref(z, mask=row_mask), atol=1e-9, rtol=0)


def test_empty_inputs():
    for fn in (sparsemax, entmax15, masked_softmax, _with_gamma(0.5)):
        assert fn(torch.empty(0, 5)).shape == (0, 5)
        assert fn(torch.empty(3, 0)).shape == (3, 0)


# --------------------------------------------------------------------------------------------
# gradients


@pytest.mark.parametrize("k", [2, 5, 9])
def test_gradcheck_gamma_sparsemax(k):
    gamma = 0.7
    z = _kink_free(k, seed=1000 * k, margin_fn=lambda r: _tau_margin(r, gamma))
    z.requires_grad_(True)
    torch.autograd.gradcheck(lambda t: gamma_sparsemax(t, gamma), (z,), check_forward_ad=True)
    g = torch.tensor([[0.7], [0.7], [0.7]], dtype=F64, requires_grad=True)
    torch.autograd.gradcheck(lambda t, gg: gamma_sparsemax(t, gg), (z, g), check_forward_ad=True)
    torch.autograd.gradcheck(lambda t: sparsemax(t / gamma), (z,), check_forward_ad=True)


@pytest.mark.parametrize("k", [2, 5, 9])
def test_gradcheck_entmax15(k):
    z = _kink_free(k, seed=2000 * k, margin_fn=_entmax_margin).requires_grad_(True)
    torch.autograd.gradcheck(entmax15, (z,), check_forward_ad=True)


def test_gradcheck_masked_softmax():
    z = _scores(3, 6, seed=4).requires_grad_(True)
    mask = _random_mask(3, 6, seed=4, dead_rows=1)
    torch.autograd.gradcheck(lambda t: masked_softmax(t, mask=mask), (z,), check_forward_ad=True)


def test_gradcheck_masked_and_other_dim():
    z = _kink_free(6, seed=77, margin_fn=_tau_margin, rows=4).T.contiguous().requires_grad_(True)
    mask = torch.ones(6, 4, dtype=torch.bool)
    mask[1, 0] = mask[4, 2] = False
    torch.autograd.gradcheck(lambda t: sparsemax(t, dim=0, mask=mask), (z,))
    z = _kink_free(6, seed=78, margin_fn=_entmax_margin, rows=4).T.contiguous().requires_grad_(True)
    torch.autograd.gradcheck(lambda t: entmax15(t, dim=0, mask=mask), (z,))


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_jacobian_symmetric_and_closed_form(fn, ref, name):
    z = _scores(1, 8, seed=21, scale=1.5)[0]
    jac = torch.autograd.functional.jacobian(fn, z)
    torch.testing.assert_close(jac, jac.T, atol=1e-12, rtol=0)
    torch.testing.assert_close(jac.sum(0), torch.zeros(8, dtype=F64), atol=1e-12, rtol=0)
    p = fn(z)
    if name == "entmax15":
        r = p.sqrt()
        expected = torch.diag(r) - torch.outer(r, r) / r.sum()
    elif name == "masked_softmax":
        expected = torch.diag(p) - torch.outer(p, p)
    else:
        gamma = 0.3 if "0.3" in name else 1.0
        s = (p > 0).to(F64)
        expected = (torch.diag(s) - torch.outer(s, s) / s.sum()) / gamma
    torch.testing.assert_close(jac, expected, atol=1e-12, rtol=0)
    torch.testing.assert_close(jacfwd(fn)(z), jac, atol=1e-12, rtol=0)
    torch.testing.assert_close(jacrev(fn)(z), jac, atol=1e-12, rtol=0)


def test_gamma_gradient_by_finite_differences():
    z = _scores(30, 7, seed=31, scale=2.0)
    w = _scores(30, 7, seed=32)

    def loss(gamma):
        return (gamma_sparsemax(z, gamma) * w).sum()

    for g0 in (0.05, 0.5, 1.0, 4.0, 50.0):
        gamma = torch.tensor(g0, dtype=F64, requires_grad=True)
        (auto,) = torch.autograd.grad(loss(gamma), gamma)
        h = 1e-6 * g0
        with torch.no_grad():
            fd = loss(torch.tensor(g0 + h, dtype=F64)) - loss(torch.tensor(g0 - h, dtype=F64))
            fd = fd / (2 * h)
        assert abs(float(auto) - float(fd)) < 1e-6 * max(1.0, abs(float(fd))), (g0, auto, fd)
        if g0 >= 0.5:  # at 0.05 every row is one-hot and the derivative is truly 0
            assert float(auto) != 0.0

    # per-row gamma, masked entries and -inf scores included
    gammas = torch.rand(30, 1, generator=_gen(33), dtype=F64) + 0.2
    mask = _random_mask(30, 7, seed=34)
    zi = z.clone()
    zi[5, 3] = NEG_INF

    def rows_loss(g):
        return (gamma_sparsemax(zi, g, mask=mask) * w).sum()

    g = gammas.clone().requires_grad_(True)
    (auto,) = torch.autograd.grad(rows_loss(g), g)
    assert torch.isfinite(auto).all()
    fd = torch.zeros_like(gammas)
    for i in range(30):
        e = torch.zeros_like(gammas)
        e[i] = 1e-7
        fd[i] = (rows_loss(gammas + e) - rows_loss(gammas - e)) / 2e-7
    torch.testing.assert_close(auto, fd, atol=1e-6, rtol=1e-5)
    assert (auto[:2] == 0).all()  # the fully masked rows


def test_gamma_tensor_shapes():
    z = torch.randn(3, 4, 5, 6, generator=_gen(40), dtype=F64)
    per_head = torch.tensor([0.1, 1.0, 3.0, 10.0], dtype=F64).view(4, 1, 1)
    p = gamma_sparsemax(z, per_head)
    for h in range(4):
        torch.testing.assert_close(p[:, h], gamma_sparsemax(z[:, h], float(per_head[h])))
    per_row = torch.rand(3, 4, 5, 1, generator=_gen(41), dtype=F64) + 0.1
    torch.testing.assert_close(
        p := gamma_sparsemax(z, per_row), ref_gamma_sparsemax(z, per_row), atol=1e-9, rtol=0
    )
    assert p.shape == z.shape
    scalar = torch.tensor(0.25, dtype=F64)
    torch.testing.assert_close(gamma_sparsemax(z, scalar), gamma_sparsemax(z, 0.25))
    # gamma along another dim
    torch.testing.assert_close(
        gamma_sparsemax(z, per_head.view(1, 4, 1, 1), dim=2),
        ref_gamma_sparsemax(z, per_head.view(1, 4, 1, 1), dim=2),
        atol=1e-9,
        rtol=0,
    )


# --------------------------------------------------------------------------------------------
# masks, -inf and all-masked rows


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_masked_entries_zero_with_zero_grad(fn, ref, name):
    z = _scores(20, 7, seed=50, scale=2.0).requires_grad_(True)
    mask = _random_mask(20, 7, seed=51, dead_rows=3)
    w = _scores(20, 7, seed=52)
    p = fn(z, mask=mask)
    (dz,) = torch.autograd.grad((p * w).sum(), z)
    assert (p[~mask] == 0).all()
    assert (dz[~mask] == 0).all()
    assert torch.isfinite(dz).all()
    assert (p[:3] == 0).all() and (dz[:3] == 0).all()
    # masked NaN / +inf scores are ignored, not errors
    zb = z.detach().clone()
    zb[~mask] = float("nan")
    zb[0, 0] = float("inf")
    torch.testing.assert_close(fn(zb, mask=mask), p.detach())


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_all_masked_rows_zero_with_zero_grad(fn, ref, name):
    for dtype in (F64, torch.float32, torch.bfloat16, torch.float16):
        z = torch.randn(4, 5, generator=_gen(60)).to(dtype).requires_grad_(True)
        mask = torch.zeros(4, 5, dtype=torch.bool)
        p = fn(z, mask=mask)
        (dz,) = torch.autograd.grad(p.sum() + (p * 3).pow(2).sum(), z)
        assert torch.equal(p, torch.zeros_like(p)) and torch.equal(dz, torch.zeros_like(dz))
        zinf = torch.full((4, 5), NEG_INF, dtype=dtype, requires_grad=True)
        p = fn(zinf)
        (dz,) = torch.autograd.grad((p * 2).sum(), zinf)
        assert torch.equal(p, torch.zeros_like(p)) and torch.equal(dz, torch.zeros_like(dz))


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_neg_inf_behaves_like_mask(fn, ref, name):
    z = _scores(20, 7, seed=70, scale=2.0)
    mask = _random_mask(20, 7, seed=71)
    zinf = z.masked_fill(~mask, NEG_INF).requires_grad_(True)
    zm = z.clone().requires_grad_(True)
    w = _scores(20, 7, seed=72)
    p1, p2 = fn(zinf), fn(zm, mask=mask)
    torch.testing.assert_close(p1, p2, atol=0, rtol=0)
    (g1,) = torch.autograd.grad((p1 * w).sum(), zinf)
    (g2,) = torch.autograd.grad((p2 * w).sum(), zm)
    torch.testing.assert_close(g1, g2, atol=0, rtol=0)
    assert (g1[~mask] == 0).all()


# --------------------------------------------------------------------------------------------
# torch.vmap / torch.func


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_vmap_equals_loop(fn, ref, name):
    z = torch.randn(5, 3, 7, generator=_gen(80), dtype=F64)
    mask = torch.rand(5, 3, 7, generator=_gen(81)) < 0.7
    mask[0, 0] = False
    loop = torch.stack([fn(z[i], mask=mask[i]) for i in range(5)])
    torch.testing.assert_close(vmap(lambda a, m: fn(a, mask=m))(z, mask), loop, atol=0, rtol=0)
    # batch dimension not first, unbatched mask, nested vmap, dim other than -1
    torch.testing.assert_close(vmap(fn, in_dims=1)(z.transpose(0, 1)), fn(z), atol=0, rtol=0)
    torch.testing.assert_close(vmap(lambda a: fn(a, mask=mask[0]))(z), fn(z, mask=mask[0]))
    torch.testing.assert_close(vmap(vmap(fn))(z), fn(z), atol=0, rtol=0)
    torch.testing.assert_close(vmap(lambda a: fn(a, dim=0))(z), fn(z, dim=1), atol=0, rtol=0)


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_vmap_of_grad_equals_loop(fn, ref, name):
    z = torch.randn(6, 7, generator=_gen(90), dtype=F64)
    w = torch.randn(6, 7, generator=_gen(91), dtype=F64)
    mask = torch.rand(6, 7, generator=_gen(92)) < 0.7
    mask[1] = False

    def loss(a, m, ww):
        return (fn(a, mask=m) * ww).sum()

    batched = vmap(grad(loss))(z, mask, w)
    loop = []
    for i in range(6):
        a = z[i].clone().requires_grad_(True)
        (g,) = torch.autograd.grad(loss(a, mask[i], w[i]), a)
        loop.append(g)
    torch.testing.assert_close(batched, torch.stack(loop), atol=1e-12, rtol=0)
    assert (batched[~mask] == 0).all()
    # grad of a vmapped loss, as a vmapped critic ensemble is trained
    a = z.clone().requires_grad_(True)
    (g,) = torch.autograd.grad((vmap(lambda t, m: fn(t, mask=m))(a, mask) * w).sum(), a)
    torch.testing.assert_close(g, torch.stack(loop), atol=1e-12, rtol=0)


def test_vmap_with_batched_gamma():
    z = torch.randn(5, 3, 7, generator=_gen(100), dtype=F64)
    gammas = torch.rand(5, generator=_gen(101), dtype=F64) + 0.1
    out = vmap(gamma_sparsemax)(z, gammas)
    loop = torch.stack([gamma_sparsemax(z[i], float(gammas[i])) for i in range(5)])
    torch.testing.assert_close(out, loop, atol=1e-14, rtol=0)
    rows = torch.rand(5, 3, 1, generator=_gen(102), dtype=F64) + 0.1
    torch.testing.assert_close(
        vmap(gamma_sparsemax)(z, rows), gamma_sparsemax(z, rows), atol=1e-14, rtol=0
    )
    # only gamma batched: a sweep over temperatures for fixed scores
    sweep = vmap(lambda g: gamma_sparsemax(z[0], g))(gammas)
    for i in range(5):
        torch.testing.assert_close(
            sweep[i], gamma_sparsemax(z[0], float(gammas[i])), atol=0, rtol=0
        )
    # a gamma shared by the batch, and the gradient with respect to a batched gamma
    shared = torch.tensor(0.4, dtype=F64)
    torch.testing.assert_close(
        vmap(lambda a: gamma_sparsemax(a, shared))(z), gamma_sparsemax(z, 0.4), atol=1e-14, rtol=0
    )
    w = torch.randn(3, 7, generator=_gen(103), dtype=F64)
    dg = vmap(grad(lambda a, g: (gamma_sparsemax(a, g) * w).sum(), argnums=1))(z, gammas)
    for i in range(5):
        g = gammas[i].clone().requires_grad_(True)
        (expected,) = torch.autograd.grad((gamma_sparsemax(z[i], g) * w).sum(), g)
        torch.testing.assert_close(dg[i], expected, atol=1e-12, rtol=0)


def test_func_transforms_jvp_jacfwd_gamma():
    z = _kink_free(6, seed=110, margin_fn=lambda r: _tau_margin(r, 0.8), rows=1)[0]
    gamma = torch.tensor(0.8, dtype=F64)
    jf = jacfwd(gamma_sparsemax, argnums=(0, 1))(z, gamma)
    jr = jacrev(gamma_sparsemax, argnums=(0, 1))(z, gamma)
    for a, b in zip(jf, jr):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    h = 1e-6
    fd = (gamma_sparsemax(z, 0.8 + h) - gamma_sparsemax(z, 0.8 - h)) / (2 * h)
    torch.testing.assert_close(jf[1], fd, atol=1e-7, rtol=0)


# --------------------------------------------------------------------------------------------
# errors


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_bad_scores_raise(fn, ref, name):
    z = torch.randn(4, 5, generator=_gen(120))
    for bad, what in ((float("nan"), "NaN"), (float("inf"), r"\+inf")):
        zb = z.clone()
        zb[2, 3] = bad
        with pytest.raises(ValueError, match=f"{what} in an unmasked entry"):
            fn(zb)
        with pytest.raises(ValueError, match=f"{what} in an unmasked entry"):
            vmap(fn)(zb)
        with pytest.raises(ValueError, match=f"{what} in an unmasked entry"):
            fn(zb.to(torch.bfloat16))
        keep = torch.ones(4, 5, dtype=torch.bool)
        keep[2, 3] = False
        assert torch.isfinite(fn(zb, mask=keep)).all()
    with pytest.raises(TypeError, match="bool tensor"):
        fn(z, mask=torch.ones(4, 5))
    with pytest.raises(ValueError, match="does not broadcast"):
        fn(z, mask=torch.ones(3, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="does not broadcast"):
        fn(z, mask=torch.ones(2, 4, 5, dtype=torch.bool))
    with pytest.raises(TypeError, match="floating dtype"):
        fn(torch.ones(3, dtype=torch.long))
    with pytest.raises(TypeError, match="torch.Tensor"):
        fn([1.0, 2.0])
    with pytest.raises(ValueError, match="at least one dimension"):
        fn(torch.tensor(1.0))
    with pytest.raises(IndexError, match="out of range"):
        fn(z, dim=2)


@pytest.mark.parametrize("gamma", [0.0, -1.0, -1e-12])
def test_nonpositive_gamma_raises(gamma):
    z = torch.randn(3, 4)
    with pytest.raises(ValueError, match="gamma must be > 0"):
        gamma_sparsemax(z, gamma)
    with pytest.raises(ValueError, match="gamma must be > 0"):
        gamma_sparsemax(z, torch.tensor([[1.0], [gamma], [2.0]]))
    with pytest.raises(ValueError, match="gamma must be > 0"):
        vmap(gamma_sparsemax)(z, torch.tensor([1.0, gamma, 2.0]))
    with pytest.raises(ValueError, match="gamma must be > 0"):
        make_normalizer("sparsemax", gamma=gamma)


@pytest.mark.parametrize("gamma", [float("nan"), float("inf"), float("-inf")])
def test_nonfinite_gamma_raises(gamma):
    z = torch.randn(3, 4)
    with pytest.raises(ValueError, match="gamma must be finite"):
        gamma_sparsemax(z, gamma)
    with pytest.raises(ValueError, match="gamma must be finite"):
        gamma_sparsemax(z, torch.tensor(gamma))
    with pytest.raises(ValueError, match="gamma must be finite"):
        vmap(gamma_sparsemax)(z, torch.tensor([1.0, gamma, 2.0]))
    with pytest.raises(ValueError, match="gamma must be finite"):
        make_normalizer("sparsemax", gamma=gamma)


def test_bad_gamma_shape_or_type_raises():
    z = torch.randn(3, 4)
    with pytest.raises(ValueError, match="size 1 along dim"):
        gamma_sparsemax(z, torch.ones(3, 4))
    with pytest.raises(ValueError, match="must broadcast"):
        gamma_sparsemax(z, torch.ones(2, 1))
    with pytest.raises(ValueError, match="must broadcast"):
        gamma_sparsemax(z, torch.ones(2, 3, 1))
    with pytest.raises(TypeError, match="gamma must be a float or a tensor"):
        gamma_sparsemax(z, "1.0")
    with pytest.raises(TypeError, match="gamma must be a float or a tensor"):
        gamma_sparsemax(z, True)


# --------------------------------------------------------------------------------------------
# dtypes


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
@pytest.mark.parametrize("dtype,tol", [(torch.bfloat16, 2e-2), (torch.float16, 2e-3)])
def test_low_precision_dtypes(fn, ref, name, dtype, tol):
    z = _scores(64, 7, seed=130, scale=2.0).to(dtype)
    w = _scores(64, 7, seed=131)
    zl = z.clone().requires_grad_(True)
    p = fn(zl)
    assert p.dtype == dtype
    # computed in float32, then rounded once
    assert torch.equal(p, fn(z.float()).to(dtype))
    torch.testing.assert_close(p.double(), ref(z), atol=tol, rtol=0)
    (g,) = torch.autograd.grad((p * w.to(dtype)).sum(), zl)
    assert g.dtype == dtype and torch.isfinite(g).all()
    zd = z.double().requires_grad_(True)
    (gd,) = torch.autograd.grad((fn(zd) * w).sum(), zd)
    torch.testing.assert_close(g.double(), gd, atol=8 * tol, rtol=0)


def test_low_precision_gamma_grad():
    z = _scores(16, 7, seed=140).to(torch.bfloat16)
    gamma = torch.tensor(0.5, requires_grad=True)
    (dg,) = torch.autograd.grad(gamma_sparsemax(z, gamma).pow(2).sum(), gamma)
    assert dg.dtype == torch.float32 and torch.isfinite(dg)
    g64 = torch.tensor(0.5, dtype=F64, requires_grad=True)
    (dg64,) = torch.autograd.grad(gamma_sparsemax(z.double(), g64).pow(2).sum(), g64)
    assert abs(float(dg) - float(dg64)) < 0.05 * abs(float(dg64))


# --------------------------------------------------------------------------------------------
# make_normalizer, softmax, docs


def test_make_normalizer():
    z = _scores(10, 7, seed=150, scale=2.0)
    mask = _random_mask(10, 7, seed=151)
    f = make_normalizer("sparsemax", gamma=0.1)
    torch.testing.assert_close(f(z, mask=mask), gamma_sparsemax(z, 0.1, mask=mask))
    torch.testing.assert_close(make_normalizer("sparsemax")(z), sparsemax(z))
    torch.testing.assert_close(make_normalizer("softmax")(z), torch.softmax(z, -1))
    torch.testing.assert_close(make_normalizer("entmax15")(z, dim=0), entmax15(z, dim=0))
    torch.testing.assert_close(make_normalizer("SparseMax", gamma=2)(z), gamma_sparsemax(z, 2.0))
    learnable = torch.tensor(0.5, requires_grad=True)
    out = make_normalizer("sparsemax", gamma=learnable)(z.float())
    (dg,) = torch.autograd.grad(out.pow(2).sum(), learnable)
    assert dg != 0
    assert "sparsemax" in repr(f) and "0.1" in repr(f)


def test_make_normalizer_errors():
    with pytest.raises(ValueError, match="'softmax', 'sparsemax', 'entmax15'"):
        make_normalizer("sparsmax")
    with pytest.raises(ValueError, match="valid names"):
        make_normalizer(None)
    with pytest.raises(TypeError, match="unexpected keyword argument.*temperature"):
        make_normalizer("sparsemax", temperature=1.0)
    with pytest.raises(TypeError, match="'softmax'.*gamma.*no keyword arguments"):
        make_normalizer("softmax", gamma=0.5)
    with pytest.raises(TypeError, match="'entmax15'"):
        make_normalizer("entmax15", alpha=1.5)
    with pytest.raises(TypeError, match="gamma must be a float"):
        make_normalizer("sparsemax", gamma="0.1")


def test_masked_softmax_matches_torch_softmax():
    z = torch.randn(4, 6, 5, generator=_gen(160))
    for dim in (-1, 0, 1):
        torch.testing.assert_close(masked_softmax(z, dim=dim), torch.softmax(z, dim))
    zg = z.clone().requires_grad_(True)
    zt = z.clone().requires_grad_(True)
    w = torch.randn(4, 6, 5, generator=_gen(161))
    (a,) = torch.autograd.grad((masked_softmax(zg) * w).sum(), zg)
    (b,) = torch.autograd.grad((torch.softmax(zt, -1) * w).sum(), zt)
    torch.testing.assert_close(a, b)


def test_masked_softmax_critic_shape_matches_torch_and_is_row_local():
    # The critic's layout: many short rows, an expanded (stride-0) mask that hides the
    # diagonal and, in a few batch entries, every key of a row.  Large enough that any
    # batch-size-dependent reduction would show up in the row-locality check.
    n = 8
    z = torch.randn(512, 4, n, n, generator=_gen(170)) * 4.0
    allowed = ~torch.eye(n, dtype=torch.bool)
    present = torch.rand(512, 1, 1, n, generator=_gen(171)) < 0.8
    present[:3] = False
    mask = (allowed & present).expand(512, 4, n, n)
    w = torch.randn(512, 4, n, n, generator=_gen(172))
    zg = z.clone().requires_grad_(True)
    p = masked_softmax(zg, mask=mask)
    (dz,) = torch.autograd.grad((p * w).sum(), zg)
    zr = z.to(F64).requires_grad_(True)
    pr = _ref_softmax(zr, -1, mask)
    (dzr,) = torch.autograd.grad((pr * w.to(F64)).sum(), zr)
    torch.testing.assert_close(p, pr.float(), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(dz, dzr.float(), atol=1e-6, rtol=1e-5)
    assert torch.equal(p[~mask], torch.zeros_like(p[~mask]))
    assert torch.equal(dz[~mask], torch.zeros_like(dz[~mask]))
    assert torch.equal(p[:3], torch.zeros_like(p[:3]))
    for rows in (slice(0, 1), slice(5, 12), slice(100, 357)):
        torch.testing.assert_close(
            masked_softmax(z[rows], mask=mask[rows]), p[rows].detach(), atol=0, rtol=0
        )


def test_public_functions_documented():
    # The examples themselves run under `pytest --doctest-modules`.
    for fn in (gamma_sparsemax, sparsemax, entmax15, masked_softmax, make_normalizer):
        doc = fn.__doc__
        assert "Args:" in doc and "Returns:" in doc and ">>>" in doc, fn.__name__
    assert nz.__doc__ and "γ-sparsemax" in nz.__doc__
    registry_api = (register_normalizer, unregister_normalizer, normalizer_spec, normalizer_names)
    for fn in registry_api:
        assert "Returns:" in fn.__doc__ and ">>>" in fn.__doc__, fn.__name__
    assert "Attributes:" in NormalizerSpec.__doc__ and ">>>" in NormalizerSpec.__doc__
    for name in ("NormalizerSpec", *(fn.__name__ for fn in registry_api)):
        assert name in nz.__all__


# --------------------------------------------------------------------------------------------
# the normalizer registry


def _patch_in_every_module(monkeypatch, name: str, value) -> None:
    """Set one of the package's internals (a tuning constant, a probe) in each of its modules
    that reads it: each imports it by name from ``_common``."""
    holders = [
        importlib.import_module(f"{nz.__name__}.{info.name}")
        for info in pkgutil.iter_modules(nz.__path__)
    ]
    holders = [m for m in holders if hasattr(m, name)]
    assert holders, f"no module of {nz.__name__} has {name}"
    for module in holders:
        monkeypatch.setattr(module, name, value)


@pytest.fixture
def registry():
    """Leaves the registry as the test found it, whatever the test registered or removed."""
    saved = dict(nz.registry._REGISTRY)
    yield
    nz.registry._REGISTRY.clear()
    nz.registry._REGISTRY.update(saved)


def _tempered(z, dim=-1, mask=None, temperature=1.0):
    return masked_softmax(z / temperature, dim=dim, mask=mask)


def _check_temperature(params):
    t = params["temperature"]
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not t > 0:
        raise ValueError(f"temperature must be a float > 0, got {t!r}")
    return {**params, "temperature": float(t)}


@pytest.fixture
def toy(registry):
    return register_normalizer(
        "Tempered ",
        _tempered,
        params={"temperature": 1.0},
        check=_check_temperature,
        description="softmax(z / temperature)",
    )


def test_builtin_registry():
    assert normalizer_names()[:3] == ("softmax", "sparsemax", "entmax15")
    expected = {
        "softmax": (masked_softmax, {}),
        "sparsemax": (gamma_sparsemax, {"gamma": 1.0}),
        "entmax15": (entmax15, {}),
    }
    for name, (fn, params) in expected.items():
        spec = normalizer_spec(name)
        assert isinstance(spec, NormalizerSpec)
        assert spec.name == name and spec.fn is fn and dict(spec.params) == params
        assert spec.description
    assert normalizer_spec("softmax").check is None
    assert normalizer_spec("sparsemax").check({"gamma": 2}) == {"gamma": 2.0}
    learnable = torch.tensor(0.5, requires_grad=True)
    assert normalizer_spec("sparsemax").check({"gamma": learnable})["gamma"] is learnable
    with pytest.raises(ValueError, match="gamma must be > 0, got -1.0"):
        normalizer_spec("sparsemax").check({"gamma": -1.0})
    # specs are read-only
    with pytest.raises(dataclasses.FrozenInstanceError):
        normalizer_spec("sparsemax").fn = entmax15
    with pytest.raises(TypeError):
        normalizer_spec("sparsemax").params["gamma"] = 0.1
    assert normalizer_spec("sparsemax").params["gamma"] == 1.0


def test_make_normalizer_reads_the_registry():
    z = _scores(10, 7, seed=180, scale=2.0)
    mask = _random_mask(10, 7, seed=181)
    f = make_normalizer("sparsemax", gamma=0.5)
    assert repr(f) == "make_normalizer('sparsemax', gamma=0.5)"
    assert f.name == "sparsemax" and f.params == {"gamma": 0.5} and f.gamma == 0.5
    assert torch.equal(f(z, mask=mask), gamma_sparsemax(z, 0.5, mask=mask))
    d = make_normalizer("sparsemax")
    assert d.params == {"gamma": 1.0} and d.gamma == 1.0
    assert repr(d) == "make_normalizer('sparsemax', gamma=1.0)"
    assert torch.equal(d(z, dim=0), sparsemax(z, dim=0))
    s = make_normalizer("softmax")
    assert repr(s) == "make_normalizer('softmax')" and s.params == {} and s.gamma is None
    assert torch.equal(s(z, mask=mask), masked_softmax(z, mask=mask))
    assert make_normalizer("entmax15").gamma is None
    tensor_gamma = make_normalizer("sparsemax", gamma=torch.tensor(0.3, dtype=F64))
    assert repr(tensor_gamma) == "make_normalizer('sparsemax', gamma=<tensor>)"
    # each call gets its own params dict
    f.params["gamma"] = 2.0
    assert make_normalizer("sparsemax", gamma=0.5).params == {"gamma": 0.5}


def test_register_toy_normalizer(toy):
    assert toy.name == "tempered" and normalizer_spec("TEMPERED") is toy
    assert normalizer_names() == ("softmax", "sparsemax", "entmax15", "tempered")
    z = _scores(6, 5, seed=190, scale=2.0)
    mask = _random_mask(6, 5, seed=191)
    # with the parameter, normalized by the check ...
    f = make_normalizer("tempered", temperature=2)
    assert f.params == {"temperature": 2.0} and isinstance(f.params["temperature"], float)
    assert f.gamma is None and f.name == "tempered"
    assert repr(f) == "make_normalizer('tempered', temperature=2.0)"
    assert torch.equal(f(z, mask=mask), masked_softmax(z / 2.0, mask=mask))
    # ... and without it: the declared default
    g = make_normalizer("tempered")
    assert g.params == {"temperature": 1.0}
    assert torch.equal(g(z, dim=0), masked_softmax(z, dim=0))


def test_register_unknown_param_and_check_errors(toy):
    with pytest.raises(TypeError, match="'tempered' got unexpected keyword.*gamma.*temperature"):
        make_normalizer("tempered", gamma=0.5)
    with pytest.raises(ValueError, match=r"temperature must be a float > 0, got -1\.0"):
        make_normalizer("tempered", temperature=-1.0)
    with pytest.raises(ValueError, match="temperature must be a float > 0, got 'hot'"):
        make_normalizer("tempered", temperature="hot")


def test_register_duplicate_name(registry, toy):
    with pytest.raises(ValueError, match="'tempered' is already registered.*overwrite=True"):
        register_normalizer("tempered", masked_softmax)
    with pytest.raises(ValueError, match="'softmax' is already registered"):
        register_normalizer("SoftMax", _tempered, params={"temperature": 1.0})
    assert normalizer_spec("tempered") is toy
    # overwrite replaces the spec and keeps its place
    register_normalizer("late", entmax15)
    new = register_normalizer("tempered", entmax15, overwrite=True)
    assert normalizer_spec("tempered") is new and dict(new.params) == {}
    assert normalizer_names() == ("softmax", "sparsemax", "entmax15", "tempered", "late")
    with pytest.raises(TypeError, match="takes no keyword arguments"):
        make_normalizer("tempered", temperature=2.0)


def test_unregister_normalizer(registry, toy):
    assert unregister_normalizer(" Tempered") is toy
    assert "tempered" not in normalizer_names()
    with pytest.raises(ValueError, match="unknown normalizer 'tempered'"):
        make_normalizer("tempered")
    with pytest.raises(ValueError, match="unknown normalizer 'tempered'; valid names: 'softmax'"):
        unregister_normalizer("tempered")
    # a removed spec registers again from its fields
    again = register_normalizer(**vars(toy))
    assert again == toy and normalizer_names()[-1] == "tempered"
    # built-ins can be removed too (a plugin replacing one)
    unregister_normalizer("softmax")
    assert normalizer_names()[:3] == ("sparsemax", "entmax15", "tempered")


def test_normalizer_names_in_registration_order(registry):
    for name in ("zeta", "alpha", "mid"):
        register_normalizer(name, masked_softmax)
    assert normalizer_names() == ("softmax", "sparsemax", "entmax15", "zeta", "alpha", "mid")
    unregister_normalizer("alpha")
    assert normalizer_names()[3:] == ("zeta", "mid")


def test_unknown_normalizer_name_message(toy):
    valid = "valid names: 'softmax', 'sparsemax', 'entmax15', 'tempered'"
    for call in (normalizer_spec, make_normalizer, unregister_normalizer):
        with pytest.raises(ValueError, match=f"unknown normalizer 'sparsmax'; {valid}$"):
            call("sparsmax")
        with pytest.raises(ValueError, match=f"must be a string; {valid}; got 3"):
            call(3)


def test_register_normalizer_validates_its_arguments(registry):
    with pytest.raises(ValueError, match="must not be empty"):
        register_normalizer("  ", masked_softmax)
    with pytest.raises(ValueError, match="must be a string"):
        register_normalizer(None, masked_softmax)
    with pytest.raises(TypeError, match="fn must be callable"):
        register_normalizer("bad", "masked_softmax")
    with pytest.raises(TypeError, match="check must be callable"):
        register_normalizer("bad", masked_softmax, check={"gamma": 1.0})
    for reserved in ("dim", "mask", "z", "not an identifier"):
        with pytest.raises(ValueError, match=f"parameter name '{reserved}'"):
            register_normalizer("bad", _tempered, params={reserved: 1})
    # fn must take dim, mask and every declared parameter as keywords
    with pytest.raises(TypeError, match=r"fn must take \(z, dim, mask, gamma\)"):
        register_normalizer("bad", _tempered, params={"gamma": 1.0})
    with pytest.raises(TypeError, match=r"fn must take \(z, dim, mask\)"):
        register_normalizer("bad", lambda z, dim=-1: z)
    # the defaults must pass the check, and the check must return the params
    with pytest.raises(ValueError, match="temperature must be a float > 0, got 0.0"):
        register_normalizer("bad", _tempered, params={"temperature": 0.0}, check=_check_temperature)
    with pytest.raises(TypeError, match="must return the params dict, got NoneType"):
        register_normalizer("bad", _tempered, params={"temperature": 1.0}, check=lambda p: None)
    assert "bad" not in normalizer_names()
    # a **kwargs function takes any declared parameter
    spec = register_normalizer("kw", lambda z, dim=-1, mask=None, **kw: z, params={"a": 1})
    assert dict(spec.params) == {"a": 1}


# --------------------------------------------------------------------------------------------
# long rows (the critic at N = 32: K = 31 or 32): the sort-free long-row algorithms


def ref_sorted_sparsemax(z, gamma=1.0):
    """Sort-based float64 sparsemax of the rows of z / gamma (Martins & Astudillo, 2016)."""
    x = z.to(F64) / torch.as_tensor(gamma, dtype=F64)
    xs = x.sort(-1, descending=True).values
    ks = torch.arange(1, x.shape[-1] + 1, dtype=F64)
    csum = xs.cumsum(-1) - 1.0
    support = (ks * xs > csum).sum(-1, keepdim=True)
    tau = csum.gather(-1, support - 1) / support
    return (x - tau).clamp_min(0.0)


def ref_sorted_entmax15(z):
    """Sort-based float64 1.5-entmax (Peters et al., 2019, Algorithm 2) of the rows of z."""
    x = z.to(F64) / 2
    xs = x.sort(-1, descending=True).values
    ks = torch.arange(1, x.shape[-1] + 1, dtype=F64)
    mean = xs.cumsum(-1) / ks
    mean_sq = (xs * xs).cumsum(-1) / ks
    tau_k = mean - ((1 - ks * (mean_sq - mean * mean)) / ks).clamp_min(0).sqrt()
    support = (tau_k <= xs).sum(-1, keepdim=True)
    tau = tau_k.gather(-1, support - 1)
    return (x - tau).clamp_min(0.0) ** 2


LONG_K = [16, 31, 32, 63, 64, 100]


@pytest.mark.parametrize("k", LONG_K)
@pytest.mark.parametrize("scale", [0.1, 1.0, 4.0, 30.0])
def test_long_rows_match_sort_based_references(k, scale):
    z = _scores(300, k, seed=200 + k, scale=scale)
    for gamma in (1.0, 0.1, 0.01, 3.0):
        torch.testing.assert_close(
            gamma_sparsemax(z, gamma), ref_sorted_sparsemax(z, gamma), atol=1e-12, rtol=0
        )
        p32 = gamma_sparsemax(z.float(), gamma)
        ref32 = ref_sorted_sparsemax(z.float(), gamma)
        torch.testing.assert_close(p32.double(), ref32, atol=2e-6, rtol=0)
    torch.testing.assert_close(entmax15(z), ref_sorted_entmax15(z), atol=1e-12, rtol=0)
    torch.testing.assert_close(
        entmax15(z.float()).double(), ref_sorted_entmax15(z.float()), atol=2e-6, rtol=0
    )
    torch.testing.assert_close(masked_softmax(z), torch.softmax(z, -1), atol=1e-15, rtol=0)


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
@pytest.mark.parametrize("k", [31, 64])
def test_long_rows_masked_match_reference(fn, ref, name, k):
    z = _scores(200, k, seed=210 + k, scale=2.0)
    mask = _random_mask(200, k, seed=211 + k, dead_rows=4)
    mask[10:20] = False
    mask[10:20, 3] = True  # rows with a single attendable entry
    p = fn(z, mask=mask)
    torch.testing.assert_close(p, ref(z, mask=mask), atol=1e-9, rtol=0)
    assert (p[~mask] == 0).all() and (p[:4] == 0).all()
    assert (p[10:20, 3] == 1).all()
    torch.testing.assert_close(
        fn(z.float(), mask=mask).double(), ref(z, mask=mask), atol=2e-5, rtol=0
    )


def test_long_rows_one_hot_exactly():
    # one entry far above the rest: exactly (1, 0, ..., 0), as on short rows
    z = _scores(100, 31, seed=220)
    z[:, 5] += 50.0
    for fn in (sparsemax, entmax15, _with_gamma(0.1)):
        p = fn(z)
        assert (p[:, 5] == 1.0).all() and (p.sum(-1) == 1.0).all()
        assert (fn(z.float())[:, 5] == 1.0).all()
    # exactly at the gap, with values where every step is exact in binary
    z = torch.full((1, 40), -3.0, dtype=F64)
    z[0, :2] = torch.tensor([1.0, 0.5], dtype=F64)
    assert gamma_sparsemax(z, 0.5)[0, :2].tolist() == [1.0, 0.0]
    assert gamma_sparsemax(z, 0.5 + 1e-9)[0, 1] > 0


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_long_rows_are_row_local(fn, ref, name):
    """A row's output (and gradient) must not depend on the other rows of the batch: vmap
    equals a loop and every slice of a batch equals the batch's rows, bit for bit, however
    the rows fall into the long-row paths' chunks."""
    z = torch.randn(1031, 31, generator=_gen(230)) * 2.0
    mask = torch.rand(1031, 31, generator=_gen(231)) < 0.85
    mask[:3] = False
    full = fn(z, mask=mask)
    for a, b in ((0, 1), (0, 3), (5, 12), (100, 357), (1, 1030), (7, 1031)):
        assert torch.equal(fn(z[a:b], mask=mask[a:b]), full[a:b]), (a, b)
    zb = z.view(1, 1031, 31).expand(3, 1031, 31)
    assert torch.equal(vmap(lambda t: fn(t, mask=mask))(zb)[1], full)
    loop = torch.stack([fn(z[i : i + 1], mask=mask[i : i + 1])[0] for i in range(0, 1031, 97)])
    assert torch.equal(loop, full[::97])
    w = torch.randn(1031, 31, generator=_gen(232))

    def grad_of(t, m, ww):
        t = t.clone().requires_grad_(True)
        (g,) = torch.autograd.grad((fn(t, mask=m) * ww).sum(), t)
        return g

    g_full = grad_of(z, mask, w)
    torch.testing.assert_close(grad_of(z[5:12], mask[5:12], w[5:12]), g_full[5:12])


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_long_rows_small_chunks(fn, ref, name, monkeypatch):
    """Many chunks, rows left open across them and the sort fallback of 1.5-entmax give the
    same results as the defaults, bit for bit."""
    z = _scores(500, 31, seed=240, scale=1.5)
    mask = _random_mask(500, 31, seed=241, dead_rows=3)
    expected = fn(z, mask=mask)
    _patch_in_every_module(monkeypatch, "_CHUNK", 31 * 7)
    assert torch.equal(fn(z, mask=mask), expected)
    torch.testing.assert_close(expected, ref(z, mask=mask), atol=1e-9, rtol=0)
    _patch_in_every_module(monkeypatch, "_ENTMAX_MAX_EVALS", 2)  # most rows finish by sorting
    torch.testing.assert_close(fn(z, mask=mask), expected, atol=1e-12, rtol=0)


@pytest.mark.parametrize("k", [31, 64])
def test_long_rows_slowly_converging(k):
    z = torch.cat([_staircases(k), -_staircases(k).flip(-1), torch.zeros(1, k, dtype=F64)])
    for gamma in (0.03, 1.0, 30.0):
        torch.testing.assert_close(
            gamma_sparsemax(z, gamma), ref_sorted_sparsemax(z, gamma), atol=1e-12, rtol=0
        )
    torch.testing.assert_close(entmax15(z), ref_sorted_entmax15(z), atol=1e-12, rtol=0)
    torch.testing.assert_close(entmax15(z * 10), ref_sorted_entmax15(z * 10), atol=1e-12, rtol=0)


def _long_kink_free(k, seed, margin_fn, rows=2):
    out = []
    while len(out) < rows:
        seed += 1
        z = _scores(1, k, seed, scale=1.5)
        if margin_fn(z) > 1e-4:
            out.append(z)
    return torch.cat(out)


def test_long_rows_gradcheck():
    k = 31
    z = _long_kink_free(k, 3000, lambda r: _tau_margin(r, 0.7)).requires_grad_(True)
    torch.autograd.gradcheck(lambda t: gamma_sparsemax(t, 0.7), (z,), check_forward_ad=True)
    g = torch.tensor([[0.7], [0.7]], dtype=F64, requires_grad=True)
    torch.autograd.gradcheck(lambda t, gg: gamma_sparsemax(t, gg), (z, g), check_forward_ad=True)
    z = _long_kink_free(k, 4000, _entmax_margin).requires_grad_(True)
    torch.autograd.gradcheck(entmax15, (z,), check_forward_ad=True)
    z = _scores(2, k, seed=5000).requires_grad_(True)
    mask = _random_mask(2, k, seed=5001, dead_rows=1)
    torch.autograd.gradcheck(lambda t: masked_softmax(t, mask=mask), (z,), check_forward_ad=True)


@pytest.mark.parametrize("k", [16, 31, 64])
@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_long_rows_backward_closed_form(k, dtype):
    """The long-row backward (fused kernels fed from the forward) against the Jacobians
    written out, with masked entries and all-masked rows."""
    z = _scores(64, k, seed=250 + k, scale=2.0).to(dtype)
    mask = _random_mask(64, k, seed=251 + k, dead_rows=2)
    w = _scores(64, k, seed=252 + k).to(dtype)
    gam = torch.rand(64, 1, generator=_gen(253), dtype=F64).to(dtype) + 0.05
    tol = 1e-12 if dtype == F64 else 2e-5
    for fn, jac, scale in (
        (sparsemax, "sparse", 1.0),
        (_with_gamma(0.1), "sparse", 0.1),
        (_with_gamma(gam), "sparse", gam),
        (entmax15, "entmax", None),
        (masked_softmax, "softmax", None),
    ):
        zz = z.clone().requires_grad_(True)
        p = fn(zz, mask=mask)
        (dz,) = torch.autograd.grad(p, zz, w)
        p = p.detach()
        if jac == "sparse":
            s = (p > 0).to(dtype)
            ws = w * s
            mean = ws.sum(-1, keepdim=True) / s.sum(-1, keepdim=True).clamp_min(1)
            expected = (ws - s * mean) / scale
        elif jac == "entmax":
            r = p.sqrt()
            rw = r * w
            expected = rw - r * rw.sum(-1, keepdim=True) / r.sum(-1, keepdim=True).clamp_min(1)
        else:
            pw = p * w
            expected = pw - p * pw.sum(-1, keepdim=True)
        torch.testing.assert_close(dz, expected, atol=tol, rtol=tol)
        assert (dz[~mask] == 0).all() and (dz[:2] == 0).all()


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_long_rows_neg_inf_grad_and_errors(fn, ref, name):
    z = _scores(30, 31, seed=260, scale=2.0)
    mask = _random_mask(30, 31, seed=261)
    zinf = z.masked_fill(~mask, NEG_INF).requires_grad_(True)
    zm = z.clone().requires_grad_(True)
    w = _scores(30, 31, seed=262)
    p1, p2 = fn(zinf), fn(zm, mask=mask)
    assert torch.equal(p1, p2)
    (g1,) = torch.autograd.grad((p1 * w).sum(), zinf)
    (g2,) = torch.autograd.grad((p2 * w).sum(), zm)
    assert torch.equal(g1, g2) and (g1[~mask] == 0).all()
    # vmap of grad takes the generic backward
    batched = vmap(grad(lambda t: (fn(t) * w[0]).sum()))(z)
    loop = torch.stack([_grad_row(fn, z[i], w[0]) for i in range(30)])
    torch.testing.assert_close(batched, loop, atol=1e-12, rtol=0)
    for col in (0, 15, 30):
        for bad, what in ((float("nan"), "NaN"), (float("inf"), r"\+inf")):
            zb = z.clone()
            zb[7, col] = bad
            with pytest.raises(ValueError, match=f"{what} in an unmasked entry"):
                fn(zb)
            with pytest.raises(ValueError, match=f"{what} in an unmasked entry"):
                vmap(fn)(zb.view(2, 15, 31))
            keep = torch.ones(30, 31, dtype=torch.bool)
            keep[7, col] = False
            assert torch.isfinite(fn(zb, mask=keep)).all()


def _grad_row(fn, row, w):
    t = row.clone().requires_grad_(True)
    (g,) = torch.autograd.grad((fn(t) * w).sum(), t)
    return g


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_long_rows_other_dims_and_dtypes(fn, ref, name):
    z = torch.randn(3, 31, 5, generator=_gen(270), dtype=F64) * 2
    mask = torch.rand(3, 31, 5, generator=_gen(271)) < 0.8
    torch.testing.assert_close(fn(z, dim=1, mask=mask), ref(z, dim=1, mask=mask), atol=1e-9, rtol=0)
    for dtype, tol in ((torch.bfloat16, 2e-2), (torch.float16, 2e-3)):
        zl = z.to(dtype).requires_grad_(True)
        p = fn(zl, dim=1)
        assert p.dtype == dtype
        assert torch.equal(p, fn(z.to(dtype).float(), dim=1).to(dtype))
        torch.testing.assert_close(p.double(), ref(z.to(dtype), dim=1), atol=tol, rtol=0)
        (g,) = torch.autograd.grad(p.float().sum() + (p.float() ** 2).sum(), zl)
        assert g.dtype == dtype and torch.isfinite(g).all()


def test_long_rows_gamma_gradient():
    z = _scores(40, 31, seed=280, scale=2.0)
    w = _scores(40, 31, seed=281)
    gammas = torch.rand(40, 1, generator=_gen(282), dtype=F64) + 0.2
    mask = _random_mask(40, 31, seed=283)

    def loss(g):
        return (gamma_sparsemax(z, g, mask=mask) * w).sum()

    g = gammas.clone().requires_grad_(True)
    (auto,) = torch.autograd.grad(loss(g), g)
    fd = torch.zeros_like(gammas)
    for i in range(40):
        e = torch.zeros_like(gammas)
        e[i] = 1e-7
        fd[i] = (loss(gammas + e) - loss(gammas - e)) / 2e-7
    torch.testing.assert_close(auto, fd, atol=1e-6, rtol=1e-5)
    assert (auto[:2] == 0).all()


# the `entmax` package (Peters et al.) as a second, independent implementation


@pytest.mark.parametrize("k", [7, 31, 32, 64])
@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_agrees_with_entmax_package(k, dtype):
    entmax_pkg = pytest.importorskip("entmax")
    z = _scores(500, k, seed=290 + k, scale=2.0).to(dtype)
    mask = _random_mask(500, k, seed=291 + k, dead_rows=0)
    mask[:, 0] = True  # the package has no answer for a row with nothing attendable
    zi = z.masked_fill(~mask, NEG_INF)
    tol = 1e-12 if dtype == F64 else 1e-6
    torch.testing.assert_close(
        sparsemax(z, mask=mask), entmax_pkg.sparsemax(zi, dim=-1), atol=tol, rtol=0
    )
    if dtype == F64:  # in float32 the package, dividing by gamma before its shift, is ~1e-6 off
        torch.testing.assert_close(
            gamma_sparsemax(z, 0.1, mask=mask),
            entmax_pkg.sparsemax(zi / 0.1, dim=-1),
            atol=tol,
            rtol=0,
        )
    torch.testing.assert_close(
        entmax15(z, mask=mask), entmax_pkg.entmax15(zi, dim=-1), atol=tol, rtol=0
    )


@pytest.mark.parametrize("fn,ref,name", ALL, ids=_ids(ALL))
def test_long_rows_double_backward_and_no_leftovers(fn, ref, name):
    """The backward kept from a long-row forward carries no graph, so a double backward takes
    the path through p (Hessian-vector products by finite differences of the gradient), and
    nothing the forward hands to the backward stays on the output."""
    margin = (
        _entmax_margin
        if name == "entmax15"
        else lambda r: _tau_margin(r, 0.3 if "0.3" in name else 1.0)
    )
    z = _long_kink_free(31, 6000, margin)
    w = _scores(2, 31, seed=6100)
    v = _scores(2, 31, seed=6101)

    def gradient(t, create_graph=False):
        t = t.clone().requires_grad_(True)
        (g,) = torch.autograd.grad((fn(t) * w).sum(), t, create_graph=create_graph)
        return t, g

    t, g = gradient(z, create_graph=True)
    (hv,) = torch.autograd.grad((g * v).sum(), t)
    h = 1e-6
    fd = (gradient(z + h * v)[1] - gradient(z - h * v)[1]) / (2 * h)
    torch.testing.assert_close(hv, fd, atol=1e-6, rtol=1e-6)
    p = fn(z.clone().requires_grad_(True))
    assert not any(key.startswith("_simplex") for key in p.__dict__)
    with torch.no_grad():
        assert not any(key.startswith("_simplex") for key in fn(z.requires_grad_(True)).__dict__)


@pytest.mark.parametrize("k", [7, 31])
def test_masked_softmax_without_host_checks_gives_the_same_weights(monkeypatch, k):
    """Inside a CUDA graph capture the value checks are skipped; the result must not change."""
    gen = torch.Generator().manual_seed(k)
    z = torch.randn(64, k, generator=gen, dtype=torch.float64)
    mask = torch.rand(64, k, generator=gen) > 0.3
    mask[3] = False  # an all-masked row: zeros, with or without the checks
    expected = nz.masked_softmax(z, mask=mask)
    _patch_in_every_module(monkeypatch, "_capturing", lambda: True)
    got = nz.masked_softmax(z, mask=mask)
    assert torch.equal(got, expected)
    assert torch.equal(got[3], torch.zeros(k, dtype=torch.float64))
    assert nz.normalizer_spec("softmax").capturable
    assert not nz.normalizer_spec("sparsemax").capturable

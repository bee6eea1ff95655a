"""Tests of the fused attention chain (torchrl_sparse_attn.fused): every route against the
reference normalizers and MAAC's regularizer, in values and gradients (γ's included), on random
and adversarial rows (ties at the threshold, all-masked rows, huge logits, -inf, NaN); the
fallback without a compiler; the critic on the fused path; the Triton kernels under Triton's
interpreter (a subprocess, TRITON_INTERPRET=1)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from torchrl_sparse_attn.fused import _cpp, attention_chain, normalize_rows, resolve_route
from torchrl_sparse_attn.normalizers import entmax15, gamma_sparsemax, masked_softmax

REPO = Path(__file__).resolve().parents[1]
CPU_ROUTES = ["cpp", "compile"]
NORMS = ["softmax", "sparsemax", "entmax15"]
# float32: |fused - reference| <= 1e-6 times the quantity's scale (max(1, max |reference|):
# the regularizer and γ's gradient are sums of hundreds of terms); float64: 1e-12.
TOL = {torch.float32: 1e-6, torch.float64: 1e-12}

needs_cpp = pytest.mark.skipif(not _cpp.available(), reason="no C++ compiler here")


def route_ok(route):
    if route == "cpp" and not _cpp.available():
        pytest.skip("no C++ compiler here")


def reference(logits, present, normalizer, gamma, head_dim):
    """Independent of the fused code: the library's normalizers on logits / sqrt(d) with the
    mask built here, and the regularizer written out."""
    m, h, n, _ = logits.shape
    allowed = ~torch.eye(n, dtype=torch.bool)[None, None]
    if present is not None:
        allowed = allowed & present[:, None, None, :]
    allowed = allowed.expand(m, h, n, n)
    z = logits / head_dim**0.5
    if normalizer == "softmax":
        w = masked_softmax(z, mask=allowed)
    elif normalizer == "sparsemax":
        g = gamma.view(1, -1, 1, 1) if isinstance(gamma, torch.Tensor) else gamma
        w = gamma_sparsemax(z, gamma=g, mask=allowed)
    else:
        w = entmax15(z, mask=allowed)
    sq = torch.where(allowed, logits * logits, torch.zeros((), dtype=logits.dtype))
    reg = sq.sum(-1) / allowed.sum(-1).clamp_min(1).to(logits.dtype)
    return w, reg


def run(fn, logits, gamma, seed=1):
    """Values and gradients (logits, γ) of ``fn`` under a random cotangent for both outputs."""
    z = logits.clone().requires_grad_(True)
    g = gamma.clone().requires_grad_(True) if isinstance(gamma, torch.Tensor) else gamma
    w, reg = fn(z, g)
    gen = torch.Generator().manual_seed(seed)
    cw = torch.randn(w.shape, generator=gen, dtype=w.dtype)
    cr = torch.randn(reg.shape, generator=gen, dtype=reg.dtype)
    ((w * cw).sum() + (reg * cr).sum()).backward()
    gg = g.grad if isinstance(g, torch.Tensor) else None
    return [w.detach(), reg.detach(), z.grad, gg]


def assert_same(got, want, dtype, what=""):
    for name, a, b in zip(["weights", "reg", "grad logits", "grad gamma"], got, want):
        if b is None:
            assert a is None or not a.any(), (what, name)
            continue
        scale = float(b.abs().max().clamp_min(1.0))
        err = float((a - b).abs().max())
        assert err <= TOL[dtype] * scale, f"{what} {name}: {err:.3g} (scale {scale:.3g})"


def random_case(n, dtype, seed, m=24, h=3):
    gen = torch.Generator().manual_seed(seed)
    logits = 4.0 * torch.randn(m, h, n, n, generator=gen, dtype=dtype)
    present = torch.rand(m, n, generator=gen) > 0.25
    present[0] = False  # an all-masked sample
    present[1] = True
    gamma = torch.tensor([0.05, 0.5, 3.0], dtype=dtype)[:h]
    return logits, present, gamma


# the torch.compile route compiles every new shape and dtype (seconds each): fewer cases
CASES = [
    (r, d, n) for d in (torch.float32, torch.float64) for n in (2, 8, 19, 33) for r in ("cpp",)
]
CASES += [("compile", torch.float32, 8), ("compile", torch.float64, 19)]


@pytest.mark.parametrize("route,dtype,n", CASES)
@pytest.mark.parametrize("normalizer", NORMS)
def test_random_rows_equal_the_reference(route, normalizer, dtype, n):
    route_ok(route)
    logits, present, gamma = random_case(n, dtype, seed=n)
    for pres in (present, None):
        got = run(
            lambda z, g: attention_chain(
                z, pres, normalizer=normalizer, gamma=g, head_dim=16, route=route
            ),
            logits,
            gamma,
        )
        want = run(lambda z, g: reference(z, pres, normalizer, g, 16), logits, gamma)
        assert_same(got, want, dtype, f"{route} {normalizer} n={n}")


@pytest.mark.parametrize("route", CPU_ROUTES)
def test_a_float_gamma_is_a_constant(route):
    route_ok(route)
    logits, present, _ = random_case(8, torch.float64, seed=3)
    got = run(
        lambda z, g: attention_chain(
            z, present, normalizer="sparsemax", gamma=0.3, head_dim=4, route=route
        ),
        logits,
        0.3,
    )
    want = run(lambda z, g: reference(z, present, "sparsemax", 0.3, 4), logits, 0.3)
    assert_same(got, want, torch.float64)


def adversarial_logits(dtype):
    """[1, 1, 4, 4] rows with a tie exactly at γ-sparsemax's threshold, exact ties at the top,
    huge logits and -inf."""
    rows = [
        # query 0 (self masked): u = (z - max) / 1 with sqrt(d) = 1: keys 1 at 0, 2 at -1
        # exactly at the threshold tau = -1 of the support {1}: a tie with tau.
        [0.0, 5.0, 4.0, -30.0],
        # query 1: three equal scores (self masked): uniform for every normalizer.
        [2.0, 0.0, 2.0, 2.0],
        # query 2: huge logits, 1e15 apart.
        [1e15, -1e15, 0.0, 3e15],
        # query 3: a logit far below the others (weight exactly 0 for the sparse ones).
        [1.0, -1e6, 1.5, 0.0],
    ]
    return torch.tensor(rows, dtype=dtype).view(1, 1, 4, 4)


@pytest.mark.parametrize(
    "route,dtype",
    [("cpp", torch.float32), ("cpp", torch.float64), ("compile", torch.float32)],
)
@pytest.mark.parametrize("normalizer", NORMS)
def test_adversarial_rows_equal_the_reference(route, normalizer, dtype):
    route_ok(route)
    logits = adversarial_logits(dtype)
    gamma = torch.ones(1, dtype=dtype)

    def fused(z, g):
        return attention_chain(z, None, normalizer=normalizer, gamma=g, head_dim=1, route=route)

    got = run(fused, logits, gamma)
    want = run(lambda z, g: reference(z, None, normalizer, g, 1), logits, gamma)
    assert_same(got, want, dtype, f"{route} {normalizer}")
    w = got[0][0, 0]
    third = torch.tensor([1 / 3, 0, 1 / 3, 1 / 3], dtype=dtype)
    torch.testing.assert_close(w[1], third, rtol=0, atol=TOL[dtype])  # exact ties at the top
    assert w[3, 1] == 0 and w[2].isfinite().all()
    # -inf logits are not attendable, as in the reference normalizers (weights only: their
    # square makes the regularizer infinite).
    inf_row = logits.clone()
    inf_row[0, 0, 3, 1] = float("-inf")
    w_inf, _ = attention_chain(inf_row, None, normalizer=normalizer, head_dim=1, route=route)
    assert w_inf[0, 0, 3, 1] == 0
    torch.testing.assert_close(w_inf, reference(inf_row, None, normalizer, 1.0, 1)[0])
    if normalizer == "sparsemax":
        # The tie with the threshold: the entry at exactly tau is out of the support, weight 0
        # and no gradient (the subgradient {p > 0} of the reference), documented in fused.chain.
        assert torch.equal(w[0], torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=dtype))
        z = logits.clone().requires_grad_(True)
        w0, _ = attention_chain(z, None, normalizer="sparsemax", gamma=1.0, head_dim=1, route=route)
        (w0[0, 0, 0] * torch.tensor([0.0, 1.0, 3.0, 0.0], dtype=dtype)).sum().backward()
        assert not z.grad[0, 0, 0].any()  # the support {key 1} alone: J g = g - mean = 0


@pytest.mark.parametrize("route", CPU_ROUTES)
@pytest.mark.parametrize("normalizer", NORMS)
def test_all_masked_rows_are_zero_with_zero_gradients(route, normalizer):
    route_ok(route)
    logits = torch.randn(2, 2, 5, 5)
    present = torch.zeros(2, 5, dtype=torch.bool)
    present[1, 2] = True  # sample 1: one agent present, so its own row has nobody either
    w, reg, dz, _ = run(
        lambda z, g: attention_chain(
            z, present, normalizer=normalizer, gamma=g, head_dim=4, route=route
        ),
        logits,
        torch.ones(2),
    )
    for part in (w, reg, dz):
        assert not part[0].any()  # sample 0: nobody present
        assert not part[1, :, 2].any()  # sample 1, agent 2: the only one present
    assert w[1, :, 0, 2].eq(1).all()  # the others attend agent 2


@pytest.mark.parametrize("route", CPU_ROUTES)
@pytest.mark.parametrize("bad,message", [(float("nan"), "NaN"), (float("inf"), r"\+inf")])
def test_bad_scores_raise_as_the_reference(route, bad, message):
    route_ok(route)
    logits = torch.randn(1, 1, 3, 3)
    logits[0, 0, 0, 1] = bad
    with pytest.raises(ValueError, match=message):
        attention_chain(logits, None, normalizer="sparsemax", gamma=1.0, head_dim=4, route=route)
    logits[0, 0, 0, 1] = 0.0
    logits[0, 0, 0, 0] = bad  # the self entry is masked: no error
    attention_chain(logits, None, normalizer="sparsemax", gamma=1.0, head_dim=4, route=route)


@needs_cpp
@pytest.mark.parametrize("normalizer", NORMS)
@pytest.mark.parametrize("k", [3, 7, 31])
def test_normalize_rows_equals_the_reference_normalizer(normalizer, k):
    z = 3 * torch.randn(50, k, generator=torch.Generator().manual_seed(k), dtype=torch.float64)
    gamma = 0.4 if normalizer == "sparsemax" else None
    zz, zr = z.clone().requires_grad_(True), z.clone().requires_grad_(True)
    p = normalize_rows(zz, normalizer, gamma)
    kw = {"gamma": gamma} if gamma else {}
    fn = {"softmax": masked_softmax, "sparsemax": gamma_sparsemax, "entmax15": entmax15}
    q = fn[normalizer](zr, **kw)
    cot = torch.randn(z.shape, dtype=z.dtype, generator=torch.Generator().manual_seed(1))
    p.backward(cot)
    q.backward(cot)
    torch.testing.assert_close(p, q, rtol=0, atol=1e-12)
    torch.testing.assert_close(zz.grad, zr.grad, rtol=0, atol=1e-12)


def test_routes_resolve_to_todays_path_where_they_cannot_run():
    assert resolve_route("off", "cpu", torch.float32, "softmax") == "reference"
    assert resolve_route("auto", "cpu", torch.float32, "my_normalizer") == "reference"
    assert resolve_route("cpp", "cpu", torch.bfloat16, "softmax") == "reference"
    assert resolve_route("compile", "cpu", torch.float32, "entmax15") == "compile"
    if "TRITON_INTERPRET" not in os.environ:
        assert resolve_route("triton", "cpu", torch.float32, "softmax") == "reference"
    want = "cpp" if _cpp.available() else "reference"
    assert resolve_route("auto", "cpu", torch.float64, "sparsemax") == want
    with torch.enable_grad():
        out = torch.vmap(
            lambda x: torch.tensor(resolve_route("auto", "cpu", x.dtype, "softmax") == "reference")
        )(torch.zeros(2))
    assert out.all()  # inside a functorch transform: today's path
    with pytest.raises(ValueError, match="fused='fast' is unknown"):
        resolve_route("fast", "cpu", torch.float32, "softmax")


def _run_python(code: str, env_extra: dict, timeout: int = 240) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", **env_extra}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


CRITIC_CODE = """
    import json, warnings
    import torch
    from tensordict import TensorDict
    from torchrl_sparse_attn.critic import AttentionCriticGroupSpec, SparseAttentionCritic
    from torchrl_sparse_attn.fused import _cpp
    specs = {"a": AttentionCriticGroupSpec(3, 4, 2)}
    td = TensorDict({"a": {"observation": torch.randn(5, 3, 4),
                           "action": torch.randint(2, (5, 3))}}, batch_size=[5])
    out = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for fused in ("off", "auto"):
            torch.manual_seed(0)
            critic = SparseAttentionCritic(specs, normalizer="sparsemax", hidden_dim=8,
                                           n_heads=2, fused=fused)
            out[fused] = critic(td.clone())["a", "action_value"]
        route = critic.module.attention_route("cpu", torch.float32)
    print(json.dumps({"route": route, "available": _cpp.available(),
                      "equal": bool(torch.equal(out["off"], out["auto"])),
                      "warnings": [str(w.message) for w in caught]}))
"""


def test_without_a_compiler_the_critic_keeps_todays_path(tmp_path):
    # A machine without a compiler: the build fails (CXX names no program, in a fresh
    # extension cache), one warning says so, and fused="auto" runs today's path, unchanged.
    res = _run_python(
        CRITIC_CODE,
        {"CXX": str(tmp_path / "no-such-compiler"), "TORCH_EXTENSIONS_DIR": str(tmp_path)},
    )
    assert res.returncode == 0, res.stderr[-2000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got["available"] is False and got["route"] == "reference" and got["equal"]
    assert any("could not be built" in w for w in got["warnings"]), got["warnings"]


def test_the_refusal_switch_also_keeps_todays_path():
    res = _run_python(CRITIC_CODE, {_cpp.DISABLE_ENV: "1"})
    assert res.returncode == 0, res.stderr[-2000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got == {"route": "reference", "available": False, "equal": True, "warnings": []}


TRITON_CODE = """
    import json
    import torch
    from torchrl_sparse_attn.fused import attention_chain
    results = []
    gen = torch.Generator().manual_seed(0)
    for normalizer in ("softmax", "sparsemax", "entmax15"):
        for n, dtype in ((5, torch.float32), (8, torch.float64)):
            logits = 5 * torch.randn(3, 2, n, n, generator=gen, dtype=dtype)
            logits[2, 0, 0, 1] = 1e15  # huge
            logits[2, 1, 1] = torch.tensor([4.0, 0.0, 3.0] + [-30.0] * (n - 3))  # tie at tau
            present = torch.rand(3, n, generator=gen) > 0.2
            present[0] = False  # all masked
            present[2] = True
            gamma = torch.tensor([0.3, 1.0], dtype=dtype)
            outs = {}
            for route in ("reference", "triton"):
                z = logits.clone().requires_grad_(True)
                g = gamma.clone().requires_grad_(True)
                w, reg = attention_chain(z, present, normalizer=normalizer, gamma=g,
                                         head_dim=1, route=route)
                cw = torch.randn(w.shape, generator=torch.Generator().manual_seed(1), dtype=dtype)
                cr = torch.randn(reg.shape, generator=torch.Generator().manual_seed(2),
                                 dtype=dtype)
                ((w * cw).sum() + (reg * cr).sum()).backward()
                outs[route] = [w.detach(), reg.detach(), z.grad, g.grad]
            errs = []
            for a, b in zip(outs["triton"], outs["reference"]):
                if b is None:
                    errs.append(0.0 if a is None or not a.any() else float("inf"))
                else:
                    scale = float(b.abs().max().clamp_min(1.0))
                    errs.append(float((a - b).abs().max()) / scale)
            results.append([normalizer, str(dtype), errs])
    print(json.dumps(results))
"""


def test_triton_kernels_equal_the_reference_under_the_interpreter():
    pytest.importorskip("triton")
    res = _run_python(TRITON_CODE, {"TRITON_INTERPRET": "1"})
    assert res.returncode == 0, res.stderr[-3000:]
    for normalizer, dtype, errs in json.loads(res.stdout.strip().splitlines()[-1]):
        tol = 1e-12 if dtype == "torch.float64" else 1e-6
        assert max(errs) <= tol, (normalizer, dtype, errs)


def test_attn_fused_is_a_typed_validated_config_key():
    from hydra import compose, initialize_config_dir

    from torchrl_sparse_attn.training.config import ConfigError, register_configs, validate_config

    register_configs()
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["experiment=smoke", "attn=sparsemax"])
        assert cfg.attn.fused == "off"  # today's path unless asked for
        bad = compose("config", overrides=["experiment=smoke", "attn.fused=fast"])
        good = compose("config", overrides=["experiment=smoke", "attn.fused=auto"])
    with pytest.raises(ConfigError, match=r"attn.fused='fast' is unknown: expected one of"):
        validate_config(bad)
    validate_config(good)
    assert good.attn.fused == "auto"


@needs_cpp
def test_a_scheduled_gamma_is_written_in_place_and_used():
    from tensordict import TensorDict

    from torchrl_sparse_attn.critic import AttentionCriticGroupSpec, SparseAttentionCritic

    specs = {"a": AttentionCriticGroupSpec(4, 3, 2)}
    gen = torch.Generator().manual_seed(0)
    td = TensorDict(
        {"a": {"observation": torch.randn(6, 4, 3, generator=gen), "action": torch.zeros(6, 4)}},
        batch_size=[6],
    )
    td["a", "action"] = torch.randint(2, (6, 4), generator=gen)
    outs = {}
    for fused in ("off", "cpp"):
        torch.manual_seed(0)
        critic = SparseAttentionCritic(
            specs, normalizer="sparsemax", gamma=1.0, hidden_dim=8, n_heads=2,
            return_attention=True, fused=fused,
        )  # fmt: skip
        critic(td.clone())
        held = critic.module._gamma_t
        critic.set_gamma(0.05)
        outs[fused] = critic(td.clone())["a", "attention"]
        if fused == "cpp":
            assert critic.module._gamma_t is held  # the same tensor, its value rewritten
            assert held.eq(0.05).all()
    torch.testing.assert_close(outs["cpp"], outs["off"], rtol=0, atol=1e-6)
    assert (outs["off"] == 0).sum() > 4 * 6 * 2  # γ = 0.05 made the rows sparse

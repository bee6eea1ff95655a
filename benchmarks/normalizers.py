"""Time the attention normalizers against ``torch.softmax`` at the critic's shapes.

Every normalizer in the registry (``normalizer_names()``, built with ``make_normalizer``; γ at
its default 1 and at 0.1 and 0.01) is timed on rows = 1024 (batch) x 4 (heads) x N (agents),
for N = 8 and N = 32, in two layouts:

* ``rows``: K = N - 1 scores per row (the other agents), nothing masked -- the shape the
  goals below are stated for;
* ``critic``: the critic's own call, ``normalizer(logits, dim=-1, mask=allowed)`` on logits
  ``[1024, 4, N, N]`` with ``allowed`` = not-self (a broadcast bool mask): K = N entries per
  row, one of them masked.  ``torch.softmax`` and the ``entmax`` package, which have no mask
  argument, get the logits with the masked entries set to ``-inf`` (the package handles
  ``-inf`` as long as a row keeps a finite entry, which every row here does).

Forward alone (no autograd graph) and forward + backward (one ``torch.autograd.grad``),
float32, with 1 and 2 intra-op threads by default (``--threads``).  Every configuration is
timed ``--reps`` times, the methods interleaved (in a fresh random order every round) so that
load from other processes and the state one method leaves to the next fall on all of them
alike, and the median is reported with the ratio to ``torch.softmax``.

When the ``entmax`` package (PyPI ``entmax``, Peters et al.; the ``bench`` extra) is
installed, its ``sparsemax`` and ``entmax15`` are timed beside ours on the same inputs
(``entmax_bisect`` with alpha = 1.5 too with ``--bisect``: 20-180x ``torch.softmax`` here,
so it is left out by default), and the largest difference between their outputs and ours is
checked against 1e-6.  ``--baseline-module PATH`` also times another copy of
the normalizers in the same run: the ``torchrl_sparse_attn/normalizers/`` folder of another
revision (``git archive <rev> torchrl_sparse_attn/normalizers | tar -x -C /tmp/base``), or
the single ``normalizers.py`` of revisions before it became a package (``git show``).

Goals, each printed and written with met/missed and the measured ratio:

* N = 32 (``rows`` layout, K = 31), forward + backward over ``torch.softmax``: γ-sparsemax
  (every γ) <= 1.5x, entmax15 <= 3x, masked_softmax <= 1x (forward alone too);
* N = 8: every normalizer no slower than the baseline (the ``--baseline-module`` timed in the
  same run, else the previous results file, possibly from another machine), within 5%;
* ours faster than the package's sparsemax and entmax15 at every shape and layout, and equal
  to them within 1e-6 (the outputs; the gradients' difference is reported beside it).

Missed goals come with the data to see why: the cost of single passes over the batch and a
profile of each long-row method (``--no-profile`` skips it).

From the repository root::

    python -m benchmarks.normalizers            # writes benchmarks/results/normalizers.{json,md}
    python -m benchmarks.normalizers --quick    # fewer repetitions, same outputs
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import os
import platform
import random
import shlex
import statistics
import sys
import time
from pathlib import Path

import torch

from torchrl_sparse_attn.normalizers import (
    make_normalizer,
    normalizer_names,
    normalizer_spec,
)

REPO = Path(__file__).resolve().parent.parent

BATCH, HEADS = 1024, 4
LAYOUTS = ("rows", "critic")
GOAL_N, BASE_N = 32, 8
GOALS = {"sparsemax": 1.5, "entmax15": 3.0, "masked_softmax": 1.0}
AGREE_TOL = 1e-6
BASELINE_SLACK = 1.05  # "no slower" allows this much timing noise

# Values timed for a normalizer parameter besides its default (γ-sparsemax gets sparser).
SWEEPS = {"gamma": (0.1, 0.01)}
SYMBOLS = {"gamma": "γ"}
PKG_SPARSEMAX, PKG_ENTMAX15, PKG_BISECT = (
    "entmax pkg sparsemax",
    "entmax pkg entmax15",
    "entmax pkg entmax_bisect(1.5)",
)
# Ours that each package function is compared with (speed and values).
PKG_PAIRS = {PKG_SPARSEMAX: "sparsemax (γ=1)", PKG_ENTMAX15: "entmax15"}

# What the long-row algorithms are made of, for the goal sections of missed goals (the
# numbers come from the pass table and the profile of the same run).
WHY = {
    "sparsemax": (
        "Sparsemax of a row needs its maximum (folded halves: `amax` over 31 floats is a slow "
        "per-row loop), the shift `(z - max) / gamma + 1` clamped at 0 (written into the "
        "output), the support indicator and its counts: about 8 passes over the batch before "
        "any Michelot step, where `torch.softmax` makes one fused read and write.  Rows with "
        "one entry above `max - gamma` are then done (most rows for gamma <= 0.1); the others "
        "take steps of ~5 passes each on the rows still moving (at gamma = 1 on unit normals "
        "91% of the rows take a first step, 73% a second, 33% a third).  The backward is the "
        "fused softmax-backward kernel plus one scaling pass.  So the forward alone costs "
        "about twice `torch.softmax` even when no step is needed; a sort or a partial sort "
        "(`torch.sort`, `torch.topk` in the pass table) costs more than all the steps.  What "
        "1.5x needs is a fused row kernel (one read per step), which eager PyTorch on CPU "
        "does not offer for these operations."
    ),
    "entmax15": (
        "Each point of the 1.5-entmax search needs the support size, sum and sum of squares of "
        "`max(r0 - d, 0)`: subtract, clamp, indicator, count, sum and norm, 6 passes over the "
        "rows.  After the first pass (maximum, shift, the same statistics) two Newton steps "
        "and one closed form certify ~97% of unit-normal rows of 31 (the rest continue "
        "gathered): about 25 passes forward, each a sizeable fraction of `torch.softmax` "
        "(pass table), against the one read and one write of the fused softmax kernel.  The "
        "sort-based algorithm it replaces costs more than the whole search in `torch.sort` "
        "alone."
    ),
    "masked_softmax": (
        "On long rows it is `torch.softmax` itself, the same backward kernel, plus one sum "
        "over the output: the check that finds NaN, +inf and all-masked rows (which "
        "`torch.softmax` turns into rows of NaN), `aten::sum` in the profile below, about a "
        "tenth of `torch.softmax`; the autograd.Function adds ~50 us per call.  Validating "
        "the scores needs one read of the output or of the input, and no fused kernel "
        "returns the row maxima.  (In the critic's own call, masked logits, it is faster "
        "than `torch.softmax` on the logits with `masked_fill`: see the `critic` rows.)"
    ),
    "baseline": (
        "At N = 8 softmax and sparsemax run the unchanged short-row code (K < 16), so a "
        "difference there is timing noise (another process shares the machine)."
    ),
}


def _param_sets(spec):
    """The defaults, then each swept parameter at each of its SWEEPS values."""
    defaults = dict(spec.params)
    yield defaults
    for key in defaults:
        for value in SWEEPS.get(key, ()):
            yield {**defaults, key: value}


def _label(spec, params) -> str:
    """``masked_softmax``, ``sparsemax (γ=1)``, ``γ-sparsemax (γ=0.1)``, ``entmax15``, ..."""
    if not params:
        return getattr(spec.fn, "__name__", spec.name)
    # A parameter away from its default names the variant, as in "γ-sparsemax".
    prefix = "".join(f"{SYMBOLS.get(k, k)}-" for k, v in params.items() if v != spec.params[k])
    shown = ", ".join(f"{SYMBOLS.get(k, k)}={_fmt(v)}" for k, v in params.items())
    return f"{prefix}{spec.name} ({shown})"


def _fmt(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _registry_methods(module, prefix=""):
    """``label -> f(z, mask)`` for every normalizer registered in ``module``."""
    out = {}
    for name in module.normalizer_names():
        spec = module.normalizer_spec(name)
        for params in _param_sets(spec):
            fn = module.make_normalizer(name, **params)
            out[prefix + _label(spec, params)] = lambda z, m, fn=fn: fn(z, dim=-1, mask=m)
    return out


def _neg_inf(z, mask):
    return z if mask is None else z.masked_fill(~mask, float("-inf"))


def _methods(args):
    """All timed methods as ``label -> f(z, mask)``, and the package version (or ``None``)."""

    class _Ours:  # the registry of this checkout, through the critic's entry point
        normalizer_names = staticmethod(normalizer_names)
        normalizer_spec = staticmethod(normalizer_spec)
        make_normalizer = staticmethod(make_normalizer)

    methods = {"torch.softmax": lambda z, m: torch.softmax(_neg_inf(z, m), -1)}
    methods.update(_registry_methods(_Ours))
    if args.baseline_module is not None:
        methods.update(_registry_methods(_load_baseline(args.baseline_module), prefix="baseline "))
    try:
        import entmax as entmax_pkg  # the `bench` extra
    except ImportError:
        return methods, None
    methods[PKG_SPARSEMAX] = lambda z, m: entmax_pkg.sparsemax(_neg_inf(z, m), dim=-1)
    methods[PKG_ENTMAX15] = lambda z, m: entmax_pkg.entmax15(_neg_inf(z, m), dim=-1)
    if args.bisect:
        methods[PKG_BISECT] = lambda z, m: entmax_pkg.entmax_bisect(_neg_inf(z, m), 1.5, -1)
    return methods, getattr(entmax_pkg, "__version__", "unknown")


def _inputs(layout: str, n_agents: int, seed: int):
    """Logits, mask and upstream gradient of one layout (see the module docstring)."""
    gen = torch.Generator().manual_seed(seed)
    # Attention logits q.k/sqrt(d) of a freshly initialised critic are O(1); unit normals.
    if layout == "rows":
        shape, mask = (BATCH * HEADS * n_agents, n_agents - 1), None
    else:
        shape = (BATCH, HEADS, n_agents, n_agents)
        mask = ~torch.eye(n_agents, dtype=torch.bool).expand(shape)
    return torch.randn(shape, generator=gen), mask, torch.randn(shape, generator=gen)


def _time_once(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _bench_shape(methods, layout, n_agents, reps, warmup, seed):
    z, mask, upstream = _inputs(layout, n_agents, seed)
    zg = z.clone().requires_grad_(True)

    def forward(fn):
        def run():
            with torch.no_grad():
                fn(z, mask)

        return run

    def forward_backward(fn):
        def run():
            torch.autograd.grad(fn(zg, mask), zg, upstream)

        return run

    jobs = {}
    for name, fn in methods.items():
        jobs[(name, "fwd")] = forward(fn)
        jobs[(name, "fwd+bwd")] = forward_backward(fn)
    for job in jobs.values():
        for _ in range(warmup):
            job()
    samples = {key: [] for key in jobs}
    order = list(jobs)
    rng = random.Random(seed)
    for _ in range(reps):
        # A fresh order every round: what runs just before a method (a cache or allocator
        # state) shifts its time by up to ~10%, and the shuffle spreads that over all.
        rng.shuffle(order)
        for key in order:
            samples[key].append(_time_once(jobs[key]))
    rows, k = z.numel() // z.shape[-1], z.shape[-1]
    return {key: statistics.median(ts) for key, ts in samples.items()}, rows, k


def _agreement(methods, layout, n_agents, seed):
    """Largest |ours - package| per package function on this layout's inputs, forward and
    gradient, and whether the package's output is finite with zeros at the masked entries."""
    z, mask, upstream = _inputs(layout, n_agents, seed)
    out = []
    for pkg, ours in PKG_PAIRS.items():
        if pkg not in methods:
            continue
        grads = []
        for name in (ours, pkg):
            zg = z.clone().requires_grad_(True)
            p = methods[name](zg, mask)
            (g,) = torch.autograd.grad(p, zg, upstream)
            grads.append((p.detach(), g))
        (p_ours, g_ours), (p_pkg, g_pkg) = grads
        clean = bool(torch.isfinite(p_pkg).all()) and (
            mask is None or bool((p_pkg[~mask] == 0).all())
        )
        out.append(
            {
                "layout": layout,
                "N": n_agents,
                "ours": ours,
                "package": pkg,
                "max_abs_diff": float((p_ours - p_pkg).abs().max()),
                "max_abs_diff_grad": float((g_ours - g_pkg).abs().max()),
                "package_handles_neg_inf": clean,
            }
        )
    return out


def _primitives(reps: int):
    """Median time of single passes over the goal's batch (131072 x 31 float32), the unit the
    long-row algorithms are built from, beside torch.softmax."""
    from torchrl_sparse_attn.normalizers import _common as nz

    rows, k = BATCH * HEADS * GOAL_N, GOAL_N - 1
    gen = torch.Generator().manual_seed(1)
    z = torch.randn(rows, k, generator=gen)
    r = torch.relu(z - 1.0)
    m = z.amax(-1, keepdim=True)
    buf = torch.empty_like(z)
    ones = torch.ones(k)
    g = torch.randn(rows, k, generator=gen)
    p = torch.softmax(z, -1)
    jobs = {
        "torch.softmax forward": lambda: torch.softmax(z, -1),
        "softmax backward kernel (_softmax_backward_data)": lambda: torch._softmax_backward_data(
            g, p, -1, torch.float32
        ),
        "row maximum: amax(-1)": lambda: z.amax(-1, keepdim=True),
        "row maximum: folded halves (_fold_max)": lambda: nz._fold_max(z),
        "z - max, per-row broadcast (into a buffer)": lambda: torch.sub(z, m, out=buf),
        "in-place scalar op (r.add_(1.0))": lambda: buf.add_(1.0),
        "support indicator ceil(r) (into a buffer)": lambda: torch.ceil(r, out=buf),
        "row sums: sum(-1)": lambda: r.sum(-1, keepdim=True),
        "row counts: mv(indicator, ones)": lambda: torch.mv(r, ones),
        "row sums of squares: vector_norm(-1)": lambda: torch.linalg.vector_norm(r, dim=-1),
        "torch.sort(-1)": lambda: torch.sort(z, -1, descending=True),
        "torch.topk(8, -1)": lambda: torch.topk(z, 8, -1),
    }
    for job in jobs.values():
        job()
    samples = {key: [] for key in jobs}
    for _ in range(reps):
        for key, job in jobs.items():
            samples[key].append(_time_once(job))
    return {key: statistics.median(ts) * 1e3 for key, ts in samples.items()}


def _profile(methods, names):
    """Top operators (self CPU time) of one forward + backward of each of ``names`` at the
    goal's shape, from torch.profiler."""
    from torch.profiler import profile

    z, mask, upstream = _inputs("rows", GOAL_N, 0)
    out = {}
    for name in names:
        zg = z.clone().requires_grad_(True)
        for _ in range(2):
            torch.autograd.grad(methods[name](zg, mask), zg, upstream)
        with profile() as prof:
            torch.autograd.grad(methods[name](zg, mask), zg, upstream)
        events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
        total = sum(e.self_cpu_time_total for e in prof.key_averages()) / 1e3
        events.sort(key=lambda e: -e.self_cpu_time_total)
        out[name] = {
            "total_ms": total,
            "ops": [
                {"op": e.key, "calls": e.count, "self_ms": e.self_cpu_time_total / 1e3}
                for e in events[:8]
            ],
        }
    return out


def _machine() -> dict:
    from torchrl_sparse_attn.hardware import cpu_flags, cpu_model

    cpu = cpu_model()
    bf16 = sorted(cpu_flags() & {"amx_bf16", "avx512_bf16"})
    return {
        "cpu": cpu,
        "bf16_matmul_native": bool(bf16),
        "bf16_flags": bf16,
        "logical_cpus": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_parallel": torch.__config__.parallel_info().splitlines()[0:3],
    }


def _ratio(result, layout, threads, n, method, mode):
    for row in result["rows"]:
        if (row["layout"], row["threads"], row["N"], row["method"]) == (layout, threads, n, method):
            return row["fwd_ratio" if mode == "fwd" else "fwd_bwd_ratio"]
    return None


def _goals(result, baseline_rows, baseline_source):
    """The goal checks (see the module docstring), one dict each."""
    goals = []
    methods = sorted({row["method"] for row in result["rows"]}, key=str)
    for threads in sorted({row["threads"] for row in result["rows"]}):
        for method in methods:
            for key, limit in GOALS.items():
                if key not in method or "pkg" in method or method.startswith("baseline"):
                    continue
                modes = ("fwd+bwd", "fwd") if key == "masked_softmax" else ("fwd+bwd",)
                for mode in modes:
                    ratio = _ratio(result, "rows", threads, GOAL_N, method, mode)
                    if ratio is None:
                        continue
                    goals.append(
                        {
                            "goal": f"N={GOAL_N} {mode} <= {limit:g}x torch.softmax",
                            "threads": threads,
                            "method": method,
                            "ratio": ratio,
                            "limit": limit,
                            "met": ratio <= limit,
                        }
                    )
            if method.startswith(("baseline", "entmax pkg", "torch.softmax")):
                continue
            for layout in LAYOUTS:
                for mode in ("fwd", "fwd+bwd"):
                    ratio = _ratio(result, layout, threads, BASE_N, method, mode)
                    base = None
                    if baseline_source == "same run":
                        base = _ratio(result, layout, threads, BASE_N, "baseline " + method, mode)
                    elif baseline_rows is not None:
                        for row in baseline_rows:
                            same = (row.get("layout", "rows"), row["threads"], row["N"])
                            if same == (layout, threads, BASE_N) and row["method"] == method:
                                base = row["fwd_ratio" if mode == "fwd" else "fwd_bwd_ratio"]
                    if ratio is None or base is None:
                        continue
                    goals.append(
                        {
                            "goal": f"N={BASE_N} {layout} {mode} no slower than the baseline",
                            "threads": threads,
                            "method": method,
                            "ratio": ratio,
                            "limit": base * BASELINE_SLACK,
                            "baseline_ratio": base,
                            "met": ratio <= base * BASELINE_SLACK,
                        }
                    )
        for pkg, ours in PKG_PAIRS.items():
            for layout in LAYOUTS:
                for n in sorted({row["N"] for row in result["rows"]}):
                    for mode in ("fwd", "fwd+bwd"):
                        ratio = _ratio(result, layout, threads, n, ours, mode)
                        theirs = _ratio(result, layout, threads, n, pkg, mode)
                        if ratio is None or theirs is None:
                            continue
                        goals.append(
                            {
                                "goal": f"faster than {pkg}: N={n} {layout} {mode}",
                                "threads": threads,
                                "method": ours,
                                "ratio": ratio,
                                "limit": theirs,
                                "met": ratio < theirs,
                            }
                        )
    for agree in result["agreement"]:
        goals.append(
            {
                "goal": f"equal to {agree['package']} within {AGREE_TOL:g}: "
                f"N={agree['N']} {agree['layout']}",
                "threads": None,
                "method": agree["ours"],
                "ratio": agree["max_abs_diff"],
                "limit": AGREE_TOL,
                "met": agree["max_abs_diff"] <= AGREE_TOL,
            }
        )
    return goals


def _goal_line(goal) -> str:
    verdict = "met" if goal["met"] else "MISSED"
    threads = "" if goal["threads"] is None else f"{goal['threads']} thread(s), "
    if "equal to" in goal["goal"]:
        return f"- {threads}{goal['method']}: max |diff| {goal['ratio']:.2e} -> {verdict}"
    extra = f" (baseline {goal['baseline_ratio']:.2f}x)" if "baseline_ratio" in goal else ""
    return (
        f"- {threads}{goal['method']}: {goal['ratio']:.2f}x, limit {goal['limit']:.2f}x{extra}"
        f" -> {verdict}"
    )


def _why(result, title, missed) -> list:
    """Measured context and the reason for the missed goals of one section."""
    if not missed:
        return []
    if "baseline" in title:
        key = "baseline"
    else:
        key = next((k for k in WHY if k in missed[0]["method"] and k != "baseline"), None)
    if key is None or "faster than" in title or "equal to" in title:
        return []
    out = []
    prims = result.get("primitives") or {}
    soft = prims.get("torch.softmax forward")
    passes = [v for k, v in prims.items() if "softmax" not in k and "sort" not in k]
    if key != "baseline" and soft and passes:
        unit = statistics.median(passes)
        for goal in missed:
            row = next(
                (
                    r
                    for r in result["rows"]
                    if (r["layout"], r["N"], r["method"], r["threads"])
                    == ("rows", GOAL_N, goal["method"], goal["threads"])
                ),
                None,
            )
            if row is None:
                continue
            fb = "fwd+bwd" in title
            key_ms, key_ratio = ("fwd_bwd_ms", "fwd_bwd_ratio") if fb else ("fwd_ms", "fwd_ratio")
            budget = goal["limit"] * row[key_ms] / row[key_ratio]
            what = "forward + backward" if fb else "forward"
            out.append(
                f"- Why ({goal['method']}): the budget is {budget:.1f} ms {what}; "
                f"measured {row['fwd_ms']:.1f} ms forward and {row['fwd_bwd_ms']:.1f} ms "
                f"forward + backward.  A single pass over the batch costs ~{unit:.2f} ms here "
                f"(median of the pass table), {unit / soft:.2f}x a whole `torch.softmax` "
                f"forward, so the budget buys ~{budget / unit:.0f} such passes."
            )
    out += [f"- {WHY[key]}", ""]
    return out


def _markdown(result: dict) -> str:
    m = result["machine"]
    bf16 = (
        f"bf16 matmul native ({', '.join(m['bf16_flags'])})"
        if m["bf16_matmul_native"]
        else "no native bf16 matmul (no amx_bf16 / avx512_bf16 flag)"
    )
    lines = [
        "# Normalizer benchmark",
        "",
        f"Command: `{result['command']}`  ",
        f"Date: {result['date']}  ",
        f"Machine: {m['cpu']}, {bf16}, {m['logical_cpus']} logical CPUs ({m['platform']}), "
        f"torch CPU capability {m['torch_cpu_capability']}, Python {m['python']}, "
        f"torch {m['torch']}  ",
        f"Repetitions: {result['reps']} (median; methods interleaved, shuffled every round), "
        "float32, "
        f"rows = {BATCH} x {HEADS} heads x N agents; layout `rows`: K = N - 1 unmasked, "
        "layout `critic`: logits [1024, 4, N, N], K = N with the self entry masked.  ",
    ]
    before = ", ".join(f"{x:.2f}" for x in result["load_average_before"])
    after = ", ".join(f"{x:.2f}" for x in result["load_average_after"])
    lines.append(f"Load average (1, 5, 15 min) before: {before}; after: {after}.  ")
    if result.get("note"):
        lines.append(f"Note: {result['note']}  ")
    if result["entmax_package"] is None:
        lines.append("The `entmax` package is not installed, so it is not timed.  ")
    else:
        bisect = "" if result.get("bisect") else " (`entmax_bisect` left out: see --bisect)"
        lines.append(f"`entmax` package {result['entmax_package']} timed too{bisect}.  ")
    if result.get("baseline"):
        lines.append(f"Baseline: {result['baseline']}.  ")
    lines += [
        "",
        "Times in milliseconds; ratio = time / `torch.softmax` time in the same run and layout.",
        "",
        "| threads | layout | N | rows x K | method | fwd ms | fwd ratio | fwd+bwd ms "
        "| fwd+bwd ratio |",
        "|---:|---|---:|---|---|---:|---:|---:|---:|",
    ]
    for row in result["rows"]:
        lines.append(
            f"| {row['threads']} | {row['layout']} | {row['N']} | {row['rows']} x {row['K']} | "
            f"{row['method']} | {row['fwd_ms']:.3f} | {row['fwd_ratio']:.2f} | "
            f"{row['fwd_bwd_ms']:.3f} | {row['fwd_bwd_ratio']:.2f} |"
        )
    if result["agreement"]:
        lines += [
            "",
            "## Agreement with the `entmax` package (same inputs, float32)",
            "",
            "| layout | N | ours | package | max abs diff | max abs diff (grad) "
            "| package output finite, 0 where masked |",
            "|---|---:|---|---|---:|---:|---|",
        ]
        for a in result["agreement"]:
            lines.append(
                f"| {a['layout']} | {a['N']} | {a['ours']} | {a['package']} | "
                f"{a['max_abs_diff']:.2e} | {a['max_abs_diff_grad']:.2e} | "
                f"{a['package_handles_neg_inf']} |"
            )
    sections = {}
    for goal in result["goal"]:
        sections.setdefault(goal["goal"], []).append(goal)
    lines += ["", "## Goals", ""]
    for title, goals in sections.items():
        met = sum(g["met"] for g in goals)
        lines += [f"### {title}: {met}/{len(goals)} met", ""]
        lines += [_goal_line(g) for g in goals]
        lines.append("")
        lines += _why(result, title, [g for g in goals if not g["met"]])
    if result.get("primitives"):
        lines += [
            f"## Where the time goes (N = {GOAL_N}, K = {GOAL_N - 1}, "
            f"{result['primitives_threads']} thread)",
            "",
            "Single passes over the batch (median ms), the units the long-row algorithms are "
            "made of:",
            "",
            "| pass | ms | / torch.softmax |",
            "|---|---:|---:|",
        ]
        base = result["primitives"]["torch.softmax forward"]
        for name, ms in result["primitives"].items():
            lines.append(f"| {name} | {ms:.3f} | {ms / base:.2f} |")
    if result.get("profile"):
        lines += ["", "Top operators of one forward + backward (torch.profiler, self CPU ms):", ""]
        for name, prof in result["profile"].items():
            ops = "; ".join(f"{o['op']} x{o['calls']} {o['self_ms']:.2f}" for o in prof["ops"])
            lines.append(f"- {name} (total {prof['total_ms']:.1f} ms): {ops}")
    if result.get("analysis"):
        lines += ["", "## Analysis", "", result["analysis"]]
    return "\n".join(lines) + "\n"


def _load_baseline(path: Path):
    """Another copy of the normalizers: a package folder (``torchrl_sparse_attn/normalizers/``
    as extracted by ``git archive``) or the single ``normalizers.py`` of older revisions."""
    name = "baseline_normalizers"
    if path.is_dir():
        spec = importlib.util.spec_from_file_location(
            name, path / "__init__.py", submodule_search_locations=[str(path)]
        )
    elif path.is_file():
        spec = importlib.util.spec_from_file_location(name, path)
    else:
        raise SystemExit(f"error: --baseline-module {path}: no such file or folder")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses and the package's relative imports look it up there
    spec.loader.exec_module(module)
    return module


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="5 repetitions instead of 25")
    parser.add_argument("--reps", type=int, default=None, help="repetitions per configuration")
    parser.add_argument("--agents", type=int, nargs="+", default=[8, 32], help="values of N")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--layouts", nargs="+", choices=LAYOUTS, default=list(LAYOUTS))
    parser.add_argument("--bisect", action="store_true", help="time entmax_bisect too (slow)")
    parser.add_argument(
        "--baseline-module",
        type=Path,
        default=None,
        help="another normalizers package folder (or normalizers.py) to time in the same run "
        "(the N = 8 goal's baseline)",
    )
    parser.add_argument("--no-profile", action="store_true", help="skip the per-pass timings")
    parser.add_argument(
        "--out",
        type=Path,
        default=REPO / "benchmarks" / "results",
        help="directory for normalizers.json and normalizers.md",
    )
    parser.add_argument("--note", default="", help="free text recorded with the results")
    parser.add_argument(
        "--analysis", default="", help="free text for the results' analysis section"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    reps = args.reps or (5 if args.quick else 25)
    warmup = 2 if args.quick else 5

    previous = args.out / "normalizers.json"
    baseline_rows, baseline_source = None, None
    if args.baseline_module is not None:
        baseline_source = "same run"
    elif previous.exists():
        old = json.loads(previous.read_text())
        baseline_rows = old.get("rows")
        baseline_source = f"previous results ({old.get('date')}, {old['machine']['cpu']})"

    methods, entmax_version = _methods(args)
    if entmax_version is None:
        print("The `entmax` package is not installed, so it is not timed.")
    elif not args.bisect:
        print("entmax_bisect left out (20-180x torch.softmax here); --bisect times it")
    load_before = os.getloadavg()  # other processes on the machine skew every number
    rows_out, agreement = [], []
    header = (
        f"{'thr':>3} {'layout':<6} {'N':>3} {'method':<36} {'fwd ms':>9} {'ratio':>6} "
        f"{'f+b ms':>9} {'ratio':>6}"
    )
    print(header)
    print("-" * len(header))
    for threads in args.threads:
        torch.set_num_threads(threads)
        for layout in args.layouts:
            for n in args.agents:
                medians, rows, k = _bench_shape(methods, layout, n, reps, warmup, args.seed)
                base_f = medians[("torch.softmax", "fwd")]
                base_fb = medians[("torch.softmax", "fwd+bwd")]
                for name in methods:
                    f, fb = medians[(name, "fwd")], medians[(name, "fwd+bwd")]
                    rows_out.append(
                        {
                            "threads": threads,
                            "layout": layout,
                            "N": n,
                            "rows": rows,
                            "K": k,
                            "method": name,
                            "fwd_ms": f * 1e3,
                            "fwd_ratio": f / base_f,
                            "fwd_bwd_ms": fb * 1e3,
                            "fwd_bwd_ratio": fb / base_fb,
                        }
                    )
                    print(
                        f"{threads:>3} {layout:<6} {n:>3} {name:<36} {f * 1e3:>9.3f} "
                        f"{f / base_f:>6.2f} {fb * 1e3:>9.3f} {fb / base_fb:>6.2f}",
                        flush=True,
                    )
    torch.set_num_threads(args.threads[0])
    if entmax_version is not None:
        for layout in args.layouts:
            for n in args.agents:
                agreement += _agreement(methods, layout, n, args.seed)
        for a in agreement:
            print(
                f"agreement N={a['N']} {a['layout']}: {a['ours']} vs {a['package']}: "
                f"max |diff| {a['max_abs_diff']:.2e}, gradient {a['max_abs_diff_grad']:.2e}, "
                f"package finite with zeros where masked: {a['package_handles_neg_inf']}"
            )
    primitives = profile = None
    if not args.no_profile:
        primitives = _primitives(max(5, reps // 2))
        long_rows = [n for n in methods if any(k in n for k in GOALS)]
        profile = _profile(methods, [n for n in long_rows if not n.startswith("baseline")])
        for name, ms in primitives.items():
            print(f"pass: {name}: {ms:.3f} ms")
    load_after = os.getloadavg()

    # The note is commentary, not part of the reproducible command line.
    argv_cmd, skip = [], False
    for arg in sys.argv[1:] if argv is None else argv:
        if skip:
            skip = False
        elif arg in ("--note", "--analysis"):
            skip = True
        elif not arg.startswith(("--note=", "--analysis=")):
            argv_cmd.append(arg)
    result = {
        "command": " ".join(
            shlex.quote(a) for a in ["python", "-m", "benchmarks.normalizers", *argv_cmd]
        ),
        "load_average_before": list(load_before),
        "load_average_after": list(load_after),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": _machine(),
        "reps": reps,
        "quick": args.quick,
        "note": args.note,
        "dtype": "float32",
        "entmax_package": entmax_version,
        "bisect": args.bisect,
        "baseline": (
            f"{args.baseline_module} timed in the same run"
            if args.baseline_module is not None
            else baseline_source
        ),
        "rows": rows_out,
        "agreement": agreement,
        "primitives": primitives,
        "primitives_threads": args.threads[0],
        "profile": profile,
        "analysis": args.analysis,
    }
    result["goal"] = _goals(result, baseline_rows, baseline_source)
    for goal in result["goal"]:
        print(f"goal {goal['goal']}: {_goal_line(goal)[2:]}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "normalizers.json").write_text(json.dumps(result, indent=2) + "\n")
    (args.out / "normalizers.md").write_text(_markdown(result))
    print(f"wrote {args.out / 'normalizers.json'} and {args.out / 'normalizers.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

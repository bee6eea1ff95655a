"""Milliseconds per full MAAC update (critic step, policy step, target update) at batch 1024.

From the repository root::

    OMP_NUM_THREADS=2 .venv/bin/python -m benchmarks.update
    .venv/bin/python -m benchmarks.update --configs rover_tower --threads 1 --profile
    .venv/bin/python -m benchmarks.update --configs rover_tower --threads 1 --profile --by-shape

One update is ``MAACUpdater.update``, the very code ``MAACTrainer`` runs (what MAAC's
``update_critic`` + ``update_policies`` + ``update_all_targets`` do): ``MAACLoss.qvalue_loss``
→ backward → shared-parameter gradients scaled by ``1/N`` → global clip at ``10·N`` → Adam
(weight decay 1e-3); ``MAACLoss.actor_loss`` → backward → each agent's policy gradient clipped
at 0.5 → Adam; ``SoftUpdate(tau=0.001)``.

Achieved GFLOP/s counts the update's matmul FLOPs analytically (every Linear / bmm of the
critic and the policies, attention logits and weighted sums included; forward + backward
counted as 3× the forward for the calls that are differentiated, 1× for the no-grad calls:
target policies and target critic on the next state, the critic in the policy step). The
matmul rate is a large float32 ``torch.mm`` timed in the same process with the same thread
count; the "matmul-bound limit" is FLOPs / that rate.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_sparse_attn.actor import MAACActorGroupSpec, make_maac_actor
from torchrl_sparse_attn.allocator import keep_freed_memory
from torchrl_sparse_attn.critic import AttentionCriticGroupSpec, SparseAttentionCritic
from torchrl_sparse_attn.hardware import (
    PRECISIONS,
    autocast,
    bf16_matmul_native,
    machine_line,
)
from torchrl_sparse_attn.loss import MAACLoss
from torchrl_sparse_attn.normalizers import normalizer_names, normalizer_spec
from torchrl_sparse_attn.updater import MAACUpdater

# name -> {group: (n_agents, obs_dim, n_actions)}
CONFIGS = {
    "rover_tower": {"rover": (4, 13, 5), "tower": (4, 8, 5)},
    "ctc": {"collector": (6, 86, 5), "deposit": (2, 84, 5)},
    "agents32": {"rover": (16, 13, 5), "tower": (16, 8, 5)},
}
# The original MAAC code (shariqiqbal2810/MAAC) on a 2-vCPU Intel Xeon with AMX of this
# project's machine kind, ms per update at batch 1024, the fastest of its measured range:
# {config: {threads: ms}}. Ratios against it hold on that CPU model only.
MAAC_REFERENCE_MS = {"rover_tower": {1: 347.0, 2: 256.0}, "ctc": {1: 368.0, 2: 251.0}}
MAAC_REFERENCE_CPU = "Intel Xeon (AMX, avx512-bf16)"
HIDDEN, HEADS, GAMMA_SPARSE = 128, 4, 0.1
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def update_flops(groups: dict, batch: int, hidden: int = HIDDEN) -> dict:
    """Matmul FLOPs of one update, from the layer shapes (2·m·k·n per matmul)."""
    n_total = sum(n for n, _, _ in groups.values())
    critic = 0
    actor = 0
    for n, d, a in groups.values():
        per_agent = 2 * (d + a) * hidden + 2 * d * hidden  # state-action and state encoders
        per_agent += 2 * (2 * hidden) * hidden + 2 * hidden * a  # Q head
        per_agent += 3 * 2 * hidden * hidden  # query, key, value extractors (all heads)
        per_agent += 2 * 2 * n_total * hidden  # q·k over all N keys, and weights @ values
        critic += n * per_agent
        actor += n * (2 * d * hidden + 2 * hidden * hidden + 2 * hidden * a)
    critic *= batch
    actor *= batch
    # Critic: target (1×) + live with backward (3×) in the critic step, no-grad (1×) in the
    # policy step. Policies: target (1×) in the critic step, live with backward (3×).
    total = 5 * critic + 4 * actor
    return {"critic_forward": critic, "actor_forward": actor, "update": total}


def make_batch(groups: dict, batch: int, gen: torch.Generator, device="cpu") -> TensorDict:
    data = {}
    for g, (n, d, a) in groups.items():
        data[g, "observation"] = torch.randn(batch, n, d, generator=gen)
        data[g, "action"] = torch.randint(a, (batch, n), generator=gen)
        data["next", g, "observation"] = torch.randn(batch, n, d, generator=gen)
        data["next", g, "reward"] = torch.randn(batch, n, 1, generator=gen)
        data["next", g, "terminated"] = torch.zeros(batch, n, 1, dtype=torch.bool)
    return TensorDict(data, batch_size=[batch]).to(device)


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


class Update:
    """The modules of one configuration and the trainer's own :class:`MAACUpdater`, timed.

    A call runs ``MAACUpdater.update`` (what ``MAACTrainer`` runs per update) with its critic,
    policy and target steps wrapped by timers, and returns ``(critic_s, policy_s, target_s,
    total_s, cpu_s)``; ``total_s`` is the whole ``update`` call (moving the batch, the logged
    scalars included).
    """

    def __init__(
        self,
        groups: dict,
        normalizer: str,
        seed: int = 0,
        precision: str = "fp32",
        device: str = "cpu",
        share_params: bool = False,
        fused: str = "off",
    ) -> None:
        torch.manual_seed(seed)
        self.device = device
        # the sparse setting the paper uses, for every normalizer that takes a gamma
        takes_gamma = "gamma" in normalizer_spec(normalizer).params
        self.groups = groups
        self.critic = SparseAttentionCritic(
            {g: AttentionCriticGroupSpec(*s) for g, s in groups.items()},
            normalizer=normalizer,
            gamma=GAMMA_SPARSE if takes_gamma else 1.0,
            hidden_dim=HIDDEN,
            n_heads=HEADS,
            return_attention=True,
            share_params=share_params,
            fused=fused,
            device=device,
        )
        self.actor = make_maac_actor(
            {g: MAACActorGroupSpec(*s) for g, s in groups.items()},
            hidden_dim=HIDDEN,
            share_params=share_params,
        ).to(device)
        self.loss = MAACLoss(self.actor, self.critic)
        self.loss.make_value_estimator(gamma=0.99)
        self.updater = MAACUpdater(self.loss, precision=precision, device=device)
        self._times = [0.0, 0.0, 0.0]
        for slot, name in enumerate(("critic_step", "policy_step", "target_step")):
            setattr(self.updater, name, self._timed(getattr(self.updater, name), slot))

    def _timed(self, fn, slot: int):
        def timed(*args, **kwargs):
            _sync(self.device)
            t = time.perf_counter()
            out = fn(*args, **kwargs)
            _sync(self.device)
            self._times[slot] += time.perf_counter() - t
            return out

        return timed

    def __call__(self, batch: TensorDict) -> tuple[float, float, float, float, float]:
        self._times[:] = [0.0, 0.0, 0.0]
        c0 = time.process_time()
        t0 = time.perf_counter()
        self.updater.update(batch)
        _sync(self.device)
        total = time.perf_counter() - t0
        # CPU seconds of this process: with one thread, close to the wall time on an idle
        # machine, hence a check on wall times taken while other jobs share the cores.
        return (*self._times, total, time.process_time() - c0)


#: ``--allocator``: freed memory kept for reuse, as ``train.py`` runs (``keep_freed_memory``,
#: its default), or glibc's default (every large tensor page-faulted afresh)
ALLOCATORS = ("keep", "default")


def add_allocator_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--allocator", default="keep", choices=list(ALLOCATORS),
                        help="keep: malloc keeps freed memory, as train.py runs")  # fmt: skip


def apply_allocator(allocator: str) -> str:
    """Sets this process's allocator as ``--allocator`` says; returns what it runs under."""
    if allocator not in ALLOCATORS:
        raise ValueError(f"allocator={allocator!r}: expected one of {list(ALLOCATORS)}")
    if allocator == "keep" and not keep_freed_memory():
        return "default (not glibc)"
    return allocator


def matmul_gflops(
    threads: int,
    n: int = 2048,
    seconds: float = 1.0,
    clock=time.perf_counter,
    dtype=torch.float32,
    device="cpu",
) -> float:
    """Best ``n × n`` matmul rate; ``clock=time.process_time`` gives CPU-time GFLOP/s."""
    torch.set_num_threads(threads)
    a = torch.randn(n, n, device=device).to(dtype)
    b = torch.randn(n, n, device=device).to(dtype)
    out = torch.empty(n, n, device=device, dtype=dtype)
    for _ in range(2):
        torch.mm(a, b, out=out)
    best = float("inf")
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        _sync(device)
        t = clock()
        torch.mm(a, b, out=out)
        _sync(device)
        best = min(best, clock() - t)
    return 2 * n**3 / best / 1e9


def run_one(
    name: str,
    normalizer: str,
    threads: int,
    batch: int,
    repeats: int,
    warmup: int,
    rate: float,
    precision: str = "fp32",
    device: str = "cpu",
    original: str | None = None,
) -> dict:
    """One configuration's row; with ``original`` (a checkout of shariqiqbal2810/MAAC, CPU
    only) the original code's update is timed in turn with ours (:mod:`benchmarks.maac_original`)
    and is the row's MAAC figure, else :data:`MAAC_REFERENCE_MS` (another CPU's)."""
    torch.set_num_threads(threads)
    groups = CONFIGS[name]
    upd = Update(groups, normalizer, precision=precision, device=device)
    theirs = None
    if original is not None and torch.device(device).type == "cpu":
        from benchmarks.maac_original import OriginalUpdate

        theirs = OriginalUpdate(original, groups, batch)
        for _ in range(warmup):
            theirs()
    gen = torch.Generator().manual_seed(1)
    data = make_batch(groups, batch, gen, device)
    for _ in range(warmup):
        upd(data)
    # the matmul bound at the update's shapes (CPU): sampled in turn with the timed updates
    bound = None
    if torch.device(device).type == "cpu":
        from benchmarks.matmul_bound import UpdateBound

        bound = UpdateBound(lambda: upd(data), batch, HEADS)
    times, layers, their_times = [], [], []
    for _ in range(repeats):
        times.append(upd(data))
        if bound is not None:
            layers.append(bound.layers_ms())
        if theirs is not None:
            their_times.append(theirs())
    totals = [t[3] for t in times]
    ms = statistics.median(totals) * 1e3
    best = min(totals) * 1e3
    flops = update_flops(groups, batch)["update"]
    gflops = flops / (best / 1e3) / 1e9
    if theirs is not None:
        ref, ref_source = round(min(their_times) * 1e3, 1), "this process"
    else:
        ref = MAAC_REFERENCE_MS.get(name, {}).get(threads) if device == "cpu" else None
        ref_source = MAAC_REFERENCE_CPU if ref else None
    return {
        "config": name,
        "groups": {g: list(s) for g, s in groups.items()},
        "normalizer": normalizer,
        "precision": precision,
        "device": device,
        "threads": threads,
        "batch": batch,
        "ms_median": round(ms, 2),
        "ms_min": round(best, 2),
        "cpu_ms_min": round(min(t[4] for t in times) * 1e3, 2),
        "critic_step_ms": round(statistics.median(t[0] for t in times) * 1e3, 2),
        "actor_step_ms": round(statistics.median(t[1] for t in times) * 1e3, 2),
        "target_update_ms": round(statistics.median(t[2] for t in times) * 1e3, 2),
        "gflop_per_update": round(flops / 1e9, 3),
        "achieved_gflops": round(gflops, 1),
        "matmul_gflops": round(rate, 1),
        "fraction_of_matmul_bound": round(gflops / rate, 3),
        "matmul_bound_ms": round(flops / (rate * 1e9) * 1e3, 2),
        # with the calls' own FLOPs (the analytic count less the input gradients never taken)
        "shape_bound_ms": round(bound.ms(min(layers), rate), 2) if bound else None,
        "fraction_of_shape_bound": (
            round(bound.ms(min(layers), rate) / best, 3) if bound else None
        ),
        "maac_reference_ms": ref,
        # where the original's figure comes from: timed here, or the constant's CPU
        "maac_reference_source": ref_source,
        "speedup_vs_maac": round(ref / best, 2) if ref else None,
    }


def _cpu_ms(fn, repeats: int = 10, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.process_time()
        fn()
        best = min(best, time.process_time() - t)
    return best * 1e3


def breakdown(
    name: str, normalizer: str, threads: int, batch: int, precision: str = "fp32"
) -> dict:
    """CPU ms of the update's pieces, to see which network the time goes to.

    Each piece is timed alone (fastest of 10) in CPU time, which other jobs on the machine
    disturb much less than wall time; "bound" is the piece's matmul FLOPs at the measured
    matmul rate.
    """
    torch.set_num_threads(threads)
    groups = CONFIGS[name]
    upd = Update(groups, normalizer, precision=precision)
    data = make_batch(groups, batch, torch.Generator().manual_seed(1))
    flops = update_flops(groups, batch)
    rate = matmul_gflops(threads, clock=time.process_time) * 1e9
    critic_in = data.select(*upd.critic.in_keys)
    actor_in = data.select(*upd.actor.in_keys)

    # the pieces under the precision's autocast, as the updater runs them
    def critic_fwd():
        with torch.no_grad(), autocast(precision):
            upd.critic(critic_in.clone(False))

    def critic_fwd_bwd():
        with autocast(precision):
            out = upd.critic(critic_in.clone(False))
            total = sum(
                out[g, "action_value"].sum() + out[g, "attention_reg"].sum() for g in groups
            )
        total.backward()

    def actor_fwd():
        with torch.no_grad(), autocast(precision):
            upd.actor(actor_in.clone(False))

    def actor_fwd_bwd():
        with autocast(precision):
            out = upd.actor(actor_in.clone(False))
        sum(out[g, "logits"].square().sum() for g in groups).backward()

    n_total = sum(n for n, _, _ in groups.values())
    logits = torch.randn(batch, HEADS, n_total, n_total, requires_grad=True)
    allowed = ~torch.eye(n_total, dtype=torch.bool).expand(batch, HEADS, n_total, n_total)
    norm = upd.critic.module.normalizer

    def norm_fwd():
        with torch.no_grad():
            norm(logits, dim=-1, mask=allowed)

    def norm_fwd_bwd():
        norm(logits, dim=-1, mask=allowed).sum().backward()

    pieces = {
        "update": _cpu_ms(lambda: upd(data)),
        "critic_forward_nograd": _cpu_ms(critic_fwd),
        "critic_forward_backward": _cpu_ms(critic_fwd_bwd),
        "actor_forward_nograd": _cpu_ms(actor_fwd),
        "actor_forward_backward": _cpu_ms(actor_fwd_bwd),
        "normalizer_forward": _cpu_ms(norm_fwd),
        "normalizer_forward_backward": _cpu_ms(norm_fwd_bwd),
    }
    # 2 no-grad critic calls + 1 with backward; 1 no-grad policy call + 1 with backward.
    networks = (
        2 * pieces["critic_forward_nograd"]
        + pieces["critic_forward_backward"]
        + pieces["actor_forward_nograd"]
        + pieces["actor_forward_backward"]
    )
    pieces["rest_of_update"] = pieces["update"] - networks
    pieces["bound_critic_forward"] = flops["critic_forward"] / rate * 1e3
    pieces["bound_actor_forward"] = flops["actor_forward"] / rate * 1e3
    pieces["bound_update"] = flops["update"] / rate * 1e3
    pieces["matmul_gflops_cpu_time"] = rate / 1e9
    return {k: round(v, 2) for k, v in pieces.items()}


#: the matmul ops of an update and where their operands sit among the op's inputs
#: the aten matmuls (in-place forms included: the stacked layers accumulate with them) and
#: where their two factors sit among the inputs (an ``addmm``'s first input is the added term)
MATMUL_OPERANDS = {"aten::mm": 0, "aten::bmm": 0, "aten::addmm": 1, "aten::addmm_": 1,
                   "aten::baddbmm": 1, "aten::baddbmm_": 1, "aten::addbmm": 1,
                   "aten::addbmm_": 1}  # fmt: skip


def matmul_flops(op: str, shapes: list) -> int | None:
    """Multiply-add FLOPs (2·m·k·n per matrix) of one call of a matmul ``op`` with the input
    ``shapes`` torch.profiler records (``record_shapes=True``); ``None`` for other ops.

    >>> matmul_flops("aten::bmm", [[4096, 8, 8], [4096, 8, 32]])
    16777216
    >>> matmul_flops("aten::addmm", [[128], [8192, 128], [128, 128], [], []])
    268435456
    """
    if op not in MATMUL_OPERANDS:
        return None
    a, b = shapes[MATMUL_OPERANDS[op]], shapes[MATMUL_OPERANDS[op] + 1]
    batch = a[0] if len(a) == 3 else 1
    return 2 * batch * a[-2] * a[-1] * b[-1]


def profile(
    name: str,
    normalizer: str,
    threads: int,
    batch: int,
    precision: str = "fp32",
    rows: int = 25,
    by_shape: bool = False,
    fused: str = "off",
) -> str:
    """A torch.profiler table of 5 updates (after 3 warm-up ones), by self CPU time; with
    ``by_shape`` the matmuls and copies by input shape instead: ms per update and the
    matmuls' GFLOP/s, to see which small products fall below the matmul rate. ``fused``: the
    critic's attention route (``attn.fused``)."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    torch.set_num_threads(threads)
    groups = CONFIGS[name]
    upd = Update(groups, normalizer, precision=precision, fused=fused)
    data = make_batch(groups, batch, torch.Generator().manual_seed(1))
    for _ in range(3):
        upd(data)
    repeats = 5
    with torch_profile(activities=[ProfilerActivity.CPU], record_shapes=by_shape) as prof:
        for _ in range(repeats):
            upd(data)
    if not by_shape:
        return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)
    kept = [*MATMUL_OPERANDS, "aten::copy_", "aten::cat"]
    events = [e for e in prof.key_averages(group_by_input_shape=True) if e.key in kept]
    events.sort(key=lambda e: -e.self_cpu_time_total)
    lines = [f"{'ms/update':>9}  {'op':<15} {'calls':>5} {'GFLOP/s':>8}  input shapes"]
    for e in events[:rows]:
        ms = e.self_cpu_time_total / repeats / 1e3
        flops = matmul_flops(e.key, e.input_shapes)
        rate = f"{flops * e.count / (e.self_cpu_time_total / 1e6) / 1e9:8.1f}" if flops else " " * 8
        lines.append(f"{ms:9.2f}  {e.key:<15} {e.count // repeats:5d} {rate}  {e.input_shapes}")
    lines.append(f"matmul rate here: {matmul_gflops(threads):.1f} GFLOP/s (a large torch.mm)")
    return "\n".join(lines)


def _goals(results: list[dict]) -> list[str]:
    """The issue's goals, met or missed, from the rows of this run."""
    lines = ["", "## Goals", ""]

    def rows(**kw):
        return [r for r in results if all(r.get(k) == v for k, v in kw.items())]

    for threads, factor in ((2, 4.0), (1, 3.0)):
        for r in rows(precision="fp32", threads=threads, device="cpu"):
            if r["speedup_vs_maac"] is None:
                continue
            ok = r["speedup_vs_maac"] >= factor
            lines.append(
                f"- float32 ≥ {factor:.0f}× the original at {threads} thread(s), {r['config']} "
                f"{r['normalizer']}: {r['speedup_vs_maac']:.2f}× "
                f"({r['ms_min']:.1f} ms vs {r['maac_reference_ms']:.0f}): "
                f"{'met' if ok else 'missed'}"
            )
    for r in rows(precision="fp32", device="cpu"):
        if r["config"] in MAAC_REFERENCE_MS and r.get("fraction_of_shape_bound"):
            share = r["fraction_of_shape_bound"]
            verdict = "met" if share >= 0.6 else "missed"
            lines.append(
                f"- float32 ≥ 60% of the matmul bound at the update's shapes, {r['config']} "
                f"{r['normalizer']} {r['threads']} thread(s): {100 * share:.0f}% "
                f"({r['shape_bound_ms']:.1f} of {r['ms_min']:.1f} ms; of the large mm's "
                f"rate: {100 * r['fraction_of_matmul_bound']:.0f}%): {verdict}"
            )
    for r in rows(precision="bf16"):
        twin = rows(
            precision="fp32",
            config=r["config"],
            normalizer=r["normalizer"],
            threads=r["threads"],
            device=r["device"],
        )
        if twin:
            gain = twin[0]["ms_min"] / r["ms_min"]
            lines.append(
                f"- bf16 ≥ 1.5× float32, {r['config']} {r['normalizer']} {r['threads']} "
                f"thread(s) on {r['device']}: {gain:.2f}× ({twin[0]['ms_min']:.1f} → "
                f"{r['ms_min']:.1f} ms): {'met' if gain >= 1.5 else 'missed'}"
            )
    return lines


def markdown(results: list[dict], meta: dict) -> str:
    lines = [
        "# MAAC update benchmark",
        "",
        f"- command: `{meta['command']}`",
        f"- machine: {meta['machine']}",
        f"- torch {meta['torch']}, torchrl {meta['torchrl']}, python {meta['python']}",
        f"- date: {meta['date']}; batch {meta['batch']}, {meta['repeats']} timed updates after "
        f"{meta['warmup']} warm-up ones",
        f"- load average at start: {meta['load_average']}; allocator: "
        f"{meta.get('allocator', 'default')} (`--allocator`)",
        f"- note: {meta['note']}",
        "- MAAC reference: "
        + (
            f"the original code (shariqiqbal2810/MAAC at {meta['original_commit']}) timed in "
            "this process, in turn with ours, same batch and threads (its fastest update)"
            if meta.get("original")
            else f"the original code on {MAAC_REFERENCE_CPU}, same batch and threads"
        ),
        "",
        "ms = fastest timed update of `MAACUpdater.update` (median in brackets); GFLOP/s from "
        "the fastest; limit = update FLOPs / matmul rate (float32 matmul for fp32 rows, bf16 "
        "matmul for bf16 rows); MAAC = the original code's ms at the same thread count; "
        "CPU ms = CPU time of the fastest update summed over threads (with one thread, close to "
        "the wall time of an idle machine); shape bound = the update's own matmul calls, each "
        "timed alone at its shapes and strides (the fastest of the samples taken in turn with "
        "the updates), the attention's products at the large mm's rate "
        "(`benchmarks/matmul_bound.py`).",
        "",
        "| config | normalizer | precision | threads | ms (median) | median critic / actor / "
        "target ms | CPU ms | GFLOP | GFLOP/s | matmul GFLOP/s | of limit | limit ms | shape "
        "bound ms | of it | MAAC ms | speed-up |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        ref = f"{r['maac_reference_ms']:.0f}" if r["maac_reference_ms"] else "–"
        speed = f"{r['speedup_vs_maac']:.2f}×" if r["speedup_vs_maac"] else "–"
        where = r["precision"] if r["device"] == "cpu" else f"{r['precision']} ({r['device']})"
        shape = (
            f"{r['shape_bound_ms']:.1f} | {100 * r['fraction_of_shape_bound']:.0f}%"
            if r.get("shape_bound_ms")
            else "– | –"
        )
        lines.append(
            f"| {r['config']} | {r['normalizer']} | {where} | {r['threads']} | {r['ms_min']:.1f} "
            f"({r['ms_median']:.1f}) | {r['critic_step_ms']:.1f} / {r['actor_step_ms']:.1f} / "
            f"{r['target_update_ms']:.1f} | {r['cpu_ms_min']:.1f} | {r['gflop_per_update']:.2f} | "
            f"{r['achieved_gflops']:.1f} | {r['matmul_gflops']:.1f} | "
            f"{100 * r['fraction_of_matmul_bound']:.0f}% | {r['matmul_bound_ms']:.1f} | "
            f"{shape} | {ref} | {speed} |"
        )
    lines += _goals(results)
    if meta.get("breakdown"):
        lines += [
            "",
            "## Where the time goes (CPU ms, fastest of 10 each, 1 thread)",
            "",
            "Each piece timed alone in CPU time; bound = the piece's matmul FLOPs at the "
            "measured float32 matmul rate. A missed speed goal is the gap between these two "
            "columns: the networks' non-matmul work (layout copies of the heads, "
            "concatenations, activations and their backward, batch-norm passes) and the "
            "loss bookkeeping (rest).",
            "",
            "| config | precision | update | critic fwd (no grad) | critic fwd+bwd | actor fwd | "
            "actor fwd+bwd | normalizer fwd+bwd | rest of update | bound: update / critic "
            "fwd / actor fwd |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for (name, precision), b in meta["breakdown"].items():
            lines.append(
                f"| {name} | {precision} | {b['update']:.1f} | {b['critic_forward_nograd']:.1f} "
                f"| {b['critic_forward_backward']:.1f} | {b['actor_forward_nograd']:.1f} | "
                f"{b['actor_forward_backward']:.1f} | {b['normalizer_forward_backward']:.1f} | "
                f"{b['rest_of_update']:.1f} | {b['bound_update']:.1f} / "
                f"{b['bound_critic_forward']:.1f} / {b['bound_actor_forward']:.1f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument(
        "--normalizers",
        nargs="+",
        default=["softmax", "sparsemax"],
        choices=list(normalizer_names()),
    )
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument(
        "--precision",
        nargs="+",
        default=None,
        choices=list(PRECISIONS),
        help="default: fp32, and bf16 where bf16 matmul is native on the device",
    )
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument(
        "--no-explain",
        dest="explain",
        action="store_false",
        help="skip the per-piece breakdown that the results file explains the goals with",
    )
    add_allocator_argument(parser)
    parser.add_argument(
        "--original",
        metavar="CHECKOUT",
        help="a checkout of shariqiqbal2810/MAAC: its update timed in turn with ours",
    )
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument(
        "--out",
        default=str(Path(__file__).parent / "results" / "update"),
        help="path prefix of the .json and .md results ('' to skip writing)",
    )
    parser.add_argument("--note", default="")
    parser.add_argument(
        "--profile",
        action="store_true",
        help="print a torch.profiler table for each config instead of timing",
    )
    parser.add_argument(
        "--by-shape",
        action="store_true",
        help="with --profile: the matmuls and copies by input shape, ms/update and GFLOP/s",
    )
    parser.add_argument(
        "--fused",
        default="off",
        choices=["off", "auto", "cpp", "compile", "triton"],
        help="with --profile: the critic's attention route (attn.fused)",
    )
    parser.add_argument(
        "--breakdown",
        action="store_true",
        help="print CPU ms of the update's pieces (networks, normalizer) instead",
    )
    args = parser.parse_args(argv)
    allocator = apply_allocator(args.allocator)
    warnings.filterwarnings("ignore", category=UserWarning)
    original_commit = None
    if args.original is not None:
        from benchmarks.maac_original import checkout_commit, load_attention_sac

        try:
            load_attention_sac(args.original)
        except (FileNotFoundError, ImportError) as exc:
            parser.error(str(exc))
        original_commit = checkout_commit(args.original) or "an unknown commit"
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: CUDA is not available on this machine")
    if args.precision is None:
        args.precision = ["fp32"] + (["bf16"] if bf16_matmul_native(args.device) else [])

    if args.breakdown:
        for name in args.configs:
            for normalizer in args.normalizers:
                for threads in args.threads:
                    for precision in args.precision:
                        parts = breakdown(name, normalizer, threads, args.batch, precision)
                        print(
                            f"== {name} {normalizer} {precision} threads={threads}: "
                            + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()),
                            flush=True,
                        )
        return

    if args.profile:
        for name in args.configs:
            for normalizer in args.normalizers:
                for threads in args.threads:
                    for precision in args.precision:
                        print(f"== {name} {normalizer} {precision} threads={threads}")
                        print(profile(name, normalizer, threads, args.batch, precision,
                                      by_shape=args.by_shape, fused=args.fused))  # fmt: skip
        return

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    results = []
    header = (
        f"{'config':<12} {'norm':<9} {'thr':>3} {'ms':>8} {'median':>8} {'crit':>7} "
        f"{'act':>7} {'tgt':>6} {'cpu ms':>7} {'GFLOP':>6} {'GF/s':>6} {'mm GF/s':>8} "
        f"{'of lim':>7} "
        f"{'MAAC':>6} {'speedup':>7}"
    )
    print(machine_line())
    print(header)
    for threads in args.threads:
        rates = {
            p: matmul_gflops(threads, dtype=DTYPES[p], device=args.device) for p in args.precision
        }
        for name in args.configs:
            for normalizer in args.normalizers:
                for precision in args.precision:
                    r = run_one(
                        name,
                        normalizer,
                        threads,
                        args.batch,
                        args.repeats,
                        args.warmup,
                        rates[precision],
                        precision=precision,
                        device=args.device,
                        original=args.original,
                    )
                    results.append(r)
                    ref = f"{r['maac_reference_ms']:.0f}" if r["maac_reference_ms"] else "-"
                    speed = f"{r['speedup_vs_maac']:.2f}x" if r["speedup_vs_maac"] else "-"
                    print(
                        f"{name:<12} {normalizer + '/' + precision:<14} {threads:>3} "
                        f"{r['ms_min']:>8.1f} {r['ms_median']:>8.1f} {r['critic_step_ms']:>7.1f} "
                        f"{r['actor_step_ms']:>7.1f} {r['target_update_ms']:>6.1f} "
                        f"{r['cpu_ms_min']:>7.1f} "
                        f"{r['gflop_per_update']:>6.2f} {r['achieved_gflops']:>6.1f} "
                        f"{r['matmul_gflops']:>8.1f} {100 * r['fraction_of_matmul_bound']:>6.0f}% "
                        f"{ref:>6} {speed:>7}",
                        flush=True,
                    )
    if results:
        print("\n".join(_goals(results)))
    pieces = {}
    if args.explain:
        # the breakdown behind a missed goal, for the configs with a MAAC reference
        for name in [c for c in args.configs if c in MAAC_REFERENCE_MS]:
            for precision in args.precision:
                pieces[f"{name}|{precision}"] = breakdown(
                    name, args.normalizers[-1], 1, args.batch, precision
                )

    import torchrl

    meta = {
        "command": shlex.join(
            [f"{k}={os.environ[k]}" for k in ("OMP_NUM_THREADS",) if k in os.environ]
            + [".venv/bin/python", "-m", "benchmarks.update"]
            + list(argv if argv is not None else sys.argv[1:])
        ),
        "machine": f"{platform.node()}: {machine_line()}, {os.cpu_count()} logical CPUs, "
        f"{platform.system()} {platform.release()}, device {args.device}",
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "python": platform.python_version(),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "batch": args.batch,
        "repeats": args.repeats,
        "warmup": args.warmup,
        "allocator": allocator,
        "original": args.original,
        "original_commit": original_commit,
        "load_average": [round(x, 2) for x in load] if load else None,
        "note": args.note or "",
        "breakdown": {tuple(k.split("|")): v for k, v in pieces.items()},
    }
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "meta": {**meta, "breakdown": pieces},
            "results": results,
        }
        out.with_suffix(".json").write_text(json.dumps(payload, indent=1))
        out.with_suffix(".md").write_text(markdown(results, meta))
        print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")


if __name__ == "__main__":
    main()

"""The fused attention chain against today's path: rows, the critic's layout, builds, updates.

From the repository root::

    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.attention_chain
    .venv/bin/python -m benchmarks.attention_chain --sections rows chain --repeats 11

Five sections, each route timed in the same process, interleaved (route A, B, C, A, B, C, ...),
medians, so that a load on the machine hits every route alike:

- ``rows``: the normalizers alone, forward + backward over ``1024 · 4 · N`` rows of ``N - 1``
  (no mask): ``torch.softmax``, the reference normalizers, and the C++ route's
  (:func:`torchrl_sparse_attn.fused.normalize_rows`), at one thread.
- ``chain``: the whole chain in the critic's layout (logits ``[1024, 4, N, N]`` → scale, self
  mask, normalizer, regularizer, and the backward of both): today's path, the C++ route and the
  ``torch.compile`` route.
- ``blocks``: the whole attention, ``q, k, v`` ``[N, 1024, 4·32]`` to weights, attended values
  and regularizer, forward + backward: op by op (``bmm``, the C++ chain, ``bmm``: the critic's
  path below :data:`~torchrl_sparse_attn.fused.blocked.MIN_AGENTS`) and blocked
  (:mod:`torchrl_sparse_attn.fused.blocked`) at three block budgets, from 32 to 256 agents.
- ``build``: the first use of each route in a fresh process with an empty cache (the C++
  extension's build, inductor's compilation) and again with the cache filled.
- ``update``: ``MAACUpdater.update`` (batch 1024) with ``fused=off`` and ``fused=cpp``:
  Rover-Tower and CTC at 8 agents at 1 and 2 threads against the matmul bound measured in the
  same run (:mod:`benchmarks.update`'s count), and the shared-parameter Rover-Tower update at 8
  and 64 agents against the FLOP floor's ratio (:mod:`benchmarks.scaling`'s layouts).

Writes ``benchmarks/results/attention_chain.{json,md}``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.update import add_allocator_argument, apply_allocator
from torchrl_sparse_attn.fused import _cpp, attention_chain, blocked, normalize_rows
from torchrl_sparse_attn.hardware import machine_line
from torchrl_sparse_attn.normalizers import entmax15, gamma_sparsemax, masked_softmax

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
NORMALIZERS = ("softmax", "sparsemax", "entmax15")


def interleaved(fns: dict, repeats: int) -> dict:
    """Median milliseconds of each callable, called in turn ``repeats`` times."""
    times = {k: [] for k in fns}
    for f in fns.values():
        f()  # warm-up
    for _ in range(repeats):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t)
    return {k: round(statistics.median(v) * 1e3, 3) for k, v in times.items()}


def fwd_bwd(fn, z, cot):
    def run():
        x = z.detach().requires_grad_(True)
        out = fn(x)
        if isinstance(out, tuple):
            torch.autograd.backward(list(out), list(cot))
        else:
            out.backward(cot)

    return run


def rows_section(repeats: int) -> list[dict]:
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)
    out = []
    for n in (8, 32):
        z = torch.randn(1024 * 4 * n, n - 1, generator=gen)
        cot = torch.randn(z.shape, generator=gen)
        fns = {"torch.softmax": fwd_bwd(lambda x: torch.softmax(x, -1), z, cot)}
        fns["reference softmax"] = fwd_bwd(masked_softmax, z, cot)
        for g in (1.0, 0.1):
            fns[f"reference γ-sparsemax γ={g}"] = fwd_bwd(
                lambda x, g=g: gamma_sparsemax(x, gamma=g), z, cot
            )
        fns["reference entmax15"] = fwd_bwd(entmax15, z, cot)
        fns["cpp softmax"] = fwd_bwd(lambda x: normalize_rows(x, "softmax"), z, cot)
        for g in (1.0, 0.1):
            fns[f"cpp γ-sparsemax γ={g}"] = fwd_bwd(
                lambda x, g=g: normalize_rows(x, "sparsemax", g), z, cot
            )
        fns["cpp entmax15"] = fwd_bwd(lambda x: normalize_rows(x, "entmax15"), z, cot)
        ms = interleaved(fns, repeats)
        base = ms["torch.softmax"]
        for k, v in ms.items():
            out.append({"N": n, "rows": z.shape[0], "K": n - 1, "method": k, "ms": v,
                        "ratio_to_torch_softmax": round(v / base, 3)})  # fmt: skip
    return out


def chain_section(repeats: int, threads: int, sizes=(8, 32, 64)) -> list[dict]:
    torch.set_num_threads(threads)
    gen = torch.Generator().manual_seed(1)
    out = []
    routes = ["reference", "cpp", "compile"] if _cpp.available() else ["reference", "compile"]
    for n in sizes:
        logits = 3 * torch.randn(1024, 4, n, n, generator=gen)
        cot = (torch.randn(logits.shape, generator=gen), torch.randn(1024, 4, n, generator=gen))
        for norm in NORMALIZERS:
            fns = {
                route: fwd_bwd(
                    lambda x, route=route, norm=norm: attention_chain(
                        x, None, normalizer=norm, gamma=0.1, head_dim=32, route=route
                    ),
                    logits,
                    cot,
                )
                for route in routes
            }
            ms = interleaved(fns, repeats)
            for route, v in ms.items():
                out.append({"N": n, "threads": threads, "normalizer": norm, "route": route,
                            "ms": v, "vs_reference": round(v / ms["reference"], 3)})  # fmt: skip
    return out


def _op_by_op_attention(q, k, v, heads, normalizer, gamma):
    n, m, c = q.shape

    def hd(t):
        return t.reshape(n, m, heads, c // heads).permute(1, 2, 0, 3)

    logits = hd(q) @ hd(k).transpose(-1, -2)
    w, reg = attention_chain(
        logits, None, normalizer=normalizer, gamma=gamma, head_dim=c // heads, route="cpp"
    )
    return w, (w @ hd(v)).permute(2, 0, 1, 3).reshape(n, m, c), reg


BLOCK_BUDGETS = (1 << 18, 1 << 20, 1 << 22)


def blocks_section(repeats: int, threads: int, sizes=(32, 48, 64, 128, 256)) -> list[dict]:
    torch.set_num_threads(threads)
    gen = torch.Generator().manual_seed(2)
    out = []
    for n in sizes:
        qkv = [torch.randn(n, 1024, 128, generator=gen) for _ in range(3)]
        for norm in ("softmax", "sparsemax"):

            def timed(fn):
                def run():
                    leaves = [t.detach().requires_grad_() for t in qkv]
                    w, x, reg = fn(*leaves)
                    (x.sum() + reg.sum()).backward()

                return run

            fns = {"op by op": timed(lambda q, k, v: _op_by_op_attention(q, k, v, 4, norm, 0.5))}
            for b in BLOCK_BUDGETS:
                fns[f"blocked {b >> 10} KiB"] = timed(
                    lambda q, k, v, b=b: blocked.attention(
                        q, k, v, heads=4, normalizer=norm, gamma=0.5, cache_bytes=b
                    )
                )
            ms = interleaved(fns, repeats)
            for route, v in ms.items():
                out.append({"N": n, "threads": threads, "normalizer": norm, "route": route,
                            "ms": v, "vs_op_by_op": round(v / ms["op by op"], 3)})  # fmt: skip
    return out


BUILD_CODE = """
import time, torch
t = time.perf_counter()
from torchrl_sparse_attn.fused import attention_chain
z = torch.randn(64, 4, 8, 8, requires_grad=True)
w, reg = attention_chain(z, None, normalizer="sparsemax", gamma=0.5, head_dim=32, route="{route}")
(w.sum() + reg.sum()).backward()
print(time.perf_counter() - t)
"""


def build_section() -> list[dict]:
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "TORCH_EXTENSIONS_DIR": f"{tmp}/ext",
               "TORCHINDUCTOR_CACHE_DIR": f"{tmp}/inductor"}  # fmt: skip
        for route in ("cpp", "compile"):
            for state in ("empty cache", "filled cache"):
                t = time.perf_counter()
                res = subprocess.run(
                    [sys.executable, "-c", BUILD_CODE.format(route=route)],
                    cwd=REPO, env=env, capture_output=True, text=True, timeout=900,
                )  # fmt: skip
                wall = time.perf_counter() - t
                if res.returncode != 0:
                    raise SystemExit(f"error: the {route} build failed: {res.stderr[-2000:]}")
                first = float(res.stdout.strip().splitlines()[-1])
                out.append({"route": route, "cache": state, "first_call_s": round(first, 2),
                            "process_s": round(wall, 2)})  # fmt: skip
    return out


def _timed_with_bound(upds: dict, data, bound, repeats: int) -> tuple[dict, float, float]:
    """Median ms of each update, of the bound's per-agent layers at the update's shapes and
    the large mm's GFLOP/s, taken in turn in each repeat (update A, update B, bound, rate, A,
    B, ...): a drift of the machine's rate over minutes moves the bounds with the updates."""
    from benchmarks.update import matmul_gflops

    threads = torch.get_num_threads()
    times = {f: [] for f in upds}
    layers, rates = [], []
    for u in upds.values():
        u(data)  # warm-up
    for _ in range(repeats):
        for f, u in upds.items():
            t = time.perf_counter()
            u(data)
            times[f].append(time.perf_counter() - t)
        layers.append(bound.layers_ms())
        rates.append(matmul_gflops(threads, seconds=0.25))
    ms = {f: round(statistics.median(v) * 1e3, 3) for f, v in times.items()}
    return ms, statistics.median(layers), statistics.median(rates)


def update_section(repeats: int, threads_list, big: int) -> list[dict]:
    from benchmarks.matmul_bound import UpdateBound
    from benchmarks.scaling import flop_ratio, groups_for
    from benchmarks.update import CONFIGS, HEADS, Update, make_batch

    out = []
    fused = ["off", "cpp"] if _cpp.available() else ["off"]
    for threads in threads_list:
        torch.set_num_threads(threads)
        for name in ("rover_tower", "ctc"):
            for norm in ("softmax", "sparsemax"):
                groups = CONFIGS[name]
                data = make_batch(groups, 1024, torch.Generator().manual_seed(1))
                upds = {f: Update(groups, norm, fused=f) for f in fused}
                upds["off"](data)
                bound = UpdateBound(lambda u=upds["off"], d=data: u(d), 1024, HEADS)
                ms, layers_ms, rate = _timed_with_bound(upds, data, bound, repeats)
                shape_ms = bound.ms(layers_ms, rate)
                for f, v in ms.items():
                    out.append({"config": name, "agents": 8, "normalizer": norm, "fused": f,
                                "threads": threads, "ms": v,
                                "matmul_gflop": round(bound.flops / 1e9, 3),
                                "matmul_gflops": round(rate, 1),
                                "matmul_bound_ms": round(bound.flops / rate / 1e6, 1),
                                "of_matmul_bound": round(bound.flops / rate / 1e6 / v, 3),
                                "shape_bound_ms": round(shape_ms, 1),
                                "of_shape_bound": round(shape_ms / v, 3)})  # fmt: skip
                if threads == threads_list[0] and norm == "softmax":
                    at_peak = round(bound.product_flops / rate / 1e6, 2)
                    out.append({"config": name, "threads": threads, "calls": bound.timer.rows(5),
                                "products_ms_at_peak": at_peak})  # fmt: skip
                del upds, bound
    torch.set_num_threads(1)
    for norm in ("softmax", "sparsemax"):
        # both sizes and both routes in turn (8 off, 8 cpp, N off, N cpp, ...): the ratio of
        # two medians taken minutes apart would carry the machine's drift
        fns = {}
        for n in (8, big):
            groups = groups_for(n)
            data = make_batch(groups, 1024, torch.Generator().manual_seed(1))
            for f in fused:
                u = Update(groups, norm, share_params=True, fused=f)
                fns[n, f] = lambda u=u, d=data: u(d)
        both = interleaved(fns, max(2, repeats // 3))
        per = {n: {f: both[n, f] for f in fused} for n in (8, big)}
        del fns
        for f in fused:
            out.append({"config": f"shared {big} vs 8 agents", "normalizer": norm, "fused": f,
                        "threads": 1, "ms_8": per[8][f], f"ms_{big}": per[big][f],
                        "ratio": round(per[big][f] / per[8][f], 2),
                        "flop_floor_ratio": round(flop_ratio(big, 1024), 2)})  # fmt: skip
    out.append({"peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)})
    return out


def markdown(result: dict) -> str:
    lines = ["# Fused attention chain", "", f"- machine: {result['machine']}",
             f"- command: `{result['command']}`", f"- date: {result['date']}",
             f"- conditions: {result['note'] or 'as found (see the load average)'}; load "
             f"average before / after: {result['load_before']} / {result['load_after']}; "
             f"allocator: {result.get('allocator', 'default')} (`--allocator`)", "",
             "Routes timed in one process, interleaved, medians (ms); forward + backward "
             "everywhere. The C++ route is `fused=cpp` (`attn.fused=cpp`), `compile` is "
             "torch.compile, `reference` / `off` today's path.", ""]  # fmt: skip
    if result.get("rows"):
        lines += [
            "## Normalizers on rows (1 thread)",
            "",
            "| N | rows × K | method | ms | / torch.softmax |",
            "|---:|---|---|---:|---:|",
        ]
        for r in result["rows"]:
            lines.append(f"| {r['N']} | {r['rows']} × {r['K']} | {r['method']} | {r['ms']:.2f} "
                         f"| {r['ratio_to_torch_softmax']:.2f}× |")  # fmt: skip
        lines.append("")
    if result.get("chain"):
        lines += ["## The chain in the critic's layout: logits [1024, 4, N, N]", "",
                  "| N | threads | normalizer | route | ms | / reference |",
                  "|---:|---:|---|---|---:|---:|"]  # fmt: skip
        for r in result["chain"]:
            lines.append(f"| {r['N']} | {r['threads']} | {r['normalizer']} | {r['route']} | "
                         f"{r['ms']:.2f} | {r['vs_reference']:.2f}× |")  # fmt: skip
        lines.append("")
    if result.get("blocks"):
        lines += ["## The whole attention: q, k, v [N, 1024, 4 heads × 32], op by op vs blocked",
                  "", f"The critic takes the blocked attention from {blocked.MIN_AGENTS} agents "
                  f"with a {blocked.CACHE_BYTES >> 10} KiB budget (a block's logits).", "",
                  "| N | threads | normalizer | route | ms | / op by op |",
                  "|---:|---:|---|---|---:|---:|"]  # fmt: skip
        for r in result["blocks"]:
            lines.append(f"| {r['N']} | {r['threads']} | {r['normalizer']} | {r['route']} | "
                         f"{r['ms']:.1f} | {r['vs_op_by_op']:.2f}× |")  # fmt: skip
        lines.append("")
    if result.get("build"):
        lines += [
            "## First use: builds and caches",
            "",
            "| route | cache | first call s | whole process s |",
            "|---|---|---:|---:|",
        ]
        for r in result["build"]:
            lines.append(f"| {r['route']} | {r['cache']} | {r['first_call_s']} | "
                         f"{r['process_s']} |")  # fmt: skip
        lines.append("")
    if result.get("update"):
        lines += ["## MAAC update (batch 1024)", "",
                  "Two bounds, both from the update's own matmul calls (recorded: FLOPs exact). "
                  "*At the update's shapes*: every per-agent-layer matmul timed alone at its "
                  "shapes and strides (best of 3), in turn with the updates in every repeat "
                  "(medians), plus the attention's products at the large mm's rate. *At the "
                  "large mm's rate*: those FLOPs at a 2048² mm's best rate, a rate no shape of "
                  "the update reaches.", "",
                  "| config | normalizer | fused | threads | ms | bound at the update's shapes "
                  "ms | of it | bound at the large mm's rate ms | of it |",
                  "|---|---|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
        scal, rss, calls = [], None, []
        for r in result["update"]:
            if "of_matmul_bound" in r:
                shape = (f"{r['shape_bound_ms']} | {100 * r['of_shape_bound']:.0f}%"
                         if "shape_bound_ms" in r else "– | –")  # fmt: skip
                lines.append(f"| {r['config']} | {r['normalizer']} | {r['fused']} | "
                             f"{r['threads']} | {r['ms']:.1f} | {shape} | "
                             f"{r['matmul_bound_ms']} | "
                             f"{100 * r['of_matmul_bound']:.0f}% |")  # fmt: skip
            elif "calls" in r:
                calls.append(r)
            elif "ratio" in r:
                scal.append(r)
            else:
                rss = r["peak_rss_mib"]
        if scal:
            big = [k for k in scal[0] if k.startswith("ms_") and k != "ms_8"][0]
            lines += [
                "",
                f"| shared update | normalizer | fused | 8 agents ms | "
                f"{big[3:]} agents ms | ratio | FLOP floor |",
                "|---|---|---|---:|---:|---:|---:|",
            ]
            for r in scal:
                lines.append(f"| {r['config']} | {r['normalizer']} | {r['fused']} | "
                             f"{r['ms_8']:.0f} | {r[big]:.0f} | {r['ratio']}× | "
                             f"{r['flop_floor_ratio']}× |")  # fmt: skip
        for r in calls:
            lines += ["", f"The bound's calls, {r['config']}, {r['threads']} thread(s), largest "
                      f"first (the attention's products at the large mm's rate: "
                      f"{r['products_ms_at_peak']} ms):", "",
                      "| matmul | calls | ms each, alone | ms | GFLOP/s |",
                      "|---|---:|---:|---:|---:|"]  # fmt: skip
            for c in r["calls"]:
                lines.append(f"| `{c['call']}` | {c['count']} | {c['ms_each']} | {c['ms']} | "
                             f"{c['gflops']} |")  # fmt: skip
        if rss is not None:
            lines += ["", f"Peak RSS of the process: {rss} MiB."]
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sections = ["rows", "chain", "blocks", "build", "update"]
    parser.add_argument("--sections", nargs="+", default=sections, choices=sections)
    parser.add_argument("--repeats", type=int, default=11)
    parser.add_argument("--update-repeats", type=int, default=6)
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--big", type=int, default=64, help="agents of the large shared update")
    parser.add_argument("--note", default="")
    parser.add_argument("--out", default=str(HERE / "results" / "attention_chain"))
    add_allocator_argument(parser)
    args = parser.parse_args(argv)
    allocator = apply_allocator(args.allocator)
    result = {
        # the thread count where one is timed (each section sets it; rows name theirs)
        "machine": machine_line(args.threads[0] if len(args.threads) == 1 else None),
        "allocator": allocator,
        "command": "python -m benchmarks.attention_chain " + shlex.join(sys.argv[1:]),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "note": args.note,
        "load_before": [round(x, 2) for x in os.getloadavg()],
    }
    if "rows" in args.sections:
        result["rows"] = rows_section(args.repeats)
    if "chain" in args.sections:
        result["chain"] = [r for t in args.threads for r in chain_section(args.repeats, t)]
    if "blocks" in args.sections:
        result["blocks"] = [r for t in args.threads for r in blocks_section(args.repeats, t)]
    if "build" in args.sections:
        result["build"] = build_section()
    if "update" in args.sections:
        result["update"] = update_section(args.update_repeats, args.threads, args.big)
    result["load_after"] = [round(x, 2) for x in os.getloadavg()]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    out.with_suffix(".md").write_text(markdown(result))
    print(markdown(result))


if __name__ == "__main__":
    main()

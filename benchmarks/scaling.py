"""Critic and update cost against the number of agents: Rover-Tower layouts of 8 to 256 agents.

    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.scaling            # all, ~10 min
    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.scaling --agents 8 16 --repeats 2

Each configuration (N agents = N/2 rovers + N/2 towers with Rover-Tower's scaled observation
sizes, batch 1024, shared or unshared parameters, softmax or γ-sparsemax γ = 0.1) runs in a
fresh process: ``MAACUpdater.update`` timed as in :mod:`benchmarks.update` (the trainer's
code), its critic step (critic forward + backward + Adam) and policy step, and the process's
peak resident memory. The exponent ``k`` of ``time ∝ N^k`` is a least-squares fit in log-log.
Writes ``benchmarks/results/scaling.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def groups_for(n_agents: int) -> dict:
    if n_agents % 2:
        raise SystemExit(f"error: --agents {n_agents}: Rover-Tower needs an even number")
    p = n_agents // 2
    return {"rover": (p, p + 9, 5), "tower": (p, p + 4, 5)}


#: the kinds of work a profiled update's self CPU time is split into
KINDS = (
    "attention matmuls (q·k, weights·values: N² per sample)",
    "per-agent layers (matmuls: N per sample)",
    "normalizer and the rest (elementwise, reductions, optimizer)",
)


def op_kind(name: str, shapes: list, n_agents: int) -> str:
    """Which of :data:`KINDS` an operator's self time belongs to.

    The attention's batched matmuls run over ``batch × heads`` matrices of ``N`` rows (the
    blocked attention's over a block's ``samples × heads``, which may be fewer than ``N``); the
    per-agent layers' batched matmuls over one matrix per agent (at most ``N``) of ``batch``
    rows, their plain matmuls over none: the first input's leading size, else its rows, tell
    them apart.
    """
    if name in ("aten::bmm", "aten::baddbmm"):
        first = shapes[0] if shapes and shapes[0] else []
        lead = first[0] if first else 0
        rows_are_agents = len(first) == 3 and first[1] == n_agents
        return KINDS[0] if lead > n_agents or rows_are_agents else KINDS[1]
    if name in ("aten::mm", "aten::addmm"):
        return KINDS[1]
    return KINDS[2]


def profile_update(upd, data, n_agents: int, top: int = 6) -> dict:
    """Self CPU ms of one profiled update, by :data:`KINDS` and for the ``top`` operators."""
    from torch.profiler import profile

    with profile(record_shapes=True) as prof:
        upd(data)
    kinds = dict.fromkeys(KINDS, 0.0)
    ops: dict[str, float] = {}
    for evt in prof.key_averages(group_by_input_shape=True):
        ms = evt.self_cpu_time_total / 1e3
        kinds[op_kind(evt.key, evt.input_shapes, n_agents)] += ms
        ops[evt.key] = ops.get(evt.key, 0.0) + ms
    best = sorted(ops.items(), key=lambda kv: -kv[1])[:top]
    return {
        "kinds_ms": {k: round(v, 1) for k, v in kinds.items()},
        "top_ops_ms": {k: round(v, 1) for k, v in best},
        "total_ms": round(sum(ops.values()), 1),
    }


#: the agent count every ratio is taken against
BASE_AGENTS = 8


def measure_one(
    n_agents: int,
    shared: bool,
    normalizer: str,
    batch: int,
    repeats: int,
    profiled=False,
    fused: str = "off",
    allocator: str = "keep",
) -> dict:
    """In this process: median update, critic and policy step ms, and the peak RSS; with
    ``profiled``, one more update under torch.profiler (:func:`profile_update`).

    ``allocator="keep"`` first makes ``malloc`` keep freed memory, as ``train.py`` does
    (:func:`~torchrl_sparse_attn.allocator.keep_freed_memory`); ``"default"`` leaves glibc's.

    Above ``BASE_AGENTS`` agents the same setting's 8-agent update is timed too, in turn with
    this one (8, N, 8, N, ...; built after the peak RSS of N's update is read): the ratio of the
    two medians is then taken under the same machine state, where this VM's rate drifts by up
    to 2x over minutes (``base_update_ms``).
    """
    import torch

    from benchmarks.update import Update, apply_allocator, make_batch

    ran_under = apply_allocator(allocator)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    groups = groups_for(n_agents)
    upd = Update(groups, normalizer, share_params=shared, fused=fused)
    data = make_batch(groups, batch, torch.Generator().manual_seed(1))
    upd(data)  # warm-up
    peak = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    base_times = None
    if n_agents > BASE_AGENTS:
        base_groups = groups_for(BASE_AGENTS)
        base = Update(base_groups, normalizer, share_params=shared, fused=fused)
        base_data = make_batch(base_groups, batch, torch.Generator().manual_seed(1))
        base(base_data)
        times, base_times = [], []
        for _ in range(repeats):
            base_times.append(base(base_data))
            times.append(upd(data))
        base_times.append(base(base_data))
    else:
        times = [upd(data) for _ in range(repeats)]
    row = {
        "agents": n_agents,
        "shared": shared,
        "normalizer": normalizer,
        "fused": fused,
        "allocator": ran_under,
        "batch": batch,
        "update_ms": round(statistics.median(t[3] for t in times) * 1e3, 1),
        "critic_step_ms": round(statistics.median(t[0] for t in times) * 1e3, 1),
        "policy_step_ms": round(statistics.median(t[1] for t in times) * 1e3, 1),
        "peak_rss_mib": peak,
        "parameters": sum(p.numel() for p in upd.loss.parameters()),
    }
    if base_times is not None:
        row["base_update_ms"] = round(statistics.median(t[3] for t in base_times) * 1e3, 1)
    if profiled:  # after the peak RSS is read: the profiler's own memory stays out of it
        row["profile"] = profile_update(upd, data, n_agents)
    return row


def _allocator(row: dict) -> str:
    """The allocator setting a row ran under (rows from before ``--allocator``: glibc's)."""
    return "keep" if row.get("allocator") == "keep" else "default"


def fit_exponent(points: list[tuple[float, float]]) -> float:
    """Least-squares slope of log(y) against log(x)."""
    xs = [math.log(x) for x, _ in points]
    ys = [math.log(y) for _, y in points]
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)


def flop_ratio(n_agents: int, batch: int, base: int = 8) -> float:
    """Matmul FLOPs of an update at ``n_agents`` over those at ``base`` (the count of
    :mod:`benchmarks.update`, without the agent-id columns shared parameters add): the ratio an
    implementation at a constant fraction of the matmul rate would show."""
    from benchmarks.update import update_flops

    return (
        update_flops(groups_for(n_agents), batch)["update"]
        / update_flops(groups_for(base), batch)["update"]
    )


def _profile_lines(rows: list[dict]) -> list[str]:
    """Where the time of the smallest and largest profiled team goes, kind by kind."""
    lines = []

    def setting(r):
        return r["normalizer"], r["shared"], r.get("fused", "off"), _allocator(r)

    for norm, shared, fused, alloc in dict.fromkeys(setting(r) for r in rows):
        sel = sorted(
            (r for r in rows if "profile" in r and setting(r) == (norm, shared, fused, alloc)),
            key=lambda r: r["agents"],
        )
        if len(sel) < 2:
            continue
        lo, hi = sel[0], sel[-1]
        n0, n1 = lo["agents"], hi["agents"]
        params = "shared" if shared else "unshared"
        lines += [
            "",
            f"### {norm}, {params}, fused={fused}, allocator={alloc}, {n0} vs {n1} agents",
            "",
            f"| kind of work | {n0} agents ms | {n1} agents ms | growth | share at {n1} |",
            "|---|---:|---:|---:|---:|",
        ]
        for kind in KINDS:
            a, b = lo["profile"]["kinds_ms"][kind], hi["profile"]["kinds_ms"][kind]
            share = b / hi["profile"]["total_ms"]
            growth = f"{b / a:.1f}x" if a else "n/a"
            lines.append(f"| {kind} | {a:,.1f} | {b:,.1f} | {growth} | {share:.0%} |")
        a, b = lo["profile"]["total_ms"], hi["profile"]["total_ms"]
        lines.append(f"| total | {a:,.1f} | {b:,.1f} | {b / a:.1f}x | 100% |")
        tops = ", ".join(f"`{k}` {v:,.0f}" for k, v in hi["profile"]["top_ops_ms"].items())
        lines += ["", f"Top operators at {n1} agents (self ms): {tops}."]
    if not lines:
        return []
    return [
        "",
        "## Where the time goes",
        "",
        "Self CPU time of one more update under torch.profiler (its overhead included, so the "
        "totals exceed the timed update).",
        *lines,
    ]


#: #27's goals for the shared-parameter update: (agents, the most it may be of the 8-agent
#: update, as a factor of the FLOP floor's ratio or as a plain ratio)
GOALS = {64: ("ratio", 11.0), 128: ("of floor", 1.3), 256: ("of floor", 1.3)}


def _goals(name: str, base: dict, rows: list[dict], batch: int) -> list[str]:
    """The goal lines for one setting's shared-parameter rows (8 agents the base)."""
    out = []
    for r in rows:
        if r["agents"] not in GOALS:
            continue
        kind, limit = GOALS[r["agents"]]
        floor = flop_ratio(r["agents"], batch)
        base_ms = r.get("base_update_ms", base["update_ms"])
        ratio = r["update_ms"] / base_ms
        if kind == "ratio":
            met, want = ratio <= limit, f"≤ {limit:g}× the 8-agent one"
        else:
            met, want = ratio <= limit * floor, f"within {limit:g}× of the FLOP floor's ratio"
        out.append(
            f"{name}: the {r['agents']}-agent update {want}: {ratio:.2f}× "
            f"({r['update_ms']:,.0f} vs {base_ms:,.0f} ms; FLOP floor {floor:.2f}×, "
            f"{ratio / floor:.2f}× of it; peak RSS {r['peak_rss_mib']:,.0f} MiB): "
            f"{'met' if met else 'missed'}"
        )
    return out


def markdown(result: dict) -> str:
    lines = [
        "# Critic and update cost vs the number of agents",
        "",
        f"- Machine: {result['machine']}",
        f"- Command: `{result['command']}`",
        f"- Load average before / after: {result['load_before']} / {result['load_after']}.",
        "",
        "| agents | params | normalizer | fused | allocator | update ms | critic step ms "
        "| policy step ms "
        "| peak RSS MiB | 8-agent update in turn, ms | update / 8-agent | matmul FLOPs / 8-agent |",
        "|---:|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['agents']} | {'shared' if r['shared'] else 'unshared'} | {r['normalizer']} "
            f"| {r.get('fused', 'off')} | {_allocator(r)} | {r['update_ms']:,.1f} "
            f"| {r['critic_step_ms']:,.1f} "
            f"| {r['policy_step_ms']:,.1f} "
            f"| {r['peak_rss_mib']:,.0f} | {r.get('base_update_ms', '–')} | {r['ratio_to_8']:.2f}x "
            f"| {flop_ratio(r['agents'], r['batch']):.2f}x |"
        )
    lines += ["", "| setting | exponent k (update ms ∝ N^k) | critic step k |", "|---|---:|---:|"]
    for name, f in result["fits"].items():
        lines.append(f"| {name} | {f['update']:.2f} | {f['critic_step']:.2f} |")
    lines += ["", "## Goal", ""]
    for g in result["goals"]:
        lines.append(f"- {g}")
    lines += _profile_lines(result["rows"])
    lines += ["", result["note"], ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    from benchmarks.update import ALLOCATORS

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[8, 16, 32, 64])
    parser.add_argument("--normalizers", nargs="+", default=["softmax", "sparsemax"])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=str(HERE / "results" / "scaling"))
    parser.add_argument("--note", default="")
    parser.add_argument("--params", nargs="+", default=["shared", "unshared"],
                        choices=["shared", "unshared"])  # fmt: skip
    parser.add_argument("--fused", nargs="+", default=["off"], choices=["off", "cpp"],
                        help="the attention chain's route (attn.fused)")  # fmt: skip
    parser.add_argument("--allocator", nargs="+", default=["keep"], choices=list(ALLOCATORS),
                        help="keep: malloc keeps freed memory, as train.py runs")  # fmt: skip
    parser.add_argument("--one", nargs=3, metavar=("AGENTS", "SHARED", "NORMALIZER"))
    parser.add_argument(
        "--profile",
        action="store_true",
        help="profile one more update at the smallest and largest N (where the time goes)",
    )
    parser.add_argument(
        "--render", action="store_true", help="rewrite the .md from the saved .json, no timing"
    )
    args = parser.parse_args(argv)
    if args.render:
        result = json.loads(Path(args.out + ".json").read_text())
        Path(args.out + ".md").write_text(markdown(result))
        return
    if args.one:
        n, shared, norm = int(args.one[0]), args.one[1] == "shared", args.one[2]
        row = measure_one(
            n,
            shared,
            norm,
            args.batch,
            args.repeats,
            args.profile,
            args.fused[0],
            args.allocator[0],
        )
        print(json.dumps(row))
        return
    from torchrl_sparse_attn.hardware import machine_line

    load_before = [round(x, 2) for x in os.getloadavg()]
    rows = []
    settings = [
        (norm, params == "shared", fused, alloc)
        for norm in args.normalizers
        for params in args.params
        for fused in args.fused
        for alloc in args.allocator
    ]
    for norm, shared, fused, alloc in settings:
        for n in args.agents:
            cmd = [
                sys.executable,
                "-m",
                "benchmarks.scaling",
                "--one",
                str(n),
                "shared" if shared else "unshared",
                norm,
                "--batch",
                str(args.batch),
                "--repeats",
                str(args.repeats),
                "--fused",
                fused,
                "--allocator",
                alloc,
            ]
            if args.profile and n in (min(args.agents), max(args.agents)):
                cmd.append("--profile")
            out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
            if out.returncode != 0:
                raise SystemExit(
                    f"error: N={n} {norm} fused={fused} allocator={alloc} failed: "
                    f"{out.stderr[-2000:]}"
                )
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            print(
                f"N={n:3d} {'shared' if shared else 'unshared':8s} {norm:9s} fused={fused:3s} "
                f"allocator={alloc:7s} "
                f"update {r['update_ms']:9.1f} ms  critic {r['critic_step_ms']:9.1f} ms  "
                f"peak {r['peak_rss_mib']:7.0f} MiB",
                flush=True,
            )
    fits, goals = {}, []
    for norm, shared, fused, alloc in settings:
        sel = [
            r
            for r in rows
            if r["normalizer"] == norm
            and r["shared"] == shared
            and r.get("fused", "off") == fused
            and _allocator(r) == alloc
        ]
        base = next((r for r in sel if r["agents"] == 8), sel[0])
        for r in sel:
            # against the 8-agent update timed in turn with it where there is one
            r["ratio_to_8"] = r["update_ms"] / r.get("base_update_ms", base["update_ms"])
        name = f"{norm}, {'shared' if shared else 'unshared'}, fused={fused}, allocator={alloc}"
        if len(sel) > 1:
            fits[name] = {
                "update": fit_exponent([(r["agents"], r["update_ms"]) for r in sel]),
                "critic_step": fit_exponent([(r["agents"], r["critic_step_ms"]) for r in sel]),
            }
        if shared and base["agents"] == 8:
            goals += _goals(name, base, sel, args.batch)
    result = {
        "machine": machine_line(int(os.environ.get("OMP_NUM_THREADS", "1"))),
        "command": "OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.scaling "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "load_before": load_before,
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "rows": rows,
        "fits": fits,
        "goals": goals,
        "note": args.note,
    }
    for g in goals:
        print(g)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out + ".json").write_text(json.dumps(result, indent=1) + "\n")
        Path(args.out + ".md").write_text(markdown(result))
        print(f"wrote {args.out}.json and {args.out}.md")


if __name__ == "__main__":
    main()

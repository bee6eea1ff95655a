"""Critic and update cost against the number of agents: Rover-Tower layouts of 8 to 64 agents.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/scaling.py            # all, ~10 min
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/scaling.py --agents 8 16 --repeats 2

Each configuration (N agents = N/2 rovers + N/2 towers with Rover-Tower's scaled observation
sizes, batch 1024, shared or unshared parameters, softmax or γ-sparsemax γ = 0.1) runs in a
fresh process: ``MAACUpdater.update`` timed as in ``benchmarks/update.py`` (the trainer's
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


def measure_one(n_agents: int, shared: bool, normalizer: str, batch: int, repeats: int) -> dict:
    """In this process: median update, critic and policy step ms, and the peak RSS."""
    import torch

    sys.path.insert(0, str(HERE))
    from update import Update, make_batch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    groups = groups_for(n_agents)
    upd = Update(groups, normalizer, share_params=shared)
    data = make_batch(groups, batch, torch.Generator().manual_seed(1))
    upd(data)  # warm-up
    times = [upd(data) for _ in range(repeats)]
    return {
        "agents": n_agents,
        "shared": shared,
        "normalizer": normalizer,
        "batch": batch,
        "update_ms": round(statistics.median(t[3] for t in times) * 1e3, 1),
        "critic_step_ms": round(statistics.median(t[0] for t in times) * 1e3, 1),
        "policy_step_ms": round(statistics.median(t[1] for t in times) * 1e3, 1),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "parameters": sum(p.numel() for p in upd.loss.parameters()),
    }


def fit_exponent(points: list[tuple[float, float]]) -> float:
    """Least-squares slope of log(y) against log(x)."""
    xs = [math.log(x) for x, _ in points]
    ys = [math.log(y) for _, y in points]
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)


def flop_ratio(n_agents: int, batch: int, base: int = 8) -> float:
    """Matmul FLOPs of an update at ``n_agents`` over those at ``base`` (benchmarks/update.py's
    count, without the agent-id columns shared parameters add): the ratio an implementation
    at a constant fraction of the matmul rate would show."""
    sys.path.insert(0, str(HERE))
    from update import update_flops

    return (
        update_flops(groups_for(n_agents), batch)["update"]
        / update_flops(groups_for(base), batch)["update"]
    )


def markdown(result: dict) -> str:
    lines = [
        "# Critic and update cost vs the number of agents",
        "",
        f"- Machine: {result['machine']}",
        f"- Command: `{result['command']}`",
        f"- Load average before / after: {result['load_before']} / {result['load_after']}.",
        "",
        "| agents | params | normalizer | update ms | critic step ms | policy step ms "
        "| peak RSS MiB | update / 8-agent | matmul FLOPs / 8-agent |",
        "|---:|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['agents']} | {'shared' if r['shared'] else 'unshared'} | {r['normalizer']} "
            f"| {r['update_ms']:,.1f} | {r['critic_step_ms']:,.1f} | {r['policy_step_ms']:,.1f} "
            f"| {r['peak_rss_mib']:,.0f} | {r['ratio_to_8']:.2f}x "
            f"| {flop_ratio(r['agents'], r['batch']):.2f}x |"
        )
    lines += ["", "| setting | exponent k (update ms ∝ N^k) | critic step k |", "|---|---:|---:|"]
    for name, f in result["fits"].items():
        lines.append(f"| {name} | {f['update']:.2f} | {f['critic_step']:.2f} |")
    lines += ["", "## Goal", ""]
    for g in result["goals"]:
        lines.append(f"- {g}")
    lines += ["", result["note"], ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[8, 16, 32, 64])
    parser.add_argument("--normalizers", nargs="+", default=["softmax", "sparsemax"])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=str(HERE / "results" / "scaling"))
    parser.add_argument("--note", default="")
    parser.add_argument("--one", nargs=3, metavar=("AGENTS", "SHARED", "NORMALIZER"))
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
        print(json.dumps(measure_one(n, shared, norm, args.batch, args.repeats)))
        return
    sys.path.insert(0, str(REPO))
    from torchrl_sparse_attn.hardware import machine_line

    load_before = [round(x, 2) for x in os.getloadavg()]
    rows = []
    for norm in args.normalizers:
        for shared in (True, False):
            for n in args.agents:
                cmd = [
                    sys.executable,
                    __file__,
                    "--one",
                    str(n),
                    "shared" if shared else "unshared",
                    norm,
                    "--batch",
                    str(args.batch),
                    "--repeats",
                    str(args.repeats),
                ]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True)
                rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
                r = rows[-1]
                print(
                    f"N={n:3d} {'shared' if shared else 'unshared':8s} {norm:9s} "
                    f"update {r['update_ms']:9.1f} ms  critic {r['critic_step_ms']:9.1f} ms  "
                    f"peak {r['peak_rss_mib']:7.0f} MiB",
                    flush=True,
                )
    fits, goals = {}, []
    for norm in args.normalizers:
        for shared in (True, False):
            sel = [r for r in rows if r["normalizer"] == norm and r["shared"] == shared]
            base = next((r for r in sel if r["agents"] == 8), sel[0])
            for r in sel:
                r["ratio_to_8"] = r["update_ms"] / base["update_ms"]
            name = f"{norm}, {'shared' if shared else 'unshared'}"
            if len(sel) > 1:
                fits[name] = {
                    "update": fit_exponent([(r["agents"], r["update_ms"]) for r in sel]),
                    "critic_step": fit_exponent([(r["agents"], r["critic_step_ms"]) for r in sel]),
                }
            top = max(sel, key=lambda r: r["agents"])
            if shared and base["agents"] == 8 and top["agents"] == 64:
                met = top["ratio_to_8"] <= 8
                goals.append(
                    f"{norm}: a shared-parameter update at 64 agents ≤ 8× the 8-agent one: "
                    f"{top['ratio_to_8']:.2f}× ({top['update_ms']:,.0f} vs "
                    f"{base['update_ms']:,.0f} ms): {'met' if met else 'missed'}; the matmul "
                    f"FLOPs alone grow {flop_ratio(64, args.batch):.2f}× (attention's q·k and "
                    "weights·values are N² per sample)"
                )
    result = {
        "machine": machine_line(int(os.environ.get("OMP_NUM_THREADS", "1"))),
        "command": "OMP_NUM_THREADS=1 .venv/bin/python benchmarks/scaling.py "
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

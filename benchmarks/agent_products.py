"""The attention's products at N agents: the C++ agent-major products against ``bmm``.

    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.agent_products
    .venv/bin/python -m benchmarks.agent_products --agents 4 8 16 32 --threads 1 2

Forward and backward of the critic's two attention products, logits ``q_i · k_j`` and attended
values ``Σ_j w_ij v_j`` (batch 1024, 4 heads of 32), from agent-major ``q, k, v`` ``[N, M, 128]``
to the agent-major result, as the critic computes them: today's ``bmm`` path (the permutes to
``[M, H, N, dh]``, whose copies ``bmm`` makes, and the permute of the result back) against
:func:`torchrl_sparse_attn.fused.products.pair_dots` / ``weighted_sum``. The softmax between
them is the same on both sides. Interleaved in one process, medians; the crossover it finds is
the critic's :data:`~torchrl_sparse_attn.fused.products.MAX_AGENTS`.

Writes ``benchmarks/results/agent_products.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import torch

from benchmarks.attention_chain import interleaved
from torchrl_sparse_attn.fused import products
from torchrl_sparse_attn.hardware import machine_line

HERE = Path(__file__).resolve().parent
HEADS, HEAD_DIM, BATCH = 4, 32, 1024


def _inputs(n: int, m: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(n)
    return [torch.randn(n, m, HEADS * HEAD_DIM, generator=g).requires_grad_() for _ in range(3)]


def bmm_path(q, k, v):
    n, m, c = q.shape

    def heads(t):
        return t.reshape(n, m, HEADS, HEAD_DIM).permute(1, 2, 0, 3)

    w = torch.softmax(heads(q) @ heads(k).transpose(-1, -2), dim=-1)
    return (w @ heads(v)).permute(2, 0, 1, 3).reshape(n, m, c)


def products_path(q, k, v):
    w = torch.softmax(products.pair_dots(q, k, HEADS), dim=-1)
    return products.weighted_sum(w, v)


def time_agents(n: int, repeats: int) -> dict:
    q, k, v = _inputs(n, BATCH)
    grad = torch.randn(n, BATCH, HEADS * HEAD_DIM, generator=torch.Generator().manual_seed(7))

    def run(path):
        def fn():
            out = path(q, k, v)
            torch.autograd.grad(out, (q, k, v), grad)

        return fn

    with torch.no_grad():
        diff = (bmm_path(q, k, v) - products_path(q, k, v)).abs().max().item()
    ms = interleaved({"bmm": run(bmm_path), "products": run(products_path)}, repeats)
    return {"agents": n, **{f"{k}_ms": round(v, 3) for k, v in ms.items()},
            "speedup": round(ms["bmm"] / ms["products"], 2), "max_abs_diff": diff}  # fmt: skip


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--agents", nargs="+", type=int, default=[4, 8, 12, 16, 24, 32, 64])
    parser.add_argument("--threads", nargs="+", type=int, default=[1])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--out", default=str(HERE / "results" / "agent_products"))
    args = parser.parse_args(argv)
    if not products.available():
        raise SystemExit("error: the C++ extension does not build here (no compiler?)")
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for n in args.agents:
            row = {"threads": threads, **time_agents(n, args.repeats)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    command = "python -m benchmarks.agent_products " + shlex.join(
        sys.argv[1:] if argv is None else argv
    )
    record = {"machine": machine_line(), "command": command, "rows": rows}
    Path(args.out + ".json").write_text(json.dumps(record, indent=2) + "\n")
    lines = [
        f"Machine: {machine_line(args.threads[0]).split(', ')[0]}, torch {torch.__version__}. "
        f"Command: `{command}` (forward + backward of logits and attended values, batch {BATCH}, "
        f"{HEADS} heads of {HEAD_DIM}, the softmax between them on both sides; interleaved, "
        f"median of {args.repeats}).",
        "",
        "| threads | agents | bmm path ms | products ms | speedup | max abs diff |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['threads']} | {r['agents']} | {r['bmm_ms']:.2f} | {r['products_ms']:.2f} "
            f"| {r['speedup']:.2f}× | {r['max_abs_diff']:.1e} |"
        )
    wins = [r["agents"] for r in rows if r["speedup"] > 1.0 and r["threads"] == args.threads[0]]
    lines += ["", f"The critic takes the products up to `MAX_AGENTS = {products.MAX_AGENTS}` "
              f"agents; faster here at {wins or 'no agent count'}."]  # fmt: skip
    Path(args.out + ".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

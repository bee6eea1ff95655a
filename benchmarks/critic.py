"""Speed of SparseAttentionCritic: batched softmax vs batched γ-sparsemax vs a per-agent loop.

Times the critic's forward pass (under ``torch.no_grad``, as for target values) and its
forward + backward pass (``sum(Q) + sum(attention_reg)``, as in an update) in train mode (batch
statistics, as during MAAC's updates), for each number of agents and batch size. The loop is
``ReferenceLoopAttentionCritic``: one ``nn.Linear`` per agent and per head and a Python loop
over both, the way MAAC's reference code is written, holding the batched critic's weights.
Implementations are interleaved within every repeat, so that a noisy neighbour slows all of
them alike, and the median over repeats is reported.

From the repository root::

    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.critic

Writes ``benchmarks/results/critic.json`` and ``benchmarks/results/critic.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
import torchrl  # noqa: E402

from torchrl_sparse_attn.critic import AttentionCriticGroupSpec, SparseAttentionCritic  # noqa: E402
from torchrl_sparse_attn.testing import ReferenceLoopAttentionCritic  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
IMPLS = ("softmax", "sparsemax", "loop")


def gemm_gflop(batch: int, n: int, obs_dim: int, n_actions: int, hidden: int) -> float:
    """Matmul work of one forward pass in GFLOP (2 per multiply-add), the same for every impl."""
    per_agent = (
        (obs_dim + n_actions) * hidden  # state-action encoder
        + obs_dim * hidden  # state encoder
        + 3 * hidden * hidden  # query, key, value
        + 2 * (n - 1) * hidden  # logits and the weighted sum over the others
        + 2 * hidden * hidden  # Q head, hidden layer
        + hidden * n_actions  # Q head, output layer
    )
    return 2.0 * batch * n * per_agent / 1e9


def build(n: int, obs_dim: int, n_actions: int, gamma: float, seed: int):
    torch.manual_seed(seed)
    specs = {"agent": AttentionCriticGroupSpec(n, obs_dim, n_actions)}
    soft = SparseAttentionCritic(specs, normalizer="softmax", return_attention=True)
    sparse = SparseAttentionCritic(
        specs, normalizer="sparsemax", gamma=gamma, return_attention=True
    )
    sparse.load_state_dict(soft.state_dict())
    loop = ReferenceLoopAttentionCritic.from_net(soft.module)
    return {"softmax": soft.module, "sparsemax": sparse.module, "loop": loop}


def make_inputs(batch: int, n: int, obs_dim: int, n_actions: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, n, obs_dim, generator=gen)
    act = torch.randint(n_actions, (batch, n), generator=gen)
    return [obs], [act]


def time_forward(net, obs, act) -> float:
    start = time.perf_counter()
    with torch.no_grad():
        net.compute(obs, act)
    return time.perf_counter() - start


def time_forward_backward(net, obs, act) -> float:
    for p in net.parameters():
        p.grad = None
    start = time.perf_counter()
    values, _, regs = net.compute(obs, act)
    loss = sum(v.sum() for v in values) + sum(r.sum() for r in regs)
    loss.backward()
    return time.perf_counter() - start


def measure(args, n: int, batch: int) -> dict:
    nets = build(n, args.obs_dim, args.n_actions, args.gamma, args.seed)
    obs, act = make_inputs(batch, n, args.obs_dim, args.n_actions, args.seed)
    times = {(impl, mode): [] for impl in IMPLS for mode in ("forward", "forward_backward")}
    for rep in range(args.warmup + args.repeats):
        for impl in IMPLS:
            net = nets[impl].train()
            t_f = time_forward(net, obs, act)
            t_fb = time_forward_backward(net, obs, act)
            if rep >= args.warmup:
                times[impl, "forward"].append(t_f)
                times[impl, "forward_backward"].append(t_fb)
    flop = gemm_gflop(batch, n, args.obs_dim, args.n_actions, 128)
    rows = []
    for impl in IMPLS:
        for mode in ("forward", "forward_backward"):
            ts = times[impl, mode]
            med = statistics.median(ts)
            work = flop if mode == "forward" else 3 * flop
            rows.append(
                {
                    "n_agents": n,
                    "batch": batch,
                    "impl": impl,
                    "mode": mode,
                    "median_ms": 1e3 * med,
                    "min_ms": 1e3 * min(ts),
                    "max_ms": 1e3 * max(ts),
                    "gflop_per_s": work / med,
                    "repeats": len(ts),
                    "times_ms": [1e3 * t for t in ts],
                }
            )
    return rows


def ratio(rows, n, batch, mode, num, den):
    """Median over repeat rounds of the per-round time ratio ``num / den``.

    Both were timed back to back in every round, so a burst of load from another job tends to
    hit both; pairing them cancels much of the noise a ratio of medians would keep.
    """

    def get(impl):
        return next(
            r["times_ms"]
            for r in rows
            if (r["n_agents"], r["batch"], r["impl"], r["mode"]) == (n, batch, impl, mode)
        )

    return statistics.median(a / b for a, b in zip(get(num), get(den)))


def machine_info(args) -> dict:
    from torchrl_sparse_attn.hardware import cpu_model

    cpu = cpu_model()
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    return {
        "cpu": cpu,
        "logical_cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "platform": platform.platform(),
        "git_commit": commit,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "load_average_1_5_15": list(os.getloadavg()),
        "command": "OMP_NUM_THREADS=1 "
        + " ".join(
            shlex.quote(a) for a in [".venv/bin/python", "-m", "benchmarks.critic", *sys.argv[1:]]
        ),
    }


def summary(rows, args) -> dict:
    out = {}
    for batch in args.batch:
        for n in args.agents:
            key = f"n{n}_b{batch}"
            out[key] = {
                "loop_over_batched_forward": ratio(rows, n, batch, "forward", "loop", "softmax"),
                "loop_over_batched_forward_backward": ratio(
                    rows, n, batch, "forward_backward", "loop", "softmax"
                ),
                "sparsemax_over_softmax_forward": ratio(
                    rows, n, batch, "forward", "sparsemax", "softmax"
                ),
                "sparsemax_over_softmax_forward_backward": ratio(
                    rows, n, batch, "forward_backward", "sparsemax", "softmax"
                ),
            }
    return out


def format_table(rows, summ, args) -> str:
    lines = [
        "| batch | agents | mode | softmax (ms) | γ-sparsemax (ms) | loop (ms) | loop / softmax "
        "| sparsemax / softmax | softmax GFLOP/s | loop GFLOP/s |",
        "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for batch in args.batch:
        for n in args.agents:
            for mode in ("forward", "forward_backward"):
                sel = {
                    r["impl"]: r
                    for r in rows
                    if (r["n_agents"], r["batch"], r["mode"]) == (n, batch, mode)
                }
                s = summ[f"n{n}_b{batch}"]
                lines.append(
                    f"| {batch} | {n} | {mode.replace('_', '+')} "
                    f"| {sel['softmax']['median_ms']:.1f} | {sel['sparsemax']['median_ms']:.1f} "
                    f"| {sel['loop']['median_ms']:.1f} "
                    f"| {s['loop_over_batched_' + mode]:.2f}× "
                    f"| {s['sparsemax_over_softmax_' + mode]:.2f} "
                    f"| {sel['softmax']['gflop_per_s']:.0f} | {sel['loop']['gflop_per_s']:.0f} |"
                )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[8, 16, 32])
    parser.add_argument("--batch", type=int, nargs="+", default=[1024, 128])
    parser.add_argument("--obs-dim", type=int, default=32)
    parser.add_argument("--n-actions", type=int, default=5)
    parser.add_argument("--gamma", type=float, default=0.1)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    load_start = os.getloadavg()[0]
    rows = []
    for batch in args.batch:
        for n in args.agents:
            rows += measure(args, n, batch)
            print(f"measured batch={batch} agents={n}", file=sys.stderr, flush=True)
    summ = summary(rows, args)
    table = format_table(rows, summ, args)
    info = machine_info(args)
    info["load_average_start"] = load_start
    print(table)

    if args.no_write:
        return 0
    RESULTS.mkdir(parents=True, exist_ok=True)
    config = {k: v for k, v in vars(args).items() if k != "no_write"}
    config["hidden_dim"], config["n_heads"] = 128, 4
    payload = {"machine": info, "config": config, "results": rows, "summary": summ}
    (RESULTS / "critic.json").write_text(json.dumps(payload, indent=2) + "\n")
    (RESULTS / "critic.md").write_text(markdown(table, summ, info, args))
    return 0


def markdown(table, summ, info, args) -> str:
    b0, n0 = args.batch[0], args.agents[0]
    speed = summ[f"n{n0}_b{b0}"]
    speed_ok = (
        min(speed["loop_over_batched_forward"], speed["loop_over_batched_forward_backward"]) >= 3
    )
    sparse_lines = []
    sparse_ok = True
    for n in args.agents:
        v = summ[f"n{n}_b{b0}"]
        worst = max(
            v["sparsemax_over_softmax_forward"], v["sparsemax_over_softmax_forward_backward"]
        )
        sparse_ok &= worst <= 1.10
        sparse_lines.append(
            f"  - {n} agents: {v['sparsemax_over_softmax_forward']:.2f} (forward), "
            f"{v['sparsemax_over_softmax_forward_backward']:.2f} (forward+backward)"
        )
    speed_lines = [
        f"  - {n} agents: {summ[f'n{n}_b{b0}']['loop_over_batched_forward']:.2f}× (forward), "
        f"{summ[f'n{n}_b{b0}']['loop_over_batched_forward_backward']:.2f}× (forward+backward)"
        for n in args.agents
    ]
    verdict = {True: "**met**", False: "**missed**"}
    why_speed = f"""
Why the speed-up is small at {n0} agents and batch {b0}: on one CPU thread the critic is bound
by its matmuls, and the loop does the same matmuls. Its per-agent GEMMs (`[{b0}, 128] × [128, 32]`
and larger) are already big enough to run near the core's throughput, so the Python and
kernel-launch overhead that batching removes is a small share of the time. The loop's cost
grows faster than the matmul work (each agent stacks the other N − 1 keys and values, per
head), so the gap widens with more agents and with smaller batches, and would on an
accelerator, where the loop's many small kernels dominate.
"""
    why_sparse = """
γ-sparsemax costs more than softmax where the attention rows are long: the normalizer runs
on `[batch, heads, N, N]`, and its iterative threshold search makes several passes over that
tensor against softmax's one, which shows once N is large enough for the attention to be a
visible share of the critic's time."""
    nl = "\n"
    load_end = ", ".join(f"{x:.1f}" for x in info["load_average_1_5_15"])
    return f"""# SparseAttentionCritic speed

Single homogeneous group of N agents, observation size {args.obs_dim}, {args.n_actions} actions,
MAAC's sizes (hidden 128, 4 heads), γ = {args.gamma} for γ-sparsemax, train mode (batch
statistics), {args.threads} thread(s). Median of {args.repeats} repeats after {args.warmup}
warm-up rounds, the three implementations interleaved within each repeat; the ratios are the
median over rounds of the per-round ratio. "forward" runs under
`torch.no_grad()`; "forward+backward" is `sum(Q) + sum(attention_reg)` and its backward.
"loop" is `ReferenceLoopAttentionCritic` (a Python loop over agents and heads with one
`nn.Linear` each, MAAC-style, the implementation the tests check the batched one against) on
the same weights, with softmax. GFLOP/s counts the critic's matmul work, which is the same
for all three (×3 for forward+backward).

{table}

- Machine: {info["cpu"]}, {info["logical_cpus"]} logical CPUs (a shared 2-core VM), Python
  {info["python"]}, torch {info["torch"]}, torchrl {info["torchrl"]}, commit {info["git_commit"]},
  {info["date"]}; load average at the end {load_end} (1, 5, 15 min).
- Command: `{info["command"]}`
- **Timings are noisy**: this is a shared 2-core VM and other jobs ran beside this one (the
  load averages above, {info["load_average_start"]:.1f} at the start), so single numbers can be
  off by tens of percent (compare the GFLOP/s columns across rows); the paired ratios are
  steadier than the absolute times, but differences of ~10% are within the noise. To be rerun
  on a quiet machine.

## Goals

- Batched critic ≥ 3× faster than the per-agent loop at {n0} agents (batch {b0}):
  {verdict[speed_ok]}.
{nl.join(speed_lines)}
- γ-sparsemax within 10% of softmax end to end (batch {b0}): {verdict[sparse_ok]}.
{nl.join(sparse_lines)}

{why_speed if not speed_ok else ""}{why_sparse if not sparse_ok else ""}
"""


if __name__ == "__main__":
    sys.exit(main())

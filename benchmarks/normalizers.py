"""Time the attention normalizers against ``torch.softmax`` at the critic's shapes.

Every normalizer in the registry (``normalizer_names()``, built with ``make_normalizer``; γ at
its default 1 and at 0.1 and 0.01) is timed on rows = 1024 (batch) x 4 (heads) x N (agents),
each over K = N - 1 scores (the other agents), for N = 8 and N = 32; forward alone (no
autograd graph) and forward + backward (one ``torch.autograd.grad``), float32, with 1 and 2
intra-op threads.  Every configuration is timed ``--reps`` times, the methods interleaved
round-robin so that load from other processes falls on all of them alike, and the median is
reported with the ratio to ``torch.softmax``.

The goal (issue 2): γ-sparsemax forward + backward within 2x ``torch.softmax`` at N = 8.

Run it by path (``benchmarks`` is not imported as a package: torchrl installs a top-level
package of that name)::

    python benchmarks/normalizers.py            # writes benchmarks/results/normalizers.{json,md}
    python benchmarks/normalizers.py --quick    # fewer repetitions, same outputs

If the ``entmax`` package (Peters et al.) happens to be installed, its sparsemax and entmax15
are timed too; it is not a dependency.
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
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # works from a checkout without `pip install -e .`
    sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from torchrl_sparse_attn.normalizers import (  # noqa: E402
    make_normalizer,
    normalizer_names,
    normalizer_spec,
)

BATCH, HEADS = 1024, 4
GOAL_N, GOAL_RATIO = 8, 2.0


# Values timed for a normalizer parameter besides its default (γ-sparsemax gets sparser).
SWEEPS = {"gamma": (0.1, 0.01)}
SYMBOLS = {"gamma": "γ"}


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


def _methods():
    methods = {"torch.softmax": lambda z: torch.softmax(z, -1)}
    # Every registered normalizer, built through the same entry point as the critic's.
    for name in normalizer_names():
        spec = normalizer_spec(name)
        for params in _param_sets(spec):
            methods[_label(spec, params)] = make_normalizer(name, **params)
    try:
        import entmax as entmax_pkg  # optional reference implementation, never installed by us
    except ImportError:
        return methods, None
    methods["entmax pkg sparsemax"] = lambda z: entmax_pkg.sparsemax(z, dim=-1)
    methods["entmax pkg entmax15"] = lambda z: entmax_pkg.entmax15(z, dim=-1)
    return methods, getattr(entmax_pkg, "__version__", "unknown")


def _time_once(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _bench_shape(methods, n_agents: int, reps: int, warmup: int, seed: int):
    rows, k = BATCH * HEADS * n_agents, n_agents - 1
    gen = torch.Generator().manual_seed(seed)
    # Attention logits q.k/sqrt(d) of a freshly initialised critic are O(1); unit normals.
    z = torch.randn(rows, k, generator=gen)
    upstream = torch.randn(rows, k, generator=gen)
    zg = z.clone().requires_grad_(True)

    def forward(fn):
        def run():
            with torch.no_grad():
                fn(z)

        return run

    def forward_backward(fn):
        def run():
            torch.autograd.grad(fn(zg), zg, upstream)

        return run

    jobs = {}
    for name, fn in methods.items():
        jobs[(name, "fwd")] = forward(fn)
        jobs[(name, "fwd+bwd")] = forward_backward(fn)
    for job in jobs.values():
        for _ in range(warmup):
            job()
    samples = {key: [] for key in jobs}
    for _ in range(reps):
        for key, job in jobs.items():
            samples[key].append(_time_once(job))
    return {key: statistics.median(ts) for key, ts in samples.items()}, rows, k


def _machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "logical_cpus": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_parallel": torch.__config__.parallel_info().splitlines()[0:3],
    }


def _markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# Normalizer benchmark",
        "",
        f"Command: `{result['command']}`  ",
        f"Date: {result['date']}  ",
        f"Machine: {m['cpu']}, {m['logical_cpus']} logical CPUs ({m['platform']}), "
        f"Python {m['python']}, torch {m['torch']}  ",
        f"Repetitions: {result['reps']} (median; methods interleaved), float32, "
        f"rows = {BATCH} x {HEADS} heads x N agents, K = N - 1.  ",
    ]
    before = ", ".join(f"{x:.2f}" for x in result["load_average_before"])
    after = ", ".join(f"{x:.2f}" for x in result["load_average_after"])
    lines.append(f"Load average (1, 5, 15 min) before: {before}; after: {after}.  ")
    if result.get("note"):
        lines.append(f"Note: {result['note']}  ")
    if result["entmax_package"] is None:
        lines.append("The `entmax` package is not installed, so it is not timed.")
    else:
        lines.append(f"`entmax` package {result['entmax_package']} timed too.")
    lines += [
        "",
        "Times in milliseconds; ratio = time / `torch.softmax` time in the same run.",
        "",
        "| threads | N | rows x K | method | fwd ms | fwd ratio | fwd+bwd ms | fwd+bwd ratio |",
        "|---:|---:|---|---|---:|---:|---:|---:|",
    ]
    for row in result["rows"]:
        lines.append(
            f"| {row['threads']} | {row['N']} | {row['rows']} x {row['K']} | {row['method']} | "
            f"{row['fwd_ms']:.3f} | {row['fwd_ratio']:.2f} | {row['fwd_bwd_ms']:.3f} | "
            f"{row['fwd_bwd_ratio']:.2f} |"
        )
    lines += ["", "## Goal: γ-sparsemax forward+backward within 2x torch.softmax at N = 8", ""]
    for goal in result["goal"]:
        verdict = "met" if goal["met"] else "NOT met"
        lines.append(
            f"- {goal['threads']} thread(s), {goal['method']}: {goal['ratio']:.2f}x -> {verdict}"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="5 repetitions instead of 25")
    parser.add_argument("--reps", type=int, default=None, help="repetitions per configuration")
    parser.add_argument("--agents", type=int, nargs="+", default=[8, 32], help="values of N")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument(
        "--out",
        type=Path,
        default=REPO / "benchmarks" / "results",
        help="directory for normalizers.json and normalizers.md",
    )
    parser.add_argument("--note", default="", help="free text recorded with the results")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    reps = args.reps or (5 if args.quick else 25)
    warmup = 2 if args.quick else 5

    methods, entmax_version = _methods()
    load_before = os.getloadavg()  # other processes on the machine skew every number
    rows_out, goal = [], []
    header = (
        f"{'thr':>3} {'N':>3} {'method':<24} {'fwd ms':>9} {'ratio':>6} {'f+b ms':>9} {'ratio':>6}"
    )
    print(header)
    print("-" * len(header))
    for threads in args.threads:
        torch.set_num_threads(threads)
        for n in args.agents:
            medians, rows, k = _bench_shape(methods, n, reps, warmup, args.seed)
            base_f = medians[("torch.softmax", "fwd")]
            base_fb = medians[("torch.softmax", "fwd+bwd")]
            for name in methods:
                f, fb = medians[(name, "fwd")], medians[(name, "fwd+bwd")]
                row = {
                    "threads": threads,
                    "N": n,
                    "rows": rows,
                    "K": k,
                    "method": name,
                    "fwd_ms": f * 1e3,
                    "fwd_ratio": f / base_f,
                    "fwd_bwd_ms": fb * 1e3,
                    "fwd_bwd_ratio": fb / base_fb,
                }
                rows_out.append(row)
                print(
                    f"{threads:>3} {n:>3} {name:<24} {f * 1e3:>9.3f} {f / base_f:>6.2f} "
                    f"{fb * 1e3:>9.3f} {fb / base_fb:>6.2f}",
                    flush=True,
                )
                if n == GOAL_N and "sparsemax" in name and "pkg" not in name:
                    goal.append(
                        {
                            "threads": threads,
                            "method": name,
                            "ratio": fb / base_fb,
                            "met": fb / base_fb <= GOAL_RATIO,
                        }
                    )
    for g in goal:
        print(
            f"goal N={GOAL_N}, {g['threads']} thread(s), {g['method']}: "
            f"fwd+bwd {g['ratio']:.2f}x softmax -> {'met' if g['met'] else 'NOT met'}"
        )

    load_after = os.getloadavg()
    # The note is commentary, not part of the reproducible command line.
    argv_cmd, skip = [], False
    for arg in sys.argv[1:] if argv is None else argv:
        if skip:
            skip = False
        elif arg == "--note":
            skip = True
        elif not arg.startswith("--note="):
            argv_cmd.append(arg)
    result = {
        "command": " ".join(
            shlex.quote(a) for a in ["python", "benchmarks/normalizers.py", *argv_cmd]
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
        "rows": rows_out,
        "goal": goal,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "normalizers.json").write_text(json.dumps(result, indent=2) + "\n")
    (args.out / "normalizers.md").write_text(_markdown(result))
    print(f"wrote {args.out / 'normalizers.json'} and {args.out / 'normalizers.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

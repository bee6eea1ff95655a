"""End-to-end throughput against another checkout: interleaved before/after pairs of
``benchmarks.train`` (the paper's schedule, one thread), medians and the ratio.

    git worktree add ../before <commit>
    python -m benchmarks.train_pairs --baseline ../before --pairs 5
    python -m benchmarks.train_pairs --baseline ../before --pairs 5 --quick --envs rover_tower

Each pair runs the baseline's ``benchmarks/train.py`` (as that checkout runs it: a script or a
module) and this checkout's, one after the other, alternating which goes first, each in a fresh
process with one torch thread; the figure of a run is its training loop's frames/s. Two-thread
figures on 2-vCPU VMs vary by up to ±30%, so the comparison is one thread, and the verdict is
the median of the per-pair ratios (after / before), each pair sharing whatever else the machine
was doing at that moment.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _command(checkout: str, out: str, envs: list[str], quick: bool) -> list[str]:
    args = ["--threads", "1", "--backends", "vectorized", "--envs", *envs, "--out", out]
    if quick:
        args.append("--quick")
    if os.path.isfile(os.path.join(checkout, "benchmarks", "__init__.py")):
        return [sys.executable, "-m", "benchmarks.train", *args]
    return [sys.executable, os.path.join(checkout, "benchmarks", "train.py"), *args]


def run_once(checkout: str, envs: list[str], quick: bool) -> dict[str, float]:
    """frames/s of each env's training loop, in a fresh process of ``checkout``."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "train")
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        proc = subprocess.run(
            _command(checkout, out, envs, quick), cwd=checkout, env=env, capture_output=True
        )
        if proc.returncode != 0:
            raise RuntimeError(f"{checkout}: benchmarks.train failed: {proc.stderr[-2000:]!r}")
        with open(out + ".json") as f:
            results = json.load(f)["results"]
    return {r["env"]: float(r["frames_per_s"]) for r in results}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--baseline", required=True, help="a checkout of the earlier commit")
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--envs", nargs="+", default=["rover_tower", "treasure_collection"])
    parser.add_argument("--quick", action="store_true", help="benchmarks.train's --quick budget")
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "train_pairs"))
    args = parser.parse_args(argv)
    if args.pairs < 1:
        raise SystemExit(f"error: --pairs must be >= 1, got {args.pairs}")
    baseline = os.path.abspath(args.baseline)
    if not os.path.isfile(os.path.join(baseline, "train.py")):
        raise SystemExit(f"error: --baseline {baseline} is not a checkout of this project")

    from torchrl_sparse_attn.hardware import machine_line

    def commit(path: str) -> str:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=path, capture_output=True)
        return out.stdout.decode().strip() or "unknown"

    pairs = []
    for k in range(args.pairs):
        order = [("before", baseline), ("after", ROOT)]
        if k % 2:
            order.reverse()
        pair = {side: run_once(path, args.envs, args.quick) for side, path in order}
        pairs.append(pair)
        print(json.dumps(pair), flush=True)
    summary = {}
    for env_name in args.envs:
        before = [p["before"][env_name] for p in pairs]
        after = [p["after"][env_name] for p in pairs]
        ratios = [a / b for a, b in zip(after, before)]
        summary[env_name] = {
            "before_frames_per_s": before,
            "after_frames_per_s": after,
            "median_before": statistics.median(before),
            "median_after": statistics.median(after),
            "median_ratio": statistics.median(ratios),
        }
    record = {
        "machine": machine_line(1),
        "command": "python -m benchmarks.train_pairs " + " ".join(sys.argv[1:]),
        "before_commit": commit(baseline),
        "after_commit": commit(ROOT),
        "pairs": pairs,
        "summary": summary,
    }
    with open(args.out + ".json", "w") as f:
        json.dump(record, f, indent=2)
    lines = [
        f"Machine: {record['machine']}. Command: `{record['command']}` (before "
        f"{record['before_commit']}, after {record['after_commit']}; one thread, vectorized "
        "backend, the paper's schedule).",
        "",
        "| env | pairs | median frames/s before | median frames/s after | median ratio "
        "(after / before) | within 5% |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for env_name, s in summary.items():
        ok = s["median_ratio"] >= 0.95
        lines.append(
            f"| {env_name} | {args.pairs} | {s['median_before']:.0f} | {s['median_after']:.0f} "
            f"| {s['median_ratio']:.3f} | {'yes' if ok else 'no'} |"
        )
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

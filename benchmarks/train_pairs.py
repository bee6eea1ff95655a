"""End-to-end throughput against another checkout: interleaved before/after pairs of
``benchmarks.train`` (the paper's schedule, one thread), medians and the ratio.

    git worktree add ../before <commit>
    python -m benchmarks.train_pairs --baseline ../before --pairs 6
    python -m benchmarks.train_pairs --baseline ../before --pairs 6 --quick --envs rover_tower

For each environment, each pair runs the baseline's ``benchmarks/train.py`` (as that checkout
runs it: a script or a module) and this checkout's, one after the other, each in a fresh process
with one torch thread; the figure of a run is its training loop's frames/s (``--part update``:
the updates/s of the MAAC update alone, ``benchmarks.update``, a run of seconds, so that a
pair's two runs sit closer in time than two training runs can). The pairs alternate
which side goes first and their number must be even: on these VMs the first run of a pair was
measured 15-30% faster than the second (benchmarks/results/train_pairs.md, 5 pairs, 3 of them
before-first, gave a median ratio of 0.835 on Rover-Tower while its before-first and after-first
pairs gave 0.76-0.84 and 1.11-1.21), so an odd count tilts the median towards whichever side went
first more often. One unrecorded warm-up run of each side comes first (page cache, imports).
Two-thread figures on 2-vCPU VMs vary by up to ±30%, so the comparison is one thread, and the
verdict is the median of the per-pair ratios (after / before), each pair sharing whatever else
the machine was doing at that moment; the medians of the before-first and after-first pairs are
reported beside it, so a position effect shows instead of hiding in the verdict.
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

# The verdict: the after/before median ratio of frames/s may be at most 5% below 1.
WITHIN = 0.95


#: the update benchmark's configuration of each environment (``--part update``)
UPDATE_CONFIGS = {"rover_tower": "rover_tower", "treasure_collection": "ctc"}


def _module(checkout: str, name: str) -> list[str]:
    """How ``checkout`` runs its ``benchmarks/<name>.py``: a module, or (older) a script."""
    if os.path.isfile(os.path.join(checkout, "benchmarks", "__init__.py")):
        return [sys.executable, "-m", f"benchmarks.{name}"]
    return [sys.executable, os.path.join(checkout, "benchmarks", f"{name}.py")]


def _command(checkout: str, out: str, env_name: str, quick: bool, part: str = "loop") -> list[str]:
    if part == "update":
        args = ["--configs", UPDATE_CONFIGS[env_name], "--normalizers", "softmax",
                "--threads", "1", "--precision", "fp32", "--repeats", "12", "--no-explain",
                "--out", out]  # fmt: skip
        return [*_module(checkout, "update"), *args]
    args = ["--threads", "1", "--backends", "vectorized", "--envs", env_name, "--out", out]
    if quick:
        args.append("--quick")
    return [*_module(checkout, "train"), *args]


def run_once(checkout: str, env_name: str, quick: bool, part: str = "loop") -> float:
    """The figure of one run in a fresh process of ``checkout``: frames/s of ``env_name``'s
    training loop (``part="loop"``), or updates/s of its MAAC update alone (``"update"``:
    1000 / the fastest of 12 timed updates, batch 1024, softmax, float32)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, part)
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        cmd = _command(checkout, out, env_name, quick, part)
        proc = subprocess.run(cmd, cwd=checkout, env=env, capture_output=True)
        if proc.returncode != 0:
            raise RuntimeError(f"{checkout}: {' '.join(cmd[1:3])} failed: {proc.stderr[-2000:]!r}")
        with open(out + ".json") as f:
            (result,) = json.load(f)["results"]
    if part == "update":
        return 1e3 / float(result["ms_min"])
    return float(result["frames_per_s"])


def pair_order(k: int) -> tuple[str, str]:
    """Which side runs first in pair ``k``: before first in even pairs, after first in odd."""
    return ("before", "after") if k % 2 == 0 else ("after", "before")


def summarize(pairs: list[dict]) -> dict:
    """Medians and ratios of one environment's pairs.

    Args:
        pairs: ``{"first": side, "before": frames/s, "after": frames/s}`` per pair, an even
            number of them, half with each side first.

    Returns:
        The frames/s lists, their medians, the median of the per-pair ratios (the verdict) and
        the medians of the ratios of the before-first and after-first pairs.
    """
    firsts = [p["first"] for p in pairs]
    if len(pairs) % 2 or firsts.count("before") != firsts.count("after"):
        raise ValueError(f"pairs must be balanced (as many before-first as after-first): {firsts}")
    before = [p["before"] for p in pairs]
    after = [p["after"] for p in pairs]
    ratios = [a / b for a, b in zip(after, before)]
    by_first = {
        side: statistics.median(r for r, p in zip(ratios, pairs) if p["first"] == side)
        for side in ("before", "after")
    }
    return {
        "before_frames_per_s": before,
        "after_frames_per_s": after,
        "ratios": ratios,
        "median_before": statistics.median(before),
        "median_after": statistics.median(after),
        "median_ratio": statistics.median(ratios),
        "median_ratio_before_first": by_first["before"],
        "median_ratio_after_first": by_first["after"],
        "within": statistics.median(ratios) >= WITHIN,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--baseline", required=True, help="a checkout of the earlier commit")
    parser.add_argument("--pairs", type=int, default=6, help="an even number, at least 2")
    parser.add_argument("--envs", nargs="+", default=["rover_tower", "treasure_collection"])
    parser.add_argument("--quick", action="store_true", help="benchmarks.train's --quick budget")
    parser.add_argument("--no-warmup", action="store_true", help="skip the warm-up runs")
    parser.add_argument("--part", choices=["loop", "update"], default="loop",
                        help="the training loop end to end (frames/s), or the update alone "
                        "(updates/s, benchmarks.update): a run of seconds, so that the pairs "
                        "sit closer in time")  # fmt: skip
    parser.add_argument("--out", default=None, help="default: results/train_pairs[_update]")
    args = parser.parse_args(argv)
    if args.out is None:
        name = "train_pairs_update" if args.part == "update" else "train_pairs"
        args.out = os.path.join(ROOT, "benchmarks", "results", name)
    if args.pairs < 2 or args.pairs % 2:
        raise SystemExit(
            f"error: --pairs must be an even number >= 2 (each side first equally often), "
            f"got {args.pairs}"
        )
    baseline = os.path.abspath(args.baseline)
    if not os.path.isfile(os.path.join(baseline, "train.py")):
        raise SystemExit(f"error: --baseline {baseline} is not a checkout of this project")

    from torchrl_sparse_attn.hardware import machine_line

    def commit(path: str) -> str:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=path, capture_output=True)
        return out.stdout.decode().strip() or "unknown"

    checkouts = {"before": baseline, "after": ROOT}
    pairs: dict[str, list[dict]] = {}
    for env_name in args.envs:
        if not args.no_warmup:
            for side in ("before", "after"):
                run_once(checkouts[side], env_name, args.quick, args.part)
        pairs[env_name] = []
        for k in range(args.pairs):
            order = pair_order(k)
            pair = {"first": order[0]}
            for side in order:
                pair[side] = run_once(checkouts[side], env_name, args.quick, args.part)
            pairs[env_name].append(pair)
            print(json.dumps({"env": env_name, **pair}), flush=True)
    summary = {env_name: summarize(p) for env_name, p in pairs.items()}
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
    if args.part == "update":
        what, unit, digits = "the MAAC update alone (benchmarks.update, batch 1024)", "updates/s", 2
    else:
        what, unit, digits = "vectorized backend, the paper's schedule", "frames/s", 0
    lines = [
        f"Machine: {record['machine']}. Command: `{record['command']}` (before "
        f"{record['before_commit']}, after {record['after_commit']}; one thread, {what}; pairs "
        "alternate which side runs first).",
        "",
        f"| env | pairs | median {unit} before | median {unit} after | median ratio "
        "(after / before) | before-first pairs | after-first pairs | within 5% |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for env_name, s in summary.items():
        lines.append(
            f"| {env_name} | {args.pairs} | {s['median_before']:.{digits}f} "
            f"| {s['median_after']:.{digits}f} "
            f"| {s['median_ratio']:.3f} | {s['median_ratio_before_first']:.3f} "
            f"| {s['median_ratio_after_first']:.3f} | {'yes' if s['within'] else 'no'} |"
        )
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

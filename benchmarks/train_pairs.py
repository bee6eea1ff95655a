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


def _start(checkout: str, env_name: str, quick: bool, part: str, out: str, cpu: int | None):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = _command(checkout, out, env_name, quick, part)
    # Pinning is what makes two runs of a pair simultaneous without sharing one CPU's time.
    preexec = None if cpu is None else (lambda: os.sched_setaffinity(0, {cpu}))
    proc = subprocess.Popen(
        cmd, cwd=checkout, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        preexec_fn=preexec,
    )  # fmt: skip
    return proc, cmd


def _finish(checkout: str, proc, cmd, out: str, part: str) -> dict:
    _, stderr = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"{checkout}: {' '.join(cmd[1:3])} failed: {stderr[-2000:]!r}")
    with open(out + ".json") as f:
        (result,) = json.load(f)["results"]
    if part == "update":
        return {"figure": 1e3 / float(result["ms_min"])}
    return {
        "figure": float(result["frames_per_s"]),
        "collect_share": result.get("collect_share"),
        "ms_per_update": result.get("ms_per_update"),
    }


def run_once(checkout: str, env_name: str, quick: bool, part: str = "loop") -> dict:
    """One run in a fresh process of ``checkout``.

    Returns:
        ``figure``: frames/s of ``env_name``'s training loop (``part="loop"``, with its
        ``collect_share`` and ``ms_per_update`` beside it), or updates/s of its MAAC update alone
        (``"update"``: 1000 / the fastest of 12 timed updates, batch 1024, softmax, float32).
    """
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, part)
        proc, cmd = _start(checkout, env_name, quick, part, out, None)
        return _finish(checkout, proc, cmd, out, part)


def run_together(checkouts: dict, order: tuple[str, str], env_name: str, quick: bool,
                 part: str) -> dict:  # fmt: skip
    """Both sides of a pair at once, ``order[0]`` pinned to CPU 0 and ``order[1]`` to CPU 1:
    whatever the VM's speed does over minutes, it does to both runs of the pair."""
    with tempfile.TemporaryDirectory() as tmp:
        started = {}
        for cpu, side in enumerate(order):
            out = os.path.join(tmp, side)
            started[side] = (*_start(checkouts[side], env_name, quick, part, out, cpu), out)
        return {
            side: _finish(checkouts[side], proc, cmd, out, part)
            for side, (proc, cmd, out) in started.items()
        }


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


def _median_of(pairs: list[dict], side: str, key: str) -> str:
    values = [p["split"][side][key] for p in pairs if p["split"][side].get(key) is not None]
    return f"{statistics.median(values):.3g}" if values else "n/a"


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
    parser.add_argument("--concurrent", action="store_true",
                        help="run each pair's two sides at once, one per CPU (CPUs swapped "
                        "between pairs), instead of one after the other")  # fmt: skip
    parser.add_argument("--out", default=None, help="default: results/train_pairs[_update]")
    args = parser.parse_args(argv)
    if args.concurrent and len(os.sched_getaffinity(0)) < 2:
        raise SystemExit("error: --concurrent needs two CPUs, this process may use "
                         f"{sorted(os.sched_getaffinity(0))}")  # fmt: skip
    if args.out is None:
        name = "train_pairs_update" if args.part == "update" else "train_pairs"
        name += "_concurrent" if args.concurrent else ""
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
        if not args.no_warmup and args.concurrent:
            run_together(checkouts, ("before", "after"), env_name, args.quick, args.part)
        elif not args.no_warmup:
            for side in ("before", "after"):
                run_once(checkouts[side], env_name, args.quick, args.part)
        pairs[env_name] = []
        for k in range(args.pairs):
            order = pair_order(k)
            if args.concurrent:
                runs = run_together(checkouts, order, env_name, args.quick, args.part)
            else:
                runs = {
                    side: run_once(checkouts[side], env_name, args.quick, args.part)
                    for side in order
                }
            # "first": the side that ran first, or (concurrent) the one on CPU 0
            pair = {"first": order[0], **{side: runs[side]["figure"] for side in order}}
            pair["split"] = {side: {k: v for k, v in runs[side].items() if k != "figure"}
                             for side in order}  # fmt: skip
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
        f"{record['before_commit']}, after {record['after_commit']}; one thread, {what}; "
        + (
            "each pair's two runs at once, one per CPU, the CPUs swapped between pairs; the "
            "'first' columns are the pairs with that side on CPU 0)."
            if args.concurrent
            else "pairs alternate which side runs first)."
        ),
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
    if args.part == "loop":
        lines += ["", "Where the time goes (medians over the pairs: the update's ms each, sampling "
                  "included, and the share of the loop spent collecting):", "",
                  "| env | ms/update before | ms/update after | collect share before "
                  "| collect share after |", "|---|---:|---:|---:|---:|"]  # fmt: skip
        for env_name, env_pairs in pairs.items():
            med = {
                (side, key): _median_of(env_pairs, side, key)
                for side in ("before", "after")
                for key in ("ms_per_update", "collect_share")
            }
            lines.append(
                f"| {env_name} | {med['before', 'ms_per_update']} "
                f"| {med['after', 'ms_per_update']} "
                f"| {med['before', 'collect_share']} | {med['after', 'collect_share']} |"
            )
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Learning parity of ``precision=bf16`` against fp32: ``experiment=quick`` on Rover-Tower, 3 seeds.

    python -m benchmarks.precision_parity run       # the 6 runs, one at a time (resumable)
    python -m benchmarks.precision_parity analyse   # -> benchmarks/results/precision_parity.md

Each run is ``python train.py experiment=quick seed=<k> precision=<p> num_threads=1`` into
``runs/parity/<p>/seed<k>``; a run killed half way resumes from its checkpoint on the next
``run``. The goal: the final greedy evaluation return of bf16 (mean over seeds) within one
standard deviation (over seeds) of fp32's.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "runs" / "parity"
OUT = ROOT / "benchmarks" / "results" / "precision_parity"
SEEDS = (0, 1, 2)
PRECISIONS = ("fp32", "bf16")


def run(python: str) -> None:
    for seed in SEEDS:
        for precision in PRECISIONS:
            out = RUNS / precision / f"seed{seed}"
            if (out / "final_model.pt").exists():
                continue
            if (out / "checkpoints").is_dir():
                cmd = [python, "train.py", f"resume={out}"]
            else:
                cmd = [
                    python,
                    "train.py",
                    "experiment=quick",
                    f"seed={seed}",
                    f"precision={precision}",
                    "num_threads=1",
                    "progress=false",
                    f"hydra.run.dir={out}",
                ]
            print(" ".join(cmd), flush=True)
            env = {**os.environ, "OMP_NUM_THREADS": "1"}
            subprocess.run(cmd, cwd=ROOT, env=env, check=True)


def _final(run_dir: Path) -> dict:
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    evals = [r for r in rows if r.get("eval_greedy_return")]
    last = evals[-1]
    return {
        "episodes": int(last["episodes"]),
        "greedy": float(last["eval_greedy_return"]),
        "sampled": float(last["eval_sampled_return"]),
        "wall_time": float(rows[-1]["wall_time"]),
        "updates": int(rows[-1]["updates"]),
    }


def analyse() -> int:
    from torchrl_sparse_attn.hardware import machine_line

    table, finals = [], {}
    for precision in PRECISIONS:
        for seed in SEEDS:
            d = RUNS / precision / f"seed{seed}"
            if not (d / "final_model.pt").exists():
                print(f"{d} is not finished: run `precision_parity.py run` first")
                return 1
            r = _final(d)
            table.append({"precision": precision, "seed": seed, **r})
            finals.setdefault(precision, []).append(r["greedy"])
    mean = {p: statistics.mean(v) for p, v in finals.items()}
    std = {p: statistics.stdev(v) for p, v in finals.items()}
    gap = abs(mean["bf16"] - mean["fp32"])
    met = gap <= std["fp32"]
    lines = [
        "# bf16 learning parity",
        "",
        f"Machine: {machine_line(1)}. Runs: `python train.py experiment=quick seed=<k> "
        "precision=<fp32|bf16> num_threads=1` (Rover-Tower, 1,800 episodes, MAAC's schedule, "
        "48 greedy evaluation episodes at the end), one at a time.",
        "",
        "| precision | seed | episodes | updates | final greedy return | final sampled return "
        "| wall time (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in table:
        lines.append(
            f"| {r['precision']} | {r['seed']} | {r['episodes']} | {r['updates']} | "
            f"{r['greedy']:.2f} | {r['sampled']:.2f} | {r['wall_time']:.0f} |"
        )
    lines += [
        "",
        f"fp32: {mean['fp32']:.2f} ± {std['fp32']:.2f}; bf16: {mean['bf16']:.2f} ± "
        f"{std['bf16']:.2f} (mean ± std over seeds). Goal (bf16 within one fp32 standard "
        f"deviation of fp32): {'met' if met else 'missed'} (gap {gap:.2f}).",
    ]
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.with_suffix(".md").write_text("\n".join(lines) + "\n")
    OUT.with_suffix(".json").write_text(
        json.dumps({"runs": table, "mean": mean, "std": std, "met": met}, indent=1)
    )
    print("\n".join(lines))
    return 0 if math.isfinite(gap) else 1


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("mode", choices=["run", "analyse"])
    parser.add_argument("--python", default=sys.executable)
    args = parser.parse_args(argv)
    if args.mode == "run":
        run(args.python)
        return 0
    return analyse()


if __name__ == "__main__":
    sys.exit(main())

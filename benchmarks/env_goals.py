"""The env issue's learning checks, from the committed evidence: each run's final greedy return
against the uniform random policy's, measured the same way.

    python -m benchmarks.env_goals     # reads results/runs and results/random_policy.json

For every environment of :data:`CHECKS` and every arm: the last greedy evaluation of each seed
(48 episodes), mean ± std over seeds, the wall time per run, and a one-sided Welch test of the
seeds' final returns against the random policy's per-seed returns. "Clearly above" means every
seed above the random policy's mean by more than three of its standard deviations over seeds.
Writes ``results/env_goals.md``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import statistics

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: evidence directory name under results/runs -> the entry of results/random_policy.json
CHECKS = {
    "simple_spread": "simple_spread",
    "simple_spread_batch1024": "simple_spread",
    "vmas_navigation": "vmas_navigation",
}


def _final(run_dir: str) -> tuple[float, float, int] | None:
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as f:
        rows = [r for r in csv.DictReader(f)]
    evals = [r for r in rows if r.get("eval_greedy_return")]
    if not evals:
        return None
    return (
        float(evals[-1]["eval_greedy_return"]),
        float(rows[-1]["wall_time"]),
        int(float(rows[-1]["episodes"])),
    )


def main(argv=None) -> None:
    argparse.ArgumentParser(description=__doc__.split("\n")[0]).parse_args(argv)
    from torchrl_sparse_attn.analysis.stats import welch_t_test
    from torchrl_sparse_attn.hardware import cpu_model

    with open(os.path.join(ROOT, "results", "random_policy.json")) as f:
        random_policy = json.load(f)
    lines = [
        "# Learning checks on MPE2 simple_spread and VMAS navigation (issue #13)",
        "",
        f"Machine: {cpu_model()}, one torch thread per run, two runs at a time on 2 cores. "
        "Command: `python -m benchmarks.env_goals` (reads the committed `results/runs/`); the "
        "runs: `python -m benchmarks.run_queue --plan environments run --workers 2`; the random "
        "policy: `python -m benchmarks.random_policy` (see `results/random_policy.json`).",
        "",
        "| env | arm | seeds | episodes | final greedy return per seed | mean ± std | "
        "random policy | one-sided Welch p | clearly above | wall time per run |",
        "|---|---|---:|---:|---|---|---|---:|:---:|---:|",
    ]
    for env, rp_name in CHECKS.items():
        env_dir = os.path.join(ROOT, "results", "runs", env)
        if not os.path.isdir(env_dir):
            continue
        rp = random_policy[rp_name]
        for arm in sorted(os.listdir(env_dir)):
            finals, walls, episodes = [], [], None
            for seed in sorted(os.listdir(os.path.join(env_dir, arm))):
                run = os.path.join(env_dir, arm, seed)
                evidence = json.load(open(os.path.join(run, "evidence.json")))
                got = _final(run) if evidence["state"] == "finished" else None
                if got is not None:
                    finals.append(got[0])
                    walls.append(got[1])
                    episodes = got[2]
            if not finals:
                continue
            mean = statistics.fmean(finals)
            std = statistics.stdev(finals) if len(finals) > 1 else 0.0
            bar = rp["mean"] + 3 * rp["std"]
            clearly = all(x > bar for x in finals)
            p = math.nan
            if len(finals) > 1:
                p = welch_t_test(finals, rp["returns"], alternative="greater")[1]
            lines.append(
                f"| {env} | {arm} | {len(finals)} | {episodes} | "
                + ", ".join(f"{x:.2f}" for x in finals)
                + f" | {mean:.2f} ± {std:.2f} | {rp['mean']:.2f} ± {rp['std']:.2f} | "
                + ("n/a" if p != p else f"{p:.1e}")
                + f" | {'yes' if clearly else 'no'} | {statistics.fmean(walls) / 60:.1f} min |"
            )
    out = os.path.join(ROOT, "results", "env_goals.md")
    with open(out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

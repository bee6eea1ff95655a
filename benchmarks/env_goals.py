"""The env issue's learning checks, from the committed evidence: each run's final greedy return
against the uniform random policy's, measured the same way.

    python -m benchmarks.env_goals     # reads results/runs and results/random_policy.json

For every environment of :data:`CHECKS` and every arm: each seed's final greedy return, the
mean of its last three greedy evaluations (48 episodes each, on the fixed start states of its
in-training evaluation: the definition of every table of the reproduction), mean ± std over
seeds, the wall time per run, and a one-sided Welch test of the seeds' final returns against the
random policy's per-seed returns (measured on the same start states). "Clearly above" means
every seed above the random policy's mean by more than three of its standard deviations over
seeds. Beside them, where ``results/fresh_eval`` has them (``python -m benchmarks.fresh_eval``):
each seed's final model on 480 unseen start states. Writes ``results/env_goals.md``.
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
    """The mean of the run's last ``FINAL_EVALS`` greedy evaluations, its wall time (the last
    row's ``wall_time``, seconds) and its episodes; None without an evaluation."""
    from benchmarks.run_analysis.runs import FINAL_EVALS

    with open(os.path.join(run_dir, "metrics.csv"), newline="") as f:
        rows = [r for r in csv.DictReader(f)]
    evals = [float(r["eval_greedy_return"]) for r in rows if r.get("eval_greedy_return")]
    if not evals:
        return None
    return (
        statistics.fmean(evals[-FINAL_EVALS:]),
        float(rows[-1]["wall_time"]),
        int(float(rows[-1]["episodes"])),
    )


def main(argv=None) -> None:
    from benchmarks.run_analysis.runs import (
        FRESH_EVAL_DIR,
        fresh_figures_of,
        load_fresh_figures,
    )

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", default=os.path.join(ROOT, "results", "runs"))
    ap.add_argument("--fresh", default=FRESH_EVAL_DIR, help="fresh-state figures' folder")
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "env_goals.md"))
    args = ap.parse_args(argv)
    from torchrl_sparse_attn.analysis.stats import welch_t_test
    from torchrl_sparse_attn.hardware import cpu_model

    fresh_records = load_fresh_figures([args.fresh])
    with open(os.path.join(ROOT, "results", "random_policy.json")) as f:
        random_policy = json.load(f)
    lines = [
        "# Learning checks on MPE2 simple_spread and VMAS navigation (issue #13)",
        "",
        f"Machine: {cpu_model()}, one torch thread per run, two runs at a time on 2 cores. "
        "Command: `python -m benchmarks.env_goals` (reads the committed `results/runs/`); the "
        "runs: the `environments` sweep, `python train.py -m +sweep=environments "
        "hydra/launcher=joblib hydra.launcher.n_jobs=2` (trained by its forerunner, the run "
        "queue's plan of the same runs); the random "
        "policy: `python -m benchmarks.random_policy` (see `results/random_policy.json`).",
        "",
        "| env | arm | seeds | episodes | final greedy return per seed (last 3 evaluations) "
        "| mean ± std | random policy | one-sided Welch p | clearly above "
        "| fresh-state greedy per seed (mean ± std) | wall time per run |",
        "|---|---|---:|---:|---|---|---|---:|:---:|---|---:|",
    ]
    for env, rp_name in CHECKS.items():
        env_dir = os.path.join(args.runs, env)
        if not os.path.isdir(env_dir):
            continue
        rp = random_policy[rp_name]
        for arm in sorted(os.listdir(env_dir)):
            if not os.path.isdir(os.path.join(env_dir, arm)):
                continue
            finals, walls, episodes, fresh = [], [], None, []
            for seed in sorted(os.listdir(os.path.join(env_dir, arm))):
                run = os.path.join(env_dir, arm, seed)
                evidence = json.load(open(os.path.join(run, "evidence.json")))
                got = _final(run) if evidence["state"] == "finished" else None
                if got is not None:
                    finals.append(got[0])
                    walls.append(got[1])
                    episodes = got[2]
                    record = fresh_figures_of(run, fresh_records)
                    fresh.append(math.nan if record is None else record["greedy"]["mean"])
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
                + f" | {'yes' if clearly else 'no'} | {_fresh_cell(fresh)} "
                + f"| {statistics.fmean(walls) / 60:.1f} min |"
            )
    out = args.out
    with open(out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def _fresh_cell(values: list[float]) -> str:
    if not values or any(v != v for v in values):
        return "n/a"
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return ", ".join(f"{v:.2f}" for v in values) + f" ({statistics.fmean(values):.2f} ± {sd:.2f})"


if __name__ == "__main__":
    main()

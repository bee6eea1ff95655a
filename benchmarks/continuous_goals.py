"""Issue #28's learning checks from the committed evidence: continuous VMAS tasks and SISL
pursuit, each arm's final greedy return against the uniform random policy measured the same way.

    python -m benchmarks.continuous_goals   # reads results/runs and results/random_policy.json

The runs are the ``continuous`` sweep's (``python train.py -m +sweep=continuous``; trained by
its forerunner, the run queue's plan of the same runs), the random policy ``python -m
benchmarks.random_policy`` on each run's evaluation env (48 episodes per seed, seeds 0-2). Per
seed the final greedy return is the mean of the run's last three greedy evaluations (48
episodes each); per arm: the seeds' mean ± std, a one-sided Welch test of the seeds against the
random policy's per-seed returns, and "clearly above": every seed above the random policy's
mean by more than three of its standard deviations over seeds, and Welch's p < 0.05. Writes
``benchmarks/results/continuous_goals.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import statistics

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results")

#: evidence directory under results/runs -> (the random policy's entry, what the env is)
CHECKS = {
    "vmas_navigation_continuous": (
        "vmas_navigation_continuous",
        "VMAS navigation, 3 agents, continuous forces, 50 steps, `algo=maac_continuous`",
    ),
    "vmas_balance_continuous": (
        "vmas_balance_continuous",
        "VMAS balance, 3 agents, continuous forces, 50 steps, `algo=maac_continuous`",
    ),
    "pursuit": (
        "pursuit",
        "SISL pursuit_v5, 8 pursuers, 7 x 7 x 3 grids flattened, discrete, 25 steps",
    ),
}
LAST_EVALUATIONS = 3


def final_return(run_dir: str) -> dict | None:
    """The mean of the run's last three greedy evaluations, its episodes and wall time."""
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    evals = [float(r["eval_greedy_return"]) for r in rows if r.get("eval_greedy_return")]
    if not evals:
        return None
    last = evals[-LAST_EVALUATIONS:]
    return {
        "final": statistics.fmean(last),
        "evaluations": last,
        "episodes": int(float(rows[-1]["episodes"])),
        "wall_time_s": float(rows[-1]["wall_time"]),
        "updates": int(float(rows[-1]["updates"])),
    }


def main(argv=None) -> None:
    argparse.ArgumentParser(description=__doc__.split("\n")[0]).parse_args(argv)
    from torchrl_sparse_attn.analysis.stats import welch_t_test
    from torchrl_sparse_attn.hardware import cpu_model

    with open(os.path.join(ROOT, "results", "random_policy.json")) as f:
        random_policy = json.load(f)
    lines = [
        "# Learning checks: continuous VMAS tasks and SISL pursuit (issue #28)",
        "",
        f"Machine: {cpu_model()}, one torch thread per run, one run at a time on 2 cores shared "
        "with another issue's two training runs (so about 1 core each). Command: "
        "`python -m benchmarks.continuous_goals` (reads the committed `results/runs/`); the "
        "runs: the `continuous` sweep, `python train.py -m +sweep=continuous` (trained by its "
        "forerunner, the run queue's plan of the same runs); the random "
        "policy: `python -m benchmarks.random_policy` (`results/random_policy.json`). Final "
        f"greedy return: the mean of each seed's last {LAST_EVALUATIONS} greedy evaluations "
        "(48 episodes each).",
        "",
        "| env | arm | seeds | episodes | updates | final greedy return per seed | mean ± std "
        "| random policy | one-sided Welch p | clearly above | wall time per run |",
        "|---|---|---:|---:|---:|---|---|---|---:|:---:|---:|",
    ]
    out: dict = {}
    for env, (rp_name, what) in CHECKS.items():
        env_dir = os.path.join(ROOT, "results", "runs", env)
        if not os.path.isdir(env_dir) or rp_name not in random_policy:
            continue
        rp = random_policy[rp_name]
        for arm in sorted(os.listdir(env_dir)):
            runs = []
            for seed in sorted(os.listdir(os.path.join(env_dir, arm))):
                run = os.path.join(env_dir, arm, seed)
                with open(os.path.join(run, "evidence.json")) as f:
                    finished = json.load(f)["state"] == "finished"
                got = final_return(run) if finished else None
                if got is not None:
                    runs.append({"seed": seed, **got})
            if not runs:
                continue
            finals = [r["final"] for r in runs]
            mean = statistics.fmean(finals)
            std = statistics.stdev(finals) if len(finals) > 1 else 0.0
            bar = rp["mean"] + 3 * rp["std"]
            p = math.nan
            if len(finals) > 1:
                p = welch_t_test(finals, rp["returns"], alternative="greater")[1]
            clearly = len(finals) > 1 and all(x > bar for x in finals) and p < 0.05
            out[f"{env}/{arm}"] = {
                "env": what,
                "runs": runs,
                "mean": mean,
                "std": std,
                "random_policy": {"mean": rp["mean"], "std": rp["std"], "returns": rp["returns"]},
                "welch_p_greater": None if p != p else p,
                "clearly_above": clearly,
            }
            wall = statistics.fmean(r["wall_time_s"] for r in runs) / 60
            lines.append(
                f"| {env} | {arm} | {len(runs)} | {runs[0]['episodes']} | {runs[0]['updates']} | "
                + ", ".join(f"{x:.2f}" for x in finals)
                + f" | {mean:.2f} ± {std:.2f} | {rp['mean']:.2f} ± {rp['std']:.2f} | "
                + ("n/a (1 seed)" if p != p else f"{p:.1e}")
                + f" | {'yes' if clearly else 'no'} | {wall:.1f} min |"
            )
    lines += ["", "The envs:", ""]
    lines += [f"- `{env}`: {what}" for env, (_, what) in CHECKS.items()]
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "continuous_goals.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(RESULTS, "continuous_goals.json"), "w") as f:
        json.dump(out, f, indent=1, sort_keys=True)
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Learning parity of a setting against today's: ``experiment=quick`` on Rover-Tower, 3 seeds each.

    python -m benchmarks.learning_parity run fused        # the 6 runs, one at a time (resumable)
    python -m benchmarks.learning_parity analyse fused    # -> results/learning_parity_fused.md
    python -m benchmarks.learning_parity run precision    # bf16 against fp32

Two comparisons (:data:`COMPARISONS`): ``precision`` (``precision=bf16`` against fp32) and
``fused`` (γ-sparsemax γ = 0.1 with the attention chain fused in the C++ extension,
``attn.fused=cpp``, against today's path, ``attn.fused=off``). Each run is
``python train.py experiment=quick seed=<k> num_threads=1 <the arm's overrides>`` into
``runs/parity/<comparison>/<arm>/seed<k>``; a run killed half way resumes from its checkpoint on
the next ``run``. The goal: the final greedy evaluation return of the new arm (mean over seeds)
within one standard deviation (over seeds) of the baseline arm's.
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
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "runs" / "parity"
RESULTS = ROOT / "benchmarks" / "results"
SEEDS = (0, 1, 2)


@dataclass(frozen=True)
class Comparison:
    """A new arm against a baseline arm: their names and ``train.py`` overrides."""

    title: str
    baseline: tuple[str, tuple[str, ...]]
    new: tuple[str, tuple[str, ...]]

    @property
    def arms(self) -> dict[str, tuple[str, ...]]:
        return dict([self.baseline, self.new])


COMPARISONS = {
    "precision": Comparison(
        "bf16 learning parity",
        ("fp32", ("precision=fp32",)),
        ("bf16", ("precision=bf16",)),
    ),
    "fused": Comparison(
        "Fused attention chain: learning parity",
        ("off", ("attn=sparsemax", "attn.gamma=0.1", "attn.fused=off")),
        ("cpp", ("attn=sparsemax", "attn.gamma=0.1", "attn.fused=cpp")),
    ),
}


def run_command(python: str, comparison: str, arm: str, seed: int) -> list[str]:
    """The command of one run: a resume where a checkpoint exists, else a fresh start."""
    out = RUNS / comparison / arm / f"seed{seed}"
    if (out / "checkpoints").is_dir():
        return [python, "train.py", f"resume={out}"]
    return [
        python,
        "train.py",
        "experiment=quick",
        f"seed={seed}",
        *COMPARISONS[comparison].arms[arm],
        "num_threads=1",
        "progress=false",
        f"hydra.run.dir={out}",
    ]


def run(python: str, comparison: str) -> None:
    """Every run not finished, one at a time; each start or resume appends the machine it runs
    on to the run's ``machine.txt``."""
    from torchrl_sparse_attn.hardware import machine_line

    for seed in SEEDS:
        for arm in COMPARISONS[comparison].arms:
            out = RUNS / comparison / arm / f"seed{seed}"
            if (out / "final_model.pt").exists():
                continue
            cmd = run_command(python, comparison, arm, seed)
            print(" ".join(cmd), flush=True)
            out.mkdir(parents=True, exist_ok=True)
            with open(out / "machine.txt", "a") as f:
                f.write(machine_line(1) + "\n")
            env = {**os.environ, "OMP_NUM_THREADS": "1"}
            subprocess.run(cmd, cwd=ROOT, env=env, check=True)


def final_figures(run_dir: Path) -> dict:
    """The last evaluation of a finished run and its totals, from its metrics.csv."""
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


def _machine(run_dir: Path) -> str:
    """The CPU(s) the run trained on, from the ``machine.txt`` that :func:`run` appends to."""
    path = run_dir / "machine.txt"
    if not path.is_file():
        return "not recorded"
    return " / ".join(dict.fromkeys(path.read_text().split("\n")[:-1]))


def analyse(comparison: str, runs: Path = RUNS, out: Path | None = None) -> int:
    spec = COMPARISONS[comparison]
    out = out or RESULTS / f"learning_parity_{comparison}"
    table, finals = [], {}
    for arm in spec.arms:
        for seed in SEEDS:
            d = runs / comparison / arm / f"seed{seed}"
            if not (d / "final_model.pt").exists():
                print(f"{d} is not finished: run `learning_parity run {comparison}` first")
                return 1
            r = final_figures(d)
            table.append({"arm": arm, "seed": seed, "machine": _machine(d), **r})
            finals.setdefault(arm, []).append(r["greedy"])
    base, new = spec.baseline[0], spec.new[0]
    mean = {a: statistics.mean(v) for a, v in finals.items()}
    std = {a: statistics.stdev(v) for a, v in finals.items()}
    gap = abs(mean[new] - mean[base])
    met = gap <= std[base]
    machines = sorted({r["machine"] for r in table})
    lines = [
        f"# {spec.title}",
        "",
        f"Machine: {'; '.join(machines)}. Runs: `python train.py experiment=quick seed=<k> "
        f"num_threads=1 <arm>` (Rover-Tower, 1,800 episodes, MAAC's schedule, 48 greedy "
        "evaluation episodes at the end), one at a time; the arms: "
        + "; ".join(f"{a}: `{' '.join(o)}`" for a, o in spec.arms.items())
        + f". Command: `python -m benchmarks.learning_parity run {comparison}`, then "
        f"`analyse {comparison}`.",
        "",
        "| arm | seed | episodes | updates | final greedy return | final sampled return "
        "| wall time (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in table:
        lines.append(
            f"| {r['arm']} | {r['seed']} | {r['episodes']} | {r['updates']} | "
            f"{r['greedy']:.2f} | {r['sampled']:.2f} | {r['wall_time']:.0f} |"
        )
    lines += [
        "",
        f"{base}: {mean[base]:.2f} ± {std[base]:.2f}; {new}: {mean[new]:.2f} ± "
        f"{std[new]:.2f} (mean ± std over seeds). Goal ({new} within one {base} standard "
        f"deviation of {base}): {'met' if met else 'missed'} (gap {gap:.2f}).",
    ]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(
        json.dumps({"runs": table, "mean": mean, "std": std, "met": met}, indent=1) + "\n"
    )
    print("\n".join(lines))
    return 0 if math.isfinite(gap) else 1


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("mode", choices=["run", "analyse"])
    parser.add_argument("comparison", choices=sorted(COMPARISONS))
    parser.add_argument("--python", default=sys.executable)
    args = parser.parse_args(argv)
    if args.mode == "run":
        run(args.python, args.comparison)
        return 0
    return analyse(args.comparison)


if __name__ == "__main__":
    sys.exit(main())

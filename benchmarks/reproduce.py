"""Reproduce the SparseMAAC paper's comparison: run the sweeps, then analyse the run directories.

    # run (resumable train.py runs), then analyse
    python -m benchmarks.reproduce run --env rover_tower --episodes 1800 --seeds 0 1 2 --workers 2
    python -m benchmarks.reproduce analyse runs/reproduce --out results/

    # analyse any finished train.py runs (directories holding metrics.csv)
    python -m benchmarks.reproduce analyse path/to/runs --out figures/

``run`` runs, per environment and seed, MAAC (``attn=softmax``) and SparseMAAC per γ
(``attn=sparsemax attn.gamma=γ``) in ``<out>/<env>/<arm>/seed<k>`` through the run queue of
:mod:`benchmarks.run_queue`: ``--workers`` runs at once, one torch thread each, and running the
same command again resumes the unfinished runs from their checkpoints and skips the finished.
``analyse`` writes the tables and figures listed in :mod:`benchmarks.run_analysis`.
"""

from __future__ import annotations

import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

GAMMAS = (1.0, 0.1, 0.01)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser("run", help="run (or resume) the comparison's train.py runs")
    run.add_argument("--env", nargs="+", default=["rover_tower"])
    run.add_argument(
        "--episodes",
        type=int,
        nargs="+",
        default=[50_000],
        help="per env (one value for all, or one per --env)",
    )
    run.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    run.add_argument("--gammas", type=float, nargs="+", default=list(GAMMAS))
    run.add_argument("--workers", type=int, default=1, help="runs at once (one torch thread each)")
    run.add_argument("--out", default=os.path.join(ROOT, "runs", "reproduce"))
    run.add_argument(
        "--extra",
        nargs="*",
        default=[],
        help="more overrides for every run, e.g. env.backend=vectorized",
    )
    an = sub.add_parser("analyse", help="figures and the results table from finished runs")
    an.add_argument("roots", nargs="+")
    an.add_argument("--out", default=os.path.join(ROOT, "results"))
    args = parser.parse_args(argv)
    if args.cmd == "run":
        from benchmarks.run_queue import run_queue, sweep_plan

        if len(args.episodes) not in (1, len(args.env)):
            raise SystemExit(
                f"error: --episodes {args.episodes}: give one count, or one per --env {args.env}"
            )
        if args.workers < 1:
            raise SystemExit(f"error: --workers must be >= 1, got {args.workers}")
        episodes = args.episodes * len(args.env) if len(args.episodes) == 1 else args.episodes
        try:
            plan = sweep_plan(args.env, episodes, args.seeds, args.gammas, args.out, args.extra)
        except ValueError as err:
            raise SystemExit(f"error: --gammas: {err}") from err
        sys.exit(1 if run_queue(plan, args.workers, export_each=False) else 0)
    from benchmarks.run_analysis import analyse

    try:
        table, figures = analyse(args.roots, args.out)
    except FileNotFoundError as err:
        raise SystemExit(f"error: {err}") from err
    print(table)
    print("\n".join(figures))


if __name__ == "__main__":
    main()

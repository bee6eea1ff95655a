"""Analyse the SparseMAAC paper's comparison: the figures, tables and claims from run directories.

    python -m benchmarks.reproduce analyse runs/reproduction --out results/
    python -m benchmarks.reproduce analyse results/runs/rover_tower --out results/repro5x

    # any finished train.py runs (directories holding metrics.csv and config.yaml)
    python -m benchmarks.reproduce analyse path/to/runs --out figures/

The runs themselves are sweeps of ``train.py`` (``python train.py -m +sweep=reproduction``, the
plans in ``conf/sweep/``), which Hydra's launchers schedule. ``analyse`` writes the tables and
figures listed in :mod:`benchmarks.run_analysis`, from live run directories or from the evidence
committed under ``results/runs`` alike.
"""

from __future__ import annotations

import argparse
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    an = sub.add_parser("analyse", help="figures and the results table from finished runs")
    an.add_argument("roots", nargs="+")
    an.add_argument("--out", default=os.path.join(ROOT, "results"))
    args = parser.parse_args(argv)
    from benchmarks.run_analysis import analyse

    try:
        table, figures = analyse(args.roots, args.out)
    except FileNotFoundError as err:
        raise SystemExit(f"error: {err}") from err
    print(table)
    print("\n".join(figures))


if __name__ == "__main__":
    main()

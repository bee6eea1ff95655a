"""The whole analysis of a set of run directories, written to one output folder."""

from __future__ import annotations

import json
import os
import sys

from .claims import adaptive_vs_fixed_gamma, paper_claims
from .figures import gap_figures, make_figures
from .runs import FRESH_EVAL_DIR, collect, find_runs
from .tables import (
    against_reported_maac,
    fidelity,
    gap_vs_agents,
    learned_gamma_table,
    results_table,
    write_table,
)


def _write_report(out: str, name: str, rows: list[dict], text: str) -> None:
    """``<name>.md`` (the table) and ``<name>.json`` (its rows) in ``out``."""
    with open(os.path.join(out, f"{name}.md"), "w") as f:
        f.write(text)
    with open(os.path.join(out, f"{name}.json"), "w") as f:
        json.dump(rows, f, indent=1)


def analyse(
    roots: list[str], out: str, fresh_dirs: tuple[str, ...] = (FRESH_EVAL_DIR,)
) -> tuple[str, list[str]]:
    """Every table and figure of the runs found under ``roots``, written to ``out``.

    Args:
        roots: directories searched for runs (:func:`~run_analysis.runs.find_runs`).
        out: the output folder (created if missing).
        fresh_dirs: folders of fresh-state figures (``python -m benchmarks.fresh_eval``'s
            ``<env>.json``), matched to the runs by their final model's sha256; default
            ``results/fresh_eval``. Where every finished run of an environment has them they
            are its headline return (:func:`~run_analysis.tables.results_table`).

    Returns:
        The results table's Markdown and the paths of the figures written.

    Raises:
        FileNotFoundError: no run under any of ``roots``.
        ValueError: fresh-state figures of a run measured on another model than its own.
    """
    runs = [r for root in roots for r in find_runs(root)]
    if not runs:
        raise FileNotFoundError(
            f"no train.py runs (directories with metrics.csv and config.yaml) under {roots}"
        )
    os.makedirs(out, exist_ok=True)
    data = collect(runs, fresh_dirs)
    rows = results_table(data)
    missing = [m for r in rows for m in r["fresh_missing"]]
    if missing:
        print(
            f"warning: {len(missing)} finished run(s) without fresh-state figures (their "
            f"environments report in-training returns): {', '.join(missing)}",
            file=sys.stderr,
        )
    table = write_table(rows, out)
    reports = {
        "claims": paper_claims(rows),
        "adaptive_vs_fixed_gamma": adaptive_vs_fixed_gamma(rows),
    }
    if "rover_tower" in data:
        reports["fidelity"] = fidelity(data)
        reports["maac_reference"] = against_reported_maac(rows)
    figures = make_figures(data, out)
    reports["learned_gamma"] = learned_gamma_table(data)
    reports["gap_vs_agents"] = gap_vs_agents(data)
    for name, (found, text) in reports.items():
        if found:
            _write_report(out, name, found, text)
    if reports["gap_vs_agents"][0]:
        figures += gap_figures(reports["gap_vs_agents"][0], out)
    return table, figures

"""benchmarks/env_goals.py: the learning checks' final greedy return is the mean of the last
three evaluations (as every other table's), the fresh-state figures beside it."""

from __future__ import annotations

import csv
import json
import os
import shutil
import statistics

from benchmarks import env_goals
from benchmarks.fresh_eval import FORMAT, file_sha256

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_final_return_is_the_mean_of_the_last_three_evaluations(tmp_path):
    src = os.path.join(ROOT, "results", "runs", "simple_spread", "softmax", "seed0")
    run = tmp_path / "runs" / "simple_spread" / "softmax" / "seed0"
    shutil.copytree(src, run)
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    evals = [float(r["eval_greedy_return"]) for r in rows if r["eval_greedy_return"]]
    assert len(evals) > 3 and evals[-1] != statistics.fmean(evals[-3:])
    out = tmp_path / "env_goals.md"
    env_goals.main(["--runs", str(tmp_path / "runs"), "--fresh", str(tmp_path), "--out", str(out)])
    (line,) = [ln for ln in out.read_text().splitlines() if ln.startswith("| simple_spread |")]
    cells = [c.strip() for c in line.split("|")]
    assert cells[5] == f"{statistics.fmean(evals[-3:]):.2f}"
    assert cells[10] == "n/a"  # no fresh-state figures in that folder
    # with a fresh-state record of this very model, its figure is beside the logged one
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    record = {"run": "x", "model_sha256": file_sha256(str(run / "final_model.pt"))}
    record["greedy"] = {"mean": -21.5, "sd": 6.0, "n": 480, "returns": []}
    data = {"env": "simple_spread", "protocol": {"format": FORMAT}, "runs": [record]}
    (fresh / "simple_spread.json").write_text(json.dumps(data))
    env_goals.main(["--runs", str(tmp_path / "runs"), "--fresh", str(fresh), "--out", str(out)])
    (line,) = [ln for ln in out.read_text().splitlines() if ln.startswith("| simple_spread |")]
    assert "-21.50 (-21.50 ± 0.00)" in line

"""``python -m benchmarks.rerun_match``: where a rerun's training log parts from a committed
one, on a committed log and copies of it changed in known places."""

from __future__ import annotations

import csv
import math
import os

import pytest

from benchmarks import rerun_match

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMITTED = os.path.join(
    ROOT, "results", "runs", "grouped_treasure_collection", "softmax", "seed0", "metrics.csv"
)


def _rows(path):
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return reader.fieldnames, list(reader)


def _write(path, fields, rows):
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    return str(path)


def _committed_cell(episodes, column):
    _, rows = _rows(COMMITTED)
    return next(r[column] for r in rows if int(r["episodes"]) == episodes)


def test_a_log_reproduces_itself_and_timing_never_counts(tmp_path):
    fields, rows = _rows(COMMITTED)
    for row in rows:  # another machine's speed
        row["wall_time"] = str(float(row["wall_time"]) * 2)
        row["frames_per_s"] = str(float(row["frames_per_s"]) / 2)
    rerun = _write(tmp_path / "metrics.csv", fields, rows)
    result = rerun_match.compare(COMMITTED, str(tmp_path))
    assert result["first"] is None and result["schedule_matches"]
    assert result["rows"][0] == 108 and result["rows"][-1] == 2004
    assert all(s["first_episodes"] is None for s in result["columns"].values())
    assert "reproduces the committed log" in rerun_match.report(result, COMMITTED, rerun, None)


def test_the_first_difference_and_each_columns_drift(tmp_path):
    fields, rows = _rows(COMMITTED)
    by_episode = {int(r["episodes"]): r for r in rows}
    old = float(by_episode[504]["loss_qvalue"])
    by_episode[504]["loss_qvalue"] = repr(old * 1.01)
    by_episode[1008]["loss_qvalue"] = repr(float(by_episode[1008]["loss_qvalue"]) * 1.5)
    by_episode[1008]["eval_greedy_return"] = ""  # logged in one log only
    rerun = _write(tmp_path / "rerun.csv", fields, rows)
    result = rerun_match.compare(COMMITTED, rerun)
    assert result["first"] == {
        "episodes": 504,
        "column": "loss_qvalue",
        "committed": _committed_cell(504, "loss_qvalue"),
        "rerun": repr(old * 1.01),
    }
    assert result["schedule_matches"]
    q = result["columns"]["loss_qvalue"]
    assert q["first_episodes"] == 504 and q["max_relative"] == pytest.approx(1 / 3, rel=1e-6)
    g = result["columns"]["eval_greedy_return"]
    assert g["first_episodes"] == 1008 and math.isinf(g["max_relative"])
    assert result["columns"]["entropy"]["first_episodes"] is None
    text = rerun_match.report(result, COMMITTED, rerun, None)
    assert "They part at episode 504" in text and "| loss_qvalue | 504 |" in text
    # only the rows up to 400 episodes: none of the changes is inside
    assert rerun_match.compare(COMMITTED, rerun, until=400)["first"] is None


def test_a_different_schedule_and_a_longer_rerun(tmp_path):
    fields, rows = _rows(COMMITTED)
    longer = [dict(r) for r in rows] + [dict(rows[-1], episodes="2100")]
    longer[3]["updates"] = str(int(longer[3]["updates"]) + 4)
    rerun = _write(tmp_path / "rerun.csv", fields, longer)
    result = rerun_match.compare(COMMITTED, rerun)
    assert not result["schedule_matches"]
    assert result["first"]["column"] == "updates"
    assert result["first"]["episodes"] == int(rows[3]["episodes"])
    assert result["only_rerun"]["episodes"] == [2100]
    assert rerun_match.compare(COMMITTED, rerun, until=2004)["only_rerun"]["episodes"] == []
    assert "**differs**" in rerun_match.report(result, COMMITTED, rerun, None)


def test_bad_input_says_what_is_wrong(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no training log at"):
        rerun_match.compare(COMMITTED, str(tmp_path))
    fields, rows = _rows(COMMITTED)
    bad = _write(tmp_path / "bad.csv", fields, [dict(rows[0], episodes="ten")])
    with pytest.raises(ValueError, match="episodes='ten', expected an integer"):
        rerun_match.compare(COMMITTED, bad)
    twice = _write(tmp_path / "twice.csv", fields, [rows[0], rows[0]])
    with pytest.raises(ValueError, match="episode 108 is logged twice"):
        rerun_match.compare(COMMITTED, twice)
    late = _write(tmp_path / "late.csv", fields, [rows[-1]])
    with pytest.raises(ValueError, match="no common episode up to 1000"):
        rerun_match.compare(COMMITTED, late, until=1000)
    with pytest.raises(ValueError, match="until=0"):
        rerun_match.compare(COMMITTED, COMMITTED, until=0)
    assert rerun_match.main([COMMITTED, str(tmp_path / "none")]) == 2
    assert "error: no training log at" in capsys.readouterr().err


def test_the_command_writes_its_report(tmp_path, capsys):
    out = tmp_path / "report" / "rerun.md"
    assert rerun_match.main([COMMITTED, COMMITTED, "--until", "2004", "--out", str(out)]) == 0
    assert out.read_text() == capsys.readouterr().out
    assert "--until 2004" in out.read_text()

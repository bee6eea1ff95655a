"""``python -m benchmarks.rerun_match``: where a rerun's training log parts from a committed
one, on a committed log and copies of it changed in known places."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil

import pytest

from benchmarks import rerun_match

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RUN = os.path.join(ROOT, "results", "runs", "grouped_treasure_collection", "softmax", "seed0")
COMMITTED = os.path.join(RUN, "metrics.csv")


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


def _copy_run(tmp_path, name, files=("metrics.csv", "attention_stats.json", "config.yaml")):
    dst = tmp_path / name
    dst.mkdir()
    for file in files:
        shutil.copy(os.path.join(RUN, file), dst / file)
    return dst


def test_attention_snapshots_are_compared_statistic_by_statistic(tmp_path):
    same = _copy_run(tmp_path, "same")
    att = rerun_match.compare_attention(RUN, str(same))
    assert att["snapshots"][0] == 108 and att["snapshots"][-1] == 2004
    assert att["first"] is None
    # two groups x (entropy, support, zero_fraction, max_weight, mass_on_relevant), updates and
    # agent 0's histogram
    assert len(att["statistics"]) == 12
    assert "Every attention statistic is equal" in rerun_match.report(
        rerun_match.compare(RUN, str(same)), RUN, str(same), None, att
    )

    changed = _copy_run(tmp_path, "changed")
    records = json.loads((changed / "attention_stats.json").read_text())
    at = {r["episodes"]: r for r in records}
    old = at[804]["groups"]["deposit"]["mass_on_relevant"][2]
    at[804]["groups"]["deposit"]["mass_on_relevant"][2] = old * (1 + 1e-5)  # one head
    at[1500]["agent0_weights"]["bins"][3] += 1
    del at[1800]["groups"]["collector"]["entropy"]
    (changed / "attention_stats.json").write_text(json.dumps(records))
    att = rerun_match.compare_attention(RUN, str(changed))
    assert att["first"]["episodes"] == 804
    assert att["first"]["statistic"] == "deposit/mass_on_relevant"
    stats = att["statistics"]
    assert stats["deposit/mass_on_relevant"]["max_relative"] == pytest.approx(1e-5, rel=1e-2)
    assert stats["agent0_weights"]["first_episodes"] == 1500
    assert stats["collector/entropy"]["first_episodes"] == 1800
    assert math.isinf(stats["collector/entropy"]["max_relative"])
    assert stats["collector/support"]["first_episodes"] is None
    text = rerun_match.report(rerun_match.compare(RUN, str(changed)), RUN, str(changed), None, att)
    assert "attention statistics part at episode 804" in text
    assert "| agent0_weights | 1500 |" in text
    # up to 1000 episodes only the first change is inside
    assert set(
        k
        for k, v in rerun_match.compare_attention(RUN, str(changed), 1000)["statistics"].items()
        if v["first_episodes"] is not None
    ) == {"deposit/mass_on_relevant"}


def test_a_live_runs_statistics_come_from_its_snapshots(tmp_path):
    """A run directory without attention_stats.json (a run still training): its records are
    computed from the full snapshot with its env's ground truth, and equal the export's."""
    live = _copy_run(tmp_path, "live", files=("metrics.csv", "config.yaml"))
    (live / "attention").mkdir()
    shutil.copy(os.path.join(RUN, "attention", "episode_0002004.pt"), live / "attention")
    att = rerun_match.compare_attention(RUN, str(live))
    assert att["snapshots"] == [2004] and att["first"] is None
    # a log file, or a run without snapshots, compares no attention
    assert rerun_match.compare_attention(RUN, COMMITTED) is None
    bare = _copy_run(tmp_path, "bare", files=("metrics.csv", "config.yaml"))
    assert rerun_match.compare_attention(RUN, str(bare)) is None


def test_a_snapshot_logged_twice_is_an_error(tmp_path, capsys):
    twice = _copy_run(tmp_path, "twice")
    records = json.loads((twice / "attention_stats.json").read_text())
    (twice / "attention_stats.json").write_text(json.dumps(records + records[:1]))
    with pytest.raises(ValueError, match="two attention snapshots at episode 108"):
        rerun_match.compare_attention(RUN, str(twice))
    assert rerun_match.main([RUN, str(twice)]) == 2
    assert "two attention snapshots at episode 108" in capsys.readouterr().err

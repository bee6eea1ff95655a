"""benchmarks.collectors at a tiny budget: the serial configuration measures, the table
renders, a budget that is no time is refused."""

from __future__ import annotations

import pytest

from benchmarks import collectors


def test_the_serial_configuration_measures_maacs_collector():
    row = collectors.measure("serial", 0.5)
    assert row["transitions"] == 12 * row["steps"] > 0
    assert row["transitions_per_s"] > 0 and row["seconds"] >= 0.5


def test_the_table_says_each_configuration_against_serial():
    rows = [
        {"configuration": "serial", "transitions_per_s": 200.0},
        {"configuration": "ray", "transitions_per_s": 50.0},
    ]
    for row in rows:
        row.update(label=collectors.LABELS[row["configuration"]], startup_s=1.0)
        row["main_process_cpu_share"] = 0.5
    text = collectors.markdown(
        {
            "rows": rows,
            "seconds": 2.0,
            "machine": "a CPU",
            "logical_cpus": 2,
            "command": "python -m benchmarks.collectors --seconds 2",
            "load_before": None,
            "load_after": None,
        }
    )
    assert "| Ray, 2 workers (collector.backend=ray) | 50 | 0.25x | 1.0 | 0.5 |" in text
    assert "Command: `python -m benchmarks.collectors --seconds 2`" in text


def test_a_budget_of_no_time_is_refused(capsys):
    with pytest.raises(SystemExit) as exit_:
        collectors.main(["--seconds", "0"])
    assert exit_.value.code == 2
    assert "--seconds=0.0: expected a positive number of seconds" in capsys.readouterr().err

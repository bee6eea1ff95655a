"""Does a rerun reproduce a committed run's training log, and where do the two part?

A run trained again with the same configuration and seed gives the same log only where every
floating-point operation is the same: the same arithmetic in the code and kernels that round
alike on both CPUs (two CPU kinds may take different vectorised paths, and a difference in the
last bit grows through training). This compares two ``metrics.csv`` files over the log rows
both have (matched by their ``episodes``), column by column, as logged (6 significant
digits), and says

* the schedule: whether ``frames`` and ``updates`` agree on every shared row (they must, or the
  two runs did not train the same budget and nothing else compares);
* the first row and column where a logged value differs, with both values;
* per column, the row of its first difference and the largest relative difference over the
  shared rows, so a reader sees whether the two drift apart slowly or jump at once.

Timing columns (wall time, frames per second, the collection's share of it) are machine facts
and never compared.

Where both arguments are run directories, the attention snapshots are compared too, snapshot
by snapshot (matched by their ``episodes``): every statistic of
:func:`torchrl_sparse_attn.analysis.snapshot_record` per group and head (entropy, support,
exact zeros, largest weight, mass on the relevant agents) and agent 0's weight histogram,
unrounded (in the float32 they are computed in). A committed run's come from its
``attention_stats.json``, a live run's from its ``attention/`` snapshots (the export's own
statistics, with the ground truth of the run's env).

Usage:
    python -m benchmarks.rerun_match results/runs/grouped_treasure_collection/softmax/seed0 \\
        results/runs/grouped_treasure_collection_6000/softmax/seed0 --until 2004 \\
        --out results/repro5x/rerun_gctc_softmax_seed0.md

Either argument may be a run directory (its ``metrics.csv`` is read) or the file itself. The
logs do not record the CPU a run trained on: the report reads the logs only, and whoever cites
it names the two machines.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys

#: columns that record the machine's speed, not the training
TIMING_COLUMNS = ("wall_time", "frames_per_s", "collect_share")
#: columns that fix the schedule: a mismatch means the runs trained different budgets
SCHEDULE_COLUMNS = ("frames", "updates")


def metrics_path(path: str) -> str:
    """``path`` itself when it is a file, else ``path/metrics.csv``; a clear error when absent."""
    candidate = path if os.path.isfile(path) else os.path.join(path, "metrics.csv")
    if not os.path.isfile(candidate):
        raise FileNotFoundError(
            f"no training log at {path!r}: expected a metrics.csv file or a run directory "
            "holding one"
        )
    return candidate


def read_rows(path: str) -> dict[int, dict[str, str]]:
    """The log's rows by their ``episodes`` value (each row's cells as logged, as strings)."""
    with open(metrics_path(path), newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or "episodes" not in reader.fieldnames:
            raise ValueError(f"{path!r}: a training log needs an 'episodes' column first")
        rows: dict[int, dict[str, str]] = {}
        for line, row in enumerate(reader, start=2):
            try:
                episodes = int(row["episodes"])
            except (TypeError, ValueError):
                raise ValueError(
                    f"{path!r} line {line}: episodes={row['episodes']!r}, expected an integer"
                ) from None
            if episodes in rows:
                raise ValueError(f"{path!r} line {line}: episode {episodes} is logged twice")
            rows[episodes] = row
    return rows


def _value(cell: str | None) -> float | None:
    """A logged cell as a number; ``None`` for an empty cell (nothing logged in that row)."""
    if cell is None or cell == "":
        return None
    return float(cell)


def _relative(a: float, b: float) -> float:
    if a == b or (math.isnan(a) and math.isnan(b)):
        return 0.0
    scale = max(abs(a), abs(b))
    return abs(a - b) / scale if scale > 0 else math.inf


def _note_difference(stat: dict, episodes: int, rel: float) -> bool:
    """Adds one comparison to a column's (or statistic's) ``first_episodes`` and
    ``max_relative``; True when it is that column's first difference."""
    stat["max_relative"] = max(stat["max_relative"], rel)
    if rel > 0 and stat["first_episodes"] is None:
        stat["first_episodes"] = episodes
        return True
    return False


def compare(committed: str, rerun: str, until: int | None = None) -> dict:
    """Compares two training logs over their shared rows up to ``until`` episodes (all if None).

    Returns a dict with ``rows`` (the episodes compared), ``only_committed`` / ``only_rerun``
    (rows or columns one log lacks, within ``until``), ``schedule_matches``, ``first`` (the
    earliest difference: ``episodes``, ``column`` and both values, or None when none) and
    ``columns``: per compared column its ``first_episodes`` (None when it never differs) and
    ``max_relative`` difference. A cell logged in one file and empty in the other counts as a
    difference (relative difference infinite).
    """
    a, b = read_rows(committed), read_rows(rerun)
    if until is not None and until < 1:
        raise ValueError(f"until={until}: expected a positive number of episodes")

    def within(e):
        return until is None or e <= until

    shared = sorted(e for e in a if e in b and within(e))
    if not shared:
        raise ValueError(
            f"{committed!r} and {rerun!r} log no common episode"
            + (f" up to {until}" if until is not None else "")
            + ": nothing to compare"
        )
    cols_a = list(next(iter(a.values())).keys())
    cols_b = set(next(iter(b.values())).keys())
    columns = [c for c in cols_a if c in cols_b and c != "episodes" and c not in TIMING_COLUMNS]
    per_column = {c: {"first_episodes": None, "max_relative": 0.0} for c in columns}
    first = None
    for e in shared:
        for c in columns:
            va, vb = _value(a[e][c]), _value(b[e][c])
            if va is None and vb is None:
                continue
            rel = math.inf if va is None or vb is None else _relative(va, vb)
            if _note_difference(per_column[c], e, rel) and first is None:
                first = {"episodes": e, "column": c, "committed": a[e][c], "rerun": b[e][c]}
    schedule = [c for c in SCHEDULE_COLUMNS if c in per_column]
    return {
        "rows": shared,
        "only_committed": {
            "episodes": sorted(e for e in a if e not in b and within(e)),
            "columns": [c for c in cols_a if c not in cols_b],
        },
        "only_rerun": {
            "episodes": sorted(e for e in b if e not in a and within(e)),
            "columns": sorted(c for c in cols_b if c not in set(cols_a)),
        },
        "schedule_matches": all(per_column[c]["first_episodes"] is None for c in schedule),
        "first": first,
        "columns": per_column,
    }


def attention_records(path: str) -> dict[int, dict] | None:
    """A run directory's attention statistics by snapshot episode (``None`` for a log file or a
    run without snapshots): its ``attention_stats.json``, else computed from ``attention/``."""
    if os.path.isfile(path):
        return None
    from torchrl_sparse_attn.analysis import load_attention_records

    relevance_of = None
    if os.path.exists(os.path.join(path, "config.yaml")):
        from benchmarks.run_analysis.runs import read_config
        from envs.ground_truth import run_ground_truth

        env_cfg = read_config(path)["env"]

        def relevance_of(snapshot):
            return run_ground_truth(env_cfg, snapshot["observation"], snapshot["groups"])

    records = load_attention_records(path, relevance_of)
    by_episode: dict[int, dict] = {}
    for record in records:
        if record["episodes"] in by_episode:
            raise ValueError(f"{path!r}: two attention snapshots at episode {record['episodes']}")
        by_episode[record["episodes"]] = record
    return by_episode or None


def _record_values(record: dict) -> dict[str, list[float]]:
    """A snapshot record flattened to ``{name: values}``: ``updates``, ``<group>/<statistic>``
    (one value per head) and ``agent0_weights`` (zeros, then the histogram's counts)."""
    values = {"updates": [float(record["updates"])]}
    for group, stats in record["groups"].items():
        for name, per_head in stats.items():
            values[f"{group}/{name}"] = [float(x) for x in per_head]
    hist = record.get("agent0_weights")
    if hist is not None:
        values["agent0_weights"] = [float(hist["zeros"]), *map(float, hist["bins"])]
    return values


def compare_attention(committed: str, rerun: str, until: int | None = None) -> dict | None:
    """The attention snapshots of two run directories compared, as :func:`compare` does the logs.

    Returns ``None`` when either side has no snapshots (or is a log file), else a dict with
    ``snapshots`` (the episodes compared; empty when they share none), ``first`` (the earliest
    differing statistic: ``episodes``, ``statistic``, both values; None when none) and
    ``statistics``: per flattened name (:func:`_record_values`) its ``first_episodes`` and
    ``max_relative`` difference over heads and snapshots. A statistic one side lacks counts as
    a difference (infinite).
    """
    a, b = attention_records(committed), attention_records(rerun)
    if a is None or b is None:
        return None
    shared = sorted(e for e in a if e in b and (until is None or e <= until))
    per_stat: dict[str, dict] = {}
    first = None
    for e in shared:
        va, vb = _record_values(a[e]), _record_values(b[e])
        for name in list(va) + [n for n in vb if n not in va]:
            xa, xb = va.get(name), vb.get(name)
            if xa is None or xb is None or len(xa) != len(xb):
                rel = math.inf
            else:
                rel = max((_relative(x, y) for x, y in zip(xa, xb)), default=0.0)
            stat = per_stat.setdefault(name, {"first_episodes": None, "max_relative": 0.0})
            if _note_difference(stat, e, rel) and first is None:
                first = {"episodes": e, "statistic": name, "committed": xa, "rerun": xb}
    return {"snapshots": shared, "first": first, "statistics": per_stat}


def _attention_report(att: dict | None) -> list[str]:
    if att is None:
        return []
    shots = att["snapshots"]
    if not shots:
        return ["", "Attention snapshots: none at the same episodes; not compared."]
    lines = [
        "",
        f"Attention snapshots: {len(shots)} both have, episodes {shots[0]}-{shots[-1]}; "
        f"{len(att['statistics'])} statistics each (per group and head, and agent 0's weight "
        "histogram), unrounded (float32).",
    ]
    first = att["first"]
    if first is None:
        return lines + ["", "**Every attention statistic is equal on every shared snapshot.**"]
    lines += [
        "",
        f"**The attention statistics part at episode {first['episodes']}**, first in "
        f"`{first['statistic']}` (committed {first['committed']}, rerun {first['rerun']}).",
        "",
        "| statistic | first differing snapshot (episodes) | largest relative difference |",
        "|---|---:|---:|",
    ]
    for name, stat in att["statistics"].items():
        if stat["first_episodes"] is not None:
            lines.append(f"| {name} | {stat['first_episodes']} | {stat['max_relative']:.3g} |")
    return lines


def report(
    result: dict, committed: str, rerun: str, until: int | None, attention: dict | None = None
) -> str:
    """The comparison as markdown: verdict, first difference, then a row per differing column."""
    rows = result["rows"]
    lines = [
        f"# Rerun against the committed log: {rerun} vs {committed}",
        "",
        f"Command: `python -m benchmarks.rerun_match {committed} {rerun}"
        + (f" --until {until}`" if until is not None else "`"),
        "",
        f"Compared: {len(rows)} log rows both have, episodes {rows[0]}-{rows[-1]}; every column "
        f"but the timing ones ({', '.join(TIMING_COLUMNS)}), as logged (6 significant digits).",
    ]
    for side in ("only_committed", "only_rerun"):
        extra = result[side]
        if extra["episodes"] or extra["columns"]:
            lines.append(
                f"Only in the {side.split('_')[1]} log: episodes {extra['episodes'] or 'none'}, "
                f"columns {extra['columns'] or 'none'}."
            )
    lines.append(
        "Schedule (frames, updates): "
        + ("the same on every shared row." if result["schedule_matches"] else "**differs**.")
    )
    first = result["first"]
    if first is None:
        lines += ["", "**The rerun reproduces the committed log on every shared row.**"]
        return "\n".join(lines + _attention_report(attention)) + "\n"
    lines += [
        "",
        f"**They part at episode {first['episodes']}**, first in `{first['column']}` "
        f"(committed {first['committed'] or 'empty'}, rerun {first['rerun'] or 'empty'}).",
        "",
        "| column | first differing row (episodes) | largest relative difference |",
        "|---|---:|---:|",
    ]
    same = []
    for c, stat in result["columns"].items():
        if stat["first_episodes"] is None:
            same.append(c)
            continue
        lines.append(f"| {c} | {stat['first_episodes']} | {stat['max_relative']:.3g} |")
    lines += ["", f"Equal on every shared row: {', '.join(same) if same else 'no column'}."]
    return "\n".join(lines + _attention_report(attention)) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("committed", help="the committed run's directory or metrics.csv")
    parser.add_argument("rerun", help="the rerun's directory or metrics.csv")
    parser.add_argument("--until", type=int, default=None, help="compare rows up to this episode")
    parser.add_argument("--out", default=None, help="also write the report to this file")
    args = parser.parse_args(argv)
    try:
        result = compare(args.committed, args.rerun, args.until)
        attention = compare_attention(args.committed, args.rerun, args.until)
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    text = report(result, args.committed, args.rerun, args.until, attention)
    print(text, end="")
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Does a rerun reproduce a committed run's training log, and where do the two part?

A run trained again with the same configuration and seed gives the same log only where every
floating-point operation is the same: the same code and a CPU whose kernels round alike (a
Zen 3 without AVX-512 and a Zen 5 with it take different paths through oneDNN and torch's
vectorised loops, and a difference in the last bit grows through training). This compares two
``metrics.csv`` files over the log rows both have (matched by their ``episodes``), column by
column, as logged (6 significant digits), and says

* the schedule: whether ``frames`` and ``updates`` agree on every shared row (they must, or the
  two runs did not train the same budget and nothing else compares);
* the first row and column where a logged value differs, with both values;
* per column, the row of its first difference and the largest relative difference over the
  shared rows, so a reader sees whether the two drift apart slowly or jump at once.

Timing columns (wall time, frames per second, the collection's share of it) are machine facts
and never compared.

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
            stat = per_column[c]
            stat["max_relative"] = max(stat["max_relative"], rel)
            if rel > 0 and stat["first_episodes"] is None:
                stat["first_episodes"] = e
                if first is None:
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


def report(result: dict, committed: str, rerun: str, until: int | None) -> str:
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
        return "\n".join(lines) + "\n"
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
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("committed", help="the committed run's directory or metrics.csv")
    parser.add_argument("rerun", help="the rerun's directory or metrics.csv")
    parser.add_argument("--until", type=int, default=None, help="compare rows up to this episode")
    parser.add_argument("--out", default=None, help="also write the report to this file")
    args = parser.parse_args(argv)
    try:
        result = compare(args.committed, args.rerun, args.until)
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    text = report(result, args.committed, args.rerun, args.until)
    print(text, end="")
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

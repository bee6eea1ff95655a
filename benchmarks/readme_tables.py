"""Copy the measured benchmark tables into README.md, between their markers.

    python benchmarks/readme_tables.py           # rewrite README.md in place
    python benchmarks/readme_tables.py --check   # exit 1 if README.md is out of date

Each ``<!-- results:NAME -->`` ... ``<!-- /results:NAME -->`` block of the README is replaced by
``benchmarks/results/NAME.md`` (as the benchmark wrote it, its title dropped), so the README's
figures are the measured ones, with their machine line and command.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
BLOCK = re.compile(r"(<!-- results:(?P<name>[\w-]+) -->\n)(.*?)(<!-- /results:(?P=name) -->)", re.S)


def _body(name: str) -> str:
    path = RESULTS / f"{name}.md"
    if not path.is_file():
        raise SystemExit(f"README names results {name!r}, but {path} does not exist")
    lines = path.read_text().splitlines()
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    # the results' own section headings sit one level below the README's
    lines = [("#" + line if line.startswith("## ") else line) for line in lines]
    return "\n".join(lines).strip() + "\n"


def render(readme: str) -> str:
    """``readme`` with every results block replaced by the current results file."""
    return BLOCK.sub(lambda m: m.group(1) + _body(m.group("name")) + m.group(4), readme)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="only check, write nothing")
    args = parser.parse_args(argv)
    path = ROOT / "README.md"
    old = path.read_text()
    new = render(old)
    if args.check:
        if new != old:
            print("README.md is out of date: run python benchmarks/readme_tables.py")
            return 1
        return 0
    path.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())

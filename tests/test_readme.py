"""The README's promises: the set-up commands up front, the own-loop snippet runs as written."""

from __future__ import annotations

import importlib.util
import math
import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()


def test_first_screen_shows_the_two_commands():
    first_screen = "\n".join(README.splitlines()[:12])
    assert "make train" in first_screen and "make test" in first_screen
    assert first_screen.index("make train") < first_screen.index("make test")


def _snippet() -> str:
    match = re.search(r"<!-- snippet: own-loop -->\s*```python\n(.*?)```", README, re.S)
    assert match, "the own-loop snippet is missing from README.md"
    return match.group(1)


def test_own_loop_snippet_is_short_and_runs(tmp_path):
    code = _snippet()
    assert len(code.strip().splitlines()) <= 30
    script = tmp_path / "snippet.py"
    script.write_text(code)
    proc = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [
        l for l in proc.stdout.splitlines() if re.match(r"^\d+ \S+$", l)
    ]  # skip torchrl INFO lines
    # one line per collected batch once the buffer holds a batch: 300..1000 frames
    assert [int(l.split()[0]) for l in lines] == list(range(300, 1001, 100))
    assert all(math.isfinite(float(l.split()[1])) for l in lines)  # no NaN, no inf


def test_benchmark_tables_in_the_readme_are_the_measured_ones():
    spec = importlib.util.spec_from_file_location(
        "readme_tables", os.path.join(ROOT, "benchmarks", "readme_tables.py")
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert "<!-- results:update -->" in README
    assert module.render(README) == README, "run python benchmarks/readme_tables.py"

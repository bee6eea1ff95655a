"""The benchmarks are a package run as modules: none edits sys.path, each one imports, and
``python -m benchmarks.<name> --help`` works from the repository root."""

from __future__ import annotations

import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODULES = sorted(
    f"benchmarks.{p.stem}" for p in (ROOT / "benchmarks").glob("*.py") if p.stem != "__init__"
) + sorted(f"benchmarks.{p.parent.name}" for p in (ROOT / "benchmarks").glob("*/__init__.py"))

#: an edit of the import path: sys.path.insert/append/..., sys.path[...] = or sys.path = ...;
#: or the repository put on it by pytest's syspath_prepend or a child's PYTHONPATH (a test may
#: put a user's plugin module from its tmp_path there: the repository is installed, ``pip
#: install -e .``, and ``benchmarks`` is found from the root, setup.cfg's ``pythonpath``)
EDIT = re.compile(
    r"sys\.path\s*(\.\s*(insert|append|extend|remove|pop|clear)\b|\[[^\]]*\]\s*=|\+?=[^=])"
    r"|(syspath_prepend|PYTHONPATH).*(ROOT|REPO|benchmarks|__file__)"
)


def _sources():
    for folder in ("benchmarks", "tests"):
        for path in sorted((ROOT / folder).rglob("*")):
            if path.suffix in (".py", ".sh") and "results" not in path.parts:
                yield path


def test_no_benchmark_or_test_edits_sys_path():
    this = Path(__file__).resolve()
    edits = [
        f"{path.relative_to(ROOT)}:{n}: {line.strip()}"
        for path in _sources()
        if path.resolve() != this
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if EDIT.search(line)
    ]
    assert not edits, "run benchmarks as modules, import them as a package:\n" + "\n".join(edits)


def test_the_pattern_catches_the_edits_it_names():
    for line in (
        "sys.path.insert(0, ROOT)",
        "sys.path.append(os.path.join(ROOT, 'benchmarks'))",
        "sys.path[0] = str(REPO)",
        "sys.path = [here, *sys.path]",
        "monkeypatch.syspath_prepend(os.path.join(ROOT, 'benchmarks'))",
        "env['PYTHONPATH'] = ROOT",
        'env = dict(os.environ, PYTHONPATH=f"{REPO}{os.pathsep}{tmp_path}")',
    ):
        assert EDIT.search(line), line
    for line in (
        "none edits ``sys.path``",
        "if sys.path == before:",
        "print(sys.path)",
        "monkeypatch.syspath_prepend(str(tmp_path))",  # a user's plugin module
    ):
        assert not EDIT.search(line), line


def test_no_benchmark_shadows_a_package():
    # `envs` is the environments' package: a benchmarks/envs.py once shadowed it
    assert not (ROOT / "benchmarks" / "envs.py").exists()
    import envs

    assert Path(envs.__file__).resolve().parent == ROOT / "envs"


@pytest.mark.parametrize("name", MODULES)
def test_each_benchmark_module_imports(name):
    module = importlib.import_module(name)
    assert Path(module.__file__).resolve().is_relative_to(ROOT / "benchmarks")
    doc = module.__doc__ or ""
    # libraries of the analysis and of `benchmarks.update --original`, not commands
    if name not in ("benchmarks.run_analysis", "benchmarks.maac_original"):
        # its usage shows the module form, and no script path
        assert f"python -m {name}" in doc, f"{name}'s docstring shows no `python -m {name}`"
    assert not re.search(r"python \S*benchmarks/\w+\.py", doc), name


@pytest.mark.parametrize("argv", [["benchmarks.update", "--help"], ["benchmarks.env_speed", "-h"]])
def test_benchmarks_run_as_modules(argv):
    proc = subprocess.run(
        [sys.executable, "-m", *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.startswith("usage: "), proc.stdout[:200]


def test_train_pairs_refuses_an_odd_number_of_pairs(capsys):
    from benchmarks import train_pairs

    with pytest.raises(SystemExit, match="--pairs must be an even number >= 2.*got 5"):
        train_pairs.main(["--baseline", str(ROOT), "--pairs", "5"])


def test_train_pairs_alternates_the_first_side():
    from benchmarks.train_pairs import pair_order

    firsts = [pair_order(k)[0] for k in range(6)]
    assert firsts == ["before", "after"] * 3


def test_train_pairs_summary_separates_a_position_effect():
    from benchmarks.train_pairs import summarize

    # equal speed on both sides, the first run of every pair 20% faster than the second
    pairs = []
    for k in range(6):
        first = "before" if k % 2 == 0 else "after"
        second = "after" if first == "before" else "before"
        pairs.append({"first": first, first: 120.0, second: 100.0})
    s = summarize(pairs)
    assert s["median_ratio_before_first"] == pytest.approx(100 / 120)
    assert s["median_ratio_after_first"] == pytest.approx(120 / 100)
    # the verdict sits between the two, at the mean of the middle ratios
    assert s["median_ratio"] == pytest.approx((100 / 120 + 120 / 100) / 2)
    assert s["within"]
    with pytest.raises(ValueError, match="balanced"):
        summarize(pairs[:3])


def test_train_pairs_times_the_update_alone_as_each_checkout_runs_it(tmp_path):
    """``--part update``: the baseline's benchmarks/update.py (a script in an older checkout,
    a module in a newer one) with the environment's update config; the figure is updates/s,
    1000 over the fastest timed update that the run wrote to its JSON."""
    from benchmarks import train_pairs

    old = tmp_path / "old"
    (old / "benchmarks").mkdir(parents=True)
    (old / "benchmarks" / "update.py").write_text(
        "import json, sys\n"
        "args = sys.argv[1:]\n"
        "assert args[args.index('--configs') + 1] == 'ctc', args\n"
        "out = args[args.index('--out') + 1]\n"
        "json.dump({'results': [{'ms_min': 250.0}]}, open(out + '.json', 'w'))\n"
    )
    cmd = train_pairs._command(str(old), "/x/update", "treasure_collection", False, "update")
    assert cmd[1] == str(old / "benchmarks" / "update.py")
    assert cmd[cmd.index("--normalizers") + 1] == "softmax" and "--no-explain" in cmd
    assert train_pairs.run_once(str(old), "treasure_collection", False, "update") == {"figure": 4.0}
    # a checkout whose benchmarks are a package runs them as modules
    new = train_pairs._command(str(ROOT), "/x/update", "rover_tower", False, "update")
    assert new[1:3] == ["-m", "benchmarks.update"]
    assert new[new.index("--configs") + 1] == "rover_tower"
    loop = train_pairs._command(str(ROOT), "/x/train", "rover_tower", True)
    assert loop[1:3] == ["-m", "benchmarks.train"] and "--quick" in loop


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_train_pairs_concurrent_runs_both_sides_at_once_one_per_cpu(tmp_path):
    """``--concurrent``: the pair's two runs are alive at the same time (each waits for the
    other's mark, which a sequential pair would never give), each pinned to its own CPU, the
    side named first on CPU 0; the figure and the collect/update split come from each JSON."""
    from benchmarks import train_pairs

    checkouts = {}
    for side in ("before", "after"):
        root = tmp_path / side
        (root / "benchmarks").mkdir(parents=True)
        other = "after" if side == "before" else "before"
        (root / "benchmarks" / "train.py").write_text(
            "import json, os, sys, time\n"
            f"open({str(tmp_path / side)!r} + '.mark', 'w').close()\n"
            "deadline = time.time() + 30\n"
            f"while not os.path.exists({str(tmp_path / other)!r} + '.mark'):\n"
            "    assert time.time() < deadline, 'the other side never started'\n"
            "    time.sleep(0.01)\n"
            "(cpu,) = os.sched_getaffinity(0)\n"
            "out = sys.argv[sys.argv.index('--out') + 1]\n"
            "row = {'frames_per_s': 10.0 + cpu, 'collect_share': 0.1, 'ms_per_update': 5.0}\n"
            "json.dump({'results': [row]}, open(out + '.json', 'w'))\n"
        )
        checkouts[side] = str(root)
    runs = train_pairs.run_together(checkouts, ("after", "before"), "rover_tower", True, "loop")
    assert runs["after"] == {"figure": 10.0, "collect_share": 0.1, "ms_per_update": 5.0}
    assert runs["before"]["figure"] == 11.0


def test_matmul_flops_count_each_matmul_op_of_the_profile():
    from benchmarks.update import matmul_flops

    assert matmul_flops("aten::mm", [[8192, 128], [128, 128]]) == 2 * 8192 * 128 * 128
    assert matmul_flops("aten::bmm", [[4096, 8, 32], [4096, 32, 8]]) == 2 * 4096 * 8 * 32 * 8
    # the bias / accumulator comes first in addmm and baddbmm
    assert matmul_flops("aten::addmm", [[5], [64, 7], [7, 5], [], []]) == 2 * 64 * 7 * 5
    assert (
        matmul_flops("aten::baddbmm", [[4, 1, 5], [4, 9, 3], [4, 3, 5], [], []])
        == 2 * 4 * 9 * 3 * 5
    )
    assert matmul_flops("aten::copy_", [[8, 3], [8, 3], []]) is None


def test_the_update_profile_by_shape_lists_the_small_products():
    from benchmarks.update import profile
    from torchrl_sparse_attn.fused import products

    # the attention's logits: bmm in the heads layout today, the agent-major products on cpp
    fused = "cpp" if products.available() else "off"
    text = profile("rover_tower", "softmax", 1, 32, by_shape=True, fused=fused)
    assert "aten::mm" in text or "aten::addmm" in text
    assert "GFLOP/s" in text and "matmul rate here" in text
    assert ("[[128, 8, 8], [128, 8, 32]]" in text) == (fused == "off")

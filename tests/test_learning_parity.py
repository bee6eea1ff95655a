"""benchmarks.learning_parity: the runs it starts or resumes and the verdict it reads from them."""

from __future__ import annotations

import json

import pytest

from benchmarks import learning_parity as lp


def _finished_run(path, greedy, machine="AMD EPYC (test)"):
    path.mkdir(parents=True)
    rows = [
        "episodes,updates,wall_time,eval_greedy_return,eval_sampled_return",
        "900,800,100.0,1.0,0.5",
        f"1800,1760,250.0,{greedy},{greedy / 2}",
    ]
    (path / "metrics.csv").write_text("\n".join(rows) + "\n")
    (path / "final_model.pt").write_bytes(b"weights")
    (path / "machine.txt").write_text(f"{machine}\n{machine}\n")


def test_each_arm_starts_with_its_overrides_and_resumes_from_a_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setattr(lp, "RUNS", tmp_path)
    cmd = lp.run_command("python", "fused", "cpp", 2)
    assert cmd[:4] == ["python", "train.py", "experiment=quick", "seed=2"]
    assert "attn.fused=cpp" in cmd and "attn.gamma=0.1" in cmd and "num_threads=1" in cmd
    assert cmd[-1] == f"hydra.run.dir={tmp_path / 'fused' / 'cpp' / 'seed2'}"
    assert "attn.fused=off" in lp.run_command("python", "fused", "off", 2)
    (tmp_path / "fused" / "cpp" / "seed2" / "checkpoints").mkdir(parents=True)
    assert lp.run_command("python", "fused", "cpp", 2) == [
        "python",
        "train.py",
        f"resume={tmp_path / 'fused' / 'cpp' / 'seed2'}",
    ]


@pytest.mark.parametrize("new,met", [((7.0, 9.0, 8.0), True), ((2.0, 3.0, 1.0), False)])
def test_the_verdict_is_the_gap_of_means_against_the_baselines_spread(tmp_path, new, met):
    base = (6.0, 10.0, 8.0)  # mean 8, std 2
    for arm, finals in (("off", base), ("cpp", new)):
        for seed, greedy in enumerate(finals):
            _finished_run(tmp_path / "fused" / arm / f"seed{seed}", greedy)
    out = tmp_path / "result"
    assert lp.analyse("fused", runs=tmp_path, out=out) == 0
    saved = json.loads(out.with_suffix(".json").read_text())
    assert saved["met"] is met and saved["mean"]["off"] == pytest.approx(8.0)
    assert saved["std"]["off"] == pytest.approx(2.0)
    text = out.with_suffix(".md").read_text()
    verdict = "met" if met else "missed"
    assert f"Goal (cpp within one off standard deviation of off): {verdict}" in text
    assert "Machine: AMD EPYC (test)." in text and "| cpp | 2 | 1800 | 1760 |" in text


def test_an_unfinished_run_is_named_and_nothing_is_written(tmp_path, capsys):
    _finished_run(tmp_path / "fused" / "off" / "seed0", 5.0)
    out = tmp_path / "result"
    assert lp.analyse("fused", runs=tmp_path, out=out) == 1
    assert "fused/off/seed1 is not finished" in capsys.readouterr().out
    assert not out.with_suffix(".md").exists()

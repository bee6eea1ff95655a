"""What ``python -m benchmarks.export`` commits of a sweep's runs: text for a run short of its
budget, the binaries (final model, one compact attention snapshot) once it has reached it; the
analysis and the figures read the compact evidence as they read a run directory."""

from __future__ import annotations

import json
import os
import shutil

import pytest
import torch
from train_cli import run_train

from benchmarks import export
from benchmarks.run_analysis import analyse
from torchrl_sparse_attn.analysis import load_attention_snapshots, snapshot_record

# under pytest-xdist: one worker for the module (its runs are trained once)
pytestmark = pytest.mark.xdist_group("evidence")

NAME = "rover_tower/sparsemax-g0.1/seed0"


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """A sweep directory holding one finished smoke run whose snapshots hold 48 samples (one
    for the module: the tests export it again and again, as a sweep's jobs do)."""
    root = tmp_path_factory.mktemp("sweep")
    proc = run_train(
        [
            "env=rover_tower",
            "env.backend=vectorized",
            "arm=sparsemax-g0.1",
            "seed=0",
            "experiment=smoke",
            "experiment.attention_every_episodes=8",
            "experiment.attention_samples=48",
            "progress=false",
            f"hydra.run.dir={root / NAME}",
        ]
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return root


def _files(path):
    return {
        os.path.relpath(os.path.join(d, f), path): os.path.getsize(os.path.join(d, f))
        for d, _, fs in os.walk(path)
        for f in fs
    }


def test_partial_exports_are_text_and_finished_ones_add_one_compact_snapshot(sweep, tmp_path):
    run, out = sweep / NAME, str(tmp_path / "evidence" / NAME)
    model = run / "final_model.pt"
    os.rename(model, str(model) + ".away")  # the run as it was before its end: resumable
    try:
        assert export.export_run(str(run), out, NAME) == out
    finally:
        os.rename(str(model) + ".away", model)
    files = set(_files(out))
    assert files == {"config.yaml", "metrics.csv", "attention_stats.json", "evidence.json"}
    evidence = json.load(open(os.path.join(out, "evidence.json")))
    assert evidence["state"] == "partial" and evidence["compact_snapshot"] is None
    assert evidence["run"] == NAME and len(evidence["commits"]) == 1
    assert set(evidence["bytes"]) == files - {"evidence.json"}
    # the run finishes: its binaries, once
    out = export.export_run(str(run), out, NAME)
    (snap_name,) = os.listdir(os.path.join(out, "attention"))
    evidence = json.load(open(os.path.join(out, "evidence.json")))
    assert evidence["state"] == "finished" and evidence["planned_episodes"] == 16
    assert evidence["compact_snapshot"] == {"samples": 32, "of": 48}
    assert evidence["bytes"]["final_model.pt"] == os.path.getsize(model)
    full_path = os.path.join(run, "attention", snap_name)
    compact_path = os.path.join(out, "attention", snap_name)
    assert os.path.getsize(compact_path) < 0.8 * os.path.getsize(full_path)
    full = torch.load(full_path, weights_only=True)
    compact = torch.load(compact_path, weights_only=True)
    index = compact["_meta"]["samples"]
    assert len(index) == 32 == len(set(index)) and compact["_meta"]["samples_total"] == 48
    for g in ("rover", "tower"):
        # weights exactly as saved, in float32 (float16 would flush small ones to 0)
        assert compact[g].dtype == torch.float32
        assert torch.equal(compact[g], full[g][index].float())
        assert compact["_observation"][g].dtype == torch.float16
        assert torch.equal(compact["_observation"][g], full["_observation"][g][index].half())
    # every snapshot's statistics come from the full snapshots, not the compact copy
    from benchmarks.run_analysis.runs import read_config
    from envs.ground_truth import run_ground_truth

    records = json.load(open(os.path.join(out, "attention_stats.json")))
    snaps = load_attention_snapshots(str(run))
    cfg_env = read_config(str(run))["env"]
    expected = snapshot_record(
        snaps[-1], run_ground_truth(cfg_env, snaps[-1]["observation"], snaps[-1]["groups"])
    )
    assert records[-1]["groups"]["rover"]["zero_fraction"] == pytest.approx(
        expected["groups"]["rover"]["zero_fraction"]
    )
    assert records[-1]["agent0_weights"]["n"] == expected["agent0_weights"]["n"]
    # a second export of the finished run keeps the committed snapshot as it is
    before = open(compact_path, "rb").read()
    out = export.export_run(str(run), out, NAME)
    assert open(compact_path, "rb").read() == before
    assert json.load(open(os.path.join(out, "evidence.json")))["compact_snapshot"].startswith(
        "kept"
    )


def test_a_final_model_short_of_the_runs_budget_is_partial(sweep, tmp_path):
    """Finished means the final model reached the budget of the run's own config (a budget
    extended by resume=auto and not trained yet is not)."""
    copy = tmp_path / "copy" / NAME
    shutil.copytree(sweep / NAME, copy)
    config = copy / "config.yaml"
    config.write_text(config.read_text().replace("episodes: 16", "episodes: 32", 1))
    out = export.export_run(str(copy), str(tmp_path / "evidence"), NAME)
    evidence = json.load(open(os.path.join(out, "evidence.json")))
    assert evidence["state"] == "partial" and evidence["planned_episodes"] == 32
    assert "final_model.pt" not in os.listdir(out)


def test_the_analysis_reads_compact_evidence(sweep, tmp_path):
    out = export.export_run(str(sweep / NAME), str(tmp_path / "evidence" / NAME), NAME)
    table, figures = analyse([os.path.dirname(os.path.dirname(out))], str(tmp_path / "an"))
    names = {os.path.basename(f) for f in figures}
    assert "fig4_heatmaps_rover_tower.png" in names
    (row,) = json.load(open(tmp_path / "an" / "results.json"))
    assert 0.0 <= row["mass_on_ground_truth"] <= 1.0 and row["seeds"] == 1
    snap = load_attention_snapshots(out)[-1]
    assert snap["attention"]["rover"].shape[0] == 32


def test_an_untracked_full_snapshot_is_compacted_a_committed_one_kept(sweep, tmp_path):
    import subprocess

    repo = tmp_path / "repo"
    repo.mkdir()
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(repo)]
    subprocess.run([*git, "init", "-q"], check=True)
    run, dst = str(sweep / NAME), str(repo / NAME)
    out = export.export_run(run, dst, NAME)
    (name,) = os.listdir(os.path.join(out, "attention"))
    snap = os.path.join(out, "attention", name)
    full = os.path.join(run, "attention", name)
    # an export by older code (the full snapshot), not committed yet: compacted again
    shutil.copy2(full, snap)
    export.export_run(run, dst, NAME)
    assert torch.load(snap, weights_only=True)["rover"].shape[0] == 32
    # the same, committed: kept as it is
    shutil.copy2(full, snap)
    subprocess.run([*git, "add", "."], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "evidence"], check=True)
    export.export_run(run, dst, NAME)
    assert torch.load(snap, weights_only=True)["rover"].shape[0] == 48


def test_the_command_exports_a_sweep_directory_and_reads_it_only(sweep, tmp_path, capsys):
    root = tmp_path / "sweep"
    shutil.copytree(sweep, root)
    # a run the sweep started that has logged nothing yet, and a folder that holds no run
    for folder in ("seed1", "seed1.lost-1"):
        (root / "rover_tower" / "softmax" / folder).mkdir(parents=True)
        (root / "rover_tower" / "softmax" / folder / "config.yaml").write_text("seed: 1\n")
    assert [n for n, _ in export.sweep_runs(str(root))] == ["rover_tower/softmax/seed1", NAME]
    before = _files(root)
    out = tmp_path / "evidence"
    assert export.main([str(root), "--out", str(out)]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "rover_tower/softmax/seed1: nothing logged yet, not exported",
        f"{NAME}: finished -> {out / NAME}",
    ]
    assert _files(root) == before  # nothing written into the sweep
    assert json.load(open(out / NAME / "evidence.json"))["state"] == "finished"
    # --only names run prefixes; one that names none is one line
    assert export.main([str(root), "--out", str(out), "--only", "rover_tower/sp"]) == 0
    assert capsys.readouterr().out.splitlines() == [f"{NAME}: finished -> {out / NAME}"]
    assert export.main([str(root), "--only", "treasure"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"error: --only treasure matches no run; the runs: rover_tower/softmax/seed1 {NAME}"
    ]
    assert export.main([str(tmp_path / "absent")]) == 2
    assert "is not a directory" in capsys.readouterr().err
    assert export.main([str(out / "rover_tower")]) == 2
    assert "holds no run: expected <env>/<arm>/seed<k>" in capsys.readouterr().err
    # the replay chunks of a finished run go only when asked
    assert (root / NAME / "buffer").is_dir()
    assert export.main([str(root), "--out", str(out), "--drop-replay"]) == 0
    assert not (root / NAME / "buffer").exists()

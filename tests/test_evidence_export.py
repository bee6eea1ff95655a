"""What ``benchmarks.run_queue export`` commits of a run: text for a partial run, the binaries
(final model, one compact attention snapshot) once it has finished; the analysis and the
figures read the compact evidence as they read a run directory."""

from __future__ import annotations

import json
import os

import pytest
import torch
from train_cli import run_train

from benchmarks import run_queue
from benchmarks.run_analysis import analyse
from torchrl_sparse_attn.analysis import load_attention_snapshots, snapshot_record


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A finished smoke run of the queue's, whose snapshots hold 48 samples (one for the
    module: the tests export it again and again, as the queue does)."""
    tmp_path = tmp_path_factory.mktemp("queue")
    patch = pytest.MonkeyPatch()
    patch.setattr(run_queue, "RUNS_ROOT", str(tmp_path / "runs"))
    patch.setattr(run_queue, "EVIDENCE_ROOT", str(tmp_path / "evidence"))
    run = run_queue.PlannedRun("rover_tower", "sparsemax-g0.1", 0, 16, 8)
    args = [a for a in run_queue.command(run)[2:] if not a.startswith("experiment.")]
    proc = run_train(
        [
            *args,
            "experiment=smoke",
            "experiment.attention_every_episodes=8",
            "experiment.attention_samples=48",
            "progress=false",
        ]
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    yield run
    patch.undo()


def test_partial_exports_are_text_and_finished_ones_add_one_compact_snapshot(trained):
    run = trained
    model = os.path.join(run.run_dir, "final_model.pt")
    os.rename(model, model + ".away")  # the run as it was before its end: resumable
    out = run_queue.export_run(run)
    files = {os.path.relpath(os.path.join(d, f), out) for d, _, fs in os.walk(out) for f in fs}
    assert files == {"config.yaml", "metrics.csv", "attention_stats.json", "evidence.json"}
    evidence = json.load(open(os.path.join(out, "evidence.json")))
    assert evidence["state"] == "partial" and evidence["compact_snapshot"] is None
    assert set(evidence["bytes"]) == files - {"evidence.json"}
    # the run finishes: its binaries, once
    os.rename(model + ".away", model)
    out = run_queue.export_run(run)
    (snap_name,) = os.listdir(os.path.join(out, "attention"))
    evidence = json.load(open(os.path.join(out, "evidence.json")))
    assert evidence["state"] == "finished"
    assert evidence["compact_snapshot"] == {"samples": 32, "of": 48}
    assert evidence["bytes"]["final_model.pt"] == os.path.getsize(model)
    full_path = os.path.join(run.run_dir, "attention", snap_name)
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
    snaps = load_attention_snapshots(run.run_dir)
    cfg_env = read_config(run.run_dir)["env"]
    expected = snapshot_record(
        snaps[-1], run_ground_truth(cfg_env, snaps[-1]["observation"], snaps[-1]["groups"])
    )
    assert records[-1]["groups"]["rover"]["zero_fraction"] == pytest.approx(
        expected["groups"]["rover"]["zero_fraction"]
    )
    assert records[-1]["agent0_weights"]["n"] == expected["agent0_weights"]["n"]
    # a second export of the finished run keeps the committed snapshot as it is
    before = open(compact_path, "rb").read()
    out = run_queue.export_run(run)
    assert open(compact_path, "rb").read() == before
    assert json.load(open(os.path.join(out, "evidence.json")))["compact_snapshot"].startswith(
        "kept"
    )


def test_the_analysis_reads_compact_evidence(trained, tmp_path):
    out = run_queue.export_run(trained)
    table, figures = analyse([os.path.dirname(os.path.dirname(out))], str(tmp_path / "an"))
    names = {os.path.basename(f) for f in figures}
    assert "fig4_heatmaps_rover_tower.png" in names
    (row,) = json.load(open(tmp_path / "an" / "results.json"))
    assert 0.0 <= row["mass_on_ground_truth"] <= 1.0 and row["seeds"] == 1
    snap = load_attention_snapshots(out)[-1]
    assert snap["attention"]["rover"].shape[0] == 32


def test_an_untracked_full_snapshot_is_compacted_a_committed_one_kept(trained, tmp_path):
    import shutil
    import subprocess

    repo = tmp_path / "repo"
    repo.mkdir()
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(repo)]
    subprocess.run([*git, "init", "-q"], check=True)
    patch = pytest.MonkeyPatch()
    patch.setattr(run_queue, "EVIDENCE_ROOT", str(repo))
    try:
        out = run_queue.export_run(trained)
        (name,) = os.listdir(os.path.join(out, "attention"))
        snap = os.path.join(out, "attention", name)
        full = os.path.join(trained.run_dir, "attention", name)
        # an export by older code (the full snapshot), not committed yet: compacted again
        shutil.copy2(full, snap)
        run_queue.export_run(trained)
        assert torch.load(snap, weights_only=True)["rover"].shape[0] == 32
        # the same, committed: kept as it is
        shutil.copy2(full, snap)
        subprocess.run([*git, "add", "."], check=True)
        subprocess.run([*git, "commit", "-q", "-m", "evidence"], check=True)
        run_queue.export_run(trained)
        assert torch.load(snap, weights_only=True)["rover"].shape[0] == 48
    finally:
        patch.undo()

"""The reproduction's run queue: run states from the directories alone, resume-or-start
commands, and the evidence export (what git keeps of a run)."""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import pytest
import torch
from train_cli import run_train

from benchmarks import run_queue

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture()
def queue(tmp_path, monkeypatch):
    monkeypatch.setattr(run_queue, "RUNS_ROOT", str(tmp_path / "runs"))
    monkeypatch.setattr(run_queue, "EVIDENCE_ROOT", str(tmp_path / "evidence"))
    return run_queue


def _smoke_run(queue, run):
    """``run`` trained with experiment=smoke sizes, by the queue's own command."""
    args = [a for a in queue.command(run)[2:] if not a.startswith("experiment.")]
    proc = run_train(
        [*args, "experiment=smoke", "experiment.attention_every_episodes=4", "progress=false"]
    )
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_plans_are_well_formed(queue):
    for name, make in queue.PLANS.items():
        plan = make()
        names = [r.name for r in plan]
        assert len(names) == len(set(names)), f"{name}: a run is planned twice"
        for r in plan:
            assert r.arm in queue.ARMS and r.episodes > 0 and r.eval_every > 0
    # every planned run's overrides compose and validate (one per distinct setting)
    from hydra import compose, initialize_config_dir

    from torchrl_sparse_attn.training.config import register_configs, validate_config

    register_configs()
    settings = {
        tuple(a for a in r.train_args() if not a.startswith(("hydra.", "seed=")))
        for make in queue.PLANS.values()
        for r in make()
    }
    with initialize_config_dir(os.path.join(ROOT, "conf"), version_base="1.3"):
        for args in sorted(settings):
            validate_config(compose("config", overrides=list(args)))
    repro = queue.reproduction_plan()
    rt = [r for r in repro if r.env == "rover_tower"]
    assert len(rt) == 12 and {r.arm for r in rt} == {"softmax"} | {
        f"sparsemax-g{g}" for g in ("1", "0.1", "0.01")
    }
    assert all(r.episodes % 12 == 0 and r.episodes >= 10_000 for r in rt)
    # issue #24: five seeds a curve on CTC and Grouped CTC, the same budgets as seeds 0-1
    for env, arms, episodes in (
        ("treasure_collection", {"softmax", "sparsemax-g0.1"}, 1_008),
        ("grouped_treasure_collection", {"softmax", "sparsemax-g1", "sparsemax-g0.1"}, 2_004),
    ):
        runs = [r for r in repro if r.env == env]
        assert {(r.arm, r.seed) for r in runs} == {(a, s) for a in arms for s in range(5)}
        assert {r.episodes for r in runs} == {episodes}
    long = [r for r in repro if r.env == "grouped_treasure_collection_6000"]
    assert {(r.arm, r.seed, r.episodes) for r in long} == {
        ("softmax", 0, 6_000),
        ("sparsemax-g0.1", 0, 6_000),
    }
    assert "env=grouped_treasure_collection" in long[0].train_args()


def test_sweep_plan_is_the_papers_comparison_and_rejects_bad_gammas(queue, tmp_path):
    plan = queue.sweep_plan(
        ["rover_tower", "treasure_collection"],
        [24, 12],
        [0, 1],
        [1.0, 0.05],
        str(tmp_path),
        extra=["env.backend=vectorized"],
    )
    assert [r.name for r in plan[:3]] == [
        "rover_tower/softmax/seed0",
        "rover_tower/softmax/seed1",
        "rover_tower/sparsemax-g1/seed0",
    ]
    assert len(plan) == 2 * 3 * 2 and {r.episodes for r in plan if r.env != "rover_tower"} == {12}
    run = plan[-1]
    assert run.run_dir == str(tmp_path / "treasure_collection" / "sparsemax-g0.05" / "seed1")
    # runs outside the queue's root are theirs alone: no committed evidence makes them finished
    committed = os.path.join(queue.EVIDENCE_ROOT, "treasure_collection", "sparsemax-g0.05", "seed1")
    os.makedirs(committed)
    open(os.path.join(committed, "final_model.pt"), "wb").close()
    assert run.evidence_dir is None and queue.run_state(run) == "new"
    assert queue.run_state(dataclasses.replace(run, root=None)) == "finished"
    args = run.train_args()
    assert args[:3] == ["env=treasure_collection", "attn=sparsemax", "attn.gamma=0.05"]
    assert "env.backend=vectorized" in args
    # the preset's evaluation schedule stays unless the extra overrides change it
    assert not any(a.startswith("experiment.eval_every_episodes") for a in args)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="finite γ > 0"):
            queue.sweep_plan(["rover_tower"], [24], [0], [bad], str(tmp_path))
    with pytest.raises(ValueError, match="sparsemax-learned"):
        queue.arm_overrides("sparsemax-gfast")


def test_states_commands_and_export(queue):
    run = queue.PlannedRun("rover_tower", "sparsemax-g0.1", 0, 16, 8)
    assert queue.run_state(run) == "new"
    assert queue.command(run)[2:][-1] == f"hydra.run.dir={run.run_dir}"
    _smoke_run(queue, run)
    assert queue.run_state(run) == "finished"
    # without its final model the run is resumable from its checkpoint, by resume=<dir>
    os.rename(os.path.join(run.run_dir, "final_model.pt"), os.path.join(run.run_dir, "x"))
    assert queue.run_state(run) == "resumable"
    assert queue.command(run)[2:] == [f"resume={run.run_dir}"]
    os.rename(os.path.join(run.run_dir, "x"), os.path.join(run.run_dir, "final_model.pt"))

    out = queue.export_run(run)
    names = sorted(os.listdir(out))
    assert names == sorted(
        [
            "config.yaml",
            "metrics.csv",
            "final_model.pt",
            "attention",
            "attention_stats.json",
            "evidence.json",
        ]
    )
    assert len(os.listdir(os.path.join(out, "attention"))) == 1  # the last snapshot only
    evidence = json.load(open(os.path.join(out, "evidence.json")))
    assert evidence["state"] == "finished" and evidence["last_logged_episode"] == 16
    records = json.load(open(os.path.join(out, "attention_stats.json")))
    from torchrl_sparse_attn.analysis import load_attention_snapshots

    snaps = load_attention_snapshots(run.run_dir)
    assert [r["episodes"] for r in records] == [s["episodes"] for s in snaps]
    # the exported statistics are those of the snapshots: exact zeros counted by hand
    w = snaps[-1]["attention"]["rover"][:, 0]  # agent 0 of the first group: [S, H, N]
    others = w[..., 1:]
    hist = records[-1]["agent0_weights"]
    assert hist["n"] == others.numel() and hist["zeros"] == int((others == 0).sum())
    assert hist["zeros"] + sum(hist["bins"]) == hist["n"]
    assert 0.0 <= records[-1]["groups"]["rover"]["mass_on_relevant"][0] <= 1.0
    # a run directory gone with its machine: the committed evidence says it finished
    import shutil

    shutil.rmtree(run.run_dir)
    assert queue.run_state(run) == "finished"
    torch.load(os.path.join(out, "final_model.pt"), weights_only=True)


def test_a_run_training_under_an_earlier_queue_takes_a_worker_until_it_ends(queue, monkeypatch):
    """A restarted queue counts the runs an earlier queue still trains against ``workers``: it
    never puts more torch processes on the cores, and exports such a run once it ends."""
    import subprocess
    import time

    elsewhere = queue.PlannedRun("rover_tower", "softmax", 0, 16, 8)
    mine = queue.PlannedRun("rover_tower", "softmax", 1, 16, 8)
    os.makedirs(elsewhere.run_dir)
    os.makedirs(os.path.join(elsewhere.run_dir, "checkpoints", "checkpoint-000000000004"))
    # the earlier queue's training process: finishes its run after a moment
    finish = os.path.join(elsewhere.run_dir, "final_model.pt")
    other = subprocess.Popen(
        [sys.executable, "-c", f"import time; time.sleep(3); open({finish!r}, 'wb').close()"]
    )
    with open(os.path.join(elsewhere.run_dir, queue.LOCK), "w") as f:
        f.write(str(other.pid))
    assert queue.running_elsewhere(elsewhere)

    started, exported = {}, []
    real_popen = subprocess.Popen

    def fake_command(run):
        out = os.path.join(run.run_dir, "final_model.pt")
        return [sys.executable, "-c", f"open({out!r}, 'wb').close()"]

    def fake_popen(cmd, **kwargs):
        started[cmd[-1]] = (time.time(), other.poll())
        return real_popen(cmd, **kwargs)

    monkeypatch.setattr(queue, "command", fake_command)
    monkeypatch.setattr(queue.subprocess, "Popen", fake_popen)
    monkeypatch.setattr(queue, "export_run", lambda run: exported.append(run.name))
    monkeypatch.setattr(queue, "POLL_S", 0.1)
    assert queue.run_queue([elsewhere, mine], workers=1) == 0
    # with one worker, this queue's run started only after the other queue's run had ended
    assert len(started) == 1 and next(iter(started.values()))[1] == 0
    assert exported == [elsewhere.name, mine.name]
    assert queue.run_state(mine) == "finished"
    # with two workers the free slot is used at once, beside the other queue's run
    os.remove(os.path.join(mine.run_dir, "final_model.pt"))
    os.remove(finish)
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(3)"])
    with open(os.path.join(elsewhere.run_dir, queue.LOCK), "w") as f:
        f.write(str(other.pid))
    started.clear()
    exported.clear()
    # the other queue's run stops before its end: this queue resumes it afterwards
    assert queue.run_queue([elsewhere, mine], workers=2) == 0
    first, second = sorted(started.values())
    assert first[1] is None and second[1] == 0  # mine beside it; then the stopped one, resumed
    assert exported == [mine.name, elsewhere.name]

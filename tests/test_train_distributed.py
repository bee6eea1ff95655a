"""train.py's collection across processes, end to end: ``env.workers`` (the worlds in worker
processes, the policies here: the serial run's transitions, log and networks) and
``collector.backend=ray`` (Ray workers that draw the actions themselves)."""

from __future__ import annotations

import csv
import importlib.util
import os

import pytest
import torch
from train_cli import run_train, run_train_fresh

# under pytest-xdist: one worker for these (the serial run is trained once); the Ray tests are
# `solo` (run alone after the others: a Ray cluster's workers must not starve)
pytestmark = pytest.mark.xdist_group("distributed")
SPREAD = ["env=simple_spread", "experiment=smoke", "progress=false", "seed=2"]
TIMING = {"wall_time", "frames_per_s", "collect_share"}


def _rows(run) -> list[dict]:
    with open(os.path.join(run, "metrics.csv"), newline="") as f:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(f)]


def _params(run) -> dict:
    saved = torch.load(os.path.join(run, "final_model.pt"), weights_only=True)
    return {f"{part}.{k}": v for part in ("actor", "critic") for k, v in saved[part].items()}


def _train(*args, fresh=False):
    proc = (run_train_fresh if fresh else run_train)([*SPREAD, *args])
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory):
    """The serial smoke run the runs across processes are compared with (trained once)."""
    run = tmp_path_factory.mktemp("serial") / "run"
    _train(f"hydra.run.dir={run}")
    return run


def _same_runs(a, b):
    assert _rows(a) == _rows(b)
    pa, pb = _params(a), _params(b)
    assert pa.keys() == pb.keys()
    for key in pa:
        assert torch.equal(pa[key], pb[key]), key


def test_two_worker_processes_train_the_serial_run(tmp_path, serial_run):
    workers = tmp_path / "workers"
    _train("env.workers=2", "env.mp_start_method=fork", f"hydra.run.dir={workers}")
    _same_runs(serial_run, workers)


def test_a_checkpoint_of_worker_processes_resumes_serially_as_the_serial_run(tmp_path):
    """The worlds' random streams cross the processes: a run with 2 workers extended without
    them continues as a serial run extended serially."""
    serial, workers = tmp_path / "serial", tmp_path / "workers"
    _train("experiment.episodes=8", f"hydra.run.dir={serial}")
    _train(
        "experiment.episodes=8",
        "env.workers=2",
        "env.mp_start_method=fork",
        f"hydra.run.dir={workers}",
    )
    for run, extra in ((serial, []), (workers, ["env.workers=1", "env.mp_start_method=null"])):
        proc = run_train([f"resume={run}", "experiment.episodes=16", *extra], cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-3000:]
    _same_runs(serial, workers)
    assert _rows(serial)[-1]["episodes"] == "16"


@pytest.mark.solo
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")
def test_ray_workers_collect_a_run_from_the_config(tmp_path):
    """collector.backend=ray: two Ray workers step two worlds each and draw the actions; the
    run keeps MAAC's schedule (every transition stored, the same updates at every log row as
    :class:`MAACSchedule` counts them for that many episodes)."""
    from omegaconf import OmegaConf

    from torchrl_sparse_attn.training.schedule import MAACSchedule

    ray = tmp_path / "ray"
    # Ray starts its own processes: from a fresh interpreter, as a user's run does (the solo
    # pass has no serial run to compare with: the schedule's arithmetic is the reference)
    proc = _train(
        "collector.backend=ray", "collector.workers=2", f"hydra.run.dir={ray}", fresh=True
    )
    assert "done: 16 episodes, 160 frames, 28 updates" in proc.stdout
    assert "before weight synchronization" not in proc.stderr
    cfg = OmegaConf.load(ray / "config.yaml")
    rows = _rows(ray)
    assert [int(r["episodes"]) for r in rows] == [4, 8, 12, 16]
    for row in rows:
        counts = MAACSchedule(
            int(row["episodes"]),
            cfg.env.episode_length,
            cfg.env.num_envs,
            cfg.algo.steps_per_update,
            cfg.algo.num_updates,
            cfg.algo.batch_size,
        ).counts()
        assert (int(row["frames"]), int(row["updates"])) == (
            counts["transitions"],
            counts["updates"],
        ), row


# `solo`: beside two training runs and the other pytest worker, its two Ray jobs (each a fresh
# interpreter in a Ray worker) took past the 300 s limit (measured this session)
@pytest.mark.solo
@pytest.mark.skipif(
    importlib.util.find_spec("hydra_plugins.hydra_ray_launcher") is None,
    reason="hydra-ray-launcher is not installed (the ray-launcher extra)",
)
def test_the_ray_launcher_runs_a_two_job_sweep(tmp_path):
    sweep = tmp_path / "sweep"
    proc = run_train_fresh(
        [
            "-m",
            "env=rover_tower",
            "arm=softmax,sparsemax-g0.1",
            "seed=0",
            "experiment=smoke",
            "progress=false",
            "hydra/launcher=ray",
            "+hydra.launcher.ray.init.num_cpus=1",
            "+hydra.launcher.ray.init.include_dashboard=false",
            f"hydra.sweep.dir={sweep}",
        ]
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for arm in ("softmax", "sparsemax-g0.1"):
        assert (sweep / "rover_tower" / arm / "seed0" / "final_model.pt").is_file(), arm

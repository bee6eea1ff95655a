"""The plans as sweep configs (``conf/sweep/``, ``conf/task/``) and the grids sweeper.

Each sweep's jobs, expanded as its sweeper expands them and composed as Hydra composes a job,
are the runs of the run queue's plan they replace (``benchmarks/run_queue.py`` before issue
#26, transcribed below): the same directories, and configs equal to those the queue's
``train.py`` overrides composed, but for the labels ``arm`` and ``task`` and ``resume=auto``.
"""

from __future__ import annotations

import glob
import json
import os

import pytest
from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException
from omegaconf import OmegaConf
from train_cli import run_train

import train
from hydra_plugins.maac_grids_sweeper.grids_sweeper import grid_jobs, grids_of
from torchrl_sparse_attn.training.config import leaf_values

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# ----------------------------------------------------------------- the run queue's plans
#: the queue's arms, as its ARMS spelled them: train.py's attn overrides
QUEUE_ARMS = {
    "softmax": ["attn=softmax"],
    "sparsemax-g1": ["attn=sparsemax", "attn.gamma=1"],
    "sparsemax-g0.1": ["attn=sparsemax", "attn.gamma=0.1"],
    "sparsemax-g0.01": ["attn=sparsemax", "attn.gamma=0.01"],
    "sparsemax-learned": ["attn=sparsemax", "attn.gamma=1", "attn.learn_gamma=true"],
    "sparsemax-annealed": [
        "attn=sparsemax",
        "attn.gamma=1",
        "attn.gamma_schedule=exponential",
        "attn.gamma_final=0.01",
    ],
}
SOFT_01 = ["softmax", "sparsemax-g0.1"]
SHARED = ["algo.share_critic_params=true", "algo.share_policy_params=true"]
NAVIGATION = ["env=vmas", "env.scenario=navigation", "+env.kwargs.n_agents=3"]
CONTINUOUS = ["env.episode_length=50", "env.continuous_actions=true", "algo=maac_continuous"]


def _vectorized(env, *more):
    return [f"env={env}", "env.backend=vectorized", *more]


def _runs(name, env, episodes, every, arms, seeds, extra=()):
    """The queue's PlannedRun(name, arm, seed, episodes, every, extra, env).train_args()."""
    return {
        f"{name}/{arm}/seed{seed}": [
            *env,
            *QUEUE_ARMS[arm],
            f"seed={seed}",
            f"experiment.episodes={episodes}",
            f"experiment.eval_every_episodes={every}",
            "experiment.eval_episodes=48",
            f"experiment.attention_every_episodes={every}",
            "num_threads=1",
            "precision=fp32",
            "experiment.checkpoint_every_updates=1000",
            *extra,
        ]
        for arm in arms
        for seed in seeds
    }


GTC = "grouped_treasure_collection"
RT_ARMS = ["softmax", "sparsemax-g0.1", "sparsemax-g1", "sparsemax-g0.01"]
PLANS = {
    "reproduction": {
        **_runs(
            "treasure_collection", _vectorized("treasure_collection"), 1008, 100, SOFT_01, range(5)
        ),
        **_runs("rover_tower", _vectorized("rover_tower"), 10008, 500, RT_ARMS, range(3)),
        **_runs(
            GTC,
            _vectorized(GTC),
            2004,
            100,
            ["softmax", "sparsemax-g1", "sparsemax-g0.1"],
            range(5),
        ),
        **_runs(f"{GTC}_6000", _vectorized(GTC), 6000, 100, SOFT_01, [0]),
    },
    "environments": {
        **_runs("simple_spread_batch1024", ["env=simple_spread"], 1008, 252, SOFT_01, [0]),
        **_runs(
            "simple_spread",
            ["env=simple_spread", "algo.batch_size=256", "algo.steps_per_update=25"],
            1008,
            252,
            SOFT_01,
            range(3),
        ),
        **_runs(
            "vmas_navigation", [*NAVIGATION, "env.episode_length=50"], 384, 96, SOFT_01, range(3)
        ),
    },
    "continuous": {
        **_runs(
            "vmas_navigation_continuous", [*NAVIGATION, *CONTINUOUS], 384, 96, SOFT_01, range(3)
        ),
        **_runs(
            "pursuit",
            [
                "env=pettingzoo",
                "env.factory=pettingzoo.sisl.pursuit_v5:parallel_env",
                "+env.kwargs.max_cycles=25",
                "env.episode_length=25",
            ],
            480,
            120,
            ["softmax"],
            range(3),
        ),
        **_runs(
            "vmas_balance_continuous",
            ["env=vmas", "env.scenario=balance", "+env.kwargs.n_agents=3", *CONTINUOUS],
            384,
            96,
            SOFT_01,
            [0],
        ),
    },
    "beyond": {
        **_runs(
            "rover_tower_n_pairs8",
            _vectorized("rover_tower", "+env.options.n_pairs=8"),
            3000,
            300,
            [*SOFT_01, "sparsemax-learned"],
            [0, 1],
            SHARED,
        ),
        **_runs(
            "rover_tower_n_pairs16",
            _vectorized("rover_tower", "+env.options.n_pairs=16"),
            2004,
            300,
            SOFT_01,
            [0, 1],
            SHARED,
        ),
        **_runs(
            "rover_tower", _vectorized("rover_tower"), 10008, 500, ["sparsemax-learned"], range(3)
        ),
        **_runs(
            "rover_tower",
            _vectorized("rover_tower"),
            10008,
            500,
            ["sparsemax-annealed"],
            range(3),
            ["attn.gamma_anneal_episodes=5004"],
        ),
    },
}
#: what a sweep's job has that the queue's runs did not: names, and how the sweep resumes
LABELS = ("arm", "task", "resume")


def _job(overrides):
    """A job's config as Hydra's launcher composes it, and its directory in the sweep."""
    cfg = train._compose(overrides, hydra_node=True)
    HydraConfig.instance().set_config(cfg)
    return cfg, str(OmegaConf.select(cfg, "hydra.sweep.subdir"))


def _settings(cfg):
    """Every setting of a job but its labels (the hydra node left out)."""
    own = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
    return {k: v for k, v in leaf_values(own).items() if k.split(".")[0] not in LABELS}


@pytest.mark.parametrize("sweep", sorted(PLANS))
def test_each_sweep_runs_its_plan_exactly(sweep):
    jobs = train._sweep_jobs([f"+sweep={sweep}"])
    composed = dict(_job(job)[::-1] for job in jobs)
    assert len(composed) == len(jobs), "two jobs share a directory"
    assert sorted(composed) == sorted(PLANS[sweep])
    for name, cfg in composed.items():
        expected = train._compose(PLANS[sweep][name])
        assert _settings(cfg) == _settings(expected), name
        assert cfg.arm == name.split("/")[1] and cfg.task == name.split("/")[0]
        assert cfg.resume == "auto" and cfg.hydra.sweep.dir == f"runs/{sweep}"
        callback = cfg.hydra.callbacks.export_evidence
        assert callback._target_ == "benchmarks.export.ExportEvidence"
        # the job passes train.py's checks (a foreign env is probed: VMAS, PettingZoo)
        train.check_config(cfg)


def test_every_task_names_itself_and_picks_its_env():
    for path in sorted(glob.glob(os.path.join(ROOT, "conf", "task", "*.yaml"))):
        name = os.path.splitext(os.path.basename(path))[0]
        assert OmegaConf.load(path).task == name, path
        cfg, subdir = _job([f"task={name}", "arm=softmax", "seed=3"])
        assert subdir == f"{name}/softmax/seed3"


def _parse(*lines):
    return OverridesParser.create().parse_overrides(list(lines))


GRIDS = [
    {"seed": "0,1", "task": "a", "arm": "x,y"},
    {"seed": "range(3)", "task": "b", "arm": "x"},
]


def test_grids_are_a_union_of_products_narrowed_by_the_command_line():
    jobs = grid_jobs(GRIDS, _parse("+sweep=s"))
    assert [" ".join(j) for j in jobs] == [
        "seed=0 task=a arm=x +sweep=s",
        "seed=0 task=a arm=y +sweep=s",
        "seed=1 task=a arm=x +sweep=s",
        "seed=1 task=a arm=y +sweep=s",
        "seed=0 task=b arm=x +sweep=s",
        "seed=1 task=b arm=x +sweep=s",
        "seed=2 task=b arm=x +sweep=s",
    ]
    # a key a grid sets: only the values given, grids left without any dropped
    assert grid_jobs(GRIDS, _parse("task=b", "seed=1,2")) == [
        ["seed=1", "task=b", "arm=x"],
        ["seed=2", "task=b", "arm=x"],
    ]
    assert grid_jobs(GRIDS, _parse("arm=x", "seed=1")) == [
        ["seed=1", "task=a", "arm=x"],
        ["seed=1", "task=b", "arm=x"],
    ]
    # a key no grid sets: every job, a sweep of it multiplies them
    jobs = grid_jobs(GRIDS, _parse("task=b", "seed=0", "algo.tau=0.1,0.2"))
    assert jobs == [["seed=0", "task=b", "arm=x", f"algo.tau={t}"] for t in ("0.1", "0.2")]
    # jobs two grids share run once; one mapping is one grid
    assert grid_jobs([GRIDS[1], GRIDS[1]], _parse()) == grid_jobs(grids_of(GRIDS[1]), _parse())
    assert grids_of({"seed": 0, "learn": True}) == [{"seed": "0", "learn": "true"}]
    with pytest.raises(HydraException, match="'seed=7' leave no job of the sweep's 2 grids"):
        grid_jobs(GRIDS, _parse("seed=7"))
    with pytest.raises(HydraException, match=r"params\[1\]=3: expected a mapping"):
        grids_of([{"seed": "0"}, 3])
    with pytest.raises(HydraException, match="lists and ranges of values, not INTERVAL"):
        grid_jobs([{"lr": "interval(0, 1)"}], _parse())


def test_a_sweep_narrowed_to_nothing_is_one_line_and_writes_nothing(tmp_path):
    proc = run_train(["-m", "+sweep=continuous", "seed=7", f"hydra.sweep.dir={tmp_path / 's'}"])
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "error: the overrides '+sweep=continuous seed=7' leave no job of the sweep's 3 grids: "
        "give values that a grid sweeps"
    ]
    assert not (tmp_path / "s").exists()


#: one job of the reproduction at smoke sizes (a budget of 16 episodes extends nothing: the
#: directory is the job's own, named after the overrides beyond the plan's)
SMOKE = [
    "task=rover_tower",
    "arm=sparsemax-g0.1",
    "seed=0",
    "experiment=smoke",
    "experiment.episodes=16",
    "experiment.eval_every_episodes=8",
    "experiment.eval_episodes=2",
    "experiment.attention_every_episodes=8",
    "progress=false",
]


def test_a_sweep_job_exports_its_evidence_when_it_ends_and_again_when_skipped(tmp_path):
    sweep, evidence = tmp_path / "sweep", tmp_path / "evidence"
    args = [
        "-m",
        "+sweep=reproduction",
        *SMOKE,
        f"hydra.sweep.dir={sweep}",
        f"hydra.callbacks.export_evidence.out={evidence}",
    ]
    proc = run_train(args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    suffix = (
        "seed0,experiment.attention_every_episodes=8,experiment.eval_episodes=2,"
        "experiment.eval_every_episodes=8"
    )
    name = f"rover_tower/sparsemax-g0.1/{suffix}"
    run, out = sweep / name, evidence / name
    assert (run / "final_model.pt").exists()
    assert f"{name}: evidence exported to {out}" in proc.stdout
    record = json.loads((out / "evidence.json").read_text())
    assert record["run"] == name and record["state"] == "finished"
    assert record["last_logged_episode"] == 16 and len(record["commits"]) == 1
    assert sorted(os.listdir(out)) == [
        "attention",
        "attention_stats.json",
        "config.yaml",
        "evidence.json",
        "final_model.pt",
        "metrics.csv",
    ]
    model = (out / "final_model.pt").read_bytes()
    proc = run_train(args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"{run}: finished (16 episodes), skipped" in proc.stdout
    assert f"{name}: evidence exported to {out}" in proc.stdout
    assert (out / "final_model.pt").read_bytes() == model

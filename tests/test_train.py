"""End-to-end tests of train.py: smoke runs, multirun, compose errors, kill-and-resume, schedule."""

from __future__ import annotations

import csv
import importlib.util
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch
from hydra import compose, initialize_config_dir
from train_cli import ENV, TRAIN, run_train, run_train_fresh, start_train

from torchrl_sparse_attn.hardware import bf16_matmul_native
from torchrl_sparse_attn.training.config import register_configs
from torchrl_sparse_attn.training.trainer import MAACSchedule

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONF = os.path.join(ROOT, "conf")


def _load_train_module():
    spec = importlib.util.spec_from_file_location("train_script", TRAIN)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _compose(overrides):
    register_configs()
    with initialize_config_dir(CONF, version_base="1.3"):
        return compose("config", overrides=overrides)


def _checkpoints(run) -> list:
    """The run's published checkpoints (TorchRL rotation folders), oldest first."""
    d = run / "checkpoints"
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if p.name.startswith("checkpoint-"))


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _run_cli(args, timeout=300, cwd=None, fresh=False):
    """train.py forked from the preloaded server; ``fresh``: a new interpreter (a launcher that
    starts processes of its own, such as joblib's loky workers, needs one)."""
    if fresh:
        return run_train_fresh(args, cwd=cwd, timeout=timeout)
    return run_train(args, cwd=cwd, timeout=timeout)


def maac_reference_counts(
    n_episodes, n_threads, episode_length, batch_size, steps_per_update, num_updates
):
    """MAAC's main loop (main.py of the reference code), counting instead of learning."""
    t = 0
    buffer_len = 0
    env_steps = updates = 0
    for _ep_i in range(0, n_episodes, n_threads):
        for _et_i in range(episode_length):
            env_steps += 1
            buffer_len += n_threads
            t += n_threads
            if buffer_len >= batch_size and (t % steps_per_update) < n_threads:
                for _u_i in range(num_updates):
                    updates += 1
    return {"env_steps": env_steps, "transitions": t, "updates": updates}


@pytest.mark.parametrize(
    "episodes,n_threads,length,batch,spu,nu",
    [
        (50_000, 12, 25, 1024, 100, 4),
        (50_000, 12, 100, 1024, 100, 4),
        (37, 5, 7, 40, 13, 3),
        (16, 4, 10, 32, 20, 4),
    ],
)
def test_schedule_counts_match_maac_loop(episodes, n_threads, length, batch, spu, nu):
    ref = maac_reference_counts(episodes, n_threads, length, batch, spu, nu)
    counts = MAACSchedule(episodes, length, n_threads, spu, nu, batch).counts()
    assert counts["env_steps"] == ref["env_steps"]
    assert counts["transitions"] == ref["transitions"]
    assert counts["updates"] == ref["updates"] == counts["target_updates"]


@pytest.fixture(scope="module")
def train_module():
    return _load_train_module()


SOFTMAX, SPARSEMAX, ENTMAX15 = (
    ["attn=softmax"],
    ["attn=sparsemax", "attn.gamma=0.1"],
    ["attn=entmax15"],
)
# Every normalizer on Rover-Tower, and each paper env with the paper's two arms: the normalizer
# is env-independent (tests/test_critic.py covers each normalizer with one and several groups),
# so the whole 3 x 3 matrix trains nothing more than these.
SMOKE_CASES = [
    ("rover_tower", SOFTMAX),
    ("rover_tower", SPARSEMAX),
    ("rover_tower", ENTMAX15),
    ("treasure_collection", SOFTMAX),
    ("treasure_collection", SPARSEMAX),
    ("grouped_treasure_collection", SOFTMAX),
    ("grouped_treasure_collection", SPARSEMAX),
]


@pytest.mark.parametrize(
    "env_name,attn", SMOKE_CASES, ids=[f"{a[0].split('=')[1]}-{e}" for e, a in SMOKE_CASES]
)
def test_smoke_every_env_and_normalizer(train_module, tmp_path, env_name, attn):
    cfg = _compose(
        ["experiment=smoke", f"env={env_name}", "env.backend=vectorized", "progress=false", *attn]
    )
    out = str(tmp_path)
    with open(os.path.join(out, "config.yaml"), "w") as f:
        f.write("smoke\n")
    row = train_module.run(cfg, out).last_row
    rows = _rows(os.path.join(out, "metrics.csv"))
    assert rows and int(rows[-1]["episodes"]) == 16
    schedule = MAACSchedule(
        16,
        cfg.env.episode_length,
        cfg.env.num_envs,
        cfg.algo.steps_per_update,
        cfg.algo.num_updates,
        cfg.algo.batch_size,
    )
    assert int(rows[-1]["updates"]) == schedule.counts()["updates"] > 0
    for key in (
        "loss_qvalue",
        "loss_actor",
        "train_return",
        "eval_greedy_return",
        "eval_sampled_return",
    ):
        assert rows[-1][key] not in ("", "nan"), key
        assert torch.isfinite(torch.tensor(float(rows[-1][key])))
    from pathlib import Path

    from torchrl.checkpoint import Checkpoint

    latest = _checkpoints(Path(out))[-1]
    assert Checkpoint.manifest(latest)["metadata"]["updates"] == int(rows[-1]["updates"])
    assert os.path.exists(os.path.join(out, "final_model.pt"))
    snaps = sorted(os.listdir(os.path.join(out, "attention")))
    assert snaps, "attention weights were not saved"
    att = torch.load(os.path.join(out, "attention", snaps[-1]))
    for group in att["_meta"]["groups"]:
        w = att[group].float()
        assert torch.allclose(w.sum(-1), torch.ones(()), atol=2e-3)
    if attn[0] == "attn=softmax":
        assert float(rows[-1][f"attn_zero_fraction/{cfg.env.report_group}"]) == 0.0
    assert row["train_return"] == pytest.approx(float(rows[-1]["train_return"]), rel=1e-4, abs=1e-4)


def test_cli_smoke_writes_config_log_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    # forked from the preloaded server; `python train.py` in a fresh interpreter, as a user
    # types it, is the joblib sweep's and the Ray collector's test (tests/train_cli.py)
    proc = run_train(["experiment=smoke", "progress=false", f"hydra.run.dir={run_dir}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "done: 16 episodes" in proc.stdout
    for name in ("config.yaml", "metrics.csv", "checkpoints", "final_model.pt"):
        assert (run_dir / name).exists(), name
    assert "name: rover_tower" in (run_dir / "config.yaml").read_text()


def test_multirun_two_seeds(tmp_path):
    sweep = tmp_path / "sweep"
    proc = _run_cli(
        [
            "-m",
            "experiment=smoke",
            "experiment.episodes=8",
            "env.backend=vectorized",
            "progress=false",
            "seed=0,1",
            f"hydra.sweep.dir={sweep}",
            "hydra.sweep.subdir=seed${seed}",
        ]
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    finals = []
    timing = {"wall_time", "frames_per_s", "collect_share"}
    for seed in (0, 1):
        rows = _rows(sweep / f"seed{seed}" / "metrics.csv")
        finals.append(rows[-1]["loss_qvalue"])
        assert "seed: %d" % seed in (sweep / f"seed{seed}" / "config.yaml").read_text()
        if seed == 0:
            continue
        # the second job is the run its seed alone gives: nothing leaks from the first job
        # into the next (the first job has no job before it to compare)
        single = tmp_path / f"single{seed}"
        alone = _run_cli(
            [
                "experiment=smoke",
                "experiment.episodes=8",
                "env.backend=vectorized",
                "progress=false",
                f"seed={seed}",
                f"hydra.run.dir={single}",
            ]
        )
        assert alone.returncode == 0, alone.stderr[-3000:]
        expected = _rows(single / "metrics.csv")
        assert len(rows) == len(expected) > 0
        for got, want in zip(rows, expected):
            assert {k: v for k, v in got.items() if k not in timing} == {
                k: v for k, v in want.items() if k not in timing
            }
    assert finals[0] != finals[1], "two seeds gave identical runs"


@pytest.mark.parametrize(
    "override,needle",
    [
        ("algo.batch_szie=3", "batch_szie"),
        ("algo.batch_size=abc", "batch_size"),
        ("attn.normalizer=gauss", "attn.normalizer='gauss'"),
        ("env=nonexistent", "nonexistent"),
        ("attn.gamma=0", "attn.gamma"),
        ("attn.gamma=-0.5", "attn.gamma"),
        ("algo.batch_size=2000000", "algo.batch_size"),
        ("loggers=[csv,nosuch]", "nosuch"),
        ("seed=-1", "seed=-1"),
        ("device=cuda", "device='cuda'"),
        ("resume=/nonexistent", "resume=/nonexistent"),
    ],
)
def test_bad_overrides_fail_in_one_line_naming_the_key_and_write_nothing(
    tmp_path, override, needle
):
    if override == "device=cuda" and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    proc = _run_cli(
        ["experiment=smoke", override, f"hydra.run.dir={tmp_path / 'run'}"],
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], lines
    assert not (tmp_path / "run").exists() and not (tmp_path / "outputs").exists()


def test_budget_warnings_say_the_numbers(train_module, tmp_path, capsys):
    cfg = _compose(["experiment=smoke", "env.backend=vectorized", "experiment.episodes=5"])
    from torchrl_sparse_attn.training.build import schedule_from_config

    train_module._warn_about_the_budget(cfg, schedule_from_config(cfg))
    err = capsys.readouterr().err
    assert "experiment.episodes=5 rounds up to 8" in err
    cfg = _compose(["experiment=quick", "experiment.episodes=24"])
    train_module._warn_about_the_budget(cfg, schedule_from_config(cfg))
    assert "experiment.episodes=24 gives no update" in capsys.readouterr().err


def test_ctrl_c_ends_in_one_line_naming_the_checkpoint_and_the_resume_command(tmp_path):
    run = tmp_path / "run"
    p = start_train([*RESUME_ARGS, "experiment.episodes=4000", f"hydra.run.dir={run}"])
    deadline = time.time() + 120
    while time.time() < deadline and not _checkpoints(run):
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err[-3000:]
    lines = [line for line in err.splitlines() if line.strip() and "[torchrl]" not in line]
    assert len(lines) == 1, lines
    assert lines[0].startswith("interrupted at episode ")
    # the stop came at the next episode boundary, with a checkpoint there: nothing is lost
    stopped_at = int(lines[0].split()[3].rstrip(":"))
    latest = _checkpoints(run)[-1]
    assert f"last checkpoint {latest} (episode {stopped_at})" in lines[0]
    assert latest.name == f"checkpoint-{stopped_at:012d}"
    assert f"python train.py resume={run}" in lines[0]
    assert not (run / "final_model.pt").exists()  # stopped, not finished


@pytest.mark.parametrize("preset", ["simple_spread", "simple_speaker_listener", "simple_reference"])
def test_mpe2_presets_train(train_module, tmp_path, preset):
    cfg = _compose(["experiment=smoke", f"env={preset}", "progress=false"])
    trainer = train_module.run(cfg, str(tmp_path))
    rows = _rows(tmp_path / "metrics.csv")
    assert int(rows[-1]["episodes"]) == 16 and int(rows[-1]["updates"]) > 0
    assert trainer.report_group == trainer.groups[0]  # report_group: null = the first group


@pytest.mark.parametrize(
    "override,needle",
    [
        ("env=pettingzoo", "needs env.factory"),
        ("env.factory=mpe2.simple_spread_v3:parallel_env", "is for env.name=pettingzoo"),
    ],
)
def test_foreign_env_config_errors(tmp_path, override, needle):
    proc = _run_cli(["experiment=smoke", override, "env.episode_length=10"], cwd=tmp_path)
    assert proc.returncode == 2 and needle in proc.stderr, proc.stderr[-2000:]


@pytest.mark.parametrize(
    "overrides,needle",
    [
        (["env.factory=nosuch.module:make"], "cannot import module 'nosuch.module'"),
        (
            ["env.factory=mpe2.simple_spread_v3"],
            "names a module, not a callable: did you mean "
            "env.factory=mpe2.simple_spread_v3:parallel_env?",
        ),
        (["env.factory=tests.test_envs_external:multi_discrete"], "acts in MultiDiscrete"),
        (["env.factory=tests.test_envs_external:mixed"], "the agents mix action kinds"),
        (["env.factory=tests.test_envs_external:dict_observations"], "observes Dict("),
        (
            ["env.factory=tests.test_envs_external:big_images", "algo.buffer_size=1000000"],
            "a replay buffer of 1000000 transitions needs 6.45 TB for its observations",
        ),
        (
            ["env.factory=torchrl_sparse_attn.testing.envs:RandomTeamsEnv", "algo=maac_continuous"],
            "algo.action_kind=continuous but the env's actions are discrete",
        ),
    ],
    ids=["no-module", "a-module", "multidiscrete", "mixed", "dict", "memory", "kind"],
)
def test_env_errors_are_one_line_before_anything_is_written(tmp_path, overrides, needle):
    env = ["env=pettingzoo", "env.episode_length=10", "experiment=smoke"]
    if "algo.buffer_size=1000000" in overrides:
        env.remove("experiment=smoke")
    proc = _run_cli([*env, *overrides, f"hydra.run.dir={tmp_path / 'run'}"], cwd=ROOT)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], lines
    assert not (tmp_path / "run").exists()


def test_every_multirun_job_is_checked_before_hydra_writes(tmp_path):
    sweep = tmp_path / "sweep"
    proc = _run_cli(
        [
            "-m",
            "experiment=smoke",
            "env=pettingzoo",
            "env.episode_length=10",
            "env.factory=nosuch.module:make,mpe2.simple_spread_v3",
            f"hydra.sweep.dir={sweep}",
        ],
        cwd=tmp_path,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 2 and all(line.startswith("error: job #") for line in lines), lines
    assert "nosuch.module" in lines[0] and "did you mean" in lines[1]
    assert not sweep.exists() and not (tmp_path / "multirun").exists()


def test_rover_tower_refuses_the_continuous_algo_in_one_line(tmp_path):
    proc = _run_cli(["experiment=smoke", "algo=maac_continuous"], cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        "error: algo.action_kind=continuous but env.name=rover_tower has discrete actions: use "
        "algo.action_kind=auto (algo=maac) or an env with continuous actions"
    )


def test_sisl_pursuit_trains_on_flattened_grids_with_a_conv_encoder(train_module, tmp_path):
    """The issue's command (8 pursuers observing 7 x 7 x 3 grids), with a convolutional encoder
    over the grids in the critic and in the policies."""
    pytest.importorskip("pettingzoo.sisl")
    cfg = _compose(
        [
            "env=pettingzoo",
            "env.factory=pettingzoo.sisl.pursuit_v5:parallel_env",
            "+env.kwargs.max_cycles=25",
            "env.episode_length=25",
            "experiment=smoke",
            "experiment.episodes=8",
            "progress=false",
            "algo.obs_encoder=torchrl_sparse_attn.encoders:ConvEncoder",
        ]
    )
    trainer = train_module.run(cfg, str(tmp_path))
    rows = _rows(tmp_path / "metrics.csv")
    assert int(rows[-1]["episodes"]) == 8 and int(rows[-1]["updates"]) > 0
    spec = trainer.critic.group_specs["pursuer"]
    assert (spec.n_agents, spec.obs_dim, spec.obs_shape) == (8, 147, (7, 7, 3))
    from torchrl_sparse_attn.encoders import ConvEncoder

    for network in (trainer.critic, trainer.actor):  # each its own
        assert sum(isinstance(m, ConvEncoder) for m in network.modules()) == 1


@pytest.mark.parametrize("task", ["simple_tag_v3", "simple_world_comm_v3", "simple_adversary_v3"])
def test_mpe2_tasks_nobody_here_wrote_train_as_they_are(train_module, tmp_path, task):
    cfg = _compose(
        [
            "env=pettingzoo",
            f"env.factory=mpe2.{task}:parallel_env",
            "+env.kwargs.max_cycles=10",
            "env.episode_length=10",
            "experiment=smoke",
            "experiment.episodes=8",
            "progress=false",
        ]
    )
    train_module.run(cfg, str(tmp_path))
    rows = _rows(tmp_path / "metrics.csv")
    assert int(rows[-1]["episodes"]) == 8 and int(rows[-1]["updates"]) > 0


def test_progress_lines_without_a_terminal(tmp_path):
    proc = _run_cli(
        [
            "experiment=smoke",
            "env.backend=vectorized",
            "progress=true",
            f"hydra.run.dir={tmp_path / 'run'}",
        ]
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.startswith("progress: ")]
    assert lines and lines[-1].startswith("progress: episode 16/16 (100%)")
    assert "frames/s" in lines[-1] and "ETA" in lines[-1]


RESUME_ARGS = [
    "experiment=smoke",
    "env.backend=vectorized",
    "progress=false",
    "experiment.episodes=16",
    "experiment.checkpoint_every_updates=8",
    "seed=5",
]


def _final_params(run_dir):
    return torch.load(os.path.join(run_dir, "final_model.pt"), weights_only=True)


# (a learned γ is a critic parameter, saved and restored with the others: the fp32 case)
GAMMA_SCHEDULE = [
    "attn=sparsemax",
    "attn.gamma_schedule=exponential",
    "attn.gamma_final=0.01",
    "attn.gamma_anneal_episodes=12",
]
VMAS_ENV = ["env=vmas", "env.scenario=navigation", "+env.kwargs.n_agents=2"]
# continuous actions: tanh-Gaussian policies, a learned temperature (and its optimizer)
VMAS_CONTINUOUS = [*VMAS_ENV, "env.continuous_actions=true", "algo=maac_continuous"]
FOREIGN_ENV = [
    "env=pettingzoo",
    "env.factory=torchrl_sparse_attn.testing.envs:RandomTeamsEnv",
    "+env.kwargs.max_cycles=10",
    "env.episode_length=10",
]


@pytest.mark.parametrize(
    "precision,env_args",
    [
        ("fp32", []),
        pytest.param(
            "bf16",
            [],
            marks=pytest.mark.skipif(
                not bf16_matmul_native("cpu"), reason="bf16 matmul is not native on this CPU"
            ),
        ),
        ("fp32", FOREIGN_ENV),  # a foreign PettingZoo env through env.factory
        pytest.param(
            "fp32",
            VMAS_ENV,
            marks=pytest.mark.skipif(
                importlib.util.find_spec("vmas") is None, reason="VMAS is not installed"
            ),
        ),
        pytest.param(
            "fp32",
            VMAS_CONTINUOUS,
            marks=pytest.mark.skipif(
                importlib.util.find_spec("vmas") is None, reason="VMAS is not installed"
            ),
        ),
        # resumed mid-schedule: γ is a function of the saved episode count
        ("fp32", GAMMA_SCHEDULE),
    ],
    ids=["fp32", "bf16", "foreign-pettingzoo", "vmas", "vmas-continuous", "gamma-schedule"],
)
def test_kill_and_resume_is_exact(tmp_path, precision, env_args):
    args = [*RESUME_ARGS, *env_args, f"precision={precision}"]
    full = tmp_path / "full"
    killed = tmp_path / "killed"
    # the uninterrupted run and the one to kill go side by side (one torch thread each)
    with ThreadPoolExecutor(1) as pool:
        full_run = pool.submit(_run_cli, [*args, f"hydra.run.dir={full}"])
        p = start_train([*args, f"hydra.run.dir={killed}"])
        deadline = time.time() + 240
        while time.time() < deadline and p.poll() is None:
            found = _checkpoints(killed)
            if found and 0 < int(found[-1].name.split("-")[1]) < 12:
                break
            time.sleep(0.05)
        assert p.poll() is None, "the run finished before it could be killed; raise its budget"
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        proc = full_run.result()
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not (killed / "final_model.pt").exists()

    # the run directory alone: its config comes from its config.yaml
    proc = _run_cli([f"resume={killed}"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not (tmp_path / "outputs").exists()
    a, b = _final_params(full), _final_params(killed)
    for part in ("actor", "critic"):
        for key, value in a[part].items():
            assert torch.equal(value, b[part][key]), f"{part}.{key} differs after resume"
    full_rows, resumed_rows = _rows(full / "metrics.csv"), _rows(killed / "metrics.csv")
    assert [r["episodes"] for r in full_rows] == [r["episodes"] for r in resumed_rows]
    assert full_rows[-1]["loss_qvalue"] == resumed_rows[-1]["loss_qvalue"]
    if env_args is GAMMA_SCHEDULE:
        # a reloaded model uses the γ it ended with (0.01 after the 12 annealed episodes)
        from torchrl_sparse_attn.analysis import load_trained_modules

        assert a["episodes"] == b["episodes"] == 16
        from torchrl_sparse_attn.training.config import typed_run_config

        cfg = typed_run_config(torch.load(full / "final_model.pt", weights_only=True)["config"])
        env = _load_train_module().make_envs(cfg)[1]
        _, critic, _ = load_trained_modules(str(full), env)
        assert torch.allclose(critic.current_gamma(), torch.full((4,), 0.01))
        # the saved count is what sets it: a model saved at episode 6 of the 12 annealed
        # ones has γ = 0.01 ** (6 / 12) = 0.1
        mid = tmp_path / "mid"
        mid.mkdir()
        saved = torch.load(full / "final_model.pt", weights_only=True)
        torch.save({**saved, "episodes": 6}, mid / "final_model.pt")
        _, critic, _ = load_trained_modules(str(mid), env)
        assert torch.allclose(critic.current_gamma(), torch.full((4,), 0.1))


def _same_rows(a, b):
    wall = {"wall_time", "frames_per_s", "collect_share"}
    ra, rb = _rows(a), _rows(b)
    assert len(ra) == len(rb)
    for x, y in zip(ra, rb):
        assert {k: v for k, v in x.items() if k not in wall} == {
            k: v for k, v in y.items() if k not in wall
        }


def _same_final_params(a, b):
    pa, pb = _final_params(a), _final_params(b)
    for part in ("actor", "critic"):
        for key, value in pa[part].items():
            assert torch.equal(value, pb[part][key]), f"{part}.{key} differs"


def test_a_full_disk_during_a_checkpoint_is_one_line_and_the_run_resumes_exactly(tmp_path):
    """On a 1.1 MB file system the second checkpoint does not fit: one line naming it and the
    space, no temporary file or stage folder left; moved to a larger disk the run resumes from
    its first checkpoint and ends as an uninterrupted run does."""
    import shutil

    small = tmp_path / "small"
    small.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1100k", "tmpfs", str(small)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small file system here: {mounted.stderr.decode()[:200]}")
    args = ["experiment=smoke", "progress=false", "seed=5"]
    try:
        proc = _run_cli([*args, f"hydra.run.dir={small / 'run'}"])
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and "[torchrl]" not in ln]
        assert proc.returncode == 1, proc.stderr[-3000:]
        assert len(lines) == 1 and lines[0].startswith("error: no space left on the disk"), lines
        assert f"{small / 'run' / 'checkpoints'}/checkpoint-" in lines[0] and "needed" in lines[0]
        leftovers = [p for p in small.rglob("*") if ".tmp." in p.name or ".stage-" in p.name]
        assert not leftovers, leftovers
        assert not (small / "run" / "final_model.pt").exists()
        shutil.copytree(small / "run", tmp_path / "moved")
    finally:
        subprocess.run(["umount", str(small)], capture_output=True)
    full = tmp_path / "full"
    proc = _run_cli([*args, f"hydra.run.dir={full}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    proc = _run_cli([f"resume={tmp_path / 'moved'}"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    _same_final_params(full, tmp_path / "moved")
    _same_rows(full / "metrics.csv", tmp_path / "moved" / "metrics.csv")


def test_a_finished_run_is_extended_by_a_larger_budget(tmp_path):
    """``resume=<dir> experiment.episodes=<more>`` continues a finished run; a smaller budget
    is refused naming both values; resumed as it is, a finished run trains nothing."""
    run = tmp_path / "run"
    proc = _run_cli([*RESUME_ARGS, "experiment.episodes=16", f"hydra.run.dir={run}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    first = _rows(run / "metrics.csv")
    before = (run / "final_model.pt").read_bytes()
    proc = _run_cli([f"resume={run}"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _rows(run / "metrics.csv") == first
    assert "done: 16 episodes" in proc.stdout
    proc = _run_cli([f"resume={run}", "experiment.episodes=8"], cwd=tmp_path)
    assert proc.returncode == 2
    assert "experiment.episodes: 16 (run) vs 8 (now): a run's budget can only grow" in proc.stderr
    proc = _run_cli([f"resume={run}", "experiment.episodes=32"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = _rows(run / "metrics.csv")
    assert rows[: len(first)] == first and int(rows[-1]["episodes"]) == 32
    assert int(rows[-1]["updates"]) > int(first[-1]["updates"])
    assert _final_params(run)["episodes"] == 32 and (run / "final_model.pt").read_bytes() != before
    assert "episodes: 32" in (run / "config.yaml").read_text()


def test_resume_refuses_changes_foreign_or_damaged_checkpoints_and_falls_back(tmp_path):
    run = tmp_path / "run"
    proc = _run_cli([*RESUME_ARGS, "experiment.episodes=16", f"hydra.run.dir={run}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    # an override that changes the run is refused, naming the key and both values
    proc = _run_cli([f"resume={run}", "seed=6", "algo.tau=0.01"], cwd=tmp_path)
    assert proc.returncode == 2
    assert "algo.tau: 0.001 (run) vs 0.01 (now)" in proc.stderr
    assert "seed: 5 (run) vs 6 (now)" in proc.stderr
    # a config.yaml edited by hand no longer matches its checkpoints' fingerprint
    saved = (run / "config.yaml").read_text()
    (run / "config.yaml").write_text(saved.replace("seed: 5", "seed: 6"))
    proc = _run_cli([f"resume={run}"], cwd=tmp_path)
    assert proc.returncode != 0 and "different configuration" in proc.stderr
    (run / "config.yaml").write_text(saved)
    # a truncated latest checkpoint: the previous one is used, with a warning that says so
    older, latest = _checkpoints(run)[-2:]
    payload = next(latest.glob("components/*trainer/state.pt"))
    data = payload.read_bytes()
    payload.write_bytes(data[: len(data) // 2])
    proc = _run_cli([f"resume={run}", "progress=false"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"checkpoint {latest}" in proc.stderr and "is damaged" in proc.stderr
    assert "the one before" in proc.stderr
    rows = _rows(run / "metrics.csv")
    assert int(rows[-1]["episodes"]) == 16
    # every checkpoint damaged: refused in one line, saying so
    for ckpt in _checkpoints(run):
        for payload in ckpt.glob("components/*/state.pt"):
            payload.write_bytes(b"not a payload")
    proc = _run_cli([f"resume={run}"], cwd=tmp_path)
    assert proc.returncode == 2 and "no intact checkpoint" in proc.stderr
    assert proc.stderr.strip().startswith("error: ") and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "outputs").exists()  # resuming makes no new run directory


@pytest.mark.parametrize("keep", [True, False])
def test_a_run_keeps_freed_memory_unless_told_not_to(train_module, tmp_path, monkeypatch, keep):
    from torchrl_sparse_attn import allocator

    calls = []
    monkeypatch.setattr(allocator, "keep_freed_memory", lambda: calls.append(1) or True)
    cfg = _compose(["experiment=smoke", "experiment.episodes=4", "progress=false",
                    f"keep_freed_memory={str(keep).lower()}"])  # fmt: skip
    train_module.run(cfg, str(tmp_path))
    assert calls == ([1] if keep else [])


def test_threads_follow_the_number_of_parallel_jobs(train_module, monkeypatch):
    cfg = _compose(["experiment=smoke"])
    monkeypatch.setattr(os, "sched_getaffinity", lambda _pid: {0, 1, 2, 3}, raising=False)
    assert train_module._threads(cfg) == 4  # no Hydra launcher: a single job takes every core
    cfg.num_threads = 3
    assert train_module._threads(cfg) == 3


def test_a_failing_multirun_job_does_not_stop_the_others(tmp_path):
    sweep = tmp_path / "sweep"
    proc = _run_cli(
        [
            "-m",
            "experiment=smoke",
            "env.backend=vectorized",
            "progress=false",
            "attn=sparsemax",
            "attn.gamma=-1,0.5",
            f"hydra.sweep.dir={sweep}",
            "hydra.sweep.subdir=g${attn.gamma}",
        ]
    )
    assert "attn.gamma=-1.0 is invalid" in proc.stderr
    assert not (sweep / "g-1.0" / "checkpoints").exists()
    assert (sweep / "g0.5" / "final_model.pt").exists()


@pytest.mark.parametrize(
    "name,args",
    [
        ("rover_tower_seed3", ["env=rover_tower", "seed=3"]),
        (
            "grouped_treasure_collection_g0.1_seed1",
            ["env=grouped_treasure_collection", "attn=sparsemax", "attn.gamma=0.1", "seed=1"],
        ),
    ],
)
def test_smoke_runs_write_the_metrics_of_the_trainer_before_torchrls(tmp_path, name, args):
    """The trainer on TorchRL's Trainer draws the same random numbers in the same order as the
    loop it replaced: the same rows (tests/data/smoke_before_trainer, written by that loop).
    Counters must match exactly; losses and returns to 1e-4 (another CPU's float kernels)."""
    run = tmp_path / "run"
    proc = _run_cli(
        [
            *args,
            "experiment=smoke",
            "num_threads=1",
            "progress=false",
            "experiment.eval_fresh_states=false",
            f"hydra.run.dir={run}",
        ]
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    before = _rows(os.path.join(ROOT, "tests", "data", "smoke_before_trainer", f"{name}.csv"))
    after = _rows(run / "metrics.csv")
    assert [list(r) for r in after] == [list(r) for r in before]  # the same columns
    wall = {"wall_time", "frames_per_s", "collect_share"}
    for old, new in zip(before, after, strict=True):
        for key, value in old.items():
            if key in wall or value == new[key]:
                continue
            assert float(new[key]) == pytest.approx(float(value), rel=1e-4, abs=1e-6), key


def test_a_hook_from_the_config_runs_after_every_update(tmp_path):
    run = tmp_path / "run"
    hook = '[{stage: post_optim, fn: "torchrl_sparse_attn.testing.hooks:record_updates"}]'
    proc = _run_cli(["experiment=smoke", "progress=false", f"hooks={hook}", f"hydra.run.dir={run}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    seen = [int(x) for x in (run / "hook_updates.txt").read_text().split()]
    updates = int(_rows(run / "metrics.csv")[-1]["updates"])
    assert seen == list(range(1, updates + 1)) and updates > 0
    # a hook that cannot be found is one line, before anything is written
    bad = '[{stage: post_optim, fn: "torchrl_sparse_attn.testing.hooks:nothing"}]'
    proc = _run_cli(["experiment=smoke", f"hooks={bad}", f"hydra.run.dir={tmp_path / 'bad'}"])
    assert proc.returncode == 2 and proc.stderr.startswith("error: hooks[0].fn=")
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


def test_two_processes_on_one_run_the_second_refuses_and_touches_nothing(tmp_path):
    """A run being trained holds a kernel lock on its directory; a resume= of the same run
    refuses in one line naming the holder (pid@host) and writes nothing; once the holder is
    killed, the kernel has released its lock and the run resumes."""
    run = tmp_path / "run"
    first = start_train([*RESUME_ARGS, "experiment.episodes=4000", f"hydra.run.dir={run}"])
    try:
        deadline = time.time() + 180
        while time.time() < deadline and not _checkpoints(run):
            time.sleep(0.05)
        holder = (run / "run.lock").read_text().strip()
        assert holder.startswith(f"{first.pid}@")
        config = (run / "config.yaml").read_bytes()
        second = _run_cli([f"resume={run}", "experiment.episodes=8000"], cwd=tmp_path)
        assert second.returncode == 2, second.stderr[-2000:]
        lines = [ln for ln in second.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and f"is being trained by {holder}" in lines[0], lines
        assert (run / "config.yaml").read_bytes() == config  # its budget was not written
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
    # the kernel released the killed holder's lock: the next process takes it
    from torchrl_sparse_attn.training.run_lock import RunLock

    with RunLock(str(run)) as lock:
        assert lock.holder == RunLock.me() == (run / "run.lock").read_text()


def _sweep_args(sweep, *extra):
    return [
        "-m",
        "env=rover_tower",
        "arm=softmax,sparsemax-g0.1",
        "seed=0",
        "experiment=smoke",
        "progress=false",
        "resume=auto",
        f"hydra.sweep.dir={sweep}",
        *extra,
    ]


def _run_files(run):
    names = ["metrics.csv", "final_model.pt", "config.yaml"]
    files = {n: (run / n).read_bytes() for n in names}
    for p in sorted((run / "checkpoints").rglob("*")):
        if p.is_file():
            files[str(p.relative_to(run))] = p.read_bytes()
    return files


@pytest.mark.skipif(
    importlib.util.find_spec("hydra_plugins.hydra_joblib_launcher") is None,
    reason="the `sweep` extra is not installed",
)
def test_a_sweep_with_resume_auto_is_idempotent_in_fixed_run_directories(tmp_path):
    """Jobs live in <sweep>/<env>/<arm>/seed<k>, run two at a time by the joblib launcher; run
    again (by Hydra's basic launcher, one after the other: what skips a finished run is the
    job, not the launcher), the sweep trains nothing, says each run is finished and leaves
    every file of theirs as it was."""
    sweep = tmp_path / "sweep"
    args = _sweep_args(sweep)
    proc = _run_cli([*args, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"], fresh=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = [sweep / "rover_tower" / arm / "seed0" for arm in ("softmax", "sparsemax-g0.1")]
    assert all((r / "final_model.pt").exists() for r in runs)
    assert "arm: sparsemax-g0.1" in (runs[1] / "config.yaml").read_text()
    before = [_run_files(r) for r in runs]
    proc = _run_cli(args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout + proc.stderr
    for run in runs:
        assert f"{run}: finished (16 episodes), skipped" in out
    assert [_run_files(r) for r in runs] == before


def test_a_killed_sweep_job_resumes_when_the_sweep_runs_again(tmp_path):
    """Kill a sweep mid-run; the same command again finishes it: the killed job resumes from its
    checkpoint and its metrics.csv equals an uninterrupted run's; the finished one is skipped."""
    sweep = tmp_path / "sweep"
    args = _sweep_args(
        sweep, "experiment.episodes=16", "experiment.checkpoint_every_updates=8", "seed=5"
    )
    args.remove("seed=0")
    p = start_train(args)
    # the other overrides name the run after its seed: <sweep>/<env>/<arm>/seed5,<overrides>
    suffix = "seed5,experiment.checkpoint_every_updates=8"
    second = sweep / "rover_tower" / "sparsemax-g0.1" / suffix
    deadline = time.time() + 300
    while time.time() < deadline and p.poll() is None:
        found = _checkpoints(second)
        if found and 0 < int(found[-1].name.split("-")[1]) < 16:
            break
        time.sleep(0.05)
    assert p.poll() is None, "the sweep finished before it could be killed; raise its budget"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert (sweep / "rover_tower" / "softmax" / suffix / "final_model.pt").exists()
    assert not (second / "final_model.pt").exists()
    proc = _run_cli(args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout + proc.stderr
    assert f"softmax/{suffix}: finished (16 episodes), skipped" in out
    assert f"{second}: resuming from its checkpoint" in out
    full = tmp_path / "full"
    alone = _run_cli(
        [
            "env=rover_tower",
            "arm=sparsemax-g0.1",
            "seed=5",
            "experiment=smoke",
            "progress=false",
            "experiment.episodes=16",
            "experiment.checkpoint_every_updates=8",
            f"hydra.run.dir={full}",
        ]
    )
    assert alone.returncode == 0, alone.stderr[-3000:]
    _same_rows(full / "metrics.csv", second / "metrics.csv")
    _same_final_params(full, second)


def test_an_arm_and_an_attn_override_that_contradicts_it_are_refused(tmp_path):
    proc = _run_cli(["arm=sparsemax-g0.1", "attn.gamma=0.5", f"hydra.run.dir={tmp_path / 'r'}"])
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        "error: arm=sparsemax-g0.1 sets attn.gamma=0.1, but attn.gamma=0.5 was given: a run "
        "carries its arm's name, so drop the attn.gamma override or the arm"
    )
    assert not (tmp_path / "r").exists()


_SUBMITIT_LIKE = r"""
import runpy, signal, sys
marker, train = sys.argv[1], sys.argv[2]

def requeue(signum, frame):  # what submitit's handler does: checkpoint() -> requeue, exit
    open(marker, "w").write("requeued")
    sys.exit(0)

signal.signal(signal.SIGUSR2, requeue)
sys.argv = [train, *sys.argv[3:]]
runpy.run_path(train, run_name="__main__")
"""


def test_a_preempted_job_checkpoints_at_the_boundary_hands_over_and_resumes_exactly(tmp_path):
    """SIGUSR2 (Slurm's warning, as submitit asks for it): the run stops at the next episode
    boundary with a checkpoint there, then the handler it displaced (submitit's requeue) runs;
    the requeued job resumes and ends as an uninterrupted run does."""
    run, marker = tmp_path / "run", tmp_path / "requeued"
    p = subprocess.Popen(
        [
            sys.executable,
            "-c",
            _SUBMITIT_LIKE,
            str(marker),
            TRAIN,
            *RESUME_ARGS,
            f"hydra.run.dir={run}",
        ],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 240
    while time.time() < deadline and p.poll() is None and not _checkpoints(run):
        time.sleep(0.05)
    assert p.poll() is None, "the run finished before it could be signalled; raise its budget"
    p.send_signal(signal.SIGUSR2)
    _, err = p.communicate(timeout=240)
    assert marker.read_text() == "requeued", err[-2000:]
    assert "preempted (SIGUSR2): checkpoint written" in err
    stopped = [ln for ln in err.splitlines() if ln.startswith("interrupted at episode ")][0]
    episode = int(stopped.split()[3].rstrip(":"))
    assert _checkpoints(run)[-1].name == f"checkpoint-{episode:012d}" and episode < 16
    assert not (run / "final_model.pt").exists()
    proc = _run_cli([f"resume={run}"], cwd=tmp_path)  # the requeued job
    assert proc.returncode == 0, proc.stderr[-3000:]
    full = tmp_path / "full"
    proc = _run_cli([*RESUME_ARGS, f"hydra.run.dir={full}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    _same_final_params(full, run)
    _same_rows(full / "metrics.csv", run / "metrics.csv")

"""The VMAS route of train.py: env=vmas env.scenario=<name>, config errors, synchronous rounds."""

from __future__ import annotations

import csv

import pytest
from train_cli import run_train

pytest.importorskip("vmas", reason="VMAS is not installed (the `vmas` extra)")


def _run_cli(args, cwd):
    return run_train(args, cwd=cwd)


def test_make_vmas_env_has_discrete_actions_and_synchronous_rounds():
    from envs.vmas import make_vmas_env
    from torchrl_sparse_attn.specs import group_specs_from_env, termination_key
    from torchrl_sparse_attn.transforms import EPISODE_TERMINATED

    env = make_vmas_env("balance", num_envs=3, episode_length=7, seed=0, kwargs={"n_agents": 2})
    spec = group_specs_from_env(env)["agents"]
    assert (spec.n_agents, spec.n_actions) == (2, 9)  # 2-D agents: 9 actions, diagonals included
    assert termination_key(env) == EPISODE_TERMINATED
    rollout = env.rollout(7, break_when_any_done=False)
    done = rollout["next", "done"].squeeze(-1)
    assert not done[:, :-1].any() and done[:, -1].all()


def test_train_py_runs_a_vmas_scenario(tmp_path):
    run = tmp_path / "run"
    proc = _run_cli(
        [
            "env=vmas",
            "env.scenario=navigation",
            "+env.kwargs.n_agents=2",
            "experiment=smoke",
            "progress=false",
            f"hydra.run.dir={run}",
        ],
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["episodes"]) == 16 and int(rows[-1]["updates"]) > 0
    assert "train_return/agents" in rows[-1] and rows[-1]["eval_greedy_return"] != ""
    assert (run / "final_model.pt").exists() and (run / "attention").is_dir()


@pytest.mark.parametrize(
    "overrides,needle",
    [
        (["env=vmas"], "env.name=vmas needs env.scenario"),
        (["env=vmas", "env.scenario=no_such_scenario"], "is not a VMAS scenario"),
        (["env.scenario=balance"], "env.scenario='balance' is for env.name=vmas"),
        (["env.device=cuda"], "only env.name=vmas steps on another device"),
    ],
)
def test_vmas_config_errors_are_one_line(tmp_path, overrides, needle):
    proc = _run_cli(["experiment=smoke", *overrides], cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], lines
    assert not (tmp_path / "outputs").exists()

"""The VMAS route of train.py: env=vmas env.scenario=<name>, config errors, synchronous rounds."""

from __future__ import annotations

import csv

import pytest
from train_cli import run_train

pytest.importorskip("vmas", reason="VMAS is not installed (the `vmas` extra)")


def _run_cli(args, cwd):
    return run_train(args, cwd=cwd)


def test_make_vmas_env_has_discrete_actions_and_synchronous_rounds():
    from torchrl.envs import TransformedEnv

    from envs.vmas import make_vmas_env
    from torchrl_sparse_attn.specs import group_specs_from_env, termination_key
    from torchrl_sparse_attn.transforms import EPISODE_TERMINATED, SynchronousEpisodes

    env = TransformedEnv(
        make_vmas_env("balance", num_envs=3, seed=0, kwargs={"n_agents": 2}),
        SynchronousEpisodes(7),
    )
    spec = group_specs_from_env(env)["agents"]
    assert (spec.n_agents, spec.n_actions) == (2, 9)  # 2-D agents: 9 actions, diagonals included
    assert termination_key(env) == EPISODE_TERMINATED
    rollout = env.rollout(7, break_when_any_done=False)
    done = rollout["next", "done"].squeeze(-1)
    assert not done[:, :-1].any() and done[:, -1].all()


def _reset_positions(env, rounds=3):
    """The agents' observations after each of ``rounds`` resets (navigation resets at random)."""
    return [env.reset()["agents", "observation"].clone() for _ in range(rounds)]


def test_vmas_envs_draw_from_streams_of_their_own():
    """A second VMAS env (an evaluation env, reseeded and stepped in between) changes nothing
    in the first one's resets, and VMAS leaves the process's torch generator alone."""
    import torch

    from envs.vmas import make_vmas_env

    def make(seed):
        return make_vmas_env("navigation", num_envs=2, seed=seed, kwargs={"n_agents": 2})

    alone = _reset_positions(make(0))

    train, other = make(0), make(1)
    torch.manual_seed(123)
    expected_draw = torch.rand(3)
    torch.manual_seed(123)
    interleaved = []
    still = other.full_action_spec.zero()  # a fixed policy: no draws of TorchRL's own
    for _ in range(3):
        interleaved.append(train.reset()["agents", "observation"].clone())
        other.set_seed(7)  # what Trainer.evaluate does to its eval env
        other.rollout(5, policy=lambda td: td.update(still), break_when_any_done=False)
    assert torch.equal(torch.rand(3), expected_draw)  # VMAS left the process's stream alone
    for a, b in zip(alone, interleaved):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # the streams are the envs' own, and differ between seeds
    assert not torch.equal(alone[0], _reset_positions(make(1), 1)[0])
    # a reset draws anew: consecutive rounds start from different positions
    assert not torch.equal(alone[0], alone[1])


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

"""The fresh-state evaluation (benchmarks/fresh_eval.py): its start states are disjoint from
every run's training and in-training evaluation ones by construction, it measures returns as the
trainer's evaluation does, and its files are what the analysis reads."""

from __future__ import annotations

import glob
import json
import os
import shutil

import numpy as np
import pytest
import torch

from benchmarks import fresh_eval
from benchmarks.fresh_eval import (
    FRESH_SEED,
    check_disjoint,
    fresh_seeds,
    in_training_eval_seeds,
    stream_seeds,
    training_seeds,
)
from benchmarks.run_analysis.runs import read_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EVIDENCE = os.path.join(ROOT, "tests", "data", "evidence")
FIXTURE_FRESH = os.path.join(ROOT, "tests", "data", "fresh_eval")
RUN = os.path.join(EVIDENCE, "rover_tower", "sparsemax-g0.1", "seed1")


def _committed_configs():
    paths = glob.glob(os.path.join(ROOT, "results", "runs", "**", "config.yaml"), recursive=True)
    paths += glob.glob(os.path.join(EVIDENCE, "**", "config.yaml"), recursive=True)
    return [read_config(os.path.dirname(p)) for p in sorted(paths)]


def test_fresh_seeds_meet_no_training_or_evaluation_seed_of_any_committed_run():
    configs = _committed_configs()
    kinds = {fresh_eval.env_kind(c) for c in configs}
    assert {"scenario"} <= kinds  # the paper's envs at least; MPE2 and VMAS where committed
    used = set()
    for cfg in configs:
        fresh = fresh_seeds(cfg, fresh_eval.DEFAULT_EPISODES)
        own = training_seeds(cfg) | in_training_eval_seeds(cfg)
        assert not fresh & own
        used |= own
        check_disjoint(cfg, fresh_eval.DEFAULT_EPISODES, FRESH_SEED, "run")
    # nor any seed of another committed run: one set of fresh start states for all
    for cfg in configs:
        assert not fresh_seeds(cfg, fresh_eval.DEFAULT_EPISODES) & used
    # and for every run seed 0-999 of each committed kind of run (its budget and batch sizes),
    # its in-training evaluations drawing the same or new start states each time
    for cfg in {fresh_eval.env_kind(c): c for c in configs}.values():
        fresh = fresh_seeds(cfg, fresh_eval.DEFAULT_EPISODES)
        for fresh_states in (False, True):
            x = {**cfg["experiment"], "eval_fresh_states": fresh_states}
            for seed in range(1000):
                other = {**cfg, "seed": seed, "experiment": x}
                assert not fresh & (training_seeds(other) | in_training_eval_seeds(other)), seed


def test_the_in_training_evaluation_seeds_are_the_evaluators():
    from types import SimpleNamespace

    from torchrl_sparse_attn.training.hooks import Evaluator

    cfg = read_config(RUN)
    loss = SimpleNamespace(group_names=["rover"], group_key=lambda name, g: (g, name))
    env = SimpleNamespace(batch_size=torch.Size([cfg["experiment"]["eval_episodes"]]))
    for fresh_states in (False, True):
        c = {**cfg, "experiment": {**cfg["experiment"], "eval_fresh_states": fresh_states}}
        ev = Evaluator(
            env, None, loss, episode_length=25, seed=c["seed"], fresh_states=fresh_states
        )
        for index in range(5):
            assert fresh_eval.eval_batch_seed(c, index) == ev.env_seed(index)
        n = c["experiment"]["eval_episodes"]
        worlds = {ev.env_seed(e) + 1000 * k for e in range(3) for k in range(n)}
        assert worlds <= in_training_eval_seeds(c)
        assert (len(in_training_eval_seeds(c)) > n) == fresh_states


def test_the_seed_sets_are_the_envs_own_streams():
    from envs.torchrl import make_torchrl_env, world_seeds

    cfg = read_config(RUN)
    assert stream_seeds(cfg, 7, 3, 5) == set(world_seeds(7, 3))
    # the env's world k draws exactly from numpy's generator seeded b + 1000 k
    env = make_torchrl_env("rover_tower", num_envs=3, backend="vectorized", seed=FRESH_SEED)
    env.reset()
    for k, s in enumerate(sorted(fresh_seeds(cfg, 3))):
        assert env._streams.generator(k).bit_generator.state == (
            _advanced(s, env._streams.block_size)
        )
    # and its start states are none of training's or the in-training evaluation's
    fresh = _start_positions(make_torchrl_env("rover_tower", 48, "vectorized", seed=FRESH_SEED))
    seed = int(cfg["seed"])
    train = _start_positions(make_torchrl_env("rover_tower", 12, "vectorized", seed=seed))
    evals = _start_positions(make_torchrl_env("rover_tower", 48, "vectorized", seed=seed + 100_003))
    assert not (set(fresh) & set(train)) and not (set(fresh) & set(evals))
    assert len(set(fresh)) == 48


def _advanced(seed: int, block: int) -> dict:
    rng = np.random.default_rng(seed)
    rng.random(block)  # the streams pre-draw one block at their (re)seeding
    return rng.bit_generator.state


def _start_positions(env) -> list[bytes]:
    obs = env.reset()["rover", "observation"]
    return [o.numpy().tobytes() for o in obs]


def test_pettingzoo_resets_use_the_seeds_the_sets_name(monkeypatch):
    from envs import external

    calls = []
    real = external.EpisodeSeeded.reset

    def recording(self, seed=None, options=None):
        counter = self._streams
        if seed is None and counter.base is not None:
            calls.append((counter.base + external.EPISODE_SEED_STRIDE * counter.episode) % 2**31)
        elif seed is not None:
            calls.append(int(seed))
        return real(self, seed=seed, options=options)

    monkeypatch.setattr(external.EpisodeSeeded, "reset", recording)
    cfg = {
        "env": {"name": "pettingzoo", "num_envs": 2, "factory": "x"},
        "experiment": {"episodes": 6, "eval_episodes": 2},
        "seed": 5,
    }
    env = external.make_pettingzoo_env(
        "mpe2.simple_spread_v3:parallel_env", kwargs={"N": 2, "max_cycles": 3}, num_envs=2, seed=5
    )
    env.rollout(9, break_when_any_done=False)  # three episodes a world, and the reset after
    env.close()
    assert calls and set(calls) <= training_seeds(cfg)
    assert set(calls) <= stream_seeds(cfg, 5, 2, 3)


def test_a_run_whose_seeds_would_meet_the_fresh_ones_is_refused():
    cfg = read_config(RUN)
    clash = {**cfg, "seed": FRESH_SEED - 100_003}
    with pytest.raises(ValueError, match="seed 2000000000 .* of this run's in-training evaluation"):
        check_disjoint(clash, 480, FRESH_SEED, "rover_tower/x/seed9")
    with pytest.raises(ValueError, match="of this run's training"):
        check_disjoint({**cfg, "seed": FRESH_SEED + 5000}, 480, FRESH_SEED, "r")
    with pytest.raises(ValueError, match=r"--fresh-seed 2147483648 must be .*2\*\*31"):
        check_disjoint(cfg, 480, 2**31, "r")
    with pytest.raises(ValueError, match="not below 2"):
        check_disjoint(cfg, 480, 2**31 - 10, "r")


def test_the_evaluation_is_the_trainers_it_replays_the_last_logged_one():
    # the fixture run's final model on its own in-training evaluation seeds gives its last
    # logged greedy and sampled returns again: same env, same definitions, same sampling seed
    torch.set_num_threads(1)
    record = fresh_eval.evaluate_run(RUN, episodes=6)
    it = record["in_training"]
    assert it["replayed_last_greedy"] == pytest.approx(it["last_greedy"], abs=1e-4)
    assert it["replayed_last_sampled"] == pytest.approx(it["last_sampled"], abs=1e-4)
    assert it["replay_matches"] and it["evaluation_episodes"] == 2
    g = record["greedy"]
    assert g["n"] == 6 and len(g["returns"]) == 6
    assert g["mean"] == pytest.approx(np.mean(g["returns"]), abs=1e-4)
    assert g["sd"] == pytest.approx(np.std(g["returns"], ddof=1), abs=1e-4)
    assert record["stream_seeds"]["fresh"] == "world k (k < 6): 2000000000 + 1000 k"
    assert record["stream_seeds"]["in_training_evaluation"] == (
        "world k (k < 2): 100004 + 1000 k, the same at every evaluation"
    )


@pytest.mark.parametrize(
    "run",
    [
        RUN,
        os.path.join(ROOT, "results", "runs", "simple_spread", "softmax", "seed1"),
        os.path.join(ROOT, "results", "runs", "vmas_navigation", "softmax", "seed1"),
    ],
    ids=["rover_tower", "pettingzoo", "vmas"],
)
def test_the_eval_env_is_the_one_train_py_builds(run):
    from torchrl_sparse_attn.training.config import typed_run_config
    from train import make_envs

    if not os.path.isdir(run):
        pytest.skip(f"{run} is not committed")
    if fresh_eval.env_kind(read_config(run)) == "vmas":
        pytest.importorskip("vmas")
    cfg = read_config(run)
    cfg["experiment"]["eval_episodes"] = 3
    cfg["env"]["num_envs"] = 2
    _, theirs = make_envs(typed_run_config(cfg))
    mine = fresh_eval.build_eval_env(cfg, cfg["seed"] + 100_003, 3)
    assert type(mine) is type(theirs)
    a, b = theirs.reset(), mine.reset()
    keys = [k for k in a.keys(True, True) if k[-1] == "observation"]
    assert keys
    for k in keys:
        assert torch.equal(a[k], b[k])


def test_cli_writes_keeps_and_skips_runs(tmp_path, capsys):
    runs = tmp_path / "runs" / "rover_tower"
    shutil.copytree(os.path.join(EVIDENCE, "rover_tower", "softmax"), runs / "softmax")
    os.remove(runs / "softmax" / "seed1" / "final_model.pt")  # a partial export
    out = tmp_path / "fresh"
    assert fresh_eval.main([str(tmp_path / "runs"), "--out", str(out), "--episodes", "4"]) == 0
    data = json.loads((out / "rover_tower.json").read_text())
    assert [r["seed"] for r in data["runs"]] == [0]
    assert data["skipped"][0]["why"].startswith("no final_model.pt")
    assert data["protocol"]["episodes"] == 4 and data["protocol"]["fresh_seed"] == FRESH_SEED
    assert "Machine: " in (out / "rover_tower.md").read_text()
    assert "| softmax (MAAC) | 1 |" in (out / "summary.md").read_text()
    # a second call keeps what it has (same model, same protocol)
    capsys.readouterr()
    assert fresh_eval.main([str(tmp_path / "runs"), "--out", str(out), "--episodes", "4"]) == 0
    assert "kept" in capsys.readouterr().out
    assert json.loads((out / "rover_tower.json").read_text())["runs"] == data["runs"]
    # bad input: one line naming the value
    for argv, what in (
        (["--episodes", "0"], "--episodes must be >= 1, got 0"),
        (["--threads", "0"], "--threads must be >= 1, got 0"),
    ):
        with pytest.raises(SystemExit):
            fresh_eval.main([str(tmp_path / "runs"), "--out", str(out), *argv])
        assert what in capsys.readouterr().err
    with pytest.raises(SystemExit):
        fresh_eval.main([str(tmp_path / "nowhere"), "--out", str(out)])
    assert "no such directory" in capsys.readouterr().err
    assert fresh_eval.main([str(tmp_path / "runs"), "--out", str(out), "--fresh-seed", "-1"]) == 2
    assert "--fresh-seed -1 must be an integer" in capsys.readouterr().err


def test_the_committed_fixture_figures_are_reproduced(tmp_path):
    # tests/data/fresh_eval is `python -m benchmarks.fresh_eval tests/data/evidence --episodes
    # 24 --out tests/data/fresh_eval`: evaluating again gives its figures
    files = fresh_eval.evaluate_all([RUN], str(tmp_path), episodes=24, log=lambda *_: None)
    (mine,) = files["rover_tower"]["runs"]
    committed = json.loads(open(os.path.join(FIXTURE_FRESH, "rover_tower.json")).read())
    (theirs,) = [r for r in committed["runs"] if r["run"] == mine["run"]]
    assert theirs["model_sha256"] == mine["model_sha256"]
    for mode in ("greedy", "sampled"):
        assert mine[mode]["returns"] == pytest.approx(theirs[mode]["returns"], abs=1e-4)

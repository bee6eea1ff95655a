"""The scenario registry: one declaration per environment, read by every entry point.

A toy scenario written by CONTRIBUTING.md's "Add an environment" steps, and nothing else, must
be usable through ``make_env``, both TorchRL backends, ``attention_ground_truth`` and
``render_frame``; and ``conf/env/*.yaml`` must agree with the built-in scenarios' defaults.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Optional

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from pettingzoo.test import parallel_api_test

import envs
from envs import (
    BatchedScenario,
    make_env,
    register_scenario,
    scenario_class,
    scenario_defaults,
    scenario_options,
    unregister_scenario,
)
from envs.ground_truth import attention_ground_truth
from envs.render import render_frame
from envs.scenario import check_count
from envs.streams import RandomStreams
from envs.torchrl import BACKENDS, make_torchrl_env

CONF_ENV = Path(__file__).resolve().parents[1] / "conf" / "env"
YAML_KEYS = {"name", "backend", "num_envs", "episode_length", "report_group", "options"}
BUILTIN = ("rover_tower", "treasure_collection", "grouped_treasure_collection")

# ---- step 1: the scenario class ---------------------------------------------------------

MOVES = np.array([[0.0, 0.0], [0.1, 0.0], [-0.1, 0.0], [0.0, 0.1], [0.0, -0.1]])


def draw_toy(canvas, state: dict[str, np.ndarray], name: str) -> None:
    """Step 3: the toy's drawing, one disc per agent."""
    for p in state["agent_pos"]:
        canvas.disc(p, 0.05, fill=(0, 114, 178))


class ToyScenario(BatchedScenario):
    """Runners walk on the plane; one watcher sees them all and raises a flag or not.

    Groups of different sizes, observation sizes and action counts: ``runner`` (``n_runners``
    agents, observation: own position and the flag, 5 actions) and ``watcher`` (one agent,
    observation: every runner's position, 2 actions).
    """

    name = "toy_chase"
    report_group = "runner"
    drawing = f"{__name__}:draw_toy"

    def __init__(self, n_runners: int = 2, episode_length: int = 10) -> None:
        n = check_count("n_runners", n_runners)
        self.episode_length = check_count("episode_length", episode_length)
        runners = tuple(f"runner_{i}" for i in range(n))
        self.groups = {"runner": runners, "watcher": ("watcher_0",)}
        self.agents = runners + ("watcher_0",)
        self.obs_dims = {"runner": 3, "watcher": 2 * n}
        self.n_actions = {"runner": 5, "watcher": 2}
        self.state_fields = {"agent_pos": ((n + 1, 2), np.float64), "flag": ((), np.int64)}
        self.n_runners = n

    def reset_worlds(
        self,
        state: dict[str, np.ndarray],
        streams: RandomStreams,
        which: Optional[np.ndarray] = None,
    ) -> None:
        n_worlds = state["agent_pos"].shape[0]
        which = np.ones(n_worlds, bool) if which is None else np.asarray(which, dtype=bool)
        if not which.any():
            return
        u = streams.uniform_rows(which, 2 * (self.n_runners + 1))[which]
        state["agent_pos"][which] = u.reshape(-1, self.n_runners + 1, 2) * 2.0 - 1.0
        state["flag"][which] = 0

    def observe(self, state: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        n, pos = self.n_runners, state["agent_pos"]
        flag = np.broadcast_to(state["flag"][:, None, None], (pos.shape[0], n, 1))
        return {
            "runner": np.concatenate([pos[:, :n], flag.astype(np.float64)], axis=2),
            "watcher": pos[:, None, :n].reshape(pos.shape[0], 1, 2 * n).copy(),
        }

    def step(self, state, actions, streams):
        n = self.n_runners
        actions = np.asarray(actions)
        state["agent_pos"][:, :n] += MOVES[actions[:, :n]]
        state["flag"] = actions[:, n].astype(np.int64)
        d2 = np.einsum("bik,bik->bi", state["agent_pos"][:, :n], state["agent_pos"][:, :n])
        rewards = np.concatenate([-d2, -d2.mean(axis=1, keepdims=True)], axis=1)
        return state, self.observe(state), rewards

    def relevance(self, state: Mapping[str, np.ndarray]) -> np.ndarray:
        out = np.zeros((state["agent_pos"].shape[0], self.n_agents, self.n_agents), bool)
        out[:, self.n_runners, : self.n_runners] = True  # the watcher needs every runner
        return out

    def attention_ground_truth(self, observations: Mapping[str, np.ndarray]) -> np.ndarray:
        s = observations["runner"].shape[0]
        return self.relevance({"agent_pos": np.zeros((s, self.n_agents, 2))})


# ---- step 2: register it (a fixture, so that the other tests never see it) --------------


@pytest.fixture
def toy():
    register_scenario(ToyScenario)  # what decorating the class with @register_scenario does
    yield ToyScenario
    unregister_scenario(ToyScenario.name)


def test_registering_adds_it_everywhere_and_unregistering_removes_it(toy):
    assert "toy_chase" in envs.ENV_NAMES and envs.ENV_NAMES[-1] == "toy_chase"
    assert envs.SCENARIOS["toy_chase"] is ToyScenario is scenario_class("toy_chase")
    assert scenario_defaults("toy_chase") == {
        "episode_length": 10,
        "report_group": "runner",
        "options": {"n_runners": 2},
    }
    unregister_scenario("toy_chase")
    assert "toy_chase" not in envs.ENV_NAMES and tuple(envs.ENV_NAMES) == BUILTIN
    with pytest.raises(ValueError, match="toy_chase"):
        make_env("toy_chase")
    register_scenario(ToyScenario)  # for the fixture to remove


def test_make_env_builds_its_pettingzoo_env(toy):
    env = make_env("toy_chase", n_runners=3, max_cycles=4)
    assert env.possible_agents == ["runner_0", "runner_1", "runner_2", "watcher_0"]
    assert env.max_cycles == 4 and env.scenario.episode_length == 4
    assert env.observation_space("runner_1").shape == (3,)
    assert env.observation_space("watcher_0").shape == (6,)
    assert env.action_space("runner_0").n == 5 and env.action_space("watcher_0").n == 2
    parallel_api_test(make_env("toy_chase", n_runners=3), num_cycles=12)
    env.reset(seed=0)
    for t in range(1, 5):
        _, rew, term, trunc, _ = env.step({"runner_0": 1, "watcher_0": 1})
        assert all(trunc.values()) == (t == 4) and not any(term.values())
    assert env.world_state()["flag"] == 1
    assert make_env("toy_chase").max_cycles == 10
    with pytest.raises(ValueError, match=r"bad option.*n_teams.*n_runners"):
        make_env("toy_chase", n_teams=2)
    with pytest.raises(ValueError, match="n_runners"):
        make_env("toy_chase", n_runners=0)


def test_both_torchrl_backends_run_it_identically(toy):
    data = {}
    for backend in BACKENDS:
        env = make_torchrl_env("toy_chase", num_envs=3, backend=backend, seed=4, n_runners=3)
        assert env.group_map == {
            "runner": ["runner_0", "runner_1", "runner_2"],
            "watcher": ["watcher_0"],
        }
        assert env.full_observation_spec["runner", "observation"].shape == (3, 3, 3)
        assert env.full_observation_spec["watcher", "observation"].shape == (3, 1, 6)
        assert env.full_action_spec["watcher", "action"].space.n == 2
        torch.manual_seed(0)
        data[backend] = env.rollout(23, break_when_any_done=False)
        env.close()
    pz, vec = data["pettingzoo"], data["vectorized"]
    assert set(pz.keys(True, True)) == set(vec.keys(True, True))
    for key in pz.keys(True, True):
        assert torch.equal(pz[key], vec[key]), key
    assert vec["next", "done"][0, :, 0].nonzero().flatten().tolist() == [9, 19]


def test_attention_ground_truth_and_drawing_come_from_the_scenario(toy):
    env = make_env("toy_chase", render_mode="rgb_array")
    obs, _ = env.reset(seed=1)
    by_group = {
        g: np.stack([obs[a] for a in names])[None] for g, names in env.scenario.groups.items()
    }
    state = env.scenario.new_state(1)
    env.scenario.set_world_state(state, 0, env.world_state())
    rel = attention_ground_truth("toy_chase", by_group)
    assert rel.shape == (1, 3, 3) and (rel == env.scenario.relevance(state)).all()
    frame = render_frame("toy_chase", env.world_state(), size=64)
    assert frame.shape == (64, 64, 3) and len(np.unique(frame.reshape(-1, 3), axis=0)) > 2
    assert np.array_equal(env.render(), render_frame("toy_chase", env.world_state()))
    with pytest.raises(ValueError, match=r"lacks \['flag'\]"):
        render_frame("toy_chase", {"agent_pos": np.zeros((3, 2))})


def test_unknown_names_list_the_registered_ones(toy):
    calls = {
        "make_env": lambda: make_env("nope"),
        "scenario_class": lambda: scenario_class("nope"),
        "attention_ground_truth": lambda: attention_ground_truth("nope", {}),
        "render_frame": lambda: render_frame("nope", {}),
        **{
            f"make_torchrl_env[{b}]": (lambda b=b: make_torchrl_env("nope", backend=b))
            for b in BACKENDS
        },
    }
    for where, call in calls.items():
        with pytest.raises(ValueError, match="valid names") as err:
            call()
        for name in BUILTIN + ("toy_chase",):
            assert name in str(err.value), where


def test_a_scenario_without_drawing_is_refused_by_render_only(toy):
    class Undrawn(ToyScenario):
        name = "toy_undrawn"
        drawing = None

    register_scenario(Undrawn)
    try:
        env = make_env("toy_undrawn")
        env.reset(seed=0)
        with pytest.raises(ValueError, match="no drawing"):
            render_frame("toy_undrawn", env.world_state())
    finally:
        unregister_scenario("toy_undrawn")


def _declaration(**attrs):
    return type("Bad", (ToyScenario,), attrs)


@pytest.mark.parametrize(
    "cls, error, message",
    [
        (dict, TypeError, "BatchedScenario subclass"),
        (_declaration(name="has space"), ValueError, "name"),
        (_declaration(name=None), ValueError, "name"),
        (_declaration(name="toy_x", report_group=None), ValueError, "report_group"),
        (_declaration(name="toy_x", report_group="chaser"), ValueError, "report_group"),
        (_declaration(name="toy_x", drawing="no_colon"), ValueError, "drawing"),
        (_declaration(name="rover_tower"), ValueError, "already registered"),
        (
            _declaration(name="toy_x", __init__=lambda self, n_runners, episode_length=5: None),
            ValueError,
            "n_runners",
        ),
        (
            _declaration(name="toy_x", __init__=lambda self, n_runners=2: None),
            ValueError,
            "episode_length",
        ),
        (
            _declaration(name="toy_x", __init__=lambda self, episode_length=5: None),
            ValueError,
            "not set",
        ),
    ],
)
def test_registration_refuses_bad_declarations(cls, error, message):
    with pytest.raises(error, match=message):
        register_scenario(cls)
    assert tuple(envs.ENV_NAMES) == BUILTIN


def test_builtin_declarations():
    assert tuple(envs.ENV_NAMES) == BUILTIN == envs.parallel_env.ENV_NAMES
    assert {n: scenario_defaults(n)["report_group"] for n in BUILTIN} == {
        "rover_tower": "rover",
        "treasure_collection": "collector",
        "grouped_treasure_collection": "collector",
    }
    assert [scenario_defaults(n)["episode_length"] for n in BUILTIN] == [25, 100, 100]
    assert scenario_options("treasure_collection") == {
        "n_collectors": 6,
        "n_deposits": 2,
        "n_treasures": 6,
    }
    assert (
        attention_ground_truth("treasure_collection", {"collector": np.zeros((1, 6, 86))}) is None
    )


def test_ground_truth_takes_the_scenario_options():
    env = make_env("grouped_treasure_collection", n_teams=3)
    obs, _ = env.reset(seed=2)
    groups = env.scenario.groups
    by_group = {g: np.stack([obs[a] for a in names])[None] for g, names in groups.items()}
    state = env.scenario.new_state(1)
    env.scenario.set_world_state(state, 0, env.world_state())
    rel = attention_ground_truth("grouped_treasure_collection", by_group, n_teams=3)
    assert rel.shape == (1, 12, 12) and (rel == env.scenario.relevance(state)).all()


# ---- step 4: conf/env/<name>.yaml -----------------------------------------------------------


def _builtin_names() -> list[str]:
    """The registered scenarios defined in the ``envs`` package."""
    return [n for n, cls in envs.SCENARIOS.items() if cls.__module__.split(".")[0] == "envs"]


@pytest.mark.parametrize("name", _builtin_names())
def test_conf_env_yaml_agrees_with_the_scenario(name):
    path = CONF_ENV / f"{name}.yaml"
    assert path.is_file(), f"a built-in scenario needs conf/env/{name}.yaml"
    cfg = OmegaConf.load(path)
    assert set(cfg) - {"defaults"} == YAML_KEYS
    assert cfg.name == path.stem
    defaults = scenario_defaults(name)
    assert cfg.episode_length == defaults["episode_length"]
    assert cfg.report_group == defaults["report_group"]
    assert cfg.backend in BACKENDS
    assert set(cfg.options) <= set(scenario_options(name))


def test_every_conf_env_yaml_is_a_builtin_scenario_or_a_pettingzoo_or_vmas_preset():
    foreign = ("pettingzoo", "vmas")
    scenarios = [p.stem for p in CONF_ENV.glob("*.yaml") if OmegaConf.load(p).name not in foreign]
    assert sorted(scenarios) == sorted(_builtin_names())


def test_the_envs_package_imports_no_module_of_the_plugin():
    """``envs`` is the paper's environments and the foreign-env routes: it stands alone, and
    the plugin (``torchrl_sparse_attn``) never enters through it."""
    import subprocess
    import sys

    code = (
        "import sys, importlib, pkgutil, envs\n"
        "for m in pkgutil.iter_modules(envs.__path__):\n"
        "    importlib.import_module('envs.' + m.name)\n"
        "bad = sorted(n for n in sys.modules if n.split('.')[0] == 'torchrl_sparse_attn')\n"
        "print(bad)\n"
        "assert not bad, bad\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-2000:]

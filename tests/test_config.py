"""The config's defaults have one source, and the extension points work through the config.

- Every library default that a config key also sets equals the schema's default (so a value
  changed in one place and not the other fails here), and the YAML presets restate none.
- CONTRIBUTING.md's "add a normalizer" and "add a logger" steps, followed as written from a
  plugin module outside the package, train ``experiment=smoke`` through the config.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import inspect
import os
import sys
import textwrap

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from torchrl_sparse_attn import MAACActor, MAACLoss, SparseAttentionCritic
from torchrl_sparse_attn.normalizers import normalizer_names, unregister_normalizer
from torchrl_sparse_attn.training.config import (
    AlgoConfig,
    AttentionConfig,
    ConfigError,
    EnvConfig,
    ExperimentConfig,
    TrainConfig,
    register_configs,
    validate_config,
)
from torchrl_sparse_attn.training.logger import LOGGERS
from torchrl_sparse_attn.training.schedule import MAACSchedule
from torchrl_sparse_attn.training.trainer import Intervals, MAACTrainer
from torchrl_sparse_attn.updater import MAACOptimConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONF = os.path.join(ROOT, "conf")


def _defaults(fn) -> dict:
    return {
        k: p.default
        for k, p in inspect.signature(fn).parameters.items()
        if p.default is not inspect.Parameter.empty
    }


def _compose(overrides):
    register_configs()
    with initialize_config_dir(CONF, version_base="1.3"):
        return compose("config", overrides=overrides)


def test_library_defaults_equal_the_schema_defaults():
    algo, attn, exp = AlgoConfig(), AttentionConfig(), ExperimentConfig()
    optim = MAACOptimConfig()
    for f in dataclasses.fields(MAACOptimConfig):
        owner = attn if f.name == "gamma_lr" else algo  # a learned γ's rate lives with attn
        assert getattr(optim, f.name) == getattr(owner, f.name), f.name
    sched = _defaults(MAACSchedule)
    for key in ("steps_per_update", "num_updates", "batch_size"):
        assert sched[key] == getattr(algo, key), key
    critic = _defaults(SparseAttentionCritic.__init__)
    assert critic["hidden_dim"] == algo.critic_hidden_dim
    assert critic["n_heads"] == algo.attention_heads
    assert critic["input_norm"] == algo.input_norm
    assert critic["share_params"] == algo.share_critic_params
    assert critic["normalizer"] == attn.normalizer and critic["gamma"] == attn.gamma
    for key in ("learn_gamma", "gamma_min", "gamma_max"):
        assert critic[key] == getattr(attn, key), key
    actor = _defaults(MAACActor.__init__)
    assert actor["hidden_dim"] == algo.policy_hidden_dim
    assert actor["input_norm"] == algo.input_norm
    assert actor["share_params"] == algo.share_policy_params
    loss = _defaults(MAACLoss.__init__)
    for key in ("alpha", "attention_reg", "policy_logit_reg"):
        assert loss[key] == getattr(algo, key), key
    trainer = _defaults(MAACTrainer.__init__)
    assert trainer["buffer_size"] == algo.buffer_size
    assert trainer["standardize_rewards"] == algo.standardize_rewards
    intervals = {f.name: f.default for f in dataclasses.fields(Intervals)}
    for f in dataclasses.fields(ExperimentConfig):
        for defaults in (trainer, intervals):
            if f.name in defaults:
                assert defaults[f.name] == getattr(exp, f.name), f.name
    assert {"eval_every_episodes", "checkpoint_every_updates"} <= set(intervals)


_GROUP_SCHEMAS = {
    "env": EnvConfig,
    "attn": AttentionConfig,
    "algo": AlgoConfig,
    "experiment": ExperimentConfig,
}


def _schema_default(key: str):
    group, _, rest = key.partition(".")
    if group in _GROUP_SCHEMAS:
        node, key = OmegaConf.structured(_GROUP_SCHEMAS[group]), rest
    else:
        node = OmegaConf.structured(TrainConfig)
    return OmegaConf.select(node, key, throw_on_missing=False)


@pytest.mark.parametrize("group", ["algo", "attn", "experiment"])
def test_presets_restate_no_schema_default(group):
    """A preset lists what it changes; the values themselves live in the schema only."""
    folder = os.path.join(CONF, group)
    for name in sorted(os.listdir(folder)):
        data = OmegaConf.to_container(OmegaConf.load(os.path.join(folder, name)))
        data.pop("defaults", None)
        scope = "" if "@package _global_" in open(os.path.join(folder, name)).read() else group
        flat = {}

        def walk(d, prefix):
            for k, v in d.items():
                key = f"{prefix}.{k}" if prefix else k
                if isinstance(v, dict) and v:
                    walk(v, key)
                elif not isinstance(v, dict):
                    flat[key] = v

        walk(data, scope)
        for key, value in flat.items():
            if key == "attn.normalizer":  # what names the preset
                continue
            default = _schema_default(key)
            if default is None or isinstance(default, str) and default == "???":
                continue
            assert value != default, f"conf/{group}/{name}: {key}={value!r} is the schema default"


def test_the_root_config_restates_no_schema_default():
    data = OmegaConf.to_container(OmegaConf.load(os.path.join(CONF, "config.yaml")))
    assert set(data) == {"defaults", "hydra"}, sorted(data)
    cfg = _compose([])
    top = {f.name: getattr(TrainConfig(), f.name) for f in dataclasses.fields(TrainConfig)}
    for key, default in top.items():
        if key not in _GROUP_SCHEMAS:
            assert cfg[key] == default, key


def test_paper_preset_is_the_schema():
    cfg = _compose(["experiment=paper"])
    assert OmegaConf.to_container(cfg.algo) == dataclasses.asdict(AlgoConfig())
    assert OmegaConf.to_container(cfg.experiment) == dataclasses.asdict(ExperimentConfig())


def test_every_builtin_normalizer_has_a_preset():
    presets = {os.path.splitext(n)[0] for n in os.listdir(os.path.join(CONF, "attn"))}
    assert set(normalizer_names()) <= presets
    for name in presets:
        assert OmegaConf.load(os.path.join(CONF, "attn", f"{name}.yaml")).normalizer == name


@pytest.mark.parametrize(
    "overrides,needle",
    [
        (["attn.normalizer=gauss"], "attn.normalizer='gauss'"),
        (["attn=softmax", "+attn.options.gamma=0.5"], "does not take"),
        (["attn=sparsemax", "+attn.options.gamma=-1"], "gamma"),
        (["loggers=[csv,nope]"], "nope"),
        (["env.name=atlantis"], "env.name='atlantis'"),
        (["plugins=[no_such_module_xyz]"], "no_such_module_xyz"),
        (["precision=fp16"], "precision='fp16' is invalid"),
        (["cuda_graph=true"], "cuda_graph=true needs device=cuda"),
    ],
)
def test_registry_backed_keys_are_validated(overrides, needle):
    from envs import ENV_NAMES
    from torchrl_sparse_attn.training.config import import_plugins

    cfg = _compose(overrides)
    with pytest.raises(ConfigError, match=None) as err:
        import_plugins(cfg)
        validate_config(cfg, env_names=ENV_NAMES)
    assert needle in str(err.value)


PLUGIN = '''
"""A toy normalizer and a toy logger, registered the way CONTRIBUTING.md says."""
import torch

from torchrl_sparse_attn.normalizers import masked_softmax, register_normalizer
from torchrl_sparse_attn.training.logger import register_logger

SEEN = []


def tempered_softmax(z, dim=-1, mask=None, temperature=1.0):
    return masked_softmax(z / temperature, dim=dim, mask=mask)


def _check(params):
    t = float(params["temperature"])
    if not t > 0:
        raise ValueError(f"temperature must be > 0, got {t}")
    return {"temperature": t}


register_normalizer(
    "test_tempered", tempered_softmax, params={"temperature": 1.0}, check=_check,
    description="softmax(z / temperature)", overwrite=True,
)


class ListLogger:
    def __init__(self, log_dir):
        self.log_dir = log_dir

    def log_scalar(self, name, value, step=None):
        SEEN.append((name, value, step))


register_logger("test_list", ListLogger, overwrite=True)
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    path = tmp_path / "plugin_dir"
    path.mkdir()
    (path / "toy_plugin_for_tests.py").write_text(textwrap.dedent(PLUGIN))
    monkeypatch.syspath_prepend(str(path))
    yield "toy_plugin_for_tests"
    sys.modules.pop("toy_plugin_for_tests", None)
    if "test_tempered" in normalizer_names():
        unregister_normalizer("test_tempered")
    LOGGERS.pop("test_list", None)


def _train_module():
    spec = importlib.util.spec_from_file_location("train_script", os.path.join(ROOT, "train.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_plugin_normalizer_and_logger_train_through_the_config(plugin, tmp_path):
    cfg = _compose(
        [
            "experiment=smoke",
            "env.backend=vectorized",
            "progress=false",
            f"plugins=[{plugin}]",
            "attn.normalizer=test_tempered",
            "+attn.options.temperature=0.5",
            "loggers=[test_list]",
        ]
    )
    out = str(tmp_path / "run")
    trainer = _train_module().run(cfg, out)
    norm = trainer.critic.module.normalizer
    assert norm.name == "test_tempered" and norm.params == {"temperature": 0.5}
    z = torch.tensor([[1.0, 0.0, -1.0]])
    assert torch.allclose(norm(z), torch.softmax(z / 0.5, -1))
    with open(os.path.join(out, "metrics.csv")) as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["episodes"]) == 16 and int(rows[-1]["updates"]) > 0
    # every attention row is a distribution over the other agents
    assert float(rows[-1]["attn_support/rover"]) == pytest.approx(7.0)
    seen = sys.modules[plugin].SEEN
    assert ("episodes", 16, int(rows[-1]["frames"])) in seen


def test_plugin_options_are_checked_by_the_plugin(plugin):
    from torchrl_sparse_attn.training.config import import_plugins

    cfg = _compose(
        [f"plugins=[{plugin}]", "attn.normalizer=test_tempered", "+attn.options.temperature=-2"]
    )
    import_plugins(cfg)
    with pytest.raises(ConfigError, match="temperature must be > 0"):
        validate_config(cfg)


def test_bf16_is_refused_by_the_config_where_it_is_not_native(monkeypatch):
    from torchrl_sparse_attn import hardware

    monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset({"avx2"}))
    with pytest.raises(ConfigError, match="bf16 matmul is not native"):
        validate_config(_compose(["precision=bf16"]))


def test_the_run_identity_holds_what_differs_from_the_defaults():
    from torchrl_sparse_attn.training.config import run_identity

    base = run_identity(_compose([]))
    assert "seed" not in base and "algo.tau" not in base  # at their defaults: left out
    changed = run_identity(_compose(["seed=3", "algo.tau=0.01", "progress=false"]))
    assert changed["seed"] == 3 and changed["algo.tau"] == 0.01
    assert not any(k.startswith(("progress", "loggers", "num_threads")) for k in changed)
    assert {k: v for k, v in changed.items() if k not in ("seed", "algo.tau")} == base


def test_a_resume_keeps_the_runs_thread_count_unless_the_command_sets_one():
    from torchrl_sparse_attn.training.config import resume_config

    saved = _compose(["num_threads=1", "progress=false", "seed=4"])
    current = _compose(["resume=/runs/a"])
    cfg = resume_config(saved, current, touched=["resume"])
    # resume=<dir> alone: the run's own thread count (bit-exact, no oversubscription)
    assert cfg.num_threads == 1 and cfg.progress is False and cfg.resume == "/runs/a"
    assert cfg.seed == 4
    # a thread count typed now wins: it does not change what the run computes
    typed = resume_config(saved, _compose(["resume=/runs/a", "num_threads=2"]), ["num_threads"])
    assert typed.num_threads == 2
    with pytest.raises(ConfigError, match="seed: 4 .run. vs 5 .now."):
        resume_config(saved, _compose(["resume=/runs/a", "seed=5"]), ["seed"])


def test_resume_and_resume_auto_compare_a_run_with_the_command_by_one_rule(tmp_path):
    """``resume=<dir>`` (the keys typed) and ``resume=auto`` (the whole identity) report the
    same differences, from :func:`run_changes`: a changed key with both values, a shrinking
    budget, and a growing budget as an extension."""
    from omegaconf import OmegaConf

    import train
    from torchrl_sparse_attn.training.config import resume_config, run_changes

    saved = _compose(["seed=4", "algo.tau=0.01", "experiment.episodes=48", "num_threads=1"])
    now = _compose(["seed=5", "algo.tau=0.01", "experiment.episodes=24", "num_threads=2"])
    changed = [
        "experiment.episodes: 48 (run) vs 24 (now): a run's budget can only grow",
        "seed: 4 (run) vs 5 (now)",
    ]
    assert run_changes(saved, now) == (changed, {})
    # the keys a command line typed: only those are compared (num_threads never is)
    typed = ["seed", "experiment.episodes", "num_threads"]
    assert run_changes(saved, now, typed) == (changed, {})
    assert run_changes(saved, now, ["algo.tau"]) == ([], {})
    longer = _compose(["seed=4", "algo.tau=0.01", "experiment.episodes=96"])
    assert run_changes(saved, longer) == ([], {"experiment.episodes": 96})
    with pytest.raises(ConfigError) as typed_error:
        resume_config(saved, now, typed)
    run = tmp_path / "run"
    (run / "checkpoints" / "checkpoint-000000000012").mkdir(parents=True)
    (run / "config.yaml").write_text(OmegaConf.to_yaml(saved, resolve=True))
    with pytest.raises(ConfigError) as auto_error:
        train._decide_auto(now, str(run))
    for error in (typed_error, auto_error):
        assert "; ".join(changed) in str(error.value)


def test_a_learned_gamma_starts_at_attn_gamma_and_gamma_is_given_once():
    """γ has one source, ``attn.gamma``: the normalizer, a learned γ's start and the critic's
    own γ all read it; ``attn.options.gamma`` is refused naming both."""
    from envs.torchrl import make_torchrl_env
    from torchrl_sparse_attn.training.build import build_modules

    env = make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=0)
    cfg = _compose(["attn=sparsemax", "attn.gamma=0.1", "attn.learn_gamma=true"])
    validate_config(cfg)
    _, critic, _ = build_modules(cfg, env)
    assert critic.learns_gamma
    assert torch.allclose(critic.current_gamma(), torch.full((4,), 0.1))
    fixed = _compose(["attn=sparsemax", "attn.gamma=0.1"])
    _, critic, _ = build_modules(fixed, env)
    assert critic.gamma == pytest.approx(0.1) and "gamma=0.1" in repr(critic.module.normalizer)
    with pytest.raises(ConfigError, match=r"attn.options.gamma=0.5: γ is given once"):
        validate_config(_compose(["attn=sparsemax", "attn.gamma=0.1", "+attn.options.gamma=0.5"]))


_TORCHRL_CONFIGS_SCRIPT = r"""
import sys, warnings
warnings.filterwarnings("ignore")
import torchrl.trainers.algorithms.configs  # registers TorchRL's env/pettingzoo and env/vmas
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from torchrl_sparse_attn.training.config import register_configs

register_configs()
with initialize_config_dir(sys.argv[1], version_base="1.3"):
    pz = compose("config", overrides=["env=pettingzoo", "env.factory=a:b", "env.episode_length=5"])
    vm = compose("config", overrides=["env=vmas", "env.scenario=navigation"])
    print(pz.env.name, pz.env.factory, vm.env.name, vm.env.scenario)
    envs = ConfigStore.instance().repo["env"]
    print("torchrl_pettingzoo.yaml" in envs, "torchrl_vmas.yaml" in envs)
"""


def test_torchrl_config_groups_leave_the_projects_env_routes_composing(tmp_path):
    """Importing TorchRL's trainer configs registers env/pettingzoo and env/vmas of its own;
    the project's env=pettingzoo / env=vmas still compose, TorchRL's move beside them."""
    import subprocess
    import sys

    conf = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
    proc = subprocess.run(
        [sys.executable, "-c", _TORCHRL_CONFIGS_SCRIPT, conf],
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split() == ["pettingzoo", "a:b", "vmas", "navigation", "True", "True"]


def test_the_runs_objects_are_target_configs_derived_from_one_key_each():
    """``critic``, ``actor``, ``loss``, ``updater``, ``evaluator`` and ``trainer`` are
    ``_target_`` nodes whose values interpolate the keys a user sets; instantiating them builds
    the run; setting a derived value directly is refused, naming the key to set."""
    from hydra.utils import instantiate

    from torchrl_sparse_attn.training.schedule import MAACSchedule

    cfg = _compose(["attn=sparsemax", "attn.gamma=0.1", "algo.batch_size=64"])
    validate_config(cfg)
    assert cfg.critic._target_.endswith("SparseAttentionCritic.from_env")
    assert OmegaConf.is_interpolation(cfg.critic, "gamma") and cfg.critic.gamma == 0.1
    schedule = instantiate(cfg.trainer.schedule)
    assert isinstance(schedule, MAACSchedule) and schedule.batch_size == 64
    optim = instantiate(cfg.updater.optim)
    assert isinstance(optim, MAACOptimConfig) and optim.tau == cfg.algo.tau
    with pytest.raises(
        ConfigError, match="critic.hidden_dim is derived from algo.critic_hidden_dim"
    ):
        validate_config(_compose(["critic.hidden_dim=64"]))
    with pytest.raises(ConfigError, match="trainer.schedule.batch_size is derived from algo"):
        validate_config(_compose(["trainer.schedule.batch_size=8"]))
    # the derived nodes stay out of the run's fingerprint: their sources are in it
    from torchrl_sparse_attn.training.config import TARGETS, run_identity

    assert not any(k.split(".")[0] in TARGETS for k in run_identity(cfg))


def test_a_second_episode_length_for_a_pettingzoo_factory_is_refused():
    cfg = _compose(
        ["env=pettingzoo", "env.factory=a:b", "env.episode_length=10", "+env.kwargs.max_cycles=25"]
    )
    with pytest.raises(ConfigError, match="env.kwargs.max_cycles=25 and env.episode_length=10"):
        validate_config(cfg)


def test_every_arm_names_itself_and_sets_only_attention(tmp_path):
    """conf/arm/ is the registry of the comparisons' arms: each file's ``arm`` is its name and
    it sets attn.* only; a file naming another arm is refused."""
    from torchrl_sparse_attn.training.config import check_arm, load_arms

    conf = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
    arms = load_arms(conf)
    assert {"softmax", "sparsemax-g1", "sparsemax-g0.1", "sparsemax-g0.01"} <= set(arms)
    for name in arms:
        node = OmegaConf.load(os.path.join(conf, "arm", f"{name}.yaml"))
        assert set(node) == {"arm", "attn"}, name
        cfg = _compose([f"arm={name}", "attn.gamma_anneal_episodes=10"])
        assert cfg.arm == name
        check_arm(cfg, arms)
    bad = tmp_path / "arm"
    bad.mkdir()
    (bad / "mine.yaml").write_text("arm: yours\nattn:\n  normalizer: softmax\n")
    with pytest.raises(ConfigError, match="arm='yours', expected its file's name 'mine'"):
        load_arms(str(tmp_path))


@pytest.mark.parametrize(
    "overrides,needle",
    [
        (
            ["env.workers=5"],
            r"env.workers=5 must divide env.num_envs=12 into equal shares: expected one of "
            r"\[1, 2, 3, 4, 6, 12\]",
        ),
        (["env.workers=0"], "env.workers=0 must divide"),
        (["env.backend=vectorized", "env.workers=2"], "env.backend=vectorized steps all worlds"),
        (
            ["env.workers=2", "env.mp_start_method=thread"],
            "env.mp_start_method='thread' is unknown",
        ),
        (["env.mp_start_method=fork"], r"needs worker processes \(env.workers > 1\)"),
        (["collector.backend=mpi"], "collector.backend='mpi' is unknown: expected one of"),
        (["collector.backend=ray", "collector.workers=5"], "collector.workers=5 must divide"),
        (["collector.backend=ray", "env.workers=2"], "the Ray workers step the worlds"),
    ],
)
def test_the_collection_keys_are_validated_in_one_line(overrides, needle):
    with pytest.raises(ConfigError, match=needle):
        validate_config(_compose(overrides))


def test_worker_processes_leave_the_run_identity_and_may_change_on_resume():
    from torchrl_sparse_attn.training.config import resume_config, run_identity

    saved = _compose(["env=simple_spread", "env.workers=2", "env.mp_start_method=fork"])
    assert run_identity(saved) == run_identity(_compose(["env=simple_spread"]))
    current = _compose(["resume=/runs/a", "env.workers=4"])
    cfg = resume_config(saved, current, touched=["resume", "env.workers"])
    assert cfg.env.workers == 4 and cfg.env.mp_start_method == "fork"
    kept = resume_config(saved, _compose(["resume=/runs/a"]), touched=["resume"])
    assert kept.env.workers == 2
    # Ray collection draws the actions in its workers: another run
    assert run_identity(_compose(["collector.backend=ray"]))["collector.backend"] == "ray"

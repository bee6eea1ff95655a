"""Train MAAC / SparseMAAC on the paper's environments.

    python train.py env=rover_tower attn=sparsemax attn.gamma=0.01
    python train.py -m seed=0,1,2 attn.gamma=1,0.1,0.01 attn=sparsemax
    python train.py experiment=quick
    python train.py resume=<run dir>          # the run's own config, from its config.yaml

A configuration error is one line, ``error: ...`` (exit code 2), before anything is written.

This script only composes library pieces: the environments (``envs``), the modules, loss,
optimizer settings and schedule built from the config (:mod:`torchrl_sparse_attn.training.build`),
and :class:`~torchrl_sparse_attn.training.trainer.MAACTrainer`, which runs MAAC's schedule.
Outputs go to Hydra's run directory: ``config.yaml`` (resolved), ``metrics.csv``, TorchRL logger
files, ``attention/``, ``checkpoints/``, ``final_model.pt`` and ``commits.txt`` (the commit of
the code, per start or resume).
"""

from __future__ import annotations

import gc
import io
import json
import os
import sys
import warnings

import hydra
from omegaconf import DictConfig, OmegaConf

from torchrl_sparse_attn.training.checkpoint import CheckpointError
from torchrl_sparse_attn.training.config import (
    FOREIGN_PETTINGZOO,
    FOREIGN_VMAS,
    RESUME_AUTO,
    ConfigError,
    check_arm,
    import_plugins,
    load_arms,
    register_configs,
    resume_config,
    run_changes,
    run_identity,
    validate_config,
)
from torchrl_sparse_attn.training.run_lock import RunLock, RunLockedError

CONF = os.path.join(os.path.dirname(os.path.abspath(__file__)), "conf")
register_configs()
#: set by cli() once every job of a multirun has been checked (and its errors printed)
_CHECKED_BEFORE_THE_SWEEP = False
warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")


def _threads(cfg: DictConfig) -> int:
    """Torch threads for this job: explicit, or the cores shared by the jobs running at once."""
    if cfg.num_threads:
        return int(cfg.num_threads)
    if hasattr(os, "sched_getaffinity"):
        cores = len(os.sched_getaffinity(0))
    else:
        cores = os.cpu_count() or 1
    jobs = 1
    try:
        from hydra.core.hydra_config import HydraConfig

        launcher = HydraConfig.get().launcher
        n_jobs = launcher.get("n_jobs", None)
        if n_jobs is not None:
            jobs = cores if int(n_jobs) < 0 else int(n_jobs)
        ray = launcher.get("ray", None)
        if ray is not None:  # Hydra's Ray launcher: the CPUs Ray gives each job (1 unless set)
            return max(1, int(ray.get("remote", {}).get("num_cpus", 1)))
    except ValueError:  # not running under Hydra
        pass
    return max(1, cores // max(1, jobs))


def check_config(cfg: DictConfig) -> None:
    """Plugins imported, then every constraint of the config checked (names from registries),
    then a foreign env probed: its factory, its spaces and its replay memory."""
    from envs import ENV_NAMES

    import_plugins(cfg)
    scenarios = None
    if cfg.env.name == FOREIGN_VMAS:
        from envs.vmas import vmas_scenarios

        try:
            scenarios = vmas_scenarios()
        except ImportError as err:
            raise ConfigError(str(err)) from err
    validate_config(cfg, env_names=ENV_NAMES, vmas_scenarios=scenarios)
    check_arm(cfg, load_arms(CONF))
    probe_env(cfg)


def probe_env(cfg: DictConfig) -> None:
    """Builds one world of a PettingZoo or VMAS env as the run would and checks that MAAC can
    train on it (:func:`torchrl_sparse_attn.specs.check_env`, ``algo.action_kind``).

    Raises:
        ConfigError: one line: a factory that cannot be imported or is no callable, an env
            whose spaces MAAC cannot take, a replay buffer larger than the machine's memory.
    """
    kind = cfg.algo.get("action_kind", "auto")
    if cfg.env.name not in (FOREIGN_PETTINGZOO, FOREIGN_VMAS):
        # the registry's own scenarios: discrete actions, flat and small observations
        _check_kind(cfg, "discrete")
        return
    from torchrl_sparse_attn.specs import check_env
    from torchrl_sparse_attn.training.build import check_action_kind

    env = None
    try:
        env = _world_env(cfg, num_envs=1, seed=cfg.seed)
        specs = check_env(env, buffer_size=int(cfg.algo.buffer_size))
        check_action_kind(env, kind)
        _check_kind(cfg, "continuous" if any(s.continuous for s in specs.values()) else "discrete")
    except ConfigError:
        raise
    except (ValueError, TypeError, ImportError) as err:
        raise ConfigError(str(err).splitlines()[0] if str(err) else repr(err)) from err
    finally:
        if env is not None:
            try:
                env.close()
            except Exception:  # a probe that never started has nothing to close
                pass


def _check_kind(cfg: DictConfig, has: str) -> None:
    """``algo.action_kind`` and a learned temperature against the env's kind of actions."""
    kind = cfg.algo.get("action_kind", "auto")
    if kind not in ("auto", has):
        raise ConfigError(
            f"algo.action_kind={kind} but env.name={cfg.env.name} has {has} actions: use "
            f"algo.action_kind=auto (algo=maac) or an env with {kind} actions"
            + (" (VMAS: env.continuous_actions=true)" if cfg.env.name == FOREIGN_VMAS else "")
        )
    if has == "discrete" and cfg.algo.get("learn_alpha", False):
        raise ConfigError(
            f"algo.learn_alpha=true tunes continuous policies, and env.name={cfg.env.name} has "
            "discrete actions: use algo=maac"
        )


def _world_env(
    cfg: DictConfig, num_envs: int, seed: int, device: str = "cpu", workers: bool = False
):
    """``num_envs`` worlds of a PettingZoo or VMAS env, observations flattened, rounds kept
    synchronous (a world that ends early waits, SynchronousEpisodes); with ``workers``, the
    PettingZoo worlds in ``env.workers`` processes."""
    from torchrl.envs import Compose, TransformedEnv

    from torchrl_sparse_attn.transforms import FlattenAgentObservations, SynchronousEpisodes

    e = cfg.env
    kwargs = OmegaConf.to_container(e.kwargs, resolve=True)
    if e.name == FOREIGN_PETTINGZOO:
        from envs.external import make_pettingzoo_env

        group_map = OmegaConf.to_container(e.group_map, resolve=True) or None
        base = make_pettingzoo_env(
            e.factory,
            kwargs=kwargs,
            group_map=group_map,
            num_envs=num_envs,
            seed=seed,
            device=device,
            # the episode length once: a factory with PettingZoo's max_cycles gets it
            episode_length=e.episode_length,
            **(_worker_options(cfg) if workers else {}),
        )
        # PettingZoo worlds that end before the round (SISL pursuit's caught evaders) wait
        synchronous = SynchronousEpisodes(e.episode_length, group_done=True)
    else:
        from envs.vmas import make_vmas_env

        base = make_vmas_env(
            e.scenario,
            num_envs=num_envs,
            seed=seed,
            device=e.device,
            kwargs=kwargs,
            continuous_actions=bool(e.get("continuous_actions", False)),
        )
        synchronous = SynchronousEpisodes(e.episode_length)
    flatten = FlattenAgentObservations.from_env(base)
    transforms = [synchronous] if flatten is None else [flatten, synchronous]
    # worlds in worker processes are an env of their own (their batch merged by a transform
    # that the transforms here must not join: they read the merged batch)
    return TransformedEnv(base, Compose(*transforms), auto_unwrap=False)


def _worker_options(cfg: DictConfig) -> dict:
    """``env.workers`` and ``env.mp_start_method`` as the env builders take them."""
    return {"workers": int(cfg.env.workers), "mp_start_method": cfg.env.mp_start_method}


def collection_env(cfg: DictConfig, num_envs: int, seed: int, workers: bool = True):
    """``num_envs`` worlds of the run's env as the trainer collects from them, world ``k``
    seeded ``seed + 1000 k`` (with ``workers``, in ``env.workers`` processes)."""
    from envs.torchrl import make_torchrl_env

    if cfg.env.name in (FOREIGN_PETTINGZOO, FOREIGN_VMAS):
        # any PettingZoo env by import path, or a VMAS scenario (all worlds in one batch); its
        # worlds end when the env says so, MAAC's rounds end together every episode_length
        # steps and a world that ended early waits (SynchronousEpisodes); observations of any
        # shape are flattened for the networks (FlattenAgentObservations)
        return _world_env(cfg, num_envs, seed, workers=workers)
    options = dict(cfg.env.options)
    options["max_cycles"] = cfg.env.episode_length
    processes = workers and cfg.env.backend.value == "pettingzoo"
    return make_torchrl_env(
        cfg.env.name,
        num_envs=num_envs,
        backend=cfg.env.backend.value,
        seed=seed,
        **(_worker_options(cfg) if processes else {}),
        **options,
    )


def ray_share(cfg: DictConfig, share: int):
    """The ``share``-th Ray worker's worlds (``collector.backend=ray``): worlds
    ``share · m .. (share + 1) · m - 1`` of the run's ``m · collector.workers``, seeded as
    in the one-process env."""
    worlds = cfg.env.num_envs // cfg.collector.workers
    return collection_env(cfg, worlds, cfg.seed + 1000 * worlds * share, workers=False)


def ray_collection(cfg: DictConfig):
    """``collector.backend=ray``: the trainer's :class:`RayCollection`; else ``None``."""
    if cfg.collector.backend != "ray":
        return None
    import functools

    from torchrl_sparse_attn.training.collection import RayCollection

    return RayCollection(
        functools.partial(ray_share, cfg), workers=int(cfg.collector.workers), seed=cfg.seed
    )


def make_envs(cfg: DictConfig):
    """The collection env (``env.num_envs`` worlds) and the evaluation env of a run."""
    from envs.torchrl import make_torchrl_env

    env = collection_env(cfg, cfg.env.num_envs, cfg.seed)
    if cfg.env.name in (FOREIGN_PETTINGZOO, FOREIGN_VMAS):
        eval_env = _world_env(
            cfg, cfg.experiment.eval_episodes, cfg.seed + 100_003, device=cfg.device
        )
        return env, eval_env

    options = dict(cfg.env.options)
    options["max_cycles"] = cfg.env.episode_length
    # Evaluation always uses the vectorized backend: identical dynamics, no effect on training
    # streams; its tensors live on the learner's device since env.rollout moves nothing.
    eval_env = make_torchrl_env(
        cfg.env.name,
        num_envs=cfg.experiment.eval_episodes,
        backend="vectorized",
        seed=cfg.seed + 100_003,
        device=cfg.device,
        **options,
    )
    return env, eval_env


def run(cfg: DictConfig, out_dir: str):
    """Builds everything from ``cfg`` and trains; returns the finished trainer."""
    check_config(cfg)
    from torchrl_sparse_attn.training.run_commits import record_commit

    # the code that trains the run, one line per start or resume: evidence of what ran
    record_commit(out_dir, repo=os.path.dirname(os.path.abspath(__file__)))
    import numpy as np
    import torch
    from hydra.utils import instantiate

    from envs.torchrl import env_rng_state, set_env_rng_state
    from torchrl_sparse_attn.training.build import (
        build_modules,
        build_updater,
        gamma_schedule_from_config,
    )
    from torchrl_sparse_attn.training.checkpoint import (
        DiskFullError,
        atomic_write_bytes,
        config_fingerprint,
    )
    from torchrl_sparse_attn.training.logger import make_loggers

    torch.set_num_threads(_threads(cfg))
    if cfg.keep_freed_memory:
        from torchrl_sparse_attn.allocator import keep_freed_memory

        keep_freed_memory()
    # Subnormal floats (softmax attention weights that sharpen as training goes on) slow CPU
    # matmuls several-fold: a Rover-Tower softmax run slowed 4x after 2,500 episodes. Flushing
    # them to zero changes only values below 1.2e-38.
    torch.set_flush_denormal(True)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)

    env, eval_env = make_envs(cfg)
    # the config's _target_ nodes (critic, actor, loss, updater, evaluator, trainer), each value
    # from the one key a user sets
    actor, critic, loss = build_modules(cfg, env)
    identity = run_identity(cfg)
    # partial: the runtime objects below are passed as they are, not instantiated again
    make_trainer = instantiate(cfg.trainer, _partial_=True, _convert_="all")
    collection = ray_collection(cfg)
    trainer = make_trainer(
        env=env,
        loss=loss,
        updater=build_updater(cfg, loss),
        evaluator=instantiate(cfg.evaluator, eval_env, actor, loss, _convert_="all"),
        out_dir=out_dir,
        loggers=make_loggers(cfg.loggers, out_dir),
        fingerprint=config_fingerprint(json.dumps(identity, sort_keys=True, default=str)),
        run_config=OmegaConf.to_container(cfg, resolve=True, enum_to_str=True),
        # Ray workers keep their worlds' streams: a checkpoint cannot hold them
        env_streams=None if collection is not None else (env_rng_state, set_env_rng_state),
        gamma_schedule=gamma_schedule_from_config(cfg),
        collection=collection,
    )
    for hook in cfg.hooks:
        trainer.register_op(hook.stage, _import_hook(hook.fn)(trainer))
    _warn_about_the_budget(cfg, trainer.schedule)
    if cfg.resume:
        trainer.resume()

    # Slurm's warning before the time limit (submitit asks for SIGUSR2): the run stops at the next
    # episode boundary after a checkpoint there, then the handler that was installed before
    # (submitit's, which requeues the job) runs; it is chained, never replaced
    preemption = _Preemption(trainer)
    try:
        # the first Ctrl-C (or SIGTERM) stops at the next episode boundary, after a
        # checkpoint there; a second one interrupts at once
        with trainer.stop_on_signal(), preemption:
            row = trainer.train()
    except KeyboardInterrupt:
        _report_interrupt(trainer, out_dir)
        raise SystemExit(130) from None
    except DiskFullError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(1) from None
    if not trainer.finished:
        _report_interrupt(trainer, out_dir)
        preemption.hand_over()
        raise SystemExit(130)
    final = io.BytesIO()
    torch.save(
        {
            "actor": actor.state_dict(),
            "critic": critic.state_dict(),
            # a scheduled γ is a function of the episodes trained: what a reload needs to use it
            "episodes": int(trainer.counters["episodes"]),
            # plain data only (enums as their names): loadable with weights_only=True
            "config": OmegaConf.to_container(cfg, resolve=True, enum_to_str=True),
        },
        final,
    )
    atomic_write_bytes(os.path.join(out_dir, "final_model.pt"), final.getvalue())
    # the collector closed the training env when it shut down
    eval_env.close()
    keys = ("train_return", "eval_greedy_return", "eval_sampled_return")
    summary = ", ".join(f"{k}={row[k]:.3f}" for k in keys if k in row)
    c = trainer.counters
    print(
        f"done: {c['episodes']} episodes, {c['transitions']} frames, {c['updates']} updates in "
        f"{c['wall_time']:.1f} s ({c['transitions'] / max(c['wall_time'], 1e-9):.0f} frames/s); "
        f"{summary}; outputs in {out_dir}",
        flush=True,
    )
    return trainer


class _Preemption:
    """SIGUSR2 (a cluster's warning before preemption or the time limit) as a stop request at
    the next episode boundary; the handler it displaced runs once the checkpoint is written."""

    def __init__(self, trainer) -> None:
        self.trainer = trainer
        self.previous = None
        self.received = False

    def __enter__(self):
        import signal

        self.previous = signal.signal(signal.SIGUSR2, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        self.received = True
        self.frame = frame
        self.trainer.request_stop("SIGUSR2")

    def __exit__(self, *exc) -> None:
        import signal

        signal.signal(signal.SIGUSR2, self.previous or signal.SIG_DFL)

    def hand_over(self) -> None:
        """After the checkpoint: the displaced handler (submitit requeues the job there)."""
        import signal

        if self.received and callable(self.previous):
            print("preempted (SIGUSR2): checkpoint written, handing over", file=sys.stderr)
            self.previous(signal.SIGUSR2, self.frame)


def _import_hook(path: str):
    """``module:function``, a function of the trainer returning the hook to register."""
    import importlib

    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def _report_interrupt(trainer, out_dir: str) -> None:
    last = trainer.last_checkpoint
    where = (
        f"last checkpoint {trainer.checkpointer.latest()} (episode {last}); resume with: "
        f"python train.py resume={out_dir}"
        if last is not None
        else "no checkpoint was written yet: nothing to resume"
    )
    print(f"interrupted at episode {trainer.counters['episodes']}: {where}", file=sys.stderr)


def _warn_about_the_budget(cfg: DictConfig, schedule) -> None:
    """One line each when the budget rounds up or gives no update at all."""
    counts = schedule.counts()
    if counts["episodes"] != cfg.experiment.episodes:
        print(
            f"warning: experiment.episodes={cfg.experiment.episodes} rounds up to "
            f"{counts['episodes']} (synchronous rounds of env.num_envs={cfg.env.num_envs} worlds)",
            file=sys.stderr,
        )
    if counts["updates"] == 0:
        print(
            f"warning: experiment.episodes={cfg.experiment.episodes} gives no update: "
            f"{counts['transitions']} transitions in all, and updates start once the buffer "
            f"holds algo.batch_size={cfg.algo.batch_size}",
            file=sys.stderr,
        )


def _compose(overrides: list[str], hydra_node: bool = False) -> DictConfig:
    from hydra import compose, initialize_config_dir

    register_configs()
    with initialize_config_dir(CONF, version_base="1.3"):
        return compose("config", overrides=overrides, return_hydra_config=hydra_node)


def _touched_keys(overrides: list[str]) -> list[str]:
    """The dotted keys the overrides set: their own, and the leaves a preset they pick sets."""
    from torchrl_sparse_attn.training.config import leaf_values

    keys = [o.split("=", 1)[0].lstrip("+~") for o in overrides]
    base, now = leaf_values(_compose([])), leaf_values(_compose(overrides))
    changed = [k for k in set(base) | set(now) if base.get(k) != now.get(k)]
    leaves = [leaf for k in keys for leaf in now if leaf == k or leaf.startswith(k + ".")]
    return sorted(set(keys) | set(changed) | set(leaves))


def _resume(resume_dir: str, overrides: list[str]) -> None:
    """``resume=<dir>``: the run's own config, checked against the overrides typed now."""
    saved_path = os.path.join(resume_dir, "config.yaml")
    if not os.path.isfile(saved_path):
        raise ConfigError(f"resume={resume_dir}: not a run directory (it has no config.yaml)")
    others = [o for o in overrides if not o.startswith("resume=")]
    current = _compose(others + [f"resume={resume_dir}"])
    # one process trains a run: a second one refuses before it touches anything
    with RunLock(resume_dir):
        saved = OmegaConf.load(saved_path)
        cfg = resume_config(saved, current, _touched_keys(others))
        check_config(cfg)
        if cfg.experiment.episodes != saved.experiment.episodes:  # the budget extended
            from torchrl_sparse_attn.training.checkpoint import atomic_write_bytes

            atomic_write_bytes(saved_path, OmegaConf.to_yaml(cfg, resolve=True).encode())
        run(cfg, resume_dir)


def _one_line(err: Exception) -> str:
    """Hydra's composition error as one line: what failed, why, and the valid choices."""
    lines = str(err).splitlines()
    text = lines[0].rstrip(".")
    if err.__cause__ is not None:
        text += ": " + str(err.__cause__).splitlines()[0]
    options = []
    for line in lines[1:]:
        if line.startswith("Config search path"):
            break
        if line.startswith("\t") and not line.strip().endswith("_schema"):
            options.append(line.strip())
    if options:
        text += f"; available: {', '.join(options)}"
    return text


#: the sweepers whose jobs train.py expands to check them before a multirun starts
_BASIC_SWEEPER = "hydra._internal.core_plugins.basic_sweeper.BasicSweeper"
_GRIDS_SWEEPER = "hydra_plugins.maac_grids_sweeper.grids_sweeper.GridsSweeper"


def _sweep_jobs(overrides: list[str]) -> list[list[str]] | None:
    """The overrides of every job of a multirun, as its sweeper expands them: Hydra's basic
    sweeper or the grids of ``hydra/sweeper=grids`` (a sweep config's ``hydra.sweeper.params``
    and the command line's overrides). None under another sweeper, which may expand a sweep
    its own way."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    parsed = parser.parse_overrides(overrides)
    # the sweeper and its params, from the config the sweep's fixed overrides compose
    primary = _compose([o.input_line for o in parsed if not o.is_sweep_override()], True)
    sweeper = primary.hydra.sweeper
    arguments = [o for o in parsed if not o.is_hydra_override()]
    target = sweeper.get("_target_")
    if target == _GRIDS_SWEEPER:
        from hydra_plugins.maac_grids_sweeper.grids_sweeper import grid_jobs, grids_of

        return grid_jobs(grids_of(sweeper.params), arguments, parser)
    if target != _BASIC_SWEEPER:
        return None
    params = [f"{k}={v}" for k, v in (sweeper.get("params") or {}).items()]
    batches = BasicSweeper.split_arguments(
        parser.parse_overrides(params) + arguments, max_batch_size=None
    )
    return [job for batch in batches for job in batch]


def _check_jobs(overrides: list[str]) -> tuple[int, int]:
    """Checks every job of a multirun before Hydra writes anything; one line per failing job.

    Returns ``(failed, jobs)``. Under another sweeper than Hydra's basic one or the grids
    (which may expand a sweep their own way) nothing is checked here: each job checks itself
    in :func:`main`.
    """
    jobs = _sweep_jobs(overrides)
    if jobs is None:
        return 0, 0
    failed = 0
    for number, job in enumerate(jobs):
        try:
            check_config(_compose(job))
        except (ConfigError, CheckpointError) as err:
            failed += 1
            label = f"job #{number} ({' '.join(job)}): " if len(jobs) > 1 else ""
            print(f"error: {label}{str(err).splitlines()[0]}", file=sys.stderr)
    return failed, len(jobs)


def cli(argv: list[str]) -> int:
    """train.py's entry point: checks first (one line per error, nothing written), then runs.

    ``resume=<dir>`` runs in place, with the run's own config (no new output directory);
    anything else goes to Hydra (run or multirun directories, sweeps, launchers). Every job of
    a multirun is checked before Hydra starts: when all fail nothing is written (exit code 2);
    otherwise the jobs that pass run, the failing ones are skipped, and the exit code is 2.
    """
    global _CHECKED_BEFORE_THE_SWEEP
    overrides = [a for a in argv if not a.startswith("-")]
    flags = [a for a in argv if a.startswith("-")]
    resume = next((o.split("=", 1)[1] for o in overrides if o.startswith("resume=")), None)
    if resume == RESUME_AUTO:  # decided by each job in its own directory (main)
        resume = None
    multirun = any(f in ("-m", "--multirun") for f in flags)
    failed = 0
    try:
        if resume and not flags:
            _resume(resume, overrides)
            return 0
        if not flags:  # a single run: its config is composed and checked before Hydra writes
            check_config(_compose([o for o in overrides if not o.startswith("hydra")]))
        elif multirun and not resume:
            failed, jobs = _check_jobs(overrides)
            _CHECKED_BEFORE_THE_SWEEP = jobs > 0
            if failed and failed == jobs:
                return 2
        # a plugin imported by the check may have loaded TorchRL's own config groups
        register_configs()
    except (ConfigError, CheckpointError, RunLockedError) as err:
        print(f"error: {str(err).splitlines()[0]}", file=sys.stderr)
        return 2
    except Exception as err:  # what Hydra's composition rejects: unknown key, wrong type
        if type(err).__module__.split(".")[0] not in ("hydra", "omegaconf"):
            raise
        print(f"error: {_one_line(err)}", file=sys.stderr)
        return 2
    main()
    # a job refused in one line (a sweep's others went on) makes the command fail at its end
    return 2 if (_FAILED_JOBS or failed) else 0


#: the jobs of this process that were refused (their error printed in one line)
_FAILED_JOBS: list[str] = []


def _decide_auto(cfg: DictConfig, out_dir: str) -> DictConfig | None:
    """``resume=auto``: the job's own directory decides, before anything is written. Returns
    None for a finished run, the config to resume with for a checkpointed one (refusing a
    changed run), or the config of a fresh start (stale outputs of a run that left no
    checkpoint removed)."""
    from torchrl_sparse_attn.training.build import schedule_from_config
    from torchrl_sparse_attn.training.run_dir import (
        clear_stale_outputs,
        finished_episodes,
        run_state,
    )

    episodes = schedule_from_config(cfg).counts()["episodes"]
    state = run_state(out_dir, episodes)
    if state == "finished":
        print(f"{out_dir}: finished ({finished_episodes(out_dir)} episodes), skipped", flush=True)
        return None
    cfg = cfg.copy()
    if state == "new":
        removed = clear_stale_outputs(out_dir)
        if removed:
            print(f"{out_dir}: no checkpoint, starting again ({', '.join(removed)} removed)")
        cfg.resume = None
        return cfg
    # the run's own settings against the job's: the comparison resume=<dir> makes too
    differ, _ = run_changes(OmegaConf.load(os.path.join(out_dir, "config.yaml")), cfg)
    if differ:
        raise ConfigError(
            f"resume=auto: {out_dir} holds another run (" + "; ".join(differ) + "); give the "
            "sweep another hydra.sweep.dir or remove that run"
        )
    print(f"{out_dir}: resuming from its checkpoint", flush=True)
    from torchrl_sparse_attn.training.checkpoint import atomic_write_bytes

    cfg.resume = out_dir
    # the budget may have grown: the run's config says what it now runs to
    atomic_write_bytes(
        os.path.join(out_dir, "config.yaml"), OmegaConf.to_yaml(cfg, resolve=True).encode()
    )
    return cfg


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig

    from torchrl_sparse_attn.training.checkpoint import atomic_write_bytes

    auto = cfg.resume == RESUME_AUTO
    out_dir = HydraConfig.get().runtime.output_dir if auto else cfg.resume
    out_dir = out_dir or HydraConfig.get().runtime.output_dir
    try:
        lock = RunLock(out_dir).acquire()
    except RunLockedError as err:  # a job of a sweep: the other jobs go on
        print(f"error: {err}", file=sys.stderr)
        _FAILED_JOBS.append(out_dir)
        return float("nan")
    with lock:
        try:
            cfg = _decide_auto(cfg, out_dir) if auto else cfg
            if cfg is None:
                return float("nan")  # finished: nothing to train
            if cfg.resume:  # a job that continues its own directory
                # (Hydra's own composition is running: the typed overrides are not re-read)
                cfg = resume_config(OmegaConf.load(os.path.join(out_dir, "config.yaml")), cfg, [])
            check_config(cfg)
        except ConfigError as err:  # this job only: the sweep's other jobs go on
            if not _CHECKED_BEFORE_THE_SWEEP:  # (else reported before the sweep started)
                print(f"error: {str(err).splitlines()[0]}", file=sys.stderr)
            _FAILED_JOBS.append(out_dir)
            return float("nan")
        if not cfg.resume:
            atomic_write_bytes(
                os.path.join(out_dir, "config.yaml"),
                OmegaConf.to_yaml(cfg, resolve=True).encode(),
            )
        row = run(cfg, out_dir).last_row
    # Under a multirun every job runs in this process: free this job's replay buffer (GBs for
    # CTC at MAAC's 10^6 transitions) before the next job allocates its own.
    gc.collect()
    return float(row.get("eval_greedy_return", float("nan")))


if __name__ == "__main__":
    sys.exit(cli(sys.argv[1:]))

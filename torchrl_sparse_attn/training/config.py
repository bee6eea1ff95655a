"""Typed configuration schemas for ``train.py``, registered in Hydra's ConfigStore.

Every YAML file under ``conf/`` starts from one of these dataclasses (its ``defaults`` list names
the schema), so Hydra rejects an unknown key or a value of the wrong type while composing, before
anything is built. Constraints that a type cannot express (``gamma > 0``, a batch no larger than
the buffer, ...) are checked by :func:`validate_config`, which ``train.py`` calls right after
composing and which names the offending key.

Example:
    >>> from hydra import compose, initialize_config_dir
    >>> import os
    >>> register_configs()
    >>> conf_dir = os.path.join(os.path.dirname(__file__), os.pardir, os.pardir, "conf")
    >>> with initialize_config_dir(os.path.abspath(conf_dir), version_base="1.3"):
    ...     cfg = compose("config", overrides=["attn=sparsemax", "attn.gamma=0.1"])
    >>> validate_config(cfg)
    >>> cfg.attn.normalizer, cfg.attn.gamma
    ('sparsemax', 0.1)
"""

from __future__ import annotations

import enum
import importlib.util
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from omegaconf import MISSING, DictConfig, OmegaConf

from ..hardware import PRECISIONS, check_precision
from ..normalizers import make_normalizer, normalizer_names, normalizer_spec
from .logger import logger_names

__all__ = [
    "AlgoConfig",
    "AttentionConfig",
    "Backend",
    "CollectorConfig",
    "ConfigError",
    "EnvConfig",
    "ExperimentConfig",
    "HOOK_STAGES",
    "RESUME_AUTO",
    "check_arm",
    "load_arms",
    "HookConfig",
    "TARGETS",
    "TrainConfig",
    "BUDGET_KEYS",
    "RUN_INDEPENDENT_KEYS",
    "import_plugins",
    "leaf_values",
    "resume_config",
    "run_changes",
    "typed_run_config",
    "run_identity",
    "normalizer_kwargs",
    "register_configs",
    "load_callable",
    "shelter_torchrl_env_nodes",
    "validate_config",
]

#: the values of ``algo.action_kind``
ACTION_KINDS = ("auto", "discrete", "continuous")


class Backend(enum.Enum):
    """How the batched TorchRL environment is built."""

    pettingzoo = "pettingzoo"
    vectorized = "vectorized"


@dataclass
class EnvConfig:
    """Schema of ``conf/env/*.yaml``."""

    # Environment name: a scenario of the envs registry (envs.SCENARIOS), or "pettingzoo" for
    # any PettingZoo ParallelEnv built by env.factory.
    name: str = MISSING
    # pettingzoo: each world is the ParallelEnv through TorchRL's PettingZooWrapper;
    # vectorized: the native batched env.
    backend: Backend = Backend.pettingzoo
    # Number of parallel worlds used for collection (MAAC: 12).
    num_envs: int = 12
    # Worker processes stepping the env.num_envs worlds (TorchRL ParallelEnv, num_envs / workers
    # worlds each; it must divide num_envs); the policies stay in this process and the
    # transitions are the serial ones. 1: every world in this process (SerialEnv). PettingZoo
    # worlds only: env=pettingzoo, the MPE2 presets, the scenarios' env.backend=pettingzoo.
    workers: int = 1
    # The workers' multiprocessing start method: fork (starts in a fraction of spawn's time) or
    # spawn; null: TorchRL's (spawn).
    mp_start_method: Optional[str] = None
    # Steps per episode; every episode is truncated here (Rover-Tower 25, CTC and GCTC 100).
    episode_length: int = 25
    # Group whose mean return is "the" return (the paper averages over rovers / collectors);
    # null = the first group.
    report_group: Optional[str] = None
    # Extra scenario options forwarded to the environment constructor (e.g. n_collectors for CTC).
    options: Dict[str, Any] = field(default_factory=dict)
    # env.name=pettingzoo: import path of a callable returning a PettingZoo ParallelEnv
    # ("mypkg.envs:make_env"), its keyword arguments, and optionally group name -> agent names
    # (empty: agents grouped by their name before a trailing _<int>); add entries with
    # +env.kwargs.n=4 and +env.group_map.team=[a_0,b_0].
    factory: Optional[str] = None
    kwargs: Dict[str, Any] = field(default_factory=dict)
    group_map: Dict[str, List[str]] = field(default_factory=dict)
    # env.name=vmas: the VMAS scenario (balance, navigation, sampling, transport, ...); its
    # options go in env.kwargs (+env.kwargs.n_agents=4).
    scenario: Optional[str] = None
    # Where the env steps: cpu, or cuda for env.name=vmas (the other envs run on the CPU).
    device: str = "cpu"
    # env.name=vmas: continuous actions (VMAS's forces in [-u_range, u_range]) instead of the
    # discrete ones (9 for 2-D agents); trains with SparseMAAC's continuous actions.
    continuous_actions: bool = False


@dataclass
class AttentionConfig:
    """Schema of ``conf/attn/*.yaml``."""

    # Attention normalizer of the critic, a name of the normalizer registry
    # (torchrl_sparse_attn.normalizers.normalizer_names(): softmax = MAAC, sparsemax = SparseMAAC,
    # entmax15, and any a plugin registers).
    normalizer: str = "softmax"
    # Temperature of gamma-sparsemax, sparsemax(z / gamma), for the normalizers that take a gamma
    # (ignored by the others). Must be > 0.
    gamma: float = 1.0
    # Further keyword arguments of the normalizer, checked against the ones it declares.
    options: Dict[str, Any] = field(default_factory=dict)
    # gamma over training (normalizers with a gamma): constant (attn.gamma), or linear /
    # exponential from attn.gamma to attn.gamma_final over attn.gamma_anneal_episodes episodes.
    gamma_schedule: str = "constant"
    gamma_final: Optional[float] = None
    gamma_anneal_episodes: int = 0
    # Learn one gamma per attention head (as log gamma, starting at attn.gamma) through the
    # critic loss, with its own Adam learning rate, kept inside [gamma_min, gamma_max].
    learn_gamma: bool = False
    gamma_lr: float = 1e-3
    gamma_min: float = 1e-3
    gamma_max: float = 10.0
    # The critic's attention chain (scale, masks, normalizer, regularizer, and their backward)
    # fused into one call: auto (the C++ extension on CPU, compiled on first use; Triton on
    # CUDA), cpp, compile (torch.compile), triton, or off (today's op-by-op path). Every route
    # equals off to float rounding; off where a route cannot run (no compiler, bf16, a plugin
    # normalizer).
    fused: str = "off"


@dataclass
class AlgoConfig:
    """Schema of ``conf/algo/*.yaml``: MAAC's hyperparameters (defaults from the reference code)."""

    # Replay buffer capacity in transitions (one transition = one world step, all agents).
    buffer_size: int = 1_000_000
    # Transitions per gradient update.
    batch_size: int = 1024
    # Collected transitions between two rounds of updates.
    steps_per_update: int = 100
    # Updates per round (each: critic step, policy step, target update).
    num_updates: int = 4
    # Discount factor of the critic target.
    discount: float = 0.99
    # Polyak factor of the target networks (target <- (1 - tau) target + tau online).
    tau: float = 0.001
    # Adam learning rate of the policies.
    policy_lr: float = 1e-3
    # Adam learning rate of the critic.
    critic_lr: float = 1e-3
    # Adam weight decay of the critic.
    critic_weight_decay: float = 1e-3
    # Entropy temperature alpha (MAAC: 1 / reward_scale = 1 / 100).
    alpha: float = 0.01
    # Coefficient of the attention-logit regularizer in the critic loss.
    attention_reg: float = 1e-3
    # Coefficient of the policy-logit regularizer in the policy loss.
    policy_logit_reg: float = 1e-3
    # Hidden width of the critic encoders and Q heads.
    critic_hidden_dim: int = 128
    # Hidden width of the policies.
    policy_hidden_dim: int = 128
    # Attention heads of the critic (hidden width must be divisible by it).
    attention_heads: int = 4
    # The critic's gradient norm is clipped at this value times the number of agents.
    critic_grad_clip_per_agent: float = 10.0
    # Each policy's gradient norm is clipped at this value.
    policy_grad_clip: float = 0.5
    # Scale the critic's shared parameters' gradients by 1 / number of agents, as MAAC does.
    scale_shared_grads: bool = True
    # BatchNorm(affine=False) on the inputs of the critic and policies, as MAAC.
    input_norm: bool = True
    # Share critic encoders and Q heads across the agents of a group (for large homogeneous teams).
    share_critic_params: bool = False
    # Share policy networks across the agents of a group.
    share_policy_params: bool = False
    # Standardize rewards per agent over the buffer's contents at every sample, as MAAC.
    standardize_rewards: bool = True
    # Action kind: auto (from the env's action specs: Discrete -> MAAC's categorical policies,
    # Box -> tanh-Gaussian policies and the critic's action-input mode), discrete or continuous
    # (refused when the env's actions are of the other kind).
    action_kind: str = "auto"
    # Continuous actions: tune the entropy temperature (starting at algo.alpha) toward
    # algo.target_entropy with its own Adam learning rate algo.alpha_lr.
    learn_alpha: bool = False
    # Target entropy per agent of a learned temperature; null = -(action dimensions) (SAC's).
    target_entropy: Optional[float] = None
    # Adam learning rate of a learned temperature (log alpha).
    alpha_lr: float = 3e-4
    # Observation encoder of every group, in the critic and in the policies: the import path of
    # a factory f(obs_shape) -> torch.nn.Module mapping [M, obs_dim] to [M, out_features] (a
    # module attribute), e.g. torchrl_sparse_attn.encoders:ConvEncoder for images; null = none.
    obs_encoder: Optional[str] = None


@dataclass
class ExperimentConfig:
    """Schema of ``conf/experiment/*.yaml``: the budget and how often to evaluate, log and save."""

    # Training episodes in total, summed over the parallel worlds (the paper: 50,000).
    episodes: int = 50_000
    # Evaluate every this many training episodes (0 = only at the end).
    eval_every_episodes: int = 1_000
    # Episodes per evaluation, for each of the greedy and the sampled policy.
    eval_episodes: int = 12
    # New start states at every evaluation (evaluation e seeds its worlds from
    # seed + 100003 + 1000 * eval_episodes * e); false: the same eval_episodes start states
    # every time (e = 0), as the runs of the reproduction before issue #24 were evaluated.
    eval_fresh_states: bool = True
    # Write a log row every this many training episodes.
    log_every_episodes: int = 120
    # Save a checkpoint at the first episode boundary after every this many updates
    # (0 = only at the end).
    checkpoint_every_updates: int = 2_000
    # Save the critic's attention weights every this many training episodes (0 = never).
    attention_every_episodes: int = 1_000
    # Number of buffer samples whose attention weights are saved each time.
    attention_samples: int = 256
    # Keep the replay buffer in checkpoints (needed for an exact resume; large for CTC).
    checkpoint_buffer: bool = True


#: the stages of :meth:`torchrl.trainers.Trainer.register_op` a hook from the config may use
HOOK_STAGES = (
    "batch_process",
    "pre_optim_steps",
    "process_optim_batch",
    "post_optim",
    "post_steps",
    "pre_steps_log",
    "post_steps_log",
    "post_optim_log",
    "setup",
    "shutdown",
)


@dataclass
class CollectorConfig:
    """``collector``: where the actions are drawn and the worlds are stepped."""

    # local: TorchRL's Collector in this process, the policies here (env.workers may step the
    # worlds in worker processes, with the serial transitions); ray: TorchRL's
    # Collector(backend="ray"), collector.workers Ray actors each stepping
    # env.num_envs / collector.workers worlds with its own copy of the policies, whose weights
    # follow every update round: the workers draw the actions (the trajectories differ from the
    # local ones, and a resume is not exact).
    backend: str = "local"
    # Ray actors of collector.backend=ray (one CPU each; it must divide env.num_envs).
    workers: int = 2


@dataclass
class HookConfig:
    """One entry of ``hooks``: ``fn`` (``module:function``) is called with the trainer and
    returns the callable registered at ``stage`` (``trainer.register_op(stage, ...)``)."""

    stage: str = MISSING
    fn: str = MISSING


# ---------------------------------------------------------------------------------------------
# The run's objects as ``_target_`` configs. Their fields are interpolations of the keys above
# (``attn.gamma``, ``algo.critic_hidden_dim``, ...): each value has one source, the key a user
# sets, and the run is built from these nodes by ``hydra.utils.instantiate``. A derived field
# set directly is refused by :func:`validate_config`, naming the key to set instead.


@dataclass
class CriticTarget:
    """``critic``: :meth:`~torchrl_sparse_attn.SparseAttentionCritic.from_env` (its env given
    at instantiation)."""

    _target_: str = "torchrl_sparse_attn.critic.SparseAttentionCritic.from_env"
    normalizer: str = "${attn.normalizer}"
    gamma: float = "${attn.gamma}"  # type: ignore[assignment]
    normalizer_kwargs: Any = "${attn.options}"
    hidden_dim: int = "${algo.critic_hidden_dim}"  # type: ignore[assignment]
    n_heads: int = "${algo.attention_heads}"  # type: ignore[assignment]
    input_norm: bool = "${algo.input_norm}"  # type: ignore[assignment]
    share_params: bool = "${algo.share_critic_params}"  # type: ignore[assignment]
    learn_gamma: bool = "${attn.learn_gamma}"  # type: ignore[assignment]
    gamma_min: float = "${attn.gamma_min}"  # type: ignore[assignment]
    gamma_max: float = "${attn.gamma_max}"  # type: ignore[assignment]
    fused: str = "${attn.fused}"
    return_attention: bool = True


@dataclass
class ActorTarget:
    """``actor``: :func:`~torchrl_sparse_attn.make_maac_actor` (its env given at instantiation)."""

    _target_: str = "torchrl_sparse_attn.actor.make_maac_actor"
    hidden_dim: int = "${algo.policy_hidden_dim}"  # type: ignore[assignment]
    share_params: bool = "${algo.share_policy_params}"  # type: ignore[assignment]
    input_norm: bool = "${algo.input_norm}"  # type: ignore[assignment]


@dataclass
class LossTarget:
    """``loss``: :class:`~torchrl_sparse_attn.MAACLoss` (actor and critic given)."""

    _target_: str = "torchrl_sparse_attn.loss.MAACLoss"
    alpha: float = "${algo.alpha}"  # type: ignore[assignment]
    attention_reg: float = "${algo.attention_reg}"  # type: ignore[assignment]
    policy_logit_reg: float = "${algo.policy_logit_reg}"  # type: ignore[assignment]
    learn_alpha: bool = "${algo.learn_alpha}"  # type: ignore[assignment]
    target_entropy: Optional[float] = "${algo.target_entropy}"  # type: ignore[assignment]


@dataclass
class OptimTarget:
    """``updater.optim``: :class:`~torchrl_sparse_attn.MAACOptimConfig`."""

    _target_: str = "torchrl_sparse_attn.updater.MAACOptimConfig"
    policy_lr: float = "${algo.policy_lr}"  # type: ignore[assignment]
    critic_lr: float = "${algo.critic_lr}"  # type: ignore[assignment]
    critic_weight_decay: float = "${algo.critic_weight_decay}"  # type: ignore[assignment]
    critic_grad_clip_per_agent: float = "${algo.critic_grad_clip_per_agent}"  # type: ignore
    policy_grad_clip: float = "${algo.policy_grad_clip}"  # type: ignore[assignment]
    scale_shared_grads: bool = "${algo.scale_shared_grads}"  # type: ignore[assignment]
    tau: float = "${algo.tau}"  # type: ignore[assignment]
    gamma_lr: float = "${attn.gamma_lr}"  # type: ignore[assignment]
    alpha_lr: float = "${algo.alpha_lr}"  # type: ignore[assignment]


@dataclass
class UpdaterTarget:
    """``updater``: :class:`~torchrl_sparse_attn.MAACUpdater` (the loss given)."""

    _target_: str = "torchrl_sparse_attn.updater.MAACUpdater"
    optim: OptimTarget = field(default_factory=OptimTarget)
    device: str = "${device}"
    precision: str = "${precision}"
    cuda_graph: bool = "${cuda_graph}"  # type: ignore[assignment]


@dataclass
class ScheduleTarget:
    """``trainer.schedule``: :class:`~torchrl_sparse_attn.training.MAACSchedule`."""

    _target_: str = "torchrl_sparse_attn.training.schedule.MAACSchedule"
    episodes: int = "${experiment.episodes}"  # type: ignore[assignment]
    episode_length: int = "${env.episode_length}"  # type: ignore[assignment]
    num_envs: int = "${env.num_envs}"  # type: ignore[assignment]
    steps_per_update: int = "${algo.steps_per_update}"  # type: ignore[assignment]
    num_updates: int = "${algo.num_updates}"  # type: ignore[assignment]
    batch_size: int = "${algo.batch_size}"  # type: ignore[assignment]


@dataclass
class IntervalsTarget:
    """``trainer.intervals``: :class:`~torchrl_sparse_attn.training.trainer.Intervals`."""

    _target_: str = "torchrl_sparse_attn.training.trainer.Intervals"
    log_every_episodes: int = "${experiment.log_every_episodes}"  # type: ignore[assignment]
    eval_every_episodes: int = "${experiment.eval_every_episodes}"  # type: ignore[assignment]
    attention_every_episodes: int = "${experiment.attention_every_episodes}"  # type: ignore
    checkpoint_every_updates: int = "${experiment.checkpoint_every_updates}"  # type: ignore


@dataclass
class EvaluatorTarget:
    """``evaluator``: :class:`~torchrl_sparse_attn.training.hooks.Evaluator` (its env, actor
    and loss given)."""

    _target_: str = "torchrl_sparse_attn.training.hooks.Evaluator"
    episode_length: int = "${env.episode_length}"  # type: ignore[assignment]
    seed: int = "${seed}"  # type: ignore[assignment]
    report_group: Optional[str] = "${env.report_group}"
    fresh_states: bool = "${experiment.eval_fresh_states}"  # type: ignore[assignment]


@dataclass
class TrainerTarget:
    """``trainer``: :class:`~torchrl_sparse_attn.training.MAACTrainer` (env, loss, updater,
    evaluator and the run's files given)."""

    _target_: str = "torchrl_sparse_attn.training.trainer.MAACTrainer"
    schedule: ScheduleTarget = field(default_factory=ScheduleTarget)
    intervals: IntervalsTarget = field(default_factory=IntervalsTarget)
    buffer_size: int = "${algo.buffer_size}"  # type: ignore[assignment]
    standardize_rewards: bool = "${algo.standardize_rewards}"  # type: ignore[assignment]
    attention_samples: int = "${experiment.attention_samples}"  # type: ignore[assignment]
    checkpoint_buffer: bool = "${experiment.checkpoint_buffer}"  # type: ignore[assignment]
    report_group: Optional[str] = "${env.report_group}"
    seed: int = "${seed}"  # type: ignore[assignment]
    progress: bool = "${progress}"  # type: ignore[assignment]


#: the ``_target_`` nodes of the root config, each derived from the keys a user sets
TARGETS = {
    "critic": CriticTarget,
    "actor": ActorTarget,
    "loss": LossTarget,
    "updater": UpdaterTarget,
    "evaluator": EvaluatorTarget,
    "trainer": TrainerTarget,
}


@dataclass
class TrainConfig:
    """Schema of ``conf/config.yaml``, the root of the composition."""

    env: EnvConfig = MISSING
    attn: AttentionConfig = MISSING
    algo: AlgoConfig = MISSING
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    # Run seed: torch and numpy get it, world k of the collection env gets seed + 1000 k.
    seed: int = 0
    # Device of the learner (networks, losses, replay storage); environments always run on the CPU.
    device: str = "cpu"
    # Torch threads of this job; 0 picks one from the cores and the number of jobs run at once.
    num_threads: int = 0
    # Keep freed CPU memory in the process for reuse (glibc malloc without mmap or trimming):
    # at large agent counts each update's GiBs of tensors are otherwise page-faulted afresh (a
    # third of the 128-agent update); the process then holds its peak memory until it exits.
    keep_freed_memory: bool = True
    # A previous run directory to continue from its last checkpoint; auto (for sweeps): the
    # job's own directory is skipped if finished, resumed if checkpointed, started otherwise.
    resume: Optional[str] = None
    # The arm of a comparison (conf/arm/<name>.yaml: its attention settings, and this name,
    # which names the run's directory in sweeps); null: no arm, the attn.* keys as they are.
    arm: Optional[str] = None
    # The task of a comparison (conf/task/<name>.yaml: an environment with the settings and the
    # budget its runs share, and this name, which names the runs' directory in place of the
    # env's in sweeps); null: none.
    task: Optional[str] = None
    # Loggers besides the always-written metrics.csv: any of csv, tensorboard, wandb.
    loggers: List[str] = field(default_factory=lambda: ["csv"])
    # Report progress on stderr: a bar on a terminal, a line every 30 s otherwise (a log file).
    progress: bool = True
    # Precision of the updates: fp32, or bf16 (autocast, float32 master weights and losses;
    # only where bf16 matmul is native: AMX / AVX512-BF16 CPUs, bf16 GPUs).
    precision: str = "fp32"
    # Capture each update as one CUDA graph and replay it (device=cuda only; fixed batch size).
    cuda_graph: bool = False
    # Modules imported before anything is built, e.g. one that registers a normalizer or a
    # logger: plugins=[mypkg.my_normalizer].
    plugins: List[str] = field(default_factory=list)
    # Hooks of the user's own on the trainer's stages, e.g.
    # hooks='[{stage: post_optim, fn: "mypkg.hooks:make_hook"}]' (make_hook(trainer) -> callable).
    hooks: List[HookConfig] = field(default_factory=list)
    # The run's objects, built by hydra.utils.instantiate: derived from the keys above (not set
    # directly; `python train.py --cfg job` shows them).
    critic: CriticTarget = field(default_factory=CriticTarget)
    actor: ActorTarget = field(default_factory=ActorTarget)
    loss: LossTarget = field(default_factory=LossTarget)
    updater: UpdaterTarget = field(default_factory=UpdaterTarget)
    evaluator: EvaluatorTarget = field(default_factory=EvaluatorTarget)
    trainer: TrainerTarget = field(default_factory=TrainerTarget)


#: ``env.name`` of a PettingZoo env built by ``env.factory`` (not one of the registry's).
FOREIGN_PETTINGZOO = "pettingzoo"
#: ``env.name`` of a VMAS scenario named by ``env.scenario``.
FOREIGN_VMAS = "vmas"


class ConfigError(ValueError):
    """A configuration value that its type admits but the training does not."""


#: Keys that do not change what a run computes: they may differ when a run is resumed and stay
#: out of its fingerprint. (Thread counts may change the last bits of float sums, so a resumed
#: run is bit-exact only with the thread count it was started with.)
RUN_INDEPENDENT_KEYS = (
    "resume",
    "progress",
    "loggers",
    "num_threads",
    # where memory comes from, not what is computed
    "keep_freed_memory",
    # the worlds' worker processes: the same transitions as the serial env (tested)
    "env.workers",
    "env.mp_start_method",
)
#: The budget: a resumed run may raise it (``resume=<dir> experiment.episodes=<more>`` extends a
#: finished run), so it stays out of the fingerprint too; nothing before the end depends on it.
BUDGET_KEYS = ("experiment.episodes",)


def run_identity(cfg: DictConfig) -> dict[str, Any]:
    """What defines the run, for its checkpoints' fingerprint: every setting that differs
    from the schema's default (dotted key -> value), the run-independent keys left out.

    Settings at their defaults are left out so that a key added to the schema later (at a
    default that keeps the old behaviour) does not make older runs unresumable.
    """
    defaults = leaf_values(_schema_defaults())
    return {
        k: v
        for k, v in sorted(leaf_values(cfg).items())
        if k.split(".")[0] not in RUN_INDEPENDENT_KEYS
        and k not in RUN_INDEPENDENT_KEYS
        and k.split(".")[0] not in TARGETS  # derived from the keys that are counted
        and k not in BUDGET_KEYS
        and defaults.get(k, _ABSENT) != v
    }


_ABSENT = object()


def _schema_defaults() -> DictConfig:
    """The schemas' defaults, groups included (``???`` where a field has none)."""
    return OmegaConf.merge(
        OmegaConf.structured(TrainConfig),
        {group: OmegaConf.structured(schema) for group, schema in _SCHEMAS.items()},
    )


def leaf_values(cfg: DictConfig, prefix: str = "") -> dict[str, Any]:
    """Dotted key -> value of every leaf of ``cfg`` (resolved)."""
    out: dict[str, Any] = {}
    node = OmegaConf.select(cfg, prefix) if prefix else cfg
    if not OmegaConf.is_config(node):
        return {prefix: node}
    container = OmegaConf.to_container(node, resolve=True, enum_to_str=True)

    def walk(value, key):
        if isinstance(value, dict) and value:
            for k, v in value.items():
                walk(v, f"{key}.{k}" if key else str(k))
        else:
            out[key] = value

    walk(container, prefix)
    return out


def typed_run_config(saved: DictConfig | Mapping) -> DictConfig:
    """A run's saved config (its ``config.yaml``, or the ``config`` of its ``final_model.pt``)
    typed by the schema: enums are enums again, as in a freshly composed config.

    Example:
        >>> cfg = typed_run_config({"env": {"name": "rover_tower", "backend": "vectorized"}})
        >>> cfg.env.backend.value
        'vectorized'
    """
    if not isinstance(saved, DictConfig):
        saved = OmegaConf.create(dict(saved))
    # a saved config holds the derived nodes resolved: they are derived again, from its keys
    own = OmegaConf.masked_copy(saved, [k for k in saved if k not in TARGETS])
    return OmegaConf.merge(OmegaConf.structured(TrainConfig), own)


def run_changes(
    saved: DictConfig | Mapping, current: DictConfig, keys: Collection[str] | None = None
) -> tuple[list[str], dict[str, Any]]:
    """How ``current`` differs from the run whose config is ``saved``: the one comparison of a
    run's own settings with a command's, for ``resume=<dir>`` and ``resume=auto`` alike.

    Args:
        saved: the run's ``config.yaml`` (or any saved config of it).
        current: the config composed from the command now.
        keys: the dotted keys to compare (those a command line set, directly or through a
            preset); None: every key of either run's identity (:func:`run_identity`) and the
            budget.

    Returns:
        ``(differences, extension)``: one line per compared key whose values differ,
        ``"<key>: <run's> (run) vs <now> (now)"`` (a budget that shrinks among them), and the
        budget keys (:data:`BUDGET_KEYS`) that grow, with their new values. The
        :data:`RUN_INDEPENDENT_KEYS`, the derived ``_target_`` nodes and ``hydra.*`` are never
        compared.
    """
    base = typed_run_config(saved)
    old, new = leaf_values(base), leaf_values(current)
    if keys is None:
        keys = {*run_identity(base), *run_identity(current), *BUDGET_KEYS}
    differences: list[str] = []
    extension: dict[str, Any] = {}
    for key in sorted(set(keys)):
        top = key.split(".")[0]
        independent = top in RUN_INDEPENDENT_KEYS or key in RUN_INDEPENDENT_KEYS
        if independent or top in TARGETS or key.startswith("hydra"):
            continue
        before, now = old.get(key, "<absent>"), new.get(key, "<absent>")
        if before == now:
            continue
        if key in BUDGET_KEYS and key in old and key in new:
            if now > before:
                extension[key] = now
                continue
            differences.append(
                f"{key}: {before!r} (run) vs {now!r} (now): a run's budget can only grow"
            )
            continue
        differences.append(f"{key}: {before!r} (run) vs {now!r} (now)")
    return differences, extension


def resume_config(saved: DictConfig, current: DictConfig, touched: Sequence[str]) -> DictConfig:
    """The config a resumed run continues with: its own, checked against what was typed now.

    Args:
        saved: the run's ``config.yaml``.
        current: the config composed from the command line of the resume.
        touched: the dotted keys the command line set (directly or through a preset).

    Returns:
        ``saved`` typed by the schema, with those :data:`RUN_INDEPENDENT_KEYS` that the
        command line sets taken from ``current`` (and ``resume`` always): the others keep the
        run's own values, so that ``resume=<dir>`` alone continues with the thread count the
        run was started with (bit-exact, and not every core for each of several resumed runs).
        A larger budget (:data:`BUDGET_KEYS`) set now extends the run.

    Raises:
        ConfigError: naming every touched key whose value differs from the run's, with both
            (a budget that shrinks among them; :func:`run_changes`).
    """
    differences, extension = run_changes(saved, current, touched)
    if differences:
        raise ConfigError(
            "resume: the overrides change the run (" + "; ".join(differences) + "); resume "
            "with the run's own settings (resume=<dir> alone) or start a new run"
        )
    base = typed_run_config(saved)
    set_now = {key.split(".")[0] for key in touched}
    for key in RUN_INDEPENDENT_KEYS:
        if "." in key:  # a key inside a group: taken only when set now
            if key in touched:
                OmegaConf.update(base, key, OmegaConf.select(current, key), merge=False)
        elif key == "resume" or key in set_now:
            base[key] = current[key]
    for key, value in extension.items():
        OmegaConf.update(base, key, value)
    return base


_SCHEMAS = {
    "env": EnvConfig,
    "attn": AttentionConfig,
    "algo": AlgoConfig,
    "experiment": ExperimentConfig,
}


def register_configs() -> None:
    """Register the schemas in Hydra's ConfigStore (idempotent).

    Each group's YAML files name their schema in their defaults list (``env_schema``,
    ``attn_schema``, ``algo_schema``, ``experiment_schema``), and ``config.yaml`` names
    ``train_schema``. The ``arm``, ``task`` and ``sweep`` groups have no schema of their own:
    they are ``_global_`` presets, and every key they set lands in a node typed already
    (:class:`TrainConfig` and its groups, Hydra's ``HydraConf``, the grids sweeper's
    ``GridsSweeperConf`` under ``hydra/sweeper``), so a wrong key or type in them fails at
    compose time as anywhere else.
    """
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    _register_resolvers()
    cs.store(name="train_schema", node=TrainConfig)
    for group, schema in _SCHEMAS.items():
        cs.store(group=group, name=f"{group}_schema", node=schema)
    shelter_torchrl_env_nodes()


def arm_label(arm: Optional[str], attn_choice: str, gamma: float) -> str:
    """The arm part of a sweep job's directory: the arm's name, else ``<attn>-g<gamma>``."""
    return str(arm) if arm else f"{attn_choice}-g{gamma}"


def task_label(task: Optional[str], env_choice: str) -> str:
    """The env part of a sweep job's directory: the task's name, else the env preset's."""
    return str(task) if task else env_choice


def dir_suffix(override_dirname: str) -> str:
    """The other swept overrides of a job, after its seed (``seed0,algo.tau=0.01``)."""
    return f",{override_dirname}" if override_dirname else ""


def _register_resolvers() -> None:
    resolvers = (
        ("maac_arm_label", arm_label),
        ("maac_task_label", task_label),
        ("maac_dir_suffix", dir_suffix),
    )
    for name, fn in resolvers:
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn)


#: the project's env presets that TorchRL's config groups also name (its own env configs)
_SHARED_ENV_NAMES = ("pettingzoo", "vmas")


def shelter_torchrl_env_nodes() -> list[str]:
    """Keeps ``env=pettingzoo`` / ``env=vmas`` the project's routes once TorchRL's configs load.

    Importing ``torchrl.trainers.algorithms.configs`` (a plugin may, to use TorchRL's collector
    or logger groups) registers TorchRL's own ``env/pettingzoo`` and ``env/vmas`` nodes, and
    Hydra then validates ``conf/env/pettingzoo.yaml`` against TorchRL's ``PettingZooEnvConfig``
    (same name, same group): the project's ``env=pettingzoo`` stops composing. Those two nodes
    move to ``env/torchrl_pettingzoo`` and ``env/torchrl_vmas`` (still TorchRL's, under a name
    of their own). Nothing is imported here: without TorchRL's configs loaded (importing them
    takes 10-25 s) this does nothing. Called by :func:`register_configs` and before every
    composition of ``train.py``.

    Returns:
        The nodes moved.
    """
    import sys

    if "torchrl.trainers.algorithms.configs" not in sys.modules:
        return []
    from hydra.core.config_store import ConfigStore

    repo = ConfigStore.instance().repo.get("env", {})
    moved = []
    for name in _SHARED_ENV_NAMES:
        node = repo.get(f"{name}.yaml")
        if node is None:
            continue
        del repo[f"{name}.yaml"]
        ConfigStore.instance().store(group="env", name=f"torchrl_{name}", node=node.node)
        moved.append(f"env/{name} -> env/torchrl_{name}")
    return moved


def _positive(cfg: DictConfig, key: str, *, strict: bool = True) -> None:
    value = OmegaConf.select(cfg, key)
    if (
        value is None
        or value < 0
        or (strict and value == 0)
        or value != value
        or value == float("inf")
    ):
        expected = "> 0" if strict else ">= 0"
        raise ConfigError(f"{key}={value!r} is invalid: expected a finite value {expected}")


def import_plugins(cfg: DictConfig) -> None:
    """Imports the modules of ``cfg.plugins`` (they register normalizers, loggers, ...).

    Raises:
        ConfigError: a module that cannot be imported.
    """
    import importlib

    for name in cfg.get("plugins", None) or ():
        try:
            importlib.import_module(name)
        except Exception as err:  # any failure of the plugin's own import is its config's fault
            raise ConfigError(
                f"plugins={list(cfg.plugins)}: cannot import {name!r} ({type(err).__name__}: {err})"
            ) from err


def _check_fused(cfg: DictConfig) -> None:
    """attn.fused: one of the fused chain's options."""
    from ..fused import FUSED_OPTIONS

    fused = cfg.attn.get("fused", "off")
    if fused not in FUSED_OPTIONS:
        raise ConfigError(f"attn.fused={fused!r} is unknown: expected one of {list(FUSED_OPTIONS)}")


def _check_gamma_control(cfg: DictConfig) -> None:
    """attn.gamma_schedule / attn.learn_gamma: a normalizer with a gamma, consistent values."""
    from ..gamma import GAMMA_SCHEDULES, GammaSchedule

    a = cfg.attn
    takes_gamma = "gamma" in normalizer_spec(a.normalizer).params
    if a.gamma_schedule not in GAMMA_SCHEDULES:
        raise ConfigError(
            f"attn.gamma_schedule={a.gamma_schedule!r} is unknown: expected one of "
            f"{list(GAMMA_SCHEDULES)}"
        )
    if a.gamma_schedule != "constant":
        if not takes_gamma:
            raise ConfigError(
                f"attn.gamma_schedule={a.gamma_schedule} needs a normalizer with a gamma "
                f"(sparsemax), got attn.normalizer={a.normalizer}"
            )
        if a.learn_gamma:
            raise ConfigError(
                f"attn.gamma_schedule={a.gamma_schedule} with attn.learn_gamma=true: a gamma "
                "is either scheduled or learned"
            )
        if a.gamma_final is None:
            raise ConfigError(f"attn.gamma_schedule={a.gamma_schedule} needs attn.gamma_final")
        if not (isinstance(a.gamma_final, (int, float)) and a.gamma_final > 0):
            raise ConfigError(f"attn.gamma_final={a.gamma_final!r} is invalid: expected > 0")
        if a.gamma_anneal_episodes < 1:
            raise ConfigError(
                f"attn.gamma_anneal_episodes={a.gamma_anneal_episodes} is invalid: a "
                f"{a.gamma_schedule} schedule needs a positive number of episodes"
            )
        GammaSchedule(
            a.gamma_schedule,
            start=a.gamma,
            final=a.gamma_final,
            anneal_episodes=int(a.gamma_anneal_episodes),
        )
    if a.learn_gamma:
        if not takes_gamma:
            raise ConfigError(
                f"attn.learn_gamma=true needs a normalizer with a gamma (sparsemax), got "
                f"attn.normalizer={a.normalizer}"
            )
        for key in ("gamma_lr", "gamma_min", "gamma_max"):
            value = a[key]
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and value > 0):
                raise ConfigError(f"attn.{key}={value!r} is invalid: expected a number > 0")
        if not a.gamma_min <= a.gamma <= a.gamma_max:
            raise ConfigError(
                f"attn.gamma={a.gamma} is outside [attn.gamma_min, attn.gamma_max] = "
                f"[{a.gamma_min}, {a.gamma_max}]: the learned gamma starts there"
            )


def _check_env_source(
    cfg: DictConfig, env_names: Collection[str] | None, vmas_scenarios: Collection[str] | None
) -> None:
    """env.name is a registered scenario, a PettingZoo factory or a VMAS scenario, fully given."""
    e = cfg.env
    if e.name != FOREIGN_PETTINGZOO and e.factory:
        raise ConfigError(
            f"env.factory={e.factory!r} is for env.name=pettingzoo, not env.name={e.name!r}"
        )
    if e.name != FOREIGN_VMAS and e.scenario:
        raise ConfigError(
            f"env.scenario={e.scenario!r} is for env.name=vmas, not env.name={e.name!r}"
        )
    env_device = str(e.device)
    if e.name != FOREIGN_VMAS and env_device != "cpu":
        raise ConfigError(
            f"env.device={env_device!r}: only env.name=vmas steps on another device than the CPU"
        )
    if e.name == FOREIGN_PETTINGZOO:
        if not e.factory:
            raise ConfigError(
                "env.name=pettingzoo needs env.factory: the import path of a callable that "
                "returns a PettingZoo ParallelEnv, e.g. env.factory=mypkg.envs:make_env"
            )
        limit = (e.kwargs or {}).get("max_cycles", None)
        if limit is not None and limit != e.episode_length:
            raise ConfigError(
                f"env.kwargs.max_cycles={limit} and env.episode_length={e.episode_length}: the "
                "episode length is given once, as env.episode_length (it sets the factory's "
                "max_cycles too): drop env.kwargs.max_cycles"
            )
    elif e.name == FOREIGN_VMAS:
        known = sorted(vmas_scenarios) if vmas_scenarios is not None else None
        if not e.scenario:
            raise ConfigError(
                f"env.name=vmas needs env.scenario: one of {known} (e.g. env.scenario=balance)"
            )
        if known is not None and e.scenario not in known:
            raise ConfigError(
                f"env.scenario={e.scenario!r} is not a VMAS scenario: expected one of {known}"
            )
        if not (env_device == "cpu" or env_device.startswith("cuda")):
            raise ConfigError(
                f"env.device={env_device!r} is invalid: expected 'cpu', 'cuda' or 'cuda:N'"
            )
        if env_device.startswith("cuda"):
            import torch

            if not torch.cuda.is_available():
                raise ConfigError(f"env.device={env_device!r}: CUDA is not available here")
    elif env_names is not None and e.name not in env_names:
        raise ConfigError(
            f"env.name={e.name!r} is not a known environment: expected one of "
            f"{sorted(env_names) + [FOREIGN_PETTINGZOO, FOREIGN_VMAS]}"
        )


#: the values of ``collector.backend``
COLLECTOR_BACKENDS = ("local", "ray")
#: the values of ``env.mp_start_method`` besides null
START_METHODS = ("fork", "spawn", "forkserver")


def _check_collection(cfg: DictConfig) -> None:
    """env.workers, env.mp_start_method, collector.backend and collector.workers."""
    e, c = cfg.env, cfg.collector
    for key, workers in (("env.workers", e.workers), ("collector.workers", c.workers)):
        if workers < 1 or e.num_envs % workers:
            divisors = [d for d in range(1, e.num_envs + 1) if e.num_envs % d == 0]
            raise ConfigError(
                f"{key}={workers} must divide env.num_envs={e.num_envs} into equal shares: "
                f"expected one of {divisors}"
            )
    if e.workers > 1:
        vectorized = e.name not in (FOREIGN_PETTINGZOO, FOREIGN_VMAS) and (
            e.backend == Backend.vectorized
        )
        if e.name == FOREIGN_VMAS or vectorized:
            what = "env.name=vmas" if e.name == FOREIGN_VMAS else "env.backend=vectorized"
            raise ConfigError(
                f"env.workers={e.workers}: {what} steps all worlds as one batch in this "
                "process; worker processes step PettingZoo worlds (env.workers=1 here)"
            )
    if e.mp_start_method is not None:
        if e.mp_start_method not in START_METHODS:
            raise ConfigError(
                f"env.mp_start_method={e.mp_start_method!r} is unknown: expected one of "
                f"{list(START_METHODS)} or null"
            )
        if e.workers == 1:
            raise ConfigError(
                f"env.mp_start_method={e.mp_start_method} needs worker processes (env.workers > 1)"
            )
    if c.backend not in COLLECTOR_BACKENDS:
        raise ConfigError(
            f"collector.backend={c.backend!r} is unknown: expected one of "
            f"{list(COLLECTOR_BACKENDS)}"
        )
    if c.backend == "ray":
        if e.workers > 1:
            raise ConfigError(
                f"collector.backend=ray with env.workers={e.workers}: the Ray workers step the "
                "worlds (collector.workers); use env.workers=1"
            )
        if e.name == FOREIGN_VMAS:
            raise ConfigError(
                "collector.backend=ray with env.name=vmas: VMAS steps all worlds as one batch; "
                "use collector.backend=local"
            )
        if importlib.util.find_spec("ray") is None:
            raise ConfigError(
                "collector.backend=ray needs the ray package: pip install -e '.[ray]'"
            )


#: ``resume`` of a sweep's job: skip it when finished, resume it when checkpointed, else start
RESUME_AUTO = "auto"


def load_arms(conf_dir: str) -> dict[str, dict]:
    """Each arm of ``<conf_dir>/arm/`` (its file's stem) and the ``attn`` settings it makes.

    Raises:
        ConfigError: an arm file whose ``arm`` is not its own name.
    """
    import glob
    import os

    arms = {}
    for path in sorted(glob.glob(os.path.join(conf_dir, "arm", "*.yaml"))):
        name = os.path.splitext(os.path.basename(path))[0]
        node = OmegaConf.load(path)
        if node.get("arm") != name:
            raise ConfigError(f"{path}: arm={node.get('arm')!r}, expected its file's name {name!r}")
        arms[name] = OmegaConf.to_container(node.get("attn", {}), resolve=False)
    return arms


def check_arm(cfg: DictConfig, arms: Mapping[str, Mapping]) -> None:
    """An arm's name says what the run runs: no ``attn.*`` override contradicts the arm's own.

    Raises:
        ConfigError: naming the arm, the key, the arm's value and the value given.
    """
    name = cfg.get("arm", None)
    if name is None:
        return
    if name not in arms:
        raise ConfigError(
            f"arm={name!r} is not an arm of conf/arm/: expected one of {sorted(arms)}"
        )
    for key, value in arms[name].items():
        given = cfg.attn.get(key)
        if given != value:
            raise ConfigError(
                f"arm={name} sets attn.{key}={value}, but attn.{key}={given} was given: a run "
                f"carries its arm's name, so drop the attn.{key} override or the arm"
            )


def _check_hooks(cfg: DictConfig) -> None:
    import importlib

    for i, hook in enumerate(cfg.get("hooks", None) or []):
        if hook.stage not in HOOK_STAGES:
            raise ConfigError(
                f"hooks[{i}].stage={hook.stage!r} is not a trainer stage: expected one of "
                f"{list(HOOK_STAGES)}"
            )
        module, sep, name = str(hook.fn).partition(":")
        try:
            fn = getattr(importlib.import_module(module), name) if sep and name else None
        except (ImportError, AttributeError) as err:
            raise ConfigError(f"hooks[{i}].fn={hook.fn!r} cannot be imported: {err}") from None
        if not callable(fn):
            raise ConfigError(
                f"hooks[{i}].fn={hook.fn!r}: expected module:function, a function of the trainer "
                "returning the hook"
            )


def _check_targets_are_derived(cfg: DictConfig) -> None:
    """Every field of the ``_target_`` nodes is still its interpolation: one source a value."""
    for name, schema in TARGETS.items():
        if name not in cfg:
            continue
        expected = OmegaConf.structured(schema)

        def walk(node, ref, prefix):
            for key in ref.keys():
                own = ref._get_node(key)
                if key == "_target_":
                    continue  # a class or factory of the user's own may replace ours
                if OmegaConf.is_interpolation(ref, key):
                    if not OmegaConf.is_interpolation(node, key):
                        source = own._value()[2:-1]
                        raise ConfigError(
                            f"{prefix}{key} is derived from {source}: set {source}="
                            f"{node[key]} instead (each value has one source)"
                        )
                elif OmegaConf.is_config(own):
                    walk(node._get_node(key), own, f"{prefix}{key}.")

        walk(cfg._get_node(name), expected, f"{name}.")


def validate_config(
    cfg: DictConfig,
    *,
    env_names: Collection[str] | None = None,
    vmas_scenarios: Collection[str] | None = None,
) -> None:
    """Check the constraints the schema types cannot express.

    The registries (normalizers, loggers) are read as they are, so plugins must be imported
    first (:func:`import_plugins`).

    Args:
        cfg (DictConfig): the composed configuration.

    Keyword Args:
        env_names (Collection[str], optional): the valid ``env.name`` values (the training
            script passes the envs registry's); ``None`` skips that check.
        vmas_scenarios (Collection[str], optional): the valid ``env.scenario`` values of
            ``env.name=vmas`` (``envs.vmas.vmas_scenarios()``); ``None`` skips that check.

    Raises:
        ConfigError: naming the first invalid key, its value and what was expected.
    """
    _check_targets_are_derived(cfg)
    _check_hooks(cfg)
    for key in (
        "attn.gamma",
        "algo.buffer_size",
        "algo.batch_size",
        "algo.steps_per_update",
        "algo.num_updates",
        "algo.policy_lr",
        "algo.critic_lr",
        "algo.critic_hidden_dim",
        "algo.policy_hidden_dim",
        "algo.attention_heads",
        "algo.critic_grad_clip_per_agent",
        "algo.policy_grad_clip",
        "env.num_envs",
        "env.episode_length",
        "experiment.episodes",
        "experiment.eval_episodes",
        "experiment.log_every_episodes",
        "experiment.attention_samples",
    ):
        _positive(cfg, key)
    for key in (
        "algo.alpha",
        "algo.attention_reg",
        "algo.policy_logit_reg",
        "algo.critic_weight_decay",
        "experiment.eval_every_episodes",
        "experiment.checkpoint_every_updates",
        "experiment.attention_every_episodes",
        "num_threads",
    ):
        _positive(cfg, key, strict=False)
    if not 0.0 <= cfg.algo.discount <= 1.0:
        raise ConfigError(
            f"algo.discount={cfg.algo.discount!r} is invalid: expected a value in [0, 1]"
        )
    if not 0.0 < cfg.algo.tau <= 1.0:
        raise ConfigError(f"algo.tau={cfg.algo.tau!r} is invalid: expected a value in (0, 1]")
    if cfg.algo.batch_size > cfg.algo.buffer_size:
        raise ConfigError(
            f"algo.batch_size={cfg.algo.batch_size} is larger than algo.buffer_size="
            f"{cfg.algo.buffer_size}: a batch cannot be drawn from a buffer smaller than itself"
        )
    if cfg.algo.critic_hidden_dim % cfg.algo.attention_heads:
        raise ConfigError(
            f"algo.critic_hidden_dim={cfg.algo.critic_hidden_dim} is not divisible by "
            f"algo.attention_heads={cfg.algo.attention_heads}"
        )
    known = logger_names()
    unknown = [name for name in cfg.loggers if name not in known]
    if unknown:
        raise ConfigError(
            f"loggers={list(cfg.loggers)} has unknown entries {unknown}: expected any of "
            f"{list(known)}"
        )
    _check_normalizer(cfg)
    _check_fused(cfg)
    _check_env_source(cfg, env_names, vmas_scenarios)
    _check_collection(cfg)
    _check_gamma_control(cfg)
    _check_actions(cfg)
    device = str(cfg.device)
    if not (device == "cpu" or device.startswith("cuda") or device.startswith("mps")):
        raise ConfigError(
            f"device={device!r} is invalid: expected 'cpu', 'cuda', 'cuda:N' or 'mps'"
        )
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"device={device!r}: CUDA is not available on this machine")
    # World k is seeded seed + 1000 k and the evaluation seed + 100_003 + 1000 k; numpy
    # takes seeds in [0, 2**32).
    worlds = max(int(cfg.env.num_envs), int(cfg.experiment.eval_episodes))
    top_seed = 2**32 - 1 - 100_003 - 1000 * worlds
    if isinstance(cfg.seed, bool) or not 0 <= cfg.seed <= top_seed:
        raise ConfigError(f"seed={cfg.seed!r} is invalid: expected an integer in [0, {top_seed}]")
    if cfg.cuda_graph and not device.startswith("cuda"):
        raise ConfigError(f"cuda_graph=true needs device=cuda, got device={device!r}")
    if cfg.cuda_graph and not normalizer_spec(cfg.attn.normalizer).capturable:
        raise ConfigError(
            f"cuda_graph=true with attn.normalizer={cfg.attn.normalizer}: only a capturable "
            "normalizer (softmax) runs inside a CUDA graph"
        )
    # A CUDA device's bf16 support is checked where the device is opened (the updater).
    try:
        check_precision(cfg.precision, "cpu" if device.startswith("cuda") else device)
    except ValueError as err:
        if cfg.precision in PRECISIONS and device.startswith("cuda"):
            return
        raise ConfigError(str(err)) from err


def load_callable(path: str, key: str):
    """The callable ``"module:attribute"`` (or ``"module.attribute"``) of config key ``key``.

    Raises:
        ConfigError: one line naming the key, the path and why it cannot be loaded.

    Examples:
        >>> load_callable("torchrl_sparse_attn.encoders:ConvEncoder", "algo.obs_encoder").__name__
        'ConvEncoder'
    """
    import importlib

    module_name, sep, attr = str(path).partition(":")
    if not sep:
        module_name, _, attr = str(path).rpartition(".")
    if not module_name or not attr:
        raise ConfigError(f"{key}={path!r}: expected 'module:callable' or 'module.callable'")
    try:
        obj = importlib.import_module(module_name)
    except Exception as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ConfigError(f"{key}={path!r}: cannot import module {module_name!r} ({reason})")
    for part in attr.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ConfigError(f"{key}={path!r}: module {module_name!r} has no {attr!r}")
    if not callable(obj):
        raise ConfigError(f"{key}={path!r}: {attr!r} is not callable")
    return obj


def _check_actions(cfg: DictConfig) -> None:
    """algo.action_kind, a learned temperature and the observation encoder."""
    a = cfg.algo
    kind = a.get("action_kind", "auto")
    if kind not in ACTION_KINDS:
        raise ConfigError(f"algo.action_kind={kind!r} is unknown: expected one of {ACTION_KINDS}")
    if a.get("learn_alpha", False):
        if kind == "discrete":
            raise ConfigError(
                "algo.learn_alpha=true tunes the temperature of continuous policies, not "
                "algo.action_kind=discrete"
            )
        if not a.alpha > 0:
            raise ConfigError(
                f"algo.alpha={a.alpha!r} is invalid: a learned temperature starts at alpha > 0"
            )
    _positive(cfg, "algo.alpha_lr")
    target = a.get("target_entropy", None)
    if target is not None and not (target == target and abs(target) != float("inf")):
        raise ConfigError(f"algo.target_entropy={target!r} is invalid: expected a finite number")
    if a.get("obs_encoder", None):
        load_callable(a.obs_encoder, "algo.obs_encoder")


def _check_normalizer(cfg: DictConfig) -> None:
    names = normalizer_names()
    name = cfg.attn.normalizer
    if name not in names:
        raise ConfigError(
            f"attn.normalizer={name!r} is not a registered normalizer: expected one of "
            f"{list(names)} (a plugin can register more: plugins=[module])"
        )
    declared = normalizer_spec(name).params
    if "gamma" in cfg.attn.options and "gamma" in declared:
        raise ConfigError(
            f"attn.options.gamma={cfg.attn.options.gamma}: γ is given once, as attn.gamma "
            f"(now {cfg.attn.gamma}); the schedule and a learned γ start from it too"
        )
    unknown = sorted(set(cfg.attn.options) - set(declared))
    if unknown:
        takes = sorted(declared) or "no options"
        raise ConfigError(
            f"attn.options={dict(cfg.attn.options)} has {unknown}, which normalizer {name!r} "
            f"does not take (it takes {takes})"
        )
    try:
        make_normalizer(name, **normalizer_kwargs(cfg.attn))
    except (TypeError, ValueError) as err:
        raise ConfigError(f"attn: {err}") from err


def normalizer_kwargs(attn) -> dict:
    """The keyword arguments of ``attn.normalizer`` as the critic builds it: ``attn.options``,
    plus ``attn.gamma`` for a normalizer that declares a ``gamma`` (γ has one source)."""
    kwargs = dict(attn.get("options", None) or {})
    if "gamma" in normalizer_spec(attn.normalizer).params:
        kwargs["gamma"] = float(attn.gamma)
    return kwargs

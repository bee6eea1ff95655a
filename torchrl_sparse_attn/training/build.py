"""From a training config to the library's pieces: modules, loss, optimizer settings, schedule.

One place turns the typed config (:mod:`torchrl_sparse_attn.training.config`) into objects, so that
``train.py`` and :func:`torchrl_sparse_attn.analysis.load_trained_modules` build a run's
networks the same way. ``cfg`` is a composed ``DictConfig`` or the plain dict a run saves in
``config.yaml`` / ``final_model.pt``.

Example:
    >>> from omegaconf import OmegaConf
    >>> from torchrl_sparse_attn.training.config import AlgoConfig, AttentionConfig
    >>> from torchrl_sparse_attn.testing import make_random_teams_env
    >>> cfg = OmegaConf.create({"algo": OmegaConf.structured(AlgoConfig(critic_hidden_dim=16,
    ...     policy_hidden_dim=16)), "attn": AttentionConfig(normalizer="sparsemax", gamma=0.1)})
    >>> actor, critic, loss = build_modules(cfg, make_random_teams_env())
    >>> critic.group_names, critic.module.normalizer
    (['scout', 'base'], make_normalizer('sparsemax', gamma=0.1))
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from typing import Any

from omegaconf import DictConfig, OmegaConf

from ..actor import MAACActor, make_maac_actor
from ..critic import SparseAttentionCritic
from ..gamma import GammaSchedule
from ..loss import MAACLoss
from ..specs import group_specs_from_env, termination_key
from ..updater import MAACOptimConfig
from .config import load_callable
from .schedule import MAACSchedule

__all__ = ["build_modules", "check_action_kind", "optim_config", "schedule_from_config"]


def _plain(obj: Any) -> Any:
    # Configs saved by earlier versions hold enum members (env name, normalizer, backend).
    if isinstance(obj, Mapping):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, enum.Enum):
        return obj.value
    return obj


def _as_config(cfg: DictConfig | Mapping) -> DictConfig:
    if isinstance(cfg, DictConfig):
        return cfg
    return OmegaConf.create(_plain(cfg))


def build_modules(
    cfg: DictConfig | Mapping, env, *, device: Any = None
) -> tuple[MAACActor, SparseAttentionCritic, MAACLoss]:
    """The critic (returning attention), the actor and the loss of a run, for ``env``'s groups.

    Args:
        cfg: the run's config (``algo`` and ``attn`` are read).
        env: a TorchRL multi-agent env whose specs give the groups and sizes.

    Keyword Args:
        device: where the modules go. Defaults to ``cfg.device`` if set, else the CPU.
    """
    cfg = _as_config(cfg)
    a, attn = cfg.algo, cfg.attn
    device = device if device is not None else cfg.get("device", None) or "cpu"
    specs = check_action_kind(env, a.get("action_kind", "auto"))
    # One encoder per group and network, from its observation shape before flattening
    encoder = a.get("obs_encoder", None)

    def encoders():
        if not encoder:
            return None
        factory = load_callable(encoder, "algo.obs_encoder")
        return {g: factory(spec.observation_shape) for g, spec in specs.items()}

    # The critic is built first: the order of parameter initialization is part of a seeded run.
    critic = SparseAttentionCritic.from_env(
        env,
        normalizer=attn.normalizer,
        # γ once: the critic's own, which the normalizer, a schedule and a learned γ start from
        gamma=float(attn.gamma),
        normalizer_kwargs=dict(attn.get("options", None) or {}),
        hidden_dim=a.critic_hidden_dim,
        n_heads=a.attention_heads,
        input_norm=a.input_norm,
        share_params=a.share_critic_params,
        return_attention=True,
        learn_gamma=bool(attn.get("learn_gamma", False)),
        gamma_min=float(attn.get("gamma_min", 1e-3)),
        gamma_max=float(attn.get("gamma_max", 10.0)),
        **_if_set(obs_encoders=encoders()),
    ).to(device)
    actor = make_maac_actor(
        env,
        hidden_dim=a.policy_hidden_dim,
        share_params=a.share_policy_params,
        input_norm=a.input_norm,
        **_if_set(obs_encoders=encoders()),
    ).to(device)
    target_entropy = a.get("target_entropy", None)
    loss = MAACLoss(
        actor,
        critic,
        alpha=a.alpha,
        attention_reg=a.attention_reg,
        policy_logit_reg=a.policy_logit_reg,
        **_if_set(
            learn_alpha=bool(a.get("learn_alpha", False)) or None,
            target_entropy=None if target_entropy is None else float(target_entropy),
        ),
    )
    terminated = termination_key(env, critic.group_names)
    if terminated != ("{group}", "terminated"):  # not the loss's default: VMAS, root-level done
        loss.set_keys(terminated=terminated)
    loss.make_value_estimator(gamma=a.discount)
    return actor, critic, loss


def _if_set(**kwargs) -> dict:
    """The keyword arguments that are not None: a discrete run's calls stay as they were."""
    return {k: v for k, v in kwargs.items() if v is not None}


def check_action_kind(env, kind: str = "auto") -> dict:
    """The env's group specs, checked against ``algo.action_kind``.

    Raises:
        ValueError: one line, when the env's actions are of the other kind (or MAAC cannot
            take them: :func:`~torchrl_sparse_attn.specs.group_specs_from_env`).
    """
    specs = group_specs_from_env(env)
    has = "continuous" if any(s.continuous for s in specs.values()) else "discrete"
    if kind not in ("auto", has):
        raise ValueError(
            f"algo.action_kind={kind} but the env's actions are {has} "
            f"({ {g: s.n_actions for g, s in specs.items()} } "
            f"{'dimensions' if has == 'continuous' else 'actions'} per group): use "
            f"algo.action_kind=auto or an env with {kind} actions"
        )
    return specs


def optim_config(cfg: DictConfig | Mapping) -> MAACOptimConfig:
    """The :class:`~torchrl_sparse_attn.updater.MAACOptimConfig` of ``cfg.algo``."""
    a = _as_config(cfg).algo
    return MAACOptimConfig(
        policy_lr=a.policy_lr,
        critic_lr=a.critic_lr,
        critic_weight_decay=a.critic_weight_decay,
        critic_grad_clip_per_agent=a.critic_grad_clip_per_agent,
        policy_grad_clip=a.policy_grad_clip,
        scale_shared_grads=a.scale_shared_grads,
        tau=a.tau,
        gamma_lr=float(_as_config(cfg).attn.get("gamma_lr", 1e-3)),
        alpha_lr=float(a.get("alpha_lr", 3e-4)),
    )


def gamma_schedule_from_config(cfg: DictConfig | Mapping) -> GammaSchedule | None:
    """The run's :class:`~torchrl_sparse_attn.gamma.GammaSchedule`, or None for a fixed γ."""
    attn = _as_config(cfg).attn
    kind = attn.get("gamma_schedule", "constant")
    if kind == "constant":
        return None
    return GammaSchedule(
        kind,
        start=float(attn.gamma),
        final=float(attn.gamma_final),
        anneal_episodes=int(attn.gamma_anneal_episodes),
    )


def schedule_from_config(cfg: DictConfig | Mapping) -> MAACSchedule:
    """The :class:`~.schedule.MAACSchedule` of ``cfg`` (budget and updates)."""
    cfg = _as_config(cfg)
    a = cfg.algo
    return MAACSchedule(
        episodes=cfg.experiment.episodes,
        episode_length=cfg.env.episode_length,
        num_envs=cfg.env.num_envs,
        steps_per_update=a.steps_per_update,
        num_updates=a.num_updates,
        batch_size=a.batch_size,
    )

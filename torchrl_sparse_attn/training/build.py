"""From a training config to the library's pieces: modules, loss, updater, schedule.

One place turns the typed config (:mod:`torchrl_sparse_attn.training.config`) into objects, by
:func:`hydra.utils.instantiate` on its ``_target_`` nodes, so that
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

from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from ..actor import MAACActor
from ..critic import SparseAttentionCritic
from ..gamma import GammaSchedule
from ..loss import MAACLoss
from ..specs import group_specs_from_env, termination_key
from ..updater import MAACOptimConfig, MAACUpdater
from .config import load_callable, typed_run_config
from .schedule import MAACSchedule

__all__ = [
    "build_modules",
    "build_updater",
    "check_action_kind",
    "gamma_schedule_from_config",
    "optim_config",
    "schedule_from_config",
]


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
    if isinstance(cfg, DictConfig) and "critic" in cfg:
        return cfg
    # a saved config (plain data) or a partial one: typed, its _target_ nodes derived again
    return typed_run_config(
        _plain(OmegaConf.to_container(cfg) if OmegaConf.is_config(cfg) else cfg)
    )


def build_modules(
    cfg: DictConfig | Mapping, env, *, device: Any = None
) -> tuple[MAACActor, SparseAttentionCritic, MAACLoss]:
    """The critic (returning attention), the actor and the loss of a run, for ``env``'s groups.

    Instantiates the config's ``critic``, ``actor`` and ``loss`` nodes
    (:func:`hydra.utils.instantiate`), whose values are the keys ``attn.*`` and ``algo.*``.

    Args:
        cfg: the run's config.
        env: a TorchRL multi-agent env whose specs give the groups and sizes.

    Keyword Args:
        device: where the modules go. Defaults to ``cfg.device`` if set, else the CPU.
    """
    cfg = _as_config(cfg)
    device = device if device is not None else cfg.get("device", None) or "cpu"
    a = cfg.algo
    specs = check_action_kind(env, a.get("action_kind", "auto"))
    # One encoder per group and network, from its observation shape before flattening
    encoder = a.get("obs_encoder", None)

    def encoders():
        if not encoder:
            return None
        factory = load_callable(encoder, "algo.obs_encoder")
        return {g: factory(spec.observation_shape) for g, spec in specs.items()}

    # The critic is built first: the order of parameter initialization is part of a seeded run.
    critic = instantiate(cfg.critic, env, _convert_="all", **_if_set(obs_encoders=encoders())).to(
        device
    )
    actor = instantiate(cfg.actor, env, _convert_="all", **_if_set(obs_encoders=encoders())).to(
        device
    )
    loss = instantiate(cfg.loss, actor, critic, _convert_="all")
    terminated = termination_key(env, critic.group_names)
    if terminated != ("{group}", "terminated"):  # not the loss's default: VMAS, root-level done
        loss.set_keys(terminated=terminated)
    loss.make_value_estimator(gamma=cfg.algo.discount)
    return actor, critic, loss


def build_updater(cfg: DictConfig | Mapping, loss: MAACLoss) -> MAACUpdater:
    """The run's :class:`~torchrl_sparse_attn.MAACUpdater` (its ``updater`` node)."""
    return instantiate(_as_config(cfg).updater, loss, _convert_="all")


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
    """The :class:`~torchrl_sparse_attn.updater.MAACOptimConfig` of the run (``updater.optim``)."""
    return instantiate(_as_config(cfg).updater.optim, _convert_="all")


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
    """The :class:`~.schedule.MAACSchedule` of the run (``trainer.schedule``)."""
    return instantiate(_as_config(cfg).trainer.schedule, _convert_="all")

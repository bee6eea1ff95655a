"""Train MAAC / SparseMAAC on the paper's environments.

    python train.py env=rover_tower attn=sparsemax attn.gamma=0.01
    python train.py -m seed=0,1,2 attn.gamma=1,0.1,0.01 attn=sparsemax
    python train.py experiment=quick
    python train.py ... resume=<run dir>

This script only composes library pieces: the environment (``envs``), the critic, actor and loss
(``torchrl_sparse_attn``) and :class:`~torchrl_sparse_attn.trainer.MAACTrainer`, which runs MAAC's
schedule. Outputs go to Hydra's run directory: ``config.yaml`` (resolved), ``metrics.csv``,
TorchRL logger files, ``attention/``, ``checkpoint.pt`` and ``final_model.pt``.
"""

from __future__ import annotations

import gc
import io
import os
import sys
import warnings

import hydra
from omegaconf import DictConfig, OmegaConf

from torchrl_sparse_attn.config import register_configs, validate_config

register_configs()
warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")


def _threads(cfg: DictConfig) -> int:
    """Torch threads for this job: explicit, or the cores shared by the jobs running at once."""
    if cfg.num_threads:
        return int(cfg.num_threads)
    cores = (
        len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    )
    jobs = 1
    try:
        from hydra.core.hydra_config import HydraConfig

        launcher = HydraConfig.get().launcher
        n_jobs = launcher.get("n_jobs", None)
        if n_jobs is not None:
            jobs = cores if int(n_jobs) < 0 else int(n_jobs)
    except ValueError:  # not running under Hydra
        pass
    return max(1, cores // max(1, jobs))


def run(cfg: DictConfig, out_dir: str):
    """Build everything from ``cfg`` and train; returns the finished trainer (``trainer.last_row``)."""
    validate_config(cfg)
    import numpy as np
    import torch

    torch.set_num_threads(_threads(cfg))
    from envs.torchrl import env_rng_state, make_torchrl_env, set_env_rng_state
    from torchrl_sparse_attn import MAACLoss, SparseAttentionCritic, make_maac_actor
    from torchrl_sparse_attn.checkpoint import atomic_write_bytes, config_fingerprint
    from torchrl_sparse_attn.trainer import MAACOptimConfig, MAACSchedule, MAACTrainer

    if str(cfg.device).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={cfg.device!r} but CUDA is not available on this machine")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)

    env_kwargs = dict(cfg.env.options)
    env_kwargs["max_cycles"] = cfg.env.episode_length
    env = make_torchrl_env(
        cfg.env.name.value,
        num_envs=cfg.env.num_envs,
        backend=cfg.env.backend.value,
        seed=cfg.seed,
        **env_kwargs,
    )
    # Evaluation always uses the vectorized backend: identical dynamics, no effect on training
    # streams; its tensors live on the learner's device since env.rollout moves nothing.
    eval_env = make_torchrl_env(
        cfg.env.name.value,
        num_envs=cfg.experiment.eval_episodes,
        backend="vectorized",
        seed=cfg.seed + 100_003,
        device=cfg.device,
        **env_kwargs,
    )
    a = cfg.algo
    critic = SparseAttentionCritic.from_env(
        env,
        normalizer=cfg.attn.normalizer.value,
        gamma=cfg.attn.gamma,
        hidden_dim=a.critic_hidden_dim,
        n_heads=a.attention_heads,
        input_norm=a.input_norm,
        share_params=a.share_critic_params,
        return_attention=True,
    ).to(cfg.device)
    actor = make_maac_actor(
        env,
        hidden_dim=a.policy_hidden_dim,
        share_params=a.share_policy_params,
        input_norm=a.input_norm,
    ).to(cfg.device)
    loss = MAACLoss(
        actor,
        critic,
        alpha=a.alpha,
        attention_reg=a.attention_reg,
        policy_logit_reg=a.policy_logit_reg,
    )
    loss.make_value_estimator(gamma=a.discount)

    schedule = MAACSchedule(
        episodes=cfg.experiment.episodes,
        episode_length=cfg.env.episode_length,
        num_envs=cfg.env.num_envs,
        steps_per_update=a.steps_per_update,
        num_updates=a.num_updates,
        batch_size=a.batch_size,
    )
    optim = MAACOptimConfig(
        policy_lr=a.policy_lr,
        critic_lr=a.critic_lr,
        critic_weight_decay=a.critic_weight_decay,
        critic_grad_clip_per_agent=a.critic_grad_clip_per_agent,
        policy_grad_clip=a.policy_grad_clip,
        scale_shared_grads=a.scale_shared_grads,
        tau=a.tau,
    )
    loggers = _make_loggers(cfg, out_dir)
    # Everything but where to resume from and how to display progress defines the run.
    identity = OmegaConf.masked_copy(
        cfg, [k for k in cfg.keys() if k not in ("resume", "progress", "loggers")]
    )
    trainer = MAACTrainer(
        env,
        actor,
        critic,
        loss,
        schedule,
        optim=optim,
        buffer_size=a.buffer_size,
        standardize_rewards=a.standardize_rewards,
        eval_env=eval_env,
        eval_every_episodes=cfg.experiment.eval_every_episodes,
        log_every_episodes=cfg.experiment.log_every_episodes,
        checkpoint_every_updates=cfg.experiment.checkpoint_every_updates,
        attention_every_episodes=cfg.experiment.attention_every_episodes,
        attention_samples=cfg.experiment.attention_samples,
        checkpoint_buffer=cfg.experiment.checkpoint_buffer,
        out_dir=out_dir,
        loggers=loggers,
        report_group=cfg.env.report_group,
        seed=cfg.seed,
        device=cfg.device,
        fingerprint=config_fingerprint(OmegaConf.to_yaml(identity)),
        env_rng_state=env_rng_state,
        set_env_rng_state=set_env_rng_state,
        progress=cfg.progress and sys.stderr.isatty(),
    )
    if cfg.resume:
        trainer.resume(cfg.resume)
    row = trainer.train()
    final = io.BytesIO()
    torch.save(
        {
            "actor": actor.state_dict(),
            "critic": critic.state_dict(),
            "config": OmegaConf.to_container(cfg, resolve=True),
        },
        final,
    )
    atomic_write_bytes(os.path.join(out_dir, "final_model.pt"), final.getvalue())
    # the collector closed the training env when it shut down
    eval_env.close()
    summary = ", ".join(
        f"{k}={row[k]:.3f}"
        for k in ("train_return", "eval_greedy_return", "eval_sampled_return")
        if k in row
    )
    c = trainer.counters
    print(
        f"done: {c['episodes']} episodes, {c['transitions']} frames, {c['updates']} updates in "
        f"{c['wall_time']:.1f} s ({c['transitions'] / max(c['wall_time'], 1e-9):.0f} frames/s); {summary}; "
        f"outputs in {out_dir}",
        flush=True,
    )
    return trainer


def _make_loggers(cfg: DictConfig, out_dir: str) -> list:
    from torchrl.record.loggers import get_logger

    loggers = []
    for name in cfg.loggers:
        if name == "wandb":
            try:
                import wandb  # noqa: F401
            except ImportError as err:
                raise ValueError(
                    "loggers contains 'wandb' but the wandb package is not installed"
                ) from err
        if name == "tensorboard":
            try:
                import tensorboard  # noqa: F401
            except ImportError as err:
                raise ValueError(
                    "loggers contains 'tensorboard' but tensorboard is not installed"
                ) from err
        loggers.append(
            get_logger(name, logger_name=os.path.join(out_dir, "logs"), experiment_name=name)
        )
    return loggers


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig

    out_dir = cfg.resume if cfg.resume else HydraConfig.get().runtime.output_dir
    if cfg.resume and not os.path.isdir(cfg.resume):
        raise ValueError(f"resume={cfg.resume!r} is not a run directory")
    validate_config(cfg)
    if not cfg.resume:
        from torchrl_sparse_attn.checkpoint import atomic_write_bytes

        atomic_write_bytes(
            os.path.join(out_dir, "config.yaml"), OmegaConf.to_yaml(cfg, resolve=True).encode()
        )
    row = run(cfg, out_dir).last_row
    # Under a multirun every job runs in this process: free this job's replay buffer (GBs for
    # CTC at MAAC's 10^6 transitions) before the next job allocates its own.
    gc.collect()
    return float(row.get("eval_greedy_return", float("nan")))


if __name__ == "__main__":
    main()

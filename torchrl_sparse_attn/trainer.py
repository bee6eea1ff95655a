"""MAAC's training schedule as a reusable trainer over TorchRL pieces.

:class:`MAACTrainer` runs the reference code's loop with TorchRL components: a
:class:`~torchrl.collectors.Collector` steps a batched multi-agent env one step at a time (all
worlds together), transitions go into a TorchRL replay buffer, and whenever MAAC would update
(``t % steps_per_update < num_envs`` once the buffer holds a batch) it runs ``num_updates`` rounds
of critic step, policy step and target update. It evaluates, logs, saves attention weights and
writes resumable checkpoints. It holds no algorithm of its own: the math is in the critic, the
actor and :class:`~torchrl_sparse_attn.loss.MAACLoss`.

Example:
    >>> sched = MAACSchedule(episodes=24, episode_length=25, num_envs=12, batch_size=1024)
    >>> counts = sched.counts()
    >>> counts["env_steps"], counts["transitions"]
    (50, 600)
"""

from __future__ import annotations

import csv
import io
import math
import os
import random
import time
import warnings
from collections import OrderedDict, deque
from dataclasses import asdict, dataclass
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate

from .analysis import snapshot_statistics
from .checkpoint import atomic_write_bytes, load_checkpoint, save_checkpoint
from .replay import make_standardized_replay_buffer

__all__ = ["MAACSchedule", "MAACOptimConfig", "MAACTrainer", "clip_grad_norm_per_agent"]


@dataclass
class MAACSchedule:
    """When MAAC collects, updates and stops.

    Args:
        episodes (int): training episodes, summed over worlds (MAAC runs
            ``ceil(episodes / num_envs)`` synchronous rounds of ``num_envs`` episodes).
        episode_length (int): steps per episode.
        num_envs (int): worlds stepped together.
        steps_per_update (int): transitions between two rounds of updates. Defaults to ``100``.
        num_updates (int): updates per round. Defaults to ``4``.
        batch_size (int): transitions per update; updates start once the buffer holds this many.
            Defaults to ``1024``.
    """

    episodes: int
    episode_length: int
    num_envs: int
    steps_per_update: int = 100
    num_updates: int = 4
    batch_size: int = 1024

    def __post_init__(self) -> None:
        for name in (
            "episodes",
            "episode_length",
            "num_envs",
            "steps_per_update",
            "num_updates",
            "batch_size",
        ):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(
                    f"MAACSchedule.{name}={value!r} is invalid: expected an integer >= 1"
                )

    @property
    def rounds(self) -> int:
        """Synchronous episode rounds (all worlds reset together)."""
        return math.ceil(self.episodes / self.num_envs)

    @property
    def env_steps(self) -> int:
        """Batched env steps (each advances every world by one step)."""
        return self.rounds * self.episode_length

    def update_due(self, transitions: int, buffer_len: int) -> bool:
        """MAAC's test after pushing a step: ``t % steps_per_update < num_envs`` with a full batch."""
        return buffer_len >= self.batch_size and transitions % self.steps_per_update < self.num_envs

    def counts(self) -> dict[str, int]:
        """Env steps, transitions, update rounds and updates of a whole run, without running it."""
        rounds = 0
        for step in range(1, self.env_steps + 1):
            t = step * self.num_envs
            rounds += self.update_due(t, t)
        return {
            "env_steps": self.env_steps,
            "transitions": self.env_steps * self.num_envs,
            "episodes": self.rounds * self.num_envs,
            "update_rounds": rounds,
            "updates": rounds * self.num_updates,
            "target_updates": rounds * self.num_updates,
        }


@dataclass
class MAACOptimConfig:
    """Optimizer settings of MAAC (Adam for both, critic weight decay, the clip norms).

    Args:
        policy_lr (float): Defaults to ``1e-3``.
        critic_lr (float): Defaults to ``1e-3``.
        critic_weight_decay (float): Defaults to ``1e-3``.
        critic_grad_clip_per_agent (float): the critic's clip is this times the agent count.
            Defaults to ``10.0``.
        policy_grad_clip (float): clip of each agent's policy gradient. Defaults to ``0.5``.
        scale_shared_grads (bool): scale the critic's shared gradients by ``1 / n_agents``.
            Defaults to ``True``.
        tau (float): Polyak factor of the targets. Defaults to ``1e-3``.
    """

    policy_lr: float = 1e-3
    critic_lr: float = 1e-3
    critic_weight_decay: float = 1e-3
    critic_grad_clip_per_agent: float = 10.0
    policy_grad_clip: float = 0.5
    scale_shared_grads: bool = True
    tau: float = 1e-3


def clip_grad_norm_per_agent(
    params: Iterable[torch.Tensor], n_agents: int, max_norm: float
) -> torch.Tensor:
    """Clip the gradient norm of each agent separately when parameters are stacked over agents.

    Every tensor's leading dimension indexes agents (as in TorchRL's multi-agent nets with
    unshared parameters); agent ``k``'s norm is taken over the ``k``-th slice of all of them,
    which is what clipping ``n_agents`` separate policies would do.

    Returns:
        the ``[n_agents]`` norms before clipping.
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(n_agents)
    for g in grads:
        if g.shape[:1] != (n_agents,):
            raise ValueError(
                f"a stacked parameter has leading shape {tuple(g.shape[:1])}, expected ({n_agents},)"
            )
    sq = torch.stack([g.reshape(n_agents, -1).float().pow(2).sum(-1) for g in grads]).sum(0)
    norms = sq.sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(scale.to(g.dtype).view(-1, *([1] * (g.dim() - 1))))
    return norms


class MAACTrainer:
    """MAAC's training loop over TorchRL pieces: collector, replay buffer, loss, target updater.

    Args:
        env (EnvBase): batched multi-agent env (batch size ``[num_envs]``), truncating every
            episode at ``schedule.episode_length``.
        actor: the combined policy (a TensorDictModule writing ``(group, "action")``).
        critic: the :class:`~torchrl_sparse_attn.SparseAttentionCritic`.
        loss: the :class:`~torchrl_sparse_attn.MAACLoss` built from ``actor`` and ``critic``.
        schedule (MAACSchedule): budget and update schedule.

    Keyword Args:
        optim (MAACOptimConfig): optimizer settings. Defaults to MAAC's.
        replay_buffer (TensorDictReplayBuffer, optional): defaults to a uniform buffer of
            ``buffer_size`` transitions with the reward standardization.
        buffer_size (int): used when ``replay_buffer`` is not given. Defaults to ``1_000_000``.
        standardize_rewards (bool): used when ``replay_buffer`` is not given. Defaults to ``True``.
        eval_env (EnvBase, optional): env for evaluation (one episode per world).
        eval_every_episodes (int): 0 evaluates only at the end. Defaults to ``1000``.
        log_every_episodes (int): Defaults to ``120``.
        checkpoint_every_updates (int): 0 saves only at the end. Defaults to ``2000``.
        attention_every_episodes (int): 0 never saves attention weights. Defaults to ``1000``.
        attention_samples (int): transitions whose attention is saved. Defaults to ``256``.
        checkpoint_buffer (bool): include the replay buffer in checkpoints. Defaults to ``True``.
        out_dir (str, optional): where logs, attention weights and checkpoints go; ``None``
            writes nothing.
        loggers (sequence of torchrl Loggers): receive every logged scalar.
        report_group (str, optional): the group whose mean return is reported as ``return``;
            defaults to the first group.
        seed (int): seeds the replay buffer's sampler and the evaluations. Defaults to ``0``.
        device: learner device (networks, losses, replay storage). Defaults to ``"cpu"``.
        fingerprint (str): identifies the configuration in checkpoints. Defaults to ``""``.
        env_rng_state (callable, optional): ``(env) -> state`` of the env's random streams as they
            were before the latest reset; with ``set_env_rng_state`` it makes resuming exact.
        set_env_rng_state (callable, optional): ``(env, state) -> None``, restores it.
        progress (bool): show a tqdm progress bar. Defaults to ``False``.
    """

    def __init__(
        self,
        env: EnvBase,
        actor: torch.nn.Module,
        critic: torch.nn.Module,
        loss: torch.nn.Module,
        schedule: MAACSchedule,
        *,
        optim: MAACOptimConfig | None = None,
        replay_buffer: TensorDictReplayBuffer | None = None,
        buffer_size: int = 1_000_000,
        standardize_rewards: bool = True,
        eval_env: EnvBase | None = None,
        eval_every_episodes: int = 1000,
        log_every_episodes: int = 120,
        checkpoint_every_updates: int = 2000,
        attention_every_episodes: int = 1000,
        attention_samples: int = 256,
        checkpoint_buffer: bool = True,
        out_dir: str | None = None,
        loggers: Sequence[Any] = (),
        report_group: str | None = None,
        seed: int = 0,
        device: Any = "cpu",
        fingerprint: str = "",
        env_rng_state: Callable[[EnvBase], Any] | None = None,
        set_env_rng_state: Callable[[EnvBase, Any], None] | None = None,
        progress: bool = False,
    ) -> None:
        self.env = env
        self.eval_env = eval_env
        self.actor = actor
        self.critic = critic
        self.loss = loss
        self.schedule = schedule
        self.optim_cfg = optim or MAACOptimConfig()
        self.device = torch.device(device)
        self.groups = list(critic.group_names)
        self.n_agents = {g: critic.group_specs[g].n_agents for g in self.groups}
        self.total_agents = sum(self.n_agents.values())
        if report_group is not None and report_group not in self.groups:
            raise ValueError(
                f"report_group={report_group!r} is not a group of the critic: {self.groups}"
            )
        self.report_group = report_group or self.groups[0]
        if tuple(env.batch_size) != (schedule.num_envs,):
            raise ValueError(
                f"env batch size {tuple(env.batch_size)} does not match schedule.num_envs={schedule.num_envs}"
            )
        self.eval_every = eval_every_episodes
        self.log_every = log_every_episodes
        self.checkpoint_every = checkpoint_every_updates
        self.attention_every = attention_every_episodes
        self.attention_samples = attention_samples
        self.checkpoint_buffer = checkpoint_buffer
        self.out_dir = out_dir
        self.loggers = list(loggers)
        self.seed = seed
        self.fingerprint = fingerprint
        self._env_rng_state = env_rng_state
        self._set_env_rng_state = set_env_rng_state
        self.progress = progress

        self.replay_buffer = replay_buffer or self._make_replay_buffer(
            buffer_size, standardize_rewards
        )
        self.replay_buffer.set_rng(torch.Generator().manual_seed(seed))
        o = self.optim_cfg
        # The modules' parameters are the loss's live parameters (convert_to_functional shares them).
        # fused Adam: one kernel for all tensors instead of a dozen small ops per parameter
        fused = {"fused": True} if self.device.type in ("cpu", "cuda") else {}
        self.critic_optim = torch.optim.Adam(
            critic.parameters(), lr=o.critic_lr, weight_decay=o.critic_weight_decay, **fused
        )
        self.actor_optim = torch.optim.Adam(actor.parameters(), lr=o.policy_lr, **fused)
        self.target_updater = SoftUpdate(loss, tau=o.tau)
        self._shared_critic_params = list(loss.critic_shared_parameters())
        self._policy_clip_groups = self._make_policy_clip_groups()

        self.counters = {
            "env_steps": 0,
            "transitions": 0,
            "episodes": 0,
            "updates": 0,
            "update_rounds": 0,
            "evaluations": 0,
            "log_rows": 0,
            "next_log": self.log_every,
            "next_eval": self.eval_every if self.eval_every else -1,
            "next_attention": self.attention_every if self.attention_every else -1,
            "next_checkpoint": self.checkpoint_every if self.checkpoint_every else -1,
            "wall_time": 0.0,
            "collect_time": 0.0,
            "update_time": 0.0,
        }
        self._episode_returns: dict[str, deque] = {
            g: deque(maxlen=max(self.log_every, schedule.num_envs)) for g in self.groups
        }
        self._running_return = {
            g: torch.zeros(schedule.num_envs, self.n_agents[g]) for g in self.groups
        }
        self._last_losses: dict[str, float] = {}
        self._last_eval: dict[str, float] = {}
        self._recent = deque(maxlen=max(1, math.ceil(attention_samples / schedule.num_envs)))
        self._csv_columns: list[str] | None = None
        self.last_row: dict[str, float] = {}

    # ------------------------------------------------------------------ pieces
    def _make_replay_buffer(self, buffer_size: int, standardize: bool) -> TensorDictReplayBuffer:
        storage = LazyTensorStorage(buffer_size, device=self.device)
        if standardize:
            return make_standardized_replay_buffer(
                buffer_size,
                groups=self.groups,
                batch_size=self.schedule.batch_size,
                storage=storage,
            )
        return TensorDictReplayBuffer(
            storage=storage, sampler=RandomSampler(), batch_size=self.schedule.batch_size
        )

    def _make_policy_clip_groups(self) -> list[tuple[list[torch.Tensor], int]]:
        """Parameters of each policy: per group, stacked over agents or shared by the group."""
        groups = getattr(self.actor, "policy_parameter_groups", None)
        if groups is None:  # another actor: clip it as one policy
            return [(list(self.actor.parameters()), 1)]
        return [(list(params), n) for params, n in groups()]

    def _stored_keys(self) -> list:
        keys = []
        for g in self.groups:
            keys += [
                (g, "observation"),
                (g, "action"),
                ("next", g, "observation"),
                ("next", g, "reward"),
                ("next", g, "terminated"),
                ("next", g, "truncated"),
                ("next", g, "done"),
            ]
        return keys

    # ------------------------------------------------------------------ update
    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One MAAC update: critic step, policy step, target update."""
        o = self.optim_cfg
        self.actor.train()
        self.critic.train()
        batch = batch.to(self.device)

        self.critic_optim.zero_grad(set_to_none=True)
        loss_q, meta_q = self.loss.qvalue_loss(batch)
        loss_q.backward()
        if o.scale_shared_grads:
            for p in self._shared_critic_params:
                if p.grad is not None:
                    p.grad.mul_(1.0 / self.total_agents)
        critic_norm = torch.nn.utils.clip_grad_norm_(
            self.critic_optim.param_groups[0]["params"],
            o.critic_grad_clip_per_agent * self.total_agents,
        )
        self.critic_optim.step()

        self.actor_optim.zero_grad(set_to_none=True)
        loss_pi, meta_pi = self.loss.actor_loss(batch)
        loss_pi.backward()
        for params, n in self._policy_clip_groups:
            if n > 1:
                clip_grad_norm_per_agent(params, n, o.policy_grad_clip)
            else:
                torch.nn.utils.clip_grad_norm_(params, o.policy_grad_clip)
        self.actor_optim.step()
        self.target_updater.step()

        out = {
            "loss_qvalue": float(loss_q.detach()),
            "loss_actor": float(loss_pi.detach()),
            "critic_grad_norm": float(critic_norm),
        }
        for meta in (meta_q, meta_pi):
            for k, v in _flat_scalars(meta).items():
                out[k] = v
        return out

    # ------------------------------------------------------------------ evaluation
    @torch.no_grad()
    def evaluate(self) -> dict[str, float]:
        """Greedy and sampled returns (per-episode sum, averaged over agents) on ``eval_env``."""
        if self.eval_env is None:
            return {}
        results = {}
        self.actor.eval()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed + 7919)
            for mode, exploration in (
                ("greedy", ExplorationType.DETERMINISTIC),
                ("sampled", ExplorationType.RANDOM),
            ):
                self.eval_env.set_seed(self.seed + 100_003)
                with set_exploration_type(exploration):
                    rollout = self.eval_env.rollout(
                        self.schedule.episode_length, policy=self.actor, break_when_any_done=False
                    )
                for g in self.groups:
                    ret = rollout["next", g, "reward"].sum(-3)  # over time: [E, n, 1]
                    results[f"eval_{mode}_return/{g}"] = float(ret.mean())
                results[f"eval_{mode}_return"] = results[f"eval_{mode}_return/{self.report_group}"]
        return results

    # ------------------------------------------------------------------ attention
    @torch.no_grad()
    def attention_snapshot(self) -> dict[str, torch.Tensor]:
        """Attention of the critic (eval mode) on the most recently collected transitions."""
        if not self._recent:
            return {}
        td = torch.cat(list(self._recent), 0)[: self.attention_samples].to(self.device)
        self.critic.eval()
        out = self.critic(td.clone(False))
        snap = {
            g: out[g, "attention"].cpu() for g in self.groups if (g, "attention") in out.keys(True)
        }
        # The observations let an analysis recover ground truth (e.g. Rover-Tower's pairing).
        snap["_observation"] = {g: td[g, "observation"].cpu() for g in self.groups}
        return snap

    def _save_attention(self) -> dict[str, float]:
        snap = self.attention_snapshot()
        stats = {}
        has_attention = all(g in snap for g in self.groups)
        if has_attention:
            per_group = snapshot_statistics(
                {
                    "groups": self.groups,
                    "n_agents": self.n_agents,
                    "attention": {g: snap[g] for g in self.groups},
                }
            )
            for g, s in per_group.items():
                for key in ("entropy", "support", "zero_fraction"):
                    for h, v in enumerate(s[key].tolist()):
                        stats[f"attn_{key}/{g}/head{h}"] = v
                    stats[f"attn_{key}/{g}"] = float(s[key].mean())
        if self.out_dir is not None and has_attention:
            path = os.path.join(
                self.out_dir, "attention", f"episode_{self.counters['episodes']:07d}.pt"
            )
            # float32: float16 would flush tiny softmax weights to 0 and fake sparsity
            payload = {g: snap[g].float() for g in self.groups if g in snap}
            payload["_observation"] = {
                g: o.to(torch.float16) for g, o in snap["_observation"].items()
            }
            payload["_meta"] = {
                "episodes": self.counters["episodes"],
                "updates": self.counters["updates"],
                "groups": self.groups,
                "n_agents": self.n_agents,
            }
            buf = io.BytesIO()
            torch.save(payload, buf)
            atomic_write_bytes(path, buf.getvalue())
        return stats

    # ------------------------------------------------------------------ logging
    def _log_row(self, extra: Mapping[str, float]) -> dict[str, float]:
        c = self.counters
        row: dict[str, float] = {
            "episodes": c["episodes"],
            "frames": c["transitions"],
            "updates": c["updates"],
            "wall_time": round(c["wall_time"], 3),
            "frames_per_s": c["transitions"] / max(c["wall_time"], 1e-9),
            "collect_share": c["collect_time"] / max(c["wall_time"], 1e-9),
        }
        for g in self.groups:
            rets = self._episode_returns[g]
            row[f"train_return/{g}"] = float(np.mean(rets)) if rets else float("nan")
        row["train_return"] = row[f"train_return/{self.report_group}"]
        row.update(self._last_losses)
        row.update(extra)
        if self.out_dir is not None:
            self._append_csv(row)
        for logger in self.loggers:
            for k, v in row.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    logger.log_scalar(k, v, step=c["transitions"])
        c["log_rows"] += 1
        return row

    def _append_csv(self, row: Mapping[str, float]) -> None:
        path = os.path.join(self.out_dir, "metrics.csv")
        if self._csv_columns is None:
            self._csv_columns = self._read_csv_columns(path) or list(row)
        new = [k for k in row if k not in self._csv_columns]
        if new:
            # A column that appears later (first evaluation, first attention snapshot): rewrite
            # the file with the wider header so every row keeps one schema.
            self._csv_columns += new
            rows = self._read_csv_rows(path)
            self._write_csv(path, rows)
        exists = os.path.exists(path)
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self._csv_columns, restval="")
            if not exists:
                writer.writeheader()
            writer.writerow({k: _fmt(v) for k, v in row.items()})
            f.flush()
            os.fsync(f.fileno())

    @staticmethod
    def _read_csv_columns(path: str) -> list[str] | None:
        if not os.path.exists(path):
            return None
        with open(path, newline="") as f:
            header = next(csv.reader(f), None)
        return list(header) if header else None

    @staticmethod
    def _read_csv_rows(path: str) -> list[dict]:
        if not os.path.exists(path):
            return []
        with open(path, newline="") as f:
            return list(csv.DictReader(f))

    def _write_csv(self, path: str, rows: list[dict]) -> None:
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=self._csv_columns, restval="")
        writer.writeheader()
        for r in rows:
            writer.writerow(r)
        atomic_write_bytes(path, buf.getvalue().encode())

    # ------------------------------------------------------------------ checkpoints
    @property
    def checkpoint_path(self) -> str | None:
        return None if self.out_dir is None else os.path.join(self.out_dir, "checkpoint.pt")

    def state_dict(self) -> dict:
        """Everything a resumed run needs to continue exactly."""
        state = {
            "loss": self.loss.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "target_updater": self.target_updater.state_dict(),
            "counters": dict(self.counters),
            "episode_returns": {g: list(v) for g, v in self._episode_returns.items()},
            "last_losses": dict(self._last_losses),
            "rng": {
                "torch": torch.get_rng_state(),
                "numpy": np.random.get_state(),
                "python": random.getstate(),
            },
            "schedule": asdict(self.schedule),
            "recent": list(self._recent),
        }
        if self.checkpoint_buffer:
            state["replay_buffer"] = _trim_buffer_state(self.replay_buffer.state_dict())
        if self._env_rng_state is not None:
            state["env_rng"] = self._env_rng_state(self.env)
        return state

    def load_state_dict(self, state: Mapping) -> None:
        self.loss.load_state_dict(state["loss"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.target_updater.load_state_dict(state["target_updater"])
        self.counters.update(state["counters"])
        for g, v in state["episode_returns"].items():
            self._episode_returns[g].clear()
            self._episode_returns[g].extend(v)
        self._last_losses = dict(state["last_losses"])
        self._recent.clear()
        self._recent.extend(state.get("recent", []))
        if "replay_buffer" in state:
            self.replay_buffer.load_state_dict(_pad_buffer_state(state["replay_buffer"]))
        self._resume_rng = state["rng"]
        self._resume_env_rng = state.get("env_rng")

    def save(self) -> None:
        """Write a checkpoint atomically (the previous one is kept as ``checkpoint.pt.prev``)."""
        if self.checkpoint_path is None:
            return
        save_checkpoint(self.checkpoint_path, self.state_dict(), fingerprint=self.fingerprint)

    def resume(self, run_dir: str) -> None:
        """Load the checkpoint of ``run_dir`` and truncate its log to the checkpointed rows."""
        path = os.path.join(run_dir, "checkpoint.pt")
        state = load_checkpoint(path, fingerprint=self.fingerprint, map_location=self.device)
        if "replay_buffer" not in state:
            warnings.warn(
                "the checkpoint holds no replay buffer: the resumed run restarts from an empty one"
            )
        self.load_state_dict(state)
        if self.out_dir is not None:
            csv_path = os.path.join(self.out_dir, "metrics.csv")
            rows = self._read_csv_rows(csv_path)[: self.counters["log_rows"]]
            self._csv_columns = self._read_csv_columns(csv_path)
            if self._csv_columns is not None:
                self._write_csv(csv_path, rows)

    # ------------------------------------------------------------------ the loop
    def _make_collector(self) -> Collector:
        return Collector(
            self.env,
            self.actor,
            frames_per_batch=self.schedule.num_envs,
            total_frames=-1,
            exploration_type=ExplorationType.RANDOM,
            env_device="cpu",
            policy_device=self.device,
            storing_device="cpu",
            auto_register_policy_transforms=False,
            # TorchRL writes ("collector", "traj_ids"), which would clash with an agent group
            # named "collector" (Treasure Collection); MAAC needs no trajectory ids.
            track_traj_ids=False,
        )

    def train(self) -> dict[str, float]:
        """Run (or continue) the schedule; returns the final log row."""
        s = self.schedule
        c = self.counters
        if (
            getattr(self, "_resume_env_rng", None) is not None
            and self._set_env_rng_state is not None
        ):
            self._set_env_rng_state(self.env, self._resume_env_rng)
        elif getattr(self, "_resume_rng", None) is not None:
            warnings.warn(
                "no env random-stream hooks: the resumed run is not an exact continuation"
            )
        self.actor.eval()
        collector = self._make_collector()
        if getattr(self, "_resume_rng", None) is not None:
            torch.set_rng_state(self._resume_rng["torch"])
            np.random.set_state(self._resume_rng["numpy"])
            random.setstate(self._resume_rng["python"])
            self._resume_rng = None
        self._running_return = {g: torch.zeros(s.num_envs, self.n_agents[g]) for g in self.groups}
        bar = None
        if self.progress:
            from tqdm.auto import tqdm

            bar = tqdm(
                total=s.rounds * s.num_envs, initial=c["episodes"], unit="ep", dynamic_ncols=True
            )
        keys = self._stored_keys()
        start = time.perf_counter() - c["wall_time"]
        last_row: dict[str, float] = {}
        iterator = iter(collector)
        try:
            while c["env_steps"] < s.env_steps:
                t0 = time.perf_counter()
                self.actor.eval()
                data = next(iterator).reshape(-1)
                self.replay_buffer.extend(data.select(*keys, strict=True))
                self._recent.append(data.select(*[k for k in keys if k[0] != "next"]))
                c["env_steps"] += 1
                c["transitions"] += s.num_envs
                t1 = time.perf_counter()
                c["collect_time"] += t1 - t0
                done = self._track_returns(data)
                boundary = c["env_steps"] % s.episode_length == 0
                if bool(done.all()) != boundary or (not boundary and bool(done.any())):
                    raise RuntimeError(
                        f"the env's episodes must all end together every schedule.episode_length="
                        f"{s.episode_length} steps (MAAC's synchronous rounds); at step {c['env_steps']} "
                        f"done is {done.tolist()}: check the env's episode length"
                    )

                if s.update_due(c["transitions"], len(self.replay_buffer)):
                    for _ in range(s.num_updates):
                        batch = self.replay_buffer.sample()
                        self._last_losses = self.update(batch)
                        c["updates"] += 1
                    c["update_rounds"] += 1
                    self.actor.eval()
                c["update_time"] += time.perf_counter() - t1
                c["wall_time"] = time.perf_counter() - start

                if not boundary:
                    continue
                # ---- an episode boundary: every world just finished an episode
                c["episodes"] += s.num_envs
                if bar is not None:
                    bar.update(s.num_envs)
                final = c["env_steps"] >= s.env_steps
                extra: dict[str, float] = {}
                if (self.eval_every and c["episodes"] >= c["next_eval"]) or final:
                    self._last_eval = self.evaluate()
                    extra.update(self._last_eval)
                    c["evaluations"] += 1
                    while self.eval_every and c["next_eval"] <= c["episodes"]:
                        c["next_eval"] += self.eval_every
                if (self.attention_every and c["episodes"] >= c["next_attention"]) or final:
                    extra.update(self._save_attention())
                    while self.attention_every and c["next_attention"] <= c["episodes"]:
                        c["next_attention"] += self.attention_every
                if c["episodes"] >= c["next_log"] or final or extra:
                    c["wall_time"] = time.perf_counter() - start
                    last_row = self._log_row(extra)
                    while c["next_log"] <= c["episodes"]:
                        c["next_log"] += self.log_every
                    if bar is not None:
                        bar.set_postfix(
                            ret=f"{last_row['train_return']:.2f}",
                            fps=f"{last_row['frames_per_s']:.0f}",
                        )
                if (self.checkpoint_every and c["updates"] >= c["next_checkpoint"] > 0) or final:
                    while self.checkpoint_every and c["next_checkpoint"] <= c["updates"]:
                        c["next_checkpoint"] += self.checkpoint_every
                    c["wall_time"] = time.perf_counter() - start
                    self.save()
        finally:
            collector.shutdown()
            if bar is not None:
                bar.close()
        self.last_row = last_row
        return last_row

    def _track_returns(self, data: TensorDictBase) -> torch.Tensor:
        """Accumulate per-world returns; finished episodes go to the log window. Returns ``done``."""
        done = data["next", "done"].reshape(self.schedule.num_envs, -1).any(-1)
        for g in self.groups:
            self._running_return[g] += (
                data["next", g, "reward"].reshape(self.schedule.num_envs, -1).float()
            )
            if done.any():
                for ret in self._running_return[g][done].mean(-1).tolist():
                    self._episode_returns[g].append(ret)
                self._running_return[g][done] = 0.0
        return done


def _map_storage_tensors(storage_state: dict, fn) -> dict:
    out = OrderedDict()
    for k, v in storage_state.items():
        out[k] = (
            _map_storage_tensors(v, fn)
            if isinstance(v, Mapping)
            else fn(v)
            if isinstance(v, torch.Tensor)
            else v
        )
    # A TensorDict state dict keeps the batch sizes in `_metadata`, as nn.Module state dicts do.
    if hasattr(storage_state, "_metadata"):
        out._metadata = storage_state._metadata
    return out


def _trim_buffer_state(state: dict) -> dict:
    """Keep only the filled rows of a lazily allocated storage (it is preallocated to capacity)."""
    storage = state.get("_storage", {})
    inner = storage.get("_storage") if isinstance(storage, Mapping) else None
    if not isinstance(inner, Mapping) or not storage.get("initialized"):
        return state
    filled = int(storage["_len"])
    capacity = None

    def trim(t: torch.Tensor) -> torch.Tensor:
        nonlocal capacity
        capacity = t.shape[0]
        return t[:filled].clone()

    trimmed = _map_storage_tensors(inner, trim)
    if capacity is None or filled >= capacity:
        return state
    return {**state, "_storage": {**storage, "_storage": trimmed, "_capacity": capacity}}


def _pad_buffer_state(state: dict) -> dict:
    """Undo :func:`_trim_buffer_state`: rows past the filled ones come back as zeros."""
    storage = state.get("_storage", {})
    if not isinstance(storage, Mapping) or "_capacity" not in storage:
        return state
    capacity = storage["_capacity"]

    def pad(t: torch.Tensor) -> torch.Tensor:
        full = torch.zeros((capacity, *t.shape[1:]), dtype=t.dtype, device=t.device)
        full[: t.shape[0]] = t
        return full

    padded = {k: v for k, v in storage.items() if k != "_capacity"}
    padded["_storage"] = _map_storage_tensors(storage["_storage"], pad)
    return {**state, "_storage": padded}


def _flat_scalars(meta: Any) -> dict[str, float]:
    if meta is None:
        return {}
    if isinstance(meta, TensorDictBase):
        items = meta.items(True, True)
        items = [("/".join(k) if isinstance(k, tuple) else k, v) for k, v in items]
    elif isinstance(meta, Mapping):
        items = list(meta.items())
    else:
        return {}
    out = {}
    for k, v in items:
        if isinstance(v, torch.Tensor) and v.numel() == 1:
            out[str(k)] = float(v.detach())
        elif isinstance(v, (int, float)):
            out[str(k)] = float(v)
    return out


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return v

"""MAAC's training schedule as a reusable trainer over TorchRL pieces.

:class:`MAACTrainer` runs the reference code's loop with TorchRL components: a
:class:`~torchrl.collectors.Collector` steps a batched multi-agent env one step at a time (all
worlds together), transitions go into a TorchRL replay buffer, and whenever MAAC would update
(``t % steps_per_update < num_envs`` once the buffer holds a batch) it runs ``num_updates``
updates of :class:`~torchrl_sparse_attn.updater.MAACUpdater`. It evaluates, logs
(:class:`~torchrl_sparse_attn.training.logger.RunLogger`), saves attention weights and writes
resumable checkpoints. It holds no algorithm of its own, and no key of its own: what it stores
is what the loss reads (``loss.in_keys``), and the attention and observations it saves are the
critic's group specs' keys.

Example:
    >>> from torchrl.envs import SerialEnv
    >>> from torchrl_sparse_attn import MAACLoss, SparseAttentionCritic, make_maac_actor
    >>> from torchrl_sparse_attn.testing import make_random_teams_env
    >>> env = SerialEnv(2, lambda: make_random_teams_env(max_cycles=5))
    >>> probe = make_random_teams_env()
    >>> critic = SparseAttentionCritic.from_env(probe, hidden_dim=8, n_heads=2,
    ...                                         return_attention=True)
    >>> actor = make_maac_actor(probe, hidden_dim=8)
    >>> schedule = MAACSchedule(episodes=4, episode_length=5, num_envs=2, batch_size=8,
    ...                         steps_per_update=4)
    >>> trainer = MAACTrainer(env, actor, critic, MAACLoss(actor, critic), schedule,
    ...                       buffer_size=100, log_every_episodes=2)
    >>> row = trainer.train()
    >>> row["episodes"], trainer.counters["updates"] > 0
    (4, True)
"""

from __future__ import annotations

import io
import math
import os
import random
import time
import warnings
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ..analysis.metrics import snapshot_statistics
from ..gamma import GammaSchedule
from ..replay import make_standardized_replay_buffer
from ..transforms import EPISODE_TERMINATED
from ..updater import MAACOptimConfig, MAACUpdater, clip_grad_norm_per_agent
from .checkpoint import (
    CheckpointError,
    ForeignCheckpointError,
    atomic_write_bytes,
    from_plain,
    load_checkpoint,
    read_manifest,
    save_checkpoint,
    to_plain,
)
from .logger import ProgressReporter, RunLogger
from .replay_store import ReplayCheckpointer
from .schedule import Every, MAACSchedule

__all__ = ["MAACOptimConfig", "MAACSchedule", "MAACTrainer", "clip_grad_norm_per_agent"]


def _next(key: NestedKey) -> NestedKey:
    return unravel_key(("next", key))


class MAACTrainer:
    """MAAC's training loop over TorchRL pieces: collector, replay buffer, updater, logger.

    Args:
        env (EnvBase): batched multi-agent env (batch size ``[num_envs]``), truncating every
            episode at ``schedule.episode_length``.
        actor: the combined policy (a TensorDictModule writing each group's action).
        critic: the :class:`~torchrl_sparse_attn.SparseAttentionCritic`.
        loss: the :class:`~torchrl_sparse_attn.MAACLoss` built from ``actor`` and ``critic``.
        schedule (MAACSchedule): budget and update schedule.

    Keyword Args:
        optim (MAACOptimConfig): optimizer settings of the :class:`MAACUpdater`. Defaults to
            MAAC's.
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
        progress (bool): report progress on stderr: a tqdm bar on a terminal, else a line
            every ``progress_every_s`` seconds. Defaults to ``False``.
        progress_every_s (float): seconds between two progress lines without a terminal.
            Defaults to ``30``.
        precision (str): the updates' precision, ``"fp32"`` or ``"bf16"`` (see
            :class:`MAACUpdater`); collection and evaluation stay float32. Defaults to
            ``"fp32"``.
        cuda_graph (bool): capture the update as a CUDA graph (see :class:`MAACUpdater`).
            Defaults to ``False``.
        gamma_schedule (GammaSchedule, optional): γ of the critic's normalizer as a function of
            the training episodes, set at every episode boundary (a resumed run continues it
            from the saved episode count). Defaults to ``None`` (the critic's own γ).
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
        progress_every_s: float = 30.0,
        precision: str = "fp32",
        cuda_graph: bool = False,
        gamma_schedule: GammaSchedule | None = None,
    ) -> None:
        self.env = env
        self.eval_env = eval_env
        self.actor = actor
        self.critic = critic
        self.loss = loss
        self.schedule = schedule
        self.device = torch.device(device)
        self.groups = list(critic.group_names)
        self.group_specs = critic.group_specs
        self.n_agents = {g: self.group_specs[g].n_agents for g in self.groups}
        if report_group is not None and report_group not in self.groups:
            raise ValueError(
                f"report_group={report_group!r} is not a group of the critic: {self.groups}"
            )
        self.report_group = report_group or self.groups[0]
        if tuple(env.batch_size) != (schedule.num_envs,):
            raise ValueError(
                f"env batch size {tuple(env.batch_size)} does not match "
                f"schedule.num_envs={schedule.num_envs}"
            )
        self.attention_samples = attention_samples
        self.checkpoint_buffer = checkpoint_buffer
        self.out_dir = out_dir
        self.run_logger = RunLogger(out_dir, loggers)
        self.seed = seed
        self.fingerprint = fingerprint
        self._env_rng_state = env_rng_state
        self._set_env_rng_state = set_env_rng_state
        self.progress = progress
        self.progress_every_s = progress_every_s
        self.gamma_schedule = gamma_schedule
        if gamma_schedule is not None:
            critic.set_gamma(gamma_schedule(0))  # refuses a critic without a settable gamma

        # What the loss reads is what a transition must keep; rewards under the loss's keys.
        self._stored_keys = [unravel_key(k) for k in loss.in_keys]
        self._state_keys = [
            k for k in self._stored_keys if not (isinstance(k, tuple) and k[0] == "next")
        ]
        self._reward_keys = {g: _next(loss.group_key("reward", g)) for g in self.groups}
        # Envs whose worlds terminate early (SynchronousEpisodes): a world's steps after its
        # episode ended belong to no episode and are not stored.
        self._ended_key = (
            EPISODE_TERMINATED if EPISODE_TERMINATED in env.full_observation_spec.keys() else None
        )
        self.replay_buffer = replay_buffer or self._make_replay_buffer(
            buffer_size, standardize_rewards
        )
        self.replay_buffer.set_rng(torch.Generator().manual_seed(seed))
        # checkpoints hold only the rows written since the previous one (see ReplayCheckpointer)
        self._replay_checkpointer = ReplayCheckpointer(out_dir) if out_dir is not None else None
        self.updater = MAACUpdater(
            loss, optim=optim, device=self.device, precision=precision, cuda_graph=cuda_graph
        )

        self.counters: dict[str, Any] = {
            "env_steps": 0,
            "transitions": 0,
            "episodes": 0,
            "updates": 0,
            "update_rounds": 0,
            "evaluations": 0,
            "log_rows": 0,
        }
        self._log_every = Every(self.counters, "next_log", log_every_episodes)
        self._eval_every = Every(self.counters, "next_eval", eval_every_episodes)
        self._attention_every = Every(self.counters, "next_attention", attention_every_episodes)
        self._checkpoint_every = Every(self.counters, "next_checkpoint", checkpoint_every_updates)
        self.counters.update(wall_time=0.0, collect_time=0.0, update_time=0.0)
        window = max(log_every_episodes, schedule.num_envs)
        self._episode_returns: dict[str, deque] = {g: deque(maxlen=window) for g in self.groups}
        self._running_return = self._zero_returns()
        self._last_losses: dict[str, float] = {}
        self._last_eval: dict[str, float] = {}
        self._recent = deque(maxlen=max(1, math.ceil(attention_samples / schedule.num_envs)))
        self._resume_rng = None
        self._resume_env_rng = None
        self.last_row: dict[str, float] = {}
        #: the episode count of the latest checkpoint written (or resumed from)
        self.last_checkpoint: int | None = None
        self._stop_requested = False

    def request_stop(self) -> None:
        """Ends :meth:`train` with ``KeyboardInterrupt`` at the next step boundary.

        Safe from a signal handler: the run stops between two steps, never inside a
        checkpoint write or an update.
        """
        self._stop_requested = True

    # ------------------------------------------------------------------ pieces
    @property
    def optim_cfg(self) -> MAACOptimConfig:
        return self.updater.optim_cfg

    def _zero_returns(self) -> dict[str, torch.Tensor]:
        return {g: torch.zeros(self.schedule.num_envs, self.n_agents[g]) for g in self.groups}

    def _make_replay_buffer(self, buffer_size: int, standardize: bool) -> TensorDictReplayBuffer:
        storage = LazyTensorStorage(buffer_size, device=self.device)
        if standardize:
            return make_standardized_replay_buffer(
                buffer_size,
                reward_keys=list(self._reward_keys.values()),
                batch_size=self.schedule.batch_size,
                storage=storage,
            )
        return TensorDictReplayBuffer(
            storage=storage, sampler=RandomSampler(), batch_size=self.schedule.batch_size
        )

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One MAAC update (:meth:`MAACUpdater.update`)."""
        return self.updater.update(batch)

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
                    ret = rollout[self._reward_keys[g]].sum(-3)  # over time: [E, n, 1]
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
        keys = set(out.keys(True))
        snap = {
            g: out[spec.attention_key].cpu()
            for g, spec in self.group_specs.items()
            if unravel_key(spec.attention_key) in keys
        }
        # The observations let an analysis recover ground truth (e.g. Rover-Tower's pairing).
        snap["_observation"] = {g: td[s.obs_key].cpu() for g, s in self.group_specs.items()}
        return snap

    def _save_attention(self) -> dict[str, float]:
        snap = self.attention_snapshot()
        stats = {}
        if not all(g in snap for g in self.groups):
            return stats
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
        if self.out_dir is not None:
            name = f"episode_{self.counters['episodes']:07d}.pt"
            # float32: float16 would flush tiny softmax weights to 0 and fake sparsity
            payload: dict[str, Any] = {g: snap[g].float() for g in self.groups}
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
            atomic_write_bytes(os.path.join(self.out_dir, "attention", name), buf.getvalue())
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
        # γ when it changes over training (scheduled or learned); a fixed one is in the config
        varies = self.gamma_schedule is not None or getattr(self.critic, "learns_gamma", False)
        gamma = self.critic.current_gamma() if varies else None
        if gamma is not None:
            for h, value in enumerate(gamma.tolist()):
                row[f"attn_gamma/head{h}"] = value
            row["attn_gamma"] = float(gamma.mean())
        row.update(self._last_losses)
        row.update(extra)
        self.run_logger.log(row, step=c["transitions"])
        c["log_rows"] += 1
        return row

    # ------------------------------------------------------------------ checkpoints
    @property
    def checkpoint_path(self) -> str | None:
        return None if self.out_dir is None else os.path.join(self.out_dir, "checkpoint.pt")

    def state_dict(self) -> dict:
        """Everything a resumed run needs to continue exactly."""
        state = {
            "loss": self.loss.state_dict(),
            **self.updater.state_dict(),
            "counters": dict(self.counters),
            "episode_returns": {g: list(v) for g, v in self._episode_returns.items()},
            "last_losses": dict(self._last_losses),
            "rng": {
                "torch": torch.get_rng_state(),
                "numpy": to_plain(np.random.get_state()),
                "python": random.getstate(),
            },
            "schedule": asdict(self.schedule),
            "recent": list(self._recent),
        }
        if self.checkpoint_buffer and self._replay_checkpointer is not None:
            state["replay_buffer"] = self._replay_checkpointer.save(
                self.replay_buffer, written=self.counters["transitions"]
            )
        if self._env_rng_state is not None:
            state["env_rng"] = to_plain(self._env_rng_state(self.env))
        return state

    def load_state_dict(self, state: Mapping) -> None:
        self.loss.load_state_dict(state["loss"])
        self.updater.load_state_dict(state)
        self.counters.update(state["counters"])
        for g, v in state["episode_returns"].items():
            self._episode_returns[g].clear()
            self._episode_returns[g].extend(v)
        self._last_losses = dict(state["last_losses"])
        self._recent.clear()
        self._recent.extend(state.get("recent", []))
        if "replay_buffer" in state:
            if self._replay_checkpointer is None:
                raise ValueError("restoring a replay buffer needs the trainer's out_dir")
            self._replay_checkpointer.load(self.replay_buffer, state["replay_buffer"])
        self._resume_rng = state["rng"]
        self._resume_env_rng = from_plain(state.get("env_rng"))

    def save(self) -> None:
        """Write a checkpoint atomically (the previous one is kept as ``checkpoint.pt.prev``)."""
        if self.checkpoint_path is None:
            return
        state = self.state_dict()
        chunks = state.get("replay_buffer", {}).get("chunks", [])
        save_checkpoint(
            self.checkpoint_path,
            state,
            fingerprint=self.fingerprint,
            extra={"replay_chunks": chunks},
        )
        # replay chunks named by neither this checkpoint nor the previous one are garbage
        keep = [{"chunks": chunks}]
        try:
            prev = read_manifest(self.checkpoint_path + ".prev")
            keep.append({"chunks": prev.get("extra", {}).get("replay_chunks", [])})
        except CheckpointError:
            pass
        if self._replay_checkpointer is not None:
            self._replay_checkpointer.collect_garbage(keep)
        self.last_checkpoint = self.counters["episodes"]

    def resume(self, run_dir: str) -> None:
        """Load the checkpoint of ``run_dir`` and truncate its log to the checkpointed rows.

        A damaged latest checkpoint falls back, with a warning, to the previous one
        (``checkpoint.pt.prev``); one from another configuration is refused.
        """
        path = os.path.join(run_dir, "checkpoint.pt")
        load = {"fingerprint": self.fingerprint, "map_location": self.device}
        try:
            state = load_checkpoint(path, **load)
        except ForeignCheckpointError:
            raise
        except CheckpointError as latest:
            try:
                state = load_checkpoint(path + ".prev", **load)
            except CheckpointError as previous:
                raise CheckpointError(f"{latest}; the previous one too: {previous}") from None
            warnings.warn(
                f"{latest}: resuming from the previous checkpoint {path}.prev instead "
                f"(episode {state['counters']['episodes']})"
            )
            # the previous checkpoint becomes the latest, so the next save keeps it as .prev
            atomic_write_bytes(path, open(path + ".prev", "rb").read())
        if "replay_buffer" not in state:
            warnings.warn(
                "the checkpoint holds no replay buffer: the resumed run restarts from an empty one"
            )
        self.load_state_dict(state)
        self.last_checkpoint = self.counters["episodes"]
        self.run_logger.truncate(self.counters["log_rows"])

    # ------------------------------------------------------------------ the loop
    def _make_collector(self) -> Collector:
        return Collector(
            self.env,
            self.actor,
            frames_per_batch=self.schedule.num_envs,
            total_frames=-1,
            exploration_type=ExplorationType.RANDOM,
            env_device=self.env.device or "cpu",
            policy_device=self.device,
            storing_device="cpu",
            auto_register_policy_transforms=False,
            # TorchRL writes ("collector", "traj_ids"), which would clash with an agent group
            # named "collector" (Treasure Collection); MAAC needs no trajectory ids.
            track_traj_ids=False,
        )

    def _restore_rng(self) -> None:
        """Before collecting: the env's streams, then (after the collector's reset) torch's."""
        if self._resume_env_rng is not None and self._set_env_rng_state is not None:
            self._set_env_rng_state(self.env, self._resume_env_rng)
        elif self._resume_rng is not None:
            warnings.warn(
                "no env random-stream hooks: the resumed run is not an exact continuation"
            )

    def train(self) -> dict[str, float]:
        """Run (or continue) the schedule; returns the final log row."""
        s = self.schedule
        c = self.counters
        self._restore_rng()
        self.actor.eval()
        collector = self._make_collector()
        if self._resume_rng is not None:
            torch.set_rng_state(self._resume_rng["torch"])
            np.random.set_state(from_plain(self._resume_rng["numpy"]))
            random.setstate(self._resume_rng["python"])
            self._resume_rng = None
        self._running_return = self._zero_returns()
        self._apply_gamma_schedule()
        bar = None
        if self.progress:
            bar = ProgressReporter(
                s.rounds * s.num_envs, c["episodes"], every_s=self.progress_every_s
            )
        start = time.perf_counter() - c["wall_time"]
        last_row: dict[str, float] = {}
        iterator = iter(collector)
        try:
            while c["env_steps"] < s.env_steps:
                if self._stop_requested:
                    raise KeyboardInterrupt
                t0 = time.perf_counter()
                self.actor.eval()
                data = next(iterator).reshape(-1)
                live = data if self._ended_key is None else data[~data[self._ended_key].view(-1)]
                if live.numel():
                    self.replay_buffer.extend(live.select(*self._stored_keys, strict=True))
                    self._recent.append(live.select(*self._state_keys))
                c["env_steps"] += 1
                c["transitions"] += s.num_envs
                t1 = time.perf_counter()
                c["collect_time"] += t1 - t0
                done = self._track_returns(data)
                boundary = c["env_steps"] % s.episode_length == 0
                if bool(done.all()) != boundary or (not boundary and bool(done.any())):
                    raise RuntimeError(
                        f"the env's episodes must all end together every "
                        f"schedule.episode_length={s.episode_length} steps (MAAC's synchronous "
                        f"rounds); at step {c['env_steps']} done is {done.tolist()}: check the "
                        "env's episode length"
                    )

                if s.update_due(c["transitions"], len(self.replay_buffer)):
                    for _ in range(s.num_updates):
                        self._last_losses = self.updater.update(self.replay_buffer.sample())
                        c["updates"] += 1
                    c["update_rounds"] += 1
                    self.actor.eval()
                c["update_time"] += time.perf_counter() - t1
                c["wall_time"] = time.perf_counter() - start

                if not boundary:
                    continue
                # ---- an episode boundary: every world just finished an episode
                c["episodes"] += s.num_envs
                self._apply_gamma_schedule()
                final = c["env_steps"] >= s.env_steps
                extra: dict[str, float] = {}
                if self._eval_every.due(c["episodes"]) or final:
                    self._last_eval = self.evaluate()
                    extra.update(self._last_eval)
                    c["evaluations"] += 1
                    self._eval_every.advance(c["episodes"])
                if self._attention_every.due(c["episodes"]) or final:
                    extra.update(self._save_attention())
                    self._attention_every.advance(c["episodes"])
                if self._log_every.due(c["episodes"]) or final or extra:
                    c["wall_time"] = time.perf_counter() - start
                    last_row = self._log_row(extra)
                    self._log_every.advance(c["episodes"])
                if bar is not None:
                    bar.update(c, last_row)
                if self._checkpoint_every.due(c["updates"]) or final:
                    self._checkpoint_every.advance(c["updates"])
                    c["wall_time"] = time.perf_counter() - start
                    self.save()
        finally:
            collector.shutdown()
            if bar is not None:
                bar.close()
        self.last_row = last_row
        return last_row

    def _apply_gamma_schedule(self) -> None:
        """The scheduled γ of the episodes done so far (a function of the saved counter)."""
        if self.gamma_schedule is not None:
            self.critic.set_gamma(self.gamma_schedule(self.counters["episodes"]))

    def _track_returns(self, data: TensorDictBase) -> torch.Tensor:
        """Adds up per-world returns; finished episodes go to the log window. Returns ``done``."""
        n = self.schedule.num_envs
        done = data["next", "done"].reshape(n, -1).any(-1)
        for g in self.groups:
            self._running_return[g] += data[self._reward_keys[g]].reshape(n, -1).float()
            if done.any():
                for ret in self._running_return[g][done].mean(-1).tolist():
                    self._episode_returns[g].append(ret)
                self._running_return[g][done] = 0.0
        return done

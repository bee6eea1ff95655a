"""MAAC's training schedule as a :class:`torchrl.trainers.Trainer`.

:class:`MAACTrainer` is one more trainer of TorchRL's family, assembled from hooks as
``SACTrainer`` is: a :class:`~torchrl.collectors.Collector` steps a batched multi-agent env one
step at a time (all worlds together); a ``batch_process`` hook stores the step's transitions in
a TorchRL replay buffer and adds up the returns; :meth:`MAACTrainer.optim_steps` runs TorchRL's
optimization loop only when MAAC would update (``t % steps_per_update < num_envs`` once the
buffer holds a batch), ``num_updates`` times, each a ``process_optim_batch`` sample and one step
of :class:`~.hooks.MAACStepper`; a ``post_steps`` hook acts at episode boundaries (γ schedule,
evaluation, attention snapshot, log row, checkpoint). A user's hook registered with
``trainer.register_op("post_optim", fn)`` runs after every MAAC update, inside MAAC's schedule.

Where TorchRL's ``Trainer`` defaults would break MAAC, the trainer decides (each tested):

* ``Trainer.train`` calls ``optim_steps`` on every batch: MAAC's rounds and warm-up gate it;
* its saves follow collected frames: MAAC checkpoints only at episode boundaries, through
  :class:`~.run_checkpoint.RunCheckpoint` (TorchRL's ``Checkpoint``, verified and rotated),
  and TorchRL's own save destination stays unset;
* its stop request ends the loop mid-episode: :meth:`request_stop` (what
  :meth:`~torchrl.trainers.Trainer.stop_on_signal` calls) stops at the next episode boundary,
  after a checkpoint, and :attr:`finished` stays ``False``;
* the collector resets its env when it is built, and ``Trainer(seed=...)`` reseeds it: the
  collector is built when training starts, after a resume restored the env's streams, and no
  seed is given to ``Trainer``;
* a remote collector (``collection=RayCollection(...)``, TorchRL's ``Collector(backend="ray")``)
  would keep the policies it was built with: the new weights, BatchNorm statistics included,
  are sent to its workers after every round of updates.

It holds no algorithm and no key of its own: what it stores is what the loss reads
(``loss.in_keys``), and the attention and observations it saves are the critic's group specs'
keys.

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
    >>> trainer = MAACTrainer(env, MAACLoss(actor, critic), schedule, buffer_size=100,
    ...                       intervals=Intervals(log_every_episodes=2))
    >>> seen = []
    >>> trainer.register_op("post_optim", lambda: seen.append(trainer.counters["updates"]))
    >>> row = trainer.train()
    >>> row["episodes"], trainer.finished, seen == list(range(1, len(seen) + 1)) and len(seen) > 0
    (4, True, True)
"""

from __future__ import annotations

import math
import time
import warnings
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import unravel_key
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType
from torchrl.trainers import Trainer

from ..gamma import GammaSchedule
from ..replay import make_standardized_replay_buffer
from ..transforms import EPISODE_TERMINATED
from ..updater import MAACOptimConfig, MAACUpdater, clip_grad_norm_per_agent
from .collection import RayCollection
from .hooks import AttentionSnapshots, EnvStreams, Evaluator, MAACStepper, ReplayComponent, next_key
from .logger import ProgressReporter, RunLogger
from .replay_store import ReplayCheckpointer
from .run_checkpoint import RunCheckpoint
from .schedule import Every, MAACSchedule

__all__ = [
    "Intervals",
    "MAACOptimConfig",
    "MAACSchedule",
    "MAACTrainer",
    "clip_grad_norm_per_agent",
]


@dataclass
class Intervals:
    """How often a run logs, evaluates, snapshots attention and checkpoints (0 = at the end only,
    or never for attention).

    Args:
        log_every_episodes (int): a log row every this many episodes. Defaults to ``120``.
        eval_every_episodes (int): Defaults to ``1000``.
        attention_every_episodes (int): Defaults to ``1000``.
        checkpoint_every_updates (int): a checkpoint at the first episode boundary after every
            this many updates. Defaults to ``2000``.
    """

    log_every_episodes: int = 120
    eval_every_episodes: int = 1000
    attention_every_episodes: int = 1000
    checkpoint_every_updates: int = 2000


class MAACTrainer(Trainer):
    """MAAC's training loop as a TorchRL ``Trainer``: collector, replay buffer, MAAC updates.

    Args:
        env (EnvBase): batched multi-agent env (batch size ``[num_envs]``), truncating every
            episode at ``schedule.episode_length``.
        loss: the :class:`~torchrl_sparse_attn.MAACLoss`; its actor collects, its critic's
            attention is snapshotted.
        schedule (MAACSchedule): budget and update schedule.

    Keyword Args:
        intervals (Intervals): logging, evaluation, attention and checkpoint intervals.
        updater (MAACUpdater, optional): defaults to ``MAACUpdater(loss)`` (MAAC's optimizer
            settings, fp32).
        replay_buffer (TensorDictReplayBuffer, optional): defaults to a uniform buffer of
            ``buffer_size`` transitions with MAAC's reward standardization.
        buffer_size (int): used when ``replay_buffer`` is not given. Defaults to ``1_000_000``.
        standardize_rewards (bool): used when ``replay_buffer`` is not given. Defaults to
            ``True``.
        evaluator (Evaluator, optional): greedy and sampled evaluation.
        attention_samples (int): transitions whose attention is saved. Defaults to ``256``.
        out_dir (str, optional): the run directory: ``metrics.csv``, ``attention/``,
            ``checkpoints/``, ``buffer/``; ``None`` writes nothing.
        loggers (sequence of torchrl Loggers): receive every logged scalar.
        fingerprint (str): identifies the configuration in checkpoints. Defaults to ``""``.
        run_config (Mapping, optional): the resolved run config, saved in every checkpoint.
        env_streams (tuple of callables, optional): ``(get, set)`` of the env's own random
            streams (see :class:`~.hooks.EnvStreams`); with them a resume is exact.
        checkpoint_buffer (bool): include the replay buffer in checkpoints. Defaults to ``True``.
        report_group (str, optional): the group whose mean return is ``train_return``; the
            first group by default.
        gamma_schedule (GammaSchedule, optional): γ of the critic's normalizer over training
            episodes, set at every episode boundary. Defaults to ``None`` (the critic's own).
        seed (int): seeds the replay buffer's sampler. Defaults to ``0``.
        progress (bool): progress on stderr (a bar on a terminal, else a line every
            ``progress_every_s`` seconds). Defaults to ``False``.
        progress_every_s (float): Defaults to ``30``.
        collection (RayCollection, optional): collect through Ray workers, each stepping its
            share of the worlds with its own copy of the policies (:mod:`.collection`); ``env``
            then only describes the worlds (batch size, specs) and is never stepped. Defaults to
            ``None``: TorchRL's ``Collector`` over ``env`` in this process.
    """

    def __init__(
        self,
        env: EnvBase,
        loss: torch.nn.Module,
        schedule: MAACSchedule,
        *,
        intervals: Intervals | None = None,
        updater: MAACUpdater | None = None,
        replay_buffer: TensorDictReplayBuffer | None = None,
        buffer_size: int = 1_000_000,
        standardize_rewards: bool = True,
        evaluator: Evaluator | None = None,
        attention_samples: int = 256,
        out_dir: str | None = None,
        loggers: Sequence[Any] = (),
        fingerprint: str = "",
        run_config: Mapping | None = None,
        env_streams: tuple | None = None,
        checkpoint_buffer: bool = True,
        report_group: str | None = None,
        gamma_schedule: GammaSchedule | None = None,
        seed: int = 0,
        progress: bool = False,
        progress_every_s: float = 30.0,
        collection: RayCollection | None = None,
    ) -> None:
        self.env = env
        self.loss = loss
        self.actor = loss.actor_network
        self.critic = loss.critic_network
        self.schedule = schedule
        self.intervals = intervals or Intervals()
        self.updater = updater or MAACUpdater(loss)
        self.device = self.updater.device
        self.groups = list(self.critic.group_names)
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
        self.n_agents = {g: self.critic.group_specs[g].n_agents for g in self.groups}
        self.out_dir = out_dir
        self.run_logger = RunLogger(out_dir, loggers)
        self.evaluator = evaluator
        self.attention = AttentionSnapshots(self.critic, attention_samples, out_dir, self.device)
        self.gamma_schedule = gamma_schedule
        if gamma_schedule is not None:
            self.critic.set_gamma(gamma_schedule(0))  # refuses a critic without a settable gamma
        self.progress = progress
        self.progress_every_s = progress_every_s
        if collection is not None and env_streams is not None:
            raise ValueError(
                "env_streams with collection=RayCollection: the Ray workers hold the worlds' "
                "random streams, a checkpoint cannot; pass env_streams=None"
            )
        self.collection = collection

        # What the loss reads is what a transition must keep; rewards under the loss's keys.
        self._stored_keys = [unravel_key(k) for k in loss.in_keys]
        self._state_keys = [
            k for k in self._stored_keys if not (isinstance(k, tuple) and k[0] == "next")
        ]
        self._reward_keys = {g: next_key(loss.group_key("reward", g)) for g in self.groups}
        # Envs whose worlds terminate early (SynchronousEpisodes): a world's steps after its
        # episode ended belong to no episode and are not stored.
        self._ended_key = (
            EPISODE_TERMINATED if EPISODE_TERMINATED in env.full_observation_spec.keys() else None
        )
        self.replay_buffer = replay_buffer or self._make_replay_buffer(
            buffer_size, standardize_rewards
        )
        self.replay_buffer.set_rng(torch.Generator().manual_seed(seed))

        self.counters: dict[str, Any] = {
            "env_steps": 0,
            "transitions": 0,
            "episodes": 0,
            "updates": 0,
            "update_rounds": 0,
            "evaluations": 0,
            "log_rows": 0,
        }
        iv = self.intervals
        self._log_every = Every(self.counters, "next_log", iv.log_every_episodes)
        self._eval_every = Every(self.counters, "next_eval", iv.eval_every_episodes)
        self._attention_every = Every(self.counters, "next_attention", iv.attention_every_episodes)
        self._checkpoint_every = Every(
            self.counters, "next_checkpoint", iv.checkpoint_every_updates
        )
        self.counters.update(wall_time=0.0, collect_time=0.0, update_time=0.0)
        window = max(iv.log_every_episodes, schedule.num_envs)
        self._episode_returns: dict[str, deque] = {g: deque(maxlen=window) for g in self.groups}
        self._running_return = self._zero_returns()
        self._last_losses: dict[str, float] = {}
        self._recent = deque(maxlen=max(1, math.ceil(attention_samples / schedule.num_envs)))
        self.last_row: dict[str, float] = {}
        #: the episode count of the latest checkpoint written (or resumed from)
        self.last_checkpoint: int | None = None
        #: why the run is to stop at the next episode boundary (a signal, a user's request)
        self.stop_reason: str | None = None
        self._loaded = None

        super().__init__(
            collector=None,  # built when training starts: see train()
            total_frames=schedule.env_steps * schedule.num_envs,
            frame_skip=1,
            optim_steps_per_batch=schedule.num_updates,
            loss_module=loss,
            optimization_stepper=MAACStepper(self.updater, on_update=self._after_update),
            replay_buffer=self.replay_buffer,
            batch_size=schedule.batch_size,
            logger=None,
            progress_bar=False,
            seed=None,  # Trainer(seed=...) would reseed the collector's env streams
            save_trainer_file=None,  # checkpoints at episode boundaries only (RunCheckpoint)
            auto_log_optim_steps=False,
        )
        self.register_op("batch_process", self._store_step)
        self.register_op("process_optim_batch", self._sample)
        self.register_op("post_steps", self._at_step_end)

        self.checkpointer: RunCheckpoint | None = None
        self._replay: ReplayComponent | None = None
        self._env_streams = env_streams is not None
        self._bar = None
        if out_dir is not None:
            components: dict[str, Any] = {"trainer": _TrainerState(self)}
            if checkpoint_buffer:
                store = ReplayCheckpointer(out_dir)
                self._replay = ReplayComponent(
                    self.replay_buffer, store, lambda: self.counters["transitions"]
                )
                components["replay_buffer"] = self._replay
            if env_streams is not None:
                components["env_streams"] = EnvStreams(env, *env_streams)
            self.checkpointer = RunCheckpoint(
                out_dir,
                components,
                fingerprint=fingerprint,
                config=run_config,
                on_saved=self._saved,
                on_failed=self._replay.discard if self._replay is not None else None,
            )

    # ------------------------------------------------------------------ pieces
    @property
    def optim_cfg(self) -> MAACOptimConfig:
        return self.updater.optim_cfg

    @property
    def finished(self) -> bool:
        """Whether the schedule's budget is done (not stopped before it)."""
        return self.counters["env_steps"] >= self.schedule.env_steps

    def _zero_returns(self) -> dict[str, torch.Tensor]:
        return {g: torch.zeros(self.schedule.num_envs, self.n_agents[g]) for g in self.groups}

    def _make_replay_buffer(self, buffer_size: int, standardize: bool) -> TensorDictReplayBuffer:
        storage = LazyTensorStorage(buffer_size, device=self.device)
        if not standardize:
            return TensorDictReplayBuffer(
                storage=storage, sampler=RandomSampler(), batch_size=self.schedule.batch_size
            )
        return make_standardized_replay_buffer(
            buffer_size,
            reward_keys=list(self._reward_keys.values()),
            batch_size=self.schedule.batch_size,
            storage=storage,
        )

    def make_collector(self):
        """The collector :meth:`train` iterates: one step of every world a batch, the actions
        sampled (``ExplorationType.RANDOM``) from :attr:`actor` in this process, or from the
        Ray workers' copies of it (``collection``). It resets the env."""
        if self.collection is not None:
            return self.collection.collector(self.actor, frames_per_batch=self.schedule.num_envs)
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

    def request_stop(self, reason: str | None = None) -> None:
        """Stops :meth:`train` at the next episode boundary, after a checkpoint there.

        Safe from a signal handler (``with trainer.stop_on_signal(): trainer.train()``): the
        run stops between two steps of the schedule, never inside an update or a write, and
        at a boundary, where its checkpoint resumes it exactly.
        """
        self.stop_reason = reason or "stop requested"

    # ------------------------------------------------------------------ hooks
    def _store_step(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch_process``: the step's live transitions into the buffer, the returns summed."""
        c = self.counters
        data = batch.reshape(-1)
        live = data if self._ended_key is None else data[~data[self._ended_key].view(-1)]
        if live.numel():
            self.replay_buffer.extend(live.select(*self._stored_keys, strict=True))
            self._recent.append(live.select(*self._state_keys))
        c["env_steps"] += 1
        c["transitions"] += self.schedule.num_envs
        now = time.perf_counter()
        c["collect_time"] += now - self._step_started
        self._step_started = now
        done = self._track_returns(data)
        boundary = c["env_steps"] % self.schedule.episode_length == 0
        if bool(done.all()) != boundary or (not boundary and bool(done.any())):
            raise RuntimeError(
                f"the env's episodes must all end together every "
                f"schedule.episode_length={self.schedule.episode_length} steps (MAAC's "
                f"synchronous rounds); at step {c['env_steps']} done is {done.tolist()}: check "
                "the env's episode length"
            )
        return data

    def optim_steps(self, batch: TensorDictBase, **kwargs) -> None:
        """MAAC's round: ``num_updates`` TorchRL optimization steps when an update is due."""
        c = self.counters
        if self.schedule.update_due(c["transitions"], len(self.replay_buffer)):
            super().optim_steps(batch, **kwargs)
            c["update_rounds"] += 1
            self.actor.eval()
            if self.collection is not None:  # the workers' copies of the policies follow
                self.collector.update_policy_weights_(self.actor)

    def _sample(self, batch: TensorDictBase) -> TensorDictBase:
        """``process_optim_batch``: every update samples its own batch from the buffer."""
        return self.replay_buffer.sample()

    def _after_update(self, losses: dict) -> None:
        self._last_losses = losses
        self.counters["updates"] += 1

    def _at_step_end(self) -> None:
        """``post_steps``: times the step; at an episode boundary, MAAC's per-episode work."""
        c = self.counters
        now = time.perf_counter()
        c["update_time"] += now - self._step_started
        self._step_started = now
        c["wall_time"] = now - self._start
        if c["env_steps"] % self.schedule.episode_length:
            return
        c["episodes"] += self.schedule.num_envs
        self._apply_gamma_schedule()
        final = self.finished
        extra: dict[str, float] = {}
        if self.evaluator is not None and (self._eval_every.due(c["episodes"]) or final):
            extra.update(self.evaluator.evaluate(c["evaluations"]))
            c["evaluations"] += 1
            self._eval_every.advance(c["episodes"])
        if self._attention_every.due(c["episodes"]) or final:
            extra.update(self.attention.save(self._recent, c))
            self._attention_every.advance(c["episodes"])
        if self._log_every.due(c["episodes"]) or final or extra:
            c["wall_time"] = time.perf_counter() - self._start
            self.last_row = self._log_row(extra)
            self._log_every.advance(c["episodes"])
        if self._bar is not None:
            self._bar.update(c, self.last_row)
        stopping = self.stop_reason is not None and not final
        if self._checkpoint_every.due(c["updates"]) or final or stopping:
            if not stopping:
                self._checkpoint_every.advance(c["updates"])
            c["wall_time"] = time.perf_counter() - self._start
            self.save()
        if stopping:
            super().request_stop(self.stop_reason)
        self._step_started = time.perf_counter()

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
    def save(self) -> None:
        """Writes a checkpoint (TorchRL's, rotated: the newest two are kept)."""
        if self.checkpointer is None:
            return
        c = self.counters
        self.checkpointer.save(
            step=c["episodes"], metadata={"episodes": c["episodes"], "updates": c["updates"]}
        )

    def _saved(self, path) -> None:
        if self._replay is not None:
            self._replay.commit()
            keep = []
            for kept in self.checkpointer.checkpoints():
                try:
                    keep.append(self.checkpointer.component_state(kept, "replay_buffer"))
                except Exception:  # a damaged older checkpoint names nothing worth keeping
                    continue
            self._replay.store.collect_garbage(keep)
        self.last_checkpoint = self.counters["episodes"]

    def resume(self) -> None:
        """Loads the run's newest intact checkpoint; its log is truncated to the rows before.

        A damaged newest checkpoint falls back, with a warning, to the one before it; one from
        another configuration or format is refused.
        """
        if self.checkpointer is None:
            raise ValueError("resuming needs the trainer's out_dir")
        self._loaded = self.checkpointer.load()
        if self._replay is None:
            warnings.warn(
                "the checkpoint holds no replay buffer: the resumed run restarts from an empty one"
            )
        if not self._env_streams:
            warnings.warn(
                "no env random-stream hooks: the resumed run is not an exact continuation"
            )
        self.last_checkpoint = self.counters["episodes"]
        self.run_logger.truncate(self.counters["log_rows"])

    def state_dict(self) -> dict:
        """The trainer's own state (counters, logs' windows, recent samples, loss, updater)."""
        return {
            "loss": self.loss.state_dict(),
            "updater": self.updater.state_dict(),
            "counters": dict(self.counters),
            "episode_returns": {g: list(v) for g, v in self._episode_returns.items()},
            "last_losses": dict(self._last_losses),
            "schedule": asdict(self.schedule),
            "recent": list(self._recent),
            "optim_count": self._optim_count,
        }

    def load_state_dict(self, state: Mapping) -> None:
        self.loss.load_state_dict(state["loss"])
        self.updater.load_state_dict(state["updater"])
        self.counters.update(state["counters"])
        for g, v in state["episode_returns"].items():
            self._episode_returns[g].clear()
            self._episode_returns[g].extend(v)
        self._last_losses = dict(state["last_losses"])
        self._recent.clear()
        self._recent.extend(state.get("recent", []))
        self._optim_count = int(state.get("optim_count", self.counters["updates"]))
        self.collected_frames = int(self.counters["transitions"])

    # ------------------------------------------------------------------ the loop
    def train(self) -> dict[str, float]:
        """Runs (or continues) the schedule; returns the final log row.

        Returns at once when the budget is done already (a finished run resumed as it is).
        """
        if self.finished:
            return self.last_row
        self.actor.eval()
        self.collector = self.make_collector()  # resets the env: after a resume's streams
        if self._loaded is not None:
            self._loaded.apply_rng()  # after the collector's reset, as the run it continues
            self._loaded = None
        self._running_return = self._zero_returns()
        self._apply_gamma_schedule()
        c = self.counters
        self._bar = None
        if self.progress:
            self._bar = ProgressReporter(
                self.schedule.rounds * self.schedule.num_envs,
                c["episodes"],
                every_s=self.progress_every_s,
            )
        self._start = time.perf_counter() - c["wall_time"]
        self._step_started = time.perf_counter()
        self.collected_frames = int(c["transitions"])
        self.total_frames = self.schedule.env_steps * self.schedule.num_envs
        try:
            super().train()
        finally:
            if self._bar is not None:
                self._bar.close()
        return self.last_row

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


class _TrainerState:
    """The trainer's own state as one checkpoint component (the loss, the updater's optimizers
    and counters, the log windows): TorchRL's automatic components (policy, loss, optimizer,
    collector, the whole replay buffer) would duplicate it, and are not registered."""

    def __init__(self, trainer: MAACTrainer) -> None:
        self.trainer = trainer

    def state_dict(self) -> dict:
        return self.trainer.state_dict()

    def load_state_dict(self, state: Mapping) -> None:
        self.trainer.load_state_dict(state)

"""The pieces :class:`~.trainer.MAACTrainer` hooks into TorchRL's ``Trainer``, one job each.

* :class:`MAACStepper`: the optimization stepper, one MAAC update
  (:class:`~torchrl_sparse_attn.updater.MAACUpdater`: the critic step with its ``1/N`` scaling and
  clip, each policy's step and clip, the soft target update, bf16 autocast) per sampled batch;
* :class:`Evaluator`: greedy and sampled returns on an evaluation env, from a fixed set of start
  states or new ones at every evaluation;
* :class:`AttentionSnapshots`: the critic's attention on the most recent transitions, its
  statistics and a snapshot file;
* :class:`ReplayComponent` and :class:`EnvStreams`: the replay buffer and the env's random
  streams as checkpoint components.

Example:
    >>> from torchrl_sparse_attn.testing import make_random_teams_env
    >>> from torchrl_sparse_attn import MAACLoss, SparseAttentionCritic, make_maac_actor
    >>> env = make_random_teams_env(max_cycles=5)
    >>> critic = SparseAttentionCritic.from_env(env, hidden_dim=8, n_heads=2,
    ...                                         return_attention=True)
    >>> actor = make_maac_actor(env, hidden_dim=8)
    >>> loss = MAACLoss(actor, critic)
    >>> evaluator = Evaluator(env, actor, loss, episode_length=5, seed=0)
    >>> sorted(evaluator.evaluate(0))[:2]
    ['eval_greedy_return', 'eval_greedy_return/base']
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.trainers import OptimizationStepper

from ..analysis.metrics import snapshot_statistics
from ..updater import MAACUpdater
from .checkpoint import atomic_write_bytes
from .replay_store import ReplayCheckpointer

__all__ = [
    "EVAL_SEED_OFFSET",
    "AttentionSnapshots",
    "EnvStreams",
    "Evaluator",
    "MAACStepper",
    "ReplayComponent",
]

#: the evaluation env's seed is the run's plus this; world ``k`` of a batch seeded ``s`` is
#: seeded ``s + 1000 k`` (envs.torchrl), so evaluation worlds (``seed + 3 + 1000 m``) never share
#: a seed with the training worlds (``seed + 1000 k``): their residues modulo 1000 differ
EVAL_SEED_OFFSET = 100_003
_WORLD_SEED_STRIDE = 1000


def next_key(key: NestedKey) -> NestedKey:
    return unravel_key(("next", key))


class MAACStepper(OptimizationStepper):
    """One MAAC update per sub-batch, as the ``Trainer``'s optimization stepper.

    Args:
        updater (MAACUpdater): the update (optimizers, clipping, soft targets, precision).
        on_update (callable, optional): called with the update's losses (floats) after each.
    """

    def __init__(
        self, updater: MAACUpdater, on_update: Callable[[dict], None] | None = None
    ) -> None:
        self.updater = updater
        self.on_update = on_update

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        losses = self.updater.update(sub_batch)
        if self.on_update is not None:
            self.on_update(losses)
        return TensorDict({k: torch.tensor(v) for k, v in losses.items()}, batch_size=[])

    def state_dict(self) -> dict[str, Any]:
        return self.updater.state_dict()

    def load_state_dict(self, state_dict: Mapping) -> None:
        self.updater.load_state_dict(state_dict)


class Evaluator:
    """Greedy and sampled returns of ``actor`` on ``env`` (one episode per world).

    The return of a group is the per-episode sum of its rewards, averaged over its agents and
    episodes; ``eval_<mode>_return`` is the report group's.

    Args:
        env (EnvBase): the evaluation env (``eval_episodes`` worlds).
        actor: the policy.
        loss: the loss, whose reward keys are read.
        episode_length (int): steps per episode.
        seed (int): the run's seed.

    Keyword Args:
        report_group (str, optional): defaults to the first group.
        fresh_states (bool): new start states at every evaluation (evaluation ``e`` seeds its
            worlds from ``seed + EVAL_SEED_OFFSET + 1000 * eval_episodes * e``), instead of
            the same set each time (``e = 0`` always). Defaults to ``True``.
    """

    def __init__(
        self,
        env: EnvBase,
        actor,
        loss,
        *,
        episode_length: int,
        seed: int,
        report_group: str | None = None,
        fresh_states: bool = True,
    ) -> None:
        self.env = env
        self.actor = actor
        self.episode_length = int(episode_length)
        self.seed = int(seed)
        self.groups = list(loss.group_names)
        self.report_group = report_group or self.groups[0]
        self.reward_keys = {g: next_key(loss.group_key("reward", g)) for g in self.groups}
        self.fresh_states = bool(fresh_states)
        self.n_worlds = int(env.batch_size.numel()) if len(env.batch_size) else 1

    def env_seed(self, index: int) -> int:
        """The seed of evaluation ``index``'s env (its world ``k`` gets this + 1000 k)."""
        shift = index * self.n_worlds * _WORLD_SEED_STRIDE if self.fresh_states else 0
        return self.seed + EVAL_SEED_OFFSET + shift

    @torch.no_grad()
    def evaluate(self, index: int) -> dict[str, float]:
        """Evaluation number ``index`` (0, 1, ...): the greedy, then the sampled returns."""
        results = {}
        self.actor.eval()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed + 7919 + (index if self.fresh_states else 0))
            for mode, exploration in (
                ("greedy", ExplorationType.DETERMINISTIC),
                ("sampled", ExplorationType.RANDOM),
            ):
                self.env.set_seed(self.env_seed(index))
                with set_exploration_type(exploration):
                    rollout = self.env.rollout(
                        self.episode_length, policy=self.actor, break_when_any_done=False
                    )
                for g in self.groups:
                    ret = rollout[self.reward_keys[g]].sum(-3)  # over time: [E, n, 1]
                    results[f"eval_{mode}_return/{g}"] = float(ret.mean())
                results[f"eval_{mode}_return"] = results[f"eval_{mode}_return/{self.report_group}"]
        return results

    def close(self) -> None:
        self.env.close()


class AttentionSnapshots:
    """The critic's attention (eval mode) on recent transitions: statistics and a file.

    Args:
        critic: the :class:`~torchrl_sparse_attn.SparseAttentionCritic` (``return_attention``).
        samples (int): transitions per snapshot.
        out_dir (str, optional): snapshots go to ``<out_dir>/attention/episode_<n>.pt``.
        device: where the critic runs.
    """

    def __init__(self, critic, samples: int, out_dir: str | None, device: Any = "cpu") -> None:
        self.critic = critic
        self.samples = int(samples)
        self.out_dir = out_dir
        self.device = torch.device(device)
        self.groups = list(critic.group_names)
        self.group_specs = critic.group_specs
        self.n_agents = {g: self.group_specs[g].n_agents for g in self.groups}

    @torch.no_grad()
    def snapshot(self, recent: Sequence[TensorDictBase]) -> dict[str, Any]:
        """Attention per group on ``recent`` transitions, and their observations."""
        if not recent:
            return {}
        td = torch.cat(list(recent), 0)[: self.samples].to(self.device)
        self.critic.eval()
        out = self.critic(td.clone(False))
        keys = set(out.keys(True))
        snap: dict[str, Any] = {
            g: out[spec.attention_key].cpu()
            for g, spec in self.group_specs.items()
            if unravel_key(spec.attention_key) in keys
        }
        # The observations let an analysis recover ground truth (e.g. Rover-Tower's pairing).
        snap["_observation"] = {g: td[s.obs_key].cpu() for g, s in self.group_specs.items()}
        return snap

    def save(self, recent: Sequence[TensorDictBase], counters: Mapping) -> dict[str, float]:
        """Takes a snapshot, writes it (with an ``out_dir``), returns its log statistics."""
        snap = self.snapshot(recent)
        stats: dict[str, float] = {}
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
            name = f"episode_{counters['episodes']:07d}.pt"
            # float32: float16 would flush tiny softmax weights to 0 and fake sparsity
            payload: dict[str, Any] = {g: snap[g].float() for g in self.groups}
            payload["_observation"] = {
                g: o.to(torch.float16) for g, o in snap["_observation"].items()
            }
            payload["_meta"] = {
                "episodes": counters["episodes"],
                "updates": counters["updates"],
                "groups": self.groups,
                "n_agents": self.n_agents,
            }
            buf = io.BytesIO()
            torch.save(payload, buf)
            atomic_write_bytes(os.path.join(self.out_dir, "attention", name), buf.getvalue())
        return stats


class ReplayComponent:
    """The replay buffer as a checkpoint component: only the rows new since the last save.

    ``state_dict`` writes those rows into the run's chunk store (:class:`ReplayCheckpointer`)
    and returns the buffer's description; :meth:`commit` / :meth:`discard` settle that save
    once the checkpoint naming it is published, or not.

    Args:
        buffer: the TorchRL replay buffer.
        store (ReplayCheckpointer): the run's chunk store.
        written (callable): transitions written to ``buffer`` so far.
    """

    def __init__(self, buffer, store: ReplayCheckpointer, written: Callable[[], int]) -> None:
        self.buffer = buffer
        self.store = store
        self.written = written
        self.pending: dict | None = None

    def state_dict(self) -> dict:
        self.pending = self.store.save(self.buffer, written=self.written())
        return self.pending

    def load_state_dict(self, state: Mapping) -> None:
        self.store.load(self.buffer, state)

    def commit(self) -> None:
        if self.pending is not None:
            self.store.commit(self.pending)
            self.pending = None

    def discard(self) -> None:
        if self.pending is not None:
            self.store.discard(self.pending)
            self.pending = None


class EnvStreams:
    """An env's own random streams as a checkpoint component.

    Args:
        env: the collection env.
        get (callable): ``(env) -> state`` of its streams as they were before its latest reset.
        set (callable): ``(env, state) -> None``, applied at its next reset.
    """

    def __init__(self, env, get: Callable, set: Callable) -> None:  # noqa: A002
        self.env = env
        self._get = get
        self._set = set

    def state_dict(self) -> dict:
        return {"streams": self._get(self.env)}

    def load_state_dict(self, state: Mapping) -> None:
        self._set(self.env, state["streams"])

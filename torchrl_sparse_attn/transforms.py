"""Synchronous episodes for batched envs whose worlds can terminate early (VMAS).

MAAC collects in rounds: all worlds start an episode together and end it together after
``episode_length`` steps. A batched env such as VMAS ends a world's episode as soon as its task
is solved or failed (``balance``: the package touches the ground). :class:`SynchronousEpisodes`
keeps the rounds synchronous without losing that termination:

* the env's ``done`` / ``truncated`` become true for every world at step ``episode_length``
  only, so the collector resets all worlds together;
* a world's termination is kept in the observation entry ``"episode_terminated"`` (``[*B, 1]``
  bool, latched until the next reset), which the loss reads as its ``terminated`` key: the
  transition that terminates is not bootstrapped;
* the steps a world takes after its episode terminated carry no reward, and the trainer does
  not store them (their root ``"episode_terminated"`` is true).

A world whose env *truncates* early (not terminated, the base env's own time limit) is an error:
set the base env's limit at or beyond ``episode_length`` (VMAS: ``max_steps=None``).

Example:
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl_sparse_attn.testing import EarlyTerminationEnv
    >>> # world 0 terminates at its 2nd step, world 1 never
    >>> env = TransformedEnv(EarlyTerminationEnv(terminate_at=[2, 0]), SynchronousEpisodes(4))
    >>> rollout = env.rollout(4, break_when_any_done=False)
    >>> rollout["next", "done"].squeeze(-1).tolist()
    [[False, False, False, True], [False, False, False, True]]
    >>> rollout["next", EPISODE_TERMINATED].squeeze(-1).tolist()
    [[False, True, True, True], [False, False, False, False]]
    >>> rollout["next", "agent", "reward"][..., 0, 0].tolist()  # none after the termination
    [[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]]
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs.transforms import Transform

__all__ = ["EPISODE_TERMINATED", "ROUND_STEP", "SynchronousEpisodes"]

#: observation entry: the world's episode has terminated (latched until the next reset)
EPISODE_TERMINATED = "episode_terminated"
#: observation entry: steps since the world's last reset
ROUND_STEP = "round_step"


class SynchronousEpisodes(Transform):
    """Ends every world's episode at ``episode_length``; early terminations become a flag.

    The parent env must have root-level ``"done"`` (and optionally ``"terminated"`` /
    ``"truncated"``) entries of shape ``[*B, 1]``, as VMAS and single-done TorchRL envs have.

    Args:
        episode_length (int): the steps of every round, > 0.

    Raises:
        ValueError: ``episode_length`` is not a positive integer; at a step, the base env
            truncated a world before ``episode_length``.
    """

    invertible = False

    def __init__(self, episode_length: int):
        if isinstance(episode_length, bool) or not isinstance(episode_length, int):
            raise ValueError(f"episode_length must be a positive integer, got {episode_length!r}")
        if episode_length < 1:
            raise ValueError(f"episode_length must be a positive integer, got {episode_length}")
        super().__init__()
        self.episode_length = episode_length

    # ------------------------------------------------------------------ specs
    def _root_done_keys(self) -> list[str]:
        done_spec = self.parent.output_spec["full_done_spec"]
        all_keys = list(done_spec.keys(True, True))
        keys = [k for k in ("done", "terminated", "truncated") if k in all_keys]
        nested = [k for k in all_keys if not isinstance(k, str)]
        if "done" not in keys or nested:
            raise ValueError(
                "SynchronousEpisodes needs root-level done entries only ('done', optionally "
                f"'terminated' and 'truncated', as VMAS has); the env's done spec has {all_keys}"
            )
        return keys

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = (*self.parent.batch_size, 1)
        device = observation_spec.device
        observation_spec[EPISODE_TERMINATED] = Binary(
            n=1, shape=shape, dtype=torch.bool, device=device
        )
        observation_spec[ROUND_STEP] = Unbounded(shape=shape, dtype=torch.int64, device=device)
        return observation_spec

    def transform_done_spec(self, done_spec: Composite) -> Composite:
        if "truncated" not in done_spec.keys():
            done_spec["truncated"] = done_spec["done"].clone()
        if "terminated" not in done_spec.keys():
            done_spec["terminated"] = done_spec["done"].clone()
        return done_spec

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        shape = (*tensordict_reset.batch_size, 1)
        device = tensordict_reset.device
        reset = None if tensordict is None else tensordict.get("_reset", None)
        fresh_flag = torch.zeros(shape, dtype=torch.bool, device=device)
        fresh_step = torch.zeros(shape, dtype=torch.int64, device=device)
        if reset is not None and tensordict.get(EPISODE_TERMINATED, None) is not None:
            reset = reset.reshape(shape)
            fresh_flag = torch.where(reset, fresh_flag, tensordict.get(EPISODE_TERMINATED))
            fresh_step = torch.where(reset, fresh_step, tensordict.get(ROUND_STEP))
        tensordict_reset.set(EPISODE_TERMINATED, fresh_flag)
        tensordict_reset.set(ROUND_STEP, fresh_step)
        for key in ("done", "terminated", "truncated"):
            tensordict_reset.set(key, torch.zeros(shape, dtype=torch.bool, device=device))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        keys = self._root_done_keys()
        ended_before = tensordict.get(EPISODE_TERMINATED)
        step = tensordict.get(ROUND_STEP) + 1
        base_done = next_tensordict.get("done")
        base_terminated = next_tensordict.get("terminated") if "terminated" in keys else base_done
        if "truncated" in keys:
            early = (
                next_tensordict.get("truncated") & ~base_terminated & (step < self.episode_length)
            )
            if bool((early & ~ended_before).any()):
                raise ValueError(
                    "SynchronousEpisodes: the base env truncated a world at round step "
                    f"{int(step[early].min())} < episode_length={self.episode_length}; raise "
                    "the base env's own step limit (VMAS: max_steps=None)"
                )
        # rewards of the steps after a world's episode ended are not part of any episode
        for key in self.parent.full_reward_spec.keys(True, True):
            reward = next_tensordict.get(key)
            batch = ended_before.shape[:-1]
            gone = ended_before.reshape(*batch, *[1] * (reward.dim() - len(batch)))
            next_tensordict.set(key, torch.where(gone, torch.zeros_like(reward), reward))
        next_tensordict.set(EPISODE_TERMINATED, ended_before | base_terminated)
        next_tensordict.set(ROUND_STEP, step)
        round_end = step >= self.episode_length
        next_tensordict.set("done", round_end)
        next_tensordict.set("truncated", round_end)
        next_tensordict.set("terminated", torch.zeros_like(round_end))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "SynchronousEpisodes works inside an env (TransformedEnv), not as a module"
        )

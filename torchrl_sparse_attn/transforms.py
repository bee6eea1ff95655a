"""TorchRL transforms MAAC's envs need: synchronous episodes and flat observations.

:class:`FlattenAgentObservations` flattens each agent's observation of any shape (images,
grids: SISL pursuit's ``7 x 7 x 3``) into the one dimension the critic's and policies' encoders
take; the shape before flattening is kept for an observation encoder (``algo.obs_encoder``).

Synchronous episodes for batched envs whose worlds can terminate early (VMAS, PettingZoo envs
that end a world when its task is done):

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

With ``group_done=True`` the base env may also have per-group done entries (a batch of
TorchRL's ``PettingZooWrapper``, whose root ``"terminated"`` is any agent's): they end with the
round as the root ones do.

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

import math
from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

__all__ = [
    "EPISODE_TERMINATED",
    "ROUND_STEP",
    "FlattenAgentObservations",
    "SynchronousEpisodes",
    "flatten_agent_observations",
]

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
        group_done (bool): also accept (and end with the round) per-group done entries, as
            TorchRL's ``PettingZooWrapper`` has; a world has terminated when the root
            ``"terminated"`` says so. Defaults to ``False`` (root-level done entries only).

    Raises:
        ValueError: ``episode_length`` is not a positive integer; at a step, the base env
            truncated a world before ``episode_length``.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_sparse_attn.testing import EarlyTerminationEnv
        >>> env = TransformedEnv(EarlyTerminationEnv([1, 0]), SynchronousEpisodes(3))
        >>> env.rollout(3, break_when_any_done=False)["next", "done"].squeeze(-1).tolist()
        [[False, False, True], [False, False, True]]
    """

    invertible = False

    def __init__(self, episode_length: int, *, group_done: bool = False):
        if isinstance(episode_length, bool) or not isinstance(episode_length, int):
            raise ValueError(f"episode_length must be a positive integer, got {episode_length!r}")
        if episode_length < 1:
            raise ValueError(f"episode_length must be a positive integer, got {episode_length}")
        super().__init__()
        self.episode_length = episode_length
        self.group_done = bool(group_done)

    # ------------------------------------------------------------------ specs
    def _root_done_keys(self) -> list[str]:
        done_spec = self.parent.output_spec["full_done_spec"]
        all_keys = list(done_spec.keys(True, True))
        keys = [k for k in ("done", "terminated", "truncated") if k in all_keys]
        nested = [k for k in all_keys if not isinstance(k, str)]
        if "done" not in keys or (nested and not self.group_done):
            raise ValueError(
                "SynchronousEpisodes needs root-level done entries only ('done', optionally "
                f"'terminated' and 'truncated', as VMAS has; group_done=True for per-group ones "
                f"too); the env's done spec has {all_keys}"
            )
        return keys

    def _group_done_keys(self) -> list[tuple]:
        done_spec = self.parent.output_spec["full_done_spec"]
        return [k for k in done_spec.keys(True, True) if not isinstance(k, str)]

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

    def _end_group_flags(self, next_tensordict: TensorDictBase, round_end: torch.Tensor) -> None:
        for key in self._group_done_keys() if self.group_done else ():
            value = next_tensordict.get(key)
            batch = round_end.shape[:-1]
            end = round_end.reshape(*batch, *[1] * (value.dim() - len(batch))).expand_as(value)
            flag = torch.zeros_like(value) if key[-1] == "terminated" else end.clone()
            next_tensordict.set(key, flag)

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
        self._end_group_flags(next_tensordict, round_end)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "SynchronousEpisodes works inside an env (TransformedEnv), not as a module"
        )


class FlattenAgentObservations(Transform):
    """Flattens each agent's observation ``[*B, n, *shape]`` into ``[*B, n, prod(shape)]``.

    MAAC's encoders take one feature vector per agent; observations with trailing dimensions
    (images, grids) are flattened in the env, row-major (``reshape``), so that the replay
    buffer stores them as the networks read them (the same bytes as the original shape). The
    shape before flattening is kept in :attr:`shapes`, which
    :func:`~torchrl_sparse_attn.specs.group_specs_from_env` puts in the group specs
    (``obs_shape``) for an observation encoder that needs it (a convolution).

    Args:
        shapes (Mapping[NestedKey, tuple[int, ...]]): observation key -> each agent's shape
            (without the agent dimension), e.g. ``{("pursuer", "observation"): (7, 7, 3)}``.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_sparse_attn.testing import make_random_teams_env
        >>> env = make_random_teams_env({"cam": (2, (4, 4, 3), 5)})
        >>> env.observation_spec["cam", "observation"].shape
        torch.Size([2, 4, 4, 3])
        >>> flat = TransformedEnv(env, FlattenAgentObservations.from_env(env))
        >>> flat.rollout(3)["cam", "observation"].shape
        torch.Size([3, 2, 48])
    """

    invertible = False

    def __init__(self, shapes: Mapping[NestedKey, tuple[int, ...]]):
        if not isinstance(shapes, Mapping) or not shapes:
            raise ValueError(f"shapes must be a non-empty mapping key -> shape, got {shapes!r}")
        self.shapes = {unravel_key(k): tuple(int(d) for d in v) for k, v in shapes.items()}
        for key, shape in self.shapes.items():
            if len(shape) < 2 or min(shape) < 1:
                raise ValueError(
                    f"FlattenAgentObservations: {key} has shape {shape}, expected two or more "
                    "positive dimensions to flatten"
                )
        keys = list(self.shapes)
        super().__init__(in_keys=keys, out_keys=keys)

    @classmethod
    def from_env(cls, env, obs_key: str = "observation") -> FlattenAgentObservations | None:
        """The transform for every group of ``env`` whose ``(group, obs_key)`` has trailing
        dimensions, or ``None`` when every observation is flat already."""
        from .specs import env_group_map

        specs = env.full_observation_spec_unbatched
        shapes = {}
        for g in env_group_map(env):
            key = (g, obs_key)
            if key in specs.keys(True, True) and len(specs[key].shape) > 2:
                shapes[key] = tuple(specs[key].shape[1:])
        return cls(shapes) if shapes else None

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        raise RuntimeError("FlattenAgentObservations flattens per key: see _call")

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key, shape in self.shapes.items():
            value = next_tensordict.get(key, None)
            if value is None:
                continue
            if tuple(value.shape[-len(shape) :]) != shape:
                raise ValueError(
                    f"FlattenAgentObservations: {key} has shape {tuple(value.shape)}, expected "
                    f"[..., {', '.join(map(str, shape))}]"
                )
            flat = value.reshape(*value.shape[: -len(shape)], math.prod(shape))
            next_tensordict.set(key, flat)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, shape in self.shapes.items():
            spec = observation_spec[key]
            lead = tuple(spec.shape[: -len(shape)])
            new_shape = (*lead, math.prod(shape))
            if isinstance(spec, Bounded):
                low = spec.space.low.reshape(new_shape)
                high = spec.space.high.reshape(new_shape)
                new = Bounded(low, high, shape=new_shape, dtype=spec.dtype, device=spec.device)
            else:
                new = Unbounded(shape=new_shape, dtype=spec.dtype, device=spec.device)
            observation_spec[key] = new
        return observation_spec


def flatten_agent_observations(env):
    """``env`` with its agents' observations flattened (:class:`FlattenAgentObservations`),
    or ``env`` itself when they are flat already.

    Examples:
        >>> from torchrl_sparse_attn.testing import make_random_teams_env
        >>> env = make_random_teams_env()
        >>> flatten_agent_observations(env) is env
        True
    """
    from torchrl.envs import TransformedEnv

    transform = FlattenAgentObservations.from_env(env)
    return env if transform is None else TransformedEnv(env, transform)

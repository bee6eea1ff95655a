"""A batched TorchRL env whose worlds terminate at different steps, as VMAS's do.

World ``k`` of a batch terminates at step ``terminate_at[k]`` after its reset (0 = never).
Every agent gets reward 1 per step and observes the step count, so tests can tell exactly which
steps were kept. The done entries are root-level ``[B, 1]`` (VMAS's layout).

Example:
    >>> env = EarlyTerminationEnv(terminate_at=[2, 0])
    >>> env.group_map
    {'agent': ['agent_0', 'agent_1']}
    >>> # a plain rollout resets world 0 once it terminates
    >>> env.rollout(3, break_when_any_done=False)["next", "terminated"].squeeze(-1).tolist()
    [[False, True, False], [False, False, False]]
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["EarlyTerminationEnv"]


class EarlyTerminationEnv(EnvBase):
    """``len(terminate_at)`` worlds of ``n_agents`` agents in one group ``"agent"``.

    Once a world has terminated it stays terminated (its ``terminated`` is true at every later
    step) until it is reset, as a VMAS world whose task is done; with ``latched=False`` its
    ``terminated`` is true at the terminating step only (an env whose flag does not stay set
    after its world ended), which :class:`~torchrl_sparse_attn.transforms.SynchronousEpisodes`
    must latch itself.

    Args:
        terminate_at (sequence of int): per world, the step at which it terminates (0: never).
        n_agents (int): agents of the group. Defaults to ``2``.
        n_actions (int): discrete actions. Defaults to ``3``.
        truncate_at (int, optional): the base env's own time limit (truncation), for tests of
            envs that truncate early. Defaults to none.
        latched (bool): ``terminated`` stays true after the terminating step. Defaults to
            ``True``.
    """

    def __init__(
        self,
        terminate_at: Sequence[int],
        n_agents: int = 2,
        n_actions: int = 3,
        truncate_at: int | None = None,
        latched: bool = True,
    ):
        worlds = len(terminate_at)
        super().__init__(batch_size=torch.Size([worlds]))
        self.group_map = {"agent": [f"agent_{i}" for i in range(n_agents)]}
        self.terminate_at = torch.as_tensor(list(terminate_at), dtype=torch.int64)
        self.truncate_at = truncate_at
        self.latched = bool(latched)
        self.n_agents = n_agents
        B, n = worlds, n_agents
        self.observation_spec = Composite(
            agent=Composite(observation=Unbounded((B, n, 2)), shape=(B, n)), shape=(B,)
        )
        self.action_spec = Composite(
            agent=Composite(action=Categorical(n_actions, shape=(B, n)), shape=(B, n)),
            shape=(B,),
        )
        self.reward_spec = Composite(
            agent=Composite(reward=Unbounded((B, n, 1)), shape=(B, n)), shape=(B,)
        )
        flag = Binary(n=1, shape=(B, 1), dtype=torch.bool)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(B,)
        )
        self._steps = torch.zeros(worlds, dtype=torch.int64)

    def _agents(self, **entries) -> TensorDict:
        return TensorDict(entries, batch_size=(*self.batch_size, self.n_agents))

    def _obs(self) -> torch.Tensor:
        step = self._steps.float()[:, None, None].expand(-1, self.n_agents, 1)
        return torch.cat([step, torch.rand(step.shape)], -1)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self._steps.zero_()
        else:
            self._steps[reset.reshape(-1)] = 0
        zeros = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            {
                "agent": self._agents(observation=self._obs()),
                "done": zeros,
                "terminated": zeros.clone(),
                "truncated": zeros.clone(),
            },
            batch_size=self.batch_size,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._steps += 1
        terminated = (self.terminate_at > 0) & (self._steps >= self.terminate_at)
        if not self.latched:
            terminated = (self.terminate_at > 0) & (self._steps == self.terminate_at)
        truncated = torch.zeros_like(terminated)
        if self.truncate_at is not None:
            truncated = self._steps >= self.truncate_at
        reward = torch.ones(*self.batch_size, self.n_agents, 1)
        return TensorDict(
            {
                "agent": self._agents(observation=self._obs(), reward=reward),
                "done": (terminated | truncated)[:, None],
                "terminated": terminated[:, None],
                "truncated": truncated[:, None],
            },
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed: int | None) -> None:
        pass

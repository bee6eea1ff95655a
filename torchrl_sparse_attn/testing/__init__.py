"""Test helpers kept out of the library proper (as ``torchrl.testing``): reference
implementations to check the batched code against, and small foreign envs.

Nothing in :mod:`torchrl_sparse_attn` imports this package; tests and benchmarks do.
"""

from .clipping import clip_each_agent_separately_
from .early_termination import EarlyTerminationEnv
from .envs import DEFAULT_TEAMS, RandomTeamsEnv, make_random_teams_env
from .reference_critic import ReferenceLoopAttentionCritic

__all__ = [
    "DEFAULT_TEAMS",
    "EarlyTerminationEnv",
    "RandomTeamsEnv",
    "ReferenceLoopAttentionCritic",
    "clip_each_agent_separately_",
    "make_random_teams_env",
]

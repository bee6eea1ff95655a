"""Ground truth for attention analysis, recovered from the agents' observations.

Which agents *should* an agent attend to? In Rover-Tower each rover needs its tower and each
tower its rover (a random pairing per episode, which each agent's observation encodes as a
one-hot of its partner's index); in Grouped CTC an agent's relevant agents are the three others
of its team (fixed by agent index). Cooperative Treasure Collection defines none. Each
scenario class computes its own (its ``attention_ground_truth`` method); this module looks the
scenario up by name in :mod:`envs.registry`.

Example:
    >>> import numpy as np
    >>> obs = {"rover": np.zeros((1, 4, 13)), "tower": np.zeros((1, 4, 8))}
    >>> for i, partner in enumerate([2, 0, 3, 1]):
    ...     obs["rover"][0, i, partner] = 1.0  # rover i is paired with tower `partner`
    ...     obs["tower"][0, partner, i] = 1.0
    >>> rel = attention_ground_truth("rover_tower", obs)
    >>> rel.shape, bool(rel[0, 0, 4 + 2]), bool(rel[0, 4 + 2, 0])
    ((1, 8, 8), True, True)
"""

from __future__ import annotations

from typing import Mapping, Optional

import numpy as np

from .registry import scenario_class

__all__ = ["attention_ground_truth", "run_ground_truth"]


def attention_ground_truth(
    name: str, observations: Mapping[str, np.ndarray], **options
) -> Optional[np.ndarray]:
    """``[S, N, N]`` boolean relevance (row attends, column is relevant), agents in group order.

    The scenario's :meth:`~envs.scenario.BatchedScenario.attention_ground_truth`, for the
    scenario registered under ``name`` configured with ``options``.

    Args:
        name: the environment name.
        observations: group -> ``[S, n_group, obs_dim]`` observations (numpy or torch).
        **options: the scenario's constructor options (e.g. ``n_teams=3``). Defaults: its
            default configuration.

    Returns:
        the relevance, or ``None`` for an environment that defines none
        (``treasure_collection``).

    Raises:
        ValueError: for an unknown name (listing the valid ones) or unexpected observations.
    """
    cls = scenario_class(name, what="environment")
    obs = {g: np.asarray(v, dtype=np.float64) for g, v in observations.items()}
    return cls(**options).attention_ground_truth(obs)


def run_ground_truth(env_cfg: Mapping, observations: Mapping, groups):
    """The relevance of a run's snapshot: ``[S, N, N]`` bool tensor, or ``None``.

    Args:
        env_cfg: the run's ``env`` config (``name``, ``options``).
        observations: group -> ``[S, n_group, obs_dim]`` tensors (a snapshot's).
        groups: the groups, in attention order.

    ``None`` where the environment defines no ground truth: foreign envs (``pettingzoo``,
    ``vmas``) and Cooperative Treasure Collection, or a snapshot without observations.
    """
    import torch

    from .registry import SCENARIOS

    name = env_cfg["name"]
    if not observations or name not in SCENARIOS:
        return None
    gt = attention_ground_truth(
        name,
        {g: np.asarray(observations[g]) for g in groups},
        **dict(env_cfg.get("options") or {}),
    )
    return None if gt is None else torch.from_numpy(np.ascontiguousarray(gt))

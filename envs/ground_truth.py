"""Ground truth for attention analysis, recovered from the agents' observations.

Which agents *should* an agent attend to? In Rover-Tower each rover needs its tower and each
tower its rover (a random pairing per episode, which each agent's observation encodes as a
one-hot of its partner's index); in Grouped CTC an agent's relevant agents are the three others
of its team (fixed by agent index). Cooperative Treasure Collection defines none.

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

from .parallel_env import ENV_NAMES

__all__ = ["attention_ground_truth"]


def attention_ground_truth(
    name: str, observations: Mapping[str, np.ndarray]
) -> Optional[np.ndarray]:
    """``[S, N, N]`` boolean relevance (row attends, column is relevant), agents in group order.

    Args:
        name: the environment name.
        observations: group -> ``[S, n_group, obs_dim]`` observations (numpy or torch).

    Returns:
        the relevance, or ``None`` for an environment that defines none
        (``treasure_collection``).
    """
    if name not in ENV_NAMES:
        raise ValueError(f"unknown environment {name!r}; valid names are {list(ENV_NAMES)}")
    obs = {g: np.asarray(v, dtype=np.float64) for g, v in observations.items()}
    if name == "treasure_collection":
        return None
    if name == "rover_tower":
        rover, tower = obs["rover"], obs["tower"]
        n = rover.shape[1]
        if rover.shape[-1] != 13 or tower.shape[-1] != 8 or tower.shape[1] != n:
            raise ValueError(
                f"unexpected Rover-Tower observation shapes {rover.shape} and {tower.shape}"
            )
        s = rover.shape[0]
        rel = np.zeros((s, 2 * n, 2 * n), dtype=bool)
        rows = np.arange(s)[:, None]
        agents = np.arange(n)[None, :]
        rover_partner = rover[..., :n].argmax(-1)  # the tower of rover i
        tower_partner = tower[..., :n].argmax(-1)  # the rover of tower t
        rel[rows, agents, n + rover_partner] = True
        rel[rows, n + agents, tower_partner] = True
        return rel
    # grouped_treasure_collection: the agent encoding's team one-hot sits right after p and v.
    groups = list(obs)
    team = np.concatenate([obs[g][..., 4:6].argmax(-1) for g in groups], axis=1)  # [S, N]
    rel = team[:, :, None] == team[:, None, :]
    rel &= ~np.eye(team.shape[1], dtype=bool)[None]
    return rel

"""Attention statistics logged during training and used by the analysis tools.

The critic writes, for every agent, its attention over all N agents of all groups
(``[*batch, n_agents, heads, N]``), exactly 0 on the agent itself. The statistics here are taken
over the *other* agents only, so that the structural zero on the diagonal never counts as
sparsity.

Example:
    >>> import torch
    >>> # 2 samples, 1 agent, 1 head, N = 3
    >>> w = torch.tensor([[[[0.0, 1.0, 0.0]]], [[[0.0, 0.5, 0.5]]]])
    >>> stats = attention_statistics(w, self_index=torch.tensor([0]))
    >>> stats["support"].tolist(), stats["zero_fraction"].tolist()
    ([1.5], [0.25])
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import torch

__all__ = ["attention_mass_on", "attention_statistics", "other_agents_mask", "snapshot_statistics"]


def other_agents_mask(n_agents: int, n_total: int, self_index: torch.Tensor) -> torch.Tensor:
    """Boolean ``[n_agents, n_total]`` mask, False at each agent's own slot.

    Args:
        n_agents (int): agents of the group whose rows are considered.
        n_total (int): all agents that can be attended (N).
        self_index (torch.Tensor): for each of the ``n_agents`` rows, its own column in ``[0, N)``.
    """
    self_index = torch.as_tensor(self_index, dtype=torch.long)
    if self_index.shape != (n_agents,):
        raise ValueError(f"self_index must have shape ({n_agents},), got {tuple(self_index.shape)}")
    if (self_index < 0).any() or (self_index >= n_total).any():
        raise ValueError(f"self_index {self_index.tolist()} out of range for N={n_total}")
    mask = torch.ones(n_agents, n_total, dtype=torch.bool)
    mask[torch.arange(n_agents), self_index] = False
    return mask


def attention_statistics(
    attention: torch.Tensor, self_index: torch.Tensor, valid: torch.Tensor | None = None
) -> dict[str, torch.Tensor]:
    """Per-head entropy, support size and fraction of exact zeros of attention weights.

    Args:
        attention (torch.Tensor): ``[*batch, n_agents, heads, N]`` weights, rows summing to 1
            over the other agents.
        self_index (torch.Tensor): ``[n_agents]`` column of each row's own agent.
        valid (torch.Tensor, optional): ``[*batch, N]`` boolean, False for absent agents, which
            are left out like the agent itself.

    Returns:
        a dict of ``[heads]`` tensors, averaged over batch and agents: ``entropy`` (nats),
        ``support`` (number of other agents with a weight > 0), ``zero_fraction`` (share of the
        other agents' weights that are exactly 0), ``max_weight`` (the largest weight of a row).
    """
    if attention.dim() < 3:
        raise ValueError(
            f"attention must be [*batch, n_agents, heads, N], got shape {tuple(attention.shape)}"
        )
    n_agents, heads, n_total = attention.shape[-3:]
    w = attention.detach().float()
    others = other_agents_mask(n_agents, n_total, self_index).to(w.device)[:, None, :]
    if valid is not None:
        others = others & valid.to(w.device)[..., None, None, :]
    others = others.expand_as(w)
    count = others.sum(-1).clamp_min(1)
    positive = (w > 0) & others
    support = positive.sum(-1).float()
    zero_fraction = 1.0 - support / count
    plogp = torch.where(
        positive, w * torch.log(w.clamp_min(torch.finfo(w.dtype).tiny)), torch.zeros_like(w)
    )
    entropy = -plogp.sum(-1)
    max_weight = torch.where(others, w, torch.zeros_like(w)).amax(-1)
    # every dim but heads: batch dims and agents
    reduce_dims = tuple(range(w.dim() - 2))
    return {
        "entropy": entropy.mean(reduce_dims),
        "support": support.mean(reduce_dims),
        "zero_fraction": zero_fraction.mean(reduce_dims),
        "max_weight": max_weight.mean(reduce_dims),
        "uniform_entropy": torch.full((heads,), math.log(max(n_total - 1, 1))),
    }


def attention_mass_on(attention: torch.Tensor, relevant: torch.Tensor) -> torch.Tensor:
    """Per-head attention mass on the relevant agents, averaged over samples and agents.

    Args:
        attention (torch.Tensor): ``[*batch, n_agents, heads, N]`` weights.
        relevant (torch.Tensor): ``[*batch, n_agents, N]`` boolean, True where column ``j`` is
            relevant to row ``i``. Rows with no relevant agent are left out.

    Returns:
        ``[heads]`` tensor in ``[0, 1]``.
    """
    if attention.dim() < 3:
        raise ValueError(
            f"attention must be [*batch, n_agents, heads, N], got {tuple(attention.shape)}"
        )
    expected = attention.shape[:-2] + attention.shape[-1:]
    if tuple(relevant.shape) != tuple(expected):
        raise ValueError(
            f"relevant must have shape {tuple(expected)} to match attention, "
            f"got {tuple(relevant.shape)}"
        )
    relevant = relevant.to(torch.bool)
    mass = (attention.float() * relevant.unsqueeze(-2)).sum(-1)  # [*batch, n, H]
    has = relevant.any(-1)  # [*batch, n]
    if not has.any():
        raise ValueError("no row has a relevant agent: the attention mass on them is undefined")
    mass = mass[has]  # [M, H]
    return mass.mean(0)


def snapshot_statistics(
    snapshot: Mapping[str, Any], relevance: torch.Tensor | None = None
) -> dict[str, dict[str, torch.Tensor]]:
    """Per-group, per-head attention statistics of one snapshot.

    Args:
        snapshot: one entry of :func:`load_attention_snapshots`.
        relevance (torch.Tensor, optional): ``[S, N, N]`` boolean ground truth over all agents
            (row = attending agent, in group order). Adds ``"mass_on_relevant"``.

    Returns:
        ``{group: {"entropy", "support", "zero_fraction", "max_weight"[, "mass_on_relevant"]}}``,
        each a ``[heads]`` tensor.
    """
    out = {}
    offset = 0
    for g in snapshot["groups"]:
        n = snapshot["n_agents"][g]
        w = snapshot["attention"][g]
        stats = attention_statistics(w, self_index=torch.arange(offset, offset + n))
        stats.pop("uniform_entropy")
        if relevance is not None:
            stats["mass_on_relevant"] = attention_mass_on(
                w, relevance[:, offset : offset + n, :].to(torch.bool)
            )
        out[g] = stats
        offset += n
    return out

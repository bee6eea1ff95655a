"""Reference per-agent gradient clipping: each agent's slice clipped as a separate policy.

Example:
    >>> import torch
    >>> w = torch.nn.Parameter(torch.zeros(2, 3))
    >>> w.grad = torch.tensor([[3.0, 0.0, 4.0], [0.1, 0.0, 0.0]])
    >>> [round(float(n), 4) for n in clip_each_agent_separately_([w], 2, 1.0)]
    [5.0, 0.1]
    >>> w.grad.norm(dim=1)
    tensor([1.0000, 0.1000])
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

__all__ = ["clip_each_agent_separately_"]


def clip_each_agent_separately_(
    params: Iterable[torch.Tensor], n_agents: int, max_norm: float
) -> list[torch.Tensor]:
    """Clips the ``k``-th slice of every stacked gradient with ``torch.nn.utils.clip_grad_norm_``.

    The plain way to clip ``n_agents`` separate policies whose parameters are stacked along
    the leading dimension: one torch call per agent on copies, written back. Returns the
    per-agent norms before clipping.
    """
    params = [p for p in params if p.grad is not None]
    norms = []
    for k in range(n_agents):
        copies = []
        for p in params:
            c = torch.nn.Parameter(torch.zeros_like(p[k]))
            c.grad = p.grad[k].clone()
            copies.append(c)
        norms.append(torch.nn.utils.clip_grad_norm_(copies, max_norm))
        for p, c in zip(params, copies):
            p.grad[k].copy_(c.grad)
    return norms

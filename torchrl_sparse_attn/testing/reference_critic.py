"""A per-agent, per-head loop implementation of the attention critic, to check the batched one.

Example:
    >>> import torch
    >>> from torchrl_sparse_attn.critic import AttentionCriticGroupSpec, SparseAttentionCritic
    >>> critic = SparseAttentionCritic(
    ...     {"agent": AttentionCriticGroupSpec(3, 5, 2)}, hidden_dim=8, n_heads=2
    ... ).eval()
    >>> ref = ReferenceLoopAttentionCritic.from_net(critic.module)
    >>> obs, act = torch.randn(4, 3, 5), torch.randint(2, (4, 3))
    >>> q_batched = critic.module.compute([obs], [act])[0][0]
    >>> q_loop = ref.compute([obs], [act])[0][0]
    >>> torch.allclose(q_batched, q_loop, atol=1e-5)
    True
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import nn
from torch.nn import functional as F

from torchrl_sparse_attn.layers import AgentBatchNorm, action_one_hot

if TYPE_CHECKING:
    from torchrl_sparse_attn.critic import _AttentionCriticNet

__all__ = ["ReferenceLoopAttentionCritic"]


class ReferenceLoopAttentionCritic(nn.Module):
    """A deliberately plain per-agent, per-head implementation of the attention critic.

    It holds one ``nn.Linear`` per agent and per head and loops over both in Python, the way
    MAAC's reference code is written, with torch's own ``F.batch_norm`` for the input
    normalization. It exists to check (tests) and to time (benchmarks) the batched
    :class:`_AttentionCriticNet`. Build it with :meth:`from_net`, which copies every weight and
    running statistic.
    """

    def __init__(self, net: _AttentionCriticNet) -> None:
        super().__init__()
        self.specs = list(net.specs)
        self.shared = [g.shared for g in net.groups]
        self.n_heads = net.n_heads
        self.head_dim = net.head_dim
        self.slope = net.negative_slope
        self.normalizer = net.normalizer
        hidden = net.hidden_dim
        first_norm = net.groups[0].sa_norm
        self.input_norm = isinstance(first_norm, AgentBatchNorm)
        self.track = self.input_norm and first_norm.track_running_stats
        self.momentum = first_norm.momentum if self.input_norm else 0.1
        self.eps = first_norm.eps if self.input_norm else 1e-5
        self.agents = nn.ModuleList()
        for spec, shared in zip(self.specs, self.shared):
            id_dim = spec.n_agents if shared else 0
            d, a = spec.obs_dim, spec.n_actions
            for _ in range(spec.n_agents):
                agent = nn.Module()
                agent.sa_encoder = nn.Linear(d + a + id_dim, hidden)
                agent.s_encoder = nn.Linear(d + id_dim, hidden)
                agent.q_hidden = nn.Linear(2 * hidden, hidden)
                # a continuous group's Q_i(o, a) is one value, from its own encoding e_i
                agent.q_out = nn.Linear(hidden, 1 if spec.continuous else a)
                agent.continuous = bool(spec.continuous)
                track = self.track
                agent.register_buffer("sa_mean", torch.zeros(d + a) if track else None)
                agent.register_buffer("sa_var", torch.ones(d + a) if track else None)
                agent.register_buffer("s_mean", torch.zeros(d) if track else None)
                agent.register_buffer("s_var", torch.ones(d) if track else None)
                self.agents.append(agent)
        self.key_heads = nn.ModuleList(
            nn.Linear(hidden, self.head_dim, bias=False) for _ in range(self.n_heads)
        )
        self.query_heads = nn.ModuleList(
            nn.Linear(hidden, self.head_dim, bias=False) for _ in range(self.n_heads)
        )
        self.value_heads = nn.ModuleList(
            nn.Linear(hidden, self.head_dim) for _ in range(self.n_heads)
        )

    @classmethod
    def from_net(cls, net: _AttentionCriticNet) -> ReferenceLoopAttentionCritic:
        """A loop implementation holding copies of ``net``'s parameters and statistics."""
        ref = cls(net)
        ref.load_from(net)
        ref.train(net.training)
        return ref

    @torch.no_grad()
    def load_from(self, net: _AttentionCriticNet) -> None:
        """Copies every parameter and running statistic of ``net`` into this module."""
        i = 0
        for group in net.groups:
            for k in range(group.n_agents):
                agent = self.agents[i]
                i += 1
                w = 0 if group.shared else k
                for name in ("sa_encoder", "s_encoder", "q_hidden", "q_out"):
                    src, dst = getattr(group, name), getattr(agent, name)
                    dst.weight.copy_(src.weight[w].T)
                    dst.bias.copy_(src.bias[w, 0])
                if self.track:
                    agent.sa_mean.copy_(group.sa_norm.running_mean[k])
                    agent.sa_var.copy_(group.sa_norm.running_var[k])
                    agent.s_mean.copy_(group.s_norm.running_mean[k])
                    agent.s_var.copy_(group.s_norm.running_var[k])
        dh = self.head_dim
        for h in range(self.n_heads):
            rows = slice(h * dh, (h + 1) * dh)
            self.key_heads[h].weight.copy_(net.key.weight[rows])
            self.query_heads[h].weight.copy_(net.query.weight[rows])
            self.value_heads[h].weight.copy_(net.value.weight[rows])
            self.value_heads[h].bias.copy_(net.value.bias[rows])

    def _norm(self, x, mean, var, present):
        """Torch's batch norm on one agent's ``[M, d]`` inputs, over its present rows only."""
        if not self.input_norm:
            return x
        if self.track and not self.training:
            return F.batch_norm(x, mean, var, training=False, eps=self.eps)
        rows = x if present is None else x[present]
        if self.track and rows.shape[0] < 2:
            return F.batch_norm(x, mean, var, training=False, eps=self.eps)
        # torch's layer on the present rows updates the running statistics; the rows of absent
        # samples are normalized with the same statistics.
        F.batch_norm(rows, mean, var, training=True, momentum=self.momentum, eps=self.eps)
        mu = rows.mean(0)
        sigma2 = rows.var(0, unbiased=False)
        return (x - mu) / torch.sqrt(sigma2 + self.eps)

    def compute(self, observations, actions, masks=None):
        """Same inputs and outputs as :meth:`_AttentionCriticNet.compute`."""
        if masks is None:
            masks = [None] * len(self.specs)
        batch_shape = observations[0].shape[:-2]
        obs_l, act_l, present_l, mask_l, id_l = [], [], [], [], []
        for spec, shared, obs, action, mask in zip(
            self.specs, self.shared, observations, actions, masks
        ):
            if spec.continuous:
                one_hot = action.to(obs.dtype)
            else:
                one_hot = action_one_hot(action, obs, "reference", spec.n_actions)
            obs2 = obs.reshape(-1, spec.n_agents, spec.obs_dim)
            act2 = one_hot.reshape(-1, spec.n_agents, spec.n_actions)
            m = obs2.shape[0]
            for k in range(spec.n_agents):
                obs_l.append(obs2[:, k])
                act_l.append(act2[:, k])
                if mask is None:
                    mask_l.append(None)
                    present_l.append(torch.ones(m, dtype=torch.bool))
                else:
                    mask_l.append(mask.reshape(m, spec.n_agents)[:, k].bool())
                    present_l.append(mask_l[-1])
                agent_id = None
                if shared:
                    agent_id = torch.zeros(m, spec.n_agents, dtype=obs.dtype)
                    agent_id[:, k] = 1.0
                id_l.append(agent_id)
        n_total = len(obs_l)

        def with_id(x, agent_id):
            return x if agent_id is None else torch.cat([x, agent_id], dim=-1)

        e, s = [], []
        for i, agent in enumerate(self.agents):
            sa = torch.cat([obs_l[i], act_l[i]], -1)
            sa = self._norm(sa, agent.sa_mean, agent.sa_var, mask_l[i])
            so = self._norm(obs_l[i], agent.s_mean, agent.s_var, mask_l[i])
            e.append(F.leaky_relu(agent.sa_encoder(with_id(sa, id_l[i])), self.slope))
            s.append(F.leaky_relu(agent.s_encoder(with_id(so, id_l[i])), self.slope))

        m = e[0].shape[0]
        keys = [[self.key_heads[h](e[j]) for j in range(n_total)] for h in range(self.n_heads)]
        vals = [
            [F.leaky_relu(self.value_heads[h](e[j]), self.slope) for j in range(n_total)]
            for h in range(self.n_heads)
        ]
        q_rows, attn_rows, reg_rows = [], [], []
        for i, agent in enumerate(self.agents):
            others = [j for j in range(n_total) if j != i]
            head_out, head_w, reg = [], [], e[0].new_zeros(m)
            for h in range(self.n_heads):
                full = e[0].new_zeros(m, n_total)
                if not others:
                    head_out.append(e[0].new_zeros(m, self.head_dim))
                    head_w.append(full)
                    continue
                query = self.query_heads[h](s[i])
                k_o = torch.stack([keys[h][j] for j in others], dim=1)  # [M, N-1, dh]
                v_o = torch.stack([vals[h][j] for j in others], dim=1)
                ok = torch.stack([present_l[j] for j in others], dim=1)  # [M, N-1]
                logit = (k_o * query.unsqueeze(1)).sum(-1)
                w = self.normalizer(logit / math.sqrt(self.head_dim), dim=-1, mask=ok)
                head_out.append((w.unsqueeze(-1) * v_o).sum(1))
                okf = ok.to(logit.dtype)
                reg = reg + (logit.square() * okf).sum(-1) / okf.sum(-1).clamp_min(1.0)
                full[:, others] = w
                head_w.append(full)
            x = torch.cat(head_out, dim=-1)
            own = e[i] if agent.continuous else s[i]
            hid = F.leaky_relu(agent.q_hidden(torch.cat([own, x], -1)), self.slope)
            q_rows.append(agent.q_out(hid))
            attn_rows.append(torch.stack(head_w, dim=1))
            reg_rows.append(reg)

        values, attentions, regs = [], [], []
        i = 0
        lead = tuple(batch_shape)
        for spec in self.specs:
            n = spec.n_agents
            out = 1 if spec.continuous else spec.n_actions
            values.append(torch.stack(q_rows[i : i + n], 1).reshape(*lead, n, out))
            attentions.append(
                torch.stack(attn_rows[i : i + n], 1).reshape(*lead, n, self.n_heads, n_total)
            )
            regs.append(torch.stack(reg_rows[i : i + n], 1).reshape(*lead, n))
            i += n
        return values, attentions, regs

    forward = compute

"""One MAAC update: critic step, policy step, soft target update, and the optimizers they use.

:class:`MAACUpdater` is the single implementation of MAAC's update used by the trainer, the
benchmarks and the tests. Per update, as the reference code's ``update_critic``,
``update_policies`` and ``update_all_targets``:

1. critic: :meth:`~torchrl_sparse_attn.MAACLoss.qvalue_loss` → backward → the gradients of the
   parameters every agent's Q depends on (``loss.critic_shared_parameters()``) scaled by
   ``1/N`` → the critic's global gradient norm clipped at ``critic_grad_clip_per_agent · N`` →
   Adam with weight decay;
2. policies: :meth:`~torchrl_sparse_attn.MAACLoss.actor_loss` → backward → each agent's policy
   gradient clipped at ``policy_grad_clip`` separately (:func:`clip_grad_norm_per_agent` on
   parameters stacked over agents; a network shared by a group is one policy) → Adam;
3. targets: Polyak averaging with ``tau`` (TorchRL's ``SoftUpdate``).

With a learned temperature (continuous actions, ``MAACLoss(learn_alpha=True)``), the policy
step ends with one Adam step of ``log α`` on :meth:`~torchrl_sparse_attn.MAACLoss.alpha_loss`
(learning rate ``alpha_lr``), as SAC's temperature update.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_sparse_attn import (
    ...     AttentionCriticGroupSpec, MAACLoss, SparseAttentionCritic, make_maac_actor)
    >>> specs = {"agent": AttentionCriticGroupSpec(n_agents=3, obs_dim=4, n_actions=2)}
    >>> critic = SparseAttentionCritic(specs, hidden_dim=8, n_heads=2, return_attention=True)
    >>> loss = MAACLoss(make_maac_actor(specs, hidden_dim=8), critic)
    >>> updater = MAACUpdater(loss)
    >>> batch = TensorDict({
    ...     ("agent", "observation"): torch.randn(16, 3, 4),
    ...     ("agent", "action"): torch.randint(2, (16, 3)),
    ...     ("next", "agent", "observation"): torch.randn(16, 3, 4),
    ...     ("next", "agent", "reward"): torch.randn(16, 3, 1),
    ...     ("next", "agent", "terminated"): torch.zeros(16, 3, 1, dtype=torch.bool),
    ... }, batch_size=[16])
    >>> out = updater.update(batch)
    >>> sorted(k for k in out if k.startswith("loss_"))
    ['loss_actor', 'loss_qvalue']
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, fields
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.objectives import SoftUpdate

from .hardware import autocast, check_precision

__all__ = ["MAACOptimConfig", "MAACUpdater", "clip_grad_norm_per_agent"]


@dataclass
class MAACOptimConfig:
    """Optimizer settings of MAAC (Adam for both, critic weight decay, the clip norms).

    Args:
        policy_lr (float): Defaults to ``1e-3``.
        critic_lr (float): Defaults to ``1e-3``.
        critic_weight_decay (float): Defaults to ``1e-3``.
        critic_grad_clip_per_agent (float): the critic's clip is this times the agent count.
            Defaults to ``10.0``.
        policy_grad_clip (float): clip of each agent's policy gradient. Defaults to ``0.5``.
        scale_shared_grads (bool): scale the critic's shared gradients by ``1 / n_agents``.
            Defaults to ``True``.
        tau (float): Polyak factor of the targets, in ``(0, 1]``. Defaults to ``1e-3``.
        gamma_lr (float): Adam learning rate of a learned γ (``log γ`` per head; no weight
            decay, no clipping). Defaults to ``1e-3``.
        alpha_lr (float): Adam learning rate of a learned temperature ``log α``. Defaults to
            ``3e-4``.

    Examples:
        >>> MAACOptimConfig(tau=0.01).tau
        0.01
        >>> MAACOptimConfig(policy_lr=0)
        Traceback (most recent call last):
        ...
        ValueError: MAACOptimConfig.policy_lr=0 is invalid: expected a finite number > 0
    """

    policy_lr: float = 1e-3
    critic_lr: float = 1e-3
    critic_weight_decay: float = 1e-3
    critic_grad_clip_per_agent: float = 10.0
    policy_grad_clip: float = 0.5
    scale_shared_grads: bool = True
    tau: float = 1e-3
    gamma_lr: float = 1e-3
    alpha_lr: float = 3e-4

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "scale_shared_grads":
                if not isinstance(value, bool):
                    raise ValueError(
                        f"MAACOptimConfig.{f.name}={value!r} is invalid: expected a bool"
                    )
                continue
            ok = not isinstance(value, bool) and isinstance(value, (int, float))
            ok = ok and math.isfinite(value) if ok else False
            if f.name == "critic_weight_decay":
                ok, expected = ok and value >= 0, "a finite number >= 0"
            elif f.name == "tau":
                ok, expected = ok and 0 < value <= 1, "a number in (0, 1]"
            else:
                ok, expected = ok and value > 0, "a finite number > 0"
            if not ok:
                raise ValueError(
                    f"MAACOptimConfig.{f.name}={value!r} is invalid: expected {expected}"
                )


def clip_grad_norm_per_agent(
    params: Iterable[torch.Tensor], n_agents: int, max_norm: float
) -> torch.Tensor:
    """Clip the gradient norm of each agent separately when parameters are stacked over agents.

    Every tensor's leading dimension indexes agents (as in TorchRL's multi-agent nets with
    unshared parameters); agent ``k``'s norm is taken over the ``k``-th slice of all of them,
    which is what clipping ``n_agents`` separate policies would do.

    Returns:
        the ``[n_agents]`` norms before clipping.

    Examples:
        >>> w = torch.nn.Parameter(torch.zeros(2, 2))
        >>> w.grad = torch.tensor([[3.0, 4.0], [0.3, 0.4]])
        >>> clip_grad_norm_per_agent([w], 2, 1.0)
        tensor([5.0000, 0.5000])
        >>> w.grad.norm(dim=1)
        tensor([1.0000, 0.5000])
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(n_agents)
    for g in grads:
        if g.shape[:1] != (n_agents,):
            raise ValueError(
                f"a stacked parameter has leading shape {tuple(g.shape[:1])}, "
                f"expected ({n_agents},)"
            )
    sq = torch.stack([g.reshape(n_agents, -1).float().pow(2).sum(-1) for g in grads]).sum(0)
    norms = sq.sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(scale.to(g.dtype).view(-1, *([1] * (g.dim() - 1))))
    return norms


class MAACUpdater:
    """MAAC's update of a :class:`~torchrl_sparse_attn.MAACLoss`'s networks, with its optimizers.

    The optimizers are Adam (fused where the device has the kernel) over the loss's actor and
    critic modules' parameters, which are the loss's live parameters. The update puts both
    networks in train mode (batch statistics in the input normalization, as MAAC's update).

    Args:
        loss (MAACLoss): the loss whose ``actor_network`` and ``critic_network`` are updated.

    Keyword Args:
        optim (MAACOptimConfig, optional): Defaults to MAAC's settings.
        device (torch.device, optional): where batches are moved before the update. Defaults
            to the critic's parameters' device.
        precision (str): ``"fp32"``, or ``"bf16"``: the losses' forward passes under bf16
            autocast (:func:`torchrl_sparse_attn.hardware.autocast`), with float32 master
            weights, gradients, optimizer state, Q-values, logits, targets and losses. Refused
            where bf16 matmul is not native. Defaults to ``"fp32"``.
        cuda_graph (bool): on a CUDA device, capture the whole update (both steps, both
            optimizers, the target update) as one CUDA graph on the first call and replay it
            afterwards; the batch shape must then stay fixed (MAAC's is). The warm-up the
            capture needs runs on a copy of the state that is put back, so the updates are
            those of the uncaptured updater. Not yet run on a GPU by this project's tests (no
            GPU there); CPU devices refuse it. Defaults to ``False``.
        grad_sync (callable, optional): called with the parameters of each backward pass (the
            critic's, the policies', a learned temperature's) right after it, before the
            ``1/N`` scaling and the clips: data-parallel learners average their gradients
            there (:class:`torchrl_sparse_attn.data_parallel.GradientAverage`). Not with
            ``cuda_graph``. Defaults to ``None``.
    """

    def __init__(
        self,
        loss,
        *,
        optim: MAACOptimConfig | None = None,
        device: Any = None,
        precision: str = "fp32",
        cuda_graph: bool = False,
        grad_sync: Callable[[list[torch.Tensor]], None] | None = None,
    ) -> None:
        self.loss = loss
        self.optim_cfg = optim or MAACOptimConfig()
        if not isinstance(self.optim_cfg, MAACOptimConfig):
            raise TypeError(f"optim must be a MAACOptimConfig, got {type(self.optim_cfg).__name__}")
        self.actor = loss.actor_network
        self.critic = loss.critic_network
        # a learned γ has its own learning rate and stays out of weight decay and clipping
        gamma_ids = {id(p) for p in getattr(self.critic, "gamma_parameters", list)()}
        critic_params = [p for p in self.critic.parameters() if id(p) not in gamma_ids]
        gamma_params = [p for p in self.critic.parameters() if id(p) in gamma_ids]
        self.device = torch.device(device) if device is not None else critic_params[0].device
        check_precision(precision, self.device)
        self.precision = precision
        if cuda_graph and self.device.type != "cuda":
            raise ValueError(
                f"cuda_graph=True needs a CUDA device, got {self.device}: use cuda_graph=False"
            )
        if cuda_graph:
            _check_capturable(self.critic)
        if cuda_graph and grad_sync is not None:
            raise ValueError(
                "grad_sync with cuda_graph=True: a collective cannot run inside the captured "
                "update; use cuda_graph=False for data-parallel learners"
            )
        self.grad_sync = grad_sync
        self.cuda_graph = bool(cuda_graph)
        self._graph = None
        o = self.optim_cfg
        # fused Adam: one kernel for all tensors instead of a dozen small ops per parameter
        fused = {"fused": True} if self.device.type in ("cpu", "cuda") else {}
        if self.cuda_graph:
            fused["capturable"] = True  # step counters on the device: no host sync in a graph
        groups = [{"params": critic_params}]
        if gamma_params:
            groups.append({"params": gamma_params, "lr": o.gamma_lr, "weight_decay": 0.0})
        self.critic_optim = torch.optim.Adam(
            groups, lr=o.critic_lr, weight_decay=o.critic_weight_decay, **fused
        )
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=o.policy_lr, **fused)
        alpha_params = list(getattr(loss, "alpha_parameters", list)())
        self.alpha_optim = torch.optim.Adam(alpha_params, lr=o.alpha_lr) if alpha_params else None
        self.target_updater = SoftUpdate(loss, tau=o.tau)
        self.n_agents = int(loss.n_agents)
        self._shared_critic_params = list(loss.critic_shared_parameters())
        self.policy_clip_groups = self._policy_clip_groups()

    def _policy_clip_groups(self) -> list[tuple[list[torch.Tensor], int]]:
        """Parameters of each policy: per group, stacked over agents or shared by the group."""
        groups = getattr(self.actor, "policy_parameter_groups", None)
        if groups is None:  # another actor: clip it as one policy
            return [(list(self.actor.parameters()), 1)]
        return [(list(params), n) for params, n in groups()]

    @property
    def critic_max_norm(self) -> float:
        """The critic's clip: ``critic_grad_clip_per_agent · N``."""
        return self.optim_cfg.critic_grad_clip_per_agent * self.n_agents

    def critic_step(self, batch: TensorDictBase) -> tuple[torch.Tensor, Any, torch.Tensor]:
        """Critic loss, backward, ``1/N`` scaling, clip, Adam step.

        Returns:
            ``(loss, metadata, grad_norm)``, the norm taken before clipping.
        """
        self.critic_optim.zero_grad(set_to_none=True)
        with self._autocast():
            loss_q, meta_q = self.loss.qvalue_loss(batch)
        loss_q.backward()
        self._sync([p for group in self.critic_optim.param_groups for p in group["params"]])
        if self.optim_cfg.scale_shared_grads:
            for p in self._shared_critic_params:
                if p.grad is not None:
                    p.grad.mul_(1.0 / self.n_agents)
        norm = torch.nn.utils.clip_grad_norm_(
            self.critic_optim.param_groups[0]["params"], self.critic_max_norm
        )
        self.critic_optim.step()
        if len(self.critic_optim.param_groups) > 1:  # a learned γ: back inside its bounds
            self.critic.project_gamma_()
        return loss_q, meta_q, norm

    def policy_step(self, batch: TensorDictBase) -> tuple[torch.Tensor, Any]:
        """Policy loss, backward, each policy's gradient clipped separately, Adam step."""
        self.actor_optim.zero_grad(set_to_none=True)
        with self._autocast():
            loss_pi, meta_pi = self.loss.actor_loss(batch)
        loss_pi.backward()
        self._sync(self.actor_optim.param_groups[0]["params"])
        clip = self.optim_cfg.policy_grad_clip
        for params, n in self.policy_clip_groups:
            if n > 1:
                clip_grad_norm_per_agent(params, n, clip)
            else:
                torch.nn.utils.clip_grad_norm_(params, clip)
        self.actor_optim.step()
        if self.alpha_optim is not None:
            self.alpha_optim.zero_grad(set_to_none=True)
            loss_alpha = self.loss.alpha_loss(meta_pi)
            loss_alpha.backward()
            self._sync(self.alpha_optim.param_groups[0]["params"])
            self.alpha_optim.step()
            self.loss.sync_alpha_()
            meta_pi.set("loss_alpha", loss_alpha.detach())
            meta_pi.set("alpha", self.loss.alpha.detach().clone())
        return loss_pi, meta_pi

    def _sync(self, params: list[torch.Tensor]) -> None:
        if self.grad_sync is not None:
            self.grad_sync(params)

    def target_step(self) -> None:
        """Polyak averaging of the target networks."""
        self.target_updater.step()

    def _autocast(self):
        # autocast's weight cache must stay off inside a CUDA graph capture
        return autocast(self.precision, self.device, cache_enabled=not self.cuda_graph)

    def _step(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """Critic step, policy step, target update; the logged scalars as tensors."""
        loss_q, meta_q, critic_norm = self.critic_step(batch)
        loss_pi, meta_pi = self.policy_step(batch)
        self.target_step()
        out = {
            "loss_qvalue": loss_q.detach(),
            "loss_actor": loss_pi.detach(),
            "critic_grad_norm": critic_norm.detach(),
        }
        for meta in (meta_q, meta_pi):
            out.update(scalar_tensors(meta))
        return out

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One MAAC update: critic step, policy step, target update; returns the scalars logged."""
        self.actor.train()
        self.critic.train()
        batch = batch.to(self.device)
        out = self._graphed_step(batch) if self.cuda_graph else self._step(batch)
        return {k: float(v) for k, v in out.items()}

    def _graphed_step(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        if self._graph is None:
            self._capture(batch)
        else:
            self._static_batch.update_(batch)
        self._graph.replay()
        return self._static_out

    def _capture(self, batch: TensorDictBase) -> None:
        import copy

        self._static_batch = batch.clone()
        # The capture needs a few eager warm-up steps (allocations, optimizer state); they run
        # and are then undone: networks, targets, optimizers and the random stream restored.
        saved = copy.deepcopy((self.loss.state_dict(), self.state_dict()))
        rng = torch.cuda.get_rng_state(self.device)
        side = torch.cuda.Stream(self.device)
        side.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(side):
            for _ in range(3):
                self._step(self._static_batch)
        torch.cuda.current_stream(self.device).wait_stream(side)
        self.loss.load_state_dict(saved[0])
        self.load_state_dict(saved[1])
        torch.cuda.set_rng_state(rng, self.device)
        self._graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self._graph):
            self._static_out = self._step(self._static_batch)

    __call__ = update

    def state_dict(self) -> dict:
        """The optimizers' and target updater's states (the networks are the loss's)."""
        state = {
            "critic_optim": self.critic_optim.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "target_updater": self.target_updater.state_dict(),
        }
        if self.alpha_optim is not None:
            state["alpha_optim"] = self.alpha_optim.state_dict()
        return state

    def load_state_dict(self, state: Mapping) -> None:
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.target_updater.load_state_dict(state["target_updater"])
        if self.alpha_optim is not None:
            self.alpha_optim.load_state_dict(state["alpha_optim"])


def _check_capturable(critic) -> None:
    """A CUDA graph runs a fixed sequence of kernels: the normalizer must not sync the host."""
    from .normalizers import normalizer_spec

    net = getattr(critic, "module", None)
    name = getattr(getattr(net, "normalizer", None), "name", None)
    if hasattr(net, "attention_route") and net.attention_route("cuda", torch.float32) == "triton":
        return  # the Triton chain runs every normalizer without a host sync
    if name is not None and not normalizer_spec(name).capturable:
        raise ValueError(
            f"cuda_graph=True with the {name!r} normalizer: its exact threshold search takes "
            "a data-dependent number of steps (host syncs), which a CUDA graph cannot hold; "
            "use cuda_graph=False, attn.fused=triton (the Triton chain, no host sync), or a "
            "capturable normalizer (softmax)"
        )


def scalar_tensors(meta: Any) -> dict[str, torch.Tensor]:
    """The one-element entries of a loss's metadata (tensordict or mapping), as 0-d tensors.

    Nested tensordict keys are joined with ``/``. Read on the device, without a host sync.
    """
    if meta is None:
        return {}
    if isinstance(meta, TensorDictBase):
        items = meta.items(True, True)
        items = [("/".join(k) if isinstance(k, tuple) else k, v) for k, v in items]
    elif isinstance(meta, Mapping):
        items = list(meta.items())
    else:
        return {}
    out = {}
    for k, v in items:
        if isinstance(v, torch.Tensor) and v.numel() == 1:
            out[str(k)] = v.detach().reshape(())
        elif isinstance(v, (int, float)):
            out[str(k)] = torch.tensor(float(v))
    return out

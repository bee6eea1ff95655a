# Copyright (c) torchrl-sparse-attn contributors.
#
# This source code is licensed under the MIT license.
"""MAAC's multi-agent soft actor-critic loss (and SparseMAAC's: the same loss) for TorchRL."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential, dispatch
from tensordict.utils import NestedKey, unravel_key
from torch import Tensor
from torch.nn import functional as F
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, _cache_values, dispatch_value_estimator

__all__ = ["MAACLoss"]

_GROUP = "{group}"


def _format_key(template: NestedKey, group: str) -> NestedKey:
    """Fills the ``"{group}"`` placeholder of a key template with a group name."""
    template = unravel_key(template)
    if isinstance(template, str):
        return template.replace(_GROUP, group)
    return unravel_key(tuple(part.replace(_GROUP, group) for part in template))


def _prefix(key: NestedKey, prefix: str = "next") -> NestedKey:
    key = unravel_key(key)
    return unravel_key((prefix, key) if isinstance(key, str) else (prefix, *key))


def _per_agent(x: Tensor, batch_shape: torch.Size, n: int, what: str, group: str) -> Tensor:
    """Brings a per-agent entry (reward, terminated) to ``[*B, n]``.

    Accepted layouts: ``[*B, n, 1]`` and ``[*B, n]`` (per agent), ``[*B, 1]`` and ``[*B]``
    (one value shared by the group's agents, e.g. a root-level key).
    """
    lead = tuple(batch_shape)
    shape = tuple(x.shape)
    if shape == (*lead, n, 1):
        return x.squeeze(-1)
    if shape == (*lead, n):
        return x
    if shape in ((*lead, 1), lead):
        return x.reshape(*lead, 1).expand(*lead, n)
    raise ValueError(
        f"Group {group!r}: expected {what} of shape [*B, {n}, 1], [*B, {n}], [*B, 1] or [*B] "
        f"with B = {lead}, got {shape}"
    )


def _chosen(values: Tensor, action: Tensor, group: str) -> Tensor:
    """``Q(a)`` from Q-values ``[*B, n, A]`` and actions (indices ``[*B, n]`` or one-hot); a
    continuous group's ``Q_i(o, a)`` ``[*B, n, 1]`` as it is."""
    if (
        action.is_floating_point()
        and values.shape[-1] == 1
        and action.shape[:-1] == values.shape[:-1]
    ):
        return values.squeeze(-1)
    if action.shape == values.shape:
        return (values * action.to(values.dtype)).sum(-1)
    if action.shape == values.shape[:-1] + (1,):
        action = action.squeeze(-1)
    if action.shape == values.shape[:-1]:
        if action.is_floating_point():
            raise ValueError(
                f"Group {group!r}: categorical actions must be integers, got {action.dtype}"
            )
        return values.gather(-1, action.long().unsqueeze(-1)).squeeze(-1)
    raise ValueError(
        f"Group {group!r}: actions of shape {tuple(action.shape)} match neither indices "
        f"{tuple(values.shape[:-1])} nor one-hot {tuple(values.shape)}"
    )


def _squashed_sample(
    loc: Tensor, scale: Tensor, low: Tensor, high: Tensor
) -> tuple[Tensor, Tensor]:
    """Reparameterized ``a = low + (high - low)(tanh(u) + 1)/2``, ``u ~ N(loc, scale)``.

    Returns ``(a, log π(a))``, the log-density summed over the action's dimensions (change of
    variables through tanh and the affine map; ``log(1 - tanh²u)`` in its stable form).
    """
    eps = torch.randn_like(loc)
    u = loc + scale * eps
    log_normal = -0.5 * eps.square() - scale.log() - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u)) + ((high - low) / 2).log()
    action = low + (high - low) * (torch.tanh(u) + 1.0) / 2
    return action, (log_normal - log_det).sum(-1)


def _agent_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    """Per-agent mean over the batch: ``[*B, n] -> [n]``, over present agents only."""
    flat = x.reshape(-1, x.shape[-1])
    if mask is None:
        return flat.mean(0)
    m = mask.reshape(flat.shape).to(flat.dtype)
    # Select rather than multiply: an absent agent's entries may be non-finite.
    flat = torch.where(m > 0, flat, torch.zeros_like(flat))
    return flat.sum(0) / m.sum(0).clamp_min(1.0)


def _f32(x: Tensor) -> Tensor:
    """``x`` in float32 at least: under bf16 autocast the networks' outputs are bf16, while
    targets, log-probabilities and losses are taken in float32 (float64 stays float64)."""
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


def _xlogx(p: Tensor, logp: Tensor) -> Tensor:
    # 0 · log 0 = 0, also where a masked action has logp = -inf.
    return torch.where(p > 0, p * logp, torch.zeros_like(p))


@dataclass
class _GroupTerms:
    """One group's part of the policy objective (see ``MAACLoss._policy_objective``)."""

    loss: Tensor
    reg: Tensor
    entropy: Tensor
    meta: dict[str, Tensor]


def _logits_modules(module: TensorDictModuleBase, keys: set) -> list[TensorDictModuleBase]:
    """The leaf modules of a (nested) sequence that write any of ``keys``, in order."""
    if isinstance(module, TensorDictSequential):
        return [m for sub in module.module for m in _logits_modules(sub, keys)]
    if keys & {unravel_key(k) for k in module.out_keys}:
        return [module]
    return []


def _holds(module: torch.nn.Module, params: TensorDictBase) -> bool:
    """Whether every tensor of ``params`` is (the storage of) one of ``module``'s own."""
    own = {
        (t.data_ptr(), t.shape, t.device)
        for t in itertools.chain(module.parameters(), module.buffers())
    }
    return all((t.data_ptr(), t.shape, t.device) in own for t in params.values(True, True))


class MAACLoss(LossModule):
    r"""The loss of MAAC (and SparseMAAC) over every agent group of an attention critic.

    Multi-agent soft actor-critic with a centralized attention critic, as in *Actor-Attention-
    Critic for Multi-Agent Reinforcement Learning* (Iqbal & Sha, ICML 2019,
    https://arxiv.org/abs/1810.02912) and its reference code. SparseMAAC uses the same loss
    with a γ-sparsemax critic. For every agent ``i`` of every group of the critic:

    - **critic**: :math:`L_Q = \sum_i \mathrm{MSE}(Q_i(o, a), y_i) + c_{att} \sum_i
      \mathbb{E}_B[\mathrm{reg}_i]` with the target

      .. math:: y_i = r_i + \gamma (1 - \mathrm{term}_i)\, \bar Q_i(o', a')
                - \alpha \log \bar\pi_i(a'_i | o'_i),\qquad a'_j \sim \bar\pi_j(o'_j),

      where bars are the target networks. The entropy term sits outside the discount and is
      not masked by termination, as in the reference code; truncation bootstraps and only
      termination stops it. ``reg_i`` is the critic's per-agent attention-logit regularizer.
    - **policies**: with fresh joint actions :math:`a_j \sim \pi_j(o_j)` and one critic call
      there, the counterfactual baseline :math:`b_i = \sum_a \pi_i(a | o_i) Q_i(o, a, a_{-i})`,
      the advantage :math:`A_i = Q_i(o, a) - b_i` and

      .. math:: L_\pi = \sum_i \mathbb{E}_B\left[\log\pi_i(a_i|o_i)\,
                \mathrm{sg}\big(\alpha\log\pi_i(a_i|o_i) - A_i\big)\right]
                + c_{\pi} \sum_i \mathbb{E}_{B, A}[\ell_i^2]

      with :math:`\ell_i` the logits. The critic row of agent ``i`` holds
      :math:`Q_i(o, \cdot, a_{-i})` for every own action (its own action does not enter it), so
      the one call gives both :math:`Q_i(o, a)` and the baseline.

    **Continuous actions** (a critic in action-input mode, tanh-Gaussian policies from
    :class:`~torchrl_sparse_attn.actor.MAACActor`): the soft actor-critic of MAAC's losses with
    reparameterized policy gradients. The target's next actions :math:`a'_j = f_j(u'_j)`,
    :math:`u'_j \sim N(\mu_j, \sigma_j)` squashed into each group's bounds, are sampled from
    the (target) policies and scored by their log-density :math:`\log\bar\pi_j(a'_j|o'_j)`;
    the critic loss is the same MSE to ``y_i`` of :math:`Q_i(o, a)`. The policy loss samples
    every agent's action from the current policies, :math:`a_j = f_j(\mu_j + \sigma_j
    \epsilon_j)`, and is

    .. math:: L_\pi = \sum_i \mathbb{E}_B\left[\alpha\log\pi_i(a_i|o_i) - Q_i(o, a)\right]
              + c_{\pi} \sum_i \mathbb{E}_{B}[\lVert\mu_i\rVert^2 / \dim]

    with the critic's parameters detached and, inside its
    :meth:`~torchrl_sparse_attn.critic.SparseAttentionCritic.own_action_gradients`, each
    :math:`a_i` reaching :math:`Q_i` only (not the other agents' keys and values): agent
    ``i``'s policy is moved by its own Q. With ``learn_alpha=True`` the temperature is
    :math:`\exp(\log\alpha)`, tuned by :meth:`alpha_loss`,
    :math:`-\log\alpha\,\mathbb{E}[\log\pi_i(a_i|o_i) + \bar H_i]` averaged over agents,
    toward a target entropy :math:`\bar H_i` (``target_entropy``, SAC's ``-dims`` by default).

    Means run over the batch (over present agents when the critic has masks); sums run over
    the agents of all groups. The critic loss never reaches the policies (the next actions
    are sampled without gradient) and the policy loss never reaches the critic (it runs under
    ``no_grad`` with detached parameters, as :class:`~torchrl.objectives.DiscreteSACLoss`
    detaches its Q-network in the actor loss).

    Actions are sampled by the loss from the actor's logits (``torch.multinomial`` on
    ``softmax(logits)``, the global torch RNG), which keeps the loss independent of the
    actor's distribution class and of the exploration mode that TorchRL's losses force
    (``DETERMINISTIC``) while they run. The logits are read as those of a categorical
    distribution over the group's actions; masked actions may carry ``-inf``.

    The discount is the value estimator's: TD(0) with ``gamma=0.99`` unless
    :meth:`make_value_estimator` is called, e.g. ``loss.make_value_estimator(gamma=0.95)``.
    For each group the estimator gets a small tensordict with its canonical keys
    (``("next", "reward")``, ``("next", "terminated")``, ``("next", "state_value")`` =
    :math:`\bar Q_i(o', a')`); the entropy term is subtracted after.

    Train/eval mode is the networks' own: MAAC runs the update with every network (targets
    included) in train mode, i.e. with batch statistics in the input batch norms.

    Args:
        actor_network (TensorDictModuleBase): one module for all groups that reads the
            observations and writes, per group, the logits under the ``logits`` key template
            (e.g. :func:`~torchrl_sparse_attn.actor.make_maac_actor`).
        critic_network (SparseAttentionCritic): the attention critic; its ``group_names`` are
            the groups of the loss, and its group specs give the observation, action, mask,
            Q-value, attention and attention-regularizer keys.

    Keyword Args:
        alpha (float): entropy temperature, ``1 / reward_scale`` in MAAC. Defaults to ``0.01``.
        attention_reg (float): coefficient of the attention-logit regularizer in the critic
            loss. Needs a critic built with ``return_attention=True`` unless ``0``.
            Defaults to ``1e-3``.
        policy_logit_reg (float): coefficient of the mean squared logits in the policy loss.
            Defaults to ``1e-3``.
        delay_actor (bool): keep target policy parameters (MAAC does). Defaults to ``True``.
        delay_critic (bool): keep target critic parameters (MAAC does). Defaults to ``True``.
        learn_alpha (bool): tune the temperature toward ``target_entropy`` (continuous
            actions only; :meth:`alpha_loss`, stepped by
            :class:`~torchrl_sparse_attn.updater.MAACUpdater`), starting at ``alpha``.
            Defaults to ``False``.
        target_entropy (float, optional): the target entropy per agent of a learned
            temperature; ``None`` is ``-dims`` of each agent's action. Defaults to ``None``.
        diagnostic_samples (int, optional): the attention entropy and support are estimated on
            the first ``diagnostic_samples`` samples of the batch (a replay batch is uniform,
            so this is an unbiased estimate that costs a fraction of the full one); ``None``
            uses the whole batch. Defaults to ``256``.

    Returns (:meth:`forward`):
        A TensorDict with ``batch_size=[]`` of ``loss_qvalue`` and ``loss_actor`` and the
        diagnostics ``alpha``, ``entropy`` (policy entropy averaged over all agents),
        ``attention_entropy`` and ``attention_support`` (entropy and number of non-zero
        weights of each attention row, averaged over agents, heads and the first
        ``diagnostic_samples`` samples), ``td_error``
        (mean :math:`|Q - y|`), ``attention_reg`` and ``policy_logit_reg`` (the regularizer
        terms included in the losses), and the same per group under ``(group, name)``.
        :meth:`forward` also writes each group's per-sample ``|Q - y|`` ``[*B, n]`` into the
        input under the ``priority`` key template.

    .. note::
        :meth:`qvalue_loss` and :meth:`actor_loss` are public and return ``(loss, metadata)``
        like TorchRL's losses, the metadata being a TensorDict (``batch_size=[]``) holding
        the scalar diagnostics and, per group, the per-sample ``td_error`` (critic) or
        ``log_prob`` (policies). A trainer steps the critic on :meth:`qvalue_loss` before it
        computes :meth:`actor_loss`, as MAAC does. MAAC scales the gradients of the critic's
        shared parameters (:meth:`critic_shared_parameters`) by ``1 / n_agents`` before
        clipping; the loss leaves the optimization to the trainer.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_sparse_attn.actor import MAACActorGroupSpec, make_maac_actor
        >>> from torchrl_sparse_attn.critic import AttentionCriticGroupSpec, SparseAttentionCritic
        >>> sizes = {"rover": (2, 6, 5), "tower": (2, 4, 5)}  # n_agents, obs_dim, n_actions
        >>> critic = SparseAttentionCritic(
        ...     {g: AttentionCriticGroupSpec(*s) for g, s in sizes.items()},
        ...     normalizer="sparsemax", gamma=0.1, hidden_dim=16, n_heads=2, return_attention=True)
        >>> actor = make_maac_actor({g: MAACActorGroupSpec(*s) for g, s in sizes.items()},
        ...                         hidden_dim=16)
        >>> loss = MAACLoss(actor, critic, alpha=0.01)
        >>> loss.make_value_estimator(gamma=0.99)
        MAACLoss(groups=['rover', 'tower'], alpha=0.01, attention_reg=0.001, policy_logit_reg=0.001)
        >>> updater = SoftUpdate(loss, tau=0.001)
        >>> B = 32
        >>> data = {}
        >>> for g, (n, d, a) in sizes.items():
        ...     data[g, "observation"] = torch.randn(B, n, d)
        ...     data[g, "action"] = torch.randint(a, (B, n))
        ...     data["next", g, "observation"] = torch.randn(B, n, d)
        ...     data["next", g, "reward"] = torch.randn(B, n, 1)
        ...     data["next", g, "terminated"] = torch.zeros(B, n, 1, dtype=torch.bool)
        >>> out = loss(TensorDict(data, batch_size=[B]))
        >>> (out["loss_qvalue"] + out["loss_actor"]).backward()
        >>> updater.step()
        >>> sorted(k for k in out.keys() if isinstance(k, str) and k.startswith("loss_"))
        ['loss_actor', 'loss_qvalue']
        >>> out["rover", "attention_support"] <= 3  # at most the 3 other agents
        tensor(True)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys, as templates in which ``"{group}"`` is the group name.

        A template without the placeholder names the same entry for every group (e.g. a
        root-level ``"reward"`` shared by all agents, of shape ``[*B, 1]``). The keys that the
        critic reads and writes (observations, actions, masks, Q-values, attention) are those
        of its group specs and are not repeated here.

        Attributes:
            reward (NestedKey): the reward, read under ``"next"``, ``[*B, n, 1]``.
                Defaults to ``("{group}", "reward")``.
            terminated (NestedKey): termination (not truncation), read under ``"next"``,
                ``[*B, n, 1]`` bool. Defaults to ``("{group}", "terminated")``.
            logits (NestedKey): the policy logits written by the actor, ``[*B, n, A]``.
                Defaults to ``("{group}", "logits")``.
            priority (NestedKey): where :meth:`MAACLoss.forward` writes ``|Q - y|``
                ``[*B, n]``. Defaults to ``("{group}", "td_error")``.
            loc (NestedKey): continuous actions: the tanh-Gaussian's mean written by the
                actor, ``[*B, n, dims]``. Defaults to ``("{group}", "loc")``.
            scale (NestedKey): continuous actions: its standard deviation. Defaults to
                ``("{group}", "scale")``.
        """

        reward: NestedKey = (_GROUP, "reward")
        terminated: NestedKey = (_GROUP, "terminated")
        logits: NestedKey = (_GROUP, "logits")
        priority: NestedKey = (_GROUP, "td_error")
        loc: NestedKey = (_GROUP, "loc")
        scale: NestedKey = (_GROUP, "scale")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)
    _schedulable_buffers = frozenset({"alpha", "attention_reg", "policy_logit_reg"})

    actor_network: TensorDictModule
    critic_network: TensorDictModule
    actor_network_params: TensorDictParams
    critic_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_critic_network_params: TensorDictParams

    # Canonical keys of the per-group tensordict handed to the value estimator.
    _EST_KEYS = {
        "value": "state_value",
        "value_target": "value_target",
        "reward": "reward",
        "done": "done",
        "terminated": "terminated",
    }

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        critic_network: TensorDictModule,
        *,
        alpha: float = 0.01,
        attention_reg: float = 1e-3,
        policy_logit_reg: float = 1e-3,
        delay_actor: bool = True,
        delay_critic: bool = True,
        learn_alpha: bool = False,
        target_entropy: float | None = None,
        diagnostic_samples: int | None = 256,
    ) -> None:
        for name, value in (
            ("alpha", alpha),
            ("attention_reg", attention_reg),
            ("policy_logit_reg", policy_logit_reg),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if diagnostic_samples is not None and (
            isinstance(diagnostic_samples, bool)
            or not isinstance(diagnostic_samples, int)
            or diagnostic_samples < 1
        ):
            raise ValueError(
                f"diagnostic_samples must be a positive int or None, got {diagnostic_samples!r}"
            )
        if not isinstance(actor_network, TensorDictModuleBase):
            raise ValueError(
                f"actor_network must be a TensorDictModuleBase, got {type(actor_network).__name__}"
            )
        specs = getattr(critic_network, "group_specs", None)
        if (
            not isinstance(critic_network, TensorDictModuleBase)
            or not specs
            or not callable(getattr(critic_network, "shared_parameters", None))
        ):
            raise ValueError(
                "critic_network must be a SparseAttentionCritic (a TensorDictModule with "
                f"`group_specs`), got {type(critic_network).__name__}"
            )
        if attention_reg > 0 and not getattr(critic_network, "return_attention", False):
            raise ValueError(
                "attention_reg > 0 needs the critic's attention regularizer: build the critic "
                "with return_attention=True (or pass attention_reg=0)"
            )
        actor_groups = getattr(actor_network, "group_names", None)
        if actor_groups is not None:
            unknown = sorted(set(actor_groups) - set(specs))
            missing = sorted(set(specs) - set(actor_groups))
            if unknown or missing:
                raise ValueError(
                    f"The actor's groups {list(actor_groups)} differ from the critic's "
                    f"{list(specs)} (unknown group(s): {unknown}, missing: {missing})"
                )
        kinds = {bool(spec.continuous) for spec in specs.values()}
        if len(kinds) > 1:
            raise ValueError(
                "the critic's groups mix discrete and continuous actions: MAACLoss trains one "
                "kind at a time"
            )
        continuous = kinds == {True}
        if learn_alpha and not continuous:
            raise ValueError(
                "learn_alpha=True tunes the temperature of continuous policies; the critic's "
                "groups are discrete (use a fixed alpha)"
            )
        if target_entropy is not None and (
            isinstance(target_entropy, bool)
            or not isinstance(target_entropy, (int, float))
            or not math.isfinite(target_entropy)
        ):
            raise ValueError(f"target_entropy must be a finite number, got {target_entropy!r}")
        if learn_alpha and not alpha > 0:
            raise ValueError(f"learn_alpha=True starts from alpha > 0, got alpha={alpha}")
        bounds = {}
        if continuous:
            actor_specs = getattr(actor_network, "group_specs", None) or {}
            missing = [g for g in specs if g not in actor_specs]
            if missing:
                raise ValueError(
                    "continuous actions need the actor's group specs (a MAACActor) for the "
                    f"action bounds; missing for group(s) {missing}"
                )
            bounds = {g: actor_specs[g].bounds() for g in specs}
        self._in_keys = None
        super().__init__()
        self._group_specs = dict(specs)
        self._continuous = continuous
        self.delay_actor = delay_actor
        self.delay_critic = delay_critic
        self.convert_to_functional(actor_network, "actor_network", create_target_params=delay_actor)
        self.convert_to_functional(
            critic_network, "critic_network", create_target_params=delay_critic
        )
        device = next(iter(self.critic_network_params.values(True, True))).device
        self.register_buffer("alpha", torch.tensor(float(alpha), device=device))
        self.register_buffer("attention_reg", torch.tensor(float(attention_reg), device=device))
        self.register_buffer(
            "policy_logit_reg", torch.tensor(float(policy_logit_reg), device=device)
        )
        self._has_attention = bool(getattr(critic_network, "return_attention", False))
        self.diagnostic_samples = diagnostic_samples
        # continuous groups: each agent's action bounds, and the target entropy per agent
        self._bound_names = {}
        for i, (g, (low, high)) in enumerate(bounds.items()):
            self.register_buffer(f"_action_low_{i}", low.to(device))
            self.register_buffer(f"_action_high_{i}", high.to(device))
            self._bound_names[g] = (f"_action_low_{i}", f"_action_high_{i}")
        self._target_entropy = {
            g: float(-spec.n_actions if target_entropy is None else target_entropy)
            for g, spec in specs.items()
        }
        self.learn_alpha = bool(learn_alpha)
        if self.learn_alpha:
            self.log_alpha = torch.nn.Parameter(torch.tensor(math.log(alpha), device=device))
        self._set_in_keys()
        self._check_direct()

    # Groups and keys -----------------------------------------------------------------

    @property
    def group_names(self) -> list[str]:
        """The groups of the loss: the critic's, in its order."""
        return list(self._group_specs)

    @property
    def continuous(self) -> bool:
        """Whether the groups act continuously (tanh-Gaussian policies, Q_i(o, a))."""
        return self._continuous

    @property
    def target_entropy(self) -> dict[str, float]:
        """Per group, the target entropy of each agent's policy (a learned temperature's)."""
        return dict(self._target_entropy)

    def alpha_parameters(self) -> list[torch.nn.Parameter]:
        """The learned ``log α`` (empty unless ``learn_alpha=True``)."""
        return [self.log_alpha] if self.learn_alpha else []

    def alpha_loss(self, actor_metadata: TensorDictBase) -> Tensor:
        """The temperature's loss from :meth:`actor_loss`'s metadata (its per-sample
        ``log_prob``): ``-log α · mean_i E[log π_i + target_entropy_i]``.

        Raises:
            ValueError: the temperature is not learned.
        """
        if not self.learn_alpha:
            raise ValueError("alpha is fixed (learn_alpha=False): it has no loss")
        terms = []
        for g in self._group_specs:
            log_pi = actor_metadata.get((g, "log_prob")).detach()
            terms.append((log_pi + self._target_entropy[g]).reshape(-1, log_pi.shape[-1]))
        gap = torch.cat(terms, dim=-1).mean()
        return -self.log_alpha * gap

    @torch.no_grad()
    def sync_alpha_(self) -> None:
        """``alpha = exp(log α)`` after a step of the learned temperature."""
        if self.learn_alpha:
            self.alpha.copy_(self.log_alpha.detach().exp())

    @property
    def n_agents(self) -> int:
        """The total number of agents ``N`` over all groups (MAAC's ``1/N`` and ``10·N``)."""
        return sum(spec.n_agents for spec in self._group_specs.values())

    def critic_shared_parameters(self) -> list[torch.nn.Parameter]:
        """The critic parameters whose gradients MAAC scales by ``1 / n_agents``.

        Delegates to the critic's ``shared_parameters()``; they are the same tensors as the
        corresponding entries of :attr:`critic_network_params`, so scaling their ``.grad``
        after :meth:`qvalue_loss`'s backward is MAAC's ``scale_shared_grads``.
        """
        return list(self.critic_network.shared_parameters())

    def group_key(self, name: str, group: str) -> NestedKey:
        """The key ``name`` (a field of ``_AcceptedKeys``) resolved for ``group``."""
        if group not in self._group_specs:
            raise ValueError(f"Unknown group {group!r}; the groups are {self.group_names}")
        if name not in self._AcceptedKeys.__dataclass_fields__:
            raise ValueError(
                f"Unknown key name {name!r}; expected one of "
                f"{list(self._AcceptedKeys.__dataclass_fields__)}"
            )
        return _format_key(getattr(self.tensor_keys, name), group)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # The estimator works on canonical per-group keys (see make_value_estimator): the
        # templates are resolved here, not forwarded.
        self._set_in_keys()

    def _critic_inputs(self, with_actions: bool) -> list[NestedKey]:
        keys = []
        for spec in self._group_specs.values():
            keys.append(spec.obs_key)
            if with_actions:
                keys.append(spec.action_key)
            if spec.mask_key is not None:
                keys.append(spec.mask_key)
        return keys

    def _set_in_keys(self) -> None:
        actor_out = {unravel_key(k) for k in self.actor_network.out_keys}
        for g in self._group_specs:
            for name in self._param_names():
                key = self.group_key(name, g)
                if key not in actor_out:
                    raise ValueError(
                        f"The actor does not write the {name} of group {g!r} under {key!r} "
                        f"(it writes {sorted(map(str, actor_out))}); set the template with "
                        f"loss.set_keys({name}=...)"
                    )
        state_keys = [unravel_key(k) for k in self.actor_network.in_keys]
        state_keys += self._critic_inputs(with_actions=False)
        keys = list(state_keys)
        keys += [spec.action_key for spec in self._group_specs.values()]
        keys += [_prefix(k) for k in state_keys]
        for g in self._group_specs:
            keys += [_prefix(self.group_key("reward", g)), _prefix(self.group_key("terminated", g))]
        self._in_keys = list(dict.fromkeys(unravel_key(k) for k in keys))
        self._state_keys = list(dict.fromkeys(state_keys))
        outs = ["loss_qvalue", "loss_actor", "alpha", "entropy", "td_error", "policy_logit_reg"]
        per_group = ["entropy", "td_error"]
        if self._has_attention:
            outs += ["attention_entropy", "attention_support", "attention_reg"]
            per_group += ["attention_entropy", "attention_support"]
        if getattr(self, "learn_alpha", False):
            outs.append("loss_alpha")
        self.out_keys = outs + [(g, name) for g in self._group_specs for name in per_group]

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    def _param_names(self) -> tuple[str, ...]:
        """The policy outputs the loss reads: logits, or a tanh-Gaussian's loc and scale."""
        return ("loc", "scale") if getattr(self, "_continuous", False) else ("logits",)

    def _check_keys(self, tensordict: TensorDictBase, keys) -> None:
        present = set(tensordict.keys(True, True))
        missing = [k for k in keys if unravel_key(k) not in present]
        if missing:
            raise ValueError(
                f"MAACLoss: the input lacks {missing}. The groups are {self.group_names}; keys "
                "come from the critic's group specs and the loss's templates (set_keys)"
            )

    # Networks ------------------------------------------------------------------------

    @property
    @_cache_values
    def _cached_detached_critic_params(self):
        return self.critic_network_params.detach()

    def _check_direct(self) -> None:
        # convert_to_functional keeps the networks stateful, with the loss's live parameters
        # as their own tensors: swapping those in (to_module) is then a no-op that costs about
        # 0.7 ms of Python per call, so live calls skip it while this holds.
        self.__dict__["_direct"] = {
            "actor_network": _holds(self.actor_network, self.actor_network_params),
            "critic_network": _holds(self.critic_network, self.critic_network_params),
        }

    def _apply(self, *args, **kwargs):
        # Moving the loss moves its parameter tensordicts, not the networks' own buffers.
        out = super()._apply(*args, **kwargs)
        if "critic_network" in self.__dict__:
            self._check_direct()
        return out

    def _logits_network(self) -> TensorDictModuleBase:
        # Only the modules that produce the logits: the loss samples itself, so running the
        # actor's distribution (mode, log-prob) would be wasted work (about 1 ms per group).
        net = self.__dict__.get("_logits_net")
        keys = {self.group_key(n, g) for g in self._group_specs for n in self._param_names()}
        if net is None or net[0] != keys:
            mods = _logits_modules(self.actor_network, keys)
            written = {unravel_key(k) for m in mods for k in m.out_keys}
            sub = TensorDictSequential(*mods) if mods and keys <= written else self.actor_network
            # Kept out of the module tree: the submodules belong to actor_network already.
            net = self.__dict__["_logits_net"] = (keys, sub)
        return net[1]

    def _policies(
        self, state: TensorDictBase, params: TensorDictBase, live: bool
    ) -> dict[str, Tensor]:
        """Per group, the logits, or a continuous group's ``(loc, scale)``."""
        net = self._logits_network()
        if live and self._direct["actor_network"]:
            out = net(state)
        else:
            with params.to_module(self.actor_network, preserve_module_state=False):
                out = net(state)
        if self._continuous:
            return {
                g: (
                    _f32(out.get(self.group_key("loc", g))),
                    _f32(out.get(self.group_key("scale", g))),
                )
                for g in self._group_specs
            }
        return {g: _f32(out.get(self.group_key("logits", g))) for g in self._group_specs}

    def _bounds(self, group: str) -> tuple[Tensor, Tensor]:
        low, high = self._bound_names[group]
        return getattr(self, low), getattr(self, high)

    def _sample_group(self, group: str, params) -> tuple[Tensor, Tensor, Tensor | None]:
        """``(a, log π(a), log π(·))`` of one group (the last is None for continuous ones)."""
        if self._continuous:
            action, log_pi = _squashed_sample(*params, *self._bounds(group))
            return action, log_pi, None
        return self._sample(params)

    def _critic(self, state: TensorDictBase, params: TensorDictBase, live: bool) -> TensorDictBase:
        if live and self._direct["critic_network"]:
            # Detached live parameters are only used under no_grad, where the module's own
            # tensors give the same values and no graph.
            return self.critic_network(state)
        with params.to_module(self.critic_network, preserve_module_state=False):
            return self.critic_network(state)

    @staticmethod
    def _sample(logits: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Draws ``a ~ softmax(logits)``; returns ``(a, log π(a), log π(·))``."""
        log_probs = F.log_softmax(logits, dim=-1)
        probs = log_probs.detach().exp()
        action = torch.multinomial(probs.reshape(-1, probs.shape[-1]), 1)
        action = action.reshape(probs.shape[:-1])
        chosen = log_probs.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        return action, chosen, log_probs

    def _state(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.select(*self._state_keys)

    def _batch_shape(self, tensordict: TensorDictBase) -> torch.Size:
        # From the data rather than the tensordict's batch size, which may be narrower (e.g.
        # ``[]`` for a tensordict built from keyword arguments).
        spec = next(iter(self._group_specs.values()))
        return tensordict.get(spec.obs_key).shape[:-2]

    def _mask(self, tensordict: TensorDictBase, group: str) -> Tensor | None:
        key = self._group_specs[group].mask_key
        if key is None:
            return None
        mask = tensordict.get(key)
        n = self._group_specs[group].n_agents
        return _per_agent(mask, self._batch_shape(tensordict), n, "mask", group).bool()

    # Critic loss ---------------------------------------------------------------------

    def _compute_target(self, tensordict: TensorDictBase) -> dict[str, Tensor]:
        """``y_i`` per group, ``[*B, n]``, without gradient."""
        with torch.no_grad():
            batch_shape = self._batch_shape(tensordict)
            next_td = tensordict.get("next")
            state = self._state(next_td)
            logits = self._policies(
                state, self.target_actor_network_params, live=not self.delay_actor
            )
            log_pis = {}
            for g, spec in self._group_specs.items():
                action, log_pi, _ = self._sample_group(g, logits[g])
                state.set(spec.action_key, action)
                log_pis[g] = log_pi
            values = self._critic(
                state, self.target_critic_network_params, live=not self.delay_critic
            )
            targets = {}
            for g, spec in self._group_specs.items():
                n = spec.n_agents
                next_q = _f32(_chosen(values.get(spec.value_key), state.get(spec.action_key), g))
                reward = _per_agent(
                    next_td.get(self.group_key("reward", g)), batch_shape, n, "reward", g
                )
                terminated = _per_agent(
                    next_td.get(self.group_key("terminated", g)),
                    batch_shape,
                    n,
                    "terminated",
                    g,
                ).bool()
                est_in = TensorDict(
                    {
                        "next": {
                            "reward": reward.unsqueeze(-1).to(next_q.dtype),
                            "done": terminated.unsqueeze(-1),
                            "terminated": terminated.unsqueeze(-1),
                            "state_value": next_q.unsqueeze(-1),
                        }
                    },
                    batch_size=batch_shape,
                )
                bootstrapped = self.value_estimator.value_estimate(est_in).squeeze(-1)
                # The entropy bonus is outside the discount and the termination mask.
                targets[g] = bootstrapped - self.alpha * log_pis[g]
            return targets

    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, TensorDictBase]:
        """The critic loss ``Σ_i MSE(Q_i, y_i)`` plus the attention regularizer.

        Args:
            tensordict (TensorDictBase): a batch with observations, actions and ``"next"``
                observations, rewards and termination flags for every group.

        Returns:
            ``(loss, metadata)``: the scalar loss and a TensorDict with ``td_error`` (mean),
            ``attention_reg`` (the term added), ``attention_entropy``,
            ``attention_support`` and, per group, ``td_error`` ``[*B, n]`` (per sample,
            detached) and the group's means.
        """
        self._check_keys(tensordict, self.in_keys)
        targets = self._compute_target(tensordict)
        state = tensordict.select(*self._critic_inputs(with_actions=True))
        out = self._critic(state, self.critic_network_params, live=True)
        loss = 0.0
        reg_total = 0.0
        meta = TensorDict()
        td_err_sum, n_total = 0.0, 0
        att_ent_sum, att_sup_sum = 0.0, 0.0
        for g, spec in self._group_specs.items():
            mask = self._mask(tensordict, g)
            q = _f32(_chosen(out.get(spec.value_key), tensordict.get(spec.action_key), g))
            err = q - targets[g]
            loss = loss + _agent_mean(err.square(), mask).sum()
            abs_err = err.detach().abs()
            meta.set((g, "td_error"), abs_err)
            group_err = _agent_mean(abs_err, mask).mean()
            meta.set((g, "td_error_mean"), group_err)
            td_err_sum = td_err_sum + group_err * spec.n_agents
            n_total += spec.n_agents
            if self._has_attention:
                reg = _agent_mean(_f32(out.get(spec.attention_reg_key)), mask).sum()
                reg_total = reg_total + reg
                ent, sup = self._attention_stats(
                    out.get(spec.attention_key).detach(),
                    mask,
                    len(self._batch_shape(tensordict)),
                    self.diagnostic_samples,
                )
                meta.set((g, "attention_entropy"), ent)
                meta.set((g, "attention_support"), sup)
                att_ent_sum = att_ent_sum + ent * spec.n_agents
                att_sup_sum = att_sup_sum + sup * spec.n_agents
        reg_term = self.attention_reg * reg_total
        loss = loss + reg_term
        meta.set("td_error", td_err_sum / n_total)
        if self._has_attention:
            meta.set("attention_reg", torch.as_tensor(reg_term).detach())
            meta.set("attention_entropy", att_ent_sum / n_total)
            meta.set("attention_support", att_sup_sum / n_total)
        return loss, meta

    @staticmethod
    def _attention_stats(
        weights: Tensor, mask: Tensor | None, batch_dims: int, samples: int | None
    ) -> tuple[Tensor, Tensor]:
        """Mean entropy and mean support size of the attention rows ``[*B, n, H, N]``."""
        if samples is not None:
            # The log over B·N²·H weights costs as much as a small layer; a replay batch is a
            # uniform sample already, so its first rows estimate the same mean.
            weights = weights.reshape(-1, *weights.shape[batch_dims:])[:samples]
            if mask is not None:
                mask = mask.reshape(-1, mask.shape[-1])[:samples]
        entropy = torch.special.entr(weights).sum(-1).mean(-1)  # [*B, n]; entr(0) = 0
        support = torch.count_nonzero(weights, dim=-1).to(weights.dtype).mean(-1)
        return _agent_mean(entropy, mask).mean(), _agent_mean(support, mask).mean()

    # Policy loss ---------------------------------------------------------------------

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, TensorDictBase]:
        """The policy loss with fresh joint actions and the counterfactual baseline.

        Args:
            tensordict (TensorDictBase): a batch with the observations of every group
                (nothing under ``"next"`` is read).

        Returns:
            ``(loss, metadata)``: the scalar loss and a TensorDict with ``entropy`` (mean),
            ``policy_logit_reg`` (the term added) and, per group, ``entropy``, ``advantage``
            (mean) and ``log_prob`` ``[*B, n]`` of the sampled actions (detached).
        """
        self._check_keys(tensordict, self._state_keys)
        if self._continuous:
            return self._continuous_actor_loss(tensordict)
        state = self._state(tensordict)
        logits = self._policies(state, self.actor_network_params, live=True)
        sampled = {}
        for g, spec in self._group_specs.items():
            action, log_pi, log_probs = self._sample(logits[g])
            state.set(spec.action_key, action)
            sampled[g] = (action, log_pi, log_probs)
        with torch.no_grad():
            values = self._critic(state, self._cached_detached_critic_params, live=True)

        def group_terms(g, spec, mask):
            action, log_pi, log_probs = sampled[g]
            all_q = _f32(values.get(spec.value_key))
            probs = log_probs.detach().exp()
            q = all_q.gather(-1, action.unsqueeze(-1)).squeeze(-1)
            baseline = (probs * all_q).sum(-1)
            advantage = q - baseline
            score = (self.alpha * log_pi - advantage).detach()
            with torch.no_grad():
                entropy = -_xlogx(probs, log_probs.detach()).sum(-1)
                group_ent = _agent_mean(entropy, mask).mean()
            return _GroupTerms(
                loss=_agent_mean(log_pi * score, mask).sum(),
                reg=_agent_mean(logits[g].square().mean(-1), mask).sum(),
                entropy=group_ent,
                meta={
                    "advantage": _agent_mean(advantage, mask).mean(),
                    "log_prob": log_pi.detach(),
                },
            )

        return self._policy_objective(tensordict, group_terms)

    def _continuous_actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, TensorDictBase]:
        """Reparameterized policy loss: every agent's action from the current policies, each
        reaching its own ``Q_i`` only, through a critic whose parameters are detached."""
        state = self._state(tensordict)
        params = self._policies(state, self.actor_network_params, live=True)
        sampled = {}
        for g, spec in self._group_specs.items():
            action, log_pi, _ = self._sample_group(g, params[g])
            state.set(spec.action_key, action)
            sampled[g] = log_pi
        with self.critic_network.own_action_gradients():
            values = self._critic(state, self._cached_detached_critic_params, live=False)

        def group_terms(g, spec, mask):
            log_pi = sampled[g]
            q = _f32(values.get(spec.value_key)).squeeze(-1)
            with torch.no_grad():
                group_ent = _agent_mean(-log_pi.detach(), mask).mean()  # a one-sample estimate
            return _GroupTerms(
                loss=_agent_mean(self.alpha * log_pi - q, mask).sum(),
                reg=_agent_mean(params[g][0].square().mean(-1), mask).sum(),
                entropy=group_ent,
                meta={"q_value": _agent_mean(q.detach(), mask).mean(), "log_prob": log_pi.detach()},
            )

        return self._policy_objective(tensordict, group_terms)

    def _policy_objective(
        self, tensordict: TensorDictBase, group_terms
    ) -> tuple[Tensor, TensorDictBase]:
        """Sums each group's policy loss and regularizer, and the agent-weighted entropy.

        ``group_terms(g, spec, mask)`` gives one group's :class:`_GroupTerms`; the discrete and
        the continuous losses differ only there.
        """
        loss = 0.0
        reg_total = 0.0
        meta = TensorDict()
        ent_sum, n_total = 0.0, 0
        for g, spec in self._group_specs.items():
            terms = group_terms(g, spec, self._mask(tensordict, g))
            loss = loss + terms.loss
            reg_total = reg_total + terms.reg
            meta.set((g, "entropy"), terms.entropy)
            for name, value in terms.meta.items():
                meta.set((g, name), value)
            ent_sum = ent_sum + terms.entropy * spec.n_agents
            n_total += spec.n_agents
        reg_term = self.policy_logit_reg * reg_total
        loss = loss + reg_term
        meta.set("entropy", ent_sum / n_total)
        meta.set("policy_logit_reg", reg_term.detach())
        return loss, meta

    # Both ----------------------------------------------------------------------------

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Both losses and the diagnostics; see the class docstring."""
        loss_q, meta_q = self.qvalue_loss(tensordict)
        loss_pi, meta_pi = self.actor_loss(tensordict)
        out = TensorDict(
            {
                "loss_qvalue": loss_q,
                "loss_actor": loss_pi,
                "alpha": self.alpha.detach().clone(),
                "entropy": meta_pi["entropy"],
                "td_error": meta_q["td_error"],
                "policy_logit_reg": meta_pi["policy_logit_reg"],
            },
            batch_size=[],
        )
        for name in ("attention_entropy", "attention_support", "attention_reg"):
            if name in meta_q.keys():
                out.set(name, meta_q[name])
        if self.learn_alpha:
            out.set("loss_alpha", self.alpha_loss(meta_pi))
        for g in self._group_specs:
            tensordict.set(self.group_key("priority", g), meta_q[g, "td_error"])
            out.set((g, "entropy"), meta_pi[g, "entropy"])
            out.set((g, "td_error"), meta_q[g, "td_error_mean"])
            if self._has_attention:
                out.set((g, "attention_entropy"), meta_q[g, "attention_entropy"])
                out.set((g, "attention_support"), meta_q[g, "attention_support"])
        return out

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """Sets the discounting: TD(0) (the only one MAAC's one-step target needs).

        Keyword Args:
            gamma (float): the discount. Defaults to ``0.99``.
            **hyperparams: other TD(0) estimator arguments.

        Returns:
            ``self``.
        """
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            return self
        dispatch_value_estimator(
            self,
            value_type,
            supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys=dict(self._EST_KEYS),
            value_network=None,
            **hp,
        )
        return self

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(groups={self.group_names}, alpha={float(self.alpha):g}, "
            f"attention_reg={float(self.attention_reg):g}, "
            f"policy_logit_reg={float(self.policy_logit_reg):g}"
            + (", continuous=True" if self._continuous else "")
            + (", learn_alpha=True" if self.learn_alpha else "")
            + ")"
        )

"""Data-parallel MAAC learners on two CPU processes (gloo), and why TorchRL's own data-parallel
learners (``Trainer(learner_backend="ray")``) cannot run MAAC's trainer.

Two learners each updating on half of a batch with their gradients averaged
(``MAACUpdater(grad_sync=GradientAverage())``) take the one-process full-batch step when nothing
couples a batch's samples (``input_norm=False``); with MAAC's input BatchNorm each half is
normalized by its own statistics and the steps differ (strict xfail). The losses' sampled
actions are drawn greedily here so that every learner draws what the full batch draws.
"""

from __future__ import annotations

import os

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn.functional as F
from tensordict import TensorDict

from torchrl_sparse_attn import (
    AttentionCriticGroupSpec,
    MAACLoss,
    MAACUpdater,
    SparseAttentionCritic,
    make_maac_actor,
)
from torchrl_sparse_attn.data_parallel import GradientAverage

BATCH, UPDATES = 16, 3
SPECS = {
    "scout": AttentionCriticGroupSpec(n_agents=2, obs_dim=5, n_actions=3),
    "base": AttentionCriticGroupSpec(n_agents=1, obs_dim=4, n_actions=2),
}


def _greedy(logits):
    """MAACLoss._sample without the draw: the same action for a sample on every learner."""
    log_probs = F.log_softmax(logits, dim=-1)
    action = log_probs.argmax(-1)
    return action, log_probs.gather(-1, action.unsqueeze(-1)).squeeze(-1), log_probs


def _batches() -> list[TensorDict]:
    g = torch.Generator().manual_seed(1)
    out = []
    for _ in range(UPDATES):
        data = {}
        for name, s in SPECS.items():
            data[(name, "observation")] = torch.randn(BATCH, s.n_agents, s.obs_dim, generator=g)
            data[(name, "action")] = torch.randint(s.n_actions, (BATCH, s.n_agents), generator=g)
            data[("next", name, "observation")] = torch.randn(
                BATCH, s.n_agents, s.obs_dim, generator=g
            )
            data[("next", name, "reward")] = torch.randn(BATCH, s.n_agents, 1, generator=g)
            data[("next", name, "terminated")] = torch.zeros(BATCH, s.n_agents, 1, dtype=bool)
        out.append(TensorDict(data, batch_size=[BATCH]))
    return out


def _updated(input_norm: bool, rows: slice, grad_sync=None) -> dict[str, torch.Tensor]:
    """The networks after UPDATES updates on ``rows`` of each batch (the same start on every
    learner: one seed)."""
    torch.manual_seed(0)
    critic = SparseAttentionCritic(
        SPECS, hidden_dim=8, n_heads=2, input_norm=input_norm, return_attention=True
    )
    actor = make_maac_actor(SPECS, hidden_dim=8, input_norm=input_norm)
    loss = MAACLoss(actor, critic)
    loss._sample = _greedy
    updater = MAACUpdater(loss, grad_sync=grad_sync)
    for batch in _batches():
        updater.update(batch[rows])
    return {
        **{f"actor.{k}": v for k, v in actor.state_dict().items()},
        **{f"critic.{k}": v for k, v in critic.state_dict().items()},
    }


def _learner(rank: int, store_path: str, out: str, input_norm: bool) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", store=dist.FileStore(store_path, 2), rank=rank, world_size=2)
    try:
        half = slice(rank * BATCH // 2, (rank + 1) * BATCH // 2)
        torch.save(_updated(input_norm, half, GradientAverage()), os.path.join(out, f"{rank}.pt"))
    finally:
        dist.destroy_process_group()


def _two_learners(tmp_path, input_norm: bool) -> list[dict]:
    mp.start_processes(
        _learner,
        args=(str(tmp_path / "store"), str(tmp_path), input_norm),
        nprocs=2,
        start_method="fork",
    )
    return [torch.load(tmp_path / f"{rank}.pt", weights_only=True) for rank in (0, 1)]


def _max_gap(a: dict, b: dict) -> float:
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


def test_two_learners_averaged_step_is_the_full_batch_step(tmp_path):
    first, second = _two_learners(tmp_path, input_norm=False)
    full = _updated(False, slice(None))
    assert _max_gap(first, second) == 0.0  # the learners stay identical
    assert _max_gap(first, full) < 1e-5
    # and the test can tell: one learner alone on its half takes another step
    assert _max_gap(_updated(False, slice(0, BATCH // 2)), full) > 1e-3


@pytest.mark.xfail(
    strict=True,
    reason="MAAC's input BatchNorm (input_norm=true) normalizes each learner's half batch with "
    "its own statistics: the averaged step is not the full batch's (synchronized statistics "
    "would be needed)",
)
def test_two_learners_with_input_batchnorm_take_the_full_batch_step(tmp_path):
    first, _ = _two_learners(tmp_path, input_norm=True)
    assert _max_gap(first, _updated(True, slice(None))) < 1e-5


def test_gradient_averaging_and_a_captured_update_are_refused_together():
    critic = SparseAttentionCritic(SPECS, hidden_dim=8, n_heads=2, return_attention=True)
    loss = MAACLoss(make_maac_actor(SPECS, hidden_dim=8), critic)
    with pytest.raises(ValueError, match="cuda_graph=True needs a CUDA device|grad_sync"):
        MAACUpdater(loss, grad_sync=GradientAverage(), cuda_graph=True)
    w = torch.nn.Parameter(torch.ones(2))
    w.grad = torch.ones(2)
    with pytest.raises(RuntimeError, match="needs torch.distributed initialized"):
        GradientAverage()([w])


def test_torchrls_ray_learners_refuse_maacs_trainer_pieces():
    """TorchRL 0.15's ``learner_backend="ray"`` with MAAC's loss, stepper and replay buffer
    and the trainer's local collector: refused before anything starts (and, past that, it
    needs a Ray replay owner, refuses the ``process_optim_batch`` and ``post_optim`` hooks
    MAACTrainer uses, and calls no ``optim_steps`` of a subclass: trainers.py,
    ``_train_with_execution_backend``)."""
    from torchrl.collectors import Collector
    from torchrl.envs import SerialEnv
    from torchrl.trainers import Trainer

    from torchrl_sparse_attn import make_standardized_replay_buffer
    from torchrl_sparse_attn.testing import make_random_teams_env
    from torchrl_sparse_attn.training.hooks import MAACStepper

    probe = make_random_teams_env()
    critic = SparseAttentionCritic.from_env(probe, hidden_dim=8, n_heads=2, return_attention=True)
    actor = make_maac_actor(probe, hidden_dim=8)
    loss = MAACLoss(actor, critic)
    env = SerialEnv(2, lambda: make_random_teams_env(max_cycles=5))
    with pytest.raises(TypeError, match="requires a collector that exposes TorchRL Weight"):
        Trainer(
            collector=Collector(
                env,
                actor,
                frames_per_batch=2,
                total_frames=-1,
                auto_register_policy_transforms=False,
            ),
            total_frames=100,
            frame_skip=1,
            optim_steps_per_batch=4,
            loss_module=loss,
            optimization_stepper=MAACStepper(MAACUpdater(loss)),
            replay_buffer=make_standardized_replay_buffer(100, groups=critic.group_names),
            batch_size=8,
            learner_backend="ray",
            learner_backend_options={"world_size": 2},
            progress_bar=False,
        )

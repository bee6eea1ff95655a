"""Unit tests of the trainer's pieces: per-agent clipping, policy groups, schedule, update step."""

from __future__ import annotations

import pytest
import torch

from envs.torchrl import make_torchrl_env
from torchrl_sparse_attn import MAACLoss, SparseAttentionCritic, make_maac_actor
from torchrl_sparse_attn.trainer import (
    MAACOptimConfig,
    MAACSchedule,
    MAACTrainer,
    clip_grad_norm_per_agent,
)


def test_clip_per_agent_equals_clipping_separate_policies():
    torch.manual_seed(0)
    w = torch.nn.Parameter(torch.randn(3, 4, 5))
    b = torch.nn.Parameter(torch.randn(3, 1, 5))
    w.grad = torch.randn(3, 4, 5) * torch.tensor([0.01, 1.0, 10.0]).view(3, 1, 1)
    b.grad = torch.randn(3, 1, 5)
    expected = []
    for k in range(3):
        gw, gb = w.grad[k].clone(), b.grad[k].clone()
        pw, pb = torch.nn.Parameter(torch.zeros(4, 5)), torch.nn.Parameter(torch.zeros(1, 5))
        pw.grad, pb.grad = gw, gb
        norm = torch.nn.utils.clip_grad_norm_([pw, pb], 0.5)
        expected.append((pw.grad, pb.grad, norm))
    norms = clip_grad_norm_per_agent([w, b], 3, 0.5)
    for k, (gw, gb, norm) in enumerate(expected):
        assert torch.allclose(w.grad[k], gw, atol=1e-6) and torch.allclose(b.grad[k], gb, atol=1e-6)
        assert norms[k] == pytest.approx(float(norm), rel=1e-5)
    with pytest.raises(ValueError, match="leading shape"):
        clip_grad_norm_per_agent([w], 4, 0.5)


@pytest.mark.parametrize("share", [False, True])
def test_policy_parameter_groups_cover_the_actor(share):
    env = make_torchrl_env("treasure_collection", num_envs=2, backend="vectorized")
    actor = make_maac_actor(env, hidden_dim=8, share_params=share)
    groups = actor.policy_parameter_groups()
    ids = [id(p) for params, _ in groups for p in params]
    assert sorted(ids) == sorted(id(p) for p in actor.parameters())
    assert [n for _, n in groups] == ([1, 1] if share else [6, 2])


@pytest.mark.parametrize(
    "field,value", [("episodes", 0), ("num_envs", -1), ("batch_size", 0), ("steps_per_update", 1.5)]
)
def test_schedule_rejects_bad_values(field, value):
    kwargs = dict(episodes=10, episode_length=5, num_envs=2)
    kwargs[field] = value
    with pytest.raises(ValueError, match=field):
        MAACSchedule(**kwargs)


def _trainer(env, **kw):
    critic = SparseAttentionCritic.from_env(env, hidden_dim=16, return_attention=True)
    actor = make_maac_actor(env, hidden_dim=16)
    loss = MAACLoss(actor, critic)
    loss.make_value_estimator(gamma=0.99)
    sched = MAACSchedule(episodes=4, episode_length=25, num_envs=env.batch_size[0], batch_size=32)
    return MAACTrainer(env, actor, critic, loss, sched, buffer_size=1000, **kw), actor, critic


def test_update_scales_shared_grads_clips_and_moves_targets():
    torch.manual_seed(0)
    env = make_torchrl_env("rover_tower", num_envs=4, backend="vectorized", seed=0)
    trainer, actor, critic = _trainer(
        env, optim=MAACOptimConfig(policy_grad_clip=1e-3, critic_grad_clip_per_agent=1e-4)
    )
    data = env.rollout(25, break_when_any_done=False).reshape(-1)
    trainer.replay_buffer.extend(data.select(*trainer._stored_keys()))
    batch = trainer.replay_buffer.sample()
    before = {n: p.detach().clone() for n, p in critic.named_parameters()}
    before_actor = {n: p.detach().clone() for n, p in actor.named_parameters()}
    target_before = trainer.loss.target_critic_network_params.clone()
    out = trainer.update(batch)
    assert torch.isfinite(torch.tensor(out["loss_qvalue"])) and torch.isfinite(
        torch.tensor(out["loss_actor"])
    )
    # the clip (1e-4 * 8 agents) bounds the critic's gradient norm, so Adam's first step is
    # lr-sized: every parameter with a gradient moved, by at most lr (plus weight decay)
    moved = [n for n, p in critic.named_parameters() if not torch.equal(p.detach(), before[n])]
    assert moved
    for n, p in critic.named_parameters():
        assert (p.detach() - before[n]).abs().max() <= 1e-3 * 1.01 + 1e-6
    assert any(not torch.equal(p.detach(), before_actor[n]) for n, p in actor.named_parameters())
    after = trainer.loss.target_critic_network_params
    diffs = [
        (a - b).abs().max()
        for a, b in zip(after.values(True, True), target_before.values(True, True))
        if a.dtype.is_floating_point
    ]
    assert max(diffs) > 0, "the soft update did not move the targets"


def test_shared_critic_gradients_are_scaled_by_one_over_n():
    env = make_torchrl_env("rover_tower", num_envs=4, backend="vectorized", seed=0)
    grads = {}
    for flag in (True, False):
        torch.manual_seed(0)
        trainer, actor, critic = _trainer(
            env, optim=MAACOptimConfig(scale_shared_grads=flag, critic_grad_clip_per_agent=1e9)
        )
        env.set_seed(0)
        torch.manual_seed(1)
        data = env.rollout(25, break_when_any_done=False).reshape(-1)
        trainer.replay_buffer.extend(data.select(*trainer._stored_keys()))
        trainer.replay_buffer.set_rng(torch.Generator().manual_seed(3))
        captured = {}
        step = trainer.critic_optim.step

        def capture_then_step(captured=captured, step=step, critic=critic):
            captured.update(
                {n: p.grad.clone() for n, p in critic.named_parameters() if p.grad is not None}
            )
            return step()

        trainer.critic_optim.step = capture_then_step
        torch.manual_seed(2)
        trainer.update(trainer.replay_buffer.sample())
        grads[flag] = captured
    shared = set(critic.shared_parameter_names())
    assert shared and set(grads[True]) == set(grads[False])
    for name, g in grads[True].items():
        factor = 1.0 / 8 if name in shared else 1.0
        assert torch.allclose(g, grads[False][name] * factor, rtol=1e-4, atol=1e-7), name


def test_an_env_whose_episodes_do_not_match_the_schedule_is_refused():
    env = make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=0, max_cycles=10)
    trainer, _, _ = _trainer(env)  # the schedule says 25 steps per episode
    with pytest.raises(RuntimeError, match="episode_length=25"):
        trainer.train()


def test_checkpoints_hold_only_the_filled_part_of_the_buffer_and_restore_it(tmp_path):
    from torchrl_sparse_attn.checkpoint import load_checkpoint

    env = make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=0)
    trainer, _, _ = _trainer(env, out_dir=str(tmp_path))
    data = env.rollout(25, break_when_any_done=False).reshape(-1)
    trainer.replay_buffer.extend(data.select(*trainer._stored_keys()))
    trainer.save()
    saved = load_checkpoint(str(tmp_path / "checkpoint.pt"))["replay_buffer"]["_storage"]
    assert saved["_capacity"] == 1000
    assert saved["_storage"]["rover.observation"].shape[0] == 50
    fresh, _, _ = _trainer(
        make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=0)
    )
    fresh.resume(str(tmp_path))
    assert len(fresh.replay_buffer) == 50
    stored = fresh.replay_buffer.storage[:50]
    assert torch.equal(stored["rover", "observation"], data["rover", "observation"])
    # the restored storage has its full capacity again: it can keep filling up
    fresh.replay_buffer.extend(data.select(*trainer._stored_keys()))
    assert len(fresh.replay_buffer) == 100

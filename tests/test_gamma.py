"""γ over training: schedules, a learned γ per head (gradient, bounds, its own learning rate),
the config checks and the metrics."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_sparse_attn import MAACLoss, SparseAttentionCritic, make_maac_actor
from torchrl_sparse_attn.gamma import GammaSchedule, LearnedGamma
from torchrl_sparse_attn.testing import make_random_teams_env
from torchrl_sparse_attn.updater import MAACOptimConfig, MAACUpdater


def test_linear_and_exponential_schedules_hit_their_ends_and_stay_there():
    lin = GammaSchedule("linear", start=1.0, final=0.01, anneal_episodes=200)
    exp = GammaSchedule("exponential", start=1.0, final=0.01, anneal_episodes=200)
    assert lin(0) == 1.0 and lin(200) == 0.01 and lin(10_000) == 0.01
    assert lin(100) == pytest.approx(0.505)
    assert exp(0) == pytest.approx(1.0) and exp(200) == 0.01
    assert exp(100) == pytest.approx(0.1)  # geometric mean of the ends
    # monotone between the ends
    for s in (lin, exp):
        values = [s(e) for e in range(0, 201, 10)]
        assert all(a > b for a, b in zip(values, values[1:]))
    assert GammaSchedule("constant", start=0.3)(12345) == 0.3


@pytest.mark.parametrize(
    "kwargs,needle",
    [
        (dict(kind="cosine", start=1.0), "unknown"),
        (dict(kind="linear", start=1.0, anneal_episodes=10), "needs a final gamma"),
        (dict(kind="linear", start=1.0, final=0.1, anneal_episodes=0), "anneal_episodes > 0"),
        (dict(kind="linear", start=1.0, final=-0.1, anneal_episodes=5), "positive finite"),
        (dict(kind="constant", start=math.nan), "positive finite"),
    ],
)
def test_bad_schedules_are_refused(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        GammaSchedule(**kwargs)


def _learning_setup(gamma_lr=0.05, **critic_kw):
    env = make_random_teams_env()
    critic = SparseAttentionCritic.from_env(
        env, normalizer="sparsemax", hidden_dim=16, n_heads=2, return_attention=True, **critic_kw
    )
    actor = make_maac_actor(env, hidden_dim=16)
    loss = MAACLoss(actor, critic)
    loss.make_value_estimator(gamma=0.99)
    updater = MAACUpdater(loss, optim=MAACOptimConfig(gamma_lr=gamma_lr))
    torch.manual_seed(0)
    batch = env.rollout(16, policy=actor, break_when_any_done=False)
    return critic, updater, batch


def test_a_learned_gamma_gets_gradients_and_its_own_optimizer_group():
    critic, updater, batch = _learning_setup(learn_gamma=True, gamma=0.5)
    log_gamma = critic.gamma_parameters()[0]
    assert log_gamma.shape == (2,)
    groups = updater.critic_optim.param_groups
    assert len(groups) == 2 and groups[1]["params"] == [log_gamma]
    assert groups[1]["lr"] == 0.05 and groups[1]["weight_decay"] == 0.0
    assert all(p is not log_gamma for p in groups[0]["params"])
    before = critic.current_gamma()
    assert torch.allclose(before, torch.full((2,), 0.5))
    updater.update(batch.reshape(-1))
    assert log_gamma.grad is not None and bool(log_gamma.grad.abs().sum() > 0)
    assert not torch.equal(critic.current_gamma(), before)
    # the target critic keeps its own (Polyak-averaged) copy
    assert any("log_gamma" in k for k in updater.loss.target_critic_network_params.keys(True, True))


def test_a_learned_gamma_stays_inside_its_bounds():
    critic, updater, batch = _learning_setup(
        gamma_lr=5.0, learn_gamma=True, gamma=0.5, gamma_min=0.45, gamma_max=0.55
    )
    for _ in range(5):
        updater.update(batch.reshape(-1))
        g = critic.current_gamma()
        assert bool((g >= 0.45 * (1 - 1e-6)).all() and (g <= 0.55 * (1 + 1e-6)).all()), g
    assert bool(((g - 0.45).abs() < 1e-6).any() or ((g - 0.55).abs() < 1e-6).any())


def test_a_scheduled_gamma_is_the_one_the_critic_uses():
    env = make_random_teams_env()
    critic = SparseAttentionCritic.from_env(
        env, normalizer="sparsemax", gamma=1.0, hidden_dim=16, n_heads=2, return_attention=True
    ).eval()
    td = env.rollout(4, break_when_any_done=False)
    reference = SparseAttentionCritic.from_env(
        env, normalizer="sparsemax", gamma=0.05, hidden_dim=16, n_heads=2, return_attention=True
    ).eval()
    reference.load_state_dict(critic.state_dict())
    critic.set_gamma(0.05)
    assert torch.equal(critic.current_gamma(), torch.full((2,), 0.05))
    a, b = critic(td.clone()), reference(td.clone())
    for g in critic.group_names:
        assert torch.equal(a[g, "attention"], b[g, "attention"])
    with pytest.raises(ValueError, match="positive"):
        critic.set_gamma(0.0)
    softmax = SparseAttentionCritic.from_env(env, normalizer="softmax", hidden_dim=16)
    with pytest.raises(ValueError, match="takes no gamma"):
        softmax.set_gamma(0.1)
    with pytest.raises(ValueError, match="learn_gamma=True needs a normalizer with a gamma"):
        SparseAttentionCritic.from_env(env, normalizer="softmax", hidden_dim=16, learn_gamma=True)


def test_learned_gamma_refuses_bad_bounds():
    with pytest.raises(ValueError, match="outside"):
        LearnedGamma(2, init=2.0, gamma_min=0.1, gamma_max=1.0)
    with pytest.raises(ValueError, match="below"):
        LearnedGamma(2, init=0.5, gamma_min=1.0, gamma_max=0.1)


def _compose(overrides):
    import os

    from hydra import compose, initialize_config_dir

    from torchrl_sparse_attn.training.config import register_configs

    register_configs()
    conf = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
    with initialize_config_dir(conf, version_base="1.3"):
        return compose("config", overrides=overrides)


@pytest.mark.parametrize(
    "overrides,needle",
    [
        (["attn.gamma_schedule=cosine"], "attn.gamma_schedule='cosine' is unknown"),
        (
            ["attn.gamma_schedule=linear", "attn.gamma_final=0.1", "attn.gamma_anneal_episodes=9"],
            "needs a normalizer with a gamma",
        ),
        (
            ["attn=sparsemax", "attn.gamma_schedule=linear", "attn.gamma_anneal_episodes=9"],
            "needs attn.gamma_final",
        ),
        (
            ["attn=sparsemax", "attn.gamma_schedule=exponential", "attn.gamma_final=0.1"],
            "attn.gamma_anneal_episodes=0 is invalid",
        ),
        (
            [
                "attn=sparsemax",
                "attn.gamma_schedule=linear",
                "attn.gamma_final=0.1",
                "attn.gamma_anneal_episodes=9",
                "attn.learn_gamma=true",
            ],
            "either scheduled or learned",
        ),
        (["attn.learn_gamma=true"], "attn.learn_gamma=true needs a normalizer with a gamma"),
        (["attn=sparsemax", "attn.learn_gamma=true", "attn.gamma=20"], "is outside"),
        (["attn=sparsemax", "attn.learn_gamma=true", "attn.gamma_lr=0"], "attn.gamma_lr=0"),
    ],
)
def test_gamma_config_errors_name_the_key(overrides, needle):
    from torchrl_sparse_attn.training.config import ConfigError, validate_config

    cfg = _compose(["experiment=smoke", *overrides])
    with pytest.raises(ConfigError, match=needle):
        validate_config(cfg)

"""envs.workers: worlds stepped in worker processes give the serial env's transitions, and
their random streams are read and set across the processes (checkpoints)."""

from __future__ import annotations

import pytest
import torch

from envs.external import make_pettingzoo_env
from envs.torchrl import env_rng_state, make_torchrl_env, set_env_rng_state
from envs.workers import WorldBatch, batched_worlds, check_workers, workers_of

SPREAD = "mpe2.simple_spread_v3:parallel_env"


def _spread(workers, seed=3, num_envs=4):
    return make_pettingzoo_env(
        SPREAD,
        kwargs={"N": 3},
        num_envs=num_envs,
        seed=seed,
        episode_length=5,
        workers=workers,
        mp_start_method="fork" if workers > 1 else None,
    )


def _rollout(env, steps, seed=0):
    torch.manual_seed(seed)  # the random actions: drawn in this process, as a policy's are
    try:
        return env.rollout(steps, break_when_any_done=False)
    finally:
        env.close()


@pytest.mark.parametrize("workers", [2, 4])
def test_worker_processes_give_the_serial_transitions(workers):
    # 12 steps: two resets of every world (episodes of 5 steps), each reseeded
    serial, parallel = _rollout(_spread(1), 12), _rollout(_spread(workers), 12)
    assert parallel.batch_size == serial.batch_size == torch.Size([4, 12])
    for key in serial.keys(True, True):
        assert torch.equal(serial[key], parallel[key]), key
    assert serial["next", "done"][:, 4].all() and not serial["next", "done"][:, 3].any()


def test_the_scenarios_pettingzoo_backend_in_workers_matches_vectorized():
    g = torch.Generator().manual_seed(1)
    actions = {role: torch.randint(0, 5, (30, 4, 4), generator=g) for role in ("rover", "tower")}

    def replay(td):
        for role, a in actions.items():
            td.set((role, "action"), a[replay.step])
        replay.step += 1
        return td

    data = []
    for kwargs in ({"workers": 2, "mp_start_method": "fork"}, {"backend": "vectorized"}):
        env = make_torchrl_env("rover_tower", num_envs=4, seed=2, **kwargs)
        replay.step = 0
        data.append(env.rollout(30, policy=replay, break_when_any_done=False))  # 2 episodes
        env.close()
    for key in data[1].keys(True, True):
        assert torch.equal(data[0][key], data[1][key]), key


def test_random_streams_cross_the_processes_both_ways():
    """A worker env's streams, set on a serial env (and back), repeat its latest reset."""
    source = _spread(2, seed=11)
    data = source.rollout(7, break_when_any_done=False)  # into the second episode
    state = env_rng_state(source)  # the streams before the latest reset: the second episode's
    expected = data[:, 5]["agent", "observation"]
    source.close()
    assert len(state) == 4
    for workers in (1, 2):
        again = _spread(workers, seed=99)
        set_env_rng_state(again, state)
        got = again.reset()["agent", "observation"]
        again.close()
        assert torch.equal(got, expected), f"workers={workers}"
    serial = _spread(1, seed=11)
    serial.rollout(7, break_when_any_done=False)
    assert env_rng_state(serial) == state
    serial.close()


def test_the_wrong_number_of_states_is_refused():
    env = _spread(2)
    env.reset()
    state = env_rng_state(env)
    with pytest.raises(ValueError, match="state holds 3 worlds, the env has 4"):
        set_env_rng_state(env, state[:3])
    env.close()


def test_workers_of_finds_only_its_own_processes():
    serial = _spread(1)
    assert workers_of(serial) is None
    parallel = _spread(2)
    assert workers_of(parallel) is parallel.base_env


@pytest.mark.parametrize(
    "workers, num_envs, message",
    [
        (5, 12, r"workers=5 must divide the 12 worlds into equal shares: expected one of \[1, 2"),
        (0, 4, "workers=0: expected an integer >= 1"),
        (2.0, 4, r"workers=2.0: expected an integer >= 1"),
        (True, 4, "workers=True: expected an integer >= 1"),
    ],
)
def test_bad_worker_counts_are_one_line(workers, num_envs, message):
    with pytest.raises(ValueError, match=message):
        check_workers(workers, num_envs)


def test_a_start_method_without_workers_is_refused():
    with pytest.raises(ValueError, match="mp_start_method='fork' needs worker processes"):
        batched_worlds(lambda: None, [{}], workers=1, mp_start_method="fork")
    with pytest.raises(ValueError, match="mp_start_method needs worker processes"):
        make_torchrl_env("rover_tower", num_envs=2, mp_start_method="fork")
    with pytest.raises(ValueError, match="workers apply to backend='pettingzoo' only|workers"):
        make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", workers=2)


def test_a_world_batch_refuses_states_too_short_for_its_share():
    from envs.torchrl import _make_world

    kwargs = dict(name="rover_tower", observation_dtype=torch.float32, device="cpu", env_kwargs={})
    share = WorldBatch(_make_world, [dict(kwargs, seed=0), dict(kwargs, seed=1000)], first=2)
    share.reset()
    states = share.world_rng_states()
    with pytest.raises(ValueError, match="states hold 3 worlds: too few for worlds 2..3"):
        share.repeat_world_resets([None] + states[:2])
    share.close()

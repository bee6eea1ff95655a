"""VMAS scenarios as MAAC envs: TorchRL's ``VmasEnv`` with discrete actions, rounds kept together.

:func:`make_vmas_env` builds ``VmasEnv(scenario, num_envs=..., continuous_actions=False)`` (all
worlds stepped as one batch on ``device``; 2-D agents have 9 discrete actions, diagonals
included) without VMAS's own step limit; ``continuous_actions=True`` gives VMAS's own
continuous actions (forces in ``[-u_range, u_range]``, a ``Bounded`` action spec). Its worlds
end their episodes when VMAS says so (``balance`` when the package falls, ``navigation`` when
all agents reach their goals); MAAC's synchronous rounds are the trainer's business:
``train.py`` wraps the env in the plugin's ``SynchronousEpisodes`` transform, which ends every
world's episode at ``episode_length`` and turns a world's early termination into the
``"episode_terminated"`` flag the loss reads (this package never imports the plugin). VMAS is
the optional extra ``vmas`` (``pip install -e '.[vmas]'``).

VMAS draws its randomness from one random state per process, shared by all its envs.
:class:`MAACVmasEnv` gives each env a stream of its own (seeded by ``seed``), so a training env
and its evaluation env do not draw from, or reseed, each other's stream: evaluating more or less
often leaves the training env's resets as they were. Each env records its stream before each
reset, so :func:`envs.torchrl.env_rng_state` / ``set_env_rng_state`` make a resumed run's first
reset repeat the one the checkpoint followed, and the resumed run continues the uninterrupted
one exactly.

Example:
    >>> env = make_vmas_env("navigation", num_envs=4, seed=0,
    ...                     kwargs={"n_agents": 3})  # doctest: +SKIP
    >>> env.rollout(10, break_when_any_done=False)["agents", "observation"].shape  # doctest: +SKIP
    torch.Size([4, 10, 3, 18])
"""

from __future__ import annotations

import contextlib
import copy
import warnings
from collections.abc import Mapping
from typing import Any, Optional

from torchrl.envs.libs.vmas import VmasEnv

__all__ = [
    "MAACVmasEnv",
    "VMAS_INSTALL_HINT",
    "make_vmas_env",
    "vmas_available",
    "vmas_scenarios",
]

VMAS_INSTALL_HINT = "pip install -e '.[vmas]' (vmas, gym, pyglet<=1.5.27)"


class MAACVmasEnv(VmasEnv):
    """TorchRL's ``VmasEnv`` with a random stream of its own, whose resets can be repeated.

    VMAS keeps one random state (torch, numpy and python generators) for all the VMAS envs of
    the process and swaps it in around every call. This env swaps its own stream into that
    slot around its construction, seeding, resets and steps, so two envs (e.g. training and
    evaluation) never share draws, and the process's generators are left as they were. It
    records its stream before each reset; :func:`envs.torchrl.env_rng_state` saves that with
    the stream of the moment, and after :meth:`repeat_reset` the next reset draws what the
    recorded one drew and leaves the stream in the saved state of the moment.
    """

    def __init__(self, *args, **kwargs):
        shared = self._shared_slot()
        outer = list(shared)
        try:
            super().__init__(*args, **kwargs)  # builds and seeds the VMAS env
            self.__dict__["_own_rng"] = list(shared)
        finally:
            shared[:] = outer

    @staticmethod
    def _shared_slot() -> list:
        from vmas.simulator.environment.environment import Environment

        return Environment.vmas_random_state

    @contextlib.contextmanager
    def _own_stream(self):
        # VMAS replaces the slot's entries with fresh objects on every call: keeping
        # references (no copies) is safe.
        shared = self._shared_slot()
        outer = list(shared)
        shared[:] = self.__dict__["_own_rng"]
        try:
            yield
        finally:
            self.__dict__["_own_rng"] = list(shared)
            shared[:] = outer

    @staticmethod
    def _copied(state: list) -> list:
        torch_state, np_state, py_state = state
        return [torch_state.clone(), copy.deepcopy(np_state), copy.deepcopy(py_state)]

    def _vmas_state(self) -> list:
        return self._copied(self.__dict__["_own_rng"])

    def _set_vmas_state(self, state: list) -> None:
        self.__dict__["_own_rng"] = self._copied(state)

    @property
    def _pre_reset_rng(self) -> dict | None:
        recorded = self.__dict__.get("_recorded_reset_rng")
        if recorded is None:
            return None
        return {"pre_reset": recorded, "now": self._vmas_state()}

    def _set_seed(self, seed: int | None) -> None:
        with self._own_stream():
            super()._set_seed(seed)

    def _step(self, tensordict):
        with self._own_stream():
            return super()._step(tensordict)

    def _reset(self, tensordict=None, **kwargs):
        pending = self.__dict__.pop("_pending_rng", None)
        if pending is not None:
            self._set_vmas_state(pending["pre_reset"])
        self.__dict__["_recorded_reset_rng"] = self._vmas_state()
        try:
            with self._own_stream():
                return super()._reset(tensordict, **kwargs)
        finally:
            if pending is not None:
                self._set_vmas_state(pending["now"])

    def repeat_reset(self, state: Mapping) -> None:
        """Make the next reset repeat the one recorded in ``state`` (from ``env_rng_state``)."""
        self.__dict__["_pending_rng"] = dict(state)


def vmas_available() -> bool:
    """Whether the ``vmas`` package imports."""
    try:
        import vmas  # noqa: F401
    except ImportError:
        return False
    return True


def vmas_scenarios() -> list[str]:
    """The names of VMAS's scenarios (``vmas.scenarios``), sorted.

    Raises:
        ImportError: VMAS is not installed (the message says how to install it).
    """
    try:
        import vmas
    except ImportError as err:
        raise ImportError(f"env.name=vmas needs VMAS: {VMAS_INSTALL_HINT}") from err
    return sorted(set(vmas.scenarios) | set(vmas.mpe_scenarios) | set(vmas.debug_scenarios))


def make_vmas_env(
    scenario: str,
    *,
    num_envs: int,
    seed: int,
    device: Any = "cpu",
    kwargs: Optional[Mapping[str, Any]] = None,
    continuous_actions: bool = False,
):
    """``num_envs`` worlds of VMAS's ``scenario`` in one batch, without a step limit of VMAS's.

    Args:
        scenario: a VMAS scenario name (:func:`vmas_scenarios`).

    Keyword Args:
        num_envs: worlds stepped as one batch.
        seed: seeds VMAS's random state.
        device: where VMAS steps (``"cpu"`` or ``"cuda"``).
        kwargs: the scenario's own options (``n_agents``, ``shared_rew``, ...).
        continuous_actions: VMAS's continuous actions instead of the discrete ones.

    Raises:
        ImportError: VMAS is not installed.
        ValueError: an unknown scenario (listing the known ones) or a bad option.
    """
    known = vmas_scenarios()
    if scenario not in known:
        raise ValueError(
            f"env.scenario={scenario!r} is not a VMAS scenario: expected one of {known}"
        )
    with warnings.catch_warnings():
        # VMAS warns about gym's deprecation on import
        warnings.simplefilter("ignore")
        try:
            base = MAACVmasEnv(
                scenario,
                num_envs=num_envs,
                continuous_actions=bool(continuous_actions),
                max_steps=None,
                seed=seed,
                device=device,
                **dict(kwargs or {}),
            )
        except TypeError as err:
            raise ValueError(
                f"env.kwargs={dict(kwargs or {})} for VMAS {scenario!r}: {err}"
            ) from err
    return base

"""The batched scenario interface shared by Rover-Tower, CTC and Grouped CTC.

A scenario owns no mutable data: a batch of ``B`` worlds lives in a *state*, a ``dict`` of numpy
arrays whose fields are the per-world layout of ``world_state()`` (see each scenario's
``state_fields``) with a leading world axis. The scenario resets, observes and steps such a state
in place, vectorized over worlds, drawing every random number of world ``k`` from stream ``k`` of
an :class:`envs.streams.RandomStreams`.

Agents come in *groups* (roles): every agent of a group has the same observation size and
action count; the groups, in order, concatenate to ``agents``, which is also the order of the
agent axis of actions and rewards.
"""

from __future__ import annotations

from typing import Mapping, Optional

import numpy as np

from .streams import RandomStreams

__all__ = ["BatchedScenario", "check_count"]


def check_count(name: str, value, minimum: int = 1) -> int:
    """Validate an integer option (``bool`` is refused) and return it as ``int``.

    Example:
        >>> check_count("n_teams", 3)
        3
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


class BatchedScenario:
    """Base class of the batched scenarios.

    A subclass is the single declaration of an environment: it sets ``name``, ``report_group``
    and optionally ``drawing`` on the class, the other attributes below in ``__init__`` (whose
    keyword options, each with a default, are the environment's options; one of them is
    ``episode_length``), implements :meth:`reset_worlds`, :meth:`observe` and :meth:`step`,
    optionally :meth:`relevance` and :meth:`attention_ground_truth`, and is registered with
    :func:`envs.registry.register_scenario` (see CONTRIBUTING.md, "Add an environment").

    Attributes:
        name: the scenario's registry name (``"rover_tower"``, ...); class attribute.
        report_group: the group whose mean return the paper reports (``"rover"``, ...); class
            attribute.
        drawing: how :func:`envs.render.render_frame` draws a world state, a
            ``"module:function"`` naming ``function(canvas, state, name)`` (imported only when
            drawing), or ``None`` for a scenario that is not drawn; class attribute.
        agents: all agent names, in agent-axis order.
        groups: role -> agent names of that role, in order; concatenated they give ``agents``.
        obs_dims: role -> observation size of each agent of the role.
        n_actions: role -> number of discrete actions of each agent of the role.
        episode_length: default number of steps before truncation (the scenario itself never
            ends an episode; whoever steps it counts).
        state_fields: field -> ``(per-world shape, dtype)`` of a state.

    Example:
        >>> from envs.rover_tower import RoverTowerScenario
        >>> sc = RoverTowerScenario()
        >>> state = sc.new_state(3)
        >>> sc.reset_worlds(state, RandomStreams([0, 1000, 2000]))
        >>> obs = sc.observe(state)
        >>> obs["rover"].shape, obs["tower"].shape
        ((3, 4, 13), (3, 4, 8))
    """

    name: str
    report_group: Optional[str] = None
    drawing: Optional[str] = None
    agents: tuple[str, ...]
    groups: dict[str, tuple[str, ...]]
    obs_dims: dict[str, int]
    n_actions: dict[str, int]
    episode_length: int
    state_fields: dict[str, tuple[tuple[int, ...], np.dtype]]

    @property
    def n_agents(self) -> int:
        """Number of agents ``N``."""
        return len(self.agents)

    @property
    def group_slices(self) -> dict[str, slice]:
        """role -> slice of the agent axis holding that role's agents."""
        out, start = {}, 0
        for role, names in self.groups.items():
            out[role] = slice(start, start + len(names))
            start += len(names)
        return out

    def agent_group(self, agent: str) -> str:
        """The role of an agent name."""
        for role, names in self.groups.items():
            if agent in names:
                return role
        raise ValueError(f"unknown agent {agent!r}; agents are {list(self.agents)}")

    def new_state(self, n_worlds: int) -> dict[str, np.ndarray]:
        """A zero-filled state of ``n_worlds`` worlds (call :meth:`reset_worlds` before use)."""
        n_worlds = check_count("n_worlds", n_worlds)
        return {
            k: np.zeros((n_worlds,) + shape, dtype=dtype)
            for k, (shape, dtype) in self.state_fields.items()
        }

    def reset_worlds(
        self,
        state: dict[str, np.ndarray],
        streams: RandomStreams,
        which: Optional[np.ndarray] = None,
    ) -> None:
        """Draw fresh initial conditions, in place, for the worlds selected by ``which``.

        Args:
            state: the batched state to modify.
            streams: one stream per world of the state; only selected worlds draw.
            which: ``[B]`` bool mask of the worlds to reset (default: all).
        """
        raise NotImplementedError

    def observe(self, state: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Observations of the current state without stepping (what ``reset`` returns).

        Returns:
            role -> ``[B, n_role, obs_dims[role]]`` float64.
        """
        raise NotImplementedError

    def step(
        self, state: dict[str, np.ndarray], actions: np.ndarray, streams: RandomStreams
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
        """Advance every world one step, in place.

        Args:
            state: the batched state; updated in place (its arrays may be replaced).
            actions: ``[B, N]`` integer actions in agent order, each in ``0..n_actions-1``
                (not checked here; the env shells check).
            streams: one random stream per world.

        Returns:
            ``(state, observations, rewards)``: the same state dict, role ->
            ``[B, n_role, obs_dim]`` float64 observations, and ``[B, N]`` float64 rewards.
        """
        raise NotImplementedError

    def relevance(self, state: Mapping[str, np.ndarray]) -> Optional[np.ndarray]:
        """Ground truth for attention: ``[B, N, N]`` bool, ``[b, i, j]`` True where agent ``j``
        is relevant to agent ``i``; ``None`` where the scenario defines none."""
        return None

    def attention_ground_truth(
        self, observations: Mapping[str, np.ndarray]
    ) -> Optional[np.ndarray]:
        """:meth:`relevance` recovered from observations alone (what attention analysis has).

        Args:
            observations: group -> ``[S, n_group, obs_dim]`` float64 numpy observations.

        Returns:
            ``[S, N, N]`` bool (row attends, column is relevant, agents in group order), or
            ``None`` where the scenario defines none.
        """
        return None

    # ---- world states -------------------------------------------------------------------

    def check_world_state(self, world_state: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Validate one world's state and return a private copy.

        Raises:
            ValueError: naming the field that is missing, unexpected, of the wrong shape or of
                the wrong dtype kind, or whose values are out of range.
        """
        if not isinstance(world_state, Mapping):
            raise ValueError(
                f"world_state must be a dict of arrays, got {type(world_state).__name__}"
            )
        missing = [k for k in self.state_fields if k not in world_state]
        if missing:
            raise ValueError(
                f"world_state is missing field(s) {missing}; {self.name} needs "
                f"{list(self.state_fields)}"
            )
        extra = [k for k in world_state if k not in self.state_fields]
        if extra:
            raise ValueError(
                f"world_state has unknown field(s) {extra}; {self.name} has "
                f"{list(self.state_fields)}"
            )
        out = {}
        for key, (shape, dtype) in self.state_fields.items():
            arr = np.asarray(world_state[key])
            if arr.shape != shape:
                raise ValueError(
                    f"world_state field {key!r} must have shape {shape}, got {arr.shape}"
                )
            kind = np.dtype(dtype).kind
            ok = {
                "f": arr.dtype.kind in "fiu",
                "i": arr.dtype.kind in "iu",
                "b": arr.dtype.kind == "b",
            }[kind]
            if not ok:
                raise ValueError(
                    f"world_state field {key!r} must have dtype {np.dtype(dtype)}, got {arr.dtype}"
                )
            arr = arr.astype(dtype, copy=True)
            if kind == "f" and not np.all(np.isfinite(arr)):
                raise ValueError(f"world_state field {key!r} must be finite")
            out[key] = arr
        self._check_values(out)
        return out

    def _check_values(self, world_state: dict[str, np.ndarray]) -> None:
        """Scenario-specific range checks on a shape-checked world state."""

    def get_world_state(self, state: Mapping[str, np.ndarray], world: int) -> dict[str, np.ndarray]:
        """A copy of world ``world`` of a batched state, in ``world_state()`` layout."""
        return {k: np.array(state[k][world], copy=True) for k in self.state_fields}

    def set_world_state(
        self, state: dict[str, np.ndarray], world: int, world_state: Mapping[str, np.ndarray]
    ) -> None:
        """Overwrite world ``world`` of a batched state with a validated ``world_state``."""
        checked = self.check_world_state(world_state)
        for k, v in checked.items():
            state[k][world] = v

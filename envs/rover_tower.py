"""Rover-Tower (MAAC's ``multi_speaker_listener``), batched over worlds.

Four rovers move but see no landmark; four towers see their rover and its goal landmark but
cannot move; each tower broadcasts one of five symbols to the rover it is paired with. Pairs are
drawn at reset and rewarded independently.

Scaled up (``n_pairs`` = P rovers and P towers, ``n_landmarks`` = L, default P + 2) the layout
generalizes as it is: a rover observes the one-hot index of its tower (P), that tower's message
(5), its position and velocity (4); a tower observes the one-hot index of its rover (P), the
rover's position (2) and its goal's (2). A reset draws 2P + 4P + 2L uniforms per world, in the
same order; the default P = 4, L = 6 is the original (bit-identical to its recordings).
"""

from __future__ import annotations

from typing import Mapping, Optional

import numpy as np

from .physics import ParticlePhysics
from .registry import register_scenario
from .scenario import BatchedScenario, check_count
from .streams import RandomStreams

__all__ = ["RoverTowerScenario"]

N_PAIRS = 4
N_LANDMARKS = 6
N_SYMBOLS = 5
AGENT_SIZE = 0.075
LANDMARK_SIZE = 0.04
# The original compares the *squared* distance with this radius-like number.
GOAL_THRESHOLD = (AGENT_SIZE + LANDMARK_SIZE) * 1.5
GOAL_BONUS = 10.0


@register_scenario
class RoverTowerScenario(BatchedScenario):
    """Rover-Tower as a batched scenario (groups ``rover`` and ``tower``).

    State fields (per world): ``agent_pos``, ``agent_vel`` ``(8, 2)``, ``agent_comm`` ``(8, 5)``
    float64; ``landmark_pos`` ``(6, 2)`` float64; ``tower_rover``, ``tower_goal`` ``(4,)`` int64
    (tower ``i``'s rover, a permutation, and its goal landmark).

    Observations: rover (13) = one-hot index of its tower (4) | that tower's message (5) | own
    position (2) | own velocity (2). Tower (8) = one-hot index of its rover (4) | rover position
    (2) | goal landmark position (2). Rover and tower of a pair both receive
    ``-d2 + 10 * [d2 < 0.1725]`` with ``d2`` the squared rover-goal distance.

    Args:
        episode_length: default steps per episode (MAAC: 25).
        n_pairs: rover-tower pairs P (2P agents). Defaults to ``4`` (the paper's 8 agents).
        n_landmarks: goal landmarks. Defaults to ``n_pairs + 2`` (6 in the original).

    Example:
        >>> import numpy as np
        >>> from envs.streams import RandomStreams
        >>> sc = RoverTowerScenario()
        >>> state, streams = sc.new_state(2), RandomStreams([0, 1000])
        >>> sc.reset_worlds(state, streams)
        >>> state, obs, rew = sc.step(state, np.zeros((2, 8), dtype=np.int64), streams)
        >>> rew.shape, bool(np.allclose(np.sort(rew[:, :4]), np.sort(rew[:, 4:])))
        ((2, 8), True)
    """

    name = "rover_tower"
    # A rover and its tower share their reward; the paper reports the rovers' mean return.
    report_group = "rover"
    drawing = "envs.render:draw_rover_tower"

    def __init__(
        self, episode_length: int = 25, n_pairs: int = N_PAIRS, n_landmarks: int | None = None
    ) -> None:
        self.episode_length = check_count("episode_length", episode_length)
        self.n_pairs = check_count("n_pairs", n_pairs)
        default_landmarks = self.n_pairs + (N_LANDMARKS - N_PAIRS)
        self.n_landmarks = check_count(
            "n_landmarks", default_landmarks if n_landmarks is None else n_landmarks
        )
        pairs, n_landmarks = self.n_pairs, self.n_landmarks
        rovers = tuple(f"rover_{i}" for i in range(pairs))
        towers = tuple(f"tower_{i}" for i in range(pairs))
        self.agents = rovers + towers
        self.groups = {"rover": rovers, "tower": towers}
        self.obs_dims = {"rover": pairs + N_SYMBOLS + 4, "tower": pairs + 4}
        self.n_actions = {"rover": 5, "tower": N_SYMBOLS}
        n = 2 * pairs
        self.state_fields = {
            "agent_pos": ((n, 2), np.float64),
            "agent_vel": ((n, 2), np.float64),
            "agent_comm": ((n, N_SYMBOLS), np.float64),
            "landmark_pos": ((n_landmarks, 2), np.float64),
            "tower_rover": ((pairs,), np.int64),
            "tower_goal": ((pairs,), np.int64),
        }
        self.physics = ParticlePhysics(
            size=[AGENT_SIZE] * n,
            mass=1.0,
            accel=1.5,
            max_speed=[1.0] * pairs + [np.inf] * pairs,
            movable=[True] * pairs + [False] * pairs,
            collide=False,
        )
        self._eye_pairs = np.eye(pairs)
        self._eye_symbols = np.eye(N_SYMBOLS)

    def _check_values(self, ws: dict[str, np.ndarray]) -> None:
        if sorted(ws["tower_rover"].tolist()) != list(range(self.n_pairs)):
            raise ValueError(
                f"world_state field 'tower_rover' must be a permutation of 0..{self.n_pairs - 1}, "
                f"got {ws['tower_rover'].tolist()}"
            )
        if ws["tower_goal"].min() < 0 or ws["tower_goal"].max() >= self.n_landmarks:
            raise ValueError(
                "world_state field 'tower_goal' must be landmark indices in "
                f"0..{self.n_landmarks - 1}, got {ws['tower_goal'].tolist()}"
            )

    def reset_worlds(
        self,
        state: dict[str, np.ndarray],
        streams: RandomStreams,
        which: Optional[np.ndarray] = None,
    ) -> None:
        """See :meth:`BatchedScenario.reset_worlds`.

        Each reset world takes 36 uniforms from its stream: 4 for the pairing permutation (their
        argsort), 4 for the goals, 16 for agent positions and 12 for landmark positions.
        """
        n_worlds = state["agent_pos"].shape[0]
        which = np.ones(n_worlds, bool) if which is None else np.asarray(which, dtype=bool)
        if not which.any():
            return
        n = 2 * self.n_pairs
        u = streams.uniform_rows(which, 2 * self.n_pairs + 2 * n + 2 * self.n_landmarks)[which]
        perm = np.argsort(u[:, : self.n_pairs], axis=1, kind="stable")
        goal = np.minimum(
            (u[:, self.n_pairs : 2 * self.n_pairs] * self.n_landmarks).astype(np.int64),
            self.n_landmarks - 1,
        )
        pos = u[:, 2 * self.n_pairs : 2 * self.n_pairs + 2 * n].reshape(-1, n, 2) * 2.0 - 1.0
        lm = u[:, 2 * self.n_pairs + 2 * n :].reshape(-1, self.n_landmarks, 2) * 2.0 - 1.0
        state["agent_pos"][which] = pos
        state["agent_vel"][which] = 0.0
        state["agent_comm"][which] = 0.0
        state["landmark_pos"][which] = lm
        state["tower_rover"][which] = perm
        state["tower_goal"][which] = goal

    def _pairs(self, state: Mapping[str, np.ndarray]):
        rows = np.arange(state["agent_pos"].shape[0])[:, None]
        tower_rover = state["tower_rover"]
        rover_pos = state["agent_pos"][rows, tower_rover]  # [B, pair, 2], pair = tower index
        goal_pos = state["landmark_pos"][rows, state["tower_goal"]]
        return rows, tower_rover, rover_pos, goal_pos

    def observe(self, state: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """See :meth:`BatchedScenario.observe`."""
        rows, tower_rover, rover_pos, goal_pos = self._pairs(state)
        return self._observe(state, rows, tower_rover, rover_pos, goal_pos)

    def _observe(self, state, rows, tower_rover, rover_pos, goal_pos):
        rover_tower = np.argsort(tower_rover, axis=1)  # inverse permutation
        comm = state["agent_comm"][rows, self.n_pairs + rover_tower]
        rover_obs = np.concatenate(
            [
                self._eye_pairs[rover_tower],
                comm,
                state["agent_pos"][:, : self.n_pairs],
                state["agent_vel"][:, : self.n_pairs],
            ],
            axis=2,
        )
        tower_obs = np.concatenate([self._eye_pairs[tower_rover], rover_pos, goal_pos], axis=2)
        return {"rover": rover_obs, "tower": tower_obs}

    def step(
        self, state: dict[str, np.ndarray], actions: np.ndarray, streams: RandomStreams
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
        """See :meth:`BatchedScenario.step`. Rover actions move; tower action ``s`` sets the
        tower's message to one-hot ``s``. Draws no random numbers."""
        actions = np.asarray(actions)
        state["agent_pos"], state["agent_vel"] = self.physics.step(
            state["agent_pos"], state["agent_vel"], actions
        )
        comm = np.zeros_like(state["agent_comm"])
        comm[:, self.n_pairs :] = self._eye_symbols[actions[:, self.n_pairs :]]
        state["agent_comm"] = comm

        rows, tower_rover, rover_pos, goal_pos = self._pairs(state)
        obs = self._observe(state, rows, tower_rover, rover_pos, goal_pos)
        diff = rover_pos - goal_pos
        d2 = np.einsum("bpk,bpk->bp", diff, diff)
        pair_reward = -d2 + GOAL_BONUS * (d2 < GOAL_THRESHOLD)
        rewards = np.empty((d2.shape[0], 2 * self.n_pairs))
        rewards[:, self.n_pairs :] = pair_reward
        rewards[rows, tower_rover] = pair_reward
        return state, obs, rewards

    def relevance(self, state: Mapping[str, np.ndarray]) -> np.ndarray:
        """Each rover's relevant agent is its tower and each tower's is its rover."""
        n_worlds = state["tower_rover"].shape[0]
        out = np.zeros((n_worlds, 2 * self.n_pairs, 2 * self.n_pairs), dtype=bool)
        rows = np.arange(n_worlds)[:, None]
        towers = self.n_pairs + np.arange(self.n_pairs)[None, :]
        out[rows, towers, state["tower_rover"]] = True
        out[rows, state["tower_rover"], towers] = True
        return out

    def attention_ground_truth(self, observations: Mapping[str, np.ndarray]) -> np.ndarray:
        """:meth:`relevance` from the observations: each agent's observation starts with the
        one-hot index of its partner.

        Raises:
            ValueError: observations of other sizes than this scenario's.
        """
        rover, tower = observations["rover"], observations["tower"]
        n = rover.shape[1]
        if (
            rover.shape[-1] != self.obs_dims["rover"]
            or tower.shape[-1] != self.obs_dims["tower"]
            or tower.shape[1] != n
        ):
            raise ValueError(
                f"unexpected Rover-Tower observation shapes {rover.shape} and {tower.shape}"
            )
        s = rover.shape[0]
        rel = np.zeros((s, 2 * n, 2 * n), dtype=bool)
        rows = np.arange(s)[:, None]
        agents = np.arange(n)[None, :]
        rover_partner = rover[..., :n].argmax(-1)  # the tower of rover i
        tower_partner = tower[..., :n].argmax(-1)  # the rover of tower t
        rel[rows, agents, n + rover_partner] = True
        rel[rows, n + agents, tower_partner] = True
        return rel

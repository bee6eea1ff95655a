"""Cooperative Treasure Collection (MAAC's ``fullobs_collect_treasure``) and Grouped CTC.

Both are one scenario with a team structure: collectors pick treasures up by touching them and
deliver them by touching a deposit of the treasure's colour. CTC is a single team whose deposit
``i`` accepts colour ``i``; Grouped CTC (the SparseMAAC paper's) has several teams of 2
collectors, 2 deposits (colours 0 and 1) and 2 treasures sharing one arena, where a team's
rewards depend only on its own agents and treasures. The two differ otherwise only in what an
observation encodes (GCTC adds team one-hots and gives every agent the same layout).

The post-step rule, shared: in treasure order, an alive treasure touched by an empty-handed
collector of its team goes to the first such collector still empty-handed (the treasure dies and
is parked at (-999, -999)); a treasure dead before this post-step respawns with a new colour at
``U[-0.95, 0.95]^2``; then every collector holding a colour and touching its team's deposit of
that colour delivers it. Touches use the distances after the physics step, and observations and
rewards are computed before the post-step.
"""

from __future__ import annotations

from typing import Mapping, Optional

import numpy as np

from .physics import ParticlePhysics, pairwise_delta
from .registry import register_scenario
from .scenario import BatchedScenario, check_count
from .streams import RandomStreams

__all__ = [
    "GroupedTreasureCollectionScenario",
    "TreasureCollectionScenario",
    "first_claims",
]

COLLECTOR_SIZE = 0.05
COLLECTOR_MASS = 1.0
DEPOSIT_SIZE = 0.075
DEPOSIT_MASS = 2.25
TREASURE_SIZE = 0.025
PARKED = -999.0
SPAWN_BOUND = 0.95
EVENT_REWARD = 5.0
COLLISION_PENALTY = 5.0
SHAPING = 0.1


def _one_hot_or_zero(n: int) -> np.ndarray:
    """Rows ``0..n-1`` are one-hots; row ``n`` (index -1) is all zeros, for "none"."""
    return np.vstack([np.eye(n), np.zeros((1, n))])


def first_claims(candidates: np.ndarray) -> np.ndarray:
    """Sequential first-come assignment, vectorized: which collector claims each treasure.

    In treasure order, treasure ``j`` goes to the lowest-index collector ``c`` with
    ``candidates[b, j, c]`` that no earlier treasure claimed. The sequential rule is the unique
    fixed point of "claim the first candidate not taken by an earlier treasure's current claim";
    iterating that map from "no claims taken" settles treasure ``j`` by iteration ``j + 1``, and
    without a contested collector the first iteration is already the answer.

    Args:
        candidates: ``[B, T, C]`` bool, collector ``c`` may pick treasure ``j`` up.

    Returns:
        ``[B, T]`` int64, the claiming collector or -1.

    Example:
        >>> import numpy as np
        >>> cand = np.array([[[True, True], [True, False], [True, True]]])
        >>> first_claims(cand).tolist()
        [[0, -1, 1]]
    """
    n_collectors = candidates.shape[2]
    index = np.arange(n_collectors)

    def claims_of(cand):
        return np.where(cand.any(axis=2), cand.argmax(axis=2), -1)

    claim = claims_of(candidates)
    for _ in range(candidates.shape[1]):
        one_hot = claim[:, :, None] == index
        taken_earlier = (np.cumsum(one_hot, axis=1) - one_hot) > 0
        if not (taken_earlier & one_hot).any():
            break  # no treasure claims a collector an earlier one holds: the fixed point
        claim = claims_of(candidates & ~taken_earlier)
    return claim


class _TreasureScenario(BatchedScenario):
    """Shared machinery of CTC and GCTC (see the module docstring)."""

    def __init__(
        self,
        *,
        collector_team: np.ndarray,
        deposit_team: np.ndarray,
        deposit_colour: np.ndarray,
        treasure_team: np.ndarray,
        n_teams: int,
        n_colours: int,
        grouped: bool,
        episode_length: int,
    ) -> None:
        self.episode_length = check_count("episode_length", episode_length)
        self.collector_team = np.asarray(collector_team, dtype=np.int64)
        self.deposit_team = np.asarray(deposit_team, dtype=np.int64)
        self.deposit_colour = np.asarray(deposit_colour, dtype=np.int64)
        self.default_treasure_team = np.asarray(treasure_team, dtype=np.int64)
        self.n_teams = n_teams
        self.n_colours = n_colours
        self.grouped = grouped
        C, D, T = len(self.collector_team), len(self.deposit_team), len(treasure_team)
        self.n_collectors, self.n_deposits, self.n_treasures = C, D, T
        N = C + D
        collectors = tuple(f"collector_{i}" for i in range(C))
        deposits = tuple(f"deposit_{i}" for i in range(D))
        self.agents = collectors + deposits
        self.groups = {"collector": collectors, "deposit": deposits}
        self.n_actions = {"collector": 5, "deposit": 5}

        self.state_fields = {
            "agent_pos": ((N, 2), np.float64),
            "agent_vel": ((N, 2), np.float64),
            "treasure_pos": ((T, 2), np.float64),
            "treasure_type": ((T,), np.int64),
        }
        if grouped:
            self.state_fields["treasure_team"] = ((T,), np.int64)
        self.state_fields["treasure_alive"] = ((T,), bool)
        self.state_fields["holding"] = ((C,), np.int64)

        self.physics = ParticlePhysics(
            size=[COLLECTOR_SIZE] * C + [DEPOSIT_SIZE] * D,
            mass=[COLLECTOR_MASS] * C + [DEPOSIT_MASS] * D,
            accel=1.5,
            max_speed=1.0,
            movable=True,
            collide=True,
        )

        agent_team = np.concatenate([self.collector_team, self.deposit_team])
        self._agent_team = agent_team
        self._colour_hot = _one_hot_or_zero(n_colours)
        self._team_hot = np.eye(n_teams)
        deposit_hot = np.vstack([np.zeros((C, n_colours)), np.eye(n_colours)[self.deposit_colour]])
        # The part of the agent encoding that never changes: [team one-hot (GCTC),
        # deposit-colour one-hot]; the holding one-hot is appended each step.
        parts = [self._team_hot[agent_team]] if grouped else []
        self._static_enc = np.hstack(parts + [deposit_hot])
        enc = self._static_enc.shape[1] + n_colours
        other = 4 + enc
        tr = 2 + (n_teams if grouped else 0) + n_colours
        if grouped:
            self.obs_dims = {"collector": 4 + enc + (N - 1) * other + T * tr}
            self.obs_dims["deposit"] = self.obs_dims["collector"]
        else:
            rest = (N - 1) * other + T * tr
            self.obs_dims = {"collector": 4 + n_colours + rest, "deposit": 4 + rest}

        same_team = self.collector_team[:, None] == self.collector_team[None, :]
        self._same_team_cc = same_team & ~np.eye(C, dtype=bool)
        self._team_cd = self.collector_team[:, None] == self.deposit_team[None, :]
        self._collector_team_hot = self._team_hot[self.collector_team]  # [C, n_teams]
        self._team_size = self._collector_team_hot.sum(axis=0)
        # Added to the agent-agent distances so that an agent sorts itself last.
        self._self_last = np.where(np.eye(N, dtype=bool), np.inf, 0.0)
        self._multi_team = n_teams > 1
        self._team_ct = self.collector_team[:, None] == self.default_treasure_team[None, :]
        self._enc_width = enc
        self._tfeat_width = tr
        self._touch_cc = 2 * COLLECTOR_SIZE
        self._touch_ct = COLLECTOR_SIZE + TREASURE_SIZE
        self._touch_cd = COLLECTOR_SIZE + DEPOSIT_SIZE

    # ---- state ---------------------------------------------------------------------------

    def _check_values(self, ws: dict[str, np.ndarray]) -> None:
        K = self.n_colours
        if ws["treasure_type"].size and (
            ws["treasure_type"].min() < 0 or ws["treasure_type"].max() >= K
        ):
            raise ValueError(
                f"world_state field 'treasure_type' must be in 0..{K - 1}, "
                f"got {ws['treasure_type'].tolist()}"
            )
        if ws["holding"].min() < -1 or ws["holding"].max() >= K:
            raise ValueError(
                f"world_state field 'holding' must be -1 (empty) or a colour in 0..{K - 1}, "
                f"got {ws['holding'].tolist()}"
            )
        if (
            self.grouped
            and ws["treasure_team"].size
            and (ws["treasure_team"].min() < 0 or ws["treasure_team"].max() >= self.n_teams)
        ):
            raise ValueError(
                f"world_state field 'treasure_team' must be in 0..{self.n_teams - 1}, "
                f"got {ws['treasure_team'].tolist()}"
            )

    def reset_worlds(
        self,
        state: dict[str, np.ndarray],
        streams: RandomStreams,
        which: Optional[np.ndarray] = None,
    ) -> None:
        """See :meth:`BatchedScenario.reset_worlds`.

        Each reset world takes ``2 N + 3 T`` uniforms from its stream: agent positions, then
        per treasure x, y and colour.
        """
        n_worlds = state["agent_pos"].shape[0]
        which = np.ones(n_worlds, bool) if which is None else np.asarray(which, dtype=bool)
        if not which.any():
            return
        N, T = self.n_agents, self.n_treasures
        u = streams.uniform_rows(which, 2 * N + 3 * T)[which]
        state["agent_pos"][which] = u[:, : 2 * N].reshape(-1, N, 2) * 2.0 - 1.0
        state["agent_vel"][which] = 0.0
        tu = u[:, 2 * N :].reshape(-1, T, 3)
        state["treasure_pos"][which] = -SPAWN_BOUND + 2 * SPAWN_BOUND * tu[:, :, :2]
        state["treasure_type"][which] = self._colour_of(tu[:, :, 2])
        if self.grouped:
            state["treasure_team"][which] = self.default_treasure_team
        state["treasure_alive"][which] = True
        state["holding"][which] = -1

    def _colour_of(self, u: np.ndarray) -> np.ndarray:
        return np.minimum((u * self.n_colours).astype(np.int64), self.n_colours - 1)

    # ---- one step ------------------------------------------------------------------------

    def _geometry(self, state: Mapping[str, np.ndarray]):
        pos = state["agent_pos"]
        _, dist = pairwise_delta(pos, np.concatenate([pos, state["treasure_pos"]], axis=1))
        return dist[:, :, : self.n_agents], dist[:, :, self.n_agents :]

    def observe(self, state: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """See :meth:`BatchedScenario.observe`."""
        return self._observe(state, *self._geometry(state))

    def _observe(self, state, dist_aa, dist_at) -> dict[str, np.ndarray]:
        pos, vel = state["agent_pos"], state["agent_vel"]
        B, N = pos.shape[:2]
        C, K = self.n_collectors, self.n_colours
        S = self._static_enc.shape[1]
        rows = np.arange(B)[:, None, None]
        hold_hot = self._colour_hot[state["holding"]]  # [B, C, K], zeros when empty
        feat = np.empty((B, N, 4 + self._enc_width))
        feat[:, :, :2] = pos
        feat[:, :, 2:4] = vel
        feat[:, :, 4 : 4 + S] = self._static_enc
        feat[:, :C, 4 + S :] = hold_hot
        feat[:, C:, 4 + S :] = 0.0
        # Self sorts last, so the first N-1 are the others, nearest first; the stable sort
        # breaks ties by entity index.
        order = np.argsort(dist_aa + self._self_last, axis=2, kind="stable")[:, :, :-1]
        others = feat[rows, order]  # [B, N, N-1, F]
        others[..., :2] -= pos[:, :, None, :]

        tfeat = np.empty((B, self.n_treasures, self._tfeat_width))
        tfeat[:, :, :2] = state["treasure_pos"]
        if self.grouped:
            tfeat[:, :, 2 : 2 + self.n_teams] = self._team_hot[state["treasure_team"]]
        tfeat[:, :, -K:] = self._colour_hot[state["treasure_type"]]
        treasures = tfeat[rows, np.argsort(dist_at, axis=2, kind="stable")]  # [B, N, T, Ft]
        treasures[..., :2] -= pos[:, :, None, :]

        if self.grouped:
            full = np.concatenate(
                [feat, others.reshape(B, N, -1), treasures.reshape(B, N, -1)], axis=2
            )
            return {"collector": full[:, :C], "deposit": full[:, C:]}
        collector = np.concatenate(
            [
                feat[:, :C, :4],
                hold_hot,
                others[:, :C].reshape(B, C, -1),
                treasures[:, :C].reshape(B, C, -1),
            ],
            axis=2,
        )
        deposit = np.concatenate(
            [
                feat[:, C:, :4],
                others[:, C:].reshape(B, N - C, -1),
                treasures[:, C:].reshape(B, N - C, -1),
            ],
            axis=2,
        )
        return {"collector": collector, "deposit": deposit}

    def _rewards(self, state, dist_aa, dist_at):
        C = self.n_collectors
        pos = state["agent_pos"]
        holding = state["holding"]
        d_cd = dist_aa[:, :C, C:]
        d_ct = dist_at[:, :C]
        empty = holding < 0
        can_pick = d_ct < self._touch_ct
        can_pick &= state["treasure_alive"][:, None, :]
        can_pick &= empty[:, :, None]
        if self._multi_team:
            team_ct = self.collector_team[None, :, None] == state["treasure_team"][:, None, :]
            can_pick &= team_ct
        # Where a held colour may go: the collector's team's deposit of that colour.
        accepts = holding[:, :, None] == self.deposit_colour
        if self._multi_team:
            accepts &= self._team_cd
        can_deliver = d_cd < self._touch_cd
        can_deliver &= accepts
        events = can_pick.sum(axis=2) + can_deliver.sum(axis=2)  # [B, C]
        if self._multi_team:
            team_reward = EVENT_REWARD * (events @ self._collector_team_hot)  # [B, n_teams]
            collector_team_r = team_reward[:, self.collector_team]
            deposit_team_r = team_reward[:, self.deposit_team]
        else:
            collector_team_r = deposit_team_r = EVENT_REWARD * events.sum(axis=1, keepdims=True)

        bumps = ((dist_aa[:, :C, :C] < self._touch_cc) & self._same_team_cc).sum(axis=2)
        to_accepting = np.where(accepts, d_cd, np.inf)
        if self.grouped:
            target = team_ct if self._multi_team else self._team_ct
            target = target & state["treasure_alive"][:, None, :]
            to_treasure = np.where(target, d_ct, np.inf).min(axis=2)
        else:
            to_treasure = d_ct.min(axis=2)
        c_dist = np.where(empty, to_treasure, to_accepting.min(axis=2))
        if self.grouped:
            # No target at all (every treasure of the team picked up in the previous step).
            c_dist[np.isinf(c_dist)] = 0.0
        rewards = np.empty((pos.shape[0], self.n_agents))
        rewards[:, :C] = collector_team_r - COLLISION_PENALTY * bumps - SHAPING * c_dist

        to_holder = to_accepting.min(axis=1)  # [B, D]
        if self._multi_team:
            centroid = np.einsum("ct,bck->btk", self._collector_team_hot, pos[:, :C])
            centroid = (centroid / self._team_size[None, :, None])[:, self.deposit_team]
        else:
            centroid = np.add.reduce(pos[:, :C], axis=1, keepdims=True) / C
        off = pos[:, C:] - centroid
        to_centroid = np.sqrt(np.einsum("bdk,bdk->bd", off, off))
        d_dist = np.where(to_holder < np.inf, to_holder, to_centroid)
        rewards[:, C:] = deposit_team_r - SHAPING * d_dist
        return rewards, can_pick, d_cd, accepts

    def _post_step(self, state, can_pick, d_cd, accepts, streams: RandomStreams) -> None:
        alive = state["treasure_alive"]
        respawn = ~alive
        any_respawn = respawn.any()
        holding = state["holding"]
        if can_pick.any():
            claim = first_claims(can_pick.transpose(0, 2, 1))  # [B, T]
            picked = claim >= 0
            b, j = np.nonzero(picked)
            holding = holding.copy()
            holding[b, claim[b, j]] = state["treasure_type"][b, j]
            state["treasure_pos"] = tpos = state["treasure_pos"].copy()
            tpos[picked] = PARKED
            state["treasure_alive"] = alive & ~picked
            # A pickup changes what the collector may deliver.
            accepts = holding[:, :, None] == self.deposit_colour
            if self._multi_team:
                accepts &= self._team_cd
        if any_respawn:
            u = streams.uniform(np.repeat(respawn[:, :, None], 3, axis=2))
            state["treasure_pos"] = np.where(
                respawn[:, :, None],
                -SPAWN_BOUND + 2 * SPAWN_BOUND * u[:, :, :2],
                state["treasure_pos"],
            )
            state["treasure_type"] = np.where(
                respawn, self._colour_of(u[:, :, 2]), state["treasure_type"]
            )
            state["treasure_alive"] = state["treasure_alive"] | respawn
        delivered = ((d_cd < self._touch_cd) & accepts).any(axis=2)
        if delivered.any():
            holding = holding.copy() if holding is state["holding"] else holding
            holding[delivered] = -1
        state["holding"] = holding

    def step(
        self, state: dict[str, np.ndarray], actions: np.ndarray, streams: RandomStreams
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
        """See :meth:`BatchedScenario.step`. Every action is a movement. A world draws 3
        uniforms (x, y, colour) per respawning treasure, in treasure order."""
        state["agent_pos"], state["agent_vel"] = self.physics.step(
            state["agent_pos"], state["agent_vel"], np.asarray(actions)
        )
        dist_aa, dist_at = self._geometry(state)
        obs = self._observe(state, dist_aa, dist_at)
        rewards, can_pick, d_cd, accepts = self._rewards(state, dist_aa, dist_at)
        self._post_step(state, can_pick, d_cd, accepts, streams)
        return state, obs, rewards


@register_scenario
class TreasureCollectionScenario(_TreasureScenario):
    """Cooperative Treasure Collection as a batched scenario (groups ``collector``, ``deposit``).

    State fields (per world): ``agent_pos``, ``agent_vel`` ``(N, 2)`` float64 (collectors then
    deposits); ``treasure_pos`` ``(T, 2)`` float64; ``treasure_type`` ``(T,)`` int64;
    ``treasure_alive`` ``(T,)`` bool; ``holding`` ``(C,)`` int64 (colour held, -1 empty).

    Rewards: a global ``5 * (#touching empty-collector/alive-treasure pairs + #touching
    deposit/collector-holding-its-colour pairs)`` shared by all; collectors lose 5 per other
    collector touched and 0.1 times the distance to the nearest treasure (empty-handed) or to
    the deposit of the held colour; deposits lose 0.1 times the distance to the nearest
    collector holding their colour, else to the collectors' centroid.

    Args:
        n_collectors: number of collectors (MAAC: 6).
        n_deposits: number of deposits, which is also the number of treasure colours; deposit
            ``i`` accepts colour ``i`` (MAAC: 2).
        n_treasures: number of treasures (MAAC: 6).
        episode_length: default steps per episode (MAAC: 100).

    Example:
        >>> import numpy as np
        >>> from envs.streams import RandomStreams
        >>> sc = TreasureCollectionScenario()
        >>> sc.obs_dims
        {'collector': 86, 'deposit': 84}
        >>> state, streams = sc.new_state(4), RandomStreams([0, 1, 2, 3])
        >>> sc.reset_worlds(state, streams)
        >>> state, obs, rew = sc.step(state, np.ones((4, 8), dtype=np.int64), streams)
        >>> obs["collector"].shape, rew.shape
        ((4, 6, 86), (4, 8))
    """

    name = "treasure_collection"
    # The paper reports the collectors' mean return.
    report_group = "collector"
    drawing = "envs.render:draw_treasure_collection"

    def __init__(
        self,
        n_collectors: int = 6,
        n_deposits: int = 2,
        n_treasures: int = 6,
        episode_length: int = 100,
    ) -> None:
        C = check_count("n_collectors", n_collectors)
        D = check_count("n_deposits", n_deposits)
        T = check_count("n_treasures", n_treasures)
        super().__init__(
            collector_team=np.zeros(C, np.int64),
            deposit_team=np.zeros(D, np.int64),
            deposit_colour=np.arange(D),
            treasure_team=np.zeros(T, np.int64),
            n_teams=1,
            n_colours=D,
            grouped=False,
            episode_length=episode_length,
        )


@register_scenario
class GroupedTreasureCollectionScenario(_TreasureScenario):
    """Grouped CTC as a batched scenario (groups ``collector``, ``deposit``).

    Team ``k`` has collectors ``2k, 2k+1``, deposits ``2k`` (colour 0) and ``2k+1`` (colour 1)
    and treasures ``2k, 2k+1``. State fields as CTC plus ``treasure_team`` ``(T,)`` int64.
    Rewards are CTC's restricted to a team: team events only, collisions with own-team
    collectors only, shaping towards the team's nearest *alive* treasure (no shaping term in
    the one step where none of the team's treasures is alive), the team's deposit of the held
    colour, its nearest collector holding the deposit's colour or its collectors' centroid.
    Every agent observes (size 104 for 2 teams): own position, velocity and encoding, the other
    agents nearest first (relative position, velocity, encoding) and the treasures nearest
    first (relative position, team one-hot, colour one-hot); an encoding is [team one-hot,
    deposit-colour one-hot (zeros for collectors), held-colour one-hot (zeros if empty)].
    With T teams (4T agents, 2T treasures) the layout generalizes as it is: an encoding has
    T + 4 entries, an observation 4T (T + 8) + 2T (T + 4) (104 for T = 2, 416 for T = 4).

    Args:
        n_teams: number of teams (the paper: 2).
        episode_length: default steps per episode (100).

    Example:
        >>> sc = GroupedTreasureCollectionScenario()
        >>> sc.obs_dims, sc.agents[:2]
        ({'collector': 104, 'deposit': 104}, ('collector_0', 'collector_1'))
    """

    name = "grouped_treasure_collection"
    # The paper reports the collectors' mean return.
    report_group = "collector"
    drawing = "envs.render:draw_grouped_treasure_collection"

    def __init__(self, n_teams: int = 2, episode_length: int = 100) -> None:
        n_teams = check_count("n_teams", n_teams)
        per_team = np.repeat(np.arange(n_teams), 2)
        super().__init__(
            collector_team=per_team,
            deposit_team=per_team,
            deposit_colour=np.tile([0, 1], n_teams),
            treasure_team=per_team,
            n_teams=n_teams,
            n_colours=2,
            grouped=True,
            episode_length=episode_length,
        )

    def relevance(self, state: Mapping[str, np.ndarray]) -> np.ndarray:
        """An agent's relevant agents are the other agents of its team."""
        team = self._agent_team
        mask = (team[:, None] == team[None, :]) & ~np.eye(len(team), dtype=bool)
        return np.broadcast_to(mask, (state["agent_pos"].shape[0],) + mask.shape).copy()

    def attention_ground_truth(self, observations: Mapping[str, np.ndarray]) -> np.ndarray:
        """:meth:`relevance` from the observations: an agent's encoding, right after its
        position and velocity, starts with its team one-hot."""
        team = np.concatenate(
            [obs[..., 4 : 4 + self.n_teams].argmax(-1) for obs in observations.values()], axis=1
        )  # [S, N]
        rel = team[:, :, None] == team[:, None, :]
        rel &= ~np.eye(team.shape[1], dtype=bool)[None]
        return rel

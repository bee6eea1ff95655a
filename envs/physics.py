"""Batched particle physics of the MAAC authors' multi-agent particle-env fork.

One :class:`ParticlePhysics` object describes a fixed set of bodies (sizes, masses, accelerations,
speed limits, which move and which collide) and advances ``B`` independent worlds at once: every
array carries a leading world axis and an entity axis, and a step is a fixed number of numpy
operations whatever ``B`` and the number of bodies are.

The dynamics are the fork's, quirks included:

* the movement unit vector is multiplied by ``accel`` twice (once when the action is set, once
  when the force is formed), so a move adds ``accel**2 * dt`` to the velocity whatever the mass;
* the contact force between two movable bodies is scaled by the mass ratio
  (``F_a = m_b / m_a * F``, ``F_b = -m_a / m_b * F``);
* collisions use the positions at the start of the step;
* integration is damping, then force, then a rescale to ``max_speed``, then the position update.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

__all__ = ["MOVE_DIRECTIONS", "ParticlePhysics", "pairwise_delta"]

#: Unit vector of each discrete movement action: 0 no-op, 1 +x, 2 -x, 3 +y, 4 -y.
MOVE_DIRECTIONS = np.array(
    [[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], dtype=np.float64
)
MOVE_DIRECTIONS.setflags(write=False)


def pairwise_delta(pos_a: np.ndarray, pos_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Relative positions and distances between two batched sets of points.

    Args:
        pos_a: ``[B, n, 2]`` positions.
        pos_b: ``[B, m, 2]`` positions.

    Returns:
        ``(delta, dist)`` with ``delta[b, i, j] = pos_a[b, i] - pos_b[b, j]`` (``[B, n, m, 2]``)
        and ``dist`` its Euclidean norm (``[B, n, m]``).

    Example:
        >>> import numpy as np
        >>> delta, dist = pairwise_delta(np.zeros((1, 1, 2)), np.array([[[3.0, 4.0]]]))
        >>> float(dist[0, 0, 0])
        5.0
    """
    delta = pos_a[:, :, None, :] - pos_b[:, None, :, :]
    return delta, np.sqrt(np.einsum("...k,...k->...", delta, delta))


def _per_entity(name: str, value, n: int, dtype) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    if arr.ndim == 0:
        arr = np.full(n, arr, dtype=dtype)
    if arr.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got shape {arr.shape}")
    return arr


class ParticlePhysics:
    """The fork's point-mass dynamics for a fixed set of bodies, batched over worlds.

    Args:
        size: radius of each body, ``(E,)``.
        mass: mass of each body, scalar or ``(E,)``.
        accel: acceleration multiplier of each body, scalar or ``(E,)``.
        max_speed: speed limit of each body (``None`` or ``inf`` for none), scalar or ``(E,)``.
        movable: whether each body moves, scalar or ``(E,)`` bool.
        collide: whether each body takes part in contacts, scalar or ``(E,)`` bool.
        dt: time step.
        damping: fraction of the velocity lost each step.
        contact_force: stiffness of the contact force.
        contact_margin: softness ``k`` of the contact penetration ``k * log(1 + exp(-x / k))``.

    Example:
        >>> import numpy as np
        >>> phys = ParticlePhysics(size=[0.05], mass=1.0, accel=1.5, max_speed=1.0,
        ...                        movable=True, collide=False)
        >>> pos, vel = np.zeros((1, 1, 2)), np.zeros((1, 1, 2))
        >>> for _ in range(3):
        ...     pos, vel = phys.step(pos, vel, np.array([[1]]))
        ...     print(round(float(vel[0, 0, 0]), 7))
        0.225
        0.39375
        0.5203125
    """

    def __init__(
        self,
        size: Sequence[float],
        mass=1.0,
        accel=1.5,
        max_speed: Optional[float] = 1.0,
        movable=True,
        collide=True,
        dt: float = 0.1,
        damping: float = 0.25,
        contact_force: float = 100.0,
        contact_margin: float = 1e-3,
    ) -> None:
        size = np.asarray(size, dtype=np.float64)
        if size.ndim != 1:
            raise ValueError(f"size must be one radius per body, got shape {size.shape}")
        n = size.shape[0]
        self.n_bodies = n
        self.size = size
        self.mass = _per_entity("mass", mass, n, np.float64)
        if np.any(self.mass <= 0):
            raise ValueError(f"mass must be positive, got {self.mass}")
        self.accel = _per_entity("accel", accel, n, np.float64)
        self.max_speed = _per_entity(
            "max_speed", np.inf if max_speed is None else max_speed, n, np.float64
        )
        self.movable = _per_entity("movable", movable, n, bool)
        self.collide = _per_entity("collide", collide, n, bool)
        self.dt = float(dt)
        self.damping = float(damping)
        self.contact_force = float(contact_force)
        self.contact_margin = float(contact_margin)

        # Velocity change per step of each action for each body: accel enters twice and the
        # mass cancels (F = m * accel * (accel * u), dv = F / m * dt).
        self._move_dv = (
            (self.mass * self.accel)[:, None, None]
            * (self.accel[:, None, None] * MOVE_DIRECTIONS[None])
            / self.mass[:, None, None]
            * self.dt
        )
        self._move_dv[~self.movable] = 0.0
        self._body_index = np.arange(n)

        # coef[i, j]: factor on the pair force (computed with delta = p_i - p_j) that body i
        # receives; zero on the diagonal, for pairs that do not both collide, and for bodies
        # that do not move.
        both = self.collide[:, None] & self.collide[None, :] & ~np.eye(n, dtype=bool)
        both &= self.movable[:, None] | self.movable[None, :]
        ratio = self.mass[None, :] / self.mass[:, None]
        coef = np.where(self.movable[None, :], ratio, 1.0)
        coef = np.where(both & self.movable[:, None], coef, 0.0)
        self._contact_coef = coef
        self._contact_radius = self.size[:, None] + self.size[None, :]
        # contact_force * k folded into the pair coefficient: F = coef * cf * k * L / d * delta.
        self._contact_scale = coef * (self.contact_force * self.contact_margin)
        self._has_contacts = bool(coef.any())
        self._all_movable = bool(self.movable.all())
        self._limited = bool(np.isfinite(self.max_speed[self.movable]).any())
        # A cheap squared-speed pre-filter, a hair loose so that it never misses a body whose
        # rounded speed exceeds the limit; the exact test follows on the few that pass.
        self._max_speed_sq = np.where(self.movable, self.max_speed**2 * (1.0 - 1e-12), np.inf)
        self._keep = np.where(self.movable, 1.0 - self.damping, 1.0)[None, :, None]
        self._dt_over_mass = (self.dt / self.mass)[None, :, None]
        self._pos_step = (self.dt * self.movable)[None, :, None]

    def contact_forces(self, pos: np.ndarray) -> np.ndarray:
        """Contact force on every body, from the positions ``pos`` (``[B, E, 2]``).

        Coincident bodies (distance 0, where the original divides by zero) exert no force.

        Returns:
            ``[B, E, 2]`` forces (zeros where nothing collides).
        """
        if not self._has_contacts:
            return np.zeros_like(pos)
        delta, dist = pairwise_delta(pos, pos)
        # -(d - r) / k == (r - d) / k exactly; the tiny floor only matters where delta is 0.
        soft = np.logaddexp(0.0, (self._contact_radius - dist) / self.contact_margin)
        scale = self._contact_scale * soft / np.maximum(dist, 1e-300)
        return np.einsum("bij,bijk->bik", scale, delta)

    def step(
        self, pos: np.ndarray, vel: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance every world by one time step.

        Args:
            pos: ``[B, E, 2]`` float64 positions at the start of the step.
            vel: ``[B, E, 2]`` float64 velocities.
            actions: ``[B, E]`` integer movement actions in ``0..4`` (ignored for bodies that
                do not move).

        Returns:
            ``(new_pos, new_vel)``, new arrays; the inputs are not modified.
        """
        vel = vel * self._keep
        vel += self._move_dv[self._body_index, actions]
        if self._has_contacts:
            vel += self.contact_forces(pos) * self._dt_over_mass
        if self._limited:
            speed_sq = np.einsum("...k,...k->...", vel, vel)
            fast = speed_sq > self._max_speed_sq
            if fast.any():
                speed = np.sqrt(speed_sq)
                over = speed > self.max_speed
                # v / |v| * max_speed, the fork's formula, only where over the limit.
                safe = np.where(over, speed, 1.0)[..., None]
                vel = np.where(over[..., None], vel / safe * self.max_speed[None, :, None], vel)
        if self._all_movable:
            return pos + vel * self.dt, vel
        return pos + vel * self._pos_step, vel

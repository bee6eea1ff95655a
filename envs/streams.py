"""One independent random stream per world, served with vectorized draws.

A batched step must not do Python work per world, yet each world's random numbers must come from
its own seeded generator so that world ``k`` behaves the same whether it is stepped alone or in a
batch. :class:`RandomStreams` reconciles the two: world ``k`` owns a ``numpy.random.Generator``
whose uniform doubles form one sequence (``rng.random(n)`` then ``rng.random(m)`` yields the same
numbers as ``rng.random(n + m)``); every draw of world ``k`` takes the next numbers of that
sequence. The numbers are pre-drawn in blocks into a ``[B, width]`` buffer with a per-world cursor,
so a draw for all worlds is a few array operations; refilling a world's block is the only per-world
Python work and happens once every ``block_size`` numbers that world consumes. Blocks only change
when the numbers are generated, never which numbers a world gets, so the values world ``k``
receives depend only on its seed and on how many numbers it asked for before.
"""

from __future__ import annotations

from typing import Optional, Sequence, Union

import numpy as np

__all__ = ["RandomStreams"]

SeedLike = Union[None, int, np.random.SeedSequence]


class RandomStreams:
    """Per-world random generators with vectorized uniform draws.

    Args:
        seeds: one seed per world (``None`` draws fresh OS entropy for that world); the number of
            worlds ``B`` is ``len(seeds)``.
        block_size: how many uniforms a world pre-draws at a time (larger: fewer refills, more
            memory, ``8 * B * 2 * block_size`` bytes).

    Example:
        >>> import numpy as np
        >>> batch = RandomStreams([10, 11])
        >>> alone = RandomStreams([11])
        >>> both = batch.uniform(np.array([[True, True], [True, False]]))
        >>> bool(both[1, 0] == alone.uniform(np.ones((1, 1), bool))[0, 0])
        True
    """

    def __init__(self, seeds: Sequence[SeedLike], block_size: int = 1024) -> None:
        seeds = list(seeds)
        if not seeds:
            raise ValueError("RandomStreams needs at least one world (seeds is empty)")
        if int(block_size) < 1:
            raise ValueError(f"block_size must be >= 1, got {block_size}")
        self.block_size = int(block_size)
        self.n_worlds = len(seeds)
        self._gens: list[np.random.Generator] = [None] * self.n_worlds  # type: ignore[list-item]
        self._buf = np.empty((self.n_worlds, 2 * self.block_size), dtype=np.float64)
        self._cursor = np.zeros(self.n_worlds, dtype=np.int64)
        self._end = np.zeros(self.n_worlds, dtype=np.int64)
        self._rows = np.arange(self.n_worlds)
        self.reseed(seeds)

    def reseed(self, seeds: Sequence[SeedLike], worlds: Optional[Sequence[int]] = None) -> None:
        """Restart the streams of some worlds from new seeds.

        Args:
            seeds: one seed per selected world.
            worlds: indices of the worlds to reseed (default: all, in order).
        """
        worlds = list(range(self.n_worlds)) if worlds is None else [int(w) for w in worlds]
        seeds = list(seeds)
        if len(seeds) != len(worlds):
            raise ValueError(f"got {len(seeds)} seeds for {len(worlds)} worlds")
        for w, s in zip(worlds, seeds):
            if not 0 <= w < self.n_worlds:
                raise ValueError(f"world index {w} out of range for {self.n_worlds} worlds")
            if isinstance(s, (bool, np.bool_)) or not (
                s is None or isinstance(s, (int, np.integer, np.random.SeedSequence))
            ):
                raise ValueError(f"seed must be an int, a SeedSequence or None, got {s!r}")
            self._gens[w] = np.random.default_rng(s)
            self._buf[w, : self.block_size] = self._gens[w].random(self.block_size)
            self._cursor[w] = 0
            self._end[w] = self.block_size

    def generator(self, world: int) -> np.random.Generator:
        """The generator behind world ``world``'s stream (drawing from it directly skips the
        buffered numbers and so changes the stream)."""
        return self._gens[world]

    def _ensure(self, need: np.ndarray) -> None:
        short = np.flatnonzero(self._end - self._cursor < need)
        for w in short:
            left = int(self._end[w] - self._cursor[w])
            blocks = -(-(int(need[w]) - left) // self.block_size)
            width = left + blocks * self.block_size
            if width > self._buf.shape[1]:
                grown = np.empty((self.n_worlds, width), dtype=np.float64)
                grown[:, : self._buf.shape[1]] = self._buf
                self._buf = grown
            self._buf[w, :left] = self._buf[w, self._cursor[w] : self._end[w]]
            self._buf[w, left:width] = self._gens[w].random(blocks * self.block_size)
            self._cursor[w] = 0
            self._end[w] = width

    def uniform(self, mask: np.ndarray) -> np.ndarray:
        """Draw uniforms in ``[0, 1)`` where ``mask`` is True.

        World ``b`` receives the next ``mask[b].sum()`` numbers of its own stream, placed at its
        True entries in row-major order.

        Args:
            mask: ``[B, ...]`` bool, which entries need a number.

        Returns:
            float64 array of ``mask``'s shape; entries where ``mask`` is False are 0.
        """
        mask = np.asarray(mask, dtype=bool)
        if mask.ndim < 1 or mask.shape[0] != self.n_worlds:
            raise ValueError(
                f"mask must have a leading axis of {self.n_worlds} worlds, got shape {mask.shape}"
            )
        flat = mask.reshape(self.n_worlds, -1)
        if flat.shape[1] == 0:
            return np.zeros(mask.shape)
        count = flat.sum(axis=1)
        self._ensure(count)
        offset = self._cursor[:, None] + np.cumsum(flat, axis=1) - 1
        out = np.where(flat, self._buf[self._rows[:, None], np.maximum(offset, 0)], 0.0)
        self._cursor += count
        return out.reshape(mask.shape)

    def uniform_rows(self, worlds: np.ndarray, n: int) -> np.ndarray:
        """``n`` uniforms for each selected world (``worlds``: ``[B]`` bool); ``[B, n]``, zeros
        in the rows of unselected worlds."""
        worlds = np.asarray(worlds, dtype=bool)
        return self.uniform(np.broadcast_to(worlds[:, None], (self.n_worlds, n)))

    # ---- checkpointing ------------------------------------------------------------------

    def state_dict(self) -> dict:
        """A deep copy of every world's stream (generator state, pre-drawn numbers, cursor).

        Loading it with :meth:`load_state_dict` makes the following draws repeat exactly, which
        is what resuming a run from a checkpoint needs.
        """
        return {
            "generators": [g.bit_generator.state for g in self._gens],
            "buffer": self._buf.copy(),
            "cursor": self._cursor.copy(),
            "end": self._end.copy(),
            "block_size": self.block_size,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore the streams saved by :meth:`state_dict` (same number of worlds)."""
        gens = state["generators"]
        buf = np.array(state["buffer"], dtype=np.float64, copy=True)
        if len(gens) != self.n_worlds or buf.ndim != 2 or buf.shape[0] != self.n_worlds:
            raise ValueError(
                f"state holds {len(gens)} worlds' streams, these streams have {self.n_worlds}"
            )
        for g, saved in zip(self._gens, gens):
            kind = g.bit_generator.state["bit_generator"]
            if kind != saved["bit_generator"]:
                raise ValueError(
                    f"state was saved from a {saved['bit_generator']} generator, not a {kind}"
                )
            g.bit_generator.state = saved
        self._buf = buf
        self._cursor = np.array(state["cursor"], dtype=np.int64, copy=True)
        self._end = np.array(state["end"], dtype=np.int64, copy=True)
        self.block_size = int(state["block_size"])

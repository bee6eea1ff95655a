"""Replay storage in checkpoints: only the rows written since the previous checkpoint.

A replay buffer at MAAC's 10⁶ transitions is GBs (CTC: 5.2 GiB), and a checkpoint every few
thousand updates adds a small fraction of it. :class:`ReplayCheckpointer` writes, at each
checkpoint, one *chunk* file with the rows written since the previous checkpoint (the rows of
transitions ``[t_prev, t_now)``, wrapping around the ring) and returns a small description of
the buffer: its chunks, in order, plus the sampler's, writer's and transforms' states. Loading
replays the chunks into one preallocated storage, later rows over earlier ones, so memory peaks
at the buffer plus one chunk, and a checkpoint costs time and disk in proportion to the
checkpoint interval, not to the capacity. Chunks no checkpoint needs any more (all their rows
overwritten, and not named by the previous checkpoint either) are deleted.

Chunk files are written and synced before the checkpoint that names them, carry their SHA-256
in that checkpoint, and are read with ``weights_only=True``. A save is a transaction: its chunks
count only once :meth:`ReplayCheckpointer.commit` is called (after the checkpoint naming them
is published); :meth:`ReplayCheckpointer.discard` deletes them when that checkpoint failed.

Example:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    >>> d = tempfile.mkdtemp()
    >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(6), batch_size=2)
    >>> saver = ReplayCheckpointer(d)
    >>> _ = rb.extend(TensorDict({"x": torch.arange(4.0)}, batch_size=[4]))
    >>> saver.commit(saver.save(rb, written=4))
    >>> _ = rb.extend(TensorDict({"x": torch.arange(4.0, 8.0)}, batch_size=[4]))
    >>> state = saver.save(rb, written=8)
    >>> saver.commit(state)
    >>> [c["count"] for c in state["chunks"]]  # 4 rows, then the 4 new ones
    [4, 4]
    >>> fresh = TensorDictReplayBuffer(storage=LazyTensorStorage(6), batch_size=2)
    >>> ReplayCheckpointer(d).load(fresh, state)
    >>> fresh.storage[:6]["x"].tolist()
    [6.0, 7.0, 2.0, 3.0, 4.0, 5.0]
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Mapping

import torch
from tensordict import TensorDict

from .checkpoint import CheckpointError, file_sha256, safe_load, torch_bytes, write_new_file

__all__ = ["ReplayCheckpointer"]

CHUNK_DIR = "buffer"
# Rows go to files of at most this many bytes, so that loading peaks at the buffer plus one.
MAX_CHUNK_BYTES = 256 * 1024**2


class ReplayCheckpointer:
    """Saves and restores a TorchRL replay buffer's storage as chunks of new rows.

    Args:
        run_dir (str): the run directory; chunks go to ``<run_dir>/buffer/``.
    """

    def __init__(self, run_dir: str) -> None:
        self.run_dir = run_dir
        self.chunk_dir = os.path.join(run_dir, CHUNK_DIR)
        self.chunks: list[dict] = []  # the chunks the latest save or load describes, in order
        self.written = 0  # transitions written to the buffer at that save or load

    # ------------------------------------------------------------------ save
    def save(self, buffer, written: int) -> dict:
        """Writes the rows of transitions ``[self.written, written)``; returns the description.

        Args:
            buffer: a TorchRL replay buffer with a tensor storage.
            written (int): transitions written to ``buffer`` so far (all time).
        """
        state = buffer.state_dict()
        storage = state["_storage"]
        capacity = int(buffer.storage.max_size)
        if written < self.written:
            raise ValueError(f"written={written} is behind the last checkpoint's {self.written}")
        new: list[dict] = []
        if storage.get("initialized") and written > self.written:
            first = max(self.written, written - capacity)  # older rows are overwritten anyway
            row_bytes = sum(
                t[0].numel() * t.element_size() for t in buffer.storage._storage.values(True, True)
            )
            step = max(1, MAX_CHUNK_BYTES // max(row_bytes, 1))
            try:
                for start in range(first, written, step):
                    stop = min(start + step, written)
                    new.append(self._write_chunk(buffer, start, stop, capacity))
            except BaseException:
                self._remove(new)
                raise
        # A chunk whose every row has been overwritten since is needed by no later state.
        chunks = [c for c in self.chunks + new if c["stop"] > written - capacity]
        rest = {k: v for k, v in state.items() if k != "_storage"}
        # transforms' copies of what the storage holds (the reward rings) are rebuilt on load
        derived = [f"transforms.{j}.{name}" for j, name in _derived_entries(buffer)]
        if derived and isinstance(rest.get("_transforms"), Mapping):
            rest["_transforms"] = {k: v for k, v in rest["_transforms"].items() if k not in derived}
        return {
            "capacity": capacity,
            "written": written,
            "length": int(storage.get("_len", 0)),
            "initialized": bool(storage.get("initialized")),
            "chunks": [dict(c) for c in chunks],
            "rest": rest,
        }

    def commit(self, state: Mapping) -> None:
        """Makes a :meth:`save` the base of the next one (its checkpoint was published)."""
        self.chunks = [dict(c) for c in state["chunks"]]
        self.written = int(state["written"])

    def discard(self, state: Mapping) -> None:
        """Deletes the chunks a :meth:`save` wrote, whose checkpoint was not published."""
        known = {c["file"] for c in self.chunks}
        self._remove([c for c in state["chunks"] if c["file"] not in known])

    def _remove(self, chunks: Iterable[Mapping]) -> None:
        for c in chunks:
            try:
                os.remove(os.path.join(self.run_dir, c["file"]))
            except OSError:
                pass

    def _write_chunk(self, buffer, start: int, stop: int, capacity: int) -> dict:
        rows = torch.arange(start, stop) % capacity
        data = buffer.storage._storage[rows]  # a gather: a copy of the new rows only
        name = f"rows_{start:012d}_{stop:012d}.pt"
        path = os.path.join(self.chunk_dir, name)
        # in memory first (at most MAX_CHUNK_BYTES): its size is known if the disk is full
        payload = torch_bytes(data.to_dict())
        del data
        write_new_file(path, payload)
        sha = hashlib.sha256(payload).hexdigest()
        return {
            "file": f"{CHUNK_DIR}/{name}",
            "start": start,
            "stop": stop,
            "count": stop - start,
            "sha256": sha,
        }

    def collect_garbage(self, keep: Iterable[Mapping]) -> None:
        """Deletes the chunk files (and temporary files) none of the given descriptions names."""
        names = {os.path.basename(c["file"]) for state in keep for c in state.get("chunks", [])}
        if not os.path.isdir(self.chunk_dir):
            return
        for name in os.listdir(self.chunk_dir):
            if (name.endswith(".pt") or ".pt.tmp." in name) and name not in names:
                try:
                    os.remove(os.path.join(self.chunk_dir, name))
                except OSError:
                    pass

    # ------------------------------------------------------------------ load
    def load(self, buffer, state: Mapping) -> None:
        """Restores ``buffer`` (fresh, same capacity) to the state :meth:`save` described."""
        capacity = int(buffer.storage.max_size)
        if capacity != state["capacity"]:
            raise CheckpointError(
                f"the checkpoint's replay buffer holds {state['capacity']} transitions, this "
                f"run's {capacity}"
            )
        if state["initialized"]:
            if not state["chunks"]:
                raise CheckpointError("the checkpoint names a filled replay buffer but no rows")
            for chunk in state["chunks"]:
                # straight into the storage (allocated once, at full capacity, by the first
                # write), later rows over earlier ones: memory peaks at the buffer plus a chunk
                rows = TensorDict(self._read_chunk(chunk), batch_size=[chunk["count"]])
                buffer.storage.set(torch.arange(chunk["start"], chunk["stop"]) % capacity, rows)
                del rows
        # the storage's tensors are in place already: an empty storage state only sets
        # its flags, then the sampler, writer and transforms load as usual
        storage_state = {"_storage": {}, "initialized": state["initialized"], "_len": 0}
        if state["initialized"]:
            storage_state["_len"] = state["length"]
        rest = dict(state["rest"])
        if state["initialized"] and isinstance(rest.get("_transforms"), Mapping):
            rest["_transforms"] = dict(rest["_transforms"])
            for j, transform in enumerate(_transforms(buffer)):
                if hasattr(transform, "derived_state_from_storage"):
                    # its counters first (they say which rows are filled), then the rings
                    prefix = f"transforms.{j}."
                    own = {
                        k[len(prefix) :]: v
                        for k, v in rest["_transforms"].items()
                        if k.startswith(prefix)
                    }
                    transform._filled.copy_(own["_filled"])
                    for name, value in transform.derived_state_from_storage(buffer.storage).items():
                        rest["_transforms"][prefix + name] = value
        buffer.load_state_dict({**rest, "_storage": storage_state})
        self.commit(state)

    def _read_chunk(self, chunk: Mapping) -> dict:
        path = os.path.join(self.run_dir, chunk["file"])
        if not os.path.isfile(path):
            raise CheckpointError(f"replay chunk {path!r} that the checkpoint names is missing")
        if file_sha256(path) != chunk["sha256"]:
            raise CheckpointError(f"replay chunk {path!r} does not match its SHA-256 digest")
        return safe_load(path, what=f"replay chunk {path!r}")


def _transforms(buffer) -> list:
    transform = getattr(buffer, "_transform", None)
    if transform is None:
        return []
    return list(getattr(transform, "transforms", [transform]))


def _derived_entries(buffer) -> list[tuple[int, str]]:
    out = []
    for j, transform in enumerate(_transforms(buffer)):
        for name in getattr(transform, "storage_derived_state", lambda: [])():
            out.append((j, name))
    return out

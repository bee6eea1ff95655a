"""A run's checkpoints as TorchRL checkpoints (:mod:`torchrl.checkpoint`), verified and rotated.

:class:`RunCheckpoint` registers the run's components on one :class:`~torchrl.checkpoint.Checkpoint`
and saves it through a :class:`~torchrl.checkpoint.CheckpointRotation` into
``<run dir>/checkpoints/checkpoint-<episodes>`` (the newest two kept). What TorchRL's pieces
do not give, and a multi-day run needs, is added here:

* **digests**: every component is written by :class:`DigestedTorchAdapter`, a
  :class:`~torchrl.checkpoint.CheckpointAdapter` that stores a SHA-256 beside its payload and
  refuses a payload that does not match it (TorchRL's manifest has no digests);
* **the previous checkpoint when the newest is damaged**: :meth:`RunCheckpoint.load` tries the
  newest, then the one before, and sets a damaged one aside (``damaged-checkpoint-*``);
* **one configuration**: a checkpoint of another configuration (its fingerprint) or of an older
  format of this project is refused in one line;
* **no stage left behind**: the stage and backup folders a SIGKILL leaves inside the rotation are
  removed when a run opens its checkpoints;
* **a full disk is one line**: :class:`~.checkpoint.DiskFullError` names the file and the space
  needed, the stage folder is removed (by :meth:`Checkpoint.save`) and nothing is published.

The replay buffer is not copied into each checkpoint (a fresh stage folder each time would
rewrite GBs): its component's state is the description that :class:`~.replay_store.
ReplayCheckpointer` returns after writing the rows new since the previous checkpoint into the
run's own chunk store, ``<run dir>/buffer/``, with their digests; a save's chunks are committed
once its checkpoint is published and deleted when it is not.

The process-global random state (:class:`~torchrl.checkpoint.GlobalRNGState`) is read back by
:meth:`RunCheckpoint.load` but applied by the caller when it chooses (the trainer does so after
building its collector, whose construction resets the env), never during the load.

Example:
    >>> import tempfile, torch
    >>> net = torch.nn.Linear(2, 1)
    >>> d = tempfile.mkdtemp()
    >>> ckpt = RunCheckpoint(d, {"net": net}, fingerprint="abc")
    >>> path = ckpt.save(step=12, metadata={"episodes": 12})
    >>> fresh = torch.nn.Linear(2, 1)
    >>> loaded = RunCheckpoint(d, {"net": fresh}, fingerprint="abc").load()
    >>> loaded.step, torch.equal(fresh.weight, net.weight)
    (12, True)
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from torchrl.checkpoint import (
    Checkpoint,
    CheckpointAdapter,
    CheckpointRotation,
    GlobalRNGState,
)
from torchrl.checkpoint import CheckpointError as TorchRLCheckpointError

from .checkpoint import (
    CheckpointError,
    DiskFullError,
    ForeignCheckpointError,
    file_sha256,
    from_plain,
    safe_load,
    to_plain,
    torch_bytes,
    write_new_file,
)

__all__ = ["CHECKPOINT_DIR", "FORMAT", "DigestedTorchAdapter", "LoadedCheckpoint", "RunCheckpoint"]

#: where a run's checkpoints live inside its directory
CHECKPOINT_DIR = "checkpoints"
#: the format of this project's checkpoints, in their manifest's metadata
FORMAT = "torchrl_sparse_attn.run_checkpoint.v3"
#: the manifest of the format before this one (a JSON file ``checkpoint.pt`` in the run)
_OLD_FORMAT = "torchrl_sparse_attn.checkpoint.v2"
_PAYLOAD = "state.pt"
_DIGEST = "state.sha256"


class DigestedTorchAdapter(CheckpointAdapter):
    """Saves ``component.state_dict()`` with ``torch.save`` and its SHA-256; loads it verified.

    The state may hold numpy arrays (random-stream states): they are stored as tagged tensors
    (:func:`~.checkpoint.to_plain`), so that the payload loads with ``weights_only=True``.
    """

    adapter_id = "torchrl_sparse_attn.digested_torch"

    def save(self, component: Any, path: Path, *, args, kwargs) -> None:
        del args, kwargs
        data = torch_bytes(to_plain(component.state_dict()))
        write_new_file(str(path / _PAYLOAD), data)
        write_new_file(str(path / _DIGEST), hashlib.sha256(data).hexdigest().encode())

    def load(self, component: Any, path: Path, *, map_location, tensor_load_kwargs, args, kwargs):
        del tensor_load_kwargs, args, kwargs
        payload = path / _PAYLOAD
        try:
            expected = (path / _DIGEST).read_text().strip()
        except OSError as err:
            raise CheckpointError(f"{path} has no digest ({err})") from None
        if not payload.is_file() or file_sha256(str(payload)) != expected:
            raise CheckpointError(f"{payload} is missing or does not match its SHA-256 digest")
        state = safe_load(str(payload), map_location=map_location or "cpu", what=str(payload))
        component.load_state_dict(from_plain(state))


class _Captured:
    """A component whose saved state is kept on load instead of being applied."""

    def __init__(self, live: Any) -> None:
        self.live = live
        self.state: Any = None

    def state_dict(self) -> Any:
        return self.live.state_dict()

    def load_state_dict(self, state: Any) -> None:
        self.state = state


@dataclasses.dataclass
class LoadedCheckpoint:
    """What :meth:`RunCheckpoint.load` read: where, its step and metadata, the RNG to apply."""

    path: Path
    step: int
    metadata: dict
    rng_state: Any

    def apply_rng(self) -> None:
        """Sets the process-global random state (Python, NumPy, torch) the checkpoint holds."""
        GlobalRNGState().load_state_dict(self.rng_state)


class RunCheckpoint:
    """The rotated, verified TorchRL checkpoints of one run directory.

    Args:
        run_dir (str): the run directory; checkpoints go to ``<run_dir>/checkpoints/``.
        components (Mapping[str, Any]): named objects with ``state_dict`` / ``load_state_dict``.

    Keyword Args:
        fingerprint (str): identifies the run's configuration; a checkpoint with another one
            is refused.
        config (Mapping, optional): the run's resolved config, saved as the ``config``
            component (plain JSON, readable by :func:`torchrl.checkpoint.resume_config`).
        keep_last (int): checkpoints kept. Defaults to ``2`` (the newest and its fallback).
        on_saved (callable, optional): called with the published path after each save.
        on_failed (callable, optional): called (no argument) when a save did not publish.
    """

    def __init__(
        self,
        run_dir: str,
        components: Mapping[str, Any],
        *,
        fingerprint: str,
        config: Mapping | None = None,
        keep_last: int = 2,
        on_saved: Callable[[Path], None] | None = None,
        on_failed: Callable[[], None] | None = None,
    ) -> None:
        self.run_dir = run_dir
        self.directory = Path(run_dir) / CHECKPOINT_DIR
        self.fingerprint = fingerprint
        self._on_saved = on_saved
        self._on_failed = on_failed
        adapter = DigestedTorchAdapter()
        self.checkpoint = Checkpoint(format="directory")
        for name, component in components.items():
            self.checkpoint.register(name, component, adapter=adapter)
        self._rng = _Captured(GlobalRNGState())
        self.checkpoint.register("rng", self._rng, adapter=adapter)
        if config is not None:
            self.checkpoint.register("config", dict(config))
        self.rotation = CheckpointRotation(self.directory, keep_last=keep_last)
        self.clean_stale()

    # ------------------------------------------------------------------ housekeeping
    def clean_stale(self) -> None:
        """Removes what an interrupted save leaves: stage, backup and archive folders."""
        if not self.directory.is_dir():
            return
        for entry in self.directory.iterdir():
            if entry.name.startswith(".") and any(
                marker in entry.name for marker in (".stage-", ".backup-", ".archive-")
            ):
                shutil.rmtree(entry, ignore_errors=True) if entry.is_dir() else entry.unlink()

    def checkpoints(self) -> list[Path]:
        """The published checkpoints, newest first."""
        return list(reversed(self.rotation.checkpoints()))

    def latest(self) -> Path | None:
        """The newest published checkpoint, or ``None``."""
        found = self.checkpoints()
        return found[0] if found else None

    # ------------------------------------------------------------------ save
    def save(self, *, step: int, metadata: Mapping[str, Any] | None = None) -> Path:
        """Saves every component as ``checkpoint-<step>``; returns its path.

        Raises:
            DiskFullError: the disk is full (nothing published, no stage left).
        """
        meta = {"format": FORMAT, "fingerprint": self.fingerprint, **dict(metadata or {})}
        try:
            path = self.rotation.save(self.checkpoint, step=int(step), metadata=meta)
        except BaseException as err:
            if self._on_failed is not None:
                self._on_failed()
            if isinstance(err, DiskFullError):  # name the checkpoint, not its stage folder
                raise DiskFullError(str(self.directory / f"checkpoint-{step:012d}"), err.needed)
            raise
        if self._on_saved is not None:
            self._on_saved(path)
        return path

    def component_state(self, path: Path, name: str) -> Any:
        """The saved state of component ``name`` in checkpoint ``path`` (verified)."""
        record = Checkpoint.manifest(path)["components"][name]
        holder = _Captured(None)
        DigestedTorchAdapter().load(
            holder,
            path / record["path"],
            map_location="cpu",
            tensor_load_kwargs={},
            args=(),
            kwargs={},
        )
        return holder.state

    # ------------------------------------------------------------------ load
    def _check_manifest(self, path: Path) -> dict:
        metadata = Checkpoint.manifest(path).get("metadata", {})
        if metadata.get("format") != FORMAT:
            raise ForeignCheckpointError(
                f"checkpoint {path} is in format {metadata.get('format')!r}, this version "
                f"reads {FORMAT!r}: resume it with the version that wrote it, or start a new run"
            )
        if metadata.get("fingerprint") != self.fingerprint:
            raise ForeignCheckpointError(
                f"checkpoint {path} was written by a different configuration (fingerprint "
                f"{metadata.get('fingerprint')}, this run {self.fingerprint}); resume with the "
                "same config or start a new run"
            )
        return metadata

    def _refuse_old_format(self) -> None:
        old = os.path.join(self.run_dir, "checkpoint.pt")
        if os.path.isfile(old) and self.latest() is None:
            raise ForeignCheckpointError(
                f"{old} is a checkpoint in this project's earlier format {_OLD_FORMAT!r}, which "
                f"this version does not read (it writes {FORMAT!r} under {CHECKPOINT_DIR}/): "
                "resume that run with the commit that started it, or start a new run"
            )

    def load(self) -> LoadedCheckpoint:
        """Restores every component from the newest intact checkpoint.

        A damaged newest checkpoint is set aside with a warning and the one before is used.

        Raises:
            ForeignCheckpointError: the checkpoint is of another configuration or format.
            CheckpointError: no checkpoint, or none intact.
        """
        self._refuse_old_format()
        candidates = self.checkpoints()
        if not candidates:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        names = set(self.checkpoint.components) - {"config"}
        failures: list[str] = []
        set_aside: list[str] = []
        for path in candidates:
            metadata = self._check_manifest(path)
            try:
                self.checkpoint.load(path, components=names)
            except (CheckpointError, TorchRLCheckpointError, OSError) as err:
                failures.append(f"{path.name}: {str(err).splitlines()[0]}")
                aside = path.with_name(f"damaged-{path.name}")
                n = 1
                while aside.exists():  # set aside before, at the same step: keep both
                    n += 1
                    aside = path.with_name(f"damaged-{path.name}.{n}")
                os.replace(path, aside)
                set_aside.append(
                    f"checkpoint {path} is damaged ({failures[-1]}); set aside as {aside.name}"
                )
                continue
            if set_aside:  # one warning, once an intact one is found: the resume goes on
                warnings.warn("; ".join(set_aside) + f"; resuming from {path.name}, the one before")
            step = int(path.name.rsplit("-", 1)[1])
            return LoadedCheckpoint(path, step, dict(metadata), self._rng.state)
        raise CheckpointError(f"no intact checkpoint in {self.directory}: {'; '.join(failures)}")

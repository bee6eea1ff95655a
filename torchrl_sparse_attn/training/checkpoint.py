"""Safe reading and atomic writing of a run's files, and the errors they raise.

Every file of a run directory (checkpoints, replay chunks, ``final_model.pt``, attention
snapshots) is read through :func:`safe_load` (tensors and plain data only, no code run) and
written through :func:`atomic_write_bytes` or :func:`write_new_file` (a reader sees the old
content or the new one, never half; a full disk is one :class:`DiskFullError` naming the path
and the space needed, with no temporary file left behind). The checkpoints themselves are
TorchRL checkpoints (:mod:`torchrl.checkpoint`), assembled in :mod:`.run_checkpoint`.

Example:
    >>> import tempfile, os, torch
    >>> d = tempfile.mkdtemp()
    >>> path = os.path.join(d, "weights.pt")
    >>> write_new_file(path, torch_bytes({"weights": torch.ones(2)}))
    >>> safe_load(path)["weights"]
    tensor([1., 1.])
"""

from __future__ import annotations

import errno
import hashlib
import io
import os
import pickle
import shutil
from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDictBase

__all__ = [
    "CheckpointError",
    "DiskFullError",
    "ForeignCheckpointError",
    "atomic_write_bytes",
    "config_fingerprint",
    "file_sha256",
    "from_plain",
    "safe_load",
    "to_plain",
    "torch_bytes",
    "write_new_file",
]


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: missing, truncated, corrupt, or from another config."""


class ForeignCheckpointError(CheckpointError):
    """An intact checkpoint written by a different configuration, or in another format."""


class DiskFullError(CheckpointError):
    """A file of the run could not be written: the disk has less space than it needs.

    Args:
        path (str): the file that was being written.
        needed (int): its size in bytes.
    """

    def __init__(self, path: str, needed: int) -> None:
        self.path = path
        self.needed = needed
        directory = os.path.dirname(os.path.abspath(path))
        while not os.path.isdir(directory) and directory != os.path.dirname(directory):
            directory = os.path.dirname(directory)
        self.free = shutil.disk_usage(directory).free
        super().__init__(
            f"no space left on the disk to write {path} ({_mib(needed)} needed, "
            f"{_mib(self.free)} free): free some space, or give the run another directory; "
            "nothing was lost, the run resumes exactly from its previous checkpoint"
        )


def _mib(n: int) -> str:
    return f"{n / 2**20:.1f} MiB"


def _is_disk_full(err: BaseException, path: str, needed: int) -> bool:
    if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    # torch.save to a file reports a short write as "[enforce fail ...] unexpected pos"
    directory = os.path.dirname(os.path.abspath(path))
    try:
        return shutil.disk_usage(directory).free < needed
    except OSError:
        return False


def torch_bytes(obj: Any) -> bytes:
    """``torch.save(obj)`` into memory: its size is known before anything is written."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def write_new_file(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` through a synced temporary file renamed into place.

    Raises:
        DiskFullError: the disk has no room for ``data``; the temporary file is removed.
    """
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        try:
            os.remove(tmp)
        except OSError:
            pass
        if isinstance(err, Exception) and _is_disk_full(err, path, len(data)):
            raise DiskFullError(path, len(data)) from None
        raise
    _fsync_dir(directory)


def config_fingerprint(config: Any) -> str:
    """A short digest of a configuration (any object with a stable ``repr``, or a YAML string)."""
    return hashlib.sha256(str(config).encode()).hexdigest()[:16]


def _fsync_dir(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see either the old or the new content."""
    write_new_file(path, data)


def file_sha256(path: str) -> str:
    """The SHA-256 hex digest of a file, read in blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def safe_load(path: str, *, map_location: Any = "cpu", what: str | None = None) -> Any:
    """``torch.load`` with ``weights_only=True``: tensors and plain data only, no code run.

    Every file of a run directory (checkpoints, ``final_model.pt``, attention snapshots) is
    read through here, so opening someone else's run cannot execute what its pickle hides.

    Raises:
        CheckpointError: the file holds anything else (an object of some class: it may come
            from an older version of this project, or not from it at all), or is damaged.
    """
    what = what or repr(path)
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        names = _unsafe_globals(path)
        raise CheckpointError(
            f"{what} holds objects other than tensors and plain data ({', '.join(names) or err})"
            ": refused, since loading it could run code. Files written by this version hold "
            "none; one from an older version must be rewritten by that version"
        ) from None
    except Exception as err:  # torch raises several types for a damaged zip
        raise CheckpointError(f"{what} is truncated or corrupt and cannot be read ({err})") from err


def _unsafe_globals(path: str) -> list[str]:
    try:
        return list(torch.serialization.get_unsafe_globals_in_checkpoint(path))
    except Exception:  # a damaged archive: the caller's message stands alone
        return []


_NDARRAY = "__numpy_ndarray__"


def to_plain(obj: Any) -> Any:
    """``obj`` with every numpy array or scalar replaced by a tagged tensor (safe to load).

    Random-stream states (numpy's, the environments') hold numpy arrays, which
    ``weights_only`` loading refuses; :func:`from_plain` turns the tags back into arrays.
    """
    import numpy as np

    if isinstance(obj, (torch.Tensor, TensorDictBase)):
        return obj
    if isinstance(obj, (np.ndarray, np.generic)):
        arr = np.asarray(obj)
        return {_NDARRAY: torch.from_numpy(arr.copy()), "shape": list(arr.shape)}
    if isinstance(obj, Mapping):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        out = [to_plain(v) for v in obj]
        return tuple(out) if isinstance(obj, tuple) else out
    return obj


def from_plain(obj: Any) -> Any:
    """Undo :func:`to_plain`."""
    if isinstance(obj, (torch.Tensor, TensorDictBase)):
        return obj
    if isinstance(obj, Mapping):
        if _NDARRAY in obj:
            return obj[_NDARRAY].numpy().reshape(obj["shape"])
        return {k: from_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        out = [from_plain(v) for v in obj]
        return tuple(out) if isinstance(obj, tuple) else out
    return obj

"""Atomic, verified checkpoints.

A checkpoint is two files: the payload, written by ``torch.save`` straight to disk (no in-memory
copy, which matters for a replay buffer of several GB) under a name that carries its SHA-256
digest, and a small JSON manifest at the checkpoint's path naming that file, its digest and a
fingerprint of the configuration. The payload is complete and flushed before the manifest is
atomically replaced, so a crash (even SIGKILL) leaves either the old checkpoint or the new one,
never half of one. The previous manifest is kept as ``<name>.prev`` (with its payload); older
payloads are deleted. :func:`load_checkpoint` refuses a truncated or corrupt checkpoint, or one
from another configuration, with an error that says which.

Example:
    >>> import tempfile, os, torch
    >>> d = tempfile.mkdtemp()
    >>> path = os.path.join(d, "checkpoint.pt")
    >>> save_checkpoint(path, {"weights": torch.ones(2)}, fingerprint="abc")
    >>> load_checkpoint(path, fingerprint="abc")["weights"]
    tensor([1., 1.])
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from collections.abc import Mapping
from typing import Any

import torch

__all__ = [
    "CheckpointError",
    "ForeignCheckpointError",
    "config_fingerprint",
    "load_checkpoint",
    "read_manifest",
    "from_plain",
    "safe_load",
    "save_checkpoint",
    "to_plain",
]

_MAGIC = "torchrl_sparse_attn.training.checkpoint.v2"


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: missing, truncated, corrupt, or from another config."""


class ForeignCheckpointError(CheckpointError):
    """An intact checkpoint written by a different configuration."""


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
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(directory)


def _file_sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def read_manifest(path: str) -> dict:
    """The manifest of a checkpoint (small JSON): fingerprint, digest, payload name, extra."""
    return _read_manifest(path)


def _read_manifest(path: str) -> dict:
    try:
        with open(path, "rb") as f:
            manifest = json.loads(f.read().decode())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(
            f"checkpoint {path!r} is truncated or corrupt and cannot be read ({err})"
        ) from err
    if not isinstance(manifest, dict) or manifest.get("magic") != _MAGIC:
        raise CheckpointError(f"{path!r} is not a torchrl_sparse_attn checkpoint")
    return manifest


def save_checkpoint(
    path: str,
    payload: dict,
    *,
    fingerprint: str,
    keep_previous: bool = True,
    extra: dict | None = None,
) -> None:
    """Save ``payload`` atomically with its digest and the config fingerprint.

    Args:
        path (str): where the manifest goes; the payload goes beside it.
        payload (dict): anything ``torch.save`` can write.

    Keyword Args:
        fingerprint (str): identifies the configuration; :func:`load_checkpoint` checks it.
        keep_previous (bool): keep the checkpoint being replaced as ``<path>.prev``. Defaults
            to ``True``.
        extra (dict, optional): plain data stored in the manifest itself, readable without
            the payload (:func:`read_manifest`), e.g. the files the checkpoint depends on.
    """
    directory = os.path.dirname(os.path.abspath(path))
    base = os.path.basename(path)
    os.makedirs(directory, exist_ok=True)
    tmp = os.path.join(directory, f"{base}.data.tmp.{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(payload, f)
        f.flush()
        os.fsync(f.fileno())
    sha = _file_sha256(tmp)
    data_name = f"{base}.{sha[:16]}.data"
    os.replace(tmp, os.path.join(directory, data_name))
    _fsync_dir(directory)
    manifest = {"magic": _MAGIC, "fingerprint": fingerprint, "sha256": sha, "data": data_name}
    if extra:
        manifest["extra"] = extra
    prev = f"{path}.prev"
    if keep_previous and os.path.exists(path):
        try:
            atomic_write_bytes(prev, open(path, "rb").read())
        except OSError:
            pass
    atomic_write_bytes(path, json.dumps(manifest).encode())
    # Payloads that neither the checkpoint nor its predecessor name are garbage now.
    keep = {data_name}
    for manifest_path in (prev,):
        try:
            keep.add(_read_manifest(manifest_path)["data"])
        except CheckpointError:
            pass
    prefix = f"{base}."
    for name in os.listdir(directory):
        if name.startswith(prefix) and name.endswith(".data") and name not in keep:
            try:
                os.remove(os.path.join(directory, name))
            except OSError:
                pass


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


def load_checkpoint(
    path: str, *, fingerprint: str | None = None, map_location: Any = "cpu"
) -> dict:
    """Load and verify a checkpoint written by :func:`save_checkpoint`.

    Args:
        path (str): the checkpoint's manifest (``checkpoint.pt`` or ``checkpoint.pt.prev``).

    Keyword Args:
        fingerprint (str, optional): the expected configuration fingerprint; ``None`` skips
            the check.
        map_location: forwarded to ``torch.load``. Defaults to ``"cpu"``.

    Raises:
        CheckpointError: the checkpoint is missing, unreadable, truncated, corrupt, or was
            written by a different configuration.
    """
    if not os.path.isfile(path):
        raise CheckpointError(f"no checkpoint at {path!r}")
    manifest = _read_manifest(path)
    data = os.path.join(os.path.dirname(os.path.abspath(path)), manifest["data"])
    if not os.path.isfile(data):
        raise CheckpointError(
            f"checkpoint {path!r} is corrupt: its payload {manifest['data']!r} is missing"
        )
    if _file_sha256(data) != manifest["sha256"]:
        raise CheckpointError(
            f"checkpoint {path!r} is corrupt: its payload does not match its SHA-256 digest"
        )
    if fingerprint is not None and manifest["fingerprint"] != fingerprint:
        raise ForeignCheckpointError(
            f"checkpoint {path!r} was written by a different configuration (fingerprint "
            f"{manifest['fingerprint']}, this run {fingerprint}); resume with the same config or "
            "start a new run"
        )
    return safe_load(data, map_location=map_location, what=f"checkpoint {path!r}")


_NDARRAY = "__numpy_ndarray__"


def to_plain(obj: Any) -> Any:
    """``obj`` with every numpy array or scalar replaced by a tagged tensor (safe to load).

    Random-stream states (numpy's, the environments') hold numpy arrays, which
    ``weights_only`` loading refuses; :func:`from_plain` turns the tags back into arrays.
    """
    import numpy as np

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
    if isinstance(obj, Mapping):
        if _NDARRAY in obj:
            return obj[_NDARRAY].numpy().reshape(obj["shape"])
        return {k: from_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        out = [from_plain(v) for v in obj]
        return tuple(out) if isinstance(obj, tuple) else out
    return obj

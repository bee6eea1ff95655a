"""Atomic, verified checkpoints.

A checkpoint is one ``torch.save`` file written next to its destination, flushed to disk and
renamed over it, so a crash (even SIGKILL) leaves either the old file or the new one, never half
of one. The previous good checkpoint is kept as ``<name>.prev`` when a new one replaces it. Each
file carries a SHA-256 digest of its payload and a fingerprint of the configuration that produced
it; :func:`load_checkpoint` refuses a truncated or corrupt file, or one from another configuration,
with an error that says which.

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
import io
import os
from typing import Any

import torch

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "config_fingerprint"]

_MAGIC = "torchrl_sparse_attn.checkpoint.v1"


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: missing, truncated, corrupt, or from another config."""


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


def save_checkpoint(path: str, payload: dict, *, fingerprint: str, keep_previous: bool = True) -> None:
    """Save ``payload`` atomically with its digest and the config fingerprint.

    Args:
        path (str): destination file.
        payload (dict): anything ``torch.save`` can write.

    Keyword Args:
        fingerprint (str): identifies the configuration; :func:`load_checkpoint` checks it.
        keep_previous (bool): move the file being replaced to ``<path>.prev``. Defaults to ``True``.
    """
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    body = buffer.getvalue()
    envelope = io.BytesIO()
    torch.save(
        {"magic": _MAGIC, "fingerprint": fingerprint, "sha256": hashlib.sha256(body).hexdigest(), "body": body},
        envelope,
    )
    if keep_previous and os.path.exists(path):
        # Hard-link rather than rename: `path` must exist at every instant.
        prev = f"{path}.prev"
        tmp_prev = f"{prev}.tmp.{os.getpid()}"
        try:
            os.link(path, tmp_prev)
            os.replace(tmp_prev, prev)
        except OSError:
            atomic_write_bytes(prev, open(path, "rb").read())
    atomic_write_bytes(path, envelope.getvalue())


def load_checkpoint(path: str, *, fingerprint: str | None = None, map_location: Any = "cpu") -> dict:
    """Load and verify a checkpoint written by :func:`save_checkpoint`.

    Args:
        path (str): the checkpoint file.

    Keyword Args:
        fingerprint (str, optional): the expected configuration fingerprint; ``None`` skips the check.
        map_location: forwarded to ``torch.load``. Defaults to ``"cpu"``.

    Raises:
        CheckpointError: the file is missing, unreadable, truncated, corrupt, or was written by a
            different configuration.
    """
    if not os.path.isfile(path):
        raise CheckpointError(f"no checkpoint at {path!r}")
    try:
        envelope = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises several types for a damaged zip
        raise CheckpointError(f"checkpoint {path!r} is truncated or corrupt and cannot be read ({err})") from err
    if not isinstance(envelope, dict) or envelope.get("magic") != _MAGIC:
        raise CheckpointError(f"{path!r} is not a torchrl_sparse_attn checkpoint")
    body = envelope["body"]
    if hashlib.sha256(body).hexdigest() != envelope["sha256"]:
        raise CheckpointError(f"checkpoint {path!r} is corrupt: its payload does not match its SHA-256 digest")
    if fingerprint is not None and envelope["fingerprint"] != fingerprint:
        raise CheckpointError(
            f"checkpoint {path!r} was written by a different configuration (fingerprint "
            f"{envelope['fingerprint']}, this run {fingerprint}); resume with the same config or start a new run"
        )
    return torch.load(io.BytesIO(body), map_location=map_location, weights_only=False)

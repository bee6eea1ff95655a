"""Checkpoint files: atomic replacement, the previous one kept, damage and foreign configs."""

from __future__ import annotations

import os

import pytest
import torch

from torchrl_sparse_attn.checkpoint import CheckpointError, load_checkpoint, save_checkpoint


def _data_files(d):
    return sorted(n for n in os.listdir(d) if n.endswith(".data"))


def test_round_trip_previous_kept_and_old_payloads_removed(tmp_path):
    path = str(tmp_path / "checkpoint.pt")
    for step in range(4):
        save_checkpoint(path, {"step": step, "w": torch.full((3,), float(step))}, fingerprint="cfg")
    assert load_checkpoint(path, fingerprint="cfg")["step"] == 3
    assert load_checkpoint(path + ".prev", fingerprint="cfg")["step"] == 2
    assert len(_data_files(tmp_path)) == 2  # the current and the previous payload only


def test_foreign_config_truncated_manifest_and_corrupt_payload_are_refused(tmp_path):
    path = str(tmp_path / "checkpoint.pt")
    save_checkpoint(path, {"step": 0}, fingerprint="cfg")
    save_checkpoint(path, {"step": 1}, fingerprint="cfg")
    with pytest.raises(CheckpointError, match="different configuration"):
        load_checkpoint(path, fingerprint="other")
    data = tmp_path / _data_files(tmp_path)[-1]
    manifest = open(path, "rb").read()
    # a flipped byte in the payload
    payload_name = [n for n in _data_files(tmp_path) if n in manifest.decode()][0]
    raw = bytearray((tmp_path / payload_name).read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / payload_name).write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="does not match its SHA-256"):
        load_checkpoint(path)
    # a truncated manifest
    open(path, "wb").write(manifest[: len(manifest) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(path)
    assert load_checkpoint(path + ".prev")["step"] == 0
    assert data.exists()


def test_missing_payload_and_missing_checkpoint(tmp_path):
    path = str(tmp_path / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(path)
    save_checkpoint(path, {"step": 0}, fingerprint="cfg")
    for name in _data_files(tmp_path):
        os.remove(tmp_path / name)
    with pytest.raises(CheckpointError, match="payload .* is missing"):
        load_checkpoint(path)


def test_an_interrupted_save_leaves_the_last_checkpoint_usable(tmp_path):
    path = str(tmp_path / "checkpoint.pt")
    save_checkpoint(path, {"step": 0}, fingerprint="cfg")
    # a crash after the payload was half written and before the manifest moved
    (tmp_path / "checkpoint.pt.data.tmp.999").write_bytes(b"PK\x03\x04 half a zip")
    assert load_checkpoint(path)["step"] == 0
    save_checkpoint(path, {"step": 1}, fingerprint="cfg")
    assert load_checkpoint(path)["step"] == 1

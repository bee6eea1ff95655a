"""Checkpoint files: atomic replacement, the previous one kept, damage and foreign configs."""

from __future__ import annotations

import os

import pytest
import torch

from torchrl_sparse_attn.training.checkpoint import (
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)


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


class _Booby:
    """Unpickling this calls ``open(marker, "w")``: it would create the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_checkpoint_whose_pickle_runs_code_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "ran"
    path = str(tmp_path / "checkpoint.pt")
    save_checkpoint(path, {"weights": torch.ones(2), "x": _Booby(marker)}, fingerprint="a")
    with pytest.raises(CheckpointError, match="objects other than tensors and plain data"):
        load_checkpoint(path, fingerprint="a")
    assert not marker.exists()


def test_an_old_checkpoint_with_numpy_state_is_refused_with_the_reason(tmp_path):
    import numpy as np

    path = str(tmp_path / "checkpoint.pt")
    save_checkpoint(path, {"rng": np.random.get_state()}, fingerprint="a")
    with pytest.raises(CheckpointError, match="numpy"):
        load_checkpoint(path, fingerprint="a")


def test_plain_data_round_trips_numpy_states():
    import numpy as np

    from torchrl_sparse_attn.training.checkpoint import from_plain, to_plain

    state = np.random.RandomState(3).get_state()
    nested = {"numpy": state, "worlds": [{"buffer": np.arange(6.0).reshape(2, 3)}]}
    back = from_plain(to_plain(nested))
    assert back["numpy"][0] == "MT19937" and isinstance(back["numpy"], tuple)
    assert np.array_equal(back["numpy"][1], state[1]) and back["numpy"][1].dtype == np.uint32
    assert np.array_equal(back["worlds"][0]["buffer"], nested["worlds"][0]["buffer"])


def test_run_files_whose_pickle_runs_code_are_refused_by_the_analysis_loaders(tmp_path):
    from torchrl_sparse_attn.analysis import load_attention_snapshots, load_trained_modules

    marker = tmp_path / "ran"
    (tmp_path / "attention").mkdir()
    torch.save(
        {"_meta": {"episodes": 1, "groups": ["a"], "x": _Booby(marker)}, "a": torch.zeros(1)},
        tmp_path / "attention" / "episode_0000001.pt",
    )
    with pytest.raises(CheckpointError, match="attention snapshot"):
        load_attention_snapshots(str(tmp_path))
    torch.save({"actor": {}, "critic": {}, "config": _Booby(marker)}, tmp_path / "final_model.pt")
    with pytest.raises(CheckpointError, match="model"):
        load_trained_modules(str(tmp_path), env=None)
    assert not marker.exists()


_MEMORY_SCRIPT = r"""
import json, resource, sys, torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
import torchrl_sparse_attn.training.replay_store as bc
from torchrl_sparse_attn.training.checkpoint import load_checkpoint, save_checkpoint

def rss():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

bc.MAX_CHUNK_BYTES = 16 * 1024**2
mode, run_dir = sys.argv[1], sys.argv[2]
rows, width = 60_000, 1000  # 240 MB of float32 rows
rb = TensorDictReplayBuffer(storage=LazyTensorStorage(rows), batch_size=8)
base = rss()
if mode == "save":
    for start in range(0, rows, 10_000):
        rb.extend(TensorDict({"obs": torch.rand(10_000, width)}, batch_size=[10_000]))
    saver = bc.ReplayCheckpointer(run_dir)
    filled = rss()
    state = saver.save(rb, written=rows)
    save_checkpoint(run_dir + "/checkpoint.pt", {"rb": state}, fingerprint="m")
    print(json.dumps({"base": base, "filled": filled, "peak": rss()}))
else:
    state = load_checkpoint(run_dir + "/checkpoint.pt", fingerprint="m")["rb"]
    bc.ReplayCheckpointer(run_dir).load(rb, state)
    assert len(rb) == rows
    print(json.dumps({"base": base, "peak": rss()}))
"""


def test_checkpoint_and_resume_memory_stay_near_the_buffer_size(tmp_path):
    import json
    import subprocess
    import sys

    buffer_bytes = 60_000 * 1000 * 4

    def phase(mode):
        out = subprocess.run(
            [sys.executable, "-c", _MEMORY_SCRIPT, mode, str(tmp_path)],
            capture_output=True,
            text=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
            timeout=300,
        )
        assert out.returncode == 0, out.stderr[-3000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    saved = phase("save")
    # writing every row as chunks adds about one chunk, not a copy of the buffer
    assert saved["peak"] - saved["filled"] < 0.25 * buffer_bytes
    resumed = phase("resume")
    # the storage once, plus a chunk at a time: well under twice the buffer
    assert resumed["peak"] - resumed["base"] < 1.25 * buffer_bytes

"""Checkpoints: TorchRL's, rotated and verified; damage, foreign configs, full disks."""

from __future__ import annotations

import os

import pytest
import torch

from torchrl_sparse_attn.training.checkpoint import (
    CheckpointError,
    DiskFullError,
    ForeignCheckpointError,
    safe_load,
    torch_bytes,
    write_new_file,
)
from torchrl_sparse_attn.training.run_checkpoint import RunCheckpoint


class _State:
    """A checkpoint component holding one dict."""

    def __init__(self, **state):
        self.state = state

    def state_dict(self):
        return dict(self.state)

    def load_state_dict(self, state):
        self.state = dict(state)


def _ckpt(d, fingerprint="cfg", **state):
    comp = _State(**state)
    return RunCheckpoint(str(d), {"run": comp}, fingerprint=fingerprint), comp


def test_rotation_keeps_the_newest_two_and_restores_the_newest(tmp_path):
    ckpt, comp = _ckpt(tmp_path)
    for step in range(4):
        comp.state = {"step": step, "w": torch.full((3,), float(step))}
        ckpt.save(step=step)
    assert [p.name for p in ckpt.checkpoints()] == [
        "checkpoint-000000000003",
        "checkpoint-000000000002",
    ]
    fresh, restored = _ckpt(tmp_path)
    loaded = fresh.load()
    assert loaded.step == 3 and restored.state["step"] == 3
    assert torch.equal(restored.state["w"], torch.full((3,), 3.0))


def test_foreign_configs_old_formats_and_damage_are_refused_or_fall_back(tmp_path):
    ckpt, comp = _ckpt(tmp_path)
    for step in (1, 2):
        comp.state = {"step": step}
        ckpt.save(step=step)
    with pytest.raises(ForeignCheckpointError, match="different configuration"):
        _ckpt(tmp_path, fingerprint="other")[0].load()
    # a flipped byte in the newest payload: it is set aside and the one before is used
    newest = ckpt.latest()
    payload = next(newest.glob("components/*run/state.pt"))
    raw = bytearray(payload.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    payload.write_bytes(bytes(raw))
    fresh, restored = _ckpt(tmp_path)
    with pytest.warns(UserWarning, match="does not match its SHA-256"):
        assert fresh.load().step == 1
    assert restored.state["step"] == 1
    assert (tmp_path / "checkpoints" / f"damaged-{newest.name}").is_dir()
    # every one damaged: refused, saying so
    for p in fresh.checkpoints():
        next(p.glob("components/*run/state.sha256")).write_text("0" * 64)
    with pytest.raises(CheckpointError, match="no intact checkpoint"):
        _ckpt(tmp_path)[0].load()


def test_a_checkpoint_of_the_earlier_format_is_refused_in_one_line(tmp_path):
    (tmp_path / "checkpoint.pt").write_text('{"magic": "torchrl_sparse_attn.checkpoint.v2"}')
    with pytest.raises(ForeignCheckpointError, match="earlier format") as err:
        _ckpt(tmp_path)[0].load()
    assert "\n" not in str(err.value)


def test_stage_folders_of_a_killed_save_are_removed_and_the_last_checkpoint_stays(tmp_path):
    ckpt, comp = _ckpt(tmp_path, step=0)
    ckpt.save(step=0)
    # what a SIGKILL in the middle of Checkpoint.save leaves: a stage and a backup folder
    stage = tmp_path / "checkpoints" / ".checkpoint-000000000001.stage-abc"
    (stage / "components").mkdir(parents=True)
    (tmp_path / "checkpoints" / ".checkpoint-000000000000.backup-def").mkdir()
    fresh, restored = _ckpt(tmp_path)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [
        "checkpoint-000000000000"
    ]
    assert fresh.load().step == 0 and restored.state == {"step": 0}


def test_a_full_disk_is_one_error_naming_the_path_and_the_space(tmp_path, monkeypatch):
    import builtins

    ckpt, comp = _ckpt(tmp_path, step=0)
    ckpt.save(step=0)
    comp.state = {"step": 1, "w": torch.zeros(1000)}
    real_open = builtins.open

    def full_open(path, mode="r", *a, **kw):
        f = real_open(path, mode, *a, **kw)
        if "w" in mode and "state.pt" in str(path):
            import errno

            def write(data):
                raise OSError(errno.ENOSPC, "No space left on device")

            f.write = write
        return f

    monkeypatch.setattr(builtins, "open", full_open)
    with pytest.raises(DiskFullError) as err:
        ckpt.save(step=1)
    monkeypatch.undo()
    message = str(err.value)
    assert "\n" not in message and "checkpoint-000000000001" in message and "MiB needed" in message
    # nothing published, no stage or temporary file left; the previous checkpoint is intact
    left = [p.name for p in (tmp_path / "checkpoints").iterdir()]
    assert left == ["checkpoint-000000000000"], left
    assert not list(tmp_path.rglob("*.tmp.*"))
    fresh, restored = _ckpt(tmp_path)
    assert fresh.load().step == 0 and restored.state == {"step": 0}


def test_write_new_file_is_atomic_and_leaves_no_temporary_file(tmp_path):
    path = str(tmp_path / "f.pt")
    write_new_file(path, torch_bytes({"x": torch.ones(2)}))
    assert torch.equal(safe_load(path)["x"], torch.ones(2))
    assert os.listdir(tmp_path) == ["f.pt"]


class _Booby:
    """Unpickling this calls ``open(marker, "w")``: it would create the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_checkpoint_whose_pickle_runs_code_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "ran"
    ckpt, comp = _ckpt(tmp_path, weights=torch.ones(2))
    path = ckpt.save(step=0)
    payload = next(path.glob("components/*run/state.pt"))
    data = torch_bytes({"weights": torch.ones(2), "x": _Booby(marker)})
    payload.write_bytes(data)
    import hashlib

    next(path.glob("components/*run/state.sha256")).write_text(hashlib.sha256(data).hexdigest())
    with pytest.raises(CheckpointError, match="objects other than tensors and plain data"):
        safe_load(str(payload))
    with pytest.raises(CheckpointError, match="no intact"):
        _ckpt(tmp_path)[0].load()
    assert not marker.exists()


def test_a_payload_with_raw_numpy_state_is_refused_with_the_reason(tmp_path):
    import numpy as np

    path = str(tmp_path / "old.pt")
    torch.save({"rng": np.random.get_state()}, path)
    with pytest.raises(CheckpointError, match="numpy"):
        safe_load(path)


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
from torchrl_sparse_attn.training.checkpoint import safe_load, torch_bytes, write_new_file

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
    write_new_file(run_dir + "/replay.pt", torch_bytes({"rb": state}))
    print(json.dumps({"base": base, "filled": filled, "peak": rss()}))
else:
    state = safe_load(run_dir + "/replay.pt")["rb"]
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


def test_a_checkpoint_damaged_twice_at_one_step_is_set_aside_twice(tmp_path):
    ckpt, comp = _ckpt(tmp_path, step=0)
    ckpt.save(step=0)
    for round_ in range(2):
        comp.state = {"step": 1}
        ckpt.save(step=1)
        next(ckpt.latest().glob("components/*run/state.pt")).write_bytes(b"damaged")
        fresh, restored = _ckpt(tmp_path)
        with pytest.warns(UserWarning, match="set aside"):
            assert fresh.load().step == 0
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert names == [
        "checkpoint-000000000000",
        "damaged-checkpoint-000000000001",
        "damaged-checkpoint-000000000001.2",
    ]

"""Replay memory and checkpoints at the paper's buffer: peak RSS, checkpoint time and size.

    python -m benchmarks.memory                       # CTC, 10^6 transitions (5.2 GiB)
    python -m benchmarks.memory --env rover_tower --capacity 100000

A synthetic full buffer with the env's exact stored keys and shapes (what the trainer stores:
the loss's ``in_keys``) goes through what a run does: fill, a first checkpoint (all rows), one
checkpoint interval of new transitions (MAAC's paper schedule: 2,000 updates ≈ 50,000
transitions) and its checkpoint, then a resume in a fresh process. Each phase runs in its own
process so that its peak RSS (``ru_maxrss``) is its own. Results go to
``benchmarks/results/memory_<env>.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "memory"
GIB = 1024**3


def _stored_layout(env_name: str) -> dict:
    """key -> (shape per transition, dtype) of what the trainer stores for ``env_name``."""

    from envs.torchrl import make_torchrl_env
    from torchrl_sparse_attn import MAACLoss, SparseAttentionCritic, make_maac_actor

    env = make_torchrl_env(env_name, num_envs=2, backend="vectorized")
    critic = SparseAttentionCritic.from_env(env, hidden_dim=8, n_heads=2, return_attention=True)
    loss = MAACLoss(make_maac_actor(env, hidden_dim=8), critic)
    data = env.rollout(2, break_when_any_done=False).reshape(-1)
    td = data.select(*loss.in_keys)
    return {k: (tuple(v.shape[1:]), str(v.dtype).split(".")[-1]) for k, v in td.items(True, True)}


def _buffer(layout: dict, capacity: int):
    from torchrl.data import LazyTensorStorage

    from torchrl_sparse_attn.replay import make_standardized_replay_buffer

    groups = sorted({k[1] for k in layout if k[0] == "next" and k[-1] == "reward"})
    return make_standardized_replay_buffer(
        capacity, groups=groups, batch_size=1024, storage=LazyTensorStorage(capacity)
    )


def _fill(rb, layout: dict, count: int, start: int, chunk: int = 50_000) -> None:
    import torch
    from tensordict import TensorDict

    gen = torch.Generator().manual_seed(start)
    done = 0
    while done < count:
        n = min(chunk, count - done)
        data = {}
        for key, (shape, dtype) in layout.items():
            dt = getattr(torch, dtype)
            if dt.is_floating_point:
                data[key] = torch.randn((n, *shape), generator=gen).to(dt)
            elif dt == torch.bool:
                data[key] = torch.zeros((n, *shape), dtype=dt)
            else:
                data[key] = torch.randint(5, (n, *shape), generator=gen, dtype=dt)
        rb.extend(TensorDict(data, batch_size=[n]))
        done += n


def _rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / GIB


def _dir_bytes(path: str) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def _checkpoint(run_dir: str, rb, written: list[int]):
    """The trainer's own checkpoint of a replay buffer: a RunCheckpoint with its
    ReplayComponent (chunks of the new rows in the run's store, committed once published)."""
    from torchrl_sparse_attn.training.hooks import ReplayComponent
    from torchrl_sparse_attn.training.replay_store import ReplayCheckpointer
    from torchrl_sparse_attn.training.run_checkpoint import RunCheckpoint

    replay = ReplayComponent(rb, ReplayCheckpointer(run_dir), lambda: written[0])

    def saved(path):
        replay.commit()
        replay.store.collect_garbage(
            [checkpoint.component_state(p, "replay_buffer") for p in checkpoint.checkpoints()]
        )

    checkpoint = RunCheckpoint(
        run_dir,
        {"replay_buffer": replay},
        fingerprint="memory",
        on_saved=saved,
        on_failed=replay.discard,
    )
    return checkpoint


def phase_save(env_name: str, capacity: int, interval: int, run_dir: str) -> dict:
    layout = _stored_layout(env_name)
    rb = _buffer(layout, capacity)
    _fill(rb, layout, capacity, start=0)
    buffer_gib = (
        sum(t.numel() * t.element_size() for t in rb.storage._storage.values(True, True)) / GIB
    )
    after_fill = _rss_gib()
    written = [capacity]
    checkpoint = _checkpoint(run_dir, rb, written)
    t0 = time.perf_counter()
    checkpoint.save(step=1)
    first_s = time.perf_counter() - t0
    first_bytes = _dir_bytes(run_dir)
    _fill(rb, layout, interval, start=1)
    written[0] = capacity + interval
    before = _dir_bytes(run_dir)
    t0 = time.perf_counter()
    checkpoint.save(step=2)
    interval_s = time.perf_counter() - t0
    return {
        "bytes_per_transition": int(buffer_gib * GIB / capacity),
        "buffer_gib": round(buffer_gib, 3),
        "rss_after_fill_gib": round(after_fill, 3),
        "rss_peak_gib": round(_rss_gib(), 3),
        "first_checkpoint_s": round(first_s, 2),
        "first_checkpoint_mb": round(first_bytes / 1e6, 1),
        "interval_checkpoint_s": round(interval_s, 2),
        "interval_checkpoint_mb": round((_dir_bytes(run_dir) - before) / 1e6, 1),
        "disk_gib": round(_dir_bytes(run_dir) / GIB, 3),
    }


def phase_resume(env_name: str, capacity: int, run_dir: str) -> dict:
    rb = _buffer(_stored_layout(env_name), capacity)
    t0 = time.perf_counter()
    _checkpoint(run_dir, rb, [0]).load()
    return {
        "resume_s": round(time.perf_counter() - t0, 2),
        "resumed_length": len(rb),
        "rss_peak_gib": round(_rss_gib(), 3),
    }


def _child(*args: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "benchmarks.memory", "--phase", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        raise SystemExit(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="treasure_collection")
    parser.add_argument("--capacity", type=int, default=1_000_000)
    parser.add_argument("--interval", type=int, default=50_000, help="transitions per interval")
    parser.add_argument("--phase", nargs="+", help=argparse.SUPPRESS)
    parser.add_argument("--out", default=None, help="default: benchmarks/results/memory_<env>")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    if args.phase:
        kind, env_name, capacity, *rest = args.phase
        if kind == "save":
            result = phase_save(env_name, int(capacity), int(rest[0]), rest[1])
        else:
            result = phase_resume(env_name, int(capacity), rest[0])
        print(json.dumps(result))
        return 0
    from torchrl_sparse_attn.hardware import machine_line

    args.out = args.out or f"{OUT}_{args.env}"

    with tempfile.TemporaryDirectory(
        dir=str(ROOT / "runs") if (ROOT / "runs").is_dir() else None
    ) as d:
        saved = _child("save", args.env, str(args.capacity), str(args.interval), d)
        resumed = _child("resume", args.env, str(args.capacity), d)
    budget = saved["buffer_gib"] + 1.5
    peak = max(saved["rss_peak_gib"], resumed["rss_peak_gib"])
    fast = saved["interval_checkpoint_s"] <= 5 and saved["interval_checkpoint_mb"] <= 300
    lines = [
        "# Replay memory and checkpoints",
        "",
        f"Machine: {machine_line(1)}. Command: `python -m benchmarks.memory --env {args.env} "
        f"--capacity {args.capacity} --interval {args.interval}`.",
        "",
        f"{args.env}: {saved['bytes_per_transition']} bytes per stored transition, "
        f"{saved['buffer_gib']:.2f} GiB at {args.capacity:,} transitions.",
        "",
        "| phase | time (s) | written (MB) | peak RSS (GiB) |",
        "|---|---|---|---|",
        f"| fill the buffer | – | – | {saved['rss_after_fill_gib']:.2f} |",
        f"| first checkpoint (every row) | {saved['first_checkpoint_s']:.1f} | "
        f"{saved['first_checkpoint_mb']:.0f} | |",
        f"| checkpoint after {args.interval:,} new transitions | "
        f"{saved['interval_checkpoint_s']:.2f} | {saved['interval_checkpoint_mb']:.0f} | "
        f"{saved['rss_peak_gib']:.2f} |",
        f"| resume in a fresh process | {resumed['resume_s']:.1f} | – | "
        f"{resumed['rss_peak_gib']:.2f} |",
        "",
        f"Disk per run: {saved['disk_gib']:.2f} GiB of replay chunks and checkpoints.",
        "",
        "## Goals",
        "",
        f"- peak RSS ≤ buffer + 1.5 GiB = {budget:.2f} GiB: training/checkpoint "
        f"{saved['rss_peak_gib']:.2f}, resume {resumed['rss_peak_gib']:.2f}: "
        f"{'met' if peak <= budget else 'missed'}",
        f"- checkpoint write ≤ 5 s and ≤ 300 MB: {saved['interval_checkpoint_s']:.2f} s, "
        f"{saved['interval_checkpoint_mb']:.0f} MB: {'met' if fast else 'missed'}",
        f"- two such runs on the 24 GiB machine: 2 × {peak:.2f} GiB "
        f"{'fits' if 2 * peak < 22 else 'does not fit'}",
    ]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).with_suffix(".md").write_text("\n".join(lines) + "\n")
    Path(args.out).with_suffix(".json").write_text(
        json.dumps(
            {"env": args.env, "capacity": args.capacity, "save": saved, "resume": resumed}, indent=1
        )
    )
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

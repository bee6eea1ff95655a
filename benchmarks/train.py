"""Training throughput: frames/s, updates/s and the collect/update split of fixed-budget runs.

Runs ``train.py``'s pipeline (the same composition, in-process, so the updates timed are the
trainer's own :class:`~torchrl_sparse_attn.updater.MAACUpdater`) with MAAC's paper schedule
(12 worlds, 4 updates of batch 1024 every 100 transitions) for a fixed number of episodes, for
each environment and backend, and reports end-to-end frames per second, updates per second,
and the share of wall time spent collecting (env steps + policy) vs updating.

    python -m benchmarks.train             # Rover-Tower 600 episodes, CTC/GCTC 60, both backends
    python -m benchmarks.train --quick     # a smaller budget
    python -m benchmarks.train --threads 2

Reference (the original MAAC code's main.py defaults on a 2-vCPU Intel Xeon with AMX of this
project's machine kind, 2 threads, paper schedule, Rover-Tower): 30,000 transitions in 440 s,
68 transitions/s, 92% of the time in updates. Ratios against it hold on that CPU model only.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

MAAC_RT_FRAMES_PER_S = 30_000 / 440


def _train_module():
    spec = importlib.util.spec_from_file_location("train_script", os.path.join(ROOT, "train.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="smaller budgets")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--envs",
        nargs="*",
        default=["rover_tower", "treasure_collection", "grouped_treasure_collection"],
    )
    parser.add_argument("--backends", nargs="*", default=["vectorized", "pettingzoo"])
    parser.add_argument("--precision", nargs="*", default=["fp32"], choices=["fp32", "bf16"])
    parser.add_argument("--device", default="cpu", help="learner device: cpu or cuda")
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "train"))
    args = parser.parse_args()

    import torch
    from hydra import compose, initialize_config_dir

    from torchrl_sparse_attn.hardware import machine_line
    from torchrl_sparse_attn.updater import MAACUpdater

    torch.set_num_threads(args.threads)
    train = _train_module()
    budgets = {
        "rover_tower": 240 if args.quick else 600,
        "treasure_collection": 36 if args.quick else 60,
        "grouped_treasure_collection": 36 if args.quick else 60,
    }
    results = []
    with initialize_config_dir(os.path.join(ROOT, "conf"), version_base="1.3"):
        runs = [
            (env_name, backend, precision)
            for env_name in args.envs
            for backend in args.backends
            for precision in args.precision
        ]
        for env_name, backend, precision in runs:
            cfg = compose(
                "config",
                overrides=[
                    f"env={env_name}",
                    f"env.backend={backend}",
                    f"experiment.episodes={budgets[env_name]}",
                    "experiment.eval_every_episodes=0",
                    "experiment.attention_every_episodes=0",
                    "experiment.checkpoint_every_updates=0",
                    "experiment.checkpoint_buffer=false",
                    "experiment.eval_episodes=1",
                    f"num_threads={args.threads}",
                    "progress=false",
                    "loggers=[]",
                    "algo.buffer_size=200000",
                    f"precision={precision}",
                    f"device={args.device}",
                ],
            )
            with tempfile.TemporaryDirectory() as out_dir:
                t0 = time.perf_counter()
                trainer = train.run(cfg, out_dir)
                wall = time.perf_counter() - t0
            assert isinstance(trainer.updater, MAACUpdater)
            last = trainer.last_row
            ckpt = trainer.counters
            frames, updates = ckpt["transitions"], ckpt["updates"]
            collect = ckpt["collect_time"]
            loop = ckpt["wall_time"]
            row = {
                "env": env_name,
                "backend": backend,
                "precision": precision,
                "episodes": ckpt["episodes"],
                "frames": frames,
                "updates": updates,
                "loop_s": round(loop, 2),
                "process_s": round(wall, 2),
                "frames_per_s": round(frames / loop, 1),
                "updates_per_s": round(updates / loop, 2),
                "collect_share": round(collect / loop, 3),
                "update_share": round(ckpt["update_time"] / loop, 3),
                # the trainer's own MAACUpdater, sampling from the replay buffer included
                "ms_per_update": round(1e3 * ckpt["update_time"] / max(updates, 1), 1),
                "train_return": float(last["train_return"]),
            }
            if env_name == "rover_tower":
                row["speedup_vs_maac"] = round(row["frames_per_s"] / MAAC_RT_FRAMES_PER_S, 2)
            results.append(row)
            print(json.dumps(row), flush=True)

    machine = f"{machine_line(args.threads)}, {os.cpu_count()} logical CPUs, device {args.device}"
    command = "python -m benchmarks.train " + " ".join(sys.argv[1:])
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump(
            {"machine": machine, "threads": args.threads, "command": command, "results": results},
            f,
            indent=2,
        )
    lines = [
        f"Machine: {machine}; {args.threads} torch thread(s). Command: `{command}`.",
        "",
        "| env | backend | precision | episodes | frames | updates | frames/s | updates/s "
        "| ms/update | collect share | update share | × MAAC (RT) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r['env']} | {r['backend']} | {r['precision']} | {r['episodes']} | {r['frames']} "
            f"| {r['updates']} "
            f"| {r['frames_per_s']:.0f} | {r['updates_per_s']:.2f} | {r['ms_per_update']:.1f} "
            f"| {100 * r['collect_share']:.1f}% | {100 * r['update_share']:.1f}% "
            f"| {r.get('speedup_vs_maac', '')} |"
        )
    lines += ["", "## Goals", ""]
    for r in results:
        if r["env"] != "rover_tower" or r["backend"] != "vectorized":
            continue
        fps, target = r["frames_per_s"], 4 * MAAC_RT_FRAMES_PER_S
        paper_minutes = 50_000 * 25 / fps / 60
        lines.append(
            f"- {r['precision']}, {args.threads} thread(s): {fps:.0f} transitions/s vs the "
            f"original's {MAAC_RT_FRAMES_PER_S:.0f} ({fps / MAAC_RT_FRAMES_PER_S:.2f}×; goal ≥ 4×, "
            f"{target:.0f}/s: {'met' if fps >= target else 'missed'}); a 50,000-episode "
            f"Rover-Tower run ≈ {paper_minutes:.0f} min (goal ≤ 75: "
            f"{'met' if paper_minutes <= 75 else 'missed'}); collection share "
            f"{100 * r['collect_share']:.1f}% (goal < 10%: "
            f"{'met' if r['collect_share'] < 0.1 else 'missed'})"
        )
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

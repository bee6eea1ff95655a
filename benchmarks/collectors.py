"""Collection throughput with MAAC's policy: serial, TorchRL ParallelEnv workers, Ray workers.

Transitions per second (one world step, all agents, is one transition) of the collector that
``MAACTrainer`` iterates (``MAACTrainer.make_collector``: one step of every world a batch, the
actions sampled from MAAC's policies at the paper's sizes) on MPE2 ``simple_spread`` (N = 3)
with ``env.num_envs=12`` worlds (``conf/env/simple_spread.yaml``), built by train.py's own
builders, in three configurations: ``serial`` (every world and the policy in this process),
``parallel`` (``env.workers=2``: the worlds in two TorchRL ``ParallelEnv`` processes, the
policy here) and ``ray`` (``collector.backend=ray collector.workers=2``: two Ray workers, each
stepping six worlds with its own copy of the policy). No updates run: collection only. Each
configuration is timed for ``--seconds`` after its start-up and a few warm-up batches (both
reported, neither counted). Writes ``benchmarks/results/collectors.{json,md}``.

From the repository root, on a quiet machine (under 3 minutes with the default budget of 25 s
per configuration, Ray's start-up included)::

    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.collectors
    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.collectors --seconds 5 --out /tmp/c
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
#: configuration -> train.py overrides on top of ``env=simple_spread``
CONFIGURATIONS = {
    "serial": [],
    "parallel": ["env.workers=2", "env.mp_start_method=fork"],
    "ray": ["collector.backend=ray", "collector.workers=2"],
}
LABELS = {
    "serial": "serial (SerialEnv, this process)",
    "parallel": "ParallelEnv, 2 worker processes (env.workers=2)",
    "ray": "Ray, 2 workers (collector.backend=ray)",
}
WARMUP_BATCHES = 5


def _trainer(overrides: list[str]):
    """MAACTrainer for ``env=simple_spread`` and the overrides, built as train.py builds it."""
    from torchrl_sparse_attn.training.build import build_modules, schedule_from_config
    from torchrl_sparse_attn.training.trainer import MAACTrainer
    from train import _compose, collection_env, ray_collection

    cfg = _compose(["env=simple_spread", "progress=false", *overrides])
    torch.manual_seed(cfg.seed)
    env = collection_env(cfg, cfg.env.num_envs, cfg.seed)
    _, _, loss = build_modules(cfg, env)
    return MAACTrainer(
        env, loss, schedule_from_config(cfg), buffer_size=1000, collection=ray_collection(cfg)
    )


def measure(name: str, seconds: float) -> dict:
    """Transitions/s of one configuration's collector over ``seconds`` of collection."""
    start = time.perf_counter()
    trainer = _trainer(CONFIGURATIONS[name])
    trainer.actor.eval()
    collector = trainer.make_collector()
    batches = iter(collector)
    for _ in range(WARMUP_BATCHES):
        next(batches)
    ready = time.perf_counter()
    frames = steps = 0
    cpu = time.process_time()
    while time.perf_counter() - ready < seconds:
        frames += next(batches).numel()
        steps += 1
    elapsed = time.perf_counter() - ready
    cpu = time.process_time() - cpu
    collector.shutdown()
    return {
        "configuration": name,
        "label": LABELS[name],
        "transitions_per_s": round(frames / elapsed, 1),
        "steps": steps,
        "transitions": frames,
        "seconds": round(elapsed, 2),
        "startup_s": round(ready - start, 2),
        "main_process_cpu_share": round(cpu / elapsed, 3),
    }


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def markdown(result: dict) -> str:
    lines = [
        "# Collection across processes: serial, ParallelEnv and Ray workers",
        "",
        "Transitions/s of MAACTrainer's collector with MAAC's policies (the paper's sizes) on "
        "MPE2 simple_spread (N = 3), 12 worlds, one step of every world per batch, collection "
        f"only; each timed for {result['seconds']} s after its start-up and "
        f"{WARMUP_BATCHES} warm-up batches.",
        "",
        f"Machine: {result['machine']}, {result['logical_cpus']} logical CPUs. "
        f"Command: `{result['command']}`. Load average before / after: "
        f"{result['load_before']} / {result['load_after']}.",
        "",
        "| configuration | transitions/s | vs serial | start-up s | main process CPU share |",
        "|---|---:|---:|---:|---:|",
    ]
    serial = next(
        (r["transitions_per_s"] for r in result["rows"] if r["configuration"] == "serial"), None
    )
    for r in result["rows"]:
        ratio = f"{r['transitions_per_s'] / serial:.2f}x" if serial else "–"
        lines.append(
            f"| {r['label']} | {r['transitions_per_s']:,.0f} | {ratio} | {r['startup_s']} | "
            f"{r['main_process_cpu_share']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--seconds",
        type=float,
        default=25.0,
        help="collection time measured per configuration (start-up excluded); default 25",
    )
    parser.add_argument(
        "--configurations",
        nargs="+",
        choices=list(CONFIGURATIONS),
        default=list(CONFIGURATIONS),
        help="which to run; default all three",
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help="folder of the results")
    args = parser.parse_args(argv)
    if not args.seconds > 0:
        parser.error(f"--seconds={args.seconds}: expected a positive number of seconds")
    from torchrl_sparse_attn.hardware import machine_line

    torch.set_num_threads(1)
    command = "python -m benchmarks.collectors " + " ".join(argv or sys.argv[1:])
    result = {
        "machine": machine_line(1),
        "logical_cpus": os.cpu_count(),
        "command": command.strip(),
        "seconds": args.seconds,
        "load_before": load_average(),
    }
    print(f"machine: {result['machine']}\ncommand: {result['command']}", flush=True)
    rows = []
    for name in args.configurations:
        rows.append(measure(name, args.seconds))
        r = rows[-1]
        print(
            f"{r['label']:<50} {r['transitions_per_s']:>10,.1f} transitions/s "
            f"(start-up {r['startup_s']} s)",
            flush=True,
        )
    result.update(rows=rows, load_after=load_average())
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "collectors.json").write_text(json.dumps(result, indent=2) + "\n")
    (args.out / "collectors.md").write_text(markdown(result))
    print(f"wrote {args.out / 'collectors.json'} and {args.out / 'collectors.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

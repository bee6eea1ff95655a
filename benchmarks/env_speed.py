"""Environment throughput: steps per second of the raw PettingZoo envs and both TorchRL backends.

One step is one world advancing all of its agents, so a batched step of ``B`` worlds counts
``B`` steps. Each configuration runs random actions (drawn before the clock starts) with
auto-resets at the episode length, ``--repeats`` times; the table reports the median and the
spread. Writes ``benchmarks/results/env_speed.{json,md}`` (``--suite foreign``: VMAS against
PettingZoo worlds, ``benchmarks/results/env_speed_foreign.{json,md}``).

From the repository root::

    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.env_speed
    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.env_speed --suite foreign --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from envs import make_env  # noqa: E402
from envs.torchrl import make_torchrl_env  # noqa: E402

NAMES = ("rover_tower", "treasure_collection", "grouped_treasure_collection")
# The original MAAC envs on this machine, one world (issue 3); Grouped CTC has no original.
ORIGINAL = {"rover_tower": 7500.0, "treasure_collection": 1250.0}


def bench_raw(name: str, steps: int, seed: int = 0) -> tuple[float, float]:
    """Steps/s of one PettingZoo ``ParallelEnv`` (reset included when an episode ends).

    Returns:
        ``(per wall-clock second, per second of this process's CPU time)``.
    """
    env = make_env(name)
    rng = np.random.default_rng(seed)
    n_act = [int(env.action_space(a).n) for a in env.possible_agents]
    table = rng.integers(0, n_act, size=(steps, len(n_act)))
    actions = [dict(zip(env.possible_agents, map(int, row))) for row in table]
    env.reset(seed=seed)
    start, cpu = time.perf_counter(), time.process_time()
    for act in actions:
        if not env.agents:
            env.reset()
        env.step(act)
    return steps / (time.perf_counter() - start), steps / (time.process_time() - cpu)


def bench_torchrl(
    name: str, backend: str, num_envs: int, steps: int, seed: int = 0
) -> tuple[float, float]:
    """World-steps/s of ``make_torchrl_env`` via ``step_and_maybe_reset``, as :func:`bench_raw`."""
    env = make_torchrl_env(name, num_envs=num_envs, backend=backend, seed=seed)
    return time_batched(env, num_envs, steps, seed)


def time_batched(env, num_envs: int, steps: int, seed: int = 0) -> tuple[float, float]:
    """World-steps/s (wall, CPU time) of a batched TorchRL env, random actions, auto-resets."""
    spec = env.full_action_spec
    torch.manual_seed(seed)
    actions = [spec.rand() for _ in range(min(steps, 64))]
    td = env.reset()
    td.update(actions[0])
    env.step_and_maybe_reset(td)  # warm caches outside the clock
    td = env.reset()
    start, cpu = time.perf_counter(), time.process_time()
    for i in range(steps):
        td.update(actions[i % len(actions)])
        _, td = env.step_and_maybe_reset(td)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    env.close()
    return steps * num_envs / elapsed, steps * num_envs / cpu


#: the env issue's collection goal: VMAS batches against PettingZoo worlds of MPE2's simple_spread
FOREIGN_KINDS = {
    "mpe2 simple_spread (N=3) pettingzoo x12": ("pettingzoo", "simple_spread", 12, 40),
    "vmas simple_spread (N=3) x12": ("vmas", "simple_spread", 12, 200),
    "vmas simple_spread (N=3) x1024": ("vmas", "simple_spread", 1024, 40),
    "vmas navigation (3 agents) x1024": ("vmas", "navigation", 1024, 40),
}


def bench_foreign(kind: str, scale: float, seed: int) -> tuple[float, float]:
    """World-steps/s of one :data:`FOREIGN_KINDS` entry, built as train.py builds it."""
    source, scenario, num_envs, steps = FOREIGN_KINDS[kind]
    steps = max(5, int(steps * scale))
    if source == "pettingzoo":
        from envs.external import make_pettingzoo_env

        env = make_pettingzoo_env(
            "mpe2.simple_spread_v3:parallel_env",
            kwargs={"N": 3, "max_cycles": 25},
            num_envs=num_envs,
            seed=seed,
        )
    else:
        from torchrl.envs import TransformedEnv

        from envs.vmas import make_vmas_env
        from torchrl_sparse_attn.transforms import SynchronousEpisodes

        env = TransformedEnv(
            make_vmas_env(scenario, num_envs=num_envs, seed=seed, kwargs={"n_agents": 3}),
            SynchronousEpisodes(25),
        )
    return time_batched(env, num_envs, steps, seed)


def run_foreign(repeats: int, scale: float) -> dict:
    rows = []
    for kind in FOREIGN_KINDS:
        samples = [bench_foreign(kind, scale, seed=r) for r in range(repeats)]
        rows.append(
            dict(
                kind=kind,
                samples=[round(w, 1) for w, _ in samples],
                median=round(statistics.median(w for w, _ in samples), 1),
                cpu_median=round(statistics.median(c for _, c in samples), 1),
            )
        )
        print(f"{kind:<42} {rows[-1]['median']:>12,.0f} steps/s", flush=True)
    by = {r["kind"]: r for r in rows}
    base = by["mpe2 simple_spread (N=3) pettingzoo x12"]
    goal = {}
    for kind in ("vmas simple_spread (N=3) x1024", "vmas navigation (3 agents) x1024"):
        ratio = by[kind]["median"] / base["median"]
        goal[f"{kind} >= 5x mpe2 simple_spread pettingzoo x12"] = {
            "ratio": round(ratio, 1),
            "cpu_ratio": round(by[kind]["cpu_median"] / base["cpu_median"], 1),
            "met": ratio >= 5,
        }
    return {"rows": rows, "goals": goal}


def markdown_foreign(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# Collection throughput: VMAS batches vs PettingZoo worlds",
        "",
        "World-steps per second (a batched step of B worlds counts B), random actions, "
        f"auto-reset every 25 steps, median of {result['repeats']} runs; both built as train.py "
        "builds them (`envs.external.make_pettingzoo_env`, `envs.vmas.make_vmas_env`).",
        "",
        f"- Machine: {m['cpu']}, {m['logical_cpus']} logical CPUs; torch {m['torch']}, "
        f"{m['torch_threads']} thread.",
        f"- Command: `{result['command']}`",
        f"- Load average before / after: {result['load_before']} / {result['load_after']}.",
        "",
        "| env | steps/s (wall) | steps/s (CPU time) | runs |",
        "|---|---:|---:|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['kind']} | {r['median']:,.0f} | {r['cpu_median']:,.0f} | {r['samples']} |"
        )
    lines += ["", "| goal | ratio (wall) | ratio (CPU time) | met |", "|---|---:|---:|:---:|"]
    for goal, g in result["goals"].items():
        lines.append(
            f"| {goal} | {g['ratio']}x | {g['cpu_ratio']}x | {'yes' if g['met'] else 'no'} |"
        )
    lines += ["", result["note"], ""]
    return "\n".join(lines)


def configurations(scale: float) -> list[dict]:
    """What to run and for how many (batched) steps: about a second each at ``scale=1``."""
    out = []
    for name in NAMES:
        ctc_like = name != "rover_tower"
        out.append(
            dict(
                name=name,
                kind="raw ParallelEnv",
                backend=None,
                num_envs=1,
                steps=int((3000 if ctc_like else 8000) * scale),
            )
        )
        out.append(
            dict(
                name=name,
                kind="pettingzoo x12",
                backend="pettingzoo",
                num_envs=12,
                steps=int((40 if ctc_like else 80) * scale),
            )
        )
        out.append(
            dict(
                name=name,
                kind="vectorized x12",
                backend="vectorized",
                num_envs=12,
                steps=int((1000 if ctc_like else 2000) * scale),
            )
        )
        out.append(
            dict(
                name=name,
                kind="vectorized x1024",
                backend="vectorized",
                num_envs=1024,
                steps=int((40 if ctc_like else 150) * scale),
            )
        )
    for c in out:
        c["steps"] = max(c["steps"], 5)
    return out


def machine() -> dict:
    from torchrl_sparse_attn.hardware import cpu_model

    cpu = cpu_model()
    return {
        "cpu": cpu,
        "logical_cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
    }


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def run(repeats: int, scale: float, names: tuple[str, ...]) -> dict:
    rows = []
    for cfg in configurations(scale):
        if cfg["name"] not in names:
            continue
        samples, cpu_samples = [], []
        for r in range(repeats):
            if cfg["backend"] is None:
                wall, cpu = bench_raw(cfg["name"], cfg["steps"], seed=r)
            else:
                wall, cpu = bench_torchrl(
                    cfg["name"], cfg["backend"], cfg["num_envs"], cfg["steps"], seed=r
                )
            samples.append(wall)
            cpu_samples.append(cpu)
        row = dict(
            cfg,
            samples=[round(s, 1) for s in samples],
            median=round(statistics.median(samples), 1),
            min=round(min(samples), 1),
            max=round(max(samples), 1),
            cpu_samples=[round(s, 1) for s in cpu_samples],
            cpu_median=round(statistics.median(cpu_samples), 1),
        )
        rows.append(row)
        print(
            f"{row['name']:<28} {row['kind']:<18} {row['median']:>12,.0f} steps/s "
            f"(min {row['min']:,.0f}, max {row['max']:,.0f}; per CPU-second "
            f"{row['cpu_median']:,.0f})",
            flush=True,
        )
    return {"rows": rows, "goals": goals(rows)}


def _median(rows, name, kind, field="median"):
    for r in rows:
        if r["name"] == name and r["kind"] == kind:
            return r[field]
    return None


def goals(rows) -> dict:
    """The issue's goals, judged on wall-clock medians (``cpu_ratio``: the same on CPU time)."""
    out = {}
    raw_ctc = _median(rows, "treasure_collection", "raw ParallelEnv")
    if raw_ctc is not None:
        ratio = raw_ctc / ORIGINAL["treasure_collection"]
        cpu = _median(rows, "treasure_collection", "raw ParallelEnv", "cpu_median")
        out["raw ParallelEnv >= 5x original on CTC"] = {
            "ratio": round(ratio, 2),
            "cpu_ratio": round(cpu / ORIGINAL["treasure_collection"], 2),
            "met": ratio >= 5,
        }
    for name in NAMES:
        vec, pz = _median(rows, name, "vectorized x12"), _median(rows, name, "pettingzoo x12")
        if vec is not None and pz is not None:
            cpu = _median(rows, name, "vectorized x12", "cpu_median") / _median(
                rows, name, "pettingzoo x12", "cpu_median"
            )
            out[f"vectorized x12 >= 20x pettingzoo x12 ({name})"] = {
                "ratio": round(vec / pz, 1),
                "cpu_ratio": round(cpu, 1),
                "met": vec / pz >= 20,
            }
    return out


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# Environment throughput",
        "",
        "Steps per second, one step = one world advancing all its agents (a batched step of B "
        "worlds counts B). Random actions drawn before timing, auto-reset at the episode "
        f"length, median of {result['repeats']} runs (min-max in brackets).",
        "",
        f"- Machine: {m['cpu']}, {m['logical_cpus']} logical CPUs ({m['platform']}); Python "
        f"{m['python']}, numpy {m['numpy']}, torch {m['torch']} with {m['torch_threads']} thread.",
        f"- Command: `{result['command']}`",
        f"- Load average before / after: {result['load_before']} / {result['load_after']}.",
        "",
        "| env | raw ParallelEnv | pettingzoo x12 | vectorized x12 | vectorized x1024 | "
        "original MAAC (1 world) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    rows = result["rows"]
    kinds = ("raw ParallelEnv", "pettingzoo x12", "vectorized x12", "vectorized x1024")
    for name in NAMES:
        cells = []
        for kind in kinds:
            r = next((r for r in rows if r["name"] == name and r["kind"] == kind), None)
            cells.append(
                "-" if r is None else f"{r['median']:,.0f} ({r['min']:,.0f}-{r['max']:,.0f})"
            )
        orig = ORIGINAL.get(name)
        cells.append(f"~{orig:,.0f}" if orig else "n/a")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "The same runs per second of the benchmark process's own CPU time (median). It leaves "
        "out the time the scheduler gave other processes, so it approaches an idle machine's "
        "rate when jobs share the CPU; it still counts the slowdown from shared caches and "
        "hypervisor steal, so an idle machine can be faster than both tables.",
        "",
        "| env | " + " | ".join(kinds) + " |",
        "|---|" + "---:|" * len(kinds),
    ]
    for name in NAMES:
        cells = []
        for kind in kinds:
            r = next((r for r in rows if r["name"] == name and r["kind"] == kind), None)
            cells.append("-" if r is None else f"{r['cpu_median']:,.0f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "| goal | ratio (wall) | ratio (CPU time) | met (wall) |",
        "|---|---:|---:|:---:|",
    ]
    for goal, g in result["goals"].items():
        met = "yes" if g["met"] else "no"
        lines.append(f"| {goal} | {g['ratio']}x | {g['cpu_ratio']}x | {met} |")
    lines += ["", result["note"], ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    """Runs the benchmark and writes the JSON and markdown results.

    Args:
        argv: command-line arguments without the program name. Defaults to ``None``.

    Returns:
        The exit status.

    Examples:
        >>> main(["--repeats", "1", "--scale", "0.01", "--envs", "rover_tower",
        ...       "--no-write"])  # doctest: +SKIP
        0
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--scale",
        type=float,
        default=1.0,
        help="multiply every run's step count (1.0: about a second per run)",
    )
    parser.add_argument("--envs", nargs="+", default=list(NAMES), choices=NAMES)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    parser.add_argument(
        "--note",
        default="The CPU was shared with other jobs during this run "
        "(see the load average); rerun on an idle machine for final numbers.",
    )
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument(
        "--suite",
        choices=("paper", "foreign"),
        default="paper",
        help="paper: the paper's envs (env_speed.md); foreign: VMAS vs PettingZoo "
        "(env_speed_foreign.md)",
    )
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.scale <= 0:
        parser.error("--repeats must be >= 1 and --scale > 0")
    torch.set_num_threads(1)
    command = "OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.env_speed " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    load_before = load_average()
    if args.suite == "foreign":
        result = run_foreign(args.repeats, args.scale)
    else:
        result = run(args.repeats, args.scale, tuple(args.envs))
    result.update(
        machine=machine(),
        repeats=args.repeats,
        scale=args.scale,
        command=command.strip(),
        load_before=load_before,
        load_after=load_average(),
        note=args.note,
        date=time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        original_maac_steps_per_s=ORIGINAL,
    )
    for goal, g in result["goals"].items():
        print(f"{goal}: {g['ratio']}x -> {'met' if g['met'] else 'MISSED'}")
    if not args.no_write:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        stem = "env_speed_foreign" if args.suite == "foreign" else "env_speed"
        write = markdown_foreign if args.suite == "foreign" else markdown
        (out / f"{stem}.json").write_text(json.dumps(result, indent=2) + "\n")
        (out / f"{stem}.md").write_text(write(result))
        print(f"wrote {out / (stem + '.json')} and {out / (stem + '.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

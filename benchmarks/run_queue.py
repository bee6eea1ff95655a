"""The reproduction's run queue: start, resume or skip each planned run; export its evidence.

    python -m benchmarks.run_queue plan                     # the runs, in order, and their state
    python -m benchmarks.run_queue run --workers 2          # resume what is unfinished, then go on
    python -m benchmarks.run_queue run --only rover_tower/softmax/seed1
    python -m benchmarks.run_queue export                   # evidence of every run -> results/runs

A run lives in ``runs/repro/<env>/<arm>/seed<k>`` (ignored by git). Its state is read from that
directory alone: ``final_model.pt`` means finished, a checkpoint under ``checkpoints/`` means
resumable (``train.py resume=<dir>``), anything else starts it afresh (a run whose checkpoint
was lost with its machine starts over, and ``plan`` says so). The queue can be killed at any
moment: the next ``run`` begins by resuming the unfinished runs. Killing the queue alone leaves
its training processes running; a queue started beside them counts each against ``--workers``
(its ``queue.lock``) and exports it when it ends, so a new order or plan can take over without
stopping a run or putting more torch processes than cores on the machine.

``export`` copies the evidence that git keeps into ``results/runs/<env>/<arm>/seed<k>/``: the
resolved ``config.yaml``, ``metrics.csv``, ``attention_stats.json`` (the statistics of every
attention snapshot, :func:`torchrl_sparse_attn.analysis.snapshot_record`) and, once finished,
the binaries: ``final_model.pt`` and one compact copy of the last attention snapshot (32 of
its samples, :func:`compact_snapshot`: ~90 KB for Grouped CTC instead of 690 KB). A run
exported before it finished is marked ``partial`` in ``evidence.json`` and exports text only,
so that a run's binaries enter the repository once. ``evidence.json`` lists every file's
size. The replay buffer and checkpoints stay in ``runs/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

RUNS_ROOT = os.path.join(ROOT, "runs", "repro")
EVIDENCE_ROOT = os.path.join(ROOT, "results", "runs")


@dataclasses.dataclass(frozen=True)
class PlannedRun:
    """One training run of the plan: its place and its ``train.py`` overrides."""

    env: str
    arm: str
    seed: int
    episodes: int
    #: episodes between greedy evaluations (48 episodes) and attention snapshots; ``None``
    #: keeps the env preset's own
    eval_every: int | None
    overrides: tuple[str, ...] = ()
    #: how the env is chosen; default: the preset named ``env`` on the vectorized backend
    env_overrides: tuple[str, ...] = ()
    #: where the run directories live; default: :data:`RUNS_ROOT`
    root: str | None = None

    @property
    def name(self) -> str:
        return f"{self.env}/{self.arm}/seed{self.seed}"

    @property
    def run_dir(self) -> str:
        return os.path.join(self.root or RUNS_ROOT, self.env, self.arm, f"seed{self.seed}")

    @property
    def evidence_dir(self) -> str | None:
        """Where ``export`` puts its evidence; None for runs outside the queue's own root."""
        if self.root is not None:
            return None
        return os.path.join(EVIDENCE_ROOT, self.env, self.arm, f"seed{self.seed}")

    def train_args(self) -> list[str]:
        env = self.env_overrides or (f"env={self.env}", "env.backend=vectorized")
        evaluation = (
            ()
            if self.eval_every is None
            else (
                f"experiment.eval_every_episodes={self.eval_every}",
                "experiment.eval_episodes=48",
                f"experiment.attention_every_episodes={self.eval_every}",
            )
        )
        return [
            *env,
            *arm_overrides(self.arm),
            f"seed={self.seed}",
            f"experiment.episodes={self.episodes}",
            *evaluation,
            "num_threads=1",
            "precision=fp32",
            "experiment.checkpoint_every_updates=1000",
            *self.overrides,
            f"hydra.run.dir={self.run_dir}",
        ]


#: normalizer settings by arm name (the directory name under results/runs/<env>/)
ARMS = {
    "softmax": ("attn=softmax",),
    "sparsemax-g1": ("attn=sparsemax", "attn.gamma=1"),
    "sparsemax-g0.1": ("attn=sparsemax", "attn.gamma=0.1"),
    "sparsemax-g0.01": ("attn=sparsemax", "attn.gamma=0.01"),
    # γ learned per head from γ = 1 (issue #14)
    "sparsemax-learned": ("attn=sparsemax", "attn.gamma=1", "attn.learn_gamma=true"),
    # γ annealed exponentially from 1 to 0.01 (the episodes are the run's: see beyond_plan)
    "sparsemax-annealed": (
        "attn=sparsemax",
        "attn.gamma=1",
        "attn.gamma_schedule=exponential",
        "attn.gamma_final=0.01",
    ),
}


def arm_overrides(arm: str) -> tuple[str, ...]:
    """The ``train.py`` overrides of an arm: a name of :data:`ARMS`, or ``sparsemax-g<γ>``."""
    if arm in ARMS:
        return ARMS[arm]
    if arm.startswith("sparsemax-g"):
        try:
            gamma = float(arm[len("sparsemax-g") :])
        except ValueError:
            gamma = math.nan
        if gamma > 0 and math.isfinite(gamma):
            return ("attn=sparsemax", f"attn.gamma={gamma:g}")
    raise ValueError(
        f"arm {arm!r}: expected one of {sorted(ARMS)} or sparsemax-g<γ> with a finite γ > 0"
    )


def sweep_plan(envs, episodes, seeds, gammas, root: str, extra=()) -> list[PlannedRun]:
    """The paper's comparison on ``envs``: MAAC (softmax) and γ-sparsemax per γ, over the seeds.

    ``episodes`` is one count per env; the env presets keep their own evaluation schedule
    unless ``extra`` (overrides for every run) changes it.
    """
    arms = ["softmax", *(f"sparsemax-g{g:g}" for g in gammas)]
    for arm in arms:
        arm_overrides(arm)  # a bad γ fails here, before any run starts
    return [
        PlannedRun(
            env,
            arm,
            seed,
            ep,
            None,
            overrides=tuple(extra),
            env_overrides=(f"env={env}",),
            root=root,
        )
        for env, ep in zip(envs, episodes)
        for arm in arms
        for seed in seeds
    ]


def reproduction_plan() -> list[PlannedRun]:
    """The reproduction issue's budget, ordered so that every comparison fills in seed by seed.

    Episode counts are the issue's rounded up to a multiple of the 12 worlds (episodes end
    together in all worlds).
    """
    plan = [
        # MAAC's own task first: never run before, and a pair finishes within one working stretch
        PlannedRun("treasure_collection", arm, 0, 1_008, 100)
        for arm in ("softmax", "sparsemax-g0.1")
    ]
    rt_arms = ("softmax", "sparsemax-g0.1", "sparsemax-g1", "sparsemax-g0.01")
    for seed in (0, 1, 2):
        # seed 2: the fixed γ arms first, as the adaptive-γ comparison of the beyond-the-paper
        # issue waits on their third seed (softmax's third seed only completes the fidelity
        # and claims tables, which wait on Grouped CTC anyway)
        arms = rt_arms if seed < 2 else (*rt_arms[1:], rt_arms[0])
        plan += [PlannedRun("rover_tower", arm, seed, 10_008, 500) for arm in arms]
        if seed == 1:
            plan += [
                PlannedRun("treasure_collection", arm, 1, 1_008, 100)
                for arm in ("softmax", "sparsemax-g0.1")
            ]
    for seed in (0, 1):
        plan += [
            PlannedRun("grouped_treasure_collection", arm, seed, 2_004, 100)
            for arm in ("softmax", "sparsemax-g1", "sparsemax-g0.1")
        ]
    # issue #24: the paper's seed counts (5 runs a curve, its Fig. 3a); CTC first, the shorter
    for seed in (2, 3, 4):
        plan += [
            PlannedRun("treasure_collection", arm, seed, 1_008, 100)
            for arm in ("softmax", "sparsemax-g0.1")
        ]
    for seed in (2, 3, 4):
        plan += [
            PlannedRun("grouped_treasure_collection", arm, seed, 2_004, 100)
            for arm in ("softmax", "sparsemax-g1", "sparsemax-g0.1")
        ]
    # issue #24: does either arm come to attend to its team given 3x the budget? From scratch
    # (the committed seed-0 runs have no checkpoint left); the first 2,004 episodes are those of
    # the committed seed-0 runs where code and CPU kind are the same
    plan += [
        PlannedRun(
            "grouped_treasure_collection_6000",
            arm,
            0,
            6_000,
            100,
            env_overrides=("env=grouped_treasure_collection", "env.backend=vectorized"),
        )
        for arm in ("softmax", "sparsemax-g0.1")
    ]
    return plan


def environments_plan() -> list[PlannedRun]:
    """The env issue's learning checks: MPE2 simple_spread (N = 3) and VMAS navigation (3
    agents), softmax and γ-sparsemax γ = 0.1, 3 seeds, budgets under 10 minutes a run.

    simple_spread uses batches of 256 and updates every 25 transitions: with MAAC's batch of
    1024 every 100 transitions (``simple_spread_batch1024``, seed 0, kept as evidence) it did not
    leave the random policy's return within the budget on this project's CPU.
    """
    spread = ("env=simple_spread",)
    envs = {
        "simple_spread": (1_008, 252, (*spread, "algo.batch_size=256", "algo.steps_per_update=25")),
        "vmas_navigation": (
            384,
            96,
            (
                "env=vmas",
                "env.scenario=navigation",
                "+env.kwargs.n_agents=3",
                "env.episode_length=50",
            ),
        ),
    }
    plan = [
        PlannedRun("simple_spread_batch1024", arm, 0, 1_008, 252, env_overrides=spread)
        for arm in ("softmax", "sparsemax-g0.1")
    ]
    return plan + [
        PlannedRun(env, arm, seed, episodes, every, env_overrides=overrides)
        for seed in (0, 1, 2)
        for env, (episodes, every, overrides) in envs.items()
        for arm in ("softmax", "sparsemax-g0.1")
    ]


def continuous_plan() -> list[PlannedRun]:
    """Issue #28's learning checks: continuous VMAS navigation (3 agents) with softmax and
    γ-sparsemax γ = 0.1 over 3 seeds (``algo=maac_continuous``: tanh-Gaussian policies, a
    learned temperature), SISL pursuit (8 pursuers, 7 x 7 x 3 grids flattened, discrete), and
    continuous VMAS balance, each run under 10 minutes on this project's 2-core CPU."""
    navigation = (
        "env=vmas",
        "env.scenario=navigation",
        "+env.kwargs.n_agents=3",
        "env.episode_length=50",
        "env.continuous_actions=true",
        "algo=maac_continuous",
    )
    pursuit = (
        "env=pettingzoo",
        "env.factory=pettingzoo.sisl.pursuit_v5:parallel_env",
        "+env.kwargs.max_cycles=25",
        "env.episode_length=25",
    )
    balance = (
        "env=vmas",
        "env.scenario=balance",
        "+env.kwargs.n_agents=3",
        "env.episode_length=50",
        "env.continuous_actions=true",
        "algo=maac_continuous",
    )
    plan = [
        PlannedRun("vmas_navigation_continuous", arm, seed, 384, 96, env_overrides=navigation)
        for seed in (0, 1, 2)
        for arm in ("softmax", "sparsemax-g0.1")
    ]
    plan += [
        PlannedRun("pursuit", arm, seed, 480, 120, env_overrides=pursuit)
        for seed in (0, 1, 2)
        for arm in ("softmax",)
    ]
    plan += [
        PlannedRun("vmas_balance_continuous", arm, 0, 384, 96, env_overrides=balance)
        for arm in ("softmax", "sparsemax-g0.1")
    ]
    return plan


def beyond_plan() -> list[PlannedRun]:
    """Issue #14's runs: Rover-Tower at 16 and 32 agents (shared parameters), and annealed and
    learned γ at 8 agents with the reproduction's budget and seeds."""
    shared = ("algo.share_critic_params=true", "algo.share_policy_params=true")
    plan = []
    for seed in (0, 1):
        for arm in ("softmax", "sparsemax-g0.1", "sparsemax-learned"):
            plan.append(
                PlannedRun(
                    "rover_tower_n_pairs8",
                    arm,
                    seed,
                    3_000,
                    300,
                    overrides=shared,
                    env_overrides=(
                        "env=rover_tower",
                        "env.backend=vectorized",
                        "+env.options.n_pairs=8",
                    ),
                )
            )
    for seed in (0, 1):
        for arm in ("softmax", "sparsemax-g0.1"):
            plan.append(
                PlannedRun(
                    "rover_tower_n_pairs16",
                    arm,
                    seed,
                    2_004,
                    300,
                    overrides=shared,
                    env_overrides=(
                        "env=rover_tower",
                        "env.backend=vectorized",
                        "+env.options.n_pairs=16",
                    ),
                )
            )
    for seed in (0, 1, 2):
        plan.append(PlannedRun("rover_tower", "sparsemax-learned", seed, 10_008, 500))
        plan.append(
            PlannedRun(
                "rover_tower",
                "sparsemax-annealed",
                seed,
                10_008,
                500,
                overrides=("attn.gamma_anneal_episodes=5004",),  # the first half
            )
        )
    return plan


PLANS = {
    "reproduction": reproduction_plan,
    "environments": environments_plan,
    "beyond": beyond_plan,
    "continuous": continuous_plan,
}


# --------------------------------------------------------------------------- state
def run_state(run: PlannedRun) -> str:
    """``finished``, ``resumable``, ``started`` (no checkpoint yet: restarts) or ``new``."""
    d = run.run_dir
    if os.path.exists(os.path.join(d, "final_model.pt")):
        return "finished"
    # finished on an earlier machine: its evidence is committed, its run directory gone
    evidence = run.evidence_dir
    if (
        evidence is not None
        and not os.path.isdir(d)
        and os.path.exists(os.path.join(evidence, "final_model.pt"))
    ):
        return "finished"
    checkpoints = os.path.join(d, "checkpoints")
    if os.path.isdir(checkpoints) and any(
        n.startswith("checkpoint-") for n in os.listdir(checkpoints)
    ):
        return "resumable"
    if os.path.exists(os.path.join(d, "config.yaml")):
        return "started"
    return "new"


def last_logged_episode(run_dir: str) -> int | None:
    path = os.path.join(run_dir, "metrics.csv")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        lines = [ln for ln in f.read().splitlines() if ln.strip()]
    if len(lines) < 2:
        return None
    return int(float(lines[-1].split(",", 1)[0]))


def command(run: PlannedRun) -> list[str]:
    train = [sys.executable, os.path.join(ROOT, "train.py")]
    if run_state(run) == "resumable":
        return [*train, f"resume={run.run_dir}"]
    return [*train, *run.train_args()]


def _restart_fresh(run: PlannedRun) -> None:
    """A run without a checkpoint restarts from scratch: its partial outputs would mix in."""
    if run_state(run) == "started":
        stale = run.run_dir + f".lost-{int(time.time())}"
        os.rename(run.run_dir, stale)
        print(f"{run.name}: no checkpoint left, restarting (old outputs in {stale})", flush=True)


# --------------------------------------------------------------------------- running
LOCK = "queue.lock"
#: the commit of the code that trained a run, one line per start or resume (a run resumed from
#: another commit shows two different lines: the evidence says so)
COMMIT_FILE = "commits.txt"


def _git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return out.stdout.strip() + ("-dirty" if dirty else "")


#: read once, when the queue starts: the code it launches is the code of this checkout then
CODE_COMMIT = _git_commit()


def _record_commit(run: PlannedRun) -> None:
    with open(os.path.join(run.run_dir, COMMIT_FILE), "a") as f:
        f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {CODE_COMMIT}\n")


def run_commits(run_dir: str) -> list[str]:
    """The distinct commits that started or resumed the run, in order."""
    try:
        lines = open(os.path.join(run_dir, COMMIT_FILE)).read().split()
    except OSError:
        return []
    commits = lines[1::2]
    return list(dict.fromkeys(commits))


#: seconds between looks at runs training under another queue
POLL_S = 10.0


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a process that has exited but whose parent has not reaped it yet (a zombie) is not alive
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def running_elsewhere(run: PlannedRun) -> bool:
    """Another queue's training process is alive on this run (its ``queue.lock``)."""
    path = os.path.join(run.run_dir, LOCK)
    try:
        pid = int(open(path).read().strip())
    except (OSError, ValueError):
        return False
    return pid != os.getpid() and _pid_alive(pid)


def run_queue(runs: list[PlannedRun], workers: int, export_each: bool = True) -> int:
    """Run ``runs`` ``workers`` at a time (one torch thread each), unfinished ones first.

    Runs of ``runs`` still training under an earlier queue (an alive ``queue.lock``) take a
    worker slot each until they end, so that a restarted queue never puts more torch processes
    than ``workers`` on the cores; their evidence is exported when they end, as this queue's
    own runs' is. Returns the number of runs that failed.
    """
    order = sorted(
        (r for r in runs if run_state(r) != "finished"),
        key=lambda r: run_state(r) != "resumable",
    )
    elsewhere = [r for r in order if running_elsewhere(r)]
    order = [r for r in order if r not in elsewhere]
    for run in elsewhere:
        print(f"{run.name}: running in another queue; it takes a worker until it ends", flush=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    running: list[tuple[PlannedRun, subprocess.Popen]] = []
    failures = 0
    while order or running or elsewhere:
        for run in [r for r in elsewhere if not running_elsewhere(r)]:
            elsewhere.remove(run)
            state = run_state(run)
            stamp = time.strftime("%H:%M:%S")
            print(f"{stamp} {run.name}: ended in another queue ({state})", flush=True)
            if state != "finished":  # stopped before its end: this queue resumes it
                order.insert(0, run)
            elif export_each:
                export_run(run)
        while order and len(running) + len(elsewhere) < workers:
            run = order.pop(0)
            if run_state(run) == "finished":
                print(f"{run.name}: finished elsewhere, skipped", flush=True)
                continue
            if running_elsewhere(run):  # another queue took it up since this one started
                print(f"{run.name}: running in another queue; it takes a worker", flush=True)
                elsewhere.append(run)
                continue
            _restart_fresh(run)
            os.makedirs(run.run_dir, exist_ok=True)
            _record_commit(run)
            cmd = command(run)
            log = open(os.path.join(run.run_dir, "queue.log"), "a")
            log.write(f"\n# {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(cmd)}\n")
            log.flush()
            print(f"{time.strftime('%H:%M:%S')} start {run.name}: {' '.join(cmd[2:])}", flush=True)
            proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
            with open(os.path.join(run.run_dir, LOCK), "w") as f:
                f.write(str(proc.pid))
            running.append((run, proc))
        for item in list(running):
            run, proc = item
            if proc.poll() is None:
                continue
            running.remove(item)
            ok = proc.returncode == 0 and run_state(run) == "finished"
            failures += not ok
            status = "finished" if ok else f"FAILED (exit {proc.returncode}, see queue.log)"
            print(f"{time.strftime('%H:%M:%S')} {run.name}: {status}", flush=True)
            if export_each:
                export_run(run)
        if running:
            try:
                running[0][1].wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        elif elsewhere:
            time.sleep(POLL_S)
    return failures


# --------------------------------------------------------------------------- evidence
#: samples of the last attention snapshot that a finished run's evidence keeps (of the 256 the
#: trainer saves): enough for the heatmaps and the ground truth; every snapshot's statistics
#: are computed from the full snapshots and kept in attention_stats.json
COMPACT_SAMPLES = 32
#: what a partial export writes: text only, never the binaries (model, snapshot)
TEXT_EVIDENCE = ("config.yaml", "metrics.csv")


def compact_snapshot(src: str, dst: str, samples: int = COMPACT_SAMPLES) -> dict:
    """Write a small copy of the attention snapshot ``src`` to ``dst``: ``samples`` of its
    samples, evenly spaced, with the weights in float32 (float16 would flush small softmax
    weights to 0 and fake sparsity) and the observations in float16 (they only serve to find
    the ground truth). The copy reads back with
    :func:`torchrl_sparse_attn.analysis.load_attention_snapshots` like the original; its
    ``_meta`` says which samples it kept (``samples``) of how many (``samples_total``).
    Returns that ``_meta``."""
    import torch

    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    raw = torch.load(src, map_location="cpu", weights_only=True)
    meta = dict(raw["_meta"])
    groups = [g for g in meta["groups"] if g in raw]
    total = int(raw[groups[0]].shape[0]) if groups else 0
    keep = min(samples, total)
    index = torch.arange(keep) * total // max(keep, 1)  # evenly spaced, distinct
    payload = {g: raw[g].index_select(0, index).float().clone() for g in groups}
    payload["_observation"] = {
        g: o.index_select(0, index).to(torch.float16).clone()
        for g, o in raw.get("_observation", {}).items()
    }
    meta["samples"] = index.tolist()
    meta["samples_total"] = total
    payload["_meta"] = meta
    tmp = dst + ".tmp"
    torch.save(payload, tmp)
    os.replace(tmp, dst)
    return meta


def _evidence_bytes(dst: str) -> dict[str, int]:
    """The size of every file of an evidence directory, by its path there."""
    sizes = {}
    for dirpath, _dirnames, filenames in os.walk(dst):
        for name in filenames:
            path = os.path.join(dirpath, name)
            sizes[os.path.relpath(path, dst)] = os.path.getsize(path)
    return dict(sorted(sizes.items()))


def _committed(path: str) -> bool:
    """Whether git tracks ``path`` (committed evidence, which an export never shrinks); True
    where git cannot tell."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--error-unmatch", os.path.abspath(path)],
            cwd=os.path.dirname(os.path.abspath(path)),
            capture_output=True,
        )
    except OSError:
        return True
    return out.returncode == 0 or b"not a git repository" in out.stderr


def export_run(run: PlannedRun) -> str | None:
    """Copy ``run``'s evidence into ``results/runs``; returns the directory, or None if none.

    Every export writes text: ``config.yaml``, ``metrics.csv``, ``attention_stats.json`` (the
    statistics of every attention snapshot, from the full snapshots) and ``evidence.json``.
    Binaries only once the run has finished, so that a run's binaries are committed once:
    ``final_model.pt`` and one compact copy of its last attention snapshot
    (:func:`compact_snapshot`). A partial export writes no binary and removes none; a finished
    run's snapshot that git already tracks is never replaced by a compact one (committed
    evidence is not shrunk), an untracked one is (e.g. evidence copied from another checkout's
    export).
    """
    from omegaconf import OmegaConf

    from envs.ground_truth import run_ground_truth
    from torchrl_sparse_attn.analysis import (
        ATTENTION_RECORDS,
        load_attention_snapshots,
        snapshot_record,
    )

    src = run.run_dir
    dst = run.evidence_dir
    if dst is None or not os.path.exists(os.path.join(src, "metrics.csv")):
        return None
    state = run_state(run)
    finished = state == "finished" and os.path.exists(os.path.join(src, "final_model.pt"))
    evidence_path = os.path.join(dst, "evidence.json")
    exported_finished = False
    if os.path.exists(evidence_path):
        with open(evidence_path) as f:
            exported_finished = json.load(f).get("state") == "finished"
    os.makedirs(dst, exist_ok=True)
    for name in TEXT_EVIDENCE + (("final_model.pt",) if finished else ()):
        if os.path.exists(os.path.join(src, name)):
            shutil.copy2(os.path.join(src, name), os.path.join(dst, name))
    cfg = OmegaConf.to_container(OmegaConf.load(os.path.join(src, "config.yaml")), resolve=True)
    snaps = load_attention_snapshots(src)
    records = [
        snapshot_record(s, run_ground_truth(cfg["env"], s["observation"], s["groups"]))
        for s in snaps
    ]
    with open(os.path.join(dst, ATTENTION_RECORDS), "w") as f:
        json.dump(records, f, indent=1)
    compact = None
    att = os.path.join(dst, "attention")
    if finished and snaps:
        target = os.path.join(att, os.path.basename(snaps[-1]["path"]))
        if exported_finished and os.path.exists(target) and _committed(target):
            compact = "kept: the committed snapshot of the earlier finished export"
        else:
            if os.path.isdir(att):
                shutil.rmtree(att)
            os.makedirs(att)
            meta = compact_snapshot(snaps[-1]["path"], target)
            compact = {"samples": len(meta["samples"]), "of": meta["samples_total"]}
    sizes = {k: v for k, v in _evidence_bytes(dst).items() if k != "evidence.json"}
    with open(evidence_path, "w") as f:
        json.dump(
            {
                "run": run.name,
                "state": "finished" if finished else "partial",
                "last_logged_episode": last_logged_episode(src),
                "planned_episodes": run.episodes,
                "snapshots": len(snaps),
                "commits": run_commits(src),
                "compact_snapshot": compact,
                # every other file of the evidence: what the export adds to the repository
                "bytes": sizes,
            },
            f,
            indent=1,
        )
    if finished:
        # the replay chunks (5.5-6.6 GiB a run) serve only a resume; a finished run needs none
        shutil.rmtree(os.path.join(src, "buffer"), ignore_errors=True)
    return dst


# --------------------------------------------------------------------------- cli
def _select(plan: list[PlannedRun], only: list[str] | None) -> list[PlannedRun]:
    if not only:
        return plan
    names = {r.name: r for r in plan}
    bad = [o for o in only if not any(n.startswith(o) for n in names)]
    if bad:
        raise SystemExit(f"error: --only {bad} matches no planned run; planned: {sorted(names)}")
    return [r for r in plan if any(r.name.startswith(o) for o in only)]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--plan", choices=sorted(PLANS), default="reproduction")
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser("plan", help="the planned runs in order and the state of each")
    run = sub.add_parser("run", help="resume the unfinished runs, then start the others")
    run.add_argument("--workers", type=int, default=2, help="runs at once (one thread each)")
    run.add_argument("--only", nargs="*", help="run-name prefixes, e.g. rover_tower/softmax")
    ex = sub.add_parser("export", help="copy every run's evidence into results/runs")
    ex.add_argument("--only", nargs="*")
    ex.add_argument(
        "--runs-root",
        help="where the run directories are (default: runs/repro), e.g. the runs/repro of a git "
        "worktree whose queue trained them: their evidence is exported by this checkout's code",
    )
    args = parser.parse_args(argv)
    if args.cmd == "export" and args.runs_root is not None:
        if not os.path.isdir(args.runs_root):
            raise SystemExit(f"error: --runs-root {args.runs_root!r} is not a directory")
        global RUNS_ROOT
        RUNS_ROOT = os.path.abspath(args.runs_root)
    plan = PLANS[args.plan]()
    if args.cmd == "plan":
        for r in plan:
            last = last_logged_episode(r.run_dir)
            done = "" if last is None else f" (logged to episode {last})"
            print(f"{r.name:45s} {r.episodes:6d} episodes  {run_state(r)}{done}")
        return
    runs = _select(plan, args.only)
    if args.cmd == "run":
        if args.workers < 1:
            raise SystemExit(f"error: --workers must be >= 1, got {args.workers}")
        sys.exit(1 if run_queue(runs, args.workers) else 0)
    for r in runs:
        out = export_run(r)
        if out:
            print(f"{r.name}: {run_state(r)} -> {os.path.relpath(out, ROOT)}")


if __name__ == "__main__":
    main()

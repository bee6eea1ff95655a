"""Export the evidence of a sweep's runs, what git keeps of each, into ``results/runs``.

    python -m benchmarks.export runs/reproduction                  # every run -> results/runs
    python -m benchmarks.export runs/reproduction --only rover_tower/softmax treasure_collection
    python -m benchmarks.export ../other-checkout/runs/repro --out /tmp/evidence

A sweep directory holds its runs as ``<dir>/<env>/<arm>/seed<k>`` (train.py's multirun layout,
``hydra.sweep.subdir``; other overrides may follow the seed, ``seed0,algo.tau=0.01``). Each run
goes to ``<out>/<env>/<arm>/seed<k>/``: its resolved ``config.yaml``, ``metrics.csv``,
``attention_stats.json`` (the statistics of every attention snapshot,
:func:`torchrl_sparse_attn.analysis.snapshot_record`) and, once finished (its final model
reached the budget of its own config, :func:`torchrl_sparse_attn.training.run_dir.run_state`),
the binaries: ``final_model.pt`` and one compact copy of the last attention snapshot (32 of its
samples, :func:`compact_snapshot`: ~90 KB for Grouped CTC instead of 690 KB). A run exported
before it finished is marked ``partial`` in ``evidence.json`` and exports text only, so that a
run's binaries enter the repository once. ``evidence.json`` lists every file's size and the
commits of the code that trained the run (its ``commits.txt``). The sweep directory is only
read, unless ``--drop-replay`` removes the replay chunks of the finished runs (5.5-6.6 GiB a
run at the paper's buffer; they serve only to resume or extend a run).

The sweep configs (``conf/sweep/``) run the same export when each job ends: their
``hydra/callbacks=export_evidence`` is :class:`ExportEvidence`, which a plain run or sweep can
use too (``python train.py -m env=rover_tower seed=0,1 hydra/callbacks=export_evidence``). It
exports a job's run into ``<out>/<its hydra.sweep.subdir>``, the name of its directory in a
sweep: finished, with its binaries; stopped before its budget, as text marked partial; skipped
because it had finished, again, changing nothing committed. An export that fails there is one
warning line, and the sweep's other jobs go on (this command redoes it).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shutil
import subprocess
import sys
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: where the evidence is committed
EVIDENCE_ROOT = os.path.join(ROOT, "results", "runs")

#: samples of the last attention snapshot that a finished run's evidence keeps (of the 256 the
#: trainer saves): enough for the heatmaps and the ground truth; every snapshot's statistics
#: are computed from the full snapshots and kept in attention_stats.json
COMPACT_SAMPLES = 32
#: what a partial export writes: text only, never the binaries (model, snapshot)
TEXT_EVIDENCE = ("config.yaml", "metrics.csv")
#: the last part of a run's directory in a sweep: its seed, then any other overrides
SEED_DIR = re.compile(r"seed\d+(,.*)?")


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


def last_logged_episode(run_dir: str) -> int | None:
    """The episodes of the last row of the run's ``metrics.csv``, or None without one."""
    path = os.path.join(run_dir, "metrics.csv")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        lines = [ln for ln in f.read().splitlines() if ln.strip()]
    if len(lines) < 2:
        return None
    return int(float(lines[-1].split(",", 1)[0]))


def run_budget(run_dir: str) -> int:
    """The episodes the run's own ``config.yaml`` trains to (its schedule rounds the requested
    budget up to whole rounds of its worlds)."""
    from omegaconf import OmegaConf

    from torchrl_sparse_attn.training.build import schedule_from_config
    from torchrl_sparse_attn.training.config import typed_run_config

    cfg = typed_run_config(OmegaConf.load(os.path.join(run_dir, "config.yaml")))
    return int(schedule_from_config(cfg).counts()["episodes"])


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


def export_run(run_dir: str, dst: str, name: str, drop_replay: bool = False) -> str | None:
    """Copy the evidence of the run in ``run_dir`` into ``dst``; returns ``dst``, or None when
    the run has logged nothing yet (no ``metrics.csv``).

    Every export writes text: ``config.yaml``, ``metrics.csv``, ``attention_stats.json`` (the
    statistics of every attention snapshot, from the full snapshots) and ``evidence.json``
    (``name`` is its ``run``). Binaries only once the run has finished, so that a run's
    binaries are committed once: ``final_model.pt`` and one compact copy of its last attention
    snapshot (:func:`compact_snapshot`). A partial export writes no binary and removes none; a
    finished run's snapshot that git already tracks is never replaced by a compact one
    (committed evidence is not shrunk), an untracked one is (e.g. evidence copied from another
    checkout's export). ``drop_replay`` removes a finished run's replay chunks afterwards.
    """
    from omegaconf import OmegaConf

    from envs.ground_truth import run_ground_truth
    from torchrl_sparse_attn.analysis import (
        ATTENTION_RECORDS,
        load_attention_snapshots,
        snapshot_record,
    )
    from torchrl_sparse_attn.training.run_commits import run_commits
    from torchrl_sparse_attn.training.run_dir import run_state

    src = run_dir
    if not os.path.exists(os.path.join(src, "metrics.csv")):
        return None
    finished = run_state(src, run_budget(src)) == "finished"
    evidence_path = os.path.join(dst, "evidence.json")
    exported_finished = False
    if os.path.exists(evidence_path):
        with open(evidence_path) as f:
            exported_finished = json.load(f).get("state") == "finished"
    os.makedirs(dst, exist_ok=True)
    for file in TEXT_EVIDENCE + (("final_model.pt",) if finished else ()):
        if os.path.exists(os.path.join(src, file)):
            shutil.copy2(os.path.join(src, file), os.path.join(dst, file))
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
                "run": name,
                "state": "finished" if finished else "partial",
                "last_logged_episode": last_logged_episode(src),
                "planned_episodes": cfg["experiment"]["episodes"],
                "snapshots": len(snaps),
                "commits": run_commits(src),
                "compact_snapshot": compact,
                # every other file of the evidence: what the export adds to the repository
                "bytes": sizes,
            },
            f,
            indent=1,
        )
    if finished and drop_replay:
        shutil.rmtree(os.path.join(src, "buffer"), ignore_errors=True)
    return dst


def sweep_runs(root: str) -> list[tuple[str, str]]:
    """``(name, directory)`` of every run of the sweep directory ``root``: each
    ``<env>/<arm>/seed<k>[,overrides]`` folder that holds a ``config.yaml``, by name."""
    found = []
    for path in sorted(glob.glob(os.path.join(root, "*", "*", "seed*"))):
        if SEED_DIR.fullmatch(os.path.basename(path)) and os.path.isfile(
            os.path.join(path, "config.yaml")
        ):
            found.append((os.path.relpath(path, root).replace(os.sep, "/"), path))
    return found


def select_runs(runs: list[tuple[str, str]], only: list[str] | None) -> list[tuple[str, str]]:
    """The runs whose names start with one of ``only`` (all of them without it).

    Raises:
        ValueError: a prefix that names no run, with the runs there are.
    """
    if not only:
        return runs
    names = [name for name, _ in runs]
    bad = [o for o in only if not any(n.startswith(o) for n in names)]
    if bad:
        raise ValueError(f"--only {' '.join(bad)} matches no run; the runs: {' '.join(names)}")
    return [(n, d) for n, d in runs if any(n.startswith(o) for o in only)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("root", help="a sweep directory: <root>/<env>/<arm>/seed<k>")
    parser.add_argument("--out", default=EVIDENCE_ROOT, help="where the evidence goes")
    parser.add_argument("--only", nargs="+", help="run-name prefixes, e.g. rover_tower/softmax")
    parser.add_argument(
        "--drop-replay",
        action="store_true",
        help="remove each finished run's replay chunks (buffer/) after its export",
    )
    args = parser.parse_args(argv)
    if not os.path.isdir(args.root):
        print(f"error: {args.root!r} is not a directory (expected a sweep's)", file=sys.stderr)
        return 2
    runs = sweep_runs(args.root)
    if not runs:
        print(
            f"error: {args.root!r} holds no run: expected <env>/<arm>/seed<k> folders with a "
            "config.yaml",
            file=sys.stderr,
        )
        return 2
    try:
        runs = select_runs(runs, args.only)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for name, run_dir in runs:
        dst = export_run(run_dir, os.path.join(args.out, name), name, args.drop_replay)
        if dst is None:
            print(f"{name}: nothing logged yet, not exported")
            continue
        with open(os.path.join(dst, "evidence.json")) as f:
            state = json.load(f)["state"]
        print(f"{name}: {state} -> {dst}")
    return 0


class ExportEvidence(Callback):
    """A Hydra callback (``hydra.callbacks``) that exports a job's run when the job ends.

    Args:
        out: where the evidence goes (relative: to the directory the sweep was started in).
        drop_replay: remove a finished run's replay chunks after its export (:func:`export_run`).
    """

    def __init__(self, out: str = "results/runs", drop_replay: bool = False) -> None:
        self.out = out
        self.drop_replay = drop_replay

    def on_job_end(self, config: DictConfig, job_return: Any, **kwargs: Any) -> None:
        hydra = config.hydra
        run_dir = hydra.runtime.output_dir
        # a sweep's job directory, and the name a sweep would give a plain run
        name = str(OmegaConf.select(config, "hydra.sweep.subdir"))
        out = os.path.join(hydra.runtime.cwd, self.out)
        try:
            dst = export_run(run_dir, os.path.join(out, name), name, self.drop_replay)
        except Exception as err:  # the evidence can be exported later; the sweep goes on
            first = str(err).splitlines()[0] if str(err) else repr(err)
            print(f"warning: {name}: evidence not exported: {first}", file=sys.stderr)
            return
        if dst is not None:
            print(f"{name}: evidence exported to {dst}", flush=True)


if __name__ == "__main__":
    sys.exit(main())

"""Finding train.py runs, naming their arms and reading their evidence back.

A run is a directory holding ``metrics.csv`` and ``config.yaml`` (a live ``runs/`` directory or
committed evidence under ``results/runs/``). :func:`collect` groups the runs by environment and
arm (:func:`env_label`, :func:`run_label`) and reads each one's greedy and training return
curves, γ per head, and the statistics of every attention snapshot.
"""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict


# --------------------------------------------------------------------------- analysis
def find_runs(root: str) -> list[str]:
    """The directories under ``root`` (or ``root``) holding a metrics.csv and a config.yaml."""
    runs = []
    for dirpath, _dirnames, filenames in os.walk(root):
        if "metrics.csv" in filenames and "config.yaml" in filenames:
            runs.append(dirpath)
    return sorted(runs)


def run_label(cfg: dict) -> str:
    """The arm of a run: its normalizer, and γ fixed, scheduled or learned.

    ``softmax (MAAC)``, ``γ-sparsemax γ=0.1``, ``γ-sparsemax γ 1→0.01 (exponential)``,
    ``γ-sparsemax γ learned (from 1)``: a scheduled or learned γ never shares a label (and so a
    row of the table) with the fixed γ it starts from.
    """
    attn = cfg["attn"]
    normalizer = attn["normalizer"]
    if attn.get("learn_gamma"):
        return f"γ-{normalizer} γ learned (from {attn['gamma']:g})"
    schedule = attn.get("gamma_schedule", "constant")
    if schedule != "constant":
        return f"γ-{normalizer} γ {attn['gamma']:g}→{attn['gamma_final']:g} ({schedule})"
    if normalizer == "sparsemax":
        return f"γ-sparsemax γ={attn['gamma']:g}"
    return {"softmax": "softmax (MAAC)", "entmax15": "1.5-entmax"}.get(normalizer, normalizer)


def env_label(cfg: dict) -> str:
    """The environment a run trained on: a registry name (with its non-default options, e.g.
    ``rover_tower_n_pairs8``), ``vmas_<scenario>`` or the factory's module."""
    env = cfg["env"]
    options = env.get("options") or {}
    if env["name"] not in ("vmas", "pettingzoo") and options:
        return "_".join([env["name"], *(f"{k}{v}" for k, v in sorted(options.items()))])
    if env["name"] == "vmas":
        return f"vmas_{env['scenario']}"
    if env["name"] == "pettingzoo":
        factory = env["factory"].replace(":", ".").split(".")
        return factory[-2] if len(factory) > 1 else factory[-1]
    return env["name"]


def run_env_name(run_dir: str, cfg: dict) -> str:
    """The environment a run is reported under: for committed evidence the plan's name (the
    first part of ``evidence.json``'s run, which tells settings beyond the env's apart, e.g.
    ``grouped_treasure_collection_6000``), else :func:`env_label`."""
    path = os.path.join(run_dir, "evidence.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)["run"].split("/")[0]
    return env_label(cfg)


def read_config(run_dir: str) -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(
        OmegaConf.load(os.path.join(run_dir, "config.yaml")), resolve=True
    )


def label_order(label: str) -> tuple:
    """softmax, fixed γ from the largest, scheduled γ, learned γ, the rest; partial runs last."""
    partial = "[partial" in label
    base = base_label(label)
    if base.startswith("softmax"):
        return (0, 0.0, base, partial)
    if base.startswith("γ-sparsemax γ="):
        return (1, -float(base.split("=")[1]), base, partial)
    if "→" in base:
        return (2, 0.0, base, partial)
    if "learned" in base:
        return (3, 0.0, base, partial)
    return (4, 0.0, base, partial)


def base_label(label: str) -> str:
    """The arm of a table label, without its ``[partial: ...]`` note."""
    return label.split(" [partial")[0]


def fixed_gamma(label: str) -> float | None:
    return float(label.split("=")[1]) if label.startswith("γ-sparsemax γ=") else None


def finite(xs):
    return [x for x in xs if x == x and math.isfinite(x)]


def mean_std(xs):
    xs = finite(xs)
    if not xs:
        return math.nan, math.nan
    m = sum(xs) / len(xs)
    s = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return m, s


#: where ``python -m benchmarks.fresh_eval`` writes the fresh-state figures by default, and where
#: :func:`collect` looks for them unless told otherwise
FRESH_EVAL_DIR = os.path.join(
    os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
    "results",
    "fresh_eval",
)


def load_fresh_figures(fresh_dirs) -> list[dict]:
    """Every run record of the fresh-state files (``<env>.json``) in ``fresh_dirs`` (missing
    folders are skipped): each names its run and the sha256 of the model it evaluated."""
    from benchmarks.fresh_eval import load_records

    records = []
    for d in fresh_dirs:
        if not os.path.isdir(d):
            continue
        for name in sorted(os.listdir(d)):
            if name.endswith(".json") and not name.startswith("."):
                records += load_records(os.path.join(d, name))["runs"]
    return records


def fresh_figures_of(run_dir: str, records: list[dict]) -> dict | None:
    """The fresh-state record of a run's ``final_model.pt`` (matched by its sha256), or None.

    Raises:
        ValueError: a record names this run but another model (the run was retrained or its
            model replaced since it was evaluated): its figures would be of another policy.
    """
    from benchmarks.fresh_eval import _display_path, file_sha256

    model = os.path.join(run_dir, "final_model.pt")
    if not records or not os.path.isfile(model):
        return None
    sha = file_sha256(model)
    found = [r for r in records if r["model_sha256"] == sha]
    if found:
        return found[0]
    name = _display_path(run_dir)
    if any(r["run"] == name for r in records):
        raise ValueError(
            f"the fresh-state figures of {name} are of another final_model.pt than the run's "
            f"(sha256 {sha[:12]}...): rerun python -m benchmarks.fresh_eval {name}"
        )
    return None


def collect(runs: list[str], fresh_dirs=(FRESH_EVAL_DIR,)) -> dict:
    """Per (env, label): per-seed curves and attention statistics over training, and each
    finished run's fresh-state figures where ``fresh_dirs`` hold them (``"fresh"``, else None).
    """
    from envs.ground_truth import run_ground_truth
    from torchrl_sparse_attn.analysis import (
        load_attention_records,
        load_attention_snapshots,
        load_metrics,
    )

    fresh_records = load_fresh_figures(fresh_dirs)
    data: dict = defaultdict(lambda: defaultdict(list))
    for run_dir in runs:
        cfg = read_config(run_dir)
        env = run_env_name(run_dir, cfg)
        label = run_label(cfg)
        evidence_path = os.path.join(run_dir, "evidence.json")
        finished = os.path.isfile(os.path.join(run_dir, "final_model.pt"))
        if os.path.exists(evidence_path):  # committed evidence (benchmarks/export.py)
            with open(evidence_path) as f:
                evidence = json.load(f)
            if evidence["state"] != "finished":
                finished = False
                label += f" [partial: {evidence['last_logged_episode']} episodes]"
        metrics = load_metrics(run_dir)
        key = "eval_greedy_return" if "eval_greedy_return" in metrics else "train_return"
        pairs = [(e, r) for e, r in zip(metrics["episodes"], metrics[key]) if r == r]
        train = [(e, r) for e, r in zip(metrics["episodes"], metrics["train_return"]) if r == r]
        # every snapshot's statistics (committed evidence: attention_stats.json), and the
        # last snapshot itself for the heatmaps
        records = load_attention_records(
            run_dir,
            lambda snap, cfg=cfg: run_ground_truth(cfg["env"], snap["observation"], snap["groups"]),
        )
        snaps = load_attention_snapshots(run_dir)[-1:]
        # γ per head over training, logged when it is scheduled or learned
        heads = sorted(
            (int(k.rsplit("head", 1)[1]), k) for k in metrics if k.startswith("attn_gamma/head")
        )
        gamma_curves = [
            [(e, v) for e, v in zip(metrics["episodes"], metrics[k]) if v == v] for _, k in heads
        ]
        data[env][label].append(
            {
                "run_dir": run_dir,
                "seed": cfg["seed"],
                "curve": pairs,
                "train_curve": train,
                "gamma_curves": gamma_curves,
                "n_agents": sum(snaps[0]["n_agents"].values()) if snaps else None,
                "snapshots": snaps,
                "records": records,
                "stats": [{"episodes": r["episodes"], "stats": r["groups"]} for r in records],
                "report_group": cfg["env"]["report_group"],
                "config": cfg,
                "episodes": cfg["experiment"]["episodes"],
                "finished": finished,
                "fresh": fresh_figures_of(run_dir, fresh_records) if finished else None,
            }
        )
    return data


def group_mean(stat: dict, name: str) -> float:
    vals = [float(s[name].mean()) for s in stat.values() if name in s]
    return sum(vals) / len(vals) if vals else math.nan


FINAL_EVALS = 3


def tail_mean(curve, n=FINAL_EVALS):
    tail = [v for _, v in curve[-n:]]
    return sum(tail) / len(tail) if tail else math.nan


def value_at(curve, episodes: float) -> float:
    """The last value of ``[(episodes, value), ...]`` logged at or before ``episodes``."""
    before = [v for e, v in curve if e <= episodes]
    return before[-1] if before else math.nan


def mean_before(curve, budget: float, n: int = FINAL_EVALS) -> float:
    """Mean of the last ``n`` values logged at or before ``budget`` episodes (NaN if the curve
    does not reach within one evaluation interval of it)."""
    before = [(e, v) for e, v in curve if e <= budget]
    if not before or not curve or curve[-1][0] < budget - interval(curve):
        return math.nan
    return tail_mean(before, n)


def interval(curve) -> float:
    return curve[-1][0] - curve[-2][0] if len(curve) > 1 else 0.0

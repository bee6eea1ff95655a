"""Finding train.py runs, naming their arms and reading their evidence back.

A run is a directory holding ``metrics.csv`` and ``config.yaml`` (a live ``runs/`` directory or
committed evidence under ``results/runs/``). :func:`collect` groups the runs by environment and
arm (:func:`run_env_name`, :func:`run_arm`) and reads each one's greedy and training return
curves, γ per head, and the statistics of every attention snapshot. A run's arm (its label, γ,
how γ is set) is read from its own config, never from a directory's or a label's name.
"""

from __future__ import annotations

import dataclasses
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


#: how an arm sets γ: the normalizer has none, fixed, scheduled over training, learned per head
GAMMA_CONTROLS = ("none", "fixed", "scheduled", "learned")


@dataclasses.dataclass(frozen=True)
class Arm:
    """An arm of a comparison as a run's own config states it (:func:`run_arm`).

    Rows of the tables carry it as a dict (``dataclasses.asdict``; :func:`row_arm` reads it
    back), so that every table and claim orders and pairs arms by these fields.
    """

    #: the tables' label: ``softmax (MAAC)``, ``γ-sparsemax γ=0.1``, ...
    base: str
    normalizer: str
    #: one of :data:`GAMMA_CONTROLS`
    gamma_control: str
    #: the γ of a fixed-γ arm (None for the others)
    gamma: float | None = None
    #: the episodes a run exported before its end had logged (None: finished)
    partial_episodes: int | None = None

    @property
    def label(self) -> str:
        """The label of the table row: partial runs apart, with their episodes."""
        if self.partial_episodes is None:
            return self.base
        return f"{self.base} [partial: {self.partial_episodes} episodes]"

    @property
    def is_softmax(self) -> bool:
        """MAAC's arm, the reference of every comparison."""
        return self.normalizer == "softmax" and self.gamma_control == "none"

    @property
    def order(self) -> tuple:
        """softmax, fixed γ from the largest, scheduled γ, learned γ, the rest; partial last."""
        if self.is_softmax:
            rank = 0
        else:
            rank = {"fixed": 1, "scheduled": 2, "learned": 3}.get(self.gamma_control, 4)
        gamma = -self.gamma if self.gamma is not None else 0.0
        return (rank, gamma, self.base, self.partial_episodes is not None)


def run_arm(cfg: dict, partial_episodes: int | None = None) -> Arm:
    """The arm of a run, from its config's ``attn``: its normalizer, and γ fixed, scheduled or
    learned.

    Labels: ``softmax (MAAC)``, ``γ-sparsemax γ=0.1``, ``γ-sparsemax γ 1→0.01 (exponential)``,
    ``γ-sparsemax γ learned (from 1)``: a scheduled or learned γ never shares a label (and so a
    row of the table) with the fixed γ it starts from.
    """
    attn = cfg["attn"]
    normalizer = attn["normalizer"]
    if attn.get("learn_gamma"):
        base = f"γ-{normalizer} γ learned (from {attn['gamma']:g})"
        return Arm(base, normalizer, "learned", partial_episodes=partial_episodes)
    schedule = attn.get("gamma_schedule", "constant")
    if schedule != "constant":
        base = f"γ-{normalizer} γ {attn['gamma']:g}→{attn['gamma_final']:g} ({schedule})"
        return Arm(base, normalizer, "scheduled", partial_episodes=partial_episodes)
    if normalizer == "sparsemax":
        gamma = float(attn["gamma"])
        return Arm(f"γ-sparsemax γ={gamma:g}", normalizer, "fixed", gamma, partial_episodes)
    base = {"softmax": "softmax (MAAC)", "entmax15": "1.5-entmax"}.get(normalizer, normalizer)
    return Arm(base, normalizer, "none", partial_episodes=partial_episodes)


def run_label(cfg: dict) -> str:
    """The arm's label of a finished run (:func:`run_arm`)."""
    return run_arm(cfg).base


def row_arm(row: dict) -> Arm:
    """The :class:`Arm` a table row carries (its ``arm``)."""
    return Arm(**row["arm"])


def labels_in_order(by_label: dict) -> list[str]:
    """The labels of ``{label: [run, ...]}`` in the arms' order (:attr:`Arm.order`)."""
    return sorted(by_label, key=lambda label: by_label[label][0]["arm"].order)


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
    """The environment a run is reported under: its config's ``task`` (a plan's name for an
    env with its settings and budget, e.g. ``grouped_treasure_collection_6000``), else
    :func:`env_label`."""
    if cfg.get("task"):
        return cfg["task"]
    # The one fallback for evidence exported before runs carried their task (issue #26): the
    # run queue named the task only in the run's name, <task>/<arm>/seed<k> in evidence.json.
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
        evidence_path = os.path.join(run_dir, "evidence.json")
        finished = os.path.isfile(os.path.join(run_dir, "final_model.pt"))
        partial = None
        if os.path.exists(evidence_path):  # committed evidence (benchmarks/export.py)
            with open(evidence_path) as f:
                evidence = json.load(f)
            if evidence["state"] != "finished":
                finished = False
                partial = evidence["last_logged_episode"]
        arm = run_arm(cfg, partial)
        label = arm.label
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
                "arm": arm,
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

"""Reproduce the SparseMAAC paper's comparison: run the sweeps, then analyse the run directories.

    # run (resumable train.py runs), then analyse
    python benchmarks/reproduce.py run --env rover_tower --episodes 1800 --seeds 0 1 2 --workers 2
    python benchmarks/reproduce.py analyse runs/reproduce --out results/

    # analyse any finished train.py runs (directories holding metrics.csv)
    python benchmarks/reproduce.py analyse path/to/runs --out figures/

``run`` runs, per environment and seed, MAAC (``attn=softmax``) and SparseMAAC per γ
(``attn=sparsemax attn.gamma=γ``) in ``<out>/<env>/<arm>/seed<k>`` through the run queue of
``benchmarks/run_queue.py``: ``--workers`` runs at once, one torch thread each, and running the
same command again resumes the unfinished runs from their checkpoints and skips the finished.
``analyse`` groups the runs it finds by (environment, normalizer, γ) and writes the figures
(PNG) and the results table (Markdown + JSON):

* ``fig2_attention_distribution_<env>.png``: distribution of agent 0's attention weights over
  training, per normalizer (the paper's Fig. 2);
* ``fig3_return_<env>.png``: mean evaluation return vs episodes, mean ± std over seeds (Fig. 3);
* ``fig4_heatmaps_<env>.png``: per-head attention of every agent at the end of training next to
  the ground truth (Fig. 4, Rover-Tower and Grouped CTC);
* ``attention_on_ground_truth_<env>.png``: attention mass on the relevant agents vs episodes;
* ``zero_share_over_training_<env>.png``: share of exact-zero attention weights vs episodes;
* ``gamma_over_training_<env>.png``: γ per head vs episodes, where it is scheduled or learned;
* ``learned_gamma.md`` / ``.json``: every such run's γ per head at the end and halfway;
* ``gap_vs_agents.md`` / ``.json`` and ``gap_vs_agents_<env>.png``: where one environment ran
  at several team sizes (e.g. Rover-Tower's ``n_pairs``), each arm's greedy return at the
  budget all sizes share, its gap to softmax (Welch p), exact zeros and mass on the ground
  truth against the number of agents;
* ``results.md`` / ``results.json``: final return (mean ± std over seeds), episodes to reach 80%
  of the best final return, fraction of exact-zero weights, attention mass on ground truth;
* ``maac_reference.md`` / ``.json`` (Rover-Tower): each arm's final returns beside the ~125
  per episode MAAC's author reports after 50,000 episodes;
* ``fidelity.md`` / ``.json`` (Rover-Tower): our softmax training return in 120-episode windows
  over the first 1,200 episodes beside the original MAAC code's;
* ``claims.md`` / ``claims.json``: each of the paper's claims (:data:`CLAIMS`) per environment
  and arm, Welch's test in the claim's direction, its verdict and the seeds that would decide
  it;
* ``adaptive_vs_fixed_gamma.md`` / ``.json``: each scheduled or learned γ against softmax and
  each fixed γ (final return, area under the curve, exact zeros, attention on ground truth).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections import defaultdict
from typing import NamedTuple

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from torchrl_sparse_attn.stats import (  # noqa: E402
    area_under_curve,
    bootstrap_ci,
    seeds_for_power,
    welch_t_test,
)

GAMMAS = (1.0, 0.1, 0.01)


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


def _read_config(run_dir: str) -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(
        OmegaConf.load(os.path.join(run_dir, "config.yaml")), resolve=True
    )


def _label_order(label: str) -> tuple:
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


def _finite(xs):
    return [x for x in xs if x == x and math.isfinite(x)]


def _mean_std(xs):
    xs = _finite(xs)
    if not xs:
        return math.nan, math.nan
    m = sum(xs) / len(xs)
    s = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return m, s


def collect(runs: list[str]) -> dict:
    """Per (env, label): per-seed curves and attention statistics over training."""
    from envs.ground_truth import run_ground_truth
    from torchrl_sparse_attn.analysis import (
        load_attention_records,
        load_attention_snapshots,
        load_metrics,
    )

    data: dict = defaultdict(lambda: defaultdict(list))
    for run_dir in runs:
        cfg = _read_config(run_dir)
        env = env_label(cfg)
        label = run_label(cfg)
        evidence_path = os.path.join(run_dir, "evidence.json")
        if os.path.exists(evidence_path):  # committed evidence (benchmarks/run_queue.py)
            with open(evidence_path) as f:
                evidence = json.load(f)
            env = evidence["run"].split("/")[0]  # the plan's name: settings beyond the env's
            if evidence["state"] != "finished":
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
            }
        )
    return data


def _group_mean(stat: dict, name: str) -> float:
    vals = [float(s[name].mean()) for s in stat.values() if name in s]
    return sum(vals) / len(vals) if vals else math.nan


def results_table(data: dict) -> list[dict]:
    rows = []
    for env, by_label in sorted(data.items()):
        finals = {}
        for label, runs in by_label.items():
            # one greedy evaluation is a dozen episodes whose returns spread by ~40: average the
            # last FINAL_EVALS evaluations of each run
            finals[label] = [_tail_mean(r["curve"]) for r in runs if r["curve"]]
        best = max((_mean_std(v)[0] for v in finals.values() if _finite(v)), default=math.nan)
        for label in sorted(by_label, key=_label_order):
            runs = by_label[label]
            m, s = _mean_std(finals[label])
            to80 = []
            for r in runs:
                start = r["curve"][0][1] if r["curve"] else math.nan
                # 80% of the way from the first evaluation to the best final mean return
                target = start + 0.8 * (best - start)
                hit = next((e for e, v in r["curve"] if v >= target), math.nan)
                to80.append(hit)
            last_stats = [r["stats"][-1]["stats"] for r in runs if r["stats"]]
            zeros = [_group_mean(st, "zero_fraction") for st in last_stats]
            masses = [_group_mean(st, "mass_on_relevant") for st in last_stats]
            zero, mass = _mean_std(zeros)[0], _mean_std(masses)[0]
            train_m, train_s = _mean_std(
                [_tail_mean(r["train_curve"]) for r in runs if r["train_curve"]]
            )
            finals_l = _finite(finals[label])
            soft = "softmax (MAAC)" if "softmax (MAAC)" in by_label else None
            welch_p = math.nan
            if soft is not None and label != soft:
                a, b = finals_l, _finite(finals[soft])
                if len(a) > 1 and len(b) > 1:
                    welch_p = welch_t_test(a, b)[1]
            aucs = [area_under_curve(r["curve"]) for r in runs if len(r["curve"]) > 1]
            rows.append(
                {
                    "env": env,
                    "normalizer": label,
                    "final_returns": finals_l,
                    "final_return_ci95": list(bootstrap_ci(finals_l)),
                    "welch_p_vs_softmax": welch_p,
                    "auc_mean": _mean_std(aucs)[0],
                    "auc_std": _mean_std(aucs)[1],
                    "aucs": _finite(aucs),
                    "episodes_to_80pct_ci95": list(bootstrap_ci(to80)),
                    "seeds": len(runs),
                    "episodes": runs[0]["episodes"],
                    "final_return_mean": m,
                    "final_return_std": s,
                    "final_train_return_mean": train_m,
                    "final_train_return_std": train_s,
                    "episodes_to_80pct": _mean_std(to80)[0],
                    "episodes_to_80pct_reached": sum(1 for x in to80 if x == x),
                    # per seed; a seed that never reached it counts at its budget (at least)
                    "episodes_to_80pct_censored": [
                        x if x == x else r["episodes"] for x, r in zip(to80, runs)
                    ],
                    "zero_fraction": zero,
                    "zero_fractions": _finite(zeros),
                    "mass_on_ground_truth": mass,
                    "masses_on_ground_truth": _finite(masses),
                }
            )
    return rows


FINAL_EVALS = 3


def _tail_mean(curve, n=FINAL_EVALS):
    tail = [v for _, v in curve[-n:]]
    return sum(tail) / len(tail) if tail else math.nan


def _fmt(x, digits=2):
    return "n/a" if x != x else f"{x:.{digits}f}"


def _pct(x):
    return "n/a" if x != x else f"{100 * x:.1f}%"


def write_table(rows: list[dict], out: str) -> str:
    lines = [
        f"| env | normalizer | seeds | episodes "
        f"| final greedy return (last {FINAL_EVALS} evaluations, mean ± std over seeds) "
        "| bootstrap 95% CI | Welch p vs softmax | area under the greedy curve "
        f"| final training return (last {FINAL_EVALS} log rows) | episodes to 80% (95% CI) "
        "| exact-zero weights | attention on ground truth |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        reached = (
            f" ({r['episodes_to_80pct_reached']}/{r['seeds']} seeds)"
            if r["episodes_to_80pct_reached"] < r["seeds"]
            else ""
        )
        lines.append(
            f"| {r['env']} | {r['normalizer']} | {r['seeds']} | {r['episodes']} "
            f"| {_fmt(r['final_return_mean'])} ± {_fmt(r['final_return_std'])} "
            f"| [{_fmt(r['final_return_ci95'][0])}, {_fmt(r['final_return_ci95'][1])}] "
            f"| {_fmt(r['welch_p_vs_softmax'], 3)} "
            f"| {_fmt(r['auc_mean'])} ± {_fmt(r['auc_std'])} "
            f"| {_fmt(r['final_train_return_mean'])} ± {_fmt(r['final_train_return_std'])} "
            f"| {_fmt(r['episodes_to_80pct'], 0)}{reached} "
            f"[{_fmt(r['episodes_to_80pct_ci95'][0], 0)}, "
            f"{_fmt(r['episodes_to_80pct_ci95'][1], 0)}] | "
            f"{_pct(r['zero_fraction'])} | {_fmt(r['mass_on_ground_truth'], 3)} |"
        )
    text = "\n".join(lines) + "\n"
    with open(os.path.join(out, "results.md"), "w") as f:
        f.write(text)
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(rows, f, indent=2)
    return text


def _plot_band(ax, curves: list, label: str, color) -> None:
    """Mean ± std over seeds of ``[(episodes, value), ...]`` curves, cut to the shortest."""
    import numpy as np

    if not curves:
        return
    n = min(len(c) for c in curves)
    x = np.array([e for e, _ in curves[0][:n]])
    y = np.array([[v for _, v in c[:n]] for c in curves])
    m, sd = y.mean(0), y.std(0)
    ax.plot(x, m, label=label, color=color)
    ax.fill_between(x, m - sd, m + sd, alpha=0.15, color=color)


def _save_figure(fig, path: str, dpi: int) -> str:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _statistic_over_training(
    by_label: dict, labels: list, colors: dict, name: str, ylabel: str, title: str, path: str
) -> str:
    """One snapshot statistic (averaged over groups and heads) vs episodes, mean ± std per arm."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for lab in labels:
        series = [
            [(s["episodes"], _group_mean(s["stats"], name)) for s in r["stats"]]
            for r in by_label[lab]
        ]
        _plot_band(ax, [s for s in series if s], lab, colors[lab])
    ax.set_xlabel("training episodes")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save_figure(fig, path, dpi=120)


def make_figures(data: dict, out: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import torch

    from envs.ground_truth import run_ground_truth

    written = []
    for env, by_label in sorted(data.items()):
        labels = sorted(by_label, key=_label_order)
        colors = {lab: plt.cm.tab10(i) for i, lab in enumerate(labels)}

        # Fig. 3: return vs episodes, mean ± std over seeds (greedy evaluation; training episodes)
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
        for ax, field, ylabel in (
            (axes[0], "curve", "greedy evaluation return"),
            (axes[1], "train_curve", "training return (sampled actions, recent episodes)"),
        ):
            for lab in labels:
                curves = [r[field] for r in by_label[lab] if r[field]]
                _plot_band(ax, curves, f"{lab} ({len(curves)} seeds)", colors[lab])
            ax.set_xlabel("training episodes")
            ax.set_ylabel(f"mean episode {ylabel}", fontsize=8)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"{env}: return vs episodes (mean ± std over seeds)")
        written.append(_save_figure(fig, os.path.join(out, f"fig3_return_{env}.png"), dpi=120))

        # Fig. 2: distribution of agent 0's attention weights over training (from the
        # snapshots' histograms: exact zeros apart, bins over (0, 1])
        fig, axes = plt.subplots(
            1, len(labels), figsize=(4 * len(labels), 3.8), squeeze=False, sharey=True
        )
        for ax, lab in zip(axes[0], labels):
            by_ep = defaultdict(lambda: None)
            for r in by_label[lab]:
                for rec in r["records"]:
                    h = rec["agent0_weights"]
                    acc = by_ep[rec["episodes"]]
                    bins = np.asarray(h["bins"], dtype=float)
                    if acc is None:
                        by_ep[rec["episodes"]] = [h["n"], h["zeros"], bins]
                    else:
                        acc[0] += h["n"]
                        acc[1] += h["zeros"]
                        acc[2] = acc[2] + bins
            if not by_ep:
                continue
            eps = sorted(by_ep)
            pick = eps if len(eps) <= 6 else [eps[int(i)] for i in np.linspace(0, len(eps) - 1, 6)]
            for i, e in enumerate(pick, start=1):
                n, zeros, bins = by_ep[e]
                density = bins / max(n, 1)
                width = 0.45 * density / max(density.max(), 1e-12)
                edges = np.linspace(0.0, 1.0, len(bins) + 1)
                centres = (edges[:-1] + edges[1:]) / 2
                ax.fill_betweenx(centres, i - width, i + width, alpha=0.6, color=colors[lab])
                ax.text(i, 1.02, f"{100 * zeros / max(n, 1):.0f}% zero", ha="center", fontsize=7)
            ax.set_xticks(range(1, len(pick) + 1), [str(e) for e in pick], fontsize=7, rotation=45)
            ax.set_title(lab, fontsize=9)
            ax.set_xlabel("episodes")
            ax.set_ylim(-0.02, 1.08)
        axes[0][0].set_ylabel("agent 0's non-zero attention weights")
        fig.suptitle(
            f"{env}: distribution of agent 0's attention weights over training\n"
            "(width: share of the non-zero weights per bin; label: share of exact zeros)",
            fontsize=9,
        )
        written.append(
            _save_figure(fig, os.path.join(out, f"fig2_attention_distribution_{env}.png"), dpi=120)
        )

        # attention on ground truth vs training
        if any(
            "mass_on_relevant" in st
            for lab in labels
            for r in by_label[lab]
            for s in r["stats"]
            for st in s["stats"].values()
        ):
            written.append(
                _statistic_over_training(
                    by_label,
                    labels,
                    colors,
                    "mass_on_relevant",
                    "attention mass on ground-truth agents",
                    f"{env}: attention on the relevant agents over training",
                    os.path.join(out, f"attention_on_ground_truth_{env}.png"),
                )
            )

        # exact-zero share of the attention weights over training
        written.append(
            _statistic_over_training(
                by_label,
                labels,
                colors,
                "zero_fraction",
                "share of exact-zero attention weights",
                f"{env}: exact zeros in the attention over training",
                os.path.join(out, f"zero_share_over_training_{env}.png"),
            )
        )

        # γ per head over training, where it is scheduled or learned (one line per seed and head)
        varying = [lab for lab in labels if any(r["gamma_curves"] for r in by_label[lab])]
        if varying:
            fig, axes = plt.subplots(
                1, len(varying), figsize=(6 * len(varying), 4.2), squeeze=False
            )
            for ax, lab in zip(axes[0], varying):
                for r in by_label[lab]:
                    for h, curve in enumerate(r["gamma_curves"]):
                        if curve:
                            ax.plot(
                                *zip(*curve),
                                color=plt.cm.tab10(h),
                                alpha=0.8,
                                linestyle=("-", "--", ":", "-.")[r["seed"] % 4],
                                label=f"head {h}, seed {r['seed']}",
                            )
                ax.set_yscale("log")
                ax.set_xlabel("training episodes")
                ax.set_ylabel("γ")
                ax.set_title(lab, fontsize=9)
                ax.grid(alpha=0.3, which="both")
                ax.legend(fontsize=6, ncol=2)
            fig.suptitle(f"{env}: γ per attention head over training", fontsize=9)
            written.append(
                _save_figure(fig, os.path.join(out, f"gamma_over_training_{env}.png"), dpi=120)
            )

        # Fig. 4: per-head heatmaps at the end of training (first seed), next to ground truth
        last = {
            lab: by_label[lab][0]["snapshots"][-1]
            for lab in labels
            if by_label[lab][0]["snapshots"]
        }
        if last:
            some = next(iter(last.values()))
            heads = some["attention"][some["groups"][0]].shape[2]
            fig, axes = plt.subplots(
                len(last), heads + 1, figsize=(2.4 * (heads + 1), 2.4 * len(last)), squeeze=False
            )
            for row, (lab, snap) in zip(axes, last.items()):
                full = torch.cat([snap["attention"][g] for g in snap["groups"]], 1)  # [S, N, H, N]
                gt = run_ground_truth(
                    by_label[lab][0]["config"]["env"], snap["observation"], snap["groups"]
                )
                # Rover-Tower pairings change per episode: one sample keeps the pairing defined.
                sample = 0
                for h in range(heads):
                    row[h].imshow(full[sample, :, h].numpy(), vmin=0, vmax=1, cmap="viridis")
                    row[h].set_title(f"head {h}", fontsize=8)
                    row[h].set_xticks([])
                    row[h].set_yticks([])
                if gt is not None:
                    row[heads].imshow(gt[sample].float().numpy(), vmin=0, vmax=1, cmap="Greys")
                row[heads].set_title("ground truth", fontsize=8)
                row[heads].set_xticks([])
                row[heads].set_yticks([])
                row[0].set_ylabel(lab, fontsize=8)
            fig.suptitle(
                f"{env}: attention (row attends to column) at the end of training", fontsize=9
            )
            written.append(
                _save_figure(fig, os.path.join(out, f"fig4_heatmaps_{env}.png"), dpi=110)
            )
    return written


def learned_gamma_table(data: dict) -> tuple[list[dict], str]:
    """The γ of every head at the end of each run whose γ is learned or scheduled.

    Heads are exchangeable (each run orders its own), so the table lists every run's heads as
    they are and summarises them by their geometric mean and range; a row per run, then a
    row per arm over its seeds' heads.
    """
    rows = []
    for env, by_label in sorted(data.items()):
        for label in sorted(by_label, key=_label_order):
            for r in sorted(by_label[label], key=lambda r: r["seed"]):
                finals = [c[-1][1] for c in r["gamma_curves"] if c]
                if not finals:
                    continue
                halfway = [_value_at(c, c[-1][0] / 2) for c in r["gamma_curves"] if c]
                rows.append(
                    {
                        "env": env,
                        "normalizer": label,
                        "seed": r["seed"],
                        "episodes": r["gamma_curves"][0][-1][0],
                        "gamma_per_head": finals,
                        "gamma_per_head_halfway": halfway,
                        "geometric_mean": _geometric_mean(finals),
                        "min": min(finals),
                        "max": max(finals),
                    }
                )
    lines = [
        "| env | arm | seed | at episode | γ per head at the end | geometric mean | range "
        "| γ per head halfway |",
        "|---|---|---:|---:|---|---:|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['env']} | {r['normalizer']} | {r['seed']} | {r['episodes']:.0f} "
            f"| {', '.join(f'{g:.3g}' for g in r['gamma_per_head'])} "
            f"| {r['geometric_mean']:.3g} | [{r['min']:.3g}, {r['max']:.3g}] "
            f"| {', '.join(f'{g:.3g}' for g in r['gamma_per_head_halfway'])} |"
        )
    return rows, "\n".join(lines) + "\n"


def _value_at(curve, episodes: float) -> float:
    """The last value of ``[(episodes, value), ...]`` logged at or before ``episodes``."""
    before = [v for e, v in curve if e <= episodes]
    return before[-1] if before else math.nan


def _geometric_mean(xs) -> float:
    return math.exp(sum(math.log(x) for x in xs) / len(xs))


def _mean_before(curve, budget: float, n: int = FINAL_EVALS) -> float:
    """Mean of the last ``n`` values logged at or before ``budget`` episodes (NaN if the curve
    does not reach within one evaluation interval of it)."""
    before = [(e, v) for e, v in curve if e <= budget]
    if not before or not curve or curve[-1][0] < budget - _interval(curve):
        return math.nan
    return _tail_mean(before, n)


def _interval(curve) -> float:
    return curve[-1][0] - curve[-2][0] if len(curve) > 1 else 0.0


def gap_vs_agents(data: dict) -> tuple[list[dict], str]:
    """Whether the gap between sparse and softmax attention grows with the number of agents.

    Runs of one environment (``config.env.name``) at several team sizes (agents counted from
    the attention snapshots) are compared at the budget they all have, the smallest planned
    episodes among the sizes: per size and arm, the greedy return (mean of the last
    evaluations at or before that budget, over the seeds that reach it; partial runs count),
    its gap to softmax with the Welch p-value, and the exact-zero share and attention mass on
    the ground truth of the last snapshot at or before the budget (with what a uniform weight
    over the others would put there: the relevant agents' count over the N - 1 others).
    """
    by_env: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    for by_label in data.values():
        for label, runs in by_label.items():
            for r in runs:
                if r["n_agents"] is not None:
                    name = r["config"]["env"]["name"]
                    by_env[name][r["n_agents"]][base_label(label)].append(r)
    rows = []
    for name, by_n in sorted(by_env.items()):
        if len(by_n) < 2:
            continue
        budget = min(r["episodes"] for arms in by_n.values() for rs in arms.values() for r in rs)
        for n, arms in sorted(by_n.items()):
            # the runs that reach the budget (partial ones included), per arm
            reached = {
                lab: [(r, _mean_before(r["curve"], budget)) for r in rs] for lab, rs in arms.items()
            }
            arms = {
                lab: [r for r, v in pairs if not math.isnan(v)] for lab, pairs in reached.items()
            }
            returns = {
                lab: [v for _, v in pairs if not math.isnan(v)] for lab, pairs in reached.items()
            }
            arms = {lab: rs for lab, rs in arms.items() if rs}
            soft = next((lab for lab in arms if lab.startswith("softmax")), None)
            for lab in sorted(arms, key=_label_order):
                rs = arms[lab]
                m, sd = _mean_std(returns[lab])
                gap, p = math.nan, math.nan
                if soft is not None and lab != soft and returns[soft] and returns[lab]:
                    gap = m - _mean_std(returns[soft])[0]
                    if len(returns[lab]) > 1 and len(returns[soft]) > 1:
                        p = welch_t_test(returns[lab], returns[soft])[1]
                # the attention as it was at the budget, like the return
                last = [
                    at[-1]["stats"]
                    for at in ([s for s in r["stats"] if s["episodes"] <= budget] for r in rs)
                    if at
                ]
                rows.append(
                    {
                        "env": name,
                        "n_agents": n,
                        "normalizer": lab,
                        "budget": budget,
                        "seeds": len(returns[lab]),
                        "return_mean": m,
                        "return_std": sd,
                        "gap_vs_softmax": gap,
                        "welch_p_vs_softmax": p,
                        "zero_fraction": _mean_std(
                            [_group_mean(st, "zero_fraction") for st in last]
                        )[0],
                        "mass_on_ground_truth": _mean_std(
                            [_group_mean(st, "mass_on_relevant") for st in last]
                        )[0],
                        "uniform_mass": _mean_std([_uniform_mass(r, n) for r in rs])[0],
                    }
                )
    lines = [
        "| env | agents | arm | seeds | greedy return at the common budget (mean ± std) "
        "| gap vs softmax | Welch p | exact-zero weights | attention on ground truth "
        "| uniform would put |",
        "|---|---:|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['env']} | {r['n_agents']} | {r['normalizer']} | {r['seeds']} "
            f"| {_fmt(r['return_mean'])} ± {_fmt(r['return_std'])} (≤ {r['budget']} episodes) "
            f"| {_fmt(r['gap_vs_softmax'])} | {_fmt(r['welch_p_vs_softmax'], 3)} "
            f"| {_pct(r['zero_fraction'])} | {_fmt(r['mass_on_ground_truth'], 3)} "
            f"| {_fmt(r['uniform_mass'], 3)} |"
        )
    return rows, "\n".join(lines) + "\n"


def _uniform_mass(run: dict, n_agents: int) -> float:
    """The mass a uniform weight over the other agents puts on the ground truth (last snapshot)."""
    from envs.ground_truth import run_ground_truth

    if not run["snapshots"]:
        return math.nan
    snap = run["snapshots"][-1]
    gt = run_ground_truth(run["config"]["env"], snap["observation"], snap["groups"])
    if gt is None:
        return math.nan
    return float(gt.sum(-1).double().mean()) / (n_agents - 1)


def gap_figures(rows: list[dict], out: str) -> list[str]:
    """Return, exact zeros and mass on the ground truth vs the number of agents, per arm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for name in sorted({r["env"] for r in rows}):
        mine = [r for r in rows if r["env"] == name]
        labels = sorted({r["normalizer"] for r in mine}, key=_label_order)
        fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
        for i, lab in enumerate(labels):
            pts = sorted(
                ((r["n_agents"], r) for r in mine if r["normalizer"] == lab), key=lambda p: p[0]
            )
            ns = [n for n, _ in pts]
            axes[0].errorbar(
                ns,
                [r["return_mean"] for _, r in pts],
                yerr=[r["return_std"] for _, r in pts],
                label=lab,
                color=plt.cm.tab10(i),
                marker="o",
                capsize=3,
            )
            axes[1].plot(ns, [r["zero_fraction"] for _, r in pts], "o-", color=plt.cm.tab10(i))
            axes[2].plot(
                ns, [r["mass_on_ground_truth"] for _, r in pts], "o-", color=plt.cm.tab10(i)
            )
        ns = sorted({r["n_agents"] for r in mine})
        # one value per team size (the arms' last snapshots agree up to sampling)
        uniform = sorted(
            {
                r["n_agents"]: r["uniform_mass"]
                for r in mine
                if r["uniform_mass"] == r["uniform_mass"]
            }.items()
        )
        if uniform:
            axes[2].plot(*zip(*uniform), "k:", label="uniform over the others")
        budget = mine[0]["budget"]
        for ax, title in zip(
            axes,
            (
                f"greedy return (last evaluations ≤ {budget} episodes)",
                f"exact-zero attention weights (≤ {budget} episodes)",
                f"attention mass on the ground truth (≤ {budget} episodes)",
            ),
        ):
            ax.set_xscale("log", base=2)
            ax.set_xticks(ns, [str(n) for n in ns])
            ax.set_xlabel("agents")
            ax.set_title(title, fontsize=9)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        axes[2].legend(fontsize=8)
        fig.suptitle(f"{name}: sparse vs softmax attention as the team grows", fontsize=10)
        written.append(_save_figure(fig, os.path.join(out, f"gap_vs_agents_{name}.png"), dpi=120))
    return written


#: the original MAAC code's Rover-Tower training return on this project's machine kind: mean over
#: agents of the logged episode reward, in 120-episode windows over the first 1,200 episodes
ORIGINAL_MAAC_RT_WINDOWS = (-15.7, -7.6, -15.3, -10.0, -6.9, -7.6, -2.4, 2.5, -4.5, 6.9)
FIDELITY_WINDOW = 120


def fidelity(data: dict) -> tuple[list[dict], str]:
    """Our softmax Rover-Tower training return per 120-episode window beside the original's.

    A run's ``train_return`` logged at episode ``120 k`` is the mean over its last 120
    episodes (``experiment.log_every_episodes=120``), i.e. window ``k``. Per window: our seeds'
    values, their range, and whether the original's value lies inside it.
    """
    # partial runs count here: the windows are their first 1,200 episodes
    by_label = data.get("rover_tower", {})
    runs = [r for lab, rs in by_label.items() if lab.startswith("softmax") for r in rs]
    rows = []
    for k, original in enumerate(ORIGINAL_MAAC_RT_WINDOWS, start=1):
        at = FIDELITY_WINDOW * k
        ours = [v for r in runs for e, v in r["train_curve"] if e == at]
        lo, hi = (min(ours), max(ours)) if ours else (math.nan, math.nan)
        rows.append(
            {
                "window": k,
                "episodes": f"{at - FIDELITY_WINDOW + 1}-{at}",
                "original": original,
                "ours": ours,
                "ours_mean": _mean_std(ours)[0],
                "inside": bool(ours) and lo <= original <= hi,
            }
        )
    lines = [
        "| window | episodes | original MAAC | ours (per seed) | ours mean | original inside our "
        "seeds' range |",
        "|---:|---|---:|---|---:|:---:|",
    ]
    for r in rows:
        ours = ", ".join(f"{v:.1f}" for v in r["ours"]) or "n/a"
        lines.append(
            f"| {r['window']} | {r['episodes']} | {r['original']:.1f} | {ours} | "
            f"{_fmt(r['ours_mean'], 1)} | {'yes' if r['inside'] else 'no'} |"
        )
    return rows, "\n".join(lines) + "\n"


class Claim(NamedTuple):
    """One of the paper's claims, tested per environment on one per-seed statistic."""

    name: str
    statement: str
    #: the results-table field holding the per-seed values
    field: str
    #: +1: the arm's value should be larger than the reference's, -1: smaller, 0: equal
    direction: int
    #: the environments it is made for (None: every one that has the statistic)
    envs: tuple[str, ...] | None = None
    #: "softmax": each γ-sparsemax arm against MAAC; "next_gamma": each fixed γ against the
    #: next larger fixed γ
    reference: str = "softmax"


#: the paper's claims (its Sec. 5 and conclusion), in the order RESULTS.md discusses them
CLAIMS = (
    Claim(
        "sparsity",
        "a smaller γ gives more exact-zero attention weights",
        "zero_fractions",
        +1,
        reference="next_gamma",
    ),
    Claim(
        "return",
        "γ-sparsemax's final return is above MAAC's on Rover-Tower",
        "final_returns",
        +1,
        envs=("rover_tower",),
    ),
    Claim(
        "convergence",
        "γ-sparsemax converges faster than MAAC (episodes to 80% of the best final return)",
        "episodes_to_80pct_censored",
        -1,
        envs=("rover_tower", "grouped_treasure_collection"),
    ),
    Claim(
        "equal_return",
        "γ-sparsemax's final return equals MAAC's on Grouped CTC",
        "final_returns",
        0,
        envs=("grouped_treasure_collection",),
    ),
    Claim(
        "attention",
        "γ-sparsemax puts more attention on the relevant agents (partner, team) than MAAC",
        "masses_on_ground_truth",
        +1,
    ),
)
ALPHA = 0.05


def _fixed_gamma(label: str) -> float | None:
    return float(label.split("=")[1]) if label.startswith("γ-sparsemax γ=") else None


def _welch_comparison(a: list, b: list) -> dict:
    """The difference of the means of ``a`` and ``b``, Welch's two-sided p and, where it is not
    significant at ``ALPHA``, the seeds per arm that would see that difference with 80% power
    at the two spreads (the test and the seeds are NaN where a side has fewer than 2 values)."""
    out = {"difference": math.nan, "welch_p": math.nan, "seeds_to_decide": math.nan}
    if a and b:
        out["difference"] = _mean_std(a)[0] - _mean_std(b)[0]
    if len(a) < 2 or len(b) < 2:
        return out
    out["welch_p"] = welch_t_test(a, b)[1]
    if not out["welch_p"] < ALPHA:
        out["seeds_to_decide"] = seeds_for_power(
            _mean_std(a)[1], abs(out["difference"]), alpha=ALPHA, sd_other=_mean_std(b)[1]
        )
    return out


def _seeds_cell(seeds: float) -> str:
    return "" if seeds != seeds else ("∞" if seeds == math.inf else str(seeds))


def _summary(values: list, digits: int) -> str:
    m, sd = _mean_std(values)
    return f"{_fmt(m, digits)} ± {_fmt(sd, digits)} ({len(values)})"


def _verdict(claim: Claim, a: list, b: list) -> dict:
    """Welch's test of ``a`` against ``b``, read in the claim's direction."""
    out = _welch_comparison(a, b)
    if len(a) < 2 or len(b) < 2:
        out["verdict"] = f"n/a ({len(a)} and {len(b)} seeds: a test needs 2 each)"
        return out
    diff, p = out["difference"], out["welch_p"]
    significant = p < ALPHA
    if claim.direction == 0:
        out["verdict"] = (
            "contradicted: the returns differ"
            if significant
            else "not contradicted: no significant difference (equivalence not shown)"
        )
    elif significant:
        out["verdict"] = "holds" if diff * claim.direction > 0 else "contradicted"
    else:
        out["verdict"] = "not decided"
    return out


def paper_claims(rows: list[dict]) -> tuple[list[dict], str]:
    """Each of the paper's claims per environment and arm, with Welch's test and a verdict.

    A claim holds (or is contradicted) where Welch's two-sided test is significant at
    ``ALPHA`` in (against) its direction; otherwise it is not decided, and the row says how many
    seeds per arm would see the observed difference with 80% power at the observed spread
    (:func:`~torchrl_sparse_attn.stats.seeds_for_power`). Runs exported before they finished
    are left out.
    """
    finished = [r for r in rows if "[partial" not in r["normalizer"]]
    by_env: dict = defaultdict(dict)
    for r in finished:
        by_env[r["env"]][r["normalizer"]] = r
    out = []
    for claim in CLAIMS:
        for env, arms in sorted(by_env.items()):
            if claim.envs is not None and env not in claim.envs:
                continue
            pairs = []
            if claim.reference == "softmax" and "softmax (MAAC)" in arms:
                pairs = [(lab, "softmax (MAAC)") for lab in arms if lab.startswith("γ-sparsemax")]
            elif claim.reference == "next_gamma":
                fixed = sorted(
                    (lab for lab in arms if _fixed_gamma(lab) is not None), key=_fixed_gamma
                )
                pairs = list(zip(fixed[:-1], fixed[1:]))
            for lab, ref in sorted(pairs, key=lambda p: _label_order(p[0])):
                a, b = _finite(arms[lab][claim.field]), _finite(arms[ref][claim.field])
                if not a and not b:
                    continue  # the statistic does not exist here (e.g. no ground truth)
                out.append(
                    {
                        "claim": claim.name,
                        "statement": claim.statement,
                        "env": env,
                        "arm": lab,
                        "reference": ref,
                        "statistic": claim.field,
                        "arm_values": a,
                        "reference_values": b,
                        **_verdict(claim, a, b),
                    }
                )
    lines = [
        f"Welch's two-sided test at α = {ALPHA}; 'seeds to decide': seeds per arm that would "
        "see the observed difference with 80% power at the spreads observed in each arm "
        "(Welch's degrees of freedom). Finished runs only; each arm is tested on its own (no "
        "correction for testing several γ against softmax: with three, one of them reaches "
        "p < 0.05 by chance about one time in seven).",
        "",
        "| claim | env | arm | against | arm (mean ± std, seeds) | against (mean ± std, seeds) "
        "| difference | Welch p | verdict | seeds to decide |",
        "|---|---|---|---|---|---|---:|---:|---|---:|",
    ]
    for r in out:
        d = _DIGITS.get(r["statistic"], 0)
        lines.append(
            f"| {r['statement']} | {r['env']} | {r['arm']} | {r['reference']} "
            f"| {_summary(r['arm_values'], d)} | {_summary(r['reference_values'], d)} "
            f"| {_fmt(r['difference'], d)} | {_fmt(r['welch_p'], 3)} | {r['verdict']} "
            f"| {_seeds_cell(r['seeds_to_decide'])} |"
        )
    return out, "\n".join(lines) + "\n"


#: decimals of each per-seed statistic in the comparison tables
_DIGITS = {"zero_fractions": 3, "masses_on_ground_truth": 3, "final_returns": 2, "aucs": 2}

#: what a scheduled or learned γ is compared on, each with its name in the table
ADAPTIVE_GAMMA_STATISTICS = (
    ("final_returns", f"final greedy return (last {FINAL_EVALS} evaluations)"),
    ("aucs", "area under the greedy curve"),
    ("zero_fractions", "exact-zero weights (last snapshot)"),
    ("masses_on_ground_truth", "attention on ground truth (last snapshot)"),
)


def adaptive_vs_fixed_gamma(rows: list[dict]) -> tuple[list[dict], str]:
    """Each scheduled or learned γ arm against softmax and each fixed γ of its environment.

    Issue #14's question: does annealing γ, or learning it per head, do better than choosing
    one γ by hand? Per statistic (:data:`ADAPTIVE_GAMMA_STATISTICS`), the difference of the
    means over seeds (adaptive minus reference), Welch's two-sided p and, where it is not
    significant at ``ALPHA``, the seeds per arm that would see that difference with 80% power.
    Finished runs only.
    """
    by_env: dict = defaultdict(dict)
    for r in rows:
        if "[partial" not in r["normalizer"]:
            by_env[r["env"]][r["normalizer"]] = r
    out = []
    for env, arms in sorted(by_env.items()):
        ordered = sorted(arms, key=_label_order)
        adaptive = [lab for lab in ordered if "→" in lab or "learned" in lab]
        references = [
            lab for lab in ordered if lab.startswith("softmax") or _fixed_gamma(lab) is not None
        ]
        for lab in adaptive:
            for ref in references:
                for field, _ in ADAPTIVE_GAMMA_STATISTICS:
                    a, b = _finite(arms[lab].get(field, [])), _finite(arms[ref].get(field, []))
                    if not a or not b:
                        continue  # e.g. no ground truth, or softmax's zero share
                    out.append(
                        {
                            "env": env,
                            "arm": lab,
                            "reference": ref,
                            "statistic": field,
                            "arm_values": a,
                            "reference_values": b,
                            **_welch_comparison(a, b),
                        }
                    )
    names = dict(ADAPTIVE_GAMMA_STATISTICS)
    lines = [
        f"Scheduled and learned γ against softmax and each fixed γ. Welch's two-sided test at "
        f"α = {ALPHA} (significant: p < {ALPHA}); 'seeds to decide': seeds per arm that would "
        "see the observed difference with 80% power at the observed spreads. Finished runs "
        "only; no correction for the number of comparisons.",
        "",
        "| env | arm | against | statistic | arm (mean ± std, seeds) "
        "| against (mean ± std, seeds) | difference | Welch p | significant | seeds to decide |",
        "|---|---|---|---|---|---|---:|---:|---|---:|",
    ]
    for r in out:
        d = _DIGITS[r["statistic"]]
        p = r["welch_p"]
        significant = "n/a" if p != p else ("yes" if p < ALPHA else "no")
        lines.append(
            f"| {r['env']} | {r['arm']} | {r['reference']} | {names[r['statistic']]} "
            f"| {_summary(r['arm_values'], d)} | {_summary(r['reference_values'], d)} "
            f"| {_fmt(r['difference'], d)} | {_fmt(p, 3)} | {significant} "
            f"| {_seeds_cell(r['seeds_to_decide'])} |"
        )
    return out, "\n".join(lines) + "\n"


#: MAAC on Rover-Tower after 50,000 episodes as its author reports it (~6 per step x 25 steps,
#: the mean over agents of the episode reward)
REPORTED_MAAC_RT = 125.0


def against_reported_maac(rows: list[dict]) -> tuple[list[dict], str]:
    """Each Rover-Tower arm's final returns beside MAAC's reported ~125 after 50,000 episodes."""
    out = []
    for r in rows:
        if r["env"] != "rover_tower":
            continue
        out.append(
            {
                "arm": r["normalizer"],
                "seeds": r["seeds"],
                "episodes": r["episodes"],
                "greedy": r["final_return_mean"],
                "greedy_std": r["final_return_std"],
                "greedy_share": r["final_return_mean"] / REPORTED_MAAC_RT,
                "training": r["final_train_return_mean"],
                "training_share": r["final_train_return_mean"] / REPORTED_MAAC_RT,
            }
        )
    lines = [
        f"MAAC's author reports ~{REPORTED_MAAC_RT:g} per episode on Rover-Tower after 50,000 "
        "episodes (mean over agents of the episode reward).",
        "",
        f"| arm | seeds | episodes | final greedy return (last {FINAL_EVALS} evaluations) "
        f"| share of {REPORTED_MAAC_RT:g} | final training return | share of "
        f"{REPORTED_MAAC_RT:g} |",
        "|---|---:|---:|---|---:|---:|---:|",
    ]
    for r in out:
        lines.append(
            f"| {r['arm']} | {r['seeds']} | {r['episodes']} | {_fmt(r['greedy'])} ± "
            f"{_fmt(r['greedy_std'])} | {_pct(r['greedy_share'])} | {_fmt(r['training'])} "
            f"| {_pct(r['training_share'])} |"
        )
    return out, "\n".join(lines) + "\n"


def _write_report(out: str, name: str, rows: list[dict], text: str) -> None:
    """``<name>.md`` (the table) and ``<name>.json`` (its rows) in ``out``."""
    with open(os.path.join(out, f"{name}.md"), "w") as f:
        f.write(text)
    with open(os.path.join(out, f"{name}.json"), "w") as f:
        json.dump(rows, f, indent=1)


def analyse(roots: list[str], out: str) -> tuple[str, list[str]]:
    runs = [r for root in roots for r in find_runs(root)]
    if not runs:
        raise SystemExit(
            f"no train.py runs (directories with metrics.csv and config.yaml) under {roots}"
        )
    os.makedirs(out, exist_ok=True)
    data = collect(runs)
    rows = results_table(data)
    table = write_table(rows, out)
    reports = {
        "claims": paper_claims(rows),
        "adaptive_vs_fixed_gamma": adaptive_vs_fixed_gamma(rows),
    }
    if "rover_tower" in data:
        reports["fidelity"] = fidelity(data)
        reports["maac_reference"] = against_reported_maac(rows)
    figures = make_figures(data, out)
    reports["learned_gamma"] = learned_gamma_table(data)
    reports["gap_vs_agents"] = gap_vs_agents(data)
    for name, (found, text) in reports.items():
        if found:
            _write_report(out, name, found, text)
    if reports["gap_vs_agents"][0]:
        figures += gap_figures(reports["gap_vs_agents"][0], out)
    return table, figures


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser("run", help="run (or resume) the comparison's train.py runs")
    run.add_argument("--env", nargs="+", default=["rover_tower"])
    run.add_argument(
        "--episodes",
        type=int,
        nargs="+",
        default=[50_000],
        help="per env (one value for all, or one per --env)",
    )
    run.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    run.add_argument("--gammas", type=float, nargs="+", default=list(GAMMAS))
    run.add_argument("--workers", type=int, default=1, help="runs at once (one torch thread each)")
    run.add_argument("--out", default=os.path.join(ROOT, "runs", "reproduce"))
    run.add_argument(
        "--extra",
        nargs="*",
        default=[],
        help="more overrides for every run, e.g. env.backend=vectorized",
    )
    an = sub.add_parser("analyse", help="figures and the results table from finished runs")
    an.add_argument("roots", nargs="+")
    an.add_argument("--out", default=os.path.join(ROOT, "results"))
    args = parser.parse_args(argv)
    if args.cmd == "run":
        sys.path.append(os.path.dirname(os.path.abspath(__file__)))  # after ROOT: envs/ wins
        from run_queue import run_queue, sweep_plan

        if len(args.episodes) not in (1, len(args.env)):
            raise SystemExit(
                f"error: --episodes {args.episodes}: give one count, or one per --env {args.env}"
            )
        if args.workers < 1:
            raise SystemExit(f"error: --workers must be >= 1, got {args.workers}")
        episodes = args.episodes * len(args.env) if len(args.episodes) == 1 else args.episodes
        try:
            plan = sweep_plan(args.env, episodes, args.seeds, args.gammas, args.out, args.extra)
        except ValueError as err:
            raise SystemExit(f"error: --gammas: {err}") from err
        sys.exit(1 if run_queue(plan, args.workers, export_each=False) else 0)
    table, figures = analyse(args.roots, args.out)
    print(table)
    print("\n".join(figures))


if __name__ == "__main__":
    main()

"""The analysis's figures (PNG, matplotlib's Agg backend): the paper's Fig. 2-4 and the
attention, exact zeros and γ over training; the gap between sparse and softmax attention vs N.
"""

from __future__ import annotations

import os
from collections import defaultdict

from .runs import group_mean, labels_in_order, row_arm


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
            [(s["episodes"], group_mean(s["stats"], name)) for s in r["stats"]]
            for r in by_label[lab]
        ]
        _plot_band(ax, [s for s in series if s], lab, colors[lab])
    ax.set_xlabel("training episodes")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save_figure(fig, path, dpi=120)


#: the fresh-state figure drawn at the end of each return panel of Fig. 3
_FRESH_MODE = {"curve": "greedy"}


def make_figures(data: dict, out: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import torch

    from envs.ground_truth import run_ground_truth

    written = []
    for env, by_label in sorted(data.items()):
        labels = labels_in_order(by_label)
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
                if field in _FRESH_MODE and all(r.get("fresh") for r in by_label[lab]):
                    # the final models on the fresh-state evaluation, mean ± std over seeds
                    fresh = [r["fresh"][_FRESH_MODE[field]]["mean"] for r in by_label[lab]]
                    m = float(np.mean(fresh))
                    sd = float(np.std(fresh, ddof=1)) if len(fresh) > 1 else 0.0
                    at = max(r["episodes"] for r in by_label[lab])
                    ax.errorbar([at], [m], yerr=[sd], color=colors[lab], marker="D", capsize=4)
            ax.set_xlabel("training episodes")
            ax.set_ylabel(f"mean episode {ylabel}", fontsize=8)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(
            f"{env}: return vs episodes (mean ± std over seeds; ◆: the final models on the "
            "fresh-state evaluation)",
            fontsize=10,
        )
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


def gap_figures(rows: list[dict], out: str) -> list[str]:
    """Return, exact zeros and mass on the ground truth vs the number of agents, per arm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for name in sorted({r["env"] for r in rows}):
        mine = [r for r in rows if r["env"] == name]
        arms = {r["normalizer"]: row_arm(r) for r in mine}
        labels = sorted(arms, key=lambda lab: arms[lab].order)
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

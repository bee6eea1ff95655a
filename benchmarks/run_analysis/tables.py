"""The analysis's tables: each a list of rows (JSON) and its Markdown, from :func:`collect`.

:func:`results_table` (final return, confidence intervals, area under the curve, episodes to
80%, exact zeros, attention on ground truth), :func:`learned_gamma_table`, :func:`gap_vs_agents`,
:func:`fidelity` (against the original MAAC code's Rover-Tower run) and
:func:`against_reported_maac`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
from collections import defaultdict

from torchrl_sparse_attn.analysis.stats import (
    area_under_curve,
    bootstrap_ci,
    student_t_quantile,
    welch_t_test,
)

from .runs import (
    FINAL_EVALS,
    finite,
    group_mean,
    labels_in_order,
    mean_before,
    mean_std,
    tail_mean,
    value_at,
)


def fmt(x, digits=2):
    return "n/a" if x != x else f"{x:.{digits}f}"


def pct(x):
    return "n/a" if x != x else f"{100 * x:.1f}%"


#: what the headline return of a row is: the fresh-state evaluation of the final models, or,
#: where an environment's finished runs lack it, the in-training evaluations
FRESH, IN_TRAINING = "fresh-state", "in-training"
#: share of the way from a seed's first evaluation to the best final return (episodes to 80%)
CONVERGENCE_SHARE = 0.8


def fresh_source(by_label: dict) -> tuple[bool, list[str]]:
    """Whether an environment's headline is the fresh-state return (every finished run has
    fresh-state figures), and the finished runs that lack them."""
    from benchmarks.fresh_eval import _display_path

    finished = [r for runs in by_label.values() for r in runs if r.get("finished")]
    missing = [_display_path(r["run_dir"]) for r in finished if not r.get("fresh")]
    return bool(finished) and not missing, missing


def results_table(data: dict) -> list[dict]:
    """One row per environment and arm (see :func:`write_table` for the columns).

    The headline final return (``final_returns``, per seed) is each finished run's greedy
    return on the fresh-state evaluation (:mod:`benchmarks.fresh_eval`) where every finished run
    of the environment has one, else the in-training figure: the mean of a run's last
    ``FINAL_EVALS`` greedy evaluations (``in_training_returns``, always in the row beside it).
    Episodes to 80% are read from the in-training curves: the first evaluation at which a seed
    reaches its first evaluation's return plus ``CONVERGENCE_SHARE`` of the way from there to
    the best arm's mean in-training final return (``episodes_to_80pct_best``).
    """
    rows = []
    for env, by_label in sorted(data.items()):
        use_fresh, missing = fresh_source(by_label)
        logged = {}
        for label, runs in by_label.items():
            # one greedy evaluation is a few dozen episodes whose returns spread by ~40: average
            # the last FINAL_EVALS evaluations of each run
            logged[label] = [tail_mean(r["curve"]) for r in runs if r["curve"]]
        best = max((mean_std(v)[0] for v in logged.values() if finite(v)), default=math.nan)
        # a row's headline is fresh-state where its environment's and all its own runs are
        sources = {
            label: FRESH if use_fresh and all(r.get("fresh") for r in runs) else IN_TRAINING
            for label, runs in by_label.items()
        }
        finals = {
            label: [r["fresh"]["greedy"]["mean"] for r in runs]
            if sources[label] == FRESH
            else logged[label]
            for label, runs in by_label.items()
        }
        for label in labels_in_order(by_label):
            runs = by_label[label]
            fresh_runs = [r for r in runs if r.get("fresh")]
            source = sources[label]
            m, s = mean_std(finals[label])
            to80, targets = [], []
            for r in runs:
                start = r["curve"][0][1] if r["curve"] else math.nan
                target = start + CONVERGENCE_SHARE * (best - start)
                targets.append(target)
                to80.append(next((e for e, v in r["curve"] if v >= target), math.nan))
            last_stats = [r["stats"][-1]["stats"] for r in runs if r["stats"]]
            zeros = [group_mean(st, "zero_fraction") for st in last_stats]
            masses = [group_mean(st, "mass_on_relevant") for st in last_stats]
            zero, mass = mean_std(zeros)[0], mean_std(masses)[0]
            train_m, train_s = mean_std(
                [tail_mean(r["train_curve"]) for r in runs if r["train_curve"]]
            )
            finals_l = finite(finals[label])
            logged_l = finite(logged[label])
            soft = next(
                (
                    lab
                    for lab, rs in by_label.items()
                    if rs[0]["arm"].is_softmax and rs[0]["arm"].partial_episodes is None
                ),
                None,
            )
            welch_p = welch_p_logged = math.nan
            if soft is not None and label != soft:
                # headlines of one kind only (a row of unfinished runs stays in-training)
                if sources[soft] == source:
                    welch_p = _welch_p(finals_l, finite(finals[soft]))
                welch_p_logged = _welch_p(logged_l, finite(logged[soft]))
            aucs = [area_under_curve(r["curve"]) for r in runs if len(r["curve"]) > 1]
            fresh_sampled = [r["fresh"]["sampled"]["mean"] for r in fresh_runs]
            rows.append(
                {
                    "env": env,
                    "normalizer": label,
                    # what the claims pair and order arms by: read from the runs' configs
                    "arm": dataclasses.asdict(runs[0]["arm"]),
                    "return_source": source,
                    "final_returns": finals_l,
                    "final_return_ci95": list(bootstrap_ci(finals_l)),
                    "welch_p_vs_softmax": welch_p,
                    "in_training_returns": logged_l,
                    "in_training_return_mean": mean_std(logged_l)[0],
                    "in_training_return_std": mean_std(logged_l)[1],
                    "in_training_return_ci95": list(bootstrap_ci(logged_l)),
                    "in_training_welch_p_vs_softmax": welch_p_logged,
                    "last_logged_returns": [r["curve"][-1][1] for r in runs if r["curve"]],
                    "fresh_returns": [r["fresh"]["greedy"]["mean"] for r in fresh_runs],
                    "fresh_sampled_returns": fresh_sampled,
                    "fresh_sampled_return_mean": mean_std(fresh_sampled)[0],
                    "fresh_sampled_return_std": mean_std(fresh_sampled)[1],
                    "fresh_episodes": [r["fresh"]["greedy"]["n"] for r in fresh_runs],
                    "fresh_missing": [
                        m for m in missing if any(m == _shown(r["run_dir"]) for r in runs)
                    ],
                    "auc_mean": mean_std(aucs)[0],
                    "auc_std": mean_std(aucs)[1],
                    "aucs": finite(aucs),
                    "episodes_to_80pct_ci95": list(bootstrap_ci(to80)),
                    "seeds": len(runs),
                    "episodes": runs[0]["episodes"],
                    "final_return_mean": m,
                    "final_return_std": s,
                    "final_train_return_mean": train_m,
                    "final_train_return_std": train_s,
                    "episodes_to_80pct": mean_std(to80)[0],
                    "episodes_to_80pct_reached": sum(1 for x in to80 if x == x),
                    # per seed; a seed that never reached it counts at its budget (at least)
                    "episodes_to_80pct_censored": [
                        x if x == x else r["episodes"] for x, r in zip(to80, runs)
                    ],
                    "episodes_to_80pct_best": best,
                    "episodes_to_80pct_targets": targets,
                    "zero_fraction": zero,
                    "zero_fractions": finite(zeros),
                    "mass_on_ground_truth": mass,
                    "masses_on_ground_truth": finite(masses),
                }
            )
    return rows


def _shown(run_dir: str) -> str:
    from benchmarks.fresh_eval import _display_path

    return _display_path(run_dir)


def _welch_p(a: list, b: list) -> float:
    return welch_t_test(a, b)[1] if len(a) > 1 and len(b) > 1 else math.nan


def _per_seed(values: list, digits: int = 1) -> str:
    return ", ".join(fmt(v, digits) for v in values)


def write_table(rows: list[dict], out: str) -> str:
    lines = [
        "| env | normalizer | seeds | episodes | final greedy return (mean ± std over seeds; "
        "per seed) | source | bootstrap 95% CI | Welch p vs softmax "
        f"| in-training: last {FINAL_EVALS} evaluations (mean ± std; per seed) | Welch p "
        "(in-training) | fresh-state sampled return | area under the greedy curve "
        f"| final training return (last {FINAL_EVALS} log rows) | episodes to 80% (95% CI) "
        "| exact-zero weights | attention on ground truth |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        reached = (
            f" ({r['episodes_to_80pct_reached']}/{r['seeds']} seeds)"
            if r["episodes_to_80pct_reached"] < r["seeds"]
            else ""
        )
        source = r["return_source"]
        if source == FRESH:
            n = "/".join(str(x) for x in sorted(set(r["fresh_episodes"])))
            source += f" ({n} episodes a seed)"
        lines.append(
            f"| {r['env']} | {r['normalizer']} | {r['seeds']} | {r['episodes']} "
            f"| {fmt(r['final_return_mean'])} ± {fmt(r['final_return_std'])} "
            f"({_per_seed(r['final_returns'])}) | {source} "
            f"| [{fmt(r['final_return_ci95'][0])}, {fmt(r['final_return_ci95'][1])}] "
            f"| {fmt(r['welch_p_vs_softmax'], 3)} "
            f"| {fmt(r['in_training_return_mean'])} ± {fmt(r['in_training_return_std'])} "
            f"({_per_seed(r['in_training_returns'])}) "
            f"| {fmt(r['in_training_welch_p_vs_softmax'], 3)} "
            f"| {fmt(r['fresh_sampled_return_mean'])} ± {fmt(r['fresh_sampled_return_std'])} "
            f"| {fmt(r['auc_mean'])} ± {fmt(r['auc_std'])} "
            f"| {fmt(r['final_train_return_mean'])} ± {fmt(r['final_train_return_std'])} "
            f"| {fmt(r['episodes_to_80pct'], 0)}{reached} "
            f"[{fmt(r['episodes_to_80pct_ci95'][0], 0)}, "
            f"{fmt(r['episodes_to_80pct_ci95'][1], 0)}] | "
            f"{pct(r['zero_fraction'])} | {fmt(r['mass_on_ground_truth'], 3)} |"
        )
    text = "\n".join(lines) + "\n" + table_notes(rows)
    with open(os.path.join(out, "results.md"), "w") as f:
        f.write(text)
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(rows, f, indent=2)
    return text


def table_notes(rows: list[dict]) -> str:
    """What the results table's columns are, with each environment's 80% thresholds."""
    best = {r["env"]: r["episodes_to_80pct_best"] for r in rows}
    lines = [
        "",
        f"Final greedy return: per seed, the {FRESH} evaluation of its final model (greedy "
        "policy, start states used neither in training nor in the in-training evaluations: "
        "`python -m benchmarks.fresh_eval`, the episodes a seed in the source column) where "
        "every finished run of the environment has one; otherwise, and for partial runs, the "
        f"{IN_TRAINING} figure: the mean of the run's last {FINAL_EVALS} greedy evaluations "
        "during training (each on the same fixed start states), shown beside it in every row. "
        "Mean ± std over seeds; the bootstrap interval and Welch's p (against softmax) are of "
        "the per-seed values. Fresh-state sampled return: the same episodes with sampled "
        "actions.",
        "",
        f"Episodes to 80%: the first in-training evaluation at which a seed's greedy return "
        f"reaches its first evaluation's return plus {CONVERGENCE_SHARE:g} of the way from there "
        "to the best arm's mean in-training final return (of its environment: "
        + ", ".join(f"{env} {fmt(b)}" for env, b in best.items())
        + "); a seed that never does counts at its budget in the tests. Area under the greedy "
        "curve: the in-training curve's mean level (trapezoids over the episodes).",
    ]
    missing = [m for r in rows for m in r["fresh_missing"]]
    if missing:
        lines += [
            "",
            f"Finished runs without fresh-state figures (their environments' headline is the "
            f"{IN_TRAINING} figure): " + ", ".join(missing) + ". Evaluate them with `python -m "
            "benchmarks.fresh_eval <run dirs>` and rerun the analysis.",
        ]
    return "\n".join(lines) + "\n"


def learned_gamma_table(data: dict) -> tuple[list[dict], str]:
    """The γ of every head at the end of each run whose γ is learned or scheduled.

    Heads are exchangeable (each run orders its own), so the table lists every run's heads as
    they are and summarises them by their geometric mean and range; a row per run, then a
    row per arm over its seeds' heads.
    """
    rows = []
    for env, by_label in sorted(data.items()):
        for label in labels_in_order(by_label):
            for r in sorted(by_label[label], key=lambda r: r["seed"]):
                finals = [c[-1][1] for c in r["gamma_curves"] if c]
                if not finals:
                    continue
                halfway = [value_at(c, c[-1][0] / 2) for c in r["gamma_curves"] if c]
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


def _geometric_mean(xs) -> float:
    return math.exp(sum(math.log(x) for x in xs) / len(xs))


def gap_vs_agents(data: dict) -> tuple[list[dict], str]:
    """Whether the gap between sparse and softmax attention grows with the number of agents.

    Runs of one environment (``config.env.name``) at several team sizes (agents counted from
    the attention snapshots) are compared at the budget they all have, the smallest planned
    episodes among the sizes: per size and arm, the greedy return (mean of the last
    evaluations at or before that budget, over the seeds that reach it; partial runs count),
    its gap to softmax with the Welch p-value, and the exact-zero share and attention mass on
    the ground truth of the last snapshot at or before the budget (with what a uniform weight
    over the others would put there: the relevant agents' count over the N - 1 others).
    The returns are in-training evaluations: no model is saved at the common budget of a run
    that trained longer, so there is no fresh-state figure to read there.
    """
    by_env: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    for by_label in data.values():
        for label, runs in by_label.items():
            for r in runs:
                if r["n_agents"] is not None:
                    name = r["config"]["env"]["name"]
                    by_env[name][r["n_agents"]][r["arm"].base].append(r)
    rows = []
    for name, by_n in sorted(by_env.items()):
        if len(by_n) < 2:
            continue
        budget = min(r["episodes"] for arms in by_n.values() for rs in arms.values() for r in rs)
        for n, arms in sorted(by_n.items()):
            # the runs that reach the budget (partial ones included), per arm
            reached = {
                lab: [(r, mean_before(r["curve"], budget)) for r in rs] for lab, rs in arms.items()
            }
            arms = {
                lab: [r for r, v in pairs if not math.isnan(v)] for lab, pairs in reached.items()
            }
            returns = {
                lab: [v for _, v in pairs if not math.isnan(v)] for lab, pairs in reached.items()
            }
            arms = {lab: rs for lab, rs in arms.items() if rs}
            # the arm of each label, finished or not (partial runs pool with their arm here)
            arm_of = {
                lab: dataclasses.replace(rs[0]["arm"], partial_episodes=None)
                for lab, rs in arms.items()
            }
            soft = next((lab for lab in arms if arm_of[lab].is_softmax), None)
            for lab in sorted(arms, key=lambda lab: arm_of[lab].order):
                rs = arms[lab]
                m, sd = mean_std(returns[lab])
                gap, p = math.nan, math.nan
                if soft is not None and lab != soft and returns[soft] and returns[lab]:
                    gap = m - mean_std(returns[soft])[0]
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
                        "arm": dataclasses.asdict(arm_of[lab]),
                        "budget": budget,
                        "seeds": len(returns[lab]),
                        "return_mean": m,
                        "return_std": sd,
                        "gap_vs_softmax": gap,
                        "welch_p_vs_softmax": p,
                        "zero_fraction": mean_std([group_mean(st, "zero_fraction") for st in last])[
                            0
                        ],
                        "mass_on_ground_truth": mean_std(
                            [group_mean(st, "mass_on_relevant") for st in last]
                        )[0],
                        "uniform_mass": mean_std([_uniform_mass(r, n) for r in rs])[0],
                    }
                )
    lines = [
        "| env | agents | arm | seeds | in-training greedy return at the common budget "
        "(mean ± std) "
        "| gap vs softmax | Welch p | exact-zero weights | attention on ground truth "
        "| uniform would put |",
        "|---|---:|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['env']} | {r['n_agents']} | {r['normalizer']} | {r['seeds']} "
            f"| {fmt(r['return_mean'])} ± {fmt(r['return_std'])} (≤ {r['budget']} episodes) "
            f"| {fmt(r['gap_vs_softmax'])} | {fmt(r['welch_p_vs_softmax'], 3)} "
            f"| {pct(r['zero_fraction'])} | {fmt(r['mass_on_ground_truth'], 3)} "
            f"| {fmt(r['uniform_mass'], 3)} |"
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


#: the original MAAC code's Rover-Tower training return on this project's machine kind: mean over
#: agents of the logged episode reward, in 120-episode windows over the first 1,200 episodes
ORIGINAL_MAAC_RT_WINDOWS = (-15.7, -7.6, -15.3, -10.0, -6.9, -7.6, -2.4, 2.5, -4.5, 6.9)


FIDELITY_WINDOW = 120


def fidelity(data: dict) -> tuple[list[dict], str]:
    """Our softmax Rover-Tower training return per 120-episode window beside the original's.

    A run's ``train_return`` logged at episode ``120 k`` is the mean over its last 120
    episodes (``experiment.log_every_episodes=120``), i.e. window ``k``. Per window: our seeds'
    values, their range, and whether the original's value lies inside it; below the table, how
    often it does against how often a further seed of ours would (``(n - 1) / (n + 1)`` for
    ``n`` exchangeable seeds), and whether the original's mean over the windows lies inside
    the 95% prediction interval of our seeds' means (Student's t, ``n - 1`` dof).
    """
    # partial runs count here: the windows are their first 1,200 episodes
    by_label = data.get("rover_tower", {})
    runs = [r for rs in by_label.values() for r in rs if r["arm"].is_softmax]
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
                "ours_mean": mean_std(ours)[0],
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
            f"{fmt(r['ours_mean'], 1)} | {'yes' if r['inside'] else 'no'} |"
        )
    return rows, "\n".join(lines) + "\n" + _fidelity_summary(rows)


def _fidelity_summary(rows: list[dict]) -> str:
    """How often the original lies inside our seeds' range, and whether its mean over the
    windows lies inside the prediction interval of one more seed of ours."""
    seeds = max((len(r["ours"]) for r in rows), default=0)
    # windows every seed reached (a partial seed would change the range's chance per window)
    full = [r for r in rows if len(r["ours"]) == seeds]
    if seeds < 2 or len(full) < 2:
        return (
            f"\n{seeds} seed(s) of ours over {len(full)} window(s): a comparison needs 2 "
            "seeds over 2 windows.\n"
        )
    n = len(full)
    inside = sum(r["inside"] for r in full)
    chance = (seeds - 1) / (seeds + 1)
    # P(at most `inside` of the windows) were the original one more exchangeable seed of ours
    tail = sum(math.comb(n, k) * chance**k * (1 - chance) ** (n - k) for k in range(inside + 1))
    # one value per seed and per run: the mean over the windows (curves are smooth, so the
    # windows of one run are not independent samples; its mean over them is one)
    per_seed = [statistics.fmean(r["ours"][i] for r in full) for i in range(seeds)]
    original = statistics.fmean(r["original"] for r in full)
    m, sd = statistics.fmean(per_seed), statistics.stdev(per_seed)
    half = student_t_quantile(0.975, seeds - 1) * sd * math.sqrt(1 + 1 / seeds)
    within = m - half <= original <= m + half
    seed_means = ", ".join(f"{v:.1f}" for v in per_seed)
    return (
        f"\nThe original lies inside our {seeds} seeds' range in {inside} of {n} windows; were it "
        f"a further seed of ours it would with probability {chance:.2f} per window, and "
        f"{inside} or fewer of {n} with probability {tail:.2f} (the windows of one run are "
        f"not independent: a rough guide). Over the {n} windows the original's mean is "
        f"{original:.1f}; our seeds' are {seed_means} (mean {m:.1f}, sd {sd:.1f}), whose 95% "
        f"prediction interval for one more seed is [{m - half:.1f}, {m + half:.1f}]: the "
        f"original lies {'inside' if within else 'outside'} it.\n"
    )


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
                "greedy_source": r.get("return_source", IN_TRAINING),
                "greedy_share": r["final_return_mean"] / REPORTED_MAAC_RT,
                "in_training_greedy": r.get("in_training_return_mean", math.nan),
                "in_training_greedy_share": r.get("in_training_return_mean", math.nan)
                / REPORTED_MAAC_RT,
                "training": r["final_train_return_mean"],
                "training_share": r["final_train_return_mean"] / REPORTED_MAAC_RT,
            }
        )
    lines = [
        f"MAAC's author reports ~{REPORTED_MAAC_RT:g} per episode on Rover-Tower after 50,000 "
        "episodes (mean over agents of the episode reward).",
        "",
        "| arm | seeds | episodes | final greedy return (source) "
        f"| share of {REPORTED_MAAC_RT:g} | in-training greedy (last {FINAL_EVALS} evaluations) "
        f"| share of {REPORTED_MAAC_RT:g} | final training return | share of "
        f"{REPORTED_MAAC_RT:g} |",
        "|---|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in out:
        lines.append(
            f"| {r['arm']} | {r['seeds']} | {r['episodes']} | {fmt(r['greedy'])} ± "
            f"{fmt(r['greedy_std'])} ({r['greedy_source']}) | {pct(r['greedy_share'])} "
            f"| {fmt(r['in_training_greedy'])} | {pct(r['in_training_greedy_share'])} "
            f"| {fmt(r['training'])} | {pct(r['training_share'])} |"
        )
    return out, "\n".join(lines) + "\n"

"""The paper's claims, and issue #14's adaptive γ, put to Welch's test on the results table.

Every comparison is two arms' per-seed values of one statistic (a row of
:func:`~run_analysis.tables.results_table`): the difference of the means, Welch's two-sided p
and, where it is not significant, the seeds per arm that would decide it.
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import NamedTuple

from torchrl_sparse_attn.analysis.stats import seeds_for_power, welch_ci, welch_t_test

from .runs import FINAL_EVALS, finite, mean_std, row_arm
from .tables import CONVERGENCE_SHARE, IN_TRAINING, fmt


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
        "γ-sparsemax converges faster than MAAC (episodes until a seed's greedy evaluation "
        f"first covers {CONVERGENCE_SHARE:.0%} of the way from its first evaluation to the best "
        "arm's final in-training return)",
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


def _welch_comparison(a: list, b: list) -> dict:
    """The difference of the means of ``a`` and ``b``, its Welch ``1 - ALPHA`` confidence
    interval, Welch's two-sided p and, where it is not significant at ``ALPHA``, the seeds per
    arm that would see that difference with 80% power at the two spreads (the interval, the
    test and the seeds are NaN where a side has fewer than 2 values)."""
    out = {
        "difference": math.nan,
        "difference_ci": (math.nan, math.nan),
        "welch_p": math.nan,
        "seeds_to_decide": math.nan,
    }
    if a and b:
        out["difference"] = mean_std(a)[0] - mean_std(b)[0]
    if len(a) < 2 or len(b) < 2:
        return out
    out["welch_p"] = welch_t_test(a, b)[1]
    out["difference_ci"] = welch_ci(a, b, level=1 - ALPHA)
    if not out["welch_p"] < ALPHA:
        out["seeds_to_decide"] = seeds_for_power(
            mean_std(a)[1], abs(out["difference"]), alpha=ALPHA, sd_other=mean_std(b)[1]
        )
    return out


def _difference_cell(row: dict, digits: int) -> str:
    lo, hi = row["difference_ci"]
    ci = "" if lo != lo else f" [{fmt(lo, digits)}, {fmt(hi, digits)}]"
    return fmt(row["difference"], digits) + ci


def _seeds_cell(seeds: float) -> str:
    return "" if seeds != seeds else ("∞" if seeds == math.inf else str(seeds))


def _summary(values: list, digits: int) -> str:
    m, sd = mean_std(values)
    return f"{fmt(m, digits)} ± {fmt(sd, digits)} ({len(values)})"


def _verdict(claim: Claim, a: list, b: list) -> dict:
    """Welch's test of ``a`` against ``b``, read in the claim's direction."""
    out = _welch_comparison(a, b)
    if len(a) < 2 or len(b) < 2:
        out["verdict"] = f"n/a ({len(a)} and {len(b)} seeds: a test needs 2 each)"
        return out
    diff, p = out["difference"], out["welch_p"]
    significant = p < ALPHA
    if claim.direction == 0:
        if significant:
            out["verdict"] = "contradicted: the returns differ"
        else:
            # what the seeds can say for equality: no difference larger than the interval's
            # farther end (an equivalence margin is the reader's to choose)
            bound = max(abs(x) for x in out["difference_ci"])
            out["verdict"] = (
                "not contradicted: no significant difference; the data cannot rule out one "
                f"of up to {fmt(bound, 2)}"
            )
    elif significant:
        out["verdict"] = "holds" if diff * claim.direction > 0 else "contradicted"
    else:
        out["verdict"] = "not decided"
    return out


def _return_field(field: str, arm: dict, ref: dict) -> tuple[str, str]:
    """The per-seed field a comparison reads, and the source of its returns: the headline
    (``final_returns``) where both rows' headlines are of one kind, else both rows' in-training
    returns (a fresh-state value is never compared with an in-training one)."""
    if field != "final_returns":
        return field, ""
    source = arm.get("return_source", IN_TRAINING)
    if source == ref.get("return_source", IN_TRAINING):
        return field, source
    return "in_training_returns", IN_TRAINING


def _finished_by_env(rows: list[dict]) -> dict:
    """``{env: {label: row}}`` of the rows of finished runs (partial ones never decide)."""
    by_env: dict = defaultdict(dict)
    for r in rows:
        if row_arm(r).partial_episodes is None:
            by_env[r["env"]][r["normalizer"]] = r
    return by_env


def paper_claims(rows: list[dict]) -> tuple[list[dict], str]:
    """Each of the paper's claims per environment and arm, with Welch's test and a verdict.

    A claim holds (or is contradicted) where Welch's two-sided test is significant at
    ``ALPHA`` in (against) its direction; otherwise it is not decided, and the row says how many
    seeds per arm would see the observed difference with 80% power at the observed spread
    (:func:`~torchrl_sparse_attn.analysis.stats.seeds_for_power`). Runs exported before they
    finished are left out.
    """
    by_env = _finished_by_env(rows)
    out = []
    for claim in CLAIMS:
        for env, arms in sorted(by_env.items()):
            if claim.envs is not None and env not in claim.envs:
                continue
            arm = {lab: row_arm(row) for lab, row in arms.items()}
            soft = next((lab for lab in arms if arm[lab].is_softmax), None)
            pairs = []
            if claim.reference == "softmax" and soft is not None:
                pairs = [(lab, soft) for lab in arms if arm[lab].normalizer == "sparsemax"]
            elif claim.reference == "next_gamma":
                fixed = sorted(
                    (lab for lab in arms if arm[lab].gamma_control == "fixed"),
                    key=lambda lab: arm[lab].gamma,
                )
                pairs = list(zip(fixed[:-1], fixed[1:]))
            for lab, ref in sorted(pairs, key=lambda p: arm[p[0]].order):
                field, source = _return_field(claim.field, arms[lab], arms[ref])
                a, b = finite(arms[lab][field]), finite(arms[ref][field])
                if not a and not b:
                    continue  # the statistic does not exist here (e.g. no ground truth)
                row = {
                    "claim": claim.name,
                    "statement": claim.statement,
                    "env": env,
                    "arm": lab,
                    "reference": ref,
                    "statistic": field,
                    "source": source,
                    "arm_values": a,
                    "reference_values": b,
                    **_verdict(claim, a, b),
                }
                if field == "final_returns":  # the in-training figure beside the headline
                    row["in_training"] = _welch_comparison(
                        finite(arms[lab].get("in_training_returns", [])),
                        finite(arms[ref].get("in_training_returns", [])),
                    )
                out.append(row)
    lines = [
        f"Welch's two-sided test at α = {ALPHA}, with his {round(100 * (1 - ALPHA))}% confidence "
        "interval of the difference (the differences the test would not reject); 'seeds to "
        "decide': seeds per arm that would see the observed difference with 80% power at the "
        "spreads observed in each arm "
        "(Welch's degrees of freedom). Finished runs only; each arm is tested on its own (no "
        "correction for testing several γ against softmax: with three, one of them reaches "
        "p < 0.05 by chance about one time in seven). Returns: the results table's headline "
        "final greedy return (its source: fresh-state, the final models on unseen start "
        f"states, or in-training, the mean of the last {FINAL_EVALS} evaluations), with the "
        "in-training comparison beside it. Episodes to "
        f"{CONVERGENCE_SHARE:.0%}: read from the in-training curves; a seed that never covers "
        f"{CONVERGENCE_SHARE:.0%} of the way from its first evaluation to the best arm's final "
        "in-training return within its budget counts at its budget, a lower bound on its time "
        "(when the reference arm's seeds never reach it, the difference is understated and the "
        "test is conservative).",
        "",
        "| claim | env | arm | against | source | arm (mean ± std, seeds) "
        f"| against (mean ± std, seeds) | difference [{round(100 * (1 - ALPHA))}% CI] | Welch p "
        "| verdict | seeds to decide | in-training: difference [CI], p |",
        "|---|---|---|---|---|---|---|---:|---:|---|---:|---|",
    ]
    for r in out:
        d = _DIGITS.get(r["statistic"], 0)
        beside = ""
        if "in_training" in r and r["source"] != IN_TRAINING:
            it = r["in_training"]
            beside = f"{_difference_cell(it, d)}, p = {fmt(it['welch_p'], 3)}"
        lines.append(
            f"| {r['statement']} | {r['env']} | {r['arm']} | {r['reference']} "
            f"| {r['source']} | {_summary(r['arm_values'], d)} "
            f"| {_summary(r['reference_values'], d)} "
            f"| {_difference_cell(r, d)} | {fmt(r['welch_p'], 3)} | {r['verdict']} "
            f"| {_seeds_cell(r['seeds_to_decide'])} | {beside} |"
        )
    return out, "\n".join(lines) + "\n"


#: decimals of each per-seed statistic in the comparison tables
_DIGITS = {
    "zero_fractions": 3,
    "masses_on_ground_truth": 3,
    "final_returns": 2,
    "in_training_returns": 2,
    "aucs": 2,
}


#: what a scheduled or learned γ is compared on, each with its name in the table (the
#: headline return's name gets its source)
ADAPTIVE_GAMMA_STATISTICS = (
    ("final_returns", "final greedy return"),
    ("in_training_returns", f"final greedy return, in-training (last {FINAL_EVALS} evaluations)"),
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
    out = []
    for env, arms in sorted(_finished_by_env(rows).items()):
        arm = {lab: row_arm(row) for lab, row in arms.items()}
        ordered = sorted(arms, key=lambda lab: arm[lab].order)
        adaptive = [lab for lab in ordered if arm[lab].gamma_control in ("scheduled", "learned")]
        references = [
            lab for lab in ordered if arm[lab].is_softmax or arm[lab].gamma_control == "fixed"
        ]
        for lab in adaptive:
            for ref in references:
                read, headline = _return_field("final_returns", arms[lab], arms[ref])
                for field, _ in ADAPTIVE_GAMMA_STATISTICS:
                    source = ""
                    if field == "final_returns":
                        if read != field:
                            continue  # headlines of two kinds: the in-training row says it
                        source = headline
                    elif field == "in_training_returns" and read == "final_returns":
                        if headline == IN_TRAINING:
                            continue  # the headline is this very figure
                    a, b = finite(arms[lab].get(field, [])), finite(arms[ref].get(field, []))
                    if not a or not b:
                        continue  # e.g. no ground truth, or softmax's zero share
                    out.append(
                        {
                            "env": env,
                            "arm": lab,
                            "reference": ref,
                            "statistic": field,
                            "source": source,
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
        f"| against (mean ± std, seeds) | difference [{round(100 * (1 - ALPHA))}% CI] | Welch p "
        "| significant | seeds to decide |",
        "|---|---|---|---|---|---|---:|---:|---|---:|",
    ]
    for r in out:
        d = _DIGITS[r["statistic"]]
        p = r["welch_p"]
        significant = "n/a" if p != p else ("yes" if p < ALPHA else "no")
        name = names[r["statistic"]] + (f" ({r['source']})" if r["source"] else "")
        lines.append(
            f"| {r['env']} | {r['arm']} | {r['reference']} | {name} "
            f"| {_summary(r['arm_values'], d)} | {_summary(r['reference_values'], d)} "
            f"| {_difference_cell(r, d)} | {fmt(p, 3)} | {significant} "
            f"| {_seeds_cell(r['seeds_to_decide'])} |"
        )
    return out, "\n".join(lines) + "\n"

"""The analysis pipeline: statistics against hand-computed values, and the whole reproduce
analysis (every figure and the table) on tiny smoke runs (two normalizers x two seeds)."""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import statistics

import numpy as np
import pytest
import torch
from train_cli import run_train

from benchmarks.run_analysis import analyse
from benchmarks.run_analysis.claims import adaptive_vs_fixed_gamma, paper_claims
from benchmarks.run_analysis.runs import collect, find_runs, run_arm, run_label
from envs.ground_truth import attention_ground_truth
from torchrl_sparse_attn.analysis import (
    attention_mass_on,
    load_attention_snapshots,
)
from torchrl_sparse_attn.analysis.metrics import attention_statistics

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# under pytest-xdist: one worker for the module (its smoke runs are trained once)
pytestmark = pytest.mark.xdist_group("analysis")


def test_attention_statistics_hand_computed():
    # 2 samples, 2 agents, 2 heads, N = 3 agents; agent i's own column is i.
    w = torch.tensor(
        [
            [[[0.0, 0.5, 0.5], [0.0, 1.0, 0.0]], [[0.25, 0.0, 0.75], [1.0, 0.0, 0.0]]],
            [[[0.0, 0.2, 0.8], [0.0, 0.0, 1.0]], [[0.5, 0.0, 0.5], [0.1, 0.0, 0.9]]],
        ]
    )
    s = attention_statistics(w, self_index=torch.tensor([0, 1]))
    # head 0: every row has both others > 0 -> support 2, no zeros
    # head 1: rows (s0,a0)=[1,0] (s0,a1)=[1,0] (s1,a0)=[0,1] (s1,a1)=[.1,.9] -> support 1,1,1,2
    assert s["support"].tolist() == pytest.approx([2.0, 1.25])
    assert s["zero_fraction"].tolist() == pytest.approx([0.0, (0.5 + 0.5 + 0.5 + 0.0) / 4])
    h = lambda *p: -sum(x * math.log(x) for x in p if x > 0)  # noqa: E731
    e0 = (h(0.5, 0.5) + h(0.25, 0.75) + h(0.2, 0.8) + h(0.5, 0.5)) / 4
    e1 = (0 + 0 + 0 + h(0.1, 0.9)) / 4
    assert s["entropy"].tolist() == pytest.approx([e0, e1], rel=1e-6)
    assert s["max_weight"].tolist() == pytest.approx(
        [(0.5 + 0.75 + 0.8 + 0.5) / 4, (1 + 1 + 1 + 0.9) / 4]
    )


def test_attention_mass_on_hand_computed():
    w = torch.tensor(
        [[[[0.0, 0.6, 0.4], [0.0, 0.1, 0.9]], [[0.3, 0.0, 0.7], [0.5, 0.0, 0.5]]]]
    )  # [1, 2, 2, 3]
    rel = torch.tensor([[[False, True, False], [False, False, True]]])  # agent 0 -> 1, agent 1 -> 2
    assert attention_mass_on(w, rel).tolist() == pytest.approx([(0.6 + 0.7) / 2, (0.1 + 0.5) / 2])
    with pytest.raises(ValueError, match="shape"):
        attention_mass_on(w, rel[..., :2])
    with pytest.raises(ValueError, match="no row has a relevant agent"):
        attention_mass_on(w, torch.zeros_like(rel))


def test_ground_truth_matches_the_scenarios():
    from envs import make_env

    for name in ("rover_tower", "grouped_treasure_collection"):
        env = make_env(name)
        obs, _ = env.reset(seed=11)
        groups = env.scenario.groups
        by_group = {g: np.stack([obs[a] for a in names])[None] for g, names in groups.items()}
        state = env.scenario.new_state(1)
        env.scenario.set_world_state(state, 0, env.world_state())
        assert (attention_ground_truth(name, by_group) == env.scenario.relevance(state)).all()
    assert (
        attention_ground_truth("treasure_collection", {"collector": np.zeros((1, 6, 86))}) is None
    )
    with pytest.raises(ValueError, match="valid names"):
        attention_ground_truth("nope", {})


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory):
    """The paper's comparison at smoke size, as a sweep runs it: softmax and γ = 0.1, two
    seeds, in <sweep>/rover_tower/<arm>/seed<k>."""
    out = tmp_path_factory.mktemp("repro")
    proc = run_train(
        [
            "-m",
            "env=rover_tower",
            "arm=softmax,sparsemax-g0.1",
            "seed=0,1",
            "experiment=smoke",
            "progress=false",
            "resume=auto",
            f"hydra.sweep.dir={out}",
        ],
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return out


def test_reproduce_analysis_writes_every_figure_and_the_table(smoke_runs, tmp_path):
    table, figures = analyse([str(smoke_runs)], str(tmp_path))
    names = sorted(os.path.basename(f) for f in figures)
    assert names == sorted(
        [
            "fig2_attention_distribution_rover_tower.png",
            "fig3_return_rover_tower.png",
            "fig4_heatmaps_rover_tower.png",
            "attention_on_ground_truth_rover_tower.png",
            "zero_share_over_training_rover_tower.png",
        ]
    )
    for f in figures:
        with open(f, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    rows = json.load(open(tmp_path / "results.json"))
    by_norm = {r["normalizer"]: r for r in rows}
    assert set(by_norm) == {"softmax (MAAC)", "γ-sparsemax γ=0.1"}
    assert all(r["seeds"] == 2 for r in rows)
    assert by_norm["softmax (MAAC)"]["zero_fraction"] == 0.0
    for r in rows:
        assert 0.0 <= r["mass_on_ground_truth"] <= 1.0
        assert math.isfinite(r["final_return_mean"])
    assert "γ-sparsemax γ=0.1" in table and (tmp_path / "results.md").read_text() == table


def test_snapshot_statistics_agree_with_the_logged_ones(smoke_runs):
    run_dir = os.path.join(smoke_runs, "rover_tower", "sparsemax-g0.1", "seed0")
    snaps = load_attention_snapshots(run_dir)
    assert [s["episodes"] for s in snaps] == sorted(s["episodes"] for s in snaps)
    import csv

    with open(os.path.join(run_dir, "metrics.csv")) as f:
        last = [r for r in csv.DictReader(f) if r.get("attn_zero_fraction/rover")][-1]
    assert int(last["episodes"]) == snaps[-1]["episodes"]
    # Recomputed from the saved weights by hand, not through the function the trainer logs
    # with: rover i attends columns 0..7 except its own (column i); tower t except 4 + t.
    for group, offset in (("rover", 0), ("tower", 4)):
        w = snaps[-1]["attention"][group].double()  # [S, 4, heads, 8]
        others = torch.ones(4, 8, dtype=torch.bool)
        others[torch.arange(4), offset + torch.arange(4)] = False
        entries = w.permute(0, 2, 1, 3)[:, :, others]  # [S, heads, 4 * 7] attendable weights
        zero_fraction = float((entries == 0).double().mean())
        support = float((entries > 0).double().sum(-1).mean() / 4)
        assert float(last[f"attn_zero_fraction/{group}"]) == pytest.approx(zero_fraction, abs=1e-5)
        assert float(last[f"attn_support/{group}"]) == pytest.approx(support, abs=1e-4)
        # the saved rows are distributions over the attendable agents, exactly 0 on oneself
        assert torch.allclose(entries.sum(-1), torch.full_like(entries.sum(-1), 4.0), atol=1e-5)
        for i in range(4):
            assert bool((w[:, i, :, offset + i] == 0).all())


def test_analyse_refuses_an_empty_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="no train.py runs"):
        analyse([str(tmp_path)], str(tmp_path / "out"))


def test_analysis_of_a_foreign_env_run_says_n_a_for_the_ground_truth(tmp_path):
    # an MPE2 preset (a PettingZoo factory): no ground truth, labelled by its factory module
    run = tmp_path / "runs" / "spread"
    proc = run_train(
        ["env=simple_spread", "experiment=smoke", "progress=false", f"hydra.run.dir={run}"]
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    table, figures = analyse([str(tmp_path / "runs")], str(tmp_path / "out"))
    rows = json.load(open(tmp_path / "out" / "results.json"))
    assert [r["env"] for r in rows] == ["simple_spread_v3"]
    assert math.isnan(rows[0]["mass_on_ground_truth"]) and "| n/a |" in table
    assert math.isfinite(rows[0]["final_return_mean"])
    assert not any("attention_on_ground_truth" in f for f in figures)


EVIDENCE = os.path.join(ROOT, "tests", "data", "evidence")


def test_analysis_rebuilds_from_committed_evidence_alone(tmp_path):
    # tests/data/evidence is what `python -m benchmarks.export` commits of a run (the last
    # attention snapshot only, every snapshot's statistics in attention_stats.json)
    table, figures = analyse([EVIDENCE], str(tmp_path))
    per_env = [
        "fig2_attention_distribution",
        "fig3_return",
        "fig4_heatmaps",
        "attention_on_ground_truth",
        "zero_share_over_training",
    ]
    assert sorted(os.path.basename(f) for f in figures) == sorted(
        [f"{name}_{env}.png" for name in per_env for env in ("rover_tower", "rover_tower_n_pairs2")]
        + ["gamma_over_training_rover_tower_n_pairs2.png", "gap_vs_agents_rover_tower.png"]
    )
    rows = {
        r["normalizer"]: r
        for r in json.load(open(tmp_path / "results.json"))
        if r["env"] == "rover_tower"
    }
    assert set(rows) == {"softmax (MAAC)", "γ-sparsemax γ=0.1"}
    # the table's attention columns are the last snapshots' statistics, recomputed here from
    # the committed snapshot files by hand
    from envs.ground_truth import attention_ground_truth

    for arm, label in (("softmax", "softmax (MAAC)"), ("sparsemax-g0.1", "γ-sparsemax γ=0.1")):
        zeros, masses = [], []
        for seed in ("seed0", "seed1"):
            (path,) = glob.glob(os.path.join(EVIDENCE, "rover_tower", arm, seed, "attention", "*"))
            raw = torch.load(path, weights_only=True)
            w = torch.cat([raw["rover"], raw["tower"]], 1).double()  # [S, 8, H, 8]
            obs = {g: raw["_observation"][g].double().numpy() for g in ("rover", "tower")}
            rel = torch.from_numpy(attention_ground_truth("rover_tower", obs))  # [S, 8, 8]
            others = ~torch.eye(8, dtype=torch.bool)
            per_group = []
            for rows_ in (slice(0, 4), slice(4, 8)):
                entries = w[:, rows_].permute(0, 2, 1, 3)[..., others[rows_]]
                per_group.append(float((entries == 0).double().mean()))
            zeros.append(sum(per_group) / 2)
            mass = (w * rel[:, :, None, :]).sum(-1)  # [S, 8, H]
            masses.append(float((mass[:, :4].mean() + mass[:, 4:].mean()) / 2))
        assert rows[label]["zero_fraction"] == pytest.approx(sum(zeros) / 2, abs=1e-6)
        assert rows[label]["mass_on_ground_truth"] == pytest.approx(sum(masses) / 2, abs=1e-5)
        # the per-seed values the claims are tested on are the same statistics
        assert sorted(rows[label]["zero_fractions"]) == pytest.approx(sorted(zeros), abs=1e-6)
    assert rows["softmax (MAAC)"]["zero_fraction"] == 0.0
    # each Rover-Tower arm beside MAAC's reported 125, from the same final returns
    reference = {r["arm"]: r for r in json.load(open(tmp_path / "maac_reference.json"))}
    assert set(reference) == set(rows)
    for label, r in reference.items():
        assert r["greedy_share"] == pytest.approx(rows[label]["final_return_mean"] / 125.0)
    # every claim row comes from the finished runs' per-seed values
    claims = json.load(open(tmp_path / "claims.json"))
    assert claims and all(c["arm_values"] and c["reference_values"] for c in claims)


def _csv_columns(path):
    import csv

    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_learned_gamma_table_and_gap_vs_agents_from_committed_evidence(tmp_path):
    # the fixture's rover_tower_n_pairs2 runs (4 agents: softmax and γ learned per head) beside
    # the 8-agent ones; every number recomputed here from the committed metrics.csv files
    analyse([EVIDENCE], str(tmp_path))
    (learned,) = json.load(open(tmp_path / "learned_gamma.json"))
    log = _csv_columns(
        os.path.join(EVIDENCE, "rover_tower_n_pairs2", "sparsemax-learned", "seed0", "metrics.csv")
    )
    final = [float(log[-1][f"attn_gamma/head{h}"]) for h in range(4)]
    assert learned["normalizer"] == "γ-sparsemax γ learned (from 1)"
    assert learned["gamma_per_head"] == pytest.approx(final)
    assert learned["geometric_mean"] == pytest.approx(math.prod(final) ** 0.25)
    assert len(set(final)) == 4  # the heads learned apart from their common start, γ = 1
    halfway = [r for r in log if float(r["episodes"]) <= float(log[-1]["episodes"]) / 2][-1]
    assert learned["gamma_per_head_halfway"] == pytest.approx(
        [float(halfway[f"attn_gamma/head{h}"]) for h in range(4)]
    )

    gap = json.load(open(tmp_path / "gap_vs_agents.json"))
    assert [(r["n_agents"], r["normalizer"]) for r in gap] == [
        (4, "softmax (MAAC)"),
        (4, "γ-sparsemax γ learned (from 1)"),
        (8, "softmax (MAAC)"),
        (8, "γ-sparsemax γ=0.1"),
    ]
    budget = 16  # every fixture run's planned episodes

    def greedy(env, arm, seed):
        rows = _csv_columns(os.path.join(EVIDENCE, env, arm, f"seed{seed}", "metrics.csv"))
        vals = [
            float(r["eval_greedy_return"])
            for r in rows
            if r["eval_greedy_return"] and float(r["episodes"]) <= budget
        ]
        return sum(vals[-3:]) / len(vals[-3:])

    soft4 = greedy("rover_tower_n_pairs2", "softmax", 0)
    learned4 = greedy("rover_tower_n_pairs2", "sparsemax-learned", 0)
    soft8 = [greedy("rover_tower", "softmax", s) for s in (0, 1)]
    sparse8 = [greedy("rover_tower", "sparsemax-g0.1", s) for s in (0, 1)]
    assert gap[0]["return_mean"] == pytest.approx(soft4)
    assert gap[1]["gap_vs_softmax"] == pytest.approx(learned4 - soft4)
    assert math.isnan(gap[1]["welch_p_vs_softmax"])  # one seed each: no test
    assert gap[3]["gap_vs_softmax"] == pytest.approx(sum(sparse8) / 2 - sum(soft8) / 2)
    assert 0.0 < gap[3]["welch_p_vs_softmax"] <= 1.0
    # one partner per agent among the N - 1 others
    assert [r["uniform_mass"] for r in gap] == pytest.approx([1 / 3, 1 / 3, 1 / 7, 1 / 7])
    assert (tmp_path / "gap_vs_agents.md").read_text().count("\n") == 2 + len(gap)

    # the learned γ beside softmax, from the same committed files (one seed each: no test)
    adaptive = json.load(open(tmp_path / "adaptive_vs_fixed_gamma.json"))
    (vs_soft,) = [
        r
        for r in adaptive
        if r["env"] == "rover_tower_n_pairs2" and r["statistic"] == "final_returns"
    ]
    assert vs_soft["reference"] == "softmax (MAAC)"
    assert vs_soft["difference"] == pytest.approx(learned4 - soft4)
    assert math.isnan(vs_soft["welch_p"])


def _sparsemax(**attn):
    """A run config's attn node: γ-sparsemax, γ = 1 unless given."""
    return {"attn": {"normalizer": "sparsemax", "gamma": 1.0, "gamma_schedule": "constant", **attn}}


SOFT = run_arm({"attn": {"normalizer": "softmax", "gamma": 1.0}})
G1, G01, G001 = (run_arm(_sparsemax(gamma=g)) for g in (1.0, 0.1, 0.01))
LEARNED = run_arm(_sparsemax(learn_gamma=True))
ANNEALED = run_arm(_sparsemax(gamma_schedule="exponential", gamma_final=0.01))


def test_arm_labels_keep_scheduled_and_learned_gamma_apart():
    arms = [LEARNED, ANNEALED, G01, SOFT, G1]
    assert [a.label for a in arms] == [
        "γ-sparsemax γ learned (from 1)",
        "γ-sparsemax γ 1→0.01 (exponential)",
        "γ-sparsemax γ=0.1",
        "softmax (MAAC)",
        "γ-sparsemax γ=1",
    ]
    assert run_label(_sparsemax(learn_gamma=True)) == LEARNED.label
    # γ and how it is set come from the config, not from the label
    assert (G01.gamma_control, G01.gamma) == ("fixed", 0.1)
    assert (LEARNED.gamma_control, LEARNED.gamma, SOFT.gamma_control) == ("learned", None, "none")
    partial = run_arm(_sparsemax(), partial_episodes=12)
    assert partial.label == "γ-sparsemax γ=1 [partial: 12 episodes]"
    ordered = sorted([*arms, partial], key=lambda a: a.order)
    assert [a.label for a in ordered] == [
        "softmax (MAAC)",
        "γ-sparsemax γ=1",
        "γ-sparsemax γ=1 [partial: 12 episodes]",
        "γ-sparsemax γ=0.1",
        "γ-sparsemax γ 1→0.01 (exponential)",
        "γ-sparsemax γ learned (from 1)",
    ]


def test_a_runs_arm_and_env_come_from_its_own_config(smoke_runs, tmp_path):
    """A directory named after another arm and task changes nothing: the run's config names
    its arm and its task; committed evidence from before runs carried their task (issue #26)
    is named by its evidence.json, the one fallback."""
    import shutil

    from omegaconf import OmegaConf

    misnamed = tmp_path / "runs" / "treasure_collection" / "softmax" / "seed0"
    shutil.copytree(os.path.join(smoke_runs, "rover_tower", "sparsemax-g0.1", "seed0"), misnamed)
    config = OmegaConf.load(misnamed / "config.yaml")
    config.task = "rover_tower_short"
    OmegaConf.save(config, misnamed / "config.yaml")
    data = collect(find_runs(str(tmp_path / "runs")), fresh_dirs=())
    ((env, by_label),) = data.items()
    ((label, (run,)),) = by_label.items()
    assert (env, label) == ("rover_tower_short", "γ-sparsemax γ=0.1")
    assert (run["arm"].gamma_control, run["arm"].gamma) == ("fixed", 0.1)
    old = collect(find_runs(os.path.join(EVIDENCE, "rover_tower_n_pairs2")), fresh_dirs=())
    assert set(old) == {"rover_tower_n_pairs2"}
    assert "task" not in read_config_of(os.path.join(EVIDENCE, "rover_tower_n_pairs2"))


def read_config_of(root):
    """The config of the first run under ``root``."""
    from benchmarks.run_analysis.runs import read_config

    return read_config(find_runs(root)[0])


def _row(env, arm, finals, zeros=(), masses=(), to80=(), aucs=()):
    return {
        "env": env,
        "normalizer": arm.label,
        "arm": dataclasses.asdict(arm),
        "final_returns": list(finals),
        "zero_fractions": list(zeros),
        "masses_on_ground_truth": list(masses),
        "episodes_to_80pct_censored": list(to80),
        "aucs": list(aucs),
    }


def test_paper_claims_read_each_test_in_the_claims_direction():
    from torchrl_sparse_attn.analysis.stats import seeds_for_power, welch_ci, welch_t_test

    g1, g01 = G1.label, G01.label
    rows = [
        _row("rover_tower", SOFT, [10, 11, 12], [0, 0, 0], [0.14, 0.15, 0.16], [900, 1000, 1100]),
        # far above softmax on returns, slower to converge
        _row(
            "rover_tower", G1, [30, 31, 32], [0.1, 0.12, 0.11], [0.2, 0.3, 0.4], [2000, 2100, 2200]
        ),
        # within noise of softmax on returns
        _row(
            "rover_tower", G01, [9, 12, 15], [0.4, 0.42, 0.41], [0.5, 0.6, 0.4], [800, 1000, 1200]
        ),
        _row("rover_tower", dataclasses.replace(G001, partial_episodes=10), [0, 0], [0.9, 0.9]),
        _row("grouped_treasure_collection", SOFT, [5, 6], [], [], [300, 400]),
        _row("grouped_treasure_collection", G01, [5.5, 6.5], [], [], [200]),
    ]
    claims, text = paper_claims(rows)
    got = {(c["claim"], c["env"], c["arm"]): c for c in claims}
    # partial runs never enter a verdict
    assert not any("partial" in c["arm"] or "partial" in c["reference"] for c in claims)
    ret = got["return", "rover_tower", g1]
    assert ret["verdict"] == "holds" and ret["difference"] == pytest.approx(20.0)
    assert ret["welch_p"] == pytest.approx(welch_t_test([30, 31, 32], [10, 11, 12])[1])
    assert ret["difference_ci"] == pytest.approx(welch_ci([30, 31, 32], [10, 11, 12]))
    undecided = got["return", "rover_tower", g01]
    assert undecided["verdict"] == "not decided"
    assert undecided["seeds_to_decide"] == seeds_for_power(3.0, 1.0, sd_other=1.0)
    assert got["convergence", "rover_tower", g1]["verdict"] == "contradicted"  # slower
    # sparsity: each fixed γ against the next larger one
    sparsity = got["sparsity", "rover_tower", g01]
    assert sparsity["reference"] == g1 and sparsity["verdict"] == "holds"
    assert ("sparsity", "rover_tower", g1) not in got  # γ = 1 has no larger fixed γ
    # equal returns on GCTC, as far as two seeds can tell: the verdict says how large a
    # difference they cannot rule out (the farther end of the 95% interval: 0.5 + t_.975(2) ×
    # sqrt(0.5 / 2 + 0.5 / 2), t_.975(2) = 4.303 from the t table)
    equal = got["equal_return", "grouped_treasure_collection", g01]
    assert equal["verdict"].startswith("not contradicted")
    far = max(abs(x) for x in welch_ci([5.5, 6.5], [5, 6]))
    assert far == pytest.approx(0.5 + 4.303 * math.sqrt(0.5), abs=1e-2)
    assert f"up to {far:.2f}" in equal["verdict"]
    assert got["convergence", "grouped_treasure_collection", g01]["verdict"].startswith("n/a")
    assert ("return", "grouped_treasure_collection", g01) not in got  # an RT claim only
    assert ("attention", "grouped_treasure_collection", g01) not in got  # no statistic there
    assert text.count("\n| ") == len(claims) + 1  # the header and a row per claim


def test_adaptive_gamma_is_compared_with_softmax_and_every_fixed_gamma():
    from torchrl_sparse_attn.analysis.stats import seeds_for_power, welch_t_test

    soft, g1, g01 = SOFT.label, G1.label, G01.label
    learned, annealed = LEARNED.label, ANNEALED.label
    rows = [
        _row("rover_tower", SOFT, [10, 11, 12], [0, 0, 0], [0.14, 0.15, 0.16], aucs=[5, 6, 7]),
        _row("rover_tower", G1, [20, 22, 24], [0.1, 0.12, 0.11], [0.2, 0.3, 0.4], aucs=[9, 9, 9]),
        _row("rover_tower", G01, [90, 95, 100], [0.4, 0.42, 0.41], [0.4, 0.5, 0.6]),
        _row("rover_tower", LEARNED, [88, 96, 98], [0.5, 0.52, 0.51], [0.45, 0.5, 0.55]),
        _row("rover_tower", dataclasses.replace(ANNEALED, partial_episodes=10), [0, 0], [0.9, 0.9]),
        _row("rover_tower", ANNEALED, [80], [0.6], [0.5]),
    ]
    found, text = adaptive_vs_fixed_gamma(rows)
    got = {(r["arm"], r["reference"], r["statistic"]): r for r in found}
    # every reference, in the tables' order; partial runs never enter
    assert [k[1] for k in got if k[0] == learned and k[2] == "final_returns"] == [soft, g1, g01]
    assert not any("partial" in r["arm"] for r in found)
    vs_fixed = got[learned, g01, "final_returns"]
    assert vs_fixed["difference"] == pytest.approx(94 - 95)
    assert vs_fixed["welch_p"] == pytest.approx(welch_t_test([88, 96, 98], [90, 95, 100])[1])
    assert vs_fixed["seeds_to_decide"] == seeds_for_power(
        statistics.stdev([88, 96, 98]), 1.0, sd_other=5.0
    )
    vs_soft = got[learned, soft, "final_returns"]
    assert vs_soft["welch_p"] < 0.05 and math.isnan(vs_soft["seeds_to_decide"])
    # a statistic the arm or its reference lacks is left out (here: the learned arm's AUC)
    assert (learned, g1, "aucs") not in got
    # one finished seed: compared, but not tested
    one_seed = got[annealed, g01, "final_returns"]
    assert math.isnan(one_seed["welch_p"]) and one_seed["difference"] == pytest.approx(-15)
    assert "| n/a |" in text
    assert text.count("\n| ") == len(found) + 1


def test_fidelity_compares_each_window_and_the_mean_over_them():
    from benchmarks.run_analysis.tables import FIDELITY_WINDOW, ORIGINAL_MAAC_RT_WINDOWS, fidelity

    def run(offsets, windows=10):
        curve = [(FIDELITY_WINDOW * (k + 1), o + d) for k, (o, d) in enumerate(offsets)]
        # a row past the windows
        return {"train_curve": curve[:windows] + [(5000, 99.0)], "arm": SOFT}

    orig = ORIGINAL_MAAC_RT_WINDOWS
    # three seeds: the original inside their range exactly in the even windows; seed means
    # over the windows are the original's mean + 0, + 2 and + 3
    seeds = [
        run([(o, -1.0 if k % 2 == 0 else 1.0) for k, o in enumerate(orig)]),
        run([(o, 2.0) for o in orig]),
        run([(o, 3.0) for o in orig]),
    ]
    data = {"rover_tower": {"softmax (MAAC)": seeds[:2], "softmax (MAAC) [partial]": seeds[2:]}}
    rows, text = fidelity(data)
    assert [r["inside"] for r in rows] == [k % 2 == 0 for k in range(10)]
    assert rows[0]["ours"] == pytest.approx([orig[0] - 1, orig[0] + 2, orig[0] + 3])
    assert rows[0]["episodes"] == "1-120" and rows[9]["episodes"] == "1081-1200"
    # 5 of 10 inside; chance 1/2 per window with 3 seeds: P(X <= 5) = 638 / 1024
    assert "in 5 of 10 windows" in text and "probability 0.50 per window" in text
    assert "5 or fewer of 10 with probability 0.62" in text
    # prediction interval: mean 5/3 above, sd 1.528, t_.975(2) = 4.303 (the t table):
    # half-width 4.303 x 1.528 x sqrt(4/3) = 7.59 around the original's mean + 1.67
    o = statistics.fmean(orig)
    lo, hi = o + 5 / 3 - 4.303 * statistics.stdev([0, 2, 3]) * math.sqrt(4 / 3), o + 9.26
    assert f"[{lo:.1f}, {hi:.1f}]" in text and "lies inside it" in text
    # far off: the original outside the interval
    far = [run([(x, 30.0 + d) for x in orig]) for d in (0.0, 1.0, 2.0)]
    assert "lies outside it" in fidelity({"rover_tower": {"softmax (MAAC)": far}})[1]
    # a seed cut short: only the windows every seed reached count
    short = fidelity(
        {"rover_tower": {"softmax (MAAC)": [*seeds[:2], run([(x, 3.0) for x in orig], 4)]}}
    )[1]
    assert "of 4 windows" in short
    # one seed: the table still shows it, but there is no range to compare with
    rows1, text1 = fidelity({"rover_tower": {"softmax (MAAC)": seeds[:1]}})
    assert len(rows1) == 10 and "1 seed(s) of ours" in text1


def test_logit_statistics_and_zero_share_hand_computed():
    from benchmarks.logit_scale import departure_from_uniform, logit_statistics, zero_share

    # 1 sample, 2 heads, 2 queries, 3 keys; query i may not attend key i
    z = torch.tensor([[[[0.0, 1.0, 3.0], [2.0, 0.0, 4.0]], [[0.0, 0.5, 0.5], [1.0, 0.0, 1.0]]]])
    allowed = ~torch.eye(3, dtype=torch.bool)[:2][None, None]
    stats = logit_statistics(z, allowed)
    # head 0: keys (1, 3) and (2, 4): std 1 each, top gaps 2 and 2; head 1: (0.5, 0.5), (1, 1)
    assert stats["std"].tolist() == pytest.approx([1.0, 0.0])
    assert stats["top_gap"].tolist() == pytest.approx([2.0, 0.0])
    w = torch.tensor([[[[0.0, 0.0, 1.0], [0.3, 0.0, 0.7]], [[0.0, 0.5, 0.5], [0.0, 0.0, 1.0]]]])
    assert zero_share(w, allowed).tolist() == pytest.approx([1 / 4, 1 / 4])
    # departure from uniform: K x std over the K = 2 allowed keys; one-hot gives sqrt(K - 1)
    # head 0: (0, 1) -> 1 and (0.3, 0.7) -> 2 x 0.2; head 1: (0.5, 0.5) -> 0, (0, 1) -> 1
    assert departure_from_uniform(w, allowed).tolist() == pytest.approx([0.7, 0.5])
    uniform = torch.full((1, 1, 4, 4), 0.25)
    assert departure_from_uniform(uniform, torch.ones(4, 4, dtype=torch.bool)).item() == 0


def test_logit_scale_reads_the_critic_the_run_trained(smoke_runs, tmp_path):
    from omegaconf import OmegaConf

    from benchmarks.logit_scale import main

    assert main([str(smoke_runs), "--out", str(tmp_path), "--episodes", "2"]) == 0
    results = json.loads((tmp_path / "logit_scale.json").read_text())
    assert len(results) == 4  # two normalizers x two seeds
    for r in results:
        sparse = r["normalizer"] == "sparsemax"
        assert r["gamma"] == ([0.1] * 4 if sparse else None)
        # grouped by the arm the run's config states, not by its directory's name
        assert r["arm"] == "rover_tower / " + ("γ-sparsemax γ=0.1" if sparse else "softmax (MAAC)")
        length = OmegaConf.load(os.path.join(r["run"], "config.yaml")).env.episode_length
        assert r["samples"] == 2 * length  # two greedy episodes, every step
        assert all(s > 0 for s in r["logit_std"]) and all(g >= 0 for g in r["top_gap"])
        for d, zeros, flat in zip(r["departure_from_uniform"], r["zero_share"], r["flat_heads"]):
            assert flat == (d < 0.01) and d >= 0
            assert not (zeros > 0 and flat)  # a head with exact zeros is not uniform
        # the run's own γ applied to its own logits gives its own attention back
        if sparse:
            assert r["zero_share_at"]["0.1"] == pytest.approx(r["zero_share"])
        else:
            assert r["zero_share"] == [0.0] * 4
    text = (tmp_path / "logit_scale.md").read_text()
    assert text.count("\n| ") == 1 + 2 and "Machine: " in text
    assert "| rover_tower / γ-sparsemax γ=0.1 | 2 |" in text


FRESH = os.path.join(ROOT, "tests", "data", "fresh_eval")


def _fresh_records():
    """The committed fixture's fresh-state figures by run directory, read by hand."""
    out = {}
    for name in ("rover_tower.json", "rover_tower_n_pairs2.json"):
        for r in json.load(open(os.path.join(FRESH, name)))["runs"]:
            out[os.path.join(ROOT, r["run"])] = r
    return out


def test_the_headline_return_is_the_fresh_state_evaluation(tmp_path):
    # tests/data/fresh_eval: `python -m benchmarks.fresh_eval tests/data/evidence --episodes 24
    # --out tests/data/fresh_eval`; every table's headline return is those figures, the
    # in-training figure (the last 3 evaluations, from metrics.csv) beside it
    from torchrl_sparse_attn.analysis.stats import bootstrap_ci, welch_ci, welch_t_test

    analyse([EVIDENCE], str(tmp_path), fresh_dirs=(FRESH,))
    fresh = _fresh_records()
    rows = {
        r["normalizer"]: r
        for r in json.load(open(tmp_path / "results.json"))
        if r["env"] == "rover_tower"
    }
    per_arm = {}
    for arm, label in (("softmax", "softmax (MAAC)"), ("sparsemax-g0.1", "γ-sparsemax γ=0.1")):
        runs = [os.path.join(EVIDENCE, "rover_tower", arm, f"seed{s}") for s in (0, 1)]
        greedy = [fresh[r]["greedy"]["mean"] for r in runs]
        logged = []
        for r in runs:
            evals = [
                float(x["eval_greedy_return"])
                for x in _csv_columns(os.path.join(r, "metrics.csv"))
                if x["eval_greedy_return"]
            ]
            logged.append(sum(evals[-3:]) / len(evals[-3:]))
        row = rows[label]
        assert row["return_source"] == "fresh-state"
        assert row["final_returns"] == pytest.approx(greedy)
        assert row["final_return_mean"] == pytest.approx(statistics.fmean(greedy))
        assert row["final_return_ci95"] == pytest.approx(list(bootstrap_ci(greedy)))
        assert row["in_training_returns"] == pytest.approx(logged)
        assert row["fresh_sampled_returns"] == pytest.approx(
            [fresh[r]["sampled"]["mean"] for r in runs]
        )
        assert row["fresh_episodes"] == [24, 24]
        per_arm[label] = greedy, logged
    (soft, soft_logged), (sparse, sparse_logged) = per_arm.values()
    sparse_row = rows["γ-sparsemax γ=0.1"]
    assert sparse_row["welch_p_vs_softmax"] == pytest.approx(welch_t_test(sparse, soft)[1])
    assert math.isnan(sparse_row["in_training_welch_p_vs_softmax"]) or sparse_row[
        "in_training_welch_p_vs_softmax"
    ] == pytest.approx(welch_t_test(sparse_logged, soft_logged)[1])
    # the claims test the fresh-state figures, the in-training comparison beside them
    claims = json.load(open(tmp_path / "claims.json"))
    (ret,) = [c for c in claims if c["claim"] == "return"]
    assert ret["source"] == "fresh-state"
    assert ret["arm_values"] == pytest.approx(sparse)
    assert ret["reference_values"] == pytest.approx(soft)
    assert ret["difference_ci"] == pytest.approx(welch_ci(sparse, soft))
    assert ret["in_training"]["difference"] == pytest.approx(
        statistics.fmean(sparse_logged) - statistics.fmean(soft_logged)
    )
    assert "| fresh-state |" in (tmp_path / "claims.md").read_text()
    # the reported-MAAC table, and the adaptive-γ comparison of the 4-agent runs
    reference = {r["arm"]: r for r in json.load(open(tmp_path / "maac_reference.json"))}
    assert reference["softmax (MAAC)"]["greedy_share"] == pytest.approx(
        statistics.fmean(soft) / 125.0
    )
    assert reference["softmax (MAAC)"]["greedy_source"] == "fresh-state"
    adaptive = json.load(open(tmp_path / "adaptive_vs_fixed_gamma.json"))
    by_stat = {r["statistic"]: r for r in adaptive if r["env"] == "rover_tower_n_pairs2"}
    learned = os.path.join(EVIDENCE, "rover_tower_n_pairs2", "sparsemax-learned", "seed0")
    assert by_stat["final_returns"]["source"] == "fresh-state"
    assert by_stat["final_returns"]["arm_values"] == [fresh[learned]["greedy"]["mean"]]
    assert "in_training_returns" in by_stat
    text = (tmp_path / "results.md").read_text()
    assert "fresh-state (24 episodes a seed)" in text
    # episodes to 80%: each seed's first evaluation + 0.8 (best arm's in-training final - it)
    best = max(statistics.fmean(v[1]) for v in per_arm.values())
    assert sparse_row["episodes_to_80pct_best"] == pytest.approx(best)
    for seed, target in zip((0, 1), sparse_row["episodes_to_80pct_targets"]):
        log = _csv_columns(
            os.path.join(EVIDENCE, "rover_tower", "sparsemax-g0.1", f"seed{seed}", "metrics.csv")
        )
        first = [float(x["eval_greedy_return"]) for x in log if x["eval_greedy_return"]][0]
        assert target == pytest.approx(first + 0.8 * (best - first))
    assert f"{best:.2f}" in text


def test_without_every_runs_fresh_figures_the_headline_stays_in_training(tmp_path, capsys):
    # no fresh-state figures at all: the in-training figure is the headline, and the analysis
    # names every finished run that lacks them
    analyse([EVIDENCE], str(tmp_path / "none"), fresh_dirs=())
    rows = json.load(open(tmp_path / "none" / "results.json"))
    assert {r["return_source"] for r in rows} == {"in-training"}
    assert all(r["final_returns"] == r["in_training_returns"] for r in rows)
    assert "warning: 6 finished run(s) without fresh-state figures" in capsys.readouterr().err
    # figures for some runs only: that environment keeps the in-training headline and says why
    partial = tmp_path / "fresh"
    partial.mkdir()
    data = json.load(open(os.path.join(FRESH, "rover_tower.json")))
    data["runs"] = [r for r in data["runs"] if not r["run"].endswith("softmax/seed1")]
    (partial / "rover_tower.json").write_text(json.dumps(data))
    analyse([EVIDENCE], str(tmp_path / "some"), fresh_dirs=(str(partial),))
    rows = json.load(open(tmp_path / "some" / "results.json"))
    assert {r["return_source"] for r in rows if r["env"] == "rover_tower"} == {"in-training"}
    assert "softmax/seed1" in capsys.readouterr().err
    assert "without fresh-state figures" in (tmp_path / "some" / "results.md").read_text()
    # figures of another model than the run's own are refused, naming the run
    stale = tmp_path / "stale"
    stale.mkdir()
    data = json.load(open(os.path.join(FRESH, "rover_tower.json")))
    data["runs"][0]["model_sha256"] = "0" * 64
    (stale / "rover_tower.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"fresh-state figures of tests/data/evidence/.* another"):
        analyse([EVIDENCE], str(tmp_path / "x"), fresh_dirs=(str(stale),))

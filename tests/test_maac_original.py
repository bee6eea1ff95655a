"""benchmarks.maac_original: the original MAAC code's update timed beside ours, from a checkout.

The original code is not here (nor may it be): a stand-in checkout with the same entry points
records what the benchmark calls, with what, and in which order."""

from __future__ import annotations

import sys
import textwrap

import pytest

from benchmarks import maac_original
from benchmarks.update import CONFIGS, run_one

STAND_IN = """
CALLS = []


class AttentionSAC:
    def __init__(self, agent_init_params, sa_size, **kw):
        CALLS.append(("init", [tuple(s) for s in sa_size], kw))

    def prep_training(self, device="gpu"):
        CALLS.append(("prep_training", device))

    def update_critic(self, sample, soft=True, logger=None, **kwargs):
        obs, acs, rews, next_obs, dones = sample
        logger.add_scalars("agent0/attention", {}, 0)
        CALLS.append(("critic", [tuple(o.shape) for o in obs], [tuple(a.shape) for a in acs],
                      [tuple(r.shape) for r in rews], [float(a.sum(1).min()) for a in acs]))

    def update_policies(self, sample, soft=True, logger=None, **kwargs):
        logger.add_scalar("agent0/policy_entropy", 0.0, 0)
        CALLS.append(("policies",))

    def update_all_targets(self):
        CALLS.append(("targets",))
"""


def _imported():
    return [m for m in sys.modules if m.split(".")[0] in ("algorithms", "utils")]


@pytest.fixture()
def checkout(tmp_path, monkeypatch):
    (tmp_path / "algorithms").mkdir()  # no __init__.py, as in the original: a namespace package
    (tmp_path / "algorithms" / "attention_sac.py").write_text(textwrap.dedent(STAND_IN))
    for name in _imported():
        monkeypatch.delitem(sys.modules, name)
    yield tmp_path
    for name in _imported():
        del sys.modules[name]


def test_one_update_is_mains_three_calls_on_the_configs_agents(checkout):
    upd = maac_original.OriginalUpdate(checkout, CONFIGS["rover_tower"], batch=16)
    # a second one (the next row of the benchmark) finds the original's packages imported
    maac_original.OriginalUpdate(checkout, CONFIGS["ctc"], batch=16)
    sys.modules["algorithms.attention_sac"].CALLS[2:] = []
    calls = sys.modules["algorithms.attention_sac"].CALLS
    (_, sizes, kw), prep = calls[0], calls[1]
    assert sizes == [(13, 5)] * 4 + [(8, 5)] * 4  # 4 rovers then 4 towers, as CONFIGS lists
    assert kw["attend_heads"] == 4 and kw["critic_hidden_dim"] == 128 and kw["tau"] == 0.001
    assert prep == ("prep_training", "cpu")
    calls.clear()
    assert upd() > 0
    assert [c[0] for c in calls] == ["critic", "policies", "targets"]
    _, obs, acs, rews, ones = calls[0]
    assert obs == [(16, 13)] * 4 + [(16, 8)] * 4 and acs == [(16, 5)] * 8
    assert rews == [(16,)] * 8 and ones == [1.0] * 8  # one-hot actions


def test_the_row_takes_the_original_timed_in_turn(checkout):
    row = run_one("rover_tower", "softmax", 1, 16, repeats=2, warmup=1, rate=50.0,
                  original=str(checkout))  # fmt: skip
    calls = sys.modules["algorithms.attention_sac"].CALLS
    assert [c[0] for c in calls].count("critic") == 3  # one warm-up, two timed
    assert row["maac_reference_source"] == "this process" and row["maac_reference_ms"] > 0
    assert row["speedup_vs_maac"] == round(row["maac_reference_ms"] / row["ms_min"], 2)
    # without a checkout: the constant measured on another CPU, and it says which
    plain = run_one("rover_tower", "softmax", 1, 16, repeats=1, warmup=0, rate=50.0)
    assert plain["maac_reference_source"] == "Intel Xeon (AMX, avx512-bf16)"


def test_a_directory_that_is_not_a_checkout_is_refused_naming_it(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"--original .*: expected a checkout"):
        maac_original.load_attention_sac(tmp_path)


def test_a_clashing_package_is_refused(checkout, monkeypatch, tmp_path_factory):
    other = tmp_path_factory.mktemp("other")
    fake = type(sys)("algorithms")
    fake.__path__ = [str(other / "algorithms")]
    monkeypatch.setitem(sys.modules, "algorithms", fake)
    with pytest.raises(ImportError, match="'algorithms' from .* is imported already"):
        maac_original.load_attention_sac(checkout)

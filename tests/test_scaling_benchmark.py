"""benchmarks.scaling: the profile that says where an update's time goes as N grows."""

from __future__ import annotations

import pytest

from benchmarks import scaling as scaling_module


@pytest.fixture()
def scaling():
    return scaling_module


def test_operators_are_told_apart_by_their_shapes(scaling):
    attention, layers, rest = scaling.KINDS
    n = 8
    # the attention: batch × heads matrices of N rows; a per-agent layer: one matrix per agent
    assert scaling.op_kind("aten::bmm", [[1024 * 4, n, 32], [1024 * 4, 32, n]], n) == attention
    assert scaling.op_kind("aten::bmm", [[n // 2, 1024, 128], [n // 2, 128, 128]], n) == layers
    # the blocked attention at 256 agents: one sample (4 heads) a block, still the attention
    assert scaling.op_kind("aten::bmm", [[4, 256, 32], [4, 32, 256]], 256) == attention
    assert scaling.op_kind("aten::bmm", [[64, 256, 256], [64, 256, 32]], 256) == attention
    assert scaling.op_kind("aten::addmm", [[128], [1024, 41], [41, 128], [], []], n) == layers
    assert scaling.op_kind("aten::mul", [[1024, 4, n, n], [1024, 4, n, n]], n) == rest
    assert scaling.op_kind("aten::bmm", [], n) == layers  # no shapes recorded: not attention


def test_a_profiled_update_splits_all_its_time_and_renders(scaling):
    rows = [
        scaling.measure_one(
            n, True, "sparsemax", batch=16, repeats=1, profiled=True, allocator="default"
        )
        for n in (4, 8)
    ]
    for r in rows:
        prof = r["profile"]
        assert set(prof["kinds_ms"]) == set(scaling.KINDS)
        assert all(v > 0 for v in prof["kinds_ms"].values()), prof["kinds_ms"]
        # every operator's self time lands in exactly one kind
        assert sum(prof["kinds_ms"].values()) == pytest.approx(prof["total_ms"], abs=0.5)
        assert max(prof["top_ops_ms"].values()) <= prof["total_ms"]
    text = "\n".join(scaling._profile_lines(rows))
    assert (
        "## Where the time goes" in text
        and "### sparsemax, shared, fused=off, allocator=default, 4 vs 8 agents" in text
    )
    for kind in scaling.KINDS:
        assert kind in text
    # a configuration profiled at one size only has nothing to compare
    assert scaling._profile_lines(rows[:1]) == []


def test_the_goals_compare_each_size_with_its_own_flop_floor(scaling):
    """64 agents: a plain ratio (≤ 11×); 128 and 256: within 1.3× of the FLOP floor's ratio;
    sizes without a goal say nothing; every line names the figures it was decided on."""
    floor = {n: scaling.flop_ratio(n, 1024) for n in (64, 128, 256)}
    base = {"agents": 8, "update_ms": 100.0, "peak_rss_mib": 400.0}
    rows = [
        base,
        {"agents": 32, "update_ms": 400.0, "peak_rss_mib": 800.0},
        {"agents": 64, "update_ms": 1100.0, "peak_rss_mib": 1200.0},  # 11.00×: met
        {"agents": 128, "update_ms": 100.0 * floor[128] * 1.31, "peak_rss_mib": 3000.0},
        {"agents": 256, "update_ms": 100.0 * floor[256] * 1.29, "peak_rss_mib": 9000.0},
    ]
    lines = scaling._goals("sparsemax, shared, fused=cpp", base, rows, 1024)
    assert len(lines) == 3
    assert lines[0].startswith("sparsemax, shared, fused=cpp: the 64-agent update ≤ 11× the ")
    assert "11.00×" in lines[0] and lines[0].endswith(": met")
    assert "1.31× of it" in lines[1] and lines[1].endswith(": missed")
    assert "1.29× of it" in lines[2] and "peak RSS 9,000 MiB" in lines[2]
    assert lines[2].endswith(": met")


def test_a_larger_update_is_timed_in_turn_with_the_8_agent_one_and_its_ratio_uses_it(scaling):
    row = scaling.measure_one(12, True, "softmax", batch=8, repeats=2, allocator="default")
    small = scaling.measure_one(8, True, "softmax", batch=8, repeats=1, allocator="default")
    assert row["base_update_ms"] > 0 and "base_update_ms" not in small
    # the goal's ratio: the big update over the 8-agent update of its own process, not over
    # another process's base row (whose machine state may differ)
    stale_base = {"agents": 8, "update_ms": 1e6, "peak_rss_mib": 1.0}
    big = {**row, "agents": 64, "update_ms": 11 * row["base_update_ms"]}
    (line,) = scaling._goals("softmax, shared, fused=off", stale_base, [big], 1024)
    assert "11.00×" in line and line.endswith(": met")

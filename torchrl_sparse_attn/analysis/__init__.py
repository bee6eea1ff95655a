"""The analysis of finished runs: attention statistics, run directories, statistical tests.

Nothing here trains or is needed to train: the benchmarks and the reproduction's report read
run directories through it. ``metrics`` holds the attention statistics the trainer also logs,
``snapshots`` reads a run directory back (metrics, attention snapshots, trained modules), and
``stats`` the tests and intervals of the report.
"""

from .metrics import attention_mass_on, attention_statistics, other_agents_mask, snapshot_statistics
from .snapshots import (
    ATTENTION_RECORDS,
    WEIGHT_BINS,
    load_attention_records,
    load_attention_snapshots,
    load_metrics,
    load_trained_modules,
    rollout_attention,
    snapshot_record,
)

__all__ = [
    "ATTENTION_RECORDS",
    "WEIGHT_BINS",
    "attention_mass_on",
    "attention_statistics",
    "load_attention_records",
    "load_attention_snapshots",
    "load_metrics",
    "load_trained_modules",
    "other_agents_mask",
    "rollout_attention",
    "snapshot_record",
    "snapshot_statistics",
]

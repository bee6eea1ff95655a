"""Analysis of trained runs: attention statistics over training, and attention of a trained critic.

A run directory written by :class:`~torchrl_sparse_attn.training.trainer.MAACTrainer` holds
``metrics.csv`` (one row per log step), ``attention/episode_*.pt`` (attention weights of the
critic on recent transitions, with those transitions' observations) and ``final_model.pt``
(actor and critic weights, the resolved config). The functions here read them back; nothing here
knows which environment produced them: ground-truth relevance (which agents an agent *should*
attend to) is passed in by the caller, e.g. from ``envs.attention_ground_truth``.

Example:
    >>> import torch
    >>> # 1 sample, 2 agents, 1 head, N = 3
    >>> w = torch.tensor([[[[0.0, 0.75, 0.25]], [[0.5, 0.0, 0.5]]]])
    >>> relevant = torch.tensor([[[False, True, False], [True, False, False]]])
    >>> attention_mass_on(w, relevant).tolist()
    [0.625]
"""

from __future__ import annotations

import csv
import glob
import math
import os
from typing import Any, Mapping

import torch
from tensordict import TensorDictBase

from ..training.checkpoint import safe_load
from .metrics import attention_mass_on, snapshot_statistics

__all__ = [
    "ATTENTION_RECORDS",
    "WEIGHT_BINS",
    "attention_mass_on",
    "load_attention_records",
    "load_attention_snapshots",
    "load_metrics",
    "snapshot_record",
    "snapshot_statistics",
    "load_trained_modules",
    "rollout_attention",
]


def load_metrics(run_dir: str) -> dict[str, list[float]]:
    """``metrics.csv`` of a run as columns of floats (missing entries are NaN)."""
    path = os.path.join(run_dir, "metrics.csv")
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"{run_dir!r} has no metrics.csv: is it a finished or running train.py run?"
        )
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    columns: dict[str, list[float]] = {k: [] for k in (rows[0].keys() if rows else [])}
    for row in rows:
        for k in columns:
            v = row.get(k, "")
            columns[k].append(float(v) if v not in ("", None) else math.nan)
    return columns


def load_attention_snapshots(run_dir: str) -> list[dict[str, Any]]:
    """The attention snapshots of a run, in training order.

    Each entry has ``"episodes"``, ``"updates"``, ``"groups"``, ``"n_agents"``, and per group
    ``attention[g]`` (``[S, n_g, heads, N]`` float32) and, when saved, ``observation[g]``.
    """
    paths = sorted(glob.glob(os.path.join(run_dir, "attention", "episode_*.pt")))
    out = []
    for path in paths:
        raw = safe_load(path, what=f"attention snapshot {path!r}")
        meta = raw["_meta"]
        entry = {
            "path": path,
            "episodes": meta["episodes"],
            "updates": meta["updates"],
            "groups": list(meta["groups"]),
            "n_agents": dict(meta["n_agents"]),
            "attention": {g: raw[g].float() for g in meta["groups"] if g in raw},
            "observation": {g: v.float() for g, v in raw.get("_observation", {}).items()},
        }
        out.append(entry)
    return out


#: bins over (0, 1] of the weight histograms in :func:`snapshot_record` (zeros counted apart)
WEIGHT_BINS = 20
#: the file of a run directory holding every snapshot's :func:`snapshot_record`
ATTENTION_RECORDS = "attention_stats.json"


def snapshot_record(
    snapshot: Mapping[str, Any], relevance: torch.Tensor | None = None
) -> dict[str, Any]:
    """What the analysis keeps of one attention snapshot, as plain JSON-able data.

    ``{"episodes", "updates", "groups": {group: {statistic: [per head]}}, "agent0_weights":
    {"group", "n", "zeros", "bins"}}``: the :func:`snapshot_statistics` (with the mass on the
    relevant agents when ``relevance`` is given) and the histogram of the first group's agent
    0's weights over the other agents (exact zeros apart, :data:`WEIGHT_BINS` bins over (0, 1]),
    from which the distribution of weights over training is drawn.
    """
    stats = snapshot_statistics(snapshot, relevance)
    g0 = snapshot["groups"][0]
    w = snapshot["attention"][g0][:, 0]  # [S, heads, N]; agent 0's own slot is column 0
    others = w[..., 1:].reshape(-1).float()
    counts = torch.histc(others[others > 0], bins=WEIGHT_BINS, min=0.0, max=1.0)
    return {
        "episodes": int(snapshot["episodes"]),
        "updates": int(snapshot["updates"]),
        "groups": {g: {k: [float(x) for x in v] for k, v in st.items()} for g, st in stats.items()},
        "agent0_weights": {
            "group": g0,
            "n": int(others.numel()),
            "zeros": int((others == 0).sum()),
            "bins": [int(c) for c in counts],
        },
    }


def load_attention_records(run_dir: str, relevance_of=None) -> list[dict[str, Any]]:
    """Every snapshot's :func:`snapshot_record`, in training order.

    From the run's ``attention_stats.json`` when it has one (committed evidence keeps only the
    last snapshot), else computed from its ``attention/`` snapshots, with
    ``relevance_of(snapshot)`` (``None`` or a ``[S, N, N]`` relevance) for the ground truth.
    Lists become tensors again.
    """
    path = os.path.join(run_dir, ATTENTION_RECORDS)
    if os.path.exists(path):
        import json

        with open(path) as f:
            records = json.load(f)
    else:
        records = [
            snapshot_record(s, None if relevance_of is None else relevance_of(s))
            for s in load_attention_snapshots(run_dir)
        ]
    for r in records:
        r["groups"] = {
            g: {k: torch.tensor(v) for k, v in st.items()} for g, st in r["groups"].items()
        }
    return records


def load_trained_modules(run_dir: str, env):
    """Rebuild the actor and critic of a finished run for ``env`` and load their trained weights.

    Args:
        run_dir (str): a run directory of ``train.py`` holding ``final_model.pt``.
        env: a TorchRL env with the run's groups and sizes (e.g. the run's environment rebuilt
            with ``envs.torchrl.make_torchrl_env``).

    Returns:
        ``(actor, critic, config)``: modules in eval mode, the critic returning attention, and
        the run's resolved config as a dict. A learned γ comes with the critic's weights; a
        scheduled one is set to its value at the episodes the run trained (saved with the
        model; a model saved before they were is taken to have trained its planned
        ``experiment.episodes``), not to the schedule's start.
    """
    from ..training.build import build_modules, gamma_schedule_from_config

    path = os.path.join(run_dir, "final_model.pt")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no final_model.pt in {run_dir!r}: has the run finished?")
    saved = safe_load(path, what=f"model {path!r}")
    cfg = saved["config"]
    actor, critic, _ = build_modules(cfg, env, device="cpu")
    actor.load_state_dict(saved["actor"])
    critic.load_state_dict(saved["critic"])
    schedule = gamma_schedule_from_config(cfg)
    if schedule is not None:
        critic.set_gamma(schedule(int(saved.get("episodes", cfg["experiment"]["episodes"]))))
    return actor.eval(), critic.eval(), cfg


@torch.no_grad()
def rollout_attention(
    actor, critic, env, steps: int, *, deterministic: bool = True
) -> TensorDictBase:
    """Run ``actor`` in ``env`` and evaluate the critic's attention at every step.

    Args:
        actor: the trained policy.
        critic: the trained :class:`~torchrl_sparse_attn.SparseAttentionCritic`
            (``return_attention=True``).
        env: a batched TorchRL env.
        steps (int): rollout length.

    Keyword Args:
        deterministic (bool): greedy actions (else sampled). Defaults to ``True``.

    Returns:
        the rollout ``[*env.batch_size, steps]`` with ``(group, "attention")`` for every group.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    actor.eval()
    critic.eval()
    with set_exploration_type(
        ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    ):
        rollout = env.rollout(steps, policy=actor, break_when_any_done=False)
    flat = rollout.reshape(-1)
    out = critic(flat.clone(False))
    for g in critic.group_names:
        rollout.set(
            (g, "attention"),
            out.get((g, "attention")).reshape(*rollout.shape, *out.get((g, "attention")).shape[1:]),
        )
    return rollout

"""How sparse a trained critic's attention is, split into its γ and the scale of its logits.

γ-sparsemax zeroes a key when its scaled logit ``z_j = q·k_j / sqrt(d)`` falls more than about
γ below the top ones: the exact zeros depend on ``z / γ``, not on γ alone. A critic trained with
a learned γ may therefore end near a fixed run's γ and still attend more densely, if its logits
spread less. This script separates the two: it rebuilds each finished run's critic from
``final_model.pt``, runs its greedy policy for ``--episodes`` episodes in the run's own
environment, and reads the inputs of the attention normalizer (every head, every query agent,
every step). Per run and head it reports

* γ (the run's, per head when learned);
* the spread of the logits: the standard deviation of ``z`` over the keys a query may attend,
  averaged over queries, and the gap between its two largest entries;
* the exact-zero share of the run's own attention, and the share the *same logits* would give
  under each of the ``--gammas`` (what γ alone does, the logits held fixed);
* each head's departure from uniform weights (the standard deviation of its weights over the
  attendable keys relative to the uniform weight, averaged over queries) and the heads that are
  flat, whose departure is below :data:`FLAT`: heads that attend to nothing in particular.

Every query row counts, an absent agent's too (the normalizer's mask holds the keys, not the
queries); the environments analysed here have no absent agents. The exact-zero shares pool the
attendable entries of all rows (the training log's ``attention_zero_fraction`` averages rows:
the two agree when every row has as many attendable keys).

Usage:
    python -m benchmarks.logit_scale results/runs/rover_tower --out results/beyond/logit_scale

Every run directory under the given roots with a ``final_model.pt`` is read; the output folder
gets ``logit_scale.md`` and ``logit_scale.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
from collections import defaultdict

import torch

from torchrl_sparse_attn.hardware import machine_line
from torchrl_sparse_attn.normalizers import gamma_sparsemax

#: a head is flat when its weights' standard deviation over the keys, relative to the uniform
#: weight, is below this on average: uniform to about 1%
FLAT = 0.01


def logit_statistics(z: torch.Tensor, allowed: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per head, the spread of the scaled logits ``z`` ``[M, H, N, N]`` over the allowed keys.

    Returns ``std`` (the standard deviation over a query's allowed keys, population form,
    averaged over queries) and ``top_gap`` (its largest minus its second largest entry,
    averaged), each ``[H]``. Queries with fewer than 2 allowed keys are left out.
    """
    z = z.double()
    allowed = allowed.expand_as(z)
    std, rows = _row_std(z, allowed)
    top2 = torch.where(allowed, z, torch.full_like(z, -math.inf)).topk(2, dim=-1).values
    gap = top2[..., 0] - top2[..., 1]
    return {"std": _head_mean(std, rows), "top_gap": _head_mean(gap, rows)}


def departure_from_uniform(weights: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """Per head, the standard deviation of ``weights`` ``[M, H, N, N]`` over each query's
    allowed keys times their number ``K`` (relative to the uniform weight ``1 / K``), averaged
    over the queries with at least 2: 0 for uniform weights, ``sqrt(K - 1)`` for one-hot ones.
    """
    allowed = allowed.expand_as(weights)
    std, rows = _row_std(weights.double(), allowed)
    return _head_mean(std * allowed.sum(-1), rows)


def _row_std(x: torch.Tensor, allowed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The population standard deviation of ``x`` over each row's allowed entries ``[M, H,
    N]``, and which rows have at least 2 of them."""
    count = allowed.sum(-1)
    mean = torch.where(allowed, x, 0).sum(-1) / count.clamp_min(1)
    var = torch.where(allowed, x - mean[..., None], 0).square().sum(-1) / count.clamp_min(1)
    return var.sqrt(), count >= 2


def _head_mean(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """``[M, H, N]`` -> ``[H]``: the mean over the ``rows`` that count."""
    return torch.where(rows, x, 0).sum((0, 2)) / rows.sum((0, 2)).clamp_min(1)


def zero_share(weights: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """Per head, the share of allowed entries of ``weights`` ``[M, H, N, N]`` that are exactly 0."""
    allowed = allowed.expand_as(weights)
    zeros = (weights == 0) & allowed
    return zeros.sum((0, 2, 3)).double() / allowed.sum((0, 2, 3)).clamp_min(1)


class NormalizerInputs:
    """Wraps a critic's normalizer and keeps what it was called with: ``z``, mask, γ, output."""

    def __init__(self, normalizer):
        self.normalizer = normalizer
        self.calls: list[tuple[torch.Tensor, torch.Tensor, object, torch.Tensor]] = []

    def __getattr__(self, name):  # name, params, gamma of the wrapped normalizer
        return getattr(self.normalizer, name)

    def __call__(self, z, dim=-1, mask=None, **params):
        out = self.normalizer(z, dim=dim, mask=mask, **params)
        # the γ of the call itself (exact as configured when fixed), not a float32 copy of it
        gamma = params.get("gamma", getattr(self.normalizer, "gamma", None))
        self.calls.append((z.detach(), mask.detach(), gamma, out.detach()))
        return out


def _gamma_per_head(gamma, n_heads: int) -> list[float] | None:
    if gamma is None:
        return None
    if isinstance(gamma, torch.Tensor):
        return [float(g) for g in gamma.detach().reshape(-1).expand(n_heads)]
    return [float(gamma)] * n_heads


def run_logit_scale(run_dir: str, episodes: int, gammas: list[float]) -> dict:
    """The logit spread and exact zeros of one finished run's critic, per head (see module)."""
    from benchmarks.run_analysis.runs import run_arm, run_env_name
    from torchrl_sparse_attn.analysis import load_trained_modules, rollout_attention
    from torchrl_sparse_attn.training.config import typed_run_config
    from train import make_envs

    saved_cfg = torch.load(
        os.path.join(run_dir, "final_model.pt"), map_location="cpu", weights_only=True
    )["config"]
    cfg = typed_run_config(saved_cfg)
    cfg.experiment.eval_episodes = episodes  # the evaluation env: `episodes` worlds, one episode
    _, env = make_envs(cfg)
    actor, critic, _ = load_trained_modules(run_dir, env)
    inner = critic.module
    recorder = NormalizerInputs(inner.normalizer)
    inner.normalizer = recorder
    torch.manual_seed(0)  # each run's rollout on its own, whatever else is analysed
    try:
        rollout_attention(actor, critic, env, steps=int(cfg.env.episode_length))
    finally:
        inner.normalizer = recorder.normalizer
    if not recorder.calls:
        raise RuntimeError(f"{run_dir}: the critic never called its attention normalizer")
    # one call on the whole rollout today; batches of it, should the rollout be split
    z = torch.cat([c[0] for c in recorder.calls])
    mask = torch.cat([c[1].expand_as(c[0]) for c in recorder.calls])
    weights = torch.cat([c[3] for c in recorder.calls])
    gamma = recorder.calls[-1][2]
    stats = logit_statistics(z, mask)
    departure = departure_from_uniform(weights, mask)
    out = {
        "run": run_dir,
        # the run's environment and arm, as its own config names them
        "arm": f"{run_env_name(run_dir, saved_cfg)} / {run_arm(saved_cfg).base}",
        "normalizer": saved_cfg["attn"]["normalizer"],
        "gamma": _gamma_per_head(gamma, z.shape[1]),
        "samples": int(z.shape[0]),
        "logit_std": stats["std"].tolist(),
        "top_gap": stats["top_gap"].tolist(),
        "departure_from_uniform": departure.tolist(),
        "flat_heads": (departure < FLAT).tolist(),
        "zero_share": zero_share(weights, mask).tolist(),
        "zero_share_at": {},
    }
    for g in gammas:
        p = gamma_sparsemax(z, gamma=g, dim=-1, mask=mask)
        out["zero_share_at"][str(g)] = zero_share(p, mask).tolist()
    return out


def find_finished_runs(roots: list[str]) -> list[str]:
    """The runs under ``roots`` (:func:`~benchmarks.run_analysis.runs.find_runs`) with a
    ``final_model.pt``."""
    from benchmarks.run_analysis.runs import find_runs

    found = [
        d
        for root in roots
        for d in find_runs(root)
        if os.path.isfile(os.path.join(d, "final_model.pt"))
    ]
    if not found:
        raise FileNotFoundError(f"no finished run (final_model.pt and config.yaml) under {roots}")
    return found


def report(results: list[dict], gammas: list[float]) -> str:
    """A Markdown table per arm: seeds' means of every per-head statistic, heads pooled."""
    by_arm = defaultdict(list)
    for r in results:
        by_arm[r["arm"]].append(r)

    def pooled(rs, key, sub=None):
        vals = [statistics.fmean(r[key][sub] if sub else r[key]) for r in rs]
        return statistics.fmean(vals), (statistics.stdev(vals) if len(vals) > 1 else 0.0)

    at = " | ".join(f"zeros at γ = {g} (same logits)" for g in gammas)
    lines = [
        "Mean over heads, then mean ± std over seeds. Logits: the normalizer's input "
        "`z = q·k / sqrt(d)` over the keys each query may attend, on the greedy policy's own "
        "episodes. 'zeros at γ' re-normalizes the run's logits with that γ: what γ alone does. "
        "Flat heads: the weights' standard deviation over the keys, relative to the uniform "
        f"weight, below {FLAT} on average (uniform to ~1%).",
        "",
        "| arm | seeds | γ (end; mean over heads) | logit std | top-two gap | departure from "
        f"uniform | flat heads (per seed) | exact zeros | {at} |",
        "|---|---:|---|---:|---:|---:|---|---:|" + "---:|" * len(gammas),
    ]
    for arm, rs in sorted(by_arm.items()):
        gam = [statistics.fmean(r["gamma"]) for r in rs if r["gamma"] is not None]
        gcell = ", ".join(f"{g:.3g}" for g in gam) if gam else f"({rs[0]['normalizer']})"
        spreads = (pooled(rs, k) for k in ("logit_std", "top_gap", "departure_from_uniform"))
        cells = [f"{m:.3f} ± {s:.3f}" for m, s in spreads]
        n_heads = len(rs[0]["flat_heads"])
        cells.append(", ".join(f"{sum(r['flat_heads'])}/{n_heads}" for r in rs))
        zm, zs = pooled(rs, "zero_share")
        cells.append(f"{100 * zm:.1f}% ± {100 * zs:.1f}")
        for g in gammas:
            m, s = pooled(rs, "zero_share_at", str(g))
            cells.append(f"{100 * m:.1f}% ± {100 * s:.1f}")
        lines.append(f"| {arm} | {len(rs)} | {gcell} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("roots", nargs="+", help="directories searched for finished runs")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--episodes", type=int, default=48, help="greedy episodes per run")
    ap.add_argument("--gammas", type=float, nargs="*", default=[1.0, 0.1, 0.01])
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    if any(not (g > 0 and math.isfinite(g)) for g in args.gammas):
        ap.error(f"--gammas must be finite and > 0, got {args.gammas}")
    torch.set_num_threads(args.threads)
    runs = find_finished_runs(args.roots)
    results = [run_logit_scale(d, args.episodes, args.gammas) for d in runs]
    os.makedirs(args.out, exist_ok=True)
    text = report(results, args.gammas)
    command = "python -m benchmarks.logit_scale " + " ".join(argv if argv else sys.argv[1:])
    text += f"\nMachine: {machine_line(args.threads)}; `{command}`.\n"
    with open(os.path.join(args.out, "logit_scale.md"), "w") as f:
        f.write(text)
    with open(os.path.join(args.out, "logit_scale.json"), "w") as f:
        json.dump(results, f, indent=1)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

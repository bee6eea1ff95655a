"""The uniform random policy's return, measured as train.py's greedy evaluation measures a run's.

    python -m benchmarks.random_policy --env env=simple_spread --seeds 0 1 2
    python -m benchmarks.random_policy --env env=vmas env.scenario=navigation \
        +env.kwargs.n_agents=3 env.episode_length=50 --name vmas_navigation

For each seed: the evaluation env of that seed's run (``experiment.eval_episodes`` worlds,
seeded ``seed + 100_003`` as :meth:`MAACTrainer.evaluate` seeds it), one episode of
``env.episode_length`` steps with actions drawn uniformly from each agent's action space; the
return is the per-episode reward sum averaged over the report group's agents and the episodes.
Writes ``results/random_policy.json`` (one entry per ``--name``, merged with what is there).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def compose(overrides: list[str]):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from torchrl_sparse_attn.training.config import register_configs

    register_configs()
    with initialize_config_dir(os.path.join(ROOT, "conf"), version_base="1.3"):
        return hydra_compose("config", overrides=overrides)


def random_return(overrides: list[str], seed: int) -> float:
    """Mean per-episode return of the uniform random policy on the run's evaluation env."""
    import importlib.util

    import torch
    from torchrl.envs.utils import RandomPolicy

    spec = importlib.util.spec_from_file_location("train_script", os.path.join(ROOT, "train.py"))
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    cfg = compose([*overrides, f"seed={seed}"])
    train.check_config(cfg)
    _env, eval_env = train.make_envs(cfg)
    if not getattr(_env, "is_closed", False):
        _env.close()
    from torchrl_sparse_attn.training.build import build_modules

    _actor, critic, loss = build_modules(cfg, eval_env)  # the groups and the reward keys
    group = cfg.env.report_group or critic.group_names[0]
    reward_key = ("next", *loss.group_key("reward", group))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + 7919)
        eval_env.set_seed(seed + 100_003)
        rollout = eval_env.rollout(
            cfg.env.episode_length,
            policy=RandomPolicy(eval_env.full_action_spec),
            break_when_any_done=False,
        )
    if not getattr(eval_env, "is_closed", False):
        eval_env.close()
    return float(rollout[reward_key].sum(-3).mean())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", nargs="+", required=True, help="train.py overrides of the env")
    parser.add_argument("--name", default=None, help="entry name (default: the env overrides)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--eval-episodes", type=int, default=48)
    parser.add_argument("--out", default=os.path.join(ROOT, "results", "random_policy.json"))
    args = parser.parse_args(argv)
    import statistics

    import torch

    torch.set_num_threads(1)
    overrides = [*args.env, f"experiment.eval_episodes={args.eval_episodes}"]
    returns = [random_return(overrides, s) for s in args.seeds]
    name = args.name or " ".join(args.env)
    entry = {
        "overrides": overrides,
        "seeds": args.seeds,
        "episodes_per_seed": args.eval_episodes,
        "returns": returns,
        "mean": statistics.fmean(returns),
        "std": statistics.stdev(returns) if len(returns) > 1 else 0.0,
        "command": "python -m benchmarks.random_policy "
        + " ".join(sys.argv[1:] if argv is None else argv),
    }
    results = {}
    if os.path.exists(args.out):
        with open(args.out) as f:
            results = json.load(f)
    results[name] = entry
    with open(args.out, "w") as f:
        json.dump(results, f, indent=1, sort_keys=True)
    print(f"{name}: random policy return {entry['mean']:.3f} ± {entry['std']:.3f} ({returns})")


if __name__ == "__main__":
    main()

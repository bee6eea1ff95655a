"""Fresh-state evaluation: every finished run's final model on start states it never saw.

    python -m benchmarks.fresh_eval results/runs/rover_tower results/runs/treasure_collection \\
        --out results/fresh_eval

The reproduction's in-training evaluations all start from the same ``experiment.eval_episodes``
(48) start states (the evaluation env is reseeded ``seed + 100_003`` before each; runs with
``experiment.eval_fresh_states=true``, the default since issue #24, shift evaluation ``e``'s
seeds by ``1000 * eval_episodes * e``), so their logged greedy returns carry that fixed set's
luck. This benchmark rebuilds each finished run's policy
from ``final_model.pt`` (:func:`torchrl_sparse_attn.analysis.load_trained_modules`) and runs it
for ``--episodes`` (480) episodes, one per world, from start states that neither its training
nor its in-training evaluations drew, by construction:

* every world draws its randomness from a stream of its own, named by an integer seed
  (:func:`stream_seeds`: world ``k`` of a batch seeded ``b`` is ``b + 1000 k`` for the paper's
  environments, every episode of an external PettingZoo world is reseeded ``(b + 1000 k +
  1_000_003 e) % 2**31``, a VMAS batch shares one stream seeded ``b``);
* the fresh batch is seeded :data:`FRESH_SEED` (2,000,000,000): its stream seeds lie in
  ``[2e9, 2e9 + 1000 n)``, where no committed run's training (``seed + 1000 k``, ``k`` <
  ``env.num_envs``) or in-training evaluation (``seed + 100_003 + 1000 m``, ``m`` below
  ``eval_episodes`` times the evaluations where they draw new states) seed lies;
  :func:`check_disjoint` computes both sets from each run's config and refuses, in one line, a
  run whose sets would meet the fresh one (``tests/test_fresh_eval.py`` proves it for every
  committed run and for every seed 0-999);
* every model meets the same fresh start states, so arms are compared on identical episodes.

Per run it reports, as the trainer's in-training evaluation defines them
(:meth:`~torchrl_sparse_attn.training.hooks.Evaluator.evaluate`): the greedy and the sampled
return, each the per-episode sum over time of the report group's reward averaged over its
agents, with mean, standard deviation and count over the episodes. Beside them: the run's last
logged evaluation (the same model on the fixed set), that evaluation replayed here from the
model (a check of the loading: it should give the logged figure again), and the mean of its
last three logged evaluations, the in-training figure the analysis tables used before.

Writes ``<out>/<env>.json`` (every run's figures, per-episode returns, the seeds, the machine
and command) and ``<out>/<env>.md`` per environment, and ``<out>/summary.md``. Runs already in
``<out>/<env>.json`` with the same model (its sha256) and protocol are kept, not evaluated again
(``--force`` re-evaluates them); runs without ``final_model.pt`` (partial exports) are skipped
and listed with the reason. ``python -m benchmarks.reproduce analyse`` reads these files
(:mod:`benchmarks.run_analysis`) and makes them the headline return of its tables and claims.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import statistics
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: the fresh batch's seed: its worlds' stream seeds start here (below 2**31, which every
#: backend takes: numpy, PettingZoo's resets, VMAS's torch and numpy generators)
FRESH_SEED = 2_000_000_000
#: episodes per run (one per world of one batch)
DEFAULT_EPISODES = 480
#: train.py's make_envs: the in-training evaluation env is seeded ``seed + EVAL_SEED_OFFSET``
EVAL_SEED_OFFSET = 100_003
#: the trainer's Evaluator seeds torch with ``seed + SAMPLING_SEED_OFFSET`` (+ the evaluation's
#: index where evaluations draw new start states) before its rollouts
SAMPLING_SEED_OFFSET = 7919
#: the fresh-state records' format (a file of another version is not mixed with this one)
FORMAT = 1


# --------------------------------------------------------------------------- seeds
def env_kind(cfg: dict) -> str:
    """``"scenario"`` (the paper's envs, any backend), ``"pettingzoo"`` or ``"vmas"``."""
    name = cfg["env"]["name"]
    return name if name in ("pettingzoo", "vmas") else "scenario"


def stream_seeds(cfg: dict, batch_seed: int, num_envs: int, episodes_per_world: int) -> set[int]:
    """The integer seeds of every random stream a batch of ``num_envs`` worlds seeded
    ``batch_seed`` draws from over ``episodes_per_world`` episodes (a reset after the last one
    included).

    The paper's environments: world ``k`` owns one stream seeded ``batch_seed + 1000 k`` for all
    its episodes (:func:`envs.torchrl.world_seeds`). An external PettingZoo world is reset with
    ``batch_seed + 1000 k`` and then ``(batch_seed + 1000 k + 1_000_003 e) % 2**31`` for its
    ``e``-th later episode (:class:`envs.external.EpisodeSeeded`). A VMAS batch shares one
    stream seeded ``batch_seed``.
    """
    from envs.external import EPISODE_SEED_STRIDE
    from envs.torchrl import SEED_STRIDE

    kind = env_kind(cfg)
    if kind == "vmas":
        return {int(batch_seed)}
    worlds = [int(batch_seed) + SEED_STRIDE * k for k in range(int(num_envs))]
    if kind == "scenario":
        return set(worlds)
    return {
        w if e == 0 else (w + EPISODE_SEED_STRIDE * e) % 2**31
        for w in worlds
        for e in range(int(episodes_per_world) + 1)
    }


def training_seeds(cfg: dict) -> set[int]:
    """The stream seeds of a run's training env (``seed``, ``env.num_envs`` worlds, every
    episode of its budget). VMAS runs add ``seed + 100_003``: before VMAS envs had streams of
    their own, the evaluation env's reseeding reseeded the training env too."""
    worlds = int(cfg["env"]["num_envs"])
    per_world = -(-int(cfg["experiment"]["episodes"]) // worlds)
    seeds = stream_seeds(cfg, int(cfg["seed"]), worlds, per_world)
    if env_kind(cfg) == "vmas":
        seeds.add(int(cfg["seed"]) + EVAL_SEED_OFFSET)
    return seeds


def evaluations_bound(cfg: dict) -> int:
    """At least the number of in-training evaluations of a run: one every
    ``experiment.eval_every_episodes`` (at episode boundaries, ``env.num_envs`` episodes apart)
    and one at the end."""
    x = cfg["experiment"]
    every = max(int(x["eval_every_episodes"]), int(cfg["env"]["num_envs"]))
    return -(-int(x["episodes"]) // every) + 1 if int(x["eval_every_episodes"]) > 0 else 1


def eval_fresh_states(cfg: dict) -> bool:
    """Whether the run's in-training evaluations drew new start states each time
    (``experiment.eval_fresh_states``; runs from before the option: the same set each time)."""
    return bool(cfg["experiment"].get("eval_fresh_states", False))


def eval_batch_seed(cfg: dict, index: int) -> int:
    """The env seed of the run's in-training evaluation number ``index`` (0, 1, ...), as
    :class:`~torchrl_sparse_attn.training.hooks.Evaluator` seeds it: ``seed + 100_003``, shifted
    by ``1000 * eval_episodes * index`` where every evaluation draws new start states."""
    n = int(cfg["experiment"]["eval_episodes"])
    shift = 1000 * n * int(index) if eval_fresh_states(cfg) else 0
    return int(cfg["seed"]) + EVAL_SEED_OFFSET + shift


def eval_torch_seed(cfg: dict, index: int) -> int:
    """The torch seed of in-training evaluation ``index``'s sampled actions (the Evaluator's)."""
    return int(cfg["seed"]) + SAMPLING_SEED_OFFSET + (int(index) if eval_fresh_states(cfg) else 0)


def in_training_eval_seeds(cfg: dict) -> set[int]:
    """The stream seeds of a run's in-training evaluations: ``experiment.eval_episodes`` worlds
    seeded ``seed + 100_003``, reseeded before every evaluation (one episode per world); where
    each evaluation draws new start states, evaluation ``e``'s worlds are shifted by
    ``1000 * eval_episodes * e`` (:func:`eval_batch_seed`), up to :func:`evaluations_bound`."""
    n = int(cfg["experiment"]["eval_episodes"])
    count = evaluations_bound(cfg) if eval_fresh_states(cfg) else 1
    return set().union(*(stream_seeds(cfg, eval_batch_seed(cfg, e), n, 1) for e in range(count)))


def fresh_seeds(cfg: dict, episodes: int, fresh_seed: int = FRESH_SEED) -> set[int]:
    """The stream seeds of the fresh evaluation: ``episodes`` worlds seeded ``fresh_seed``."""
    return stream_seeds(cfg, fresh_seed, episodes, 1)


def check_disjoint(cfg: dict, episodes: int, fresh_seed: int, run: str) -> None:
    """Raises ``ValueError`` (one line, naming the run and a shared seed) when the fresh
    evaluation's stream seeds meet the run's training or in-training evaluation seeds."""
    if isinstance(fresh_seed, bool) or not 0 <= int(fresh_seed) < 2**31:
        raise ValueError(f"--fresh-seed {fresh_seed!r} must be an integer in [0, 2**31)")
    if env_kind(cfg) != "vmas" and int(fresh_seed) + 1000 * (int(episodes) - 1) >= 2**31:
        raise ValueError(
            f"--fresh-seed {fresh_seed} with --episodes {episodes}: the last world's seed "
            f"{int(fresh_seed) + 1000 * (int(episodes) - 1)} is not below 2**31"
        )
    fresh = fresh_seeds(cfg, episodes, fresh_seed)
    for what, seeds in (
        ("training", training_seeds(cfg)),
        ("in-training evaluation", in_training_eval_seeds(cfg)),
    ):
        shared = sorted(fresh & seeds)
        if shared:
            raise ValueError(
                f"{run}: fresh stream seed {shared[0]} (one of {len(shared)} shared) is also a "
                f"stream seed of this run's {what} (seed={cfg['seed']}): choose another "
                "--fresh-seed"
            )


def seed_description(cfg: dict, batch_seed: int, num_envs: int) -> str:
    """The stream seeds of a batch in words, for the records."""
    kind = env_kind(cfg)
    if kind == "vmas":
        return f"one VMAS stream seeded {batch_seed}"
    worlds = f"world k (k < {num_envs}): {batch_seed} + 1000 k"
    if kind == "pettingzoo":
        return worlds + ", its e-th later reset (seed + 1000003 e) % 2**31"
    return worlds


# --------------------------------------------------------------------------- evaluation
def build_eval_env(cfg: dict, seed: int, num_envs: int):
    """The run's evaluation env (as ``train.py``'s ``make_envs`` builds it) with ``num_envs``
    worlds seeded ``seed``: the paper's envs on the vectorized backend (the same dynamics and
    streams as the PettingZoo one), external PettingZoo factories and VMAS as in training."""
    e = cfg["env"]
    if e["name"] in ("pettingzoo", "vmas"):
        # train.py's own builder of these routes (flattened observations, synchronous rounds)
        from torchrl_sparse_attn.training.config import typed_run_config
        from train import _world_env

        return _world_env(typed_run_config(cfg), num_envs, seed, device=cfg["device"])
    from envs.torchrl import make_torchrl_env

    options = dict(e.get("options") or {})
    options["max_cycles"] = e["episode_length"]
    return make_torchrl_env(
        e["name"],
        num_envs=num_envs,
        backend="vectorized",
        seed=seed,
        device=cfg["device"],
        **options,
    )


@torch.no_grad()
def episode_returns(
    actor,
    env,
    groups: list[str],
    report_group: str,
    episode_length: int,
    batch_seed: int,
    torch_seed: int,
) -> dict[str, list[float]]:
    """Greedy and sampled per-episode returns of ``actor`` on ``env``, one episode per world,
    as the trainer's :class:`~torchrl_sparse_attn.training.hooks.Evaluator` measures them:
    torch seeded ``torch_seed``, then for each mode the env reseeded ``batch_seed`` and one
    rollout of ``episode_length`` steps; a return is the sum over time of the
    ``report_group``'s reward, averaged over its agents."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    if report_group not in groups:
        raise ValueError(f"report group {report_group!r} is not a group of the env: {groups}")
    out = {}
    actor.eval()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(torch_seed)
        for mode, exploration in (
            ("greedy", ExplorationType.DETERMINISTIC),
            ("sampled", ExplorationType.RANDOM),
        ):
            env.set_seed(batch_seed)
            with set_exploration_type(exploration):
                rollout = env.rollout(episode_length, policy=actor, break_when_any_done=False)
            ret = rollout["next", report_group, "reward"].sum(-3)  # over time: [E, n, 1]
            out[mode] = [float(x) for x in ret.double().mean((-2, -1))]
    return out


def summary(returns: list[float]) -> dict:
    """Mean, sample standard deviation and count of per-episode returns (and the returns)."""
    n = len(returns)
    return {
        "mean": statistics.fmean(returns),
        "sd": statistics.stdev(returns) if n > 1 else 0.0,
        "n": n,
        "returns": [round(x, 5) for x in returns],
    }


def file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _logged_evaluations(run_dir: str) -> list[tuple[float, float, float]]:
    """``(episodes, greedy, sampled)`` of every logged in-training evaluation."""
    from torchrl_sparse_attn.analysis import load_metrics

    m = load_metrics(run_dir)
    greedy = m.get("eval_greedy_return", [])
    sampled = m.get("eval_sampled_return", [math.nan] * len(greedy))
    return [(e, g, s) for e, g, s in zip(m["episodes"], greedy, sampled) if g == g]


def protocol(episodes: int, fresh_seed: int) -> dict:
    """What every record of one fresh-state file shares."""
    return {
        "format": FORMAT,
        "episodes": int(episodes),
        "fresh_seed": int(fresh_seed),
        "sampling_torch_seed": int(fresh_seed) + SAMPLING_SEED_OFFSET,
        "definition": (
            "one episode per world of one batch seeded fresh_seed; greedy and sampled policy "
            "on the same start states; return = per-episode sum over time of the report "
            "group's reward averaged over its agents (training.hooks.Evaluator); sd over episodes"
        ),
    }


def evaluate_run(run_dir: str, episodes: int, fresh_seed: int = FRESH_SEED) -> dict:
    """One finished run's fresh-state record (see the module docstring).

    Raises:
        FileNotFoundError: no ``final_model.pt``.
        ValueError: the fresh seeds would meet the run's own (:func:`check_disjoint`).
    """
    from benchmarks.run_analysis.runs import read_config, run_env_name, run_label
    from torchrl_sparse_attn.analysis import load_trained_modules

    model = os.path.join(run_dir, "final_model.pt")
    if not os.path.isfile(model):
        raise FileNotFoundError(f"no final_model.pt in {run_dir!r}: has the run finished?")
    cfg = read_config(run_dir)
    name = _display_path(run_dir)
    check_disjoint(cfg, episodes, fresh_seed, name)
    start = time.perf_counter()
    env = build_eval_env(cfg, fresh_seed, episodes)
    actor, critic, saved_cfg = load_trained_modules(run_dir, env)
    groups = list(critic.group_names)
    report = cfg["env"].get("report_group") or groups[0]
    length = int(cfg["env"]["episode_length"])
    fresh = episode_returns(
        actor, env, groups, report, length, fresh_seed, fresh_seed + SAMPLING_SEED_OFFSET
    )
    env.close()
    # the last in-training evaluation again, from the model: the loading's check
    seed = int(cfg["seed"])
    n_eval = int(cfg["experiment"]["eval_episodes"])
    logged = _logged_evaluations(run_dir)
    last_index = max(len(logged) - 1, 0)
    replay_seed = eval_batch_seed(cfg, last_index)
    replay_env = build_eval_env(cfg, replay_seed, n_eval)
    replay = episode_returns(
        actor, replay_env, groups, report, length, replay_seed, eval_torch_seed(cfg, last_index)
    )
    replay_env.close()
    seconds = time.perf_counter() - start
    last = logged[-1] if logged else (math.nan, math.nan, math.nan)
    tail = [g for _, g, _ in logged[-3:]]
    replayed = statistics.fmean(replay["greedy"])
    return {
        "run": name,
        "env": run_env_name(run_dir, cfg),
        "arm": run_label(cfg),
        "seed": seed,
        "model_sha256": file_sha256(model),
        "trained_episodes": int(
            torch.load(model, map_location="cpu", weights_only=True).get(
                "episodes", saved_cfg["experiment"]["episodes"]
            )
        ),
        "report_group": report,
        "greedy": summary(fresh["greedy"]),
        "sampled": summary(fresh["sampled"]),
        "stream_seeds": {
            "fresh": seed_description(cfg, fresh_seed, episodes),
            "training": seed_description(cfg, seed, int(cfg["env"]["num_envs"])),
            "in_training_evaluation": seed_description(cfg, seed + EVAL_SEED_OFFSET, n_eval)
            + (
                f", evaluation e (e < {evaluations_bound(cfg)}) shifted by {1000 * n_eval} e"
                if eval_fresh_states(cfg)
                else ", the same at every evaluation"
            ),
        },
        "in_training": {
            "evaluation_episodes": n_eval,
            "last_evaluation_at": last[0],
            "last_greedy": last[1],
            "last_sampled": last[2],
            "last3_greedy_mean": statistics.fmean(tail) if tail else math.nan,
            "replayed_last_greedy": replayed,
            "replayed_last_sampled": statistics.fmean(replay["sampled"]),
            # a greedy replay on the same CPU kind gives the logged figure to float rounding
            "replay_matches": bool(abs(replayed - last[1]) <= 1e-3 * max(1.0, abs(last[1]))),
        },
        "seconds": round(seconds, 2),
        "machine": _machine(),
    }


def _machine() -> str:
    from torchrl_sparse_attn.hardware import machine_line

    return machine_line()


def _display_path(run_dir: str) -> str:
    """The run's path relative to the repository when inside it (as the records name runs)."""
    path = os.path.abspath(run_dir)
    rel = os.path.relpath(path, ROOT)
    return path if rel.startswith("..") else rel


# --------------------------------------------------------------------------- files
def load_records(path: str) -> dict:
    """A fresh-state file (``<out>/<env>.json``); refuses one of another format."""
    with open(path) as f:
        data = json.load(f)
    if not isinstance(data, dict) or data.get("protocol", {}).get("format") != FORMAT:
        raise ValueError(f"{path}: not a fresh-state file of format {FORMAT}")
    return data


def evaluate_all(
    run_dirs: list[str],
    out: str,
    episodes: int = DEFAULT_EPISODES,
    fresh_seed: int = FRESH_SEED,
    force: bool = False,
    command: str = "",
    log=print,
) -> dict[str, dict]:
    """Evaluate ``run_dirs`` into ``<out>/<env>.json`` and ``.md`` (and ``summary.md``).

    Returns the files' contents by environment. A record already in a file, with the same
    model and protocol, is kept unless ``force``.
    """
    from benchmarks.run_analysis.runs import read_config, run_env_name

    proto = protocol(episodes, fresh_seed)
    os.makedirs(out, exist_ok=True)
    files: dict[str, dict] = {}

    def file_of(env: str) -> dict:
        if env not in files:
            path = os.path.join(out, f"{env}.json")
            old = load_records(path) if os.path.exists(path) else None
            keep = old is not None and old["protocol"] == proto and not force
            files[env] = {
                "env": env,
                "protocol": proto,
                "runs": list(old["runs"]) if keep else [],
                "skipped": [],
                "commands": list(old.get("commands", [])) if keep else [],
            }
            if command and command not in files[env]["commands"]:
                files[env]["commands"].append(command)
        return files[env]

    for run_dir in run_dirs:
        cfg = read_config(run_dir)
        f = file_of(run_env_name(run_dir, cfg))
        name = _display_path(run_dir)
        model = os.path.join(run_dir, "final_model.pt")
        if not os.path.isfile(model):
            f["skipped"].append({"run": name, "why": "no final_model.pt (not finished)"})
            f["runs"] = [r for r in f["runs"] if r["run"] != name]
            log(f"{name}: skipped, no final_model.pt")
            continue
        sha = file_sha256(model)
        known = [r for r in f["runs"] if r["run"] == name and r["model_sha256"] == sha]
        if known:
            log(f"{name}: kept ({known[0]['greedy']['mean']:.2f} greedy, already evaluated)")
            continue
        record = evaluate_run(run_dir, episodes, fresh_seed)
        f["runs"] = [r for r in f["runs"] if r["run"] != name] + [record]
        f["runs"].sort(key=lambda r: r["run"])
        it = record["in_training"]
        log(
            f"{name}: fresh greedy {record['greedy']['mean']:.2f} ± {record['greedy']['sd']:.2f}"
            f" (n={record['greedy']['n']}), sampled {record['sampled']['mean']:.2f}; last logged "
            f"{it['last_greedy']:.2f} (replayed {it['replayed_last_greedy']:.2f}); "
            f"{record['seconds']:.1f} s"
        )
        _write(out, f)  # after every run: a long evaluation keeps what it has done
    for f in files.values():
        _write(out, f)
    if files:
        write_summary(out)
    return files


def _write(out: str, data: dict) -> None:
    env = data["env"]
    tmp = os.path.join(out, f".{env}.json.tmp")
    with open(tmp, "w") as fh:
        json.dump(data, fh, indent=1)
    os.replace(tmp, os.path.join(out, f"{env}.json"))
    with open(os.path.join(out, f"{env}.md"), "w") as fh:
        fh.write(env_report(data))


def _fmt(x: float, digits: int = 2) -> str:
    return "n/a" if x != x else f"{x:.{digits}f}"


def env_report(data: dict) -> str:
    """One environment's fresh-state figures per run and per arm, in Markdown."""
    p = data["protocol"]
    seeds = sorted({r["stream_seeds"]["fresh"] for r in data["runs"]})
    lines = [
        f"# Fresh-state evaluation: {data['env']}",
        "",
        f"Every finished run's final model on {p['episodes']} episodes from start states that "
        f"neither its training nor its in-training evaluations drew ({'; '.join(seeds)}; the "
        "same start states for every run), greedy and sampled (torch seeded "
        f"{p['sampling_torch_seed']}). Return: the per-episode sum over time of the report "
        "group's reward averaged over its agents, as in training's evaluations. "
        "'last logged': the run's last in-training evaluation (the same model, on its fixed "
        "set of start states); 'replayed': that evaluation run again here from the model "
        "(the loading's check); 'last 3': the mean of its last three logged evaluations.",
        "",
        "| arm | seed | fresh greedy (mean ± sd over episodes, n) | fresh sampled | last logged "
        "greedy | replayed | fresh − last logged | last 3 logged | seconds |",
        "|---|---:|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in sorted(data["runs"], key=lambda r: (_arm_order(r), r["seed"])):
        it = r["in_training"]
        g, s = r["greedy"], r["sampled"]
        check = "" if it["replay_matches"] else " (differs)"
        lines.append(
            f"| {r['arm']} | {r['seed']} | {g['mean']:.2f} ± {g['sd']:.2f} ({g['n']}) "
            f"| {s['mean']:.2f} ± {s['sd']:.2f} | {_fmt(it['last_greedy'])} "
            f"| {_fmt(it['replayed_last_greedy'])}{check} "
            f"| {_fmt(g['mean'] - it['last_greedy'])} | {_fmt(it['last3_greedy_mean'])} "
            f"| {r['seconds']:.1f} |"
        )
    lines += ["", *arm_table(data["runs"])]
    if data["skipped"]:
        lines += ["", "Skipped: " + "; ".join(f"{s['run']} ({s['why']})" for s in data["skipped"])]
    machines = sorted({r["machine"] for r in data["runs"]})
    lines += [
        "",
        "Machine: " + "; ".join(machines) + ".",
        "Command: " + "; ".join(f"`{c}`" for c in data["commands"]) + ".",
    ]
    return "\n".join(lines) + "\n"


def _arm_order(record: dict) -> tuple:
    """Where a record's arm goes in the tables: read from its run's own config."""
    from benchmarks.run_analysis.runs import read_config, run_arm

    return run_arm(read_config(os.path.join(ROOT, record["run"]))).order


def arm_table(runs: list[dict]) -> list[str]:
    """Per arm: the seeds' fresh greedy means against their last logged evaluations."""
    by_arm: dict[str, list[dict]] = {}
    for r in sorted(runs, key=lambda r: (_arm_order(r), r["seed"])):
        by_arm.setdefault(r["arm"], []).append(r)
    lines = [
        "| arm | seeds | fresh greedy (mean ± sd over seeds) | last logged greedy | fresh − "
        "last logged (seeds below) | last 3 logged | fresh sampled |",
        "|---|---:|---|---|---|---|---|",
    ]

    def ms(xs):
        m = statistics.fmean(xs)
        return f"{m:.2f} ± {statistics.stdev(xs) if len(xs) > 1 else 0.0:.2f}"

    for arm, rs in by_arm.items():
        fresh = [r["greedy"]["mean"] for r in rs]
        last = [r["in_training"]["last_greedy"] for r in rs]
        diff = [f - x for f, x in zip(fresh, last)]
        below = sum(d < 0 for d in diff)
        lines.append(
            f"| {arm} | {len(rs)} | {ms(fresh)} | {ms(last)} | {ms(diff)} ({below}/{len(rs)}) "
            f"| {ms([r['in_training']['last3_greedy_mean'] for r in rs])} "
            f"| {ms([r['sampled']['mean'] for r in rs])} |"
        )
    return lines


def write_summary(out: str) -> str:
    """``<out>/summary.md``: the per-arm table of every environment's file in ``out``."""
    parts = ["# Fresh-state evaluation of every finished run", ""]
    for name in sorted(os.listdir(out)):
        if not name.endswith(".json") or name.startswith("."):
            continue
        data = load_records(os.path.join(out, name))
        if not data["runs"]:
            continue
        p = data["protocol"]
        seeds = "; ".join(sorted({r["stream_seeds"]["fresh"] for r in data["runs"]}))
        parts += [
            f"## {data['env']} ({p['episodes']} fresh episodes per run; {seeds})",
            "",
            *arm_table(data["runs"]),
            "",
        ]
        if data["skipped"]:
            parts += ["Skipped: " + "; ".join(f"{s['run']} ({s['why']})" for s in data["skipped"])]
            parts.append("")
        parts += [
            "Machine: " + "; ".join(sorted({r["machine"] for r in data["runs"]})) + ".",
            "Command: " + "; ".join(f"`{c}`" for c in data["commands"]) + ".",
            "",
        ]
    text = "\n".join(parts)
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write(text)
    return text


# --------------------------------------------------------------------------- cli
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("roots", nargs="+", help="directories searched for runs")
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "fresh_eval"))
    ap.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="episodes per run")
    ap.add_argument("--fresh-seed", type=int, default=FRESH_SEED, help="the fresh batch's seed")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--force", action="store_true", help="re-evaluate runs already evaluated")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.threads < 1:
        ap.error(f"--threads must be >= 1, got {args.threads}")
    from benchmarks.run_analysis.runs import find_runs

    missing = [r for r in args.roots if not os.path.isdir(r)]
    if missing:
        ap.error(f"no such directory: {missing[0]}")
    runs = [d for root in args.roots for d in find_runs(root)]
    if not runs:
        ap.error(f"no train.py runs (metrics.csv and config.yaml) under {args.roots}")
    torch.set_num_threads(args.threads)
    # as train.py: subnormal floats flushed (the policies ran so in training)
    torch.set_flush_denormal(True)
    command = "python -m benchmarks.fresh_eval " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        evaluate_all(runs, args.out, args.episodes, args.fresh_seed, args.force, command)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(open(os.path.join(args.out, "summary.md")).read())
    return 0


if __name__ == "__main__":
    sys.exit(main())

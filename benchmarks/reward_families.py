"""Which reward tells success from failure? Every sequence-matching reward on the same noisy BC episodes.

    python benchmarks/reward_families.py runs/sweeps/bc_screen --tasks pick-place-v3 push-v3 ... --episodes 100

No learning: for each task, the BC policy of its run in a BC screen (benchmarks/specs/bc_screen.toml) plays
``--episodes`` episodes on the training env's random variations, with Gaussian action noise of std 0.1, 0.2
and 0.4 in turn (so that some episodes succeed and some fail). Every episode is scored with every reward,
on the run's own features and demo:

* ``koi``: OT with KOI's key-state marginal (the key states `--method koi` computes); ``rot``: the uniform one;
* ``temporal-ot`` (uniform, as its paper) and ``temporal-ot+koi`` (the band mask with KOI's marginal);
* ``dtw``, ``orca``; ``pwil`` (uniform, as its paper).

Per task and reward: the AUC of the episode return for success against failure (the chance that a random
successful episode scores above a random failed one; 0.5 cannot tell them apart) and the Spearman correlation
of the return with the env's own return, each with a bootstrap 95% interval over episodes (2,000 draws,
stratified by outcome for the AUC). Over the tasks: the mean of both, the interval from the same draws
averaged across tasks (episodes resampled within each task). Writes docs/results/NAME.json and prints the
table (``python benchmarks/report.py NAME`` prints it again).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from cost import machine  # noqa: E402 (benchmarks/ is the script's folder)

REPO = Path(__file__).resolve().parents[1]
NOISES = (0.1, 0.2, 0.4)
# name -> (reward family, marginal): "koi" is the run's key-state marginal, "uniform" ROT's.
SCORERS = {"koi": ("ot", "koi"), "rot": ("ot", "uniform"), "temporal-ot": ("temporal-ot", "uniform"),
           "temporal-ot+koi": ("temporal-ot", "koi"), "dtw": ("dtw", "uniform"), "orca": ("orca", "uniform"),
           "pwil": ("pwil", "uniform")}
DRAWS = 2000


def auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """P(a random positive scores above a random negative), ties counting half."""
    return float((positive[:, None] > negative[None, :]).mean() + 0.5 * (positive[:, None] == negative[None, :]).mean())


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (average ranks for ties); 0 where either side is constant."""
    from scipy.stats import rankdata

    rx, ry = rankdata(x), rankdata(y)
    if rx.std() == 0 or ry.std() == 0:
        return 0.0
    return float(np.corrcoef(rx, ry)[0, 1])


def rollouts(run_dir: Path, episodes: int, seed: int = 0) -> tuple[Any, list[tuple[np.ndarray, bool, float]]]:
    """The run's config and ``(states reached (T, d), success at the last step, env return)`` per noisy episode."""
    from koi_sb3.learner.algorithm import KOIDDPG
    from koi_sb3.runs.pipeline import learner_inputs, make_task_env
    from koi_sb3.runs.run_dir import load_run_config

    config = load_run_config(run_dir)
    model = KOIDDPG.load(run_dir / "final_model.zip", device="cpu")
    env, inputs = make_task_env(config), learner_inputs(config)
    env.reset(seed=config.seed + 30_000)  # a draw of variations apart from training's and evaluation's
    rng = np.random.default_rng(seed)
    out = []
    for episode in range(episodes):
        noise = NOISES[episode % len(NOISES)]
        observation, _ = env.reset()
        states, done, total = [], False, 0.0
        info: dict[str, Any] = {}
        while not done:
            with th.no_grad():
                action = model.actor(th.as_tensor(inputs(observation)[None], dtype=th.float32)).numpy()[0]
            action = np.clip(action + noise * rng.standard_normal(action.shape), -1, 1)
            observation, reward, terminated, truncated, info = env.step(action)
            states.append(np.asarray(observation, dtype=np.float64))
            total += float(reward)
            done = terminated or truncated
        out.append((np.stack(states), bool(info.get("is_success", False)), total))
    env.close()
    return config, out


def scores(run_dir: Path, config: Any, episodes: list[tuple[np.ndarray, bool, float]]) -> dict[str, np.ndarray]:
    """Each scorer's summed raw reward of each episode, on the run's features and demos; KOI's key states are
    those `koi-sb3 train --method koi` computes on them."""
    from koi_sb3.demos import load_demos
    from koi_sb3.runs.pipeline import build_reward_env, key_states_for

    demos = load_demos(Path(config.demos) if config.demos else run_dir / "demos.npz")
    marginals = {"koi": key_states_for(replace(config, method="koi"), demos),
                 "uniform": key_states_for(replace(config, method="rot"), demos)}
    out = {}
    for name, (family, marginal) in SCORERS.items():
        env = build_reward_env(replace(config, reward=family), demos, marginals[marginal], reward_scale=1.0)
        out[name] = np.array([float(env.episode_rewards(states)["raw_rewards"].sum()) for states, _, _ in episodes])
        env.close()
    return out


def task_record(run_dir: Path, episodes: int, rng: np.random.Generator) -> dict[str, Any]:
    config, played = rollouts(run_dir, episodes)
    success = np.array([s for _, s, _ in played])
    env_return = np.array([r for _, _, r in played])
    record: dict[str, Any] = {"task": config.task, "run": str(run_dir), "episodes": episodes,
                              "successes": int(success.sum()), "rewards": {}}
    both = 0 < success.sum() < len(success)
    wins, losses = np.flatnonzero(success), np.flatnonzero(~success)
    draws_auc = [(rng.choice(wins, len(wins)), rng.choice(losses, len(losses))) for _ in range(DRAWS)] if both else []
    draws_corr = [rng.integers(0, len(played), len(played)) for _ in range(DRAWS)]
    for name, returns in scores(run_dir, config, played).items():
        entry: dict[str, Any] = {"spearman": spearman(returns, env_return),
                                 "spearman_draws": [spearman(returns[i], env_return[i]) for i in draws_corr]}
        if both:
            entry["auc"] = auc(returns[success], returns[~success])
            entry["auc_draws"] = [auc(returns[w], returns[f]) for w, f in draws_auc]
        record["rewards"][name] = entry
    return record


def interval(draws: np.ndarray) -> list[float]:
    return [float(v) for v in np.percentile(draws, [2.5, 97.5])]


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per reward: the mean AUC over the tasks with both outcomes and the mean correlation over all, with intervals."""
    summary = {}
    for name in SCORERS:
        with_auc = [r["rewards"][name] for r in records if "auc" in r["rewards"][name]]
        entry: dict[str, Any] = {"tasks_with_both_outcomes": len(with_auc)}
        if with_auc:
            entry["auc"] = float(np.mean([e["auc"] for e in with_auc]))
            entry["auc_interval"] = interval(np.mean([e["auc_draws"] for e in with_auc], axis=0))
        correlations = [r["rewards"][name] for r in records]
        entry["spearman"] = float(np.mean([e["spearman"] for e in correlations]))
        entry["spearman_interval"] = interval(np.mean([e["spearman_draws"] for e in correlations], axis=0))
        summary[name] = entry
    return summary


def find_run(screen: Path, task: str) -> Path:
    found = sorted(p.parent for p in (screen / task).glob("*/seed*/final_model.zip"))
    if not found:
        raise SystemExit(f"no finished BC run of {task} under {screen} (run benchmarks/specs/bc_screen.toml first)")
    return found[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("screen", type=Path, help="the BC screen's sweep root (runs/sweeps/bc_screen)")
    parser.add_argument("--tasks", nargs="+", required=True)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--name", default="reward_families", help="results file name in docs/results/")
    args = parser.parse_args()
    th.set_num_threads(1)
    start = time.perf_counter()
    rng = np.random.default_rng(0)
    records = []
    for task in args.tasks:
        records.append(task_record(find_run(args.screen, task), args.episodes, rng))
        print(f"{task}: {records[-1]['successes']}/{args.episodes} successful episodes", flush=True)
    summary = summarise(records)
    for record in records:  # the draws made the intervals; the file keeps the intervals
        for entry in record["rewards"].values():
            if "auc_draws" in entry:
                entry["auc_interval"] = interval(np.array(entry.pop("auc_draws")))
            entry["spearman_interval"] = interval(np.array(entry.pop("spearman_draws")))
    command = "python benchmarks/reward_families.py " + shlex.join(sys.argv[1:])
    out = REPO / "docs" / "results" / f"{args.name}.json"
    out.write_text(json.dumps({"command": command, "machine": machine(), "date": time.strftime("%Y-%m-%d"),
                               "seconds": round(time.perf_counter() - start), "noises": NOISES,
                               "summary": summary, "records": records}, indent=1) + "\n")
    sys.path.insert(0, str(REPO / "benchmarks"))
    from report import table

    print(table(args.name))


if __name__ == "__main__":
    main()

"""Does a run's OT reward tell its successful episodes from its failed ones?

If it does not, no learner can climb past BC on it, however well the critic fits. For a
finished `koi-sb3 train` run directory this rolls out a policy of the run (the frozen BC
policy, or the final one) with Gaussian action noise in the run's training variations,
scores every episode with the run's own reward (its demos, features, marginals and
scale), with ROT's uniform marginal and with the run's key states under each marginal
preset given with --marginal, and reports per reward:

* mean episode OT return of successful and of failed episodes,
* AUC: the chance that a random successful episode scores above a random failed one
  (0.5 = the reward cannot tell them apart, 1.0 = it always ranks success first).

    python benchmarks/reward_separation.py RUN_DIR [RUN_DIR ...] --episodes 60 --noise 0.2 [--marginal paper]

Results: docs/results/NAME.json with the machine; a table printed last.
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

from koi_sb3.choices import MARGINAL_PRESETS, MarginalPreset  # noqa: E402
from koi_sb3.demos import load_demos  # noqa: E402
from koi_sb3.keystates import load_key_states  # noqa: E402
from koi_sb3.learner.algorithm import KOIDDPG  # noqa: E402
from koi_sb3.runs.pipeline import build_reward_env, key_states_for, learner_inputs, make_task_env  # noqa: E402
from koi_sb3.runs.run_dir import load_run_config  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def auc(positive: np.ndarray, negative: np.ndarray) -> float | None:
    """P(a random positive scores above a random negative), ties counting half; None if a side is empty."""
    if len(positive) == 0 or len(negative) == 0:
        return None
    greater = (positive[:, None] > negative[None, :]).mean()
    ties = (positive[:, None] == negative[None, :]).mean()
    return float(greater + 0.5 * ties)


def rollouts(model: KOIDDPG, config: Any, episodes: int, noise: float, policy: str,
             rng: np.random.Generator) -> list[tuple[np.ndarray, bool, float]]:
    """(observations reached (T, d), success at the last step, env return) per noisy episode."""
    actor = model.bc_actor if policy == "bc" else model.actor
    env, inputs = make_task_env(config), learner_inputs(config)
    env.reset(seed=config.seed + 20_000)  # apart from training's and evaluation's draws
    out = []
    for _ in range(episodes):
        observation, _ = env.reset()
        states, done, total = [], False, 0.0
        info: dict[str, Any] = {}
        while not done:
            with th.no_grad():
                action = actor(th.as_tensor(inputs(observation)[None], dtype=th.float32)).numpy()[0]
            action = np.clip(action + noise * rng.standard_normal(action.shape), -1, 1)
            observation, reward, terminated, truncated, info = env.step(action)
            states.append(np.asarray(observation, dtype=np.float64))
            total += float(reward)
            done = terminated or truncated
        out.append((np.stack(states), bool(info.get("is_success", info.get("success", False))), total))
    env.close()
    return out


def separation(run_dir: Path, episodes: int, noise: float, policy: str,
               marginals: tuple[MarginalPreset, ...] = ()) -> dict[str, Any]:
    config = load_run_config(run_dir)
    demos = load_demos(Path(config.demos) if config.demos else run_dir / "demos.npz")
    scale = json.loads((run_dir / "checkpoints" / "state.json").read_text())["reward_scale"]
    model = KOIDDPG.load(run_dir / "final_model.zip", device="cpu")
    episodes_ = rollouts(model, config, episodes, noise, policy, np.random.default_rng(config.seed))
    success = np.array([s for _, s, _ in episodes_])
    record: dict[str, Any] = {"run": str(run_dir), "task": config.task, "policy": policy, "noise": noise,
                              "episodes": episodes, "success_rate": float(success.mean())}
    rewards = {"run's reward": load_key_states(run_dir / "keystates.json", demos),
               "rot (uniform)": key_states_for(replace(config, method="rot"), demos)}
    rewards.update({f"marginal={preset}": key_states_for(replace(config, marginal=preset), demos)
                    for preset in marginals})
    env_returns = np.array([r for _, _, r in episodes_])
    record["env return"] = {"mean_success": _mean(env_returns[success]), "mean_failure": _mean(env_returns[~success]),
                            "auc": auc(env_returns[success], env_returns[~success])}
    for name, key_states in rewards.items():
        wrapper = build_reward_env(config, demos, key_states, reward_scale=scale)
        returns = np.array([float(wrapper.episode_rewards(states)["rewards"].sum()) for states, _, _ in episodes_])
        wrapper.close()
        record[name] = {"mean_success": _mean(returns[success]), "mean_failure": _mean(returns[~success]),
                        "auc": auc(returns[success], returns[~success])}
    return record


def _mean(values: np.ndarray) -> float | None:
    return float(values.mean()) if len(values) else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="finished run directories")
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--noise", type=float, default=0.2, help="std of the Gaussian action noise")
    parser.add_argument("--policy", choices=["bc", "final"], default="bc")
    parser.add_argument("--marginal", action="append", default=[], choices=MARGINAL_PRESETS,
                        help="also score with the run's key states under this marginal preset (repeatable)")
    parser.add_argument("--name", default="reward_separation", help="results file name in docs/results/")
    args = parser.parse_args()
    th.set_num_threads(1)
    start = time.perf_counter()
    records = [separation(run, args.episodes, args.noise, args.policy, tuple(args.marginal)) for run in args.runs]
    elapsed = time.perf_counter() - start
    command = "python benchmarks/reward_separation.py " + shlex.join(sys.argv[1:])
    out = REPO / "docs" / "results" / f"{args.name}.json"
    out.write_text(json.dumps({"command": command, "machine": machine(), "date": time.strftime("%Y-%m-%d"),
                               "seconds": round(elapsed), "records": records}, indent=1) + "\n")
    print(f"{'run':60s} {'success':>7s}  {'reward':22s} {'mean succ':>9s} {'mean fail':>9s} {'AUC':>5s}")
    for record in records:
        for name, r in ((name, r) for name, r in record.items() if isinstance(r, dict)):  # the scores, in order
            cells = [f"{v:9.2f}" if v is not None else "        -" for v in (r["mean_success"], r["mean_failure"])]
            auc_cell = f"{r['auc']:5.2f}" if r["auc"] is not None else "    -"
            print(f"{record['run'][-60:]:60s} {record['success_rate']:7.2f}  {name:22s} {' '.join(cells)} {auc_cell}")
    print(f"wrote {out} ({elapsed:.0f} s)")


if __name__ == "__main__":
    main()

"""What a run's critic believes against what its policies get: Q against Monte-Carlo returns per policy.

For a finished run (or one of its checkpoints), rolls out three deterministic policies on the run's
evaluation env: the BC policy (``bc``), the actor (``actor``) and, for runs with BC proposals, the
policy that acts and is evaluated (``proposals``: per state whichever of the two the critic rates
higher, the actor's less the model's ``margin`` as in ``predict``). For each it reports the success
rate, the run's own OT return (its demos, key states and reward scale), the critic's ``Q(s, a)`` of
the actions taken (min over heads), the discounted return those steps got to the episode's end and,
for the proposals, how often the choice between the two policies changes from one step to the next,
and how the per-step gap ``Q - MC`` goes with the distance ``||pi(s) - pi_bc(s)||`` between the two
proposals at the state (is the critic's error where the actor's action is far from BC's?). With
rewards <= 0 the gap ``Q - MC`` above 0 is overestimation (a lower bound: the critic also counts
what comes after the time limit). A critic that ranks the actor above BC while the actor's return is
the lower one is the cause of a dip, not the reward.

    python benchmarks/critic_probe.py RUN_DIR [RUN_DIR ...] --episodes 30 --name critic_probe

Writes docs/results/NAME.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from cost import machine  # noqa: E402 (benchmarks/ is the script's folder)

from koi_sb3.algorithm import KOIDDPG  # noqa: E402
from koi_sb3.buffers import discounted_returns  # noqa: E402
from koi_sb3.demos import load_demos  # noqa: E402
from koi_sb3.keystates import load_key_states  # noqa: E402
from koi_sb3.pipeline import build_reward_env, learner_inputs, make_task_env  # noqa: E402
from koi_sb3.run_dir import load_run_config  # noqa: E402

POLICIES = ("bc", "actor", "proposals")


def error_by_distance(errors: np.ndarray, distances: np.ndarray) -> dict[str, Any]:
    """How the critic's per-step error ``Q - MC`` (T,) goes with ``||pi(s) - pi_bc(s)||`` (T,) at the same states:
    their correlation, the least-squares slope, and the mean error in each quarter of the distances."""
    edges = np.quantile(distances, [0.25, 0.5, 0.75])
    quarter = np.searchsorted(edges, distances, side="right")
    spread = distances.std() > 0 and errors.std() > 0
    return {"distance": float(distances.mean()),
            "error_distance_corr": float(np.corrcoef(distances, errors)[0, 1]) if spread else 0.0,
            "error_distance_slope": float(np.polyfit(distances, errors, 1)[0]) if spread else 0.0,
            "distance_quartile_edges": [float(e) for e in edges],
            "error_by_distance_quarter": [float(errors[quarter == k].mean()) if (quarter == k).any() else None
                                          for k in range(4)]}


def probe(run_dir: Path, model_file: str, episodes: int) -> dict[str, Any]:
    """Per policy: success rate, OT return, mean Q of the actions taken, mean MC return, share of actor actions."""
    config = load_run_config(run_dir)
    demos = load_demos(Path(config.demos) if config.demos else run_dir / "demos.npz")
    scale = json.loads((run_dir / "checkpoints" / "state.json").read_text())["reward_scale"]
    model = KOIDDPG.load(run_dir / model_file, device="cpu")
    reward = build_reward_env(config, demos, load_key_states(run_dir / "keystates.json", demos), reward_scale=scale)
    inputs = learner_inputs(config)
    record: dict[str, Any] = {"run": str(run_dir), "model": model_file, "task": config.task, "episodes": episodes,
                              "margin": float(model.margin)}
    policies = POLICIES if model.bc_proposals else POLICIES[:2]
    for policy in policies:
        env = make_task_env(config, evaluation=True)
        success, ot_returns, q_means, mc_means, actor_share, switches = [], [], [], [], [], []
        step_errors, step_distances = [], []
        for _ in range(episodes):
            observation, _ = env.reset()
            states, q_values, chose_actor, distances, done = [], [], [], [], False
            info: dict[str, Any] = {}
            while not done:
                x = th.as_tensor(inputs(observation)[None], dtype=th.float32)
                with th.no_grad():
                    actor_action, bc_action = model.actor(x), model.bc_actor(x)
                    q_actor, q_bc = model._q(x, actor_action).item(), model._q(x, bc_action).item()
                # The proposals act as the run evaluates them: the actor's only where it beats BC's by the margin.
                use_actor = {"bc": False, "actor": True, "proposals": q_actor >= q_bc + model.margin}[policy]
                q_values.append(q_actor if use_actor else q_bc)
                chose_actor.append(use_actor)
                distances.append(float(th.linalg.vector_norm(actor_action - bc_action)))
                action = (actor_action if use_actor else bc_action).numpy()[0]
                observation, _, terminated, truncated, info = env.step(action)
                states.append(np.asarray(observation, dtype=np.float64))
                done = terminated or truncated
            rewards = reward.episode_rewards(np.stack(states))["rewards"]
            success.append(bool(info.get("is_success", info.get("success", False))))
            ot_returns.append(float(rewards.sum()))
            q_means.append(float(np.mean(q_values)))
            mc = discounted_returns(rewards, model.gamma)
            mc_means.append(float(mc.mean()))
            step_errors.append(np.asarray(q_values) - mc)
            step_distances.append(np.asarray(distances))
            actor_share.append(float(np.mean(chose_actor)))
            switches.append(float(np.mean(np.diff(np.asarray(chose_actor, dtype=int)) != 0)))
        env.close()
        record[policy] = {"success_rate": float(np.mean(success)), "ot_return": float(np.mean(ot_returns)),
                          "q": float(np.mean(q_means)), "mc_return": float(np.mean(mc_means)),
                          "overestimation": float(np.mean(q_means) - np.mean(mc_means)),
                          "actor_share": float(np.mean(actor_share)), "switch_rate": float(np.mean(switches)),
                          **error_by_distance(np.concatenate(step_errors), np.concatenate(step_distances))}
    reward.close()
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run directories")
    parser.add_argument("--model", default="final_model.zip", help="model file inside each run directory")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--name", default="critic_probe", help="results file name in docs/results/")
    args = parser.parse_args()
    for run in args.runs:
        if not (run / args.model).is_file():
            parser.error(f"{run / args.model} does not exist (--model names a file inside each run directory)")
    th.set_num_threads(1)
    start = time.perf_counter()
    records = [probe(run, args.model, args.episodes) for run in args.runs]
    elapsed = time.perf_counter() - start
    out = REPO / "docs" / "results" / f"{args.name}.json"
    command = "python benchmarks/critic_probe.py " + shlex.join(sys.argv[1:])
    out.write_text(json.dumps({"command": command, "machine": machine(), "date": time.strftime("%Y-%m-%d"),
                               "seconds": round(elapsed), "records": records}, indent=1) + "\n")
    print("| run | policy | success | OT return | Q of actions taken | MC return | Q - MC | actor's share | switches |")
    print("|---|---|---|---|---|---|---|---|---|")
    for record in records:
        for policy in POLICIES:
            if policy in record:
                r = record[policy]
                print(f"| {record['run']} | {policy} | {r['success_rate']:.2f} | {r['ot_return']:.2f} | {r['q']:.2f} | "
                      f"{r['mc_return']:.2f} | {r['overestimation']:+.2f} | {r['actor_share']:.2f} | "
                      f"{r['switch_rate']:.2f} |")
    print("\n| run | policy | distance of the two proposals | corr(Q - MC, distance) | slope | "
          "Q - MC by quarter of distance (nearest first) |")
    print("|---|---|---|---|---|---|")
    for record in records:
        for policy in POLICIES:
            if policy in record:
                r = record[policy]
                quarters = " / ".join("-" if e is None else f"{e:+.2f}" for e in r["error_by_distance_quarter"])
                print(f"| {record['run']} | {policy} | {r['distance']:.2f} | {r['error_distance_corr']:+.2f} | "
                      f"{r['error_distance_slope']:+.2f} | {quarters} |")
    print(f"wrote {out} ({elapsed:.0f} s)")


if __name__ == "__main__":
    main()

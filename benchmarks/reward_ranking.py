"""Does the OT reward rank rollouts by task progress? Raw against standardised features, KOI against ROT.

    python benchmarks/reward_ranking.py          # about 30 seconds

For each task, one scripted-expert demo and three rollouts from the same start:
"still" (the arm never moves), "first subgoal" (the expert until the first info flag
of the task turns true, then still) and "done" (the expert to the end). A useful reward
orders them still < first subgoal < done with clear gaps. Reported: the summed OT
reward of each rollout and the gap "done - still" relative to the spread of the
per-step rewards, for raw observations and for observations z-scored on the demo.
Writes docs/results/reward_ranking.json and prints a table last.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]
TASKS = ("drawer-open-v3", "bin-picking-v3", "door-open-v3")


def rollout(task: str, flag: str | None, move: bool, steps: int = 150) -> np.ndarray:
    from metaworld.policies import ENV_POLICY_MAP

    from koi_sb3.suites.metaworld.env import make_metaworld_env

    expert_class: Any = ENV_POLICY_MAP[task]  # a concrete policy class; the map's type names the abstract base
    env, expert = make_metaworld_env(task, max_steps=steps), expert_class()
    observation, _ = env.reset()
    states, holding = [], not move
    for _ in range(steps):
        action = np.zeros(4) if holding else np.clip(expert.get_action(observation), -1, 1)
        observation, _, _, _, info = env.step(action)
        states.append(observation)
        holding = holding or (flag is not None and info.get(flag, 0) > 0)
    return np.array(states)


def main() -> None:
    from koi_sb3.keystates import InfoFlagSemantic, compute_key_states
    from koi_sb3.ot.features import Standardizer
    from koi_sb3.ot.rewards import ot_rewards
    from koi_sb3.suites.metaworld import TASK_FLAGS
    from koi_sb3.suites.metaworld.env import record_expert_demo

    rows: list[dict[str, Any]] = []
    for task in TASKS:
        demo = record_expert_demo(task)
        assert demo is not None
        flags = TASK_FLAGS[task]
        keys = compute_key_states(demo, InfoFlagSemantic(flags), motion="flow")
        rollouts = {"still": rollout(task, None, move=False), "first subgoal": rollout(task, flags[0], move=True),
                    "done": rollout(task, None, move=True)}
        for features in ("raw", "standardized"):
            featurize = Standardizer.fit([demo.observations]) if features == "standardized" else (lambda x: x)
            for method, weights in (("ROT", None), ("KOI", keys.weights)):
                rewards = {name: ot_rewards(featurize(states), featurize(demo.observations), weights).rewards
                           for name, states in rollouts.items()}
                summed = {name: float(r.sum()) for name, r in rewards.items()}
                spread = float(np.std(np.concatenate(list(rewards.values()))))
                rows.append({"task": task, "features": features, "method": method, "summed": summed,
                             "ordered": summed["still"] < summed["first subgoal"] < summed["done"],
                             "gap_over_spread": (summed["done"] - summed["still"]) / max(spread, 1e-12)})
    out = REPO / "docs" / "results" / "reward_ranking.json"
    out.write_text(json.dumps({"command": "python benchmarks/reward_ranking.py",
                               "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                               "date": time.strftime("%Y-%m-%d"), "rows": rows}, indent=1) + "\n")
    print(f"{'task':18s} {'features':13s} {'method':6s} {'still':>9s} {'1st goal':>9s} {'done':>9s} "
          f"{'ordered':>8s} {'gap/spread':>10s}")
    for r in rows:
        s = r["summed"]
        print(f"{r['task']:18s} {r['features']:13s} {r['method']:6s} {s['still']:9.3f} {s['first subgoal']:9.3f} "
              f"{s['done']:9.3f} {r['ordered']!s:>8s} {r['gap_over_spread']:10.1f}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

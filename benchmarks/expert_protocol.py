"""The scripted experts under the paper protocol: demo lengths, and why demos are cut after success.

    python benchmarks/expert_protocol.py          # about 2 minutes on 2 cores

For each paper task: the demo `koi-sb3 train --protocol paper` records (variation 0,
action repeat 2, cut 10 agent steps after the first success), and the expert run
full-length (150 agent steps) on random task variations, as the public code's demos
are: how often it succeeds at some step, and how often it is still successful at the
last step (the success measure of evaluation), and the same held still from 5 steps after
its first success (what `demo_length=full` records where the expert drifts off). An expert
that drifts after success would teach the drift. Then, on random variations, whether the OT reward prefers the
expert doing the task to the demo's actions replayed open-loop (the demo's own path,
which fails elsewhere), with standardised or relative features.
Writes docs/results/expert_protocol.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]


def expert_episodes(task: str, episodes: int, seed: int, hold_after: int = 5) -> dict[str, float]:
    """The scripted expert's full-length episodes on ``episodes`` random variations: success at some step, at
    the last step, and at the last step when held still from ``hold_after`` steps after its first success
    (what ``demo_length=full`` records where the expert drifts off), on the same variations."""
    from koi_sb3.suites.metaworld.env import import_metaworld, make_metaworld_env, run_expert_episode

    def run(hold: int | None) -> list[Any]:
        env = make_metaworld_env(task, max_steps=150, task_variation=None, action_repeat=2, variation_seed=seed)
        expert: Any = import_metaworld().policies.ENV_POLICY_MAP[task]()
        return [run_expert_episode(env, expert, 150, render=False, hold_after=hold) for _ in range(episodes)]

    def at_last_step(demos: list[Any]) -> float:  # None: never successful
        return float(np.mean([demo is not None and bool(demo.infos["success"][-1]) for demo in demos]))

    free = run(None)
    return {"success_at_some_step": float(np.mean([demo is not None for demo in free])),
            "success_at_last_step": at_last_step(free), "success_at_last_step_held": at_last_step(run(hold_after))}


def reward_preference(task: str, episodes: int, seed: int) -> dict[str, float]:
    """On random variations: does the OT reward prefer the expert doing the task over replaying the demo's path?

    Per variation, two episodes: the scripted expert (succeeds) and the demo's actions replayed open-loop
    (follows the demo's own variation's path, fails elsewhere). Reported per OT feature choice: the
    fraction of variations where the expert's summed OT reward is the higher one.
    """
    from koi_sb3 import KOIRewardWrapper, compute_key_states
    from koi_sb3.keystates import InfoFlagSemantic
    from koi_sb3.ot.features import Featurizer, Standardizer
    from koi_sb3.suites.metaworld import TASK_FLAGS
    from koi_sb3.suites.metaworld.env import import_metaworld, make_metaworld_env, record_expert_demo
    from koi_sb3.suites.metaworld.features import RelativeMetaWorldFeatures

    demo = record_expert_demo(task, 0, max_steps=150, render=True, action_repeat=2)
    assert demo is not None
    keys = compute_key_states(demo, InfoFlagSemantic(TASK_FLAGS[task]), "flow")
    features: dict[str, Featurizer] = {"standardized": Standardizer.fit([demo.observations]),
                "relative": RelativeMetaWorldFeatures.fit([demo.observations])}
    expert: Any = import_metaworld().policies.ENV_POLICY_MAP[task]()
    result: dict[str, float] = {}
    for name, featurizer in features.items():
        wins = 0
        for episode in range(episodes):
            totals = []
            for replay in (False, True):
                env = KOIRewardWrapper(make_metaworld_env(task, max_steps=150, task_variation=None, action_repeat=2,
                                                          variation_seed=seed + episode), [demo], [keys.weights],
                                       featurizer=featurizer)
                observation, _ = env.reset()
                done, t, info = False, 0, dict[str, Any]()
                while not done:
                    action = demo.actions[min(t, demo.num_steps - 1)] if replay else \
                        np.clip(expert.get_action(observation), -1, 1)
                    observation, _, terminated, truncated, info = env.step(action)
                    done, t = terminated or truncated, t + 1
                totals.append(float(info["koi"]["raw_rewards"].sum()))
            wins += totals[0] > totals[1]
        result[f"expert_preferred_{name}"] = wins / episodes
    return result


def main() -> None:
    from koi_sb3.suites.metaworld.env import PAPER_TASKS, record_expert_demo

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--preference-episodes", type=int, default=10,
                        help="variations for the expert-against-replay reward check")
    args = parser.parse_args()
    results = []
    for task in PAPER_TASKS:
        demo = record_expert_demo(task, 0, max_steps=150, render=False, action_repeat=2)
        assert demo is not None, f"the {task} expert failed on variation 0"
        first = int(np.argmax(demo.infos["success"]))
        results.append({"task": task, "demo_steps": demo.num_steps, "first_success_step": first,
                        **expert_episodes(task, args.episodes, args.seed),
                        **reward_preference(task, args.preference_episodes, args.seed)})
    payload = {"command": "python benchmarks/expert_protocol.py", "machine": f"{platform.machine()}, "
               f"{os.cpu_count()} cores", "date": time.strftime("%Y-%m-%d"), "episodes": args.episodes,
               "results": results}
    out = REPO / "docs" / "results" / "expert_protocol.json"
    out.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"{'task':26s} demo steps  first success  success at some step  at the last step  "
          f"held still after success: at the last step  "
          f"OT prefers the expert to the replayed demo: standardized, relative")
    for r in results:
        print(f"{r['task']:26s} {r['demo_steps']:10d}  {r['first_success_step']:13d}  "
              f"{r['success_at_some_step']:20.2f}  {r['success_at_last_step']:16.2f}  "
              f"{r['success_at_last_step_held']:41.2f}  "
              f"{r['expert_preferred_standardized']:.2f}, {r['expert_preferred_relative']:.2f}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

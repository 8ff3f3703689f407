"""How often the scripted LIBERO experts succeed: every init state of each task, within the 200-step cap.

Each episode runs to the cap, so the table also says whether the goal still holds at the last step.

    python benchmarks/libero_experts.py     # about 6 minutes on 2 cores

Writes docs/results/libero_experts.json and prints a table (success rate, steps to success).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from cost import machine  # noqa: E402

from koi_sb3.suites.libero import LiberoEnv, expert_episode  # noqa: E402
from koi_sb3.suites.libero_experts import TASK_SPECS  # noqa: E402


def main() -> None:
    started = time.perf_counter()
    results = []
    for task in TASK_SPECS:
        env = LiberoEnv(task)
        steps, held = [], 0
        for init in range(len(env.init_states)):
            result = expert_episode(env, init, max_steps=200, success_margin=200)  # on to the cap after success
            success = None if result is None else result[0].infos["is_success"]
            steps.append(None if success is None else int(np.argmax(success)) + 1)
            held += int(success is not None and success[-1] == 1.0)
        env.close()
        done = [s for s in steps if s is not None]
        results.append({"task": task, "init_states": len(steps), "successes": len(done), "held_at_cap": held,
                        "steps_median": float(np.median(done)) if done else None,
                        "steps_max": max(done) if done else None, "steps": steps})
    record = {"machine": machine(), "command": "python benchmarks/libero_experts.py", "date": time.strftime("%Y-%m-%d"),
              "seconds": round(time.perf_counter() - started), "results": results}
    (REPO / "docs" / "results" / "libero_experts.json").write_text(json.dumps(record, indent=2) + "\n")
    print("| task | success (init states) | steps to success: median / max | goal holds at step 200 |")
    print("|---|---|---|---|")
    for row in results:
        successes = f"{row['successes']}/{row['init_states']}"
        holds = f"{row['held_at_cap']}/{row['init_states']}"
        print(f"| {row['task']} | {successes} | {row['steps_median']} / {row['steps_max']} | {holds} |")


if __name__ == "__main__":
    main()

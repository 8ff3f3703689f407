"""How much does the first episode's reward-scale rule depend on which episode came first?

The public code fixes a run's OT reward scale from its first episode alone: ``target / |OT sum|``
(``RewardScaler``; ``reward_scale_episodes=1``). For a finished run saved with
``keep_replay_buffer=true`` this reads the run's replay buffer, recovers each episode's unscaled
OT sum (stored reward / the run's scale), and reports, over the episodes played before
``learning_starts`` (BC's policy with exploration noise, the episodes that could have come first):

* the scale the first-episode rule would have given from each of them: min, median, max,
* the run's scale, the first episode's, and the median rule's over those episodes
  (``reward_scale_episodes`` = their count).

    python benchmarks/reward_scale_spread.py RUN_DIR [RUN_DIR ...] --name NAME

Results: docs/results/NAME.json with the machine; a table printed last. Reads files only.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from cost import machine  # (benchmarks/ is the script's folder)
from stable_baselines3.common.save_util import load_from_pkl

from koi_sb3.run_dir import load_run_config

REPO = Path(__file__).resolve().parents[1]


def episode_ot_sums(buffer: Any) -> np.ndarray:
    """Each finished episode's unscaled OT sum, in the order played, ``(E,)`` (one env, not wrapped)."""
    if buffer.n_envs != 1 or buffer.full:
        raise ValueError("needs a one-env buffer that has not wrapped around (its first episodes still stored)")
    ends = np.flatnonzero((buffer.dones[:buffer.pos, 0] + buffer.timeouts[:buffer.pos, 0]) > 0) + 1
    starts = np.r_[0, ends[:-1]]
    raw = buffer.rewards[:buffer.pos, 0].astype(np.float64) / buffer.reward_scale
    return np.array([raw[s:e].sum() for s, e in zip(starts, ends, strict=True)])


def spread(run_dir: Path) -> dict[str, Any]:
    config = load_run_config(run_dir)
    buffer = load_from_pkl(run_dir / "checkpoints" / "latest_replay_buffer.pkl")
    sums = episode_ot_sums(buffer)
    steps = config.max_episode_steps or 0
    seed_phase = sums[:max(1, config.learning_starts // steps)] if steps else sums[:1]
    rule = config.reward_target / np.abs(seed_phase)
    return {"run": str(run_dir), "task": config.task, "seed": config.seed,
            "reward_scale_episodes": config.reward_scale_episodes, "run_scale": float(buffer.reward_scale),
            "seed_phase_episodes": len(seed_phase), "first_episode_rule": float(rule[0]),
            "median_rule": float(config.reward_target / np.median(np.abs(seed_phase))),
            "rule_min": float(rule.min()), "rule_median": float(np.median(rule)), "rule_max": float(rule.max()),
            "rule_max_over_min": float(rule.max() / rule.min())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="finished run directories with keep_replay_buffer")
    parser.add_argument("--name", default="reward_scale_spread", help="results file name in docs/results/")
    args = parser.parse_args()
    start = time.perf_counter()
    records = [spread(run) for run in args.runs]
    command = "python benchmarks/reward_scale_spread.py " + shlex.join(sys.argv[1:])
    out = REPO / "docs" / "results" / f"{args.name}.json"
    out.write_text(json.dumps({"command": command, "machine": machine(), "date": time.strftime("%Y-%m-%d"),
                               "records": records}, indent=1) + "\n")
    print(f"{'run':48s} {'scale':>7s} {'1st ep':>7s} {'median':>7s}  first-episode rule over the seed phase")
    for r in records:
        print(f"{r['run'][-48:]:48s} {r['run_scale']:7.1f} {r['first_episode_rule']:7.1f} {r['median_rule']:7.1f}  "
              f"min {r['rule_min']:.1f} median {r['rule_median']:.1f} max {r['rule_max']:.1f} "
              f"({r['rule_max_over_min']:.0f}x, {r['seed_phase_episodes']} episodes)")
    print(f"wrote {out} ({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()

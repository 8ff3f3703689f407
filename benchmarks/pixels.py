"""What pixel observations cost, measured side by side in one run.

    python benchmarks/pixels.py                 # about 5 minutes on 2 idle cores
    python benchmarks/pixels.py --device cuda   # the training part on a GPU (the same code)

1. Env throughput: the bare pixel env (Meta-World drawer-open, 84x84 frames, a stack of 3,
   action repeat 2) against the same env without rendering, agent steps/s.
2. Training throughput: `KOIDDPG("CnnPolicy")` on that env with the learner's OT reward
   (target encoder refreshed every 10,000 steps), batch 256, an update every 2 env steps, one
   torch thread, against the bare pixel env: env steps/s over the same window after the seed steps.
3. Replay memory: the frame-once buffer (`FrameStackReplayBuffer`) against SB3's layout
   (whole stacked `obs` and `next_obs` per step) for 150,000 steps: the bytes of their arrays,
   and the peak resident memory of a process that fills the frame-once one.

Writes docs/results/pixels.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from cost import machine, speed_flags  # noqa: E402

from koi_sb3.choices import ObservationMode  # noqa: E402
from koi_sb3.runs.config import TrainConfig  # noqa: E402
from koi_sb3.suites import get_suite  # noqa: E402


def env_steps_per_second(obs: ObservationMode, steps: int) -> float:
    env = get_suite("metaworld").make_env(TrainConfig(task="drawer-open-v3", obs=obs))
    env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def training(steps: int, learning_starts: int, device: str) -> dict[str, Any]:
    """Train KOIDDPG on pixels in this process; steps/s after the seed steps."""
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    from koi_sb3.learner.algorithm import KOIDDPG
    from koi_sb3.runs.pipeline import build_learned_reward, key_states_for, observation_demos
    from koi_sb3.suites.metaworld.env import record_expert_demo

    th.set_num_threads(1)
    config = TrainConfig(task="drawer-open-v3", obs="pixels", method="rot")
    env = get_suite("metaworld").make_env(config)
    demo = record_expert_demo("drawer-open-v3", action_repeat=2)
    assert demo is not None
    key_states = key_states_for(config, [demo])
    reward = build_learned_reward(config, [demo], key_states, env.observation_space)
    model = KOIDDPG("CnnPolicy", env, demos=observation_demos(config, [demo], env.observation_space),
                    learned_reward=reward, learning_starts=learning_starts, seed=0, device=device,
                    diagnostics_every=0)
    model.pretrain_bc(10, batch_size=256)

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.start: float | None = None

        def _on_step(self) -> bool:
            if self.start is None and self.num_timesteps > learning_starts:
                self.start = time.perf_counter()
            return True

    clock = Clock()
    model.learn(steps, callback=clock)
    assert clock.start is not None
    rate = (steps - learning_starts) / (time.perf_counter() - clock.start)
    env.close()
    return {"train_steps_per_second": rate, "device": str(model.device),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def fill_buffer(steps: int) -> dict[str, Any]:
    """Fill a frame-once buffer with ``steps`` transitions of 84x84 stacks; its bytes and this process's peak RSS."""
    from gymnasium import spaces

    from koi_sb3.learner.pixel_buffer import FrameStackReplayBuffer

    space = spaces.Box(0, 255, (9, 84, 84), dtype=np.uint8)
    buffer = FrameStackReplayBuffer(steps, space, spaces.Box(-1, 1, (4,)), info_key=None)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (151, 3, 84, 84), dtype=np.uint8)
    stack = np.concatenate([frames[0]] * 3)[None]
    for t in range(steps):
        step = t % 150
        next_stack = np.concatenate([stack[0, 3:], frames[step + 1]])[None]
        done = step == 149
        buffer.add(stack, next_stack, np.zeros((1, 4)), np.zeros(1), np.array([done]), [{}])
        for episode in buffer.pop_finished_episodes():
            buffer.write_episode_rewards(episode, np.zeros(len(episode.rows)))
        stack = np.concatenate([frames[0]] * 3)[None] if done else next_stack
    return {"buffer_bytes": buffer.nbytes, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def in_subprocess(function: str, *args: Any) -> dict[str, Any]:
    code = (f"import json, sys; sys.path.insert(0, {str(REPO / 'benchmarks')!r}); import pixels; "
            f"print(json.dumps(pixels.{function}(*{args!r})))")
    output = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=REPO)
    return json.loads(output.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env-steps", type=int, default=600)
    parser.add_argument("--train-steps", type=int, default=1600)
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--buffer-steps", type=int, default=150_000)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "pixels.json")
    args = parser.parse_args()
    started = time.perf_counter()
    state_rate = env_steps_per_second("state", args.env_steps)
    pixel_rate = env_steps_per_second("pixels", args.env_steps)
    trained = in_subprocess("training", args.train_steps, args.learning_starts, args.device)
    filled = in_subprocess("fill_buffer", args.buffer_steps)
    sb3_layout = args.buffer_steps * 2 * 9 * 84 * 84  # obs and next_obs, whole stacks, uint8
    flags = speed_flags()
    result: dict[str, Any] = {
        "machine": machine(), "cpu_flags": flags, "command": "python benchmarks/pixels.py " + shlex.join(sys.argv[1:]),
        "date": time.strftime("%Y-%m-%d"), "seconds": round(time.perf_counter() - started),
        "env_steps_per_second": {"state": state_rate, "pixels": pixel_rate},
        "training": {**trained, "bare_pixel_env_steps_per_second": pixel_rate,
                     "ratio_to_bare_env": trained["train_steps_per_second"] / pixel_rate,
                     "window_steps": args.train_steps - args.learning_starts},
        "buffer": {"steps": args.buffer_steps, "frame_once_gb": filled["buffer_bytes"] / 1e9,
                   "sb3_layout_gb": sb3_layout / 1e9, "ratio": sb3_layout / filled["buffer_bytes"],
                   "fill_process_peak_rss_gb": filled["peak_rss_mb"] / 1024},
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"| measure | value |\n|---|---|\n"
          f"| env steps/s, state / pixels | {state_rate:.0f} / {pixel_rate:.0f} |\n"
          f"| pixel training steps/s ({trained['device']}) / bare pixel env | "
          f"{trained['train_steps_per_second']:.1f} / {pixel_rate:.0f} |\n"
          f"| replay for {args.buffer_steps} steps: frame-once / SB3 layout | "
          f"{result['buffer']['frame_once_gb']:.2f} GB / {result['buffer']['sb3_layout_gb']:.1f} GB |\n"
          f"| peak RSS filling the frame-once buffer | {result['buffer']['fill_process_peak_rss_gb']:.2f} GB |\n"
          f"| training process peak RSS | {trained['peak_rss_mb'] / 1024:.2f} GB |")


if __name__ == "__main__":
    main()

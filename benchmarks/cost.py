"""What our code costs, measured side by side in one run (ratios, not absolute times).

    python benchmarks/cost.py                  # about 6 minutes on 2 cores
    python benchmarks/cost.py --training-only  # part 3 only, at 256 and 1024 units (bf16 beside fp32)
    python benchmarks/cost.py --rewards-only   # part 4 only; writes docs/results/cost_rewards.json

1. OT reward of one episode, T in {100, 150, 300, 500}, 1 and 5 demos of 100 states:
   `best_demo_rewards` against a loop of `ot.sinkhorn` calls on the same cost matrices
   (the public code's way): median time, ratio, largest reward difference.
2. Env throughput: bare Meta-World drawer-open steps/s against the same env under
   `KOIRewardWrapper` (end-of-episode OT included), alternating episodes.
   The same with an 84x84 render per step (what a pixel pipeline pays).
3. Training throughput: `KOIDDPG` with the `paper` learner (the public code's: Q-filtered BC term, on and
   off) against SB3's `DDPG` with
   the same network, n-step buffer, batch, update rate and wrapped env, each in its own
   process (one torch thread), alternating; env steps/s and peak resident memory; and `KOIDDPG`
   with bf16 autocast (`precision="bf16"`) against the same fp32 DDPG.
4. Every reward family of `koi_sb3.ot.families` on one episode of T = 150 against 1 and 5 demos of
   150 states (39 features, KOI's marginal where the family takes one), alternating with `ot`:
   median time and the ratio to `ot`'s.

Writes docs/results/cost.json and prints a table last.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from koi_sb3.learner.precision import native_bf16
from koi_sb3.ot.episode import EpisodeRewards
from koi_sb3.runs.run_dir import cpu_record, describe_cpu

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]


def machine() -> str:
    """This machine for a results file: architecture, cores, the CPU (:func:`koi_sb3.runs.run_dir.describe_cpu`),
    Python."""
    cpu = describe_cpu(cpu_record())
    return f"{platform.machine()}, {os.cpu_count()} cores ({cpu}), Python {platform.python_version()}"


def speed_flags() -> list[str]:
    """The CPU flags that decide torch's fast paths here (AVX2/AVX-512, BF16, AMX, VNNI) this machine has."""
    return cpu_record()["speed_flags"]


def time_call(function: Any, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def reference_loop(agent: np.ndarray, experts: list[np.ndarray], weights: list[np.ndarray]) -> np.ndarray:
    """The public code's way: one cost matrix and one `ot.sinkhorn` call per demo, keep the best."""
    import ot

    from koi_sb3.ot.rewards import cosine_cost

    steps = len(agent)
    summed = []
    for expert, nu in zip(experts, weights, strict=True):
        cost = cosine_cost(agent, expert)
        plan = ot.sinkhorn(np.full(steps, 1 / steps), nu, cost, 0.01, numItermax=100, stopThr=1e-9, warn=False)
        summed.append(-(plan * cost).sum(axis=1))
    return summed[int(np.argmax([s.sum() for s in summed]))]


def ours(agent: np.ndarray, experts: list[np.ndarray], weights: list[np.ndarray]) -> np.ndarray:
    from koi_sb3.ot.rewards import best_demo_rewards

    return best_demo_rewards(agent, experts, weights).rewards


def bench_ot() -> list[dict[str, Any]]:
    from koi_sb3.keystates import koi_weights

    rng = np.random.default_rng(0)
    rows = []
    for steps in (100, 150, 300, 500):
        for num_demos in (1, 5):
            agent = rng.normal(size=(steps, 39))
            experts = [agent[rng.integers(0, steps, 100)] + rng.normal(scale=0.3, size=(100, 39))
                       for _ in range(num_demos)]
            weights = [koi_weights(100, (40, 99), (20, 70)) for _ in range(num_demos)]
            reference_call = partial(reference_loop, agent, experts, weights)
            our_call = partial(ours, agent, experts, weights)
            difference = float(np.abs(reference_call() - our_call()).max())
            reference_time, our_time = 0.0, 0.0
            for _ in range(3):  # alternate so that both see the same machine load
                reference_time += time_call(reference_call, 10)
                our_time += time_call(our_call, 10)
            rows.append({"T": steps, "demos": num_demos, "loop_ms": reference_time / 3 * 1e3,
                         "ours_ms": our_time / 3 * 1e3, "speedup": reference_time / our_time,
                         "max_reward_difference": difference})
    return rows


def bench_families(steps: int = 150) -> list[dict[str, Any]]:
    """Each reward family's time for one episode against ``ot``'s, alternating, the rewarders built beforehand."""
    from koi_sb3.keystates import koi_weights
    from koi_sb3.ot.families import MARGINAL_REWARDS, REWARDS, make_rewarder

    rng = np.random.default_rng(0)
    rows = []
    for num_demos in (1, 5):
        agent = rng.normal(size=(steps, 39))
        experts = [agent + rng.normal(scale=0.3, size=(steps, 39)) for _ in range(num_demos)]
        weights = [koi_weights(steps, (60, 149), (30, 100)) for _ in range(num_demos)]
        rewarders = {name: make_rewarder(name, experts, weights if name in MARGINAL_REWARDS else None)
                     for name in REWARDS}
        for rewarder in rewarders.values():
            rewarder(agent)  # compiles the numba recursions before any timing
        times = dict.fromkeys(rewarders, 0.0)
        for _ in range(3):
            for name, rewarder in rewarders.items():
                times[name] += time_call(partial(rewarder, agent), 10)
        for name in rewarders:
            rows.append({"reward": name, "T": steps, "demos": num_demos, "ms": times[name] / 3 * 1e3,
                         "ratio": times[name] / times["ot"]})
    return rows


def bench_wrapper(episodes: int = 20, render: bool = False) -> dict[str, Any]:
    """Steps/s of the bare env and of the wrapped one, alternating episodes of the same actions.

    Also times the end-of-episode OT inside the wrapped episodes (cold caches included), so that
    the overhead can be read as that time over the bare episode's, which varies less than the ratio.
    """
    from koi_sb3.envs.wrapper import KOIRewardWrapper
    from koi_sb3.keystates import InfoFlagSemantic, compute_key_states
    from koi_sb3.ot.features import Standardizer
    from koi_sb3.suites.metaworld.env import make_metaworld_env, record_expert_demo

    demo = record_expert_demo("drawer-open-v3", render=False)
    assert demo is not None
    keys = compute_key_states(demo, InfoFlagSemantic(("near_object", "success")), motion="state")
    bare = make_metaworld_env("drawer-open-v3", max_steps=150, render=render)
    wrapped = KOIRewardWrapper(make_metaworld_env("drawer-open-v3", max_steps=150, render=render), [demo],
                               [keys.weights], featurizer=Standardizer.fit([demo.observations]))
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(150, 4))
    ot_times: list[float] = []
    episode_rewards = wrapped.episode_rewards

    def timed_episode_rewards(observations: np.ndarray) -> EpisodeRewards:
        start = time.perf_counter()
        result = episode_rewards(observations)
        ot_times.append(time.perf_counter() - start)
        return result

    wrapped.episode_rewards = timed_episode_rewards  # type: ignore[method-assign]

    def episode(env: Any) -> float:
        env.reset()
        start = time.perf_counter()
        for action in actions:
            env.step(action)
            if render:
                env.render()
        return time.perf_counter() - start

    bare_times, wrapped_times = [], []
    for _ in range(episodes):
        bare_times.append(episode(bare))
        wrapped_times.append(episode(wrapped))
    bare.close()  # rendering contexts go before the interpreter's exit tears EGL down
    wrapped.close()
    bare_rate, wrapped_rate = 150 / np.median(bare_times), 150 / np.median(wrapped_times)
    return {"render": render, "bare_steps_per_s": bare_rate, "wrapped_steps_per_s": wrapped_rate,
            "overhead": bare_rate / wrapped_rate - 1.0, "bare_ms_per_episode": float(np.median(bare_times) * 1e3),
            "ot_ms_per_episode": float(np.median(ot_times) * 1e3),
            "ot_share_of_bare_episode": float(np.median(ot_times) / np.median(bare_times))}


TRAIN_SNIPPET = """
import os, resource, sys, time, json
os.environ.setdefault("MUJOCO_GL", "egl")
import torch; torch.set_num_threads(1)
from stable_baselines3 import DDPG
from stable_baselines3.common.noise import NormalActionNoise
import numpy as np
from koi_sb3 import KOIDDPG, KOIRewardWrapper, Standardizer
from koi_sb3.suites.metaworld.env import make_metaworld_env, record_expert_demo
algorithm, steps, width = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
demo = record_expert_demo("drawer-open-v3", render=False)
env = KOIRewardWrapper(make_metaworld_env("drawer-open-v3", max_steps=150), [demo],
                       featurizer=Standardizer.fit([demo.observations]))
common = dict(learning_rate=1e-4, buffer_size=150_000, learning_starts=500, batch_size=256, tau=0.01,
              gamma=0.99, train_freq=2, seed=0, policy_kwargs={"net_arch": [width, width], "n_critics": 2})
if algorithm == "ddpg":
    model = DDPG("MlpPolicy", env, n_steps=3, action_noise=NormalActionNoise(np.zeros(4), 0.1 * np.ones(4)),
                 **common)
elif algorithm in ("koiddpg", "koiddpg_bf16"):
    model = KOIDDPG("MlpPolicy", env, demos=[demo], learner="paper", n_steps=3, bc_weight_mode="qfilter",
                    precision="bf16" if algorithm == "koiddpg_bf16" else "fp32", **common)
    model.pretrain_bc(steps=10)
else:  # the episode-aware buffer alone: regulariser off, DDPG's a = pi(s) in the actor loss
    model = KOIDDPG("MlpPolicy", env, demos=[demo], learner="paper", n_steps=3, bc_weight_mode="off", **common)
model.learn(500)  # warm-up: fill the buffer past learning_starts
start = time.perf_counter()
model.learn(steps, reset_num_timesteps=False)
elapsed = time.perf_counter() - start
print(json.dumps({"steps_per_s": steps / elapsed,
                  "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def bench_training(steps: int = 3000, repeats: int = 3, width: int = 256) -> dict[str, Any]:
    results: dict[str, list[dict[str, float]]] = {"ddpg": [], "koiddpg": [], "koiddpg_regulariser_off": [],
                                                  "koiddpg_bf16": []}
    for _ in range(repeats):
        for algorithm in results:
            output = subprocess.run([sys.executable, "-c", TRAIN_SNIPPET, algorithm, str(steps), str(width)],
                                    check=True, capture_output=True, text=True, cwd=REPO).stdout
            results[algorithm].append(json.loads(output.strip().splitlines()[-1]))
    summary: dict[str, Any] = {name: {"steps_per_s": float(np.median([r["steps_per_s"] for r in runs])),
                      "peak_rss_mib": float(max(r["peak_rss_mib"] for r in runs))} for name, runs in results.items()}
    summary["wall_time_ratio"] = summary["ddpg"]["steps_per_s"] / summary["koiddpg"]["steps_per_s"]
    summary["wall_time_ratio_regulariser_off"] = (summary["ddpg"]["steps_per_s"]
                                                  / summary["koiddpg_regulariser_off"]["steps_per_s"])
    summary["bf16_speedup_over_ddpg_fp32"] = summary["koiddpg_bf16"]["steps_per_s"] / summary["ddpg"]["steps_per_s"]
    summary["width"] = width
    return summary


def print_training(training: dict[str, Any]) -> None:
    print(f"training env steps/s, {training['width']}-unit layers: DDPG {training['ddpg']['steps_per_s']:.1f}, "
          f"KOIDDPG {training['koiddpg']['steps_per_s']:.1f}, wall-time ratio {training['wall_time_ratio']:.2f} "
          f"(regulariser off: {training['wall_time_ratio_regulariser_off']:.2f}); KOIDDPG bf16 "
          f"{training['koiddpg_bf16']['steps_per_s']:.1f}, {training['bf16_speedup_over_ddpg_fp32']:.2f}x DDPG fp32 "
          f"(bf16 native here: {native_bf16('cpu')}); peak RSS DDPG {training['ddpg']['peak_rss_mib']:.0f} MiB, "
          f"KOIDDPG {training['koiddpg']['peak_rss_mib']:.0f} MiB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rewards-only", action="store_true",
                        help="only part 4, the reward families; writes docs/results/cost_rewards.json")
    parser.add_argument("--training-only", action="store_true",
                        help="only part 3, at 256- and 1024-unit layers; writes docs/results/cost_training.json")
    args = parser.parse_args()
    start = time.time()
    if args.rewards_only:
        families = bench_families()
        out = REPO / "docs" / "results" / "cost_rewards.json"
        out.write_text(json.dumps({"command": "python benchmarks/cost.py --rewards-only", "machine": machine(),
                                   "date": time.strftime("%Y-%m-%d"), "wall_seconds": round(time.time() - start),
                                   "families": families}, indent=1) + "\n")
        print_families(families)
        print(f"wrote {out}")
        return
    if args.training_only:
        runs = [bench_training(steps=2000, repeats=2), bench_training(steps=600, repeats=2, width=1024)]
        flags = speed_flags()
        out = REPO / "docs" / "results" / "cost_training.json"
        out.write_text(json.dumps({"command": "python benchmarks/cost.py --training-only", "machine": machine(),
                                   "cpu_flags": flags, "date": time.strftime("%Y-%m-%d"),
                                   "wall_seconds": round(time.time() - start), "training": runs}, indent=1) + "\n")
        for training in runs:
            print_training(training)
        print(f"wrote {out}")
        return
    ot_rows = bench_ot()
    wrapper = bench_wrapper()
    wrapper_rendering = bench_wrapper(episodes=6, render=True)
    training = bench_training()
    families = bench_families()
    payload = {
        "command": "python benchmarks/cost.py",
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d"), "wall_seconds": round(time.time() - start),
        "ot": ot_rows, "wrapper": wrapper, "wrapper_rendering": wrapper_rendering, "training": training,
        "families": families, "peak_rss_of_this_process_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    out = REPO / "docs" / "results" / "cost.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(payload, indent=1) + "\n")

    print(f"\n{'T':>4} {'demos':>5} {'loop ms':>8} {'ours ms':>8} {'speedup':>7} {'max |dr|':>9}")
    for row in ot_rows:
        print(f"{row['T']:>4} {row['demos']:>5} {row['loop_ms']:8.2f} {row['ours_ms']:8.2f} {row['speedup']:7.2f} "
              f"{row['max_reward_difference']:9.1e}")
    for row in (wrapper, wrapper_rendering):
        print(f"env steps/s{' (rendering 84x84)' if row['render'] else ''}: bare {row['bare_steps_per_s']:.0f}, "
              f"wrapped {row['wrapped_steps_per_s']:.0f}, overhead {row['overhead']:.1%} "
              f"(OT {row['ot_ms_per_episode']:.2f} ms per episode, "
              f"{row['ot_share_of_bare_episode']:.1%} of a bare one)")
    print_training(training)
    print_families(families)
    print(f"wrote {out}")


def print_families(families: list[dict[str, Any]]) -> None:
    for row in families:
        print(f"{row['reward']:>12} T={row['T']} demos={row['demos']}: {row['ms']:.2f} ms, {row['ratio']:.2f}x ot")


if __name__ == "__main__":
    main()

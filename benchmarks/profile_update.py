"""Where the time of one training step goes, fp32 against bf16, beside a minimal plain-torch update.

    python benchmarks/profile_update.py                 # the learner `koi-sb3 train` builds, 256-unit layers
    python benchmarks/profile_update.py --width 1024    # the paper's layers
    python benchmarks/profile_update.py --learner class-defaults   # KOIDDPG's defaults on the 39 values

On Meta-World drawer-open state observations (batch 256, two Q heads, the Q-filtered BC term) it
times, per update: the whole update, and inside it the matrix products, the optimiser steps and
everything else (torch.profiler's self CPU time by operator), and the replay sampling; per env
step: the simulator, the policy's inference and the episode-end OT reward (spread over the
episode's steps). ``--learner train`` (the default) profiles the model `koi-sb3 train` builds
from `TrainConfig`'s defaults (relative policy inputs, BC proposals, a LayerNorm critic, half of
each batch from the demo); ``class-defaults`` profiles `KOIDDPG`'s constructor defaults on the
39-value observations. The plain-torch reference is plain MLPs of the same
widths on the same inputs with a DDPG update and nothing else: the floor the library's update is
measured against. fp32 and bf16 alternate in one process, so their ratio is measured under the
same load. Writes docs/results/profile_update_WIDTH.json (``class-defaults``) or
profile_update_train_WIDTH.json (or NAME.json with ``--name``) and prints a table
(``python benchmarks/report.py NAME`` prints it again).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from cost import machine, speed_flags, time_call  # noqa: E402 (benchmarks/ is the script's folder)
from torch import nn  # noqa: E402

from koi_sb3.learner.precision import autocast  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def median_ms(function: Any, repeats: int) -> float:
    return time_call(function, repeats) * 1e3


def profile_shares(function: Any, repeats: int) -> dict[str, float]:
    """Self CPU time per call (ms) of matrix products, the optimiser steps and all other operators.

    An operator counts as the optimiser's when it runs inside ``Optimizer.step`` (torch.profiler's
    record_function range); matrix products are ``mm``/``addmm``/``bmm`` wherever they run.
    """
    from torch.profiler import ProfilerActivity, profile

    function()
    with profile(activities=[ProfilerActivity.CPU]) as profiler:
        for _ in range(repeats):
            function()
    shares = {"matmul": 0.0, "optimizer": 0.0, "other_ops": 0.0}
    for event in profiler.events():
        if not event.name.startswith("aten::"):
            continue
        parent, in_optimizer = event.cpu_parent, False
        while parent is not None and not in_optimizer:
            in_optimizer = parent.name.startswith("Optimizer.step")
            parent = parent.cpu_parent
        bucket = ("optimizer" if in_optimizer else
                  "matmul" if event.name in ("aten::mm", "aten::addmm", "aten::bmm") else "other_ops")
        shares[bucket] += event.self_cpu_time_total / 1e3 / repeats
    return shares


def build(learner: str, width: int, precision: str) -> tuple[Any, Any, Any]:
    """``(model, learner_env, reward_env)``: the model acts on ``learner_env``; ``reward_env`` is the
    :class:`KOIRewardWrapper` (full observations) whose steps and OT reward are timed."""
    if learner == "train":
        return build_train_learner(width, precision)
    from koi_sb3 import KOIDDPG, KOIRewardWrapper
    from koi_sb3.suites.metaworld.env import make_metaworld_env, record_expert_demo
    from koi_sb3.suites.metaworld.features import RelativeMetaWorldFeatures

    demo = record_expert_demo("drawer-open-v3", render=False, action_repeat=2)
    assert demo is not None
    env = KOIRewardWrapper(make_metaworld_env("drawer-open-v3", task_variation=None, action_repeat=2), [demo],
                           featurizer=RelativeMetaWorldFeatures.fit([demo.observations]))
    model = KOIDDPG("MlpPolicy", env, demos=[demo], learner="paper", learning_starts=1000, batch_size=256, seed=0,
                    precision=precision, net_arch=(width, width))
    model.pretrain_bc(steps=10)
    model.learn(1200)  # fills the buffer past learning_starts
    return model, env, env


def build_train_learner(width: int, precision: str) -> tuple[Any, Any, Any]:
    """The model of `koi-sb3 train --task drawer-open-v3 --set net_arch=[WIDTH,WIDTH]`, 1,000 seed steps."""
    import tempfile

    from koi_sb3.runs.config import TrainConfig
    from koi_sb3.runs.pipeline import build_model, build_reward_env, collect_demos, key_states_for, learner_env

    # learning_starts only decides when updates begin: 1,000 fill the buffer sooner than the preset's 6,000.
    config = TrainConfig(task="drawer-open-v3", seed=0,
                         learner_kwargs={"net_arch": (width, width), "precision": precision, "learning_starts": 1000})
    with tempfile.TemporaryDirectory() as folder:
        demos = collect_demos(config, Path(folder) / "demos.npz")
    key_states = key_states_for(config, demos)
    reward_env = build_reward_env(config, demos, key_states)
    env = learner_env(config, reward_env)
    model = build_model(config, env, demos, key_states)
    model.pretrain_bc(steps=10)
    model.learn(1200)
    return model, env, reward_env


class PlainDDPG:
    """The same actor, twin critics and batch as KOIDDPG, with nothing but a DDPG update."""

    def __init__(self, obs_dim: int, act_dim: int, width: int) -> None:
        def mlp(inputs: int, outputs: int, tanh: bool) -> nn.Sequential:
            layers: list[nn.Module] = [nn.Linear(inputs, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                                       nn.Linear(width, outputs)]
            return nn.Sequential(*layers, *([nn.Tanh()] if tanh else []))

        self.actor, self.actor_target = mlp(obs_dim, act_dim, True), mlp(obs_dim, act_dim, True)
        self.critics = nn.ModuleList([mlp(obs_dim + act_dim, 1, False) for _ in range(2)])
        self.critic_targets = nn.ModuleList([mlp(obs_dim + act_dim, 1, False) for _ in range(2)])
        self.actor_optimizer = th.optim.Adam(self.actor.parameters(), lr=1e-4, fused=True)
        self.critic_optimizer = th.optim.Adam(self.critics.parameters(), lr=1e-4, fused=True)
        rng = np.random.default_rng(0)
        self.data = [th.as_tensor(rng.normal(size=shape), dtype=th.float32) for shape in
                     ((256, obs_dim), (256, act_dim), (256, 1), (256, obs_dim))]

    def update(self, precision: str) -> None:
        obs, actions, rewards, next_obs = self.data
        device = th.device("cpu")
        with th.no_grad(), autocast(device, precision):
            next_input = th.cat([next_obs, self.actor_target(next_obs)], dim=1)
            target = rewards + 0.99 * th.min(*[q(next_input) for q in self.critic_targets]).float()
        with autocast(device, precision):
            values = [q(th.cat([obs, actions], dim=1)).float() for q in self.critics]
        critic_loss = sum(nn.functional.mse_loss(v, target) for v in values)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()  # type: ignore[union-attr]
        self.critic_optimizer.step()
        with autocast(device, precision):
            actor_loss = -self.critics[0](th.cat([obs, self.actor(obs)], dim=1)).float().mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()
        with th.no_grad():
            for target_net, net in ((self.actor_target, self.actor), (self.critic_targets, self.critics)):
                for p_target, p in zip(target_net.parameters(), net.parameters(), strict=True):
                    p_target.lerp_(p, 0.01)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=60)
    parser.add_argument("--learner", choices=("train", "class-defaults"), default="train",
                        help="the model `koi-sb3 train` builds, or KOIDDPG's constructor defaults")
    parser.add_argument("--name", default="", help="results file name in docs/results (default: by learner and width)")
    args = parser.parse_args()
    th.set_num_threads(1)
    model, env, reward_env = build(args.learner, args.width, "fp32")
    plain = PlainDDPG(int(np.prod(model.observation_space.shape)), 4, args.width)
    observation = env.reset()[0]
    rows: dict[str, dict[str, float]] = {}
    for _ in range(2):  # alternate fp32 and bf16 twice under the same load; keep the faster of each
        for precision in ("fp32", "bf16"):
            model.resolved_precision = precision
            update = median_ms(lambda: model.train(gradient_steps=1, batch_size=256), args.repeats)
            shares = profile_shares(lambda: model.train(gradient_steps=1, batch_size=256), args.repeats // 2)
            reference = median_ms(lambda p=precision: plain.update(p), args.repeats)
            row = {"update_ms": update, **{f"{k}_ms": v for k, v in shares.items()}, "plain_torch_update_ms": reference}
            previous = rows.get(precision)
            if previous is None or update < previous["update_ms"]:
                rows[precision] = row
    assert model.replay_buffer is not None
    sampling = median_ms(lambda: model.replay_buffer.samples_at(*model.replay_buffer.sample_slots(256)),
                         args.repeats)

    def env_step() -> None:
        _, _, terminated, truncated, _ = reward_env.step(reward_env.action_space.sample())
        if terminated or truncated:
            reward_env.reset()

    reward_env.reset()
    env_step_ms = median_ms(env_step, 300)
    inference = median_ms(lambda: model.predict(observation, deterministic=False), 300)
    episode = [reward_env.reset()[0]] + [reward_env.step(reward_env.action_space.sample())[0] for _ in range(140)]
    ot_episode = median_ms(lambda: reward_env.episode_rewards(np.asarray(episode)), 20)
    flags = speed_flags()
    payload = {
        "command": f"python benchmarks/profile_update.py --width {args.width} --learner {args.learner}"
                   + (f" --name {args.name}" if args.name else ""),
        "learner": args.learner, "machine": machine(), "cpu_flags": flags, "torch": th.__version__, "threads": 1,
        "width": args.width,
        "date": time.strftime("%Y-%m-%d"), "per_update": rows,
        "bf16_speedup_update": rows["fp32"]["update_ms"] / rows["bf16"]["update_ms"],
        "bf16_speedup_plain_torch": rows["fp32"]["plain_torch_update_ms"] / rows["bf16"]["plain_torch_update_ms"],
        "per_env_step_ms": {"replay_sampling_per_update": sampling, "env_step": env_step_ms,
                            "policy_inference": inference, "ot_reward_per_step": ot_episode / len(episode)},
    }
    stem = "profile_update" if args.learner == "class-defaults" else "profile_update_train"
    out = REPO / "docs" / "results" / f"{args.name or f'{stem}_{args.width}'}.json"
    out.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"{args.learner} learner, width {args.width}, one thread, {payload['machine']} ({', '.join(flags)})")
    print(f"{'ms per update':28s} {'fp32':>8s} {'bf16':>8s}")
    for key in rows["fp32"]:
        print(f"{key:28s} {rows['fp32'][key]:8.2f} {rows['bf16'][key]:8.2f}")
    print(f"bf16 speed-up: KOIDDPG update {payload['bf16_speedup_update']:.2f}x, "
          f"plain torch {payload['bf16_speedup_plain_torch']:.2f}x")
    for key, value in payload["per_env_step_ms"].items():
        print(f"{key:28s} {value:8.3f} ms")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

"""Pixel observations: env, frame-once buffer, DrQ encoder, random shifts, learned OT rewards."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from clitools import invoke
from envs import ContinuousCartPole, expert_action, record_demo
from gymnasium import spaces

from koi_sb3 import KOIDDPG, KOIRewardWrapper
from koi_sb3.demos import Demonstration
from koi_sb3.envs.pixels import PixelObservation, pixel_demos, random_shift, stack_frames
from koi_sb3.learner.buffers import EpisodeRewardReplayBuffer
from koi_sb3.learner.encoders import DrQPolicy
from koi_sb3.learner.learned_reward import LearnedOTReward, unflatten_observations
from koi_sb3.learner.pixel_buffer import FrameStackReplayBuffer
from koi_sb3.ot.rewards import OTRewarder
from koi_sb3.runs.config import TrainConfig
from koi_sb3.runs.evaluation import evaluate_success, record_rollout
from koi_sb3.suites import get_suite
from koi_sb3.suites.metaworld.env import record_expert_demo


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Small convolutions on 2 shared cores run many times faster on one thread than on two that compete."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


class NoisyFrames(gym.Env[np.ndarray, np.ndarray]):
    """Random 6x6 frames (every frame tells which episode and step it is) and episodes of 3-7 steps."""

    metadata = {"render_modes": ["rgb_array"]}  # noqa: RUF012

    def __init__(self, seed: int = 0) -> None:
        self.observation_space = spaces.Box(-1, 1, (2,), dtype=np.float32)
        self.action_space = spaces.Box(-1, 1, (1,), dtype=np.float32)
        self.rng = np.random.default_rng(seed)
        self.length, self.t = 0, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.length, self.t = int(self.rng.integers(3, 8)), 0
        self.frame = self.rng.integers(0, 256, (6, 6, 3), dtype=np.uint8)
        return self.rng.normal(size=2).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        self.frame = self.rng.integers(0, 256, (6, 6, 3), dtype=np.uint8)
        truncated = self.t >= self.length
        return self.rng.normal(size=2).astype(np.float32), 0.0, False, truncated, {"TimeLimit.truncated": truncated}

    def render(self):
        return self.frame


def fill(buffers, env, steps):
    """Feed ``steps`` transitions of ``env`` (random actions) to every buffer, as SB3's rollout loop does."""
    observation, _ = env.reset()
    for _ in range(steps):
        action = env.action_space.sample()[None]
        next_observation, _, terminated, truncated, info = env.step(action[0])
        done = terminated or truncated
        wrap = (lambda o: {k: v[None] for k, v in o.items()}) if isinstance(observation, dict) else (lambda o: o[None])
        for buffer in buffers:
            buffer.add(wrap(observation), wrap(next_observation), action, np.zeros(1), np.array([done]), [info])
            for episode in buffer.pop_finished_episodes():
                buffer.write_episode_rewards(episode, np.zeros(len(episode.rows)))
        observation = env.reset()[0] if done else next_observation


@pytest.mark.parametrize("include_state", [False, True])
def test_frame_once_buffer_returns_the_stacks_of_a_naive_buffer(include_state):
    env = PixelObservation(NoisyFrames(), stack=3, image_size=6, include_state=include_state)
    space = env.observation_space
    compact = FrameStackReplayBuffer(40, space, env.action_space, n_steps=2, info_key=None)
    naive_space = space[  # the naive buffer stores what SB3's would: whole stacks
        "pixels"] if include_state else space
    naive = EpisodeRewardReplayBuffer(40, naive_space, env.action_space, n_steps=2, info_key=None)

    class PixelsOnly:
        def __init__(self, buffer):
            self.buffer = buffer

        def add(self, obs, next_obs, *rest):
            pick = (lambda o: o["pixels"]) if include_state else (lambda o: o)
            self.buffer.add(pick(obs), pick(next_obs), *rest)

        def pop_finished_episodes(self):
            return self.buffer.pop_finished_episodes()

        def write_episode_rewards(self, *args):
            self.buffer.write_episode_rewards(*args)

    fill([compact, PixelsOnly(naive)], env, 130)  # wraps the 40 rows three times
    rows, columns = np.nonzero(compact.ready)
    assert len(rows) > 20
    assert not (compact.ready & ~naive.ready).any()
    got, want = compact.observations_at(rows, columns), naive.observations_at(rows, columns)
    got_next, want_next = compact.next_observations_at(rows, columns), naive.next_observations_at(rows, columns)
    if include_state:
        assert set(got) == {"pixels", "state"} and got["state"].shape == (len(rows), 2)
        got, got_next = got["pixels"], got_next["pixels"]
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got_next, want_next)
    sample = compact.sample(16)
    assert (sample.observations["pixels"] if include_state else sample.observations).dtype == th.uint8
    # Only the slots whose stacks reach back into an overwritten row stop being sampled.
    stale = naive.ready & ~compact.ready
    assert stale.sum() <= 2


def test_frame_once_buffer_is_a_sixth_of_sb3s_layout():
    space = spaces.Box(0, 255, (9, 84, 84), dtype=np.uint8)
    compact = FrameStackReplayBuffer(1000, space, spaces.Box(-1, 1, (4,)), info_key=None)
    assert compact.frames.nbytes == 1000 * 3 * 84 * 84
    assert compact.nbytes < 1000 * 9 * 84 * 84 * 2 / 5.9


def test_stack_frames_matches_the_env_wrapper():
    env = PixelObservation(NoisyFrames(seed=3), stack=3, image_size=6)
    observations, frames = [env.reset()[0]], [env.env.render()]
    for _ in range(4):
        observations.append(env.step(env.action_space.sample())[0])
        frames.append(env.env.render())
    np.testing.assert_array_equal(stack_frames(np.stack(frames), 3), np.stack(observations))


def test_random_shift_moves_each_image_by_at_most_the_pad():
    images = th.zeros(200, 1, 21, 21)
    images[:, :, 10, 10] = 1.0
    shifted = random_shift(images, pad=4)
    assert shifted.shape == images.shape
    positions = th.nonzero(shifted[:, 0] == 1.0)  # (B, 3): image, row, column
    assert len(positions) == 200  # the bright pixel stays inside: a shift of at most 4 from the centre
    offsets = positions[:, 1:] - 10
    assert offsets.abs().max() == 4 and set(offsets[:, 0].tolist()) == set(range(-4, 5))


def test_metaworld_pixel_env_steps_with_action_repeat_and_one_render_per_step():
    config = TrainConfig(task="drawer-open-v3", obs="pixels", image_size=84)
    env = get_suite("metaworld").make_env(config)
    renders = []
    original = env.env.render
    env.env.render = lambda: renders.append(1) or original()
    observation, _ = env.reset()
    assert observation.shape == (9, 84, 84) and observation.dtype == np.uint8
    assert env.observation_space.contains(observation)
    for _ in range(3):
        observation, *_ = env.step(env.action_space.sample())
    assert env.unwrapped.curr_path_length == 6  # 3 agent steps, action repeat 2
    assert len(renders) == 4  # one frame at the reset and one per agent step
    frame = env.env.render()
    np.testing.assert_array_equal(observation[6:], frame.transpose(2, 0, 1))
    env.close()
    both = get_suite("metaworld").make_env(TrainConfig(task="drawer-open-v3", obs="pixels+state", image_size=32))
    observation, _ = both.reset()
    assert observation["pixels"].shape == (9, 32, 32) and observation["state"].shape == (39,)
    both.close()


def pixel_cartpole(include_state=False, size=16):
    env = ContinuousCartPole(max_steps=20, render_mode="rgb_array")
    return PixelObservation(env, stack=3, image_size=size, include_state=include_state)


def pixel_cartpole_demo(include_state=False, size=16, offset=0.0):
    """The expert's 20 steps from ``reset(seed=0)``, the cart moved ``offset`` along the track first."""
    state_env = ContinuousCartPole(max_steps=20, render_mode="rgb_array")
    state_env.reset(seed=0)
    state_env.state[0] += offset
    observation = state_env.state.astype(np.float32)
    observations, actions, frames = [observation], [], [state_env.render()]
    for _ in range(20):
        action = expert_action(observation)
        observation, *_ = state_env.step(action)
        observations.append(observation)
        actions.append(action)
        frames.append(state_env.render())
    import cv2

    frames = [cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames]
    demo = Demonstration(np.array(observations), np.array(actions), frames=np.stack(frames))
    return pixel_demos([demo], pixel_cartpole(include_state, size).observation_space)[0]


def test_encoder_learns_from_the_critic_only():
    env = pixel_cartpole()
    model = KOIDDPG("CnnPolicy", env, demos=[pixel_cartpole_demo()], learning_starts=10, batch_size=8, seed=0,
                    device="cpu")
    policy = model.policy
    assert isinstance(policy, DrQPolicy)
    encoder = list(policy.encoder.parameters())
    assert all(p is q for p, q in zip(encoder, policy.critic.features_extractor.encoder.parameters(), strict=True))
    assert not {id(p) for p in encoder} & {id(p) for g in policy.actor.optimizer.param_groups for p in g["params"]}
    assert {id(p) for p in encoder} <= {id(p) for g in policy.critic.optimizer.param_groups for p in g["params"]}
    observations = th.as_tensor(np.stack([env.reset(seed=s)[0] for s in range(4)])).float()
    policy.actor(observations).sum().backward()
    assert all(p.grad is None for p in encoder)
    assert any(p.grad is not None for p in policy.actor.mu.parameters())
    q1, _ = policy.critic(observations, th.zeros(4, 1))
    q1.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in encoder)


def test_an_update_encodes_each_batch_once_and_hands_it_on_detached():
    model = KOIDDPG("CnnPolicy", pixel_cartpole(), seed=0, device="cpu")
    encoder = model.policy.encoder
    images = th.rand(4, 9, 16, 16) * 255
    calls = []
    encoder.convnet.register_forward_hook(lambda *_: calls.append(1))
    with encoder.reuse_outputs():
        first = encoder(images)
        again = encoder(images)
        encoder(images.clone())
    assert len(calls) == 2 and first.requires_grad and not again.requires_grad and th.equal(first, again)
    encoder(images)
    assert len(calls) == 3  # outside the block nothing is kept


def test_bc_on_image_demos_lowers_the_demo_loss_and_trains_the_encoder():
    config = TrainConfig(task="drawer-open-v3", obs="pixels", image_size=32)
    env = get_suite("metaworld").make_env(config)
    demo = record_expert_demo("drawer-open-v3", image_size=32, action_repeat=2)
    model = KOIDDPG("CnnPolicy", env, demos=pixel_demos([demo], env.observation_space), seed=0, device="cpu")
    before_loss = model.demo_mse()
    before = [p.detach().clone() for p in model.policy.encoder.parameters()]
    losses = model.pretrain_bc(100, batch_size=32, learning_rate=1e-3)
    assert model.demo_mse() < 0.5 * before_loss and np.mean(losses[-10:]) < np.mean(losses[:10])
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.encoder.parameters(), strict=True))
    assert model.policy.actor.features_extractor.detach  # fine-tuning reads the encoder detached again
    bc_encoder = model.bc_actor.features_extractor.encoder
    assert bc_encoder is not model.policy.encoder  # the frozen BC policy keeps its own copy
    env.close()


def test_learned_reward_uses_a_frozen_copy_refreshed_on_schedule():
    env = pixel_cartpole()
    # The demo's cart a metre off centre: no frame of the learner's episodes equals one of the demo's (it
    # starts within 0.05 of the centre, and full force for all 20 steps moves the cart about 0.73), so every
    # step's cost is > 0. From the centre, the expert's and the learner's 16-pixel frames could all be one
    # picture, whose rewards are all 0 (seen on an AMD EPYC with AVX2 only).
    demo = pixel_cartpole_demo(offset=1.0)
    reward = LearnedOTReward([demo.observations], env.observation_space, refresh_every=30)
    model = KOIDDPG("CnnPolicy", env, demos=[demo], learned_reward=reward, learning_starts=25, batch_size=8,
                    seed=0, train_freq=1, device="cpu")
    assert model.replay_buffer.info_key is None and isinstance(model.replay_buffer, FrameStackReplayBuffer)
    network = reward.network
    assert network is not model.policy.actor.features_extractor
    assert network.encoder is not model.policy.encoder and not any(p.requires_grad for p in network.parameters())
    features = reward.featurize(unflatten_observations(th.as_tensor(demo.observations), env.observation_space))
    assert features.shape == (demo.num_states, 50)
    model.learn(29)
    assert reward.network is network and reward.refreshes == 1  # the critic has trained the encoder by now
    assert not all(th.equal(a, b) for a, b in zip(network.encoder.parameters(), model.policy.encoder.parameters(),
                                                   strict=True))
    model.learn(2, reset_num_timesteps=False)
    assert reward.refreshes == 2 and reward.network is not network and reward.next_refresh == 60
    reward.refresh(model.policy, model.num_timesteps)  # a refresh copies the live encoder and actor trunk
    live = model.policy.actor.features_extractor
    assert all(th.equal(a, b) for a, b in zip(reward.network.parameters(), live.parameters(), strict=True))
    assert model.replay_buffer.num_ready > 0 and model.replay_buffer.reward_scale is not None
    ready = model.replay_buffer.rewards[model.replay_buffer.ready]
    assert (ready <= 0).all() and ready.sum() < 0


def test_learned_reward_of_the_demo_itself_is_its_best():
    env = pixel_cartpole()
    demo = pixel_cartpole_demo()
    for features in ("raw", "random-encoder"):
        reward = LearnedOTReward([demo.observations], env.observation_space, features=features)
        model = KOIDDPG("CnnPolicy", env, demos=[demo], seed=0, device="cpu")
        reward.attach(model.policy)
        reached = unflatten_observations(th.as_tensor(demo.observations[1:]), env.observation_space)
        own = reward.episode_rewards(reached)["raw_rewards"].sum()
        other = unflatten_observations(th.as_tensor(np.roll(demo.observations[1:], 7, axis=1)), env.observation_space)
        assert own > reward.episode_rewards(other)["raw_rewards"].sum(), features


def test_dict_observations_train_with_multi_input_policy():
    env = pixel_cartpole(include_state=True)
    demo = pixel_cartpole_demo(include_state=True)
    reward = LearnedOTReward([demo.observations], env.observation_space, refresh_every=20)
    model = KOIDDPG("MultiInputPolicy", env, demos=[demo], learned_reward=reward, learning_starts=20, batch_size=8,
                    seed=0, proposals="ibrl", diagnostics_every=20, device="cpu")
    model.pretrain_bc(5, batch_size=8)
    model.learn(45)
    result = evaluate_success(model, pixel_cartpole(include_state=True), episodes=2)
    assert len(result.returns) == 2
    rollout, _, _ = record_rollout(model, pixel_cartpole(include_state=True))
    assert rollout.observations.shape[1] == spaces.flatdim(env.observation_space)
    assert rollout.frames is not None and rollout.frames.shape[1:] == (16, 16, 3)
    assert model.replay_buffer.num_ready > 0 and model.policy.encoder is model.policy.critic.features_extractor.encoder
    assert np.isfinite(list(model.diagnostics().values())).all()


def test_reward_wrapper_on_images_matches_ot_on_flattened_arrays():
    env = pixel_cartpole()
    demo = pixel_cartpole_demo()
    wrapper = KOIRewardWrapper(env, [demo])
    observation, _ = wrapper.reset(seed=1)
    reached = []
    for _ in range(20):
        observation, _, terminated, truncated, info = wrapper.step(wrapper.action_space.sample())
        reached.append(observation.reshape(-1))
        if terminated or truncated:
            break
    expected = OTRewarder([demo.observations.astype(np.float64)])(np.stack(reached).astype(np.float64)).rewards
    np.testing.assert_allclose(info["koi"]["raw_rewards"], expected)


def test_learner_side_rewards_need_a_learned_reward():
    with pytest.raises(ValueError, match="learned_reward"):
        KOIDDPG("CnnPolicy", pixel_cartpole(), reward_info_key=None, device="cpu")


def test_pixel_demos_need_frames_of_the_env_size():
    demo = record_demo(ContinuousCartPole(max_steps=10))
    with pytest.raises(ValueError, match="demo 0 has no frames"):
        pixel_demos([demo], pixel_cartpole().observation_space)
    big = Demonstration(demo.observations, demo.actions, frames=np.zeros((demo.num_states, 32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match="image size"):
        pixel_demos([big], pixel_cartpole(size=16).observation_space)


@pytest.mark.slow
@pytest.mark.parametrize("obs", ["pixels", "pixels+state"])
def test_cli_trains_on_pixels_for_500_steps(tmp_path, obs):
    """`koi-sb3 train --obs pixels`: a Meta-World run from its own scripted demo, every file written."""
    out = tmp_path / "run"
    result = invoke("train", "--task", "drawer-open-v3", "--obs", obs, "--steps", "500", "--bc-steps", "10",
                    "--eval-every", "500", "--eval-episodes", "1", "--out", out, "--set", "image_size=32",
                    "--set", "batch_size=16", "--set", "bc_batch_size=16", "--set", "learning_starts=300",
                    "--set", "max_episode_steps=100", "--set", "reward_refresh_steps=250",
                    "--set", "torch_threads=1")
    assert result.exit_code == 0, result.output
    for name in ("config.json", "demos.npz", "keystates.json", "evaluations.csv", "final_model.zip",
                 "learning_curve.png"):
        assert (out / name).is_file(), name
    config = json.loads((out / "config.json").read_text())
    assert config["obs"] == obs and config["image_size"] == 32
    assert [line.split(",")[0] for line in (out / "evaluations.csv").read_text().split()[1:]] == ["0", "500"]
    model = KOIDDPG.load(out / "final_model.zip")
    space = model.observation_space
    assert isinstance(model.policy, DrQPolicy)
    assert (space["pixels"] if obs == "pixels+state" else space).shape == (9, 32, 32)
    result = invoke("evaluate", out / "final_model.zip", "--episodes", "1")
    assert result.exit_code == 0 and "drawer-open-v3" in result.output


def test_cli_pixel_run_refuses_demos_without_frames(tmp_path):
    demos = tmp_path / "demos"
    assert invoke("collect", "--env", "envs:ContinuousCartPole", "--policy", "envs:expert_action",
                  "--out", demos).exit_code == 0
    out = tmp_path / "run"
    result = invoke("train", "--env", "envs:ContinuousCartPole", "--obs", "pixels", "--demos", demos / "demos.npz",
                    "--steps", "100", "--out", out)
    assert result.exit_code == 2 and "has no frames" in result.output and "--frames" in result.output
    assert not out.exists()

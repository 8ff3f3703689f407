"""Demos from a saved SB3 model, a scripted controller and a local Minari dataset (made with Minari's own
DataCollector)."""

import gymnasium as gym
import numpy as np
import pytest
from envs import ContinuousCartPole, expert_action, pendulum_controller
from stable_baselines3 import DDPG, PPO

from koi_sb3.demo_sources import demos_from_minari, load_policy, record_policy_demos


@pytest.fixture(scope="module")
def pendulum_model(tmp_path_factory):
    """An (untrained) SB3 DDPG saved for Pendulum-v1: what `model.save` writes."""
    path = tmp_path_factory.mktemp("models") / "pendulum_ddpg.zip"
    DDPG("MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs={"net_arch": [8]}, seed=0).save(path)
    return path


def test_a_saved_sb3_model_acts_like_its_algorithm(pendulum_model, tmp_path):
    env = gym.make("Pendulum-v1")
    act = load_policy(pendulum_model, env)
    observation, _ = env.reset(seed=0)
    expected, _ = DDPG.load(pendulum_model).predict(observation, deterministic=True)
    np.testing.assert_allclose(act(observation), expected, rtol=1e-6)
    ppo_path = tmp_path / "ppo.zip"
    PPO("MlpPolicy", env, n_steps=8, batch_size=8, policy_kwargs={"net_arch": [8]}, seed=0).save(ppo_path)
    np.testing.assert_allclose(load_policy(ppo_path, env)(observation),
                               PPO.load(ppo_path).predict(observation, deterministic=True)[0], rtol=1e-6)


def test_a_model_for_other_spaces_is_refused(pendulum_model):
    with pytest.raises(ValueError, match=r"policy .*pendulum_ddpg.zip acts in observation space Box\(.*\(3,\).*, "
                                         r"but the env's is Box\(.*\(2,\)"):
        load_policy(pendulum_model, gym.make("MountainCarContinuous-v0"))


def test_a_model_whose_actions_differ_is_refused(tmp_path):
    wide = gym.wrappers.RescaleAction(gym.make("MountainCarContinuous-v0"), -2.0, 2.0)
    DDPG("MlpPolicy", wide, policy_kwargs={"net_arch": [8]}, seed=0).save(tmp_path / "wide.zip")
    with pytest.raises(ValueError, match=r"acts in action space Box\(-2.0, 2.0, \(1,\), float32\), but the env's "
                                         r"is Box\(-1.0, 1.0, \(1,\), float32\)"):
        load_policy(tmp_path / "wide.zip", gym.make("MountainCarContinuous-v0"))


@pytest.mark.parametrize(("spec", "message"), [
    ("envs:no_such_controller", "module 'envs' has no function 'no_such_controller'"),
    ("no_such_module:act", "cannot import policy 'no_such_module:act'"),
    ("controller", "neither a saved SB3 model (PATH.zip) nor a module:function"),
])
def test_bad_policies_are_named(spec, message):
    with pytest.raises(ValueError) as error:
        load_policy(spec)
    assert message in str(error.value)


def test_a_file_that_is_not_a_model(tmp_path):
    bad = tmp_path / "model.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="is not a saved Stable-Baselines3 model"):
        load_policy(bad)


def test_only_successful_episodes_are_kept_when_success_is_known():
    env = gym.make("Pendulum-v1")
    unknown = record_policy_demos(env, pendulum_controller, 2, seed=0)
    assert unknown.successes == (None, None) and len(unknown.demos) == 2
    cartpole = ContinuousCartPole(max_steps=30)
    good = record_policy_demos(cartpole, expert_action, 2, seed=0)
    assert all(good.successes) and {"centred", "is_success"} <= set(good.demos[0].infos)
    with pytest.raises(RuntimeError, match="the policy succeeded in 0 of 3 episodes"):
        record_policy_demos(cartpole, lambda o: np.ones(1, dtype=np.float32), 1, max_attempts=3, seed=0)
    kept = record_policy_demos(cartpole, lambda o: np.ones(1, dtype=np.float32), 1, only_successful=False, seed=0)
    assert kept.successes == (False,)


def test_frames_come_from_the_env_render():
    env = ContinuousCartPole(max_steps=4, render_mode="rgb_array")
    demo = record_policy_demos(env, expert_action, 1, seed=0, frames=True, image_size=32).demos[0]
    assert demo.frames.shape == (5, 32, 32, 3) and demo.frames.dtype == np.uint8 and demo.frames.max() > 0
    with pytest.raises(ValueError, match="render_mode='rgb_array'"):
        record_policy_demos(ContinuousCartPole(max_steps=4), expert_action, 1, frames=True)


@pytest.fixture
def minari_dataset(tmp_path, monkeypatch):
    """A 3-episode Pendulum dataset written by Minari's DataCollector into a private Minari folder."""
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    env = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=12), record_infos=True)
    for episode in range(3):
        observation, _ = env.reset(seed=episode)
        done = False
        while not done:
            observation, _, terminated, truncated, _ = env.step(pendulum_controller(observation))
            done = terminated or truncated
    env.create_dataset(dataset_id="pendulum/scripted-v0", algorithm_name="pendulum_controller")
    return "pendulum/scripted-v0"


def test_a_minari_dataset_becomes_demos(minari_dataset):
    recorded = demos_from_minari(minari_dataset, 2, env=gym.make("Pendulum-v1"))
    assert [d.num_steps for d in recorded.demos] == [12, 12]
    assert recorded.demos[0].observations.shape == (13, 3)
    assert len(demos_from_minari(minari_dataset).demos) == 3


def test_minari_errors_name_the_dataset(minari_dataset):
    with pytest.raises(ValueError, match=r"Minari dataset 'pendulum/scripted-v0' has observation space .*\(3,\).*"
                                         r"but the env's is .*\(2,\)"):
        demos_from_minari(minari_dataset, 1, env=gym.make("MountainCarContinuous-v0"))
    with pytest.raises(ValueError, match=r"no local Minari dataset 'pendulum/other-v0'.*local datasets: "
                                         r"pendulum/scripted-v0; nothing is downloaded"):
        demos_from_minari("pendulum/other-v0")
    with pytest.raises(ValueError, match=r"`episodes` must be between 1 and 3"):
        demos_from_minari(minari_dataset, 4)

"""Demos from a saved SB3 model, a scripted controller and a local Minari dataset (made with Minari's own
DataCollector)."""

import gymnasium as gym
import h5py
import numpy as np
import pytest
from envs import ContinuousCartPole, expert_action, pendulum_controller
from stable_baselines3 import DDPG, PPO

from koi_sb3.envs.demo_sources import demos_from_minari, demos_from_robomimic, load_policy, record_policy_demos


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
    wide = gym.wrappers.RescaleAction(gym.make("MountainCarContinuous-v0"), np.float32(-2.0), np.float32(2.0))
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


def write_robomimic(path, numbers=(10, 2), steps=6, next_obs=True, drop=None):
    """A small HDF5 file in robomimic's (and LIBERO's) layout, with demos data/demo_K for K in ``numbers``."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as handle:
        data = handle.create_group("data")
        for k in numbers:
            group = data.create_group(f"demo_{k}")
            group.create_dataset("actions", data=rng.normal(size=(steps, 7)))
            for part in ("obs", "next_obs") if next_obs else ("obs",):
                obs = group.create_group(part)
                obs.create_dataset("joint_states", data=np.full((steps, 7), float(k)))
                obs.create_dataset("gripper_states", data=rng.normal(size=(steps, 2)))
                obs.create_dataset("agentview_rgb", data=np.arange(steps * 4 * 4 * 3, dtype=np.uint8).reshape(
                    steps, 4, 4, 3))
            if drop:
                del group[drop]
    return path


def test_robomimic_hdf5_demos(tmp_path):
    path = write_robomimic(tmp_path / "demos.hdf5")
    demos = demos_from_robomimic(path, ["joint_states", "gripper_states"], image_key="agentview_rgb", flip_images=True)
    assert [d.observations[0, 0] for d in demos] == [2.0, 10.0]  # demo_2 before demo_10
    assert demos[0].observations.shape == (7, 9) and demos[0].actions.shape == (6, 7)
    assert demos[0].frames.shape == (7, 4, 4, 3)
    with h5py.File(path, "r") as handle:
        first = np.asarray(handle["data/demo_2/obs/agentview_rgb"][0])
    np.testing.assert_array_equal(demos[0].frames[0], first[::-1])
    assert len(demos_from_robomimic(path, ["joint_states"], episodes=1)) == 1
    short = demos_from_robomimic(write_robomimic(tmp_path / "no_next.hdf5", next_obs=False), ["joint_states"])
    assert short[0].observations.shape == (6, 7) and short[0].actions.shape == (5, 7)


def test_robomimic_hdf5_rejects_malformed_files(tmp_path):
    with pytest.raises(ValueError, match="no 'eef_pos'; its keys are agentview_rgb, gripper_states, joint_states"):
        demos_from_robomimic(write_robomimic(tmp_path / "a.hdf5"), ["eef_pos"])
    with pytest.raises(ValueError, match="needs 'actions' and 'obs'"):
        demos_from_robomimic(write_robomimic(tmp_path / "b.hdf5", drop="actions"), ["joint_states"])
    (tmp_path / "c.hdf5").write_text("not hdf5")
    with pytest.raises(ValueError, match="not a readable HDF5 file"):
        demos_from_robomimic(tmp_path / "c.hdf5", ["joint_states"])
    with pytest.raises(ValueError, match="episodes"):
        demos_from_robomimic(write_robomimic(tmp_path / "d.hdf5"), ["joint_states"], episodes=3)
    with h5py.File(tmp_path / "e.hdf5", "w") as handle:
        handle.create_group("data")
    with pytest.raises(ValueError, match="no robomimic demos"):
        demos_from_robomimic(tmp_path / "e.hdf5", ["joint_states"])


def test_cli_collects_from_robomimic_hdf5(tmp_path):
    from clitools import invoke

    from koi_sb3.demos import load_demos

    path = write_robomimic(tmp_path / "demos.hdf5")
    out = tmp_path / "out"
    result = invoke("collect", "--hdf5", path, "--obs-keys", "joint_states,gripper_states", "--image-key",
                    "agentview_rgb", "--episodes", "2", "--out", out)
    assert result.exit_code == 0, result.output
    demos = load_demos(out / "demos.npz")
    assert len(demos) == 2 and demos[1].frames.shape == (7, 4, 4, 3)
    bad = invoke("collect", "--hdf5", path, "--obs-keys", "eef_pos", "--out", tmp_path / "bad")
    assert bad.exit_code == 2 and "no 'eef_pos'" in bad.output and not (tmp_path / "bad").exists()

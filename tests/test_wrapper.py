import gymnasium as gym
import numpy as np
import pytest
from envs import ContinuousCartPole, expert_action, record_demo
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from koi_sb3 import KOIRewardWrapper, RewardScaler, Standardizer
from koi_sb3.demos import Demonstration
from koi_sb3.keystates import koi_weights
from koi_sb3.ot.rewards import ot_rewards


def run_episode(env, policy, seed=0):
    observation, _ = env.reset(seed=seed)
    rewards, done, observations = [], False, []
    while not done:
        observation, reward, terminated, truncated, info = env.step(policy(observation))
        observations.append(observation)
        rewards.append(reward)
        done = terminated or truncated
    return np.array(observations), rewards, info


def test_final_info_holds_one_reward_per_step(cartpole_demo):
    env = KOIRewardWrapper(ContinuousCartPole(max_steps=60), [cartpole_demo], reward_scale=1.0)
    observations, step_rewards, info = run_episode(env, expert_action, seed=1)
    koi = info["koi"]
    assert koi["rewards"].shape == (len(observations),) and koi["rewards"].dtype == np.float32
    assert all(r == 0.0 for r in step_rewards)
    assert (koi["rewards"] <= 0).all() and koi["demo_index"] == 0
    expected = ot_rewards(observations.astype(np.float64), cartpole_demo.observations)
    np.testing.assert_allclose(koi["raw_rewards"], expected.rewards)
    assert np.isclose(koi["total_cost"], expected.total_cost)


def test_expert_scores_higher_than_random(cartpole_demo):
    env = KOIRewardWrapper(ContinuousCartPole(max_steps=60), [cartpole_demo], reward_scale=1.0)
    _, _, expert_info = run_episode(env, expert_action, seed=1)
    _, _, random_info = run_episode(env, lambda o: np.array([1.0], np.float32), seed=1)
    expert_mean = expert_info["koi"]["rewards"].mean()
    assert expert_mean > random_info["koi"]["rewards"].mean()


def test_env_step_reward_and_auto_scale(cartpole_demo):
    env = KOIRewardWrapper(ContinuousCartPole(max_steps=60), [cartpole_demo], step_reward="env",
                           reward_scale=RewardScaler(target=10.0))
    _, step_rewards, info = run_episode(env, expert_action, seed=2)
    assert all(r == 1.0 for r in step_rewards)
    assert np.isclose(info["koi"]["rewards"].sum(), -10.0, atol=1e-4)
    first_scale = info["koi"]["scale"]
    _, _, info = run_episode(env, expert_action, seed=3)
    assert info["koi"]["scale"] == first_scale


def test_koi_weights_and_featurizer_are_used(cartpole_demo):
    weights = koi_weights(cartpole_demo.num_states, semantic=(30, 60), motion=(10,))
    standardizer = Standardizer.fit([cartpole_demo.observations])
    env = KOIRewardWrapper(ContinuousCartPole(max_steps=60), [cartpole_demo], [weights],
                           featurizer=standardizer, reward_scale=1.0)
    observations, _, info = run_episode(env, expert_action, seed=4)
    expected = ot_rewards(standardizer(observations), standardizer(cartpole_demo.observations), weights)
    np.testing.assert_allclose(info["koi"]["raw_rewards"], expected.rewards)


def test_several_demos_pick_the_closest():
    env = ContinuousCartPole(max_steps=40)
    good = record_demo(env, seed=5)
    bad = record_demo(env, seed=5, policy=lambda o: np.array([-1.0], np.float32))
    wrapped = KOIRewardWrapper(ContinuousCartPole(max_steps=40), [bad, good], reward_scale=1.0)
    _, _, info = run_episode(wrapped, expert_action, seed=5)
    assert info["koi"]["demo_index"] == 1


def test_mid_episode_reset_discards_partial_episode(cartpole_demo):
    env = KOIRewardWrapper(ContinuousCartPole(max_steps=60), [cartpole_demo], reward_scale=1.0)
    env.reset(seed=0)
    for _ in range(7):
        env.step(expert_action(env.unwrapped.state.astype(np.float32)))
    observations, _, info = run_episode(env, expert_action, seed=0)
    assert info["koi"]["rewards"].shape == (len(observations),)


class ReusesObservationArray(gym.ObservationWrapper):
    """Returns the same float64 array every step, overwritten in place (some envs do)."""

    def __init__(self, env):
        super().__init__(env)
        self.observation_space = spaces.Box(-np.inf, np.inf, (4,), dtype=np.float64)
        self._buffer = np.zeros(4)

    def observation(self, observation):
        self._buffer[:] = observation
        return self._buffer


def test_episode_keeps_each_step_even_if_the_env_reuses_its_array(cartpole_demo):
    env = KOIRewardWrapper(ReusesObservationArray(ContinuousCartPole(max_steps=60)), [cartpole_demo],
                           reward_scale=1.0)
    observation, _ = env.reset(seed=1)
    copies, done = [], False
    while not done:
        observation, _, terminated, truncated, info = env.step(expert_action(observation))
        copies.append(observation.copy())
        done = terminated or truncated
    expected = ot_rewards(np.array(copies), cartpole_demo.observations)
    np.testing.assert_allclose(info["koi"]["raw_rewards"], expected.rewards, atol=1e-12)


def test_check_env_passes(cartpole_demo):
    check_env(KOIRewardWrapper(ContinuousCartPole(max_steps=60), [cartpole_demo]), skip_render_check=True)


class DictCartPole(gym.ObservationWrapper):
    def __init__(self, env):
        super().__init__(env)
        self.observation_space = spaces.Dict({"cart": spaces.Box(-np.inf, np.inf, (2,)),
                                              "pole": spaces.Box(-np.inf, np.inf, (2,))})

    def observation(self, observation):
        return {"cart": observation[:2], "pole": observation[2:]}


def test_dict_observations_are_flattened(cartpole_demo):
    env = KOIRewardWrapper(DictCartPole(ContinuousCartPole(max_steps=60)), [cartpole_demo], reward_scale=1.0)
    observation, _ = env.reset(seed=0)
    done = False
    while not done:
        flat = np.concatenate([observation["cart"], observation["pole"]])
        observation, _, terminated, truncated, info = env.step(expert_action(flat))
        done = terminated or truncated
    assert info["koi"]["rewards"].ndim == 1


def test_bad_inputs_are_named(cartpole_demo):
    with pytest.raises(ValueError, match="at least one demonstration"):
        KOIRewardWrapper(ContinuousCartPole(), [])
    short = Demonstration(np.zeros((3, 2)), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="demo 0 has 2 values per observation"):
        KOIRewardWrapper(ContinuousCartPole(), [short])
    with pytest.raises(ValueError, match="expert weight arrays"):
        KOIRewardWrapper(ContinuousCartPole(), [cartpole_demo], [None, None])
    with pytest.raises(ValueError, match="step_reward"):
        KOIRewardWrapper(ContinuousCartPole(), [cartpole_demo], step_reward="ot")  # type: ignore[arg-type]
    length = len(cartpole_demo.observations)
    with pytest.raises(ValueError, match=r"`expert_weights\[0\]` must sum to 1"):  # at construction, not episode end
        KOIRewardWrapper(ContinuousCartPole(), [cartpole_demo], [np.full(length, 0.5)])
    with pytest.raises(ValueError, match=r"`expert_weights\[0\]` must have shape"):
        KOIRewardWrapper(ContinuousCartPole(), [cartpole_demo], [np.full(length - 1, 1 / (length - 1))])


def make_wrapped(demo, max_steps):
    def make():
        return KOIRewardWrapper(ContinuousCartPole(max_steps=max_steps), [demo], reward_scale=1.0)
    return make


@pytest.mark.parametrize("vec_env_class", [DummyVecEnv, SubprocVecEnv])
def test_terminal_info_reaches_the_learner_through_vec_envs(cartpole_demo, vec_env_class):
    vec_env = vec_env_class([make_wrapped(cartpole_demo, 20), make_wrapped(cartpole_demo, 35)])
    vec_env.seed(0)
    observations = vec_env.reset()
    lengths = {0: 0, 1: 0}
    finished = {}
    for _ in range(40):
        observations, _, dones, infos = vec_env.step(np.array([expert_action(o) for o in observations]))
        for k in range(2):
            lengths[k] += 1
            if dones[k] and k not in finished:
                finished[k] = (lengths[k], infos[k]["koi"]["rewards"])
    vec_env.close()
    assert finished[0][0] == 20 and finished[0][1].shape == (20,)
    assert finished[1][0] == 35 and finished[1][1].shape == (35,)


def test_real_metaworld_expert_episode_gets_koi_rewards():
    from koi_sb3.keystates import InfoFlagSemantic, compute_key_states
    from koi_sb3.suites.metaworld.env import make_metaworld_env, record_expert_demo

    demo = record_expert_demo("drawer-open-v3", seed=0, max_steps=150, render=True)
    assert demo is not None and demo.frames is not None and demo.frames.shape[1:] == (84, 84, 3)
    keys = compute_key_states(demo, InfoFlagSemantic(("grasp_success", "success")), motion="flow")
    env = KOIRewardWrapper(make_metaworld_env("drawer-open-v3", seed=0, max_steps=150), [demo], [keys.weights],
                           featurizer=Standardizer.fit([demo.observations]), reward_scale=1.0)
    from metaworld.policies import ENV_POLICY_MAP

    policy = ENV_POLICY_MAP["drawer-open-v3"]()
    _, _, info = run_episode(env, lambda o: np.clip(policy.get_action(o), -1, 1))
    _, _, still = run_episode(env, lambda o: np.zeros(4))
    assert info["koi"]["rewards"].shape == (150,) and info["is_success"]
    assert info["koi"]["rewards"].sum() > still["koi"]["rewards"].sum()


def test_default_reward_scale_makes_the_first_episode_sum_to_minus_ten(cartpole_demo):
    env = KOIRewardWrapper(ContinuousCartPole(max_steps=30), [cartpole_demo])  # every default
    env.reset(seed=1)
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(np.array([0.1]))
        done = terminated or truncated
    assert float(info["koi"]["rewards"].sum()) == pytest.approx(-10.0, rel=1e-5)
    assert np.allclose(info["koi"]["rewards"], info["koi"]["scale"] * info["koi"]["raw_rewards"], rtol=1e-6)


def test_check_env_passes_on_a_registered_env(cartpole_demo):
    # gymnasium's checker rebuilds the env from its recorded constructor arguments.
    env = KOIRewardWrapper(gym.make("Pendulum-v1", max_episode_steps=20),
                           [Demonstration(np.zeros((11, 3)) + 0.5, np.zeros((10, 1)))])
    check_env(env, skip_render_check=True)
    assert env.spec is not None and env.spec.additional_wrappers[-1].name == "KOIRewardWrapper"

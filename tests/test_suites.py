"""Env suites: the registry, the gymnasium suite, and a third-party suite from an entry point."""

import sys

import gymnasium as gym
import numpy as np
import pytest
from clitools import invoke

from koi_sb3.runs.config import TrainConfig, config_for_protocol
from koi_sb3.suites import available_suites, get_suite
from koi_sb3.suites.base import SeedFirstReset, SuccessInfo, Suite
from koi_sb3.suites.gymnasium import GymnasiumSuite, make_gymnasium_env


def gym_config(task, **values):
    return config_for_protocol("native", suite="gymnasium", task=task, **values)


def test_built_in_suites_and_an_unknown_one():
    assert available_suites()[:2] == ["metaworld", "gymnasium"]
    assert get_suite("metaworld").has_expert and not get_suite("gymnasium").has_expert
    with pytest.raises(ValueError, match="unknown suite 'dmc'; choose one of metaworld, gymnasium"):
        get_suite("dmc")


def test_a_registered_id_keeps_its_own_limit_unless_told():
    suite = GymnasiumSuite()
    env = suite.make_env(gym_config("Pendulum-v1"))
    assert env.spec.max_episode_steps == 200
    env = suite.make_env(gym_config("Pendulum-v1", max_episode_steps=7, action_repeat=2))
    env.reset(seed=0)
    steps = sum(1 for _ in iter(lambda: any(env.step(np.zeros(1))[2:4]), True)) + 1
    assert steps == 7


def test_an_entry_point_with_kwargs_and_a_success_key():
    config = gym_config("envs:ContinuousCartPole", env_kwargs={"max_steps": 5, "start_noise": 0.0},
                        success_key="centred")
    env = GymnasiumSuite().make_env(config)
    env.reset(seed=0)
    info = env.step(np.zeros(1, dtype=np.float32))[4]
    assert info["is_success"] is True  # from "centred": the cart starts at the centre


def test_success_stays_unknown_where_the_env_never_says():
    env = SuccessInfo(gym.make("Pendulum-v1"), "is_success")
    env.reset(seed=0)
    assert "is_success" not in env.step(np.zeros(1))[4]


def test_evaluation_envs_start_alike():
    config = gym_config("Pendulum-v1")
    first = [GymnasiumSuite().make_env(config, evaluation=True).reset()[0] for _ in range(2)]
    np.testing.assert_array_equal(*first)
    env = SeedFirstReset(gym.make("Pendulum-v1"), 3)
    assert not np.array_equal(env.reset()[0], env.reset()[0])  # only the first reset is seeded


@pytest.mark.parametrize(("task", "kwargs", "message"), [
    ("Pendulm-v1", {}, "unknown gymnasium env 'Pendulm-v1': not a registered id (did you mean Pendulum-v1?)"),
    ("no_such_package.envs:Reach", {}, "cannot import env entry point 'no_such_package.envs:Reach': No module named"),
    ("envs:Missing", {}, "module 'envs' has no attribute 'Missing'"),
    ("envs:", {}, "must look like my_package.envs:ReachEnv"),
    ("Pendulum-v1", {"gravity": 9.8}, "env 'Pendulum-v1' does not take `env_kwargs` {'gravity': 9.8}"),
    ("builtins:dict", {}, "env entry point 'builtins:dict' returned dict, not a gymnasium.Env"),
])
def test_bad_envs_are_named(task, kwargs, message):
    with pytest.raises(ValueError) as error:
        make_gymnasium_env(task, kwargs)
    assert message in str(error.value)


def test_the_suite_refuses_what_it_cannot_do():
    suite = GymnasiumSuite()
    with pytest.raises(ValueError, match="unknown features for suite gymnasium 'relative'"):
        suite.check(gym_config("Pendulum-v1", features="relative"))
    with pytest.raises(ValueError, match="unknown protocol for suite gymnasium 'paper'; choose one of native"):
        suite.check(TrainConfig(suite="gymnasium", task="Pendulum-v1"))
    with pytest.raises(ValueError, match="unknown policy_inputs for suite gymnasium 'relative'"):
        suite.check(gym_config("Pendulum-v1", policy_inputs="relative"))
    with pytest.raises(ValueError, match="unknown demo_length for suite gymnasium 'full'; choose one of auto, cut"):
        suite.check(gym_config("Pendulum-v1", demo_length="full"))
    with pytest.raises(ValueError, match="unknown policy_inputs 'absolute'; choose one of auto, observation, relative"):
        TrainConfig(policy_inputs="absolute")
    with pytest.raises(ValueError, match="suite metaworld needs `max_episode_steps`"):
        get_suite("metaworld").check(TrainConfig(max_episode_steps=None))


TOY_SUITE = '''
import gymnasium as gym
from koi_sb3.suites import Suite


class ToySuite(Suite):
    name = "toy"
    protocols = ("native",)

    def check_task(self, task):
        if task != "swing":
            raise ValueError(f"unknown toy task {task!r}; the toy suite has: swing")

    def make_env(self, config, *, evaluation=False):
        return gym.make("Pendulum-v1", max_episode_steps=config.max_episode_steps or 20)
'''


@pytest.fixture
def toy_suite_installed(tmp_path, monkeypatch):
    """A package on sys.path that registers suite `toy` under the koi_sb3.suites entry point group."""
    (tmp_path / "toy_suite.py").write_text(TOY_SUITE)
    info = tmp_path / "toy_suite-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-suite\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[koi_sb3.suites]\ntoy = toy_suite:ToySuite\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    sys.modules.pop("toy_suite", None)


def test_a_suite_registered_through_an_entry_point(toy_suite_installed):
    assert "toy" in available_suites()
    suite = get_suite("toy")
    assert isinstance(suite, Suite) and suite.name == "toy"
    env = suite.make_env(config_for_protocol("native", suite="toy", task="swing"))
    assert env.observation_space.shape == (3,)
    result = invoke("train", "--suite", "toy", "--task", "swing", "--demos", "d.npz", "--dry-run")
    assert result.exit_code == 0 and '"suite": "toy"' in result.output
    result = invoke("train", "--suite", "toy", "--task", "spin", "--dry-run")
    assert result.exit_code == 2 and "unknown toy task 'spin'; the toy suite has: swing" in result.output

"""The Meta-World env under both protocols: action repeat and task variations."""

import numpy as np

from koi_sb3.runs.config import config_for_protocol
from koi_sb3.runs.pipeline import make_task_env
from koi_sb3.suites.metaworld.env import make_metaworld_env, record_expert_demo


def run_episode(env):
    env.reset()
    steps, done = 0, False
    while not done:
        _, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
        steps, done = steps + 1, terminated or truncated
    return steps, info


def test_action_repeat_counts_agent_and_simulator_steps():
    env = make_metaworld_env("drawer-open-v3", max_steps=12, action_repeat=2)
    steps, info = run_episode(env)
    assert steps == 12 and env.unwrapped.curr_path_length == 24
    assert "is_success" in info
    single = make_metaworld_env("drawer-open-v3", max_steps=12)
    assert run_episode(single)[0] == 12 and single.unwrapped.curr_path_length == 12


def test_paper_protocol_picks_a_new_variation_at_each_reset():
    config = config_for_protocol("paper", task="drawer-open-v3", max_episode_steps=5)
    env = make_task_env(config)
    variations, goals = [], []
    for _ in range(6):
        observation, info = env.reset()
        variations.append(info["task_variation"])
        goals.append(tuple(np.round(observation[-3:], 4)))
    assert len(set(variations)) > 1 and len(set(goals)) > 1
    # Evaluation draws its own sequence, and the same seed repeats it.
    assert [make_task_env(config, evaluation=True).reset()[1]["task_variation"] for _ in range(2)] == \
        [make_task_env(config, evaluation=True).reset()[1]["task_variation"]] * 2
    fixed = make_task_env(config_for_protocol("fixed-variation", task="drawer-open-v3", max_episode_steps=5))
    first = fixed.reset()[0]
    assert np.array_equal(first, fixed.reset()[0])


def test_expert_demo_with_action_repeat_is_half_as_long():
    once = record_expert_demo("drawer-open-v3", max_steps=150, render=False)
    twice = record_expert_demo("drawer-open-v3", max_steps=150, render=False, action_repeat=2)
    assert once is not None and twice is not None
    assert twice.num_steps < 0.7 * once.num_steps


def test_evaluation_envs_cycle_through_every_variation_in_the_same_order():
    config = config_for_protocol("paper", task="drawer-open-v3", max_episode_steps=5)

    def variations(env, count):
        return [env.reset()[1]["task_variation"] for _ in range(count)]

    first = variations(make_task_env(config, evaluation=True), 50)
    assert sorted(first) == list(range(50))
    assert variations(make_task_env(config, evaluation=True), 50) == first  # every evaluation sees the same ones
    assert variations(make_task_env(config), 50) != first


def test_full_length_demos_keep_the_episode_or_hold_the_success_where_the_expert_drifts_off():
    kept = record_expert_demo("button-press-topdown-v3", max_steps=150, render=False, action_repeat=2,
                              full_length=True)
    assert kept is not None and kept.num_steps == 150 and kept.infos["success"][-1] == 1.0
    assert kept.observations.shape == (151, 39)
    held = record_expert_demo("door-open-v3", max_steps=150, render=False, action_repeat=2, full_length=True)
    cut = record_expert_demo("door-open-v3", max_steps=150, render=False, action_repeat=2)
    assert held is not None and cut is not None and cut.num_steps < 150
    assert held.num_steps == 150 and held.infos["success"][-1] == 1.0  # the expert alone pulls the door past
    first = int(np.argmax(held.infos["success"]))
    assert first == int(np.argmax(cut.infos["success"]))
    assert np.array_equal(held.observations[:first + 7], cut.observations[:first + 7])  # the expert's own steps
    still = held.actions[first + 6:]
    assert np.all(still[:, :3] == 0) and np.all(still[:, 3] == held.actions[first + 5, 3])
    env = make_metaworld_env("door-open-v3", max_steps=150, action_repeat=2, task_variation=0)
    replayed = [env.reset()[0]] + [env.step(action)[0] for action in held.actions]
    assert np.abs(np.asarray(replayed) - held.observations).max() < 1e-3


def test_expert_demos_store_the_observations_the_env_gave():
    """door-open's scripted expert shifts the handle's x in the observation it is given by 5 cm; the demo must
    keep what the env returned (replaying its actions gives the same states)."""
    demo = record_expert_demo("door-open-v3", max_steps=150, render=False, action_repeat=2)
    env = make_metaworld_env("door-open-v3", max_steps=150, action_repeat=2, task_variation=0)
    replayed = [env.reset()[0]] + [env.step(action)[0] for action in demo.actions]
    assert np.abs(np.asarray(replayed) - demo.observations).max() < 1e-3

"""Every Meta-World v3 task with the defaults: its expert's demo, its key-state flags, its object slots."""

import json

import numpy as np
import pytest
from clitools import invoke

from koi_sb3.keystates.semantic import InfoFlagSemantic
from koi_sb3.runs.config import TrainConfig
from koi_sb3.suites.metaworld import collect_expert_demos, progress_flags
from koi_sb3.suites.metaworld.env import PAPER_TASKS, available_tasks
from koi_sb3.suites.metaworld.features import SECOND_OBJECT_TASKS, RelativeMetaWorldFeatures, relative_state

# The flags the paper's tasks used before the rule: the rule must give them back on their demos.
PAPER_TASK_FLAGS = {
    "bin-picking-v3": ("near_object", "grasp_success", "success"),
    "button-press-topdown-v3": ("near_object", "success"),
    "door-open-v3": ("success",),
    "door-unlock-v3": ("near_object", "success"),
    "drawer-close-v3": ("success",),
    "drawer-open-v3": ("near_object", "success"),
}


def paper_protocol_demo(task, tmp_path):
    config = TrainConfig(task=task)
    return collect_expert_demos(task, 1, tmp_path / f"{task}.npz", render=False, action_repeat=config.action_repeat,
                                max_steps=config.max_episode_steps, full_length=True)[0]


def test_there_are_fifty_tasks():
    assert len(available_tasks()) == 50


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_the_flag_rule_gives_the_paper_tasks_their_flags(task, tmp_path):
    assert progress_flags([paper_protocol_demo(task, tmp_path)]) == PAPER_TASK_FLAGS[task]


def test_every_task_has_a_successful_expert_demo_and_the_second_object_slot_is_known(tmp_path):
    """The scripted expert succeeds on every task under the paper protocol; the flags always end in success; the
    tasks whose demos fill the second object's slot are exactly SECOND_OBJECT_TASKS."""
    second_object = set()
    for task in available_tasks():
        demo = paper_protocol_demo(task, tmp_path)
        assert demo.infos["success"].any(), task
        flags = progress_flags([demo])
        assert flags[-1] == "success" and len(set(flags)) == len(flags), (task, flags)
        InfoFlagSemantic(flags)(demo)  # one key state per flag, strictly increasing
        if np.any(demo.observations[:, 11:18] != 0):
            second_object.add(task)
    assert second_object == set(SECOND_OBJECT_TASKS)


def test_progress_flags_need_every_demo_to_reach_a_signal():
    from koi_sb3.demos import Demonstration

    def demo(near, grasp):
        infos = {"near_object": np.array(near), "grasp_success": np.array(grasp), "success": np.array([0, 0, 0, 1])}
        return Demonstration(np.zeros((5, 39)), np.zeros((4, 4)), infos=infos)

    reaches_both = demo([0, 1, 1, 1], [0, 0, 1, 1])
    grasps_first = demo([0, 0, 1, 1], [0, 1, 1, 1])
    assert progress_flags([reaches_both]) == ("near_object", "grasp_success", "success")
    # the two demos reach them in opposite orders: one key state per flag cannot be in time order in both
    assert progress_flags([reaches_both, grasps_first]) == ("near_object", "success")
    assert progress_flags([reaches_both, demo([1, 1, 1, 1], [0, 0, 1, 1])]) == ("grasp_success", "success")
    assert progress_flags([demo([0, 1, 1, 1], [0, 1, 1, 1])]) == ("near_object", "success")  # together: the first
    assert progress_flags([demo([0, 0, 0, 1], [0, 0, 0, 0])]) == ("success",)  # near only with the success
    assert progress_flags([Demonstration(np.zeros((3, 39)), np.zeros((2, 4)))]) == ("success",)


def test_the_second_object_moves_with_the_task_variation_only_in_absolute_terms():
    obs = np.random.default_rng(0).normal(size=(6, 39))
    moved = obs.copy()
    moved[:, [0, 4, 11, 18, 22, 29, 36]] += 0.3  # hand, both objects, their previous frames and the goal
    assert np.allclose(relative_state(moved, second_object=True), relative_state(obs, second_object=True))
    assert relative_state(obs, second_object=True).shape == (6, 21)
    features = RelativeMetaWorldFeatures.fit([obs], second_object=True)
    assert features(obs).shape == (6, 30) and np.allclose(features(moved), features(obs))
    assert np.allclose(features(obs)[:, :17], RelativeMetaWorldFeatures.fit([obs])(obs))


def test_a_second_object_task_trains_from_the_cli_with_both_objects_in_view(tmp_path):
    """hammer-v3 (hammer and nail): collect, key states from the flags its demo reaches, a short run on 21 inputs."""
    demos = tmp_path / "demos"
    assert invoke("collect", "--task", "hammer-v3", "--episodes", "1", "--out", demos).exit_code == 0
    run = tmp_path / "run"
    result = invoke("train", "--task", "hammer-v3", "--demos", demos / "demos.npz", "--steps", "200", "--out", run,
                    "--set", "learning_starts=100", "--set", "batch_size=32", "--bc-steps", "20", "--eval-every", "200",
                    "--eval-episodes", "1")
    assert result.exit_code == 0, result.output
    assert "semantic info (auto: info flags grasp_success, success)" in result.output  # the hand starts near
    assert len(json.loads((run / "keystates.json").read_text())["demos"][0]["semantic"]) == 2
    from koi_sb3.learner.algorithm import KOIDDPG

    assert KOIDDPG.load(run / "final_model.zip").observation_space.shape == (21,)


@pytest.mark.slow
@pytest.mark.parametrize("task", ["pick-place-v3", "assembly-v3", "stick-pull-v3", "sweep-into-v3"])
def test_tasks_outside_the_paper_train_from_the_cli(task, tmp_path):
    demos = tmp_path / "demos"
    assert invoke("collect", "--task", task, "--episodes", "1", "--out", demos).exit_code == 0
    run = tmp_path / "run"
    result = invoke("train", "--task", task, "--demos", demos / "demos.npz", "--steps", "300", "--out", run,
                    "--set", "learning_starts=100", "--set", "batch_size=32", "--bc-steps", "50", "--eval-every", "300",
                    "--eval-episodes", "2")
    assert result.exit_code == 0, result.output
    rows = (run / "evaluations.csv").read_text().splitlines()
    assert len(rows) == 3  # header, step 0 and step 300

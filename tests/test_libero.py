"""The LIBERO suite: real LIBERO-Goal envs, installed by .ci/setup_libero.sh from PyPI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from clitools import invoke

from koi_sb3.runs.config import config_for_protocol
from koi_sb3.suites import get_suite
from koi_sb3.suites.libero import LIBERO_GOAL_TASKS, PAPER_TASKS, LiberoEnv

pytestmark = pytest.mark.libero


@pytest.fixture(scope="module")
def bowl_env():
    env = LiberoEnv("put_the_bowl_on_the_plate", seed=0)
    yield env
    env.close()


def test_env_resets_from_an_init_state_and_steps(bowl_env):
    assert bowl_env.init_states.shape == (50, 79)
    observation, info = bowl_env.reset(options={"init_state": 7})
    assert info["init_state"] == 7 and observation.shape == bowl_env.observation_space.shape == (95,)
    first = observation.copy()
    again, _ = bowl_env.reset(options={"init_state": 7})
    np.testing.assert_allclose(again, first, atol=1e-6)  # an init state is a fixed start
    observation, reward, terminated, truncated, info = bowl_env.step(np.array([0, 0, -1, 0, 0, 0, -1], np.float32))
    assert observation.shape == (95,) and not terminated and not truncated
    assert info["is_success"] is False and np.isfinite(reward)
    assert not np.allclose(observation[:39], first[:39])  # the arm moved


def test_evaluation_env_cycles_through_all_init_states():
    env = LiberoEnv("put_the_bowl_on_the_plate", cycle=True, seed=3, hard_reset=False)  # the order is the same
    seen = [env.reset()[1]["init_state"] for _ in range(50)]
    assert env.simulation_env.hard_reset is False
    env.close()
    assert sorted(seen) == list(range(50))


@pytest.mark.slow
def test_a_saved_state_renders_the_frame_it_had(bowl_env):
    env = LiberoEnv("put_the_bowl_on_the_plate", camera_size=32, seed=0)
    env.reset(options={"init_state": 3})
    for _ in range(5):
        env.step(np.array([0.5, 0, -0.5, 0, 0, 0, -1], np.float32))
    moving_frame, moving_state = env.render(), env.sim_state()
    for _ in range(20):
        env.step(np.zeros(7, np.float32))  # the arm comes to rest
    frame, state = env.render(), env.sim_state()
    for _ in range(10):
        env.step(np.array([-0.5, 0.5, 0.5, 0, 0, 0, 1], np.float32))
    assert not np.array_equal(env.render(), frame)  # the arm moved
    np.testing.assert_array_equal(env.render_state(state), frame)
    # In motion the live frame is sampled inside the control step, a little before its last state.
    assert (env.render_state(moving_state) == moving_frame).mean() > 0.9
    env.close()
    with pytest.raises(ValueError, match="camera_size"):
        bowl_env.render_state(state)  # made without a camera


def test_suite_preset_and_pixels_plus_state():
    config = config_for_protocol("libero", suite="libero", task=PAPER_TASKS[0], obs="pixels+state")
    assert (config.max_episode_steps, config.action_repeat, config.frame_stack, config.image_size) == (200, 1, 1, 128)
    assert (config.num_demos, config.success_bonus, config.learner_kwargs) == (5, 5.0, {})  # the learner is koi
    env = get_suite("libero").make_env(config)
    observation, _ = env.reset()
    assert observation["pixels"].shape == (3, 128, 128) and observation["pixels"].dtype == np.uint8
    assert observation["state"].shape == (95,)
    # Upright: the table (bottom rows) is brighter than the dark background behind the robot (top rows).
    image = observation["pixels"].astype(float).mean(axis=0)
    assert image[-32:].mean() > image[:32].mean()
    env.close()


def test_unknown_task_names_the_tasks():
    with pytest.raises(ValueError, match="unknown LIBERO-Goal task 'put_the_bowl_on_the_sofa'; the tasks are: "):
        get_suite("libero").check_task("put_the_bowl_on_the_sofa")
    assert len(LIBERO_GOAL_TASKS) == 10 and set(PAPER_TASKS) <= set(LIBERO_GOAL_TASKS)


def test_cli_dry_run_shows_the_libero_preset():
    result = invoke("train", "--suite", "libero", "--task", "put_the_bowl_on_the_plate", "--dry-run")
    assert result.exit_code == 0, result.output
    config = json.loads(result.output)
    assert config["suite"] == "libero" and config["protocol"] == "libero" and config["max_episode_steps"] == 200


@pytest.mark.slow
@pytest.mark.parametrize("task", PAPER_TASKS)
def test_scripted_expert_succeeds_on_each_paper_task_with_subgoal_flags(tmp_path, task):
    from koi_sb3.demos import load_demos
    from koi_sb3.suites.libero import collect_expert_demos

    demos = collect_expert_demos(task, 1, tmp_path / "demos.npz", image_size=32)
    demo = load_demos(tmp_path / "demos.npz")[0]
    assert demo.num_steps <= 200 and demo.infos["is_success"][-1] == 1.0
    assert demo.frames.shape == (demo.num_states, 32, 32, 3) and demo.observations.shape[1] == 95
    grasped, above = demo.infos["grasped"], demo.infos["above_target"]
    assert grasped.any() and above.any()
    assert np.argmax(grasped) <= np.argmax(above) < np.argmax(demo.infos["is_success"])
    assert demos[0].num_steps == demo.num_steps


def test_cli_collects_libero_expert_demos_and_refuses_a_task_without_expert(tmp_path):
    out = tmp_path / "demos"
    result = invoke("collect", "--suite", "libero", "--task", "put_the_bowl_on_the_stove", "--episodes", "1",
                    "--image-size", "32", "--out", out)
    assert result.exit_code == 0, result.output
    assert "wrote 1 demo(s) of put_the_bowl_on_the_stove" in result.output
    result = invoke("train", "--suite", "libero", "--task", "turn_on_the_stove",
                    "--out", tmp_path / "run")
    assert result.exit_code == 2 and "no scripted expert" in result.output and not (tmp_path / "run").exists()


@pytest.mark.slow
def test_key_states_on_a_libero_demo_from_flags_indices_and_a_vlm(tmp_path):
    """The three semantic sources on a recorded wine-bottle demo: the BDDL subgoal flags, manual
    indices, and the VLM source on the demo's rendered frames (a real server on loopback)."""
    from dataclasses import replace

    from vlm_server import ScriptedServer

    from koi_sb3.runs.pipeline import key_states_for
    from koi_sb3.suites.libero import collect_expert_demos

    task = "put_the_wine_bottle_on_top_of_the_cabinet"
    demo = collect_expert_demos(task, 1, tmp_path / "demos.npz", image_size=32)[0]
    config = config_for_protocol("libero", suite="libero", task=task, semantic="info")
    flags = key_states_for(config, [demo])[0]
    first = [int(np.argmax(demo.infos[name])) + 1 for name in ("grasped", "above_target", "is_success")]
    assert flags.semantic == tuple(first) and flags.motion_source["source"] == "flow"

    manual = key_states_for(replace(config, semantic="manual", semantic_indices=(10, 40)), [demo])[0]
    assert manual.semantic == (10, 40)

    pytest.importorskip("openai")
    answers = [json.dumps({"subgoals": ["grasp the bottle", "the bottle is on the cabinet"]}),
               json.dumps({"frames": [2, 6]})]
    server = ScriptedServer([("json", answer) for answer in answers])
    try:
        vlm_config = replace(config, semantic="vlm", vlm_model="test-model", vlm_base_url=server.url,
                             vlm_cache_dir=str(tmp_path / "cache"))
        with pytest.MonkeyPatch.context() as patch:
            patch.setenv("OPENAI_API_KEY", "sk-test")
            chosen = key_states_for(vlm_config, [demo])[0]
    finally:
        server.close()
    decompose, select = server.requests
    assert "put the wine bottle on top of the cabinet" in decompose["messages"][0]["content"]
    images = [part for part in select["messages"][0]["content"] if part["type"] == "image_url"]
    assert len(images) >= 7 and chosen.semantic_source["source"] == "vlm"
    assert len(chosen.semantic) == 2 and 0 < chosen.semantic[0] < chosen.semantic[1] <= demo.num_steps


def _write_config_after(barrier, folder):
    import os

    from koi_sb3.suites import libero

    os.environ["LIBERO_CONFIG_PATH"] = str(folder)
    barrier.wait()
    libero._write_config()


def test_processes_writing_the_config_at_once_all_succeed(tmp_path):
    """pytest-xdist's workers (or two runs) may find the config missing together: each writes it whole."""
    import multiprocessing

    import yaml

    context = multiprocessing.get_context("fork")
    for attempt in range(10):
        folder = tmp_path / str(attempt)
        barrier = context.Barrier(4)
        processes = [context.Process(target=_write_config_after, args=(barrier, folder)) for _ in range(4)]
        for process in processes:
            process.start()
        for process in processes:
            process.join(60)
        assert [p.exitcode for p in processes] == [0, 0, 0, 0]
        assert yaml.safe_load((folder / "config.yaml").read_text())["benchmark_root"].endswith("libero/libero")
        assert sorted(p.name for p in folder.iterdir()) == ["config.yaml"]  # no temporary file left behind


def test_making_libero_envs_prints_nothing_of_robosuite_or_libero():
    """robosuite's macro-file warning and LIBERO's "[info] using task orders" are held back; envs still work."""
    import subprocess
    import sys

    code = ("from koi_sb3.suites.libero import LiberoEnv\n"
            "for _ in range(2):\n"
            "    env = LiberoEnv('put_the_bowl_on_the_plate', seed=0, hard_reset=False)\n"
            "    print('shape', env.reset()[0].shape)\n"
            "    env.close()\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert result.stdout.splitlines() == ["shape (95,)", "shape (95,)"], result.stdout
    assert "macro file" not in result.stderr and "[info]" not in result.stderr, result.stderr

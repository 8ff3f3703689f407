"""The whole pipeline from the CLI on envs that are not Meta-World, with tiny budgets.

Pendulum-v1 with demos from a scripted controller, MountainCarContinuous-v0 with demos
from a saved SB3 model, an env class of this test folder passed as module:Class, and a
Minari dataset; then the bad inputs, each one line, exit 2, nothing left behind.
"""

import json

import gymnasium as gym
import pytest
from clitools import invoke
from envs import pendulum_controller
from stable_baselines3 import DDPG

TINY = ["--set", "learning_starts=100", "--set", "batch_size=32", "--set", "checkpoint_every=150",
        "--set", "diagnostics_every=150", "--bc-steps", "20", "--eval-every", "150", "--eval-episodes", "2"]


def one_line_error(result, *fragments):
    assert result.exit_code == 2, result.output
    assert result.output.count("\n") == 1 and result.output.startswith("error: "), result.output
    for fragment in fragments:
        assert fragment in result.output, result.output


def test_collect_dry_run_shows_the_suite_and_the_protocol_s_action_repeat(tmp_path):
    result = invoke("collect", "--env", "Pendulum-v1", "--policy", "envs:pendulum_controller", "--dry-run",
                    "--out", tmp_path / "d")
    shown = json.loads(result.output)
    assert (shown["suite"], shown["source"], shown["action_repeat"]) == (
        "gymnasium", "policy envs:pendulum_controller", 1)
    shown = json.loads(invoke("collect", "--task", "door-open-v3", "--dry-run", "--out", tmp_path / "d").output)
    assert (shown["suite"], shown["source"], shown["action_repeat"]) == ("metaworld", "the suite's scripted expert", 2)
    assert not (tmp_path / "d").exists()


def test_pendulum_with_a_scripted_controller(tmp_path):
    demos = tmp_path / "demos"
    result = invoke("collect", "--env", "Pendulum-v1", "--policy", "envs:pendulum_controller", "--episodes", 2,
                    "--max-episode-steps", 50, "--out", demos)
    assert result.exit_code == 0 and "every episode was kept" in result.output, result.output
    result = invoke("keystates", demos / "demos.npz", "--env", "Pendulum-v1", "--semantic", "uniform")
    assert result.exit_code == 0 and (demos / "demos.keystates.json").is_file(), result.output
    assert json.loads((demos / "demos.keystates.json").read_text())["demos"][0]["motion_source"]["source"] == "state"
    run = tmp_path / "run"
    result = invoke("train", "--env", "Pendulum-v1", "--demos", demos / "demos.npz", "--steps", 300, "--semantic",
                    "uniform", "--set", "max_episode_steps=50", "--keep-buffer", "--out", run, *TINY)
    assert result.exit_code == 0 and "final evaluation" in result.output, result.output
    config = json.loads((run / "config.json").read_text())
    assert (config["suite"], config["task"], config["protocol"], config["features"]) == (
        "gymnasium", "Pendulum-v1", "native", "standardized")
    assert [line.split(",")[0] for line in (run / "evaluations.csv").read_text().split()[1:]] == ["0", "150", "300"]
    result = invoke("train", "--out", run, "--resume", "--steps", 450)
    assert result.exit_code == 0, result.output
    assert (run / "evaluations.csv").read_text().split()[-1].startswith("450,")
    result = invoke("evaluate", run / "final_model.zip", "--episodes", 2, "--save-rollout", tmp_path / "roll.npz")
    assert result.exit_code == 0 and "Pendulum-v1" in result.output, result.output
    result = invoke("reward", demos / "demos.npz", tmp_path / "roll.npz", "--env", "Pendulum-v1",
                    "--out", tmp_path / "ot.png")
    assert result.exit_code == 0 and (tmp_path / "ot.png").is_file(), result.output
    result = invoke("plot", run, "--env", "Pendulum-v1", "--out", tmp_path / "curves.png")
    assert result.exit_code == 0 and (tmp_path / "curves.png").is_file(), result.output
    one_line_error(invoke("plot", run, "--env", "MountainCarContinuous-v0", "--out", tmp_path / "none.png"),
                   "none of the run directories is a run of 'MountainCarContinuous-v0'")


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Saved SB3 models (untrained): one for MountainCarContinuous-v0, one for Pendulum-v1."""
    folder = tmp_path_factory.mktemp("models")
    for name in ("MountainCarContinuous-v0", "Pendulum-v1"):
        DDPG("MlpPolicy", gym.make(name), policy_kwargs={"net_arch": [8]}, seed=0).save(folder / f"{name}.zip")
    return folder


def test_mountain_car_with_demos_from_a_saved_sb3_model(tmp_path, models):
    demos = tmp_path / "demos"
    result = invoke("collect", "--env", "MountainCarContinuous-v0", "--policy", models / "MountainCarContinuous-v0.zip",
                    "--episodes", 1, "--max-episode-steps", 60, "--out", demos)
    assert result.exit_code == 0, result.output
    run = tmp_path / "run"
    result = invoke("train", "--env", "MountainCarContinuous-v0", "--demos", demos / "demos.npz", "--steps", 150,
                    "--method", "rot", "--set", "max_episode_steps=60", "--out", run, *TINY)
    assert result.exit_code == 0 and (run / "final_model.zip").is_file(), result.output


def test_an_env_class_from_a_module_with_kwargs_and_info_subgoals(tmp_path):
    env = ["--env", "envs:ContinuousCartPole", "--env-kwargs", '{"max_steps": 40}']
    demos = tmp_path / "demos"
    result = invoke("collect", *env, "--policy", "envs:expert_action", "--episodes", 1, "--frames", "--out", demos)
    assert result.exit_code == 0 and "1 of 1 episodes succeeded" in result.output, result.output
    run = tmp_path / "run"
    result = invoke("train", *env, "--demos", demos / "demos.npz", "--steps", 150, "--subgoal-keys",
                    "centred,is_success", "--out", run, *TINY)
    assert result.exit_code == 0, result.output
    keys = json.loads((run / "keystates.json").read_text())["demos"][0]
    assert keys["semantic_source"] == {"source": "info", "flags": ["centred", "is_success"],
                                       "chosen": "auto: info flags centred, is_success"}
    assert keys["motion_source"]["source"] == "flow"  # the demo has frames
    assert [row.split(",")[0] for row in (run / "evaluations.csv").read_text().split()[1:]] == ["0", "150"]


def test_a_minari_dataset_import(tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    recorder = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=20))
    for episode in range(3):
        observation, _ = recorder.reset(seed=episode)
        for _ in range(20):
            observation, *_ = recorder.step(pendulum_controller(observation))
    recorder.create_dataset(dataset_id="pendulum/scripted-v0", algorithm_name="pendulum_controller")
    result = invoke("collect", "--minari", "pendulum/scripted-v0", "--env", "Pendulum-v1", "--episodes", 2,
                    "--out", tmp_path / "demos")
    assert result.exit_code == 0 and "wrote 2 demo(s) of Pendulum-v1 (20, 20 steps)" in result.output, result.output
    assert f"to {tmp_path / 'demos' / 'demos.npz'}\n" in result.output  # one line off a terminal, not cut at 80
    one_line_error(invoke("collect", "--minari", "pendulum/scripted-v0", "--env", "MountainCarContinuous-v0",
                          "--out", tmp_path / "bad"),
                   "Minari dataset 'pendulum/scripted-v0' has observation space", "but the env's is")
    one_line_error(invoke("collect", "--minari", "pendulum/nope-v0", "--out", tmp_path / "bad"),
                   "no local Minari dataset 'pendulum/nope-v0'", "nothing is downloaded")
    assert not (tmp_path / "bad").exists()


def test_bad_input_is_one_line_and_leaves_nothing(tmp_path, models):
    out = tmp_path / "out"
    one_line_error(invoke("collect", "--env", "Pendulm-v1", "--policy", "envs:pendulum_controller", "--out", out),
                   "unknown gymnasium env 'Pendulm-v1'", "did you mean Pendulum-v1?")
    one_line_error(invoke("train", "--env", "no_such_package.envs:Reach", "--demos", "d.npz", "--out", out),
                   "cannot import env entry point 'no_such_package.envs:Reach'")
    one_line_error(invoke("collect", "--env", "MountainCarContinuous-v0", "--policy", models / "Pendulum-v1.zip",
                          "--out", out), "Pendulum-v1.zip acts in observation space", "but the env's is")
    demos = tmp_path / "demos"
    assert invoke("collect", "--env", "Pendulum-v1", "--policy", "envs:pendulum_controller", "--max-episode-steps",
                  20, "--out", demos).exit_code == 0
    one_line_error(invoke("train", "--env", "MountainCarContinuous-v0", "--demos", demos / "demos.npz", "--out", out,
                          "--semantic", "uniform"),
                   "does not fit env 'MountainCarContinuous-v0'", "demo 0 has 3 values per observation, the env 2")
    one_line_error(invoke("train", "--env", "Pendulum-v1", "--out", out),
                   "suite gymnasium has no scripted expert for 'Pendulum-v1'", "set `--demos`")
    one_line_error(invoke("train", "--env", "Pendulum-v1", "--task", "drawer-open-v3", "--out", out),
                   "both name the env")
    one_line_error(invoke("train", "--env", "Pendulum-v1", "--demos", demos / "demos.npz", "--set",
                          "features=relative", "--out", out), "features for suite gymnasium 'relative'")
    one_line_error(invoke("train", "--env", "Pendulum-v1", "--env-kwargs", "[1]", "--out", out),
                   "--env-kwargs must be a JSON object")
    assert not out.exists()


def test_pendulum_from_the_defaults_picks_key_states_without_flags_and_reads_returns(tmp_path):
    """Demos that record no info flag: semantic=auto takes uvd and says so; an env without success is read by its
    return; config.json counts the demos the run used; the BC phase reports off a terminal."""
    demos = tmp_path / "demos"
    result = invoke("collect", "--env", "Pendulum-v1", "--policy", "envs:pendulum_controller", "--episodes", 3,
                    "--max-episode-steps", 50, "--out", demos)
    assert result.exit_code == 0, result.output
    run = tmp_path / "run"
    result = invoke("train", "--env", "Pendulum-v1", "--demos", demos / "demos.npz", "--steps", 300,
                    "--set", "max_episode_steps=50", "--out", run, *TINY)
    assert result.exit_code == 0, result.output
    assert "key states: semantic uvd (auto: the demos record no info flag 'is_success'" in result.output
    assert "BC pretraining: 20/20 steps" in result.output  # CliRunner is no terminal
    assert "success rate 0%" not in result.output and "(the env reports no success)" in result.output
    assert json.loads((run / "config.json").read_text())["num_demos"] == 3
    assert json.loads((run / "keystates.json").read_text())["demos"][0]["semantic_source"]["source"] == "uvd"
    rows = (run / "evaluations.csv").read_text().split()[1:]
    assert [row.split(",")[1] for row in rows] == ["", "", ""]  # success unknown, not 0
    from koi_sb3.runs.plots import learning_curve_data

    curve = learning_curve_data([run])
    assert {r["metric"] for r in curve} == {"mean_return"} and curve[0]["mean"] < 0
    result = invoke("plot", run, "--out", tmp_path / "curves.png")
    assert result.exit_code == 0 and "return -" in result.output, result.output
    one_line_error(invoke("train", "--env", "Pendulum-v1", "--demos", demos / "demos.npz", "--semantic", "info",
                          "--out", tmp_path / "info"),
                   "info flag 'is_success' is not recorded in the demonstration (recorded: none)",
                   "`--subgoal-keys`", "semantic auto")
    assert not (tmp_path / "info").exists()

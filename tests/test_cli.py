import csv
import json

import numpy as np
import pytest
import torch
from clitools import invoke

from koi_sb3.demos import load_demos
from koi_sb3.learner.algorithm import KOIDDPG
from koi_sb3.runs.config import TrainConfig, with_settings
from koi_sb3.runs.pipeline import train
from koi_sb3.runs.run_dir import cpu_record, describe_cpu
from koi_sb3.suites import get_suite
from koi_sb3.suites.metaworld.features import relative_state

TINY = ["--set", "max_episode_steps=60", "--set", "learning_starts=100", "--set", "batch_size=64",
        "--set", "checkpoint_every=200", "--set", "diagnostics_every=200", "--bc-steps", "20", "--eval-every", "200",
        "--eval-episodes", "1"]


@pytest.mark.parametrize("command", ["collect", "keystates", "train", "evaluate", "plot", "reward", "diagnose"])
def test_every_command_has_help(command):
    result = invoke(command, "--help")
    assert result.exit_code == 0 and "Usage" in result.output


def test_unknown_task_lists_valid_ones(tmp_path):
    result = invoke("collect", "--task", "drawer-opn-v3", "--out", tmp_path)
    assert result.exit_code == 2
    assert "unknown Meta-World task 'drawer-opn-v3' (did you mean drawer-open-v3" in result.output
    assert "valid tasks: assembly-v3" in result.output


def test_help_shows_square_brackets_as_written():
    result = invoke("--help")
    assert result.exit_code == 0 and "Run every combination of a spec's [grid]" in " ".join(result.output.split())


def test_small_bad_inputs(tmp_path, demo_file):
    result = invoke("collect", "--task", "drawer-opn-v3", "--out", tmp_path / "new")
    assert result.exit_code == 2 and not (tmp_path / "new").exists()
    result = invoke("reward", demo_file, tmp_path / "nope.npz")
    assert result.exit_code == 2 and "rollout file" in result.output and "demo file" not in result.output
    model = tmp_path / "model.zip"
    model.write_bytes(b"")
    result = invoke("evaluate", model, "--episodes", "0")
    assert result.exit_code == 2 and "--episodes must be >= 1" in result.output
    result = invoke("train", "--steps", "100", "--out", tmp_path / "r", "--demos", demo_file, "--bc-steps", "1",
                    "--eval-episodes", "1", "--set", "max_episode_steps=50")
    assert result.exit_code == 0 and "makes no update" in result.output


def test_unwritable_output_is_named(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = invoke("collect", "--out", blocker / "demos")
    assert result.exit_code == 1 and "cannot create the output folder" in result.output


def test_bad_train_options(tmp_path):
    result = invoke("train", "--method", "gail", "--out", tmp_path / "r", "--dry-run")
    assert result.exit_code == 2 and "unknown method 'gail'" in result.output
    result = invoke("train", "--set", "colour=red", "--dry-run")
    assert result.exit_code == 2 and "--set colour=red: unknown config field colour; the fields and learner settings" \
        in result.output
    result = invoke("train", "--set", "bc_alfa=0.1", "--dry-run")
    assert result.exit_code == 2 and "unknown config field bc_alfa (did you mean bc_alpha?)" in result.output
    result = invoke("train", "--indices", "a,b", "--dry-run")
    assert result.exit_code == 2 and "comma-separated integers" in result.output


@pytest.mark.parametrize(("setting", "message"), [
    ("net_arch=1024,1024", "a list of layer widths such as [256, 256]"),
    ("net_arch=1024", "a list of layer widths"),
    ("steps=1e3", "an integer"),
    ("learning_rate=fast", "a number"),
    ("critic_layer_norm=1", "true or false"),
    ("task_variation=two", "an integer or null"),
])
def test_set_values_are_type_checked_when_parsed(setting, message):
    result = invoke("train", "--set", setting, "--dry-run")
    assert result.exit_code == 2 and message in result.output and setting.split("=")[0] in result.output


def test_dry_run_shows_what_it_resolved(tmp_path):
    data = json.loads(invoke("train", "--method", "koi-no-mcm", "--set", "learning_rate=1", "--set",
                             "task_variation=null", "--out", tmp_path / "r", "--dry-run").output)
    assert data["out"] == str(tmp_path / "r") and data["resolved_motion"] == "none"
    assert data["resolved_semantic"] == "auto"  # resolved on the demos, when the run has them
    assert data["learner_kwargs"]["learning_rate"] == 1.0 and data["task_variation"] is None


def test_dry_run_prints_resolved_config():
    result = invoke("train", "--method", "rot", "--steps", "123", "--set", "n_critics=1", "--dry-run")
    assert result.exit_code == 0
    data = json.loads(result.output)
    assert data["method"] == "rot" and data["steps"] == 123 and data["learner_kwargs"] == {"n_critics": 1}
    assert data["resolved_learner"]["n_critics"] == 1 and data["format"] == 2
    assert data["versions"]["stable-baselines3"] and "git_revision" in data
    assert data["cpu"] == cpu_record()  # runs of one config part on CPUs that round differently


def test_the_cpu_record_reads_the_first_processor(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\ncpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC\n"
                       "flags\t\t: fpu sse2 avx2 fma\n\nprocessor\t: 1\nmodel name\t: other\n")
    record = cpu_record(cpuinfo)
    assert record == {"model_name": "AMD EPYC", "family": 25, "model": 1, "speed_flags": ["avx2"]}
    assert describe_cpu(record) == "AMD EPYC (family 25 model 1; avx2)"
    missing = cpu_record(tmp_path / "missing")
    assert missing == {"model_name": None, "family": None, "model": None, "speed_flags": []}
    assert describe_cpu(missing) == "unknown CPU" and describe_cpu(None) is None


def test_protocol_presets_and_explicit_options():
    paper = json.loads(invoke("train", "--dry-run").output)
    assert paper["protocol"] == "paper" and paper["task_variation"] is None and paper["action_repeat"] == 2
    assert (paper["bc_steps"], paper["eval_episodes"], paper["learner"], paper["learner_kwargs"]) == (
        50_000, 50, "koi", {})
    learner = paper["resolved_learner"]
    assert (learner["learning_starts"], learner["bc_weight_mode"], learner["target_noise_clip"]) == (
        6000, "qfilter", 0.3)
    assert (learner["proposals"], learner["critic_layer_norm"], learner["demo_batch_fraction"]) == (
        "calibrated", True, 0.5)
    assert paper["resolved_torch_threads"] == 1  # auto: one thread for state runs
    for pixels in (["--obs", "pixels"], ["--set", "obs=pixels"]):  # however obs is given
        config = json.loads(invoke("train", *pixels, "--dry-run").output)
        resolved = config["resolved_learner"]
        assert (resolved["proposals"], resolved["critic_layer_norm"], resolved["demo_batch_fraction"]) == (
            "calibrated-mixed", False, 0.0)
    assert config["resolved_torch_threads"] == torch.get_num_threads()  # pixels keep torch's default
    three = json.loads(invoke("train", "--obs", "pixels", "--set", "torch_threads=3", "--dry-run").output)
    assert three["resolved_torch_threads"] == 3 and three["learner_kwargs"] == {"torch_threads": 3}
    negative = invoke("train", "--set", "torch_threads=-1", "--dry-run")
    assert negative.exit_code != 0 and "torch_threads" in negative.output and ">= 0" in negative.output
    off = json.loads(invoke("train", "--set", "demo_batch_fraction=0", "--dry-run").output)["resolved_learner"]
    assert (off["critic_layer_norm"], off["demo_batch_fraction"]) == (True, 0.0)
    public = json.loads(invoke("train", "--learner", "paper", "--dry-run").output)["resolved_learner"]
    assert (public["proposals"], public["critic_layer_norm"], public["demo_batch_fraction"]) == ("off", False, 0.0)
    fixed = json.loads(invoke("train", "--protocol", "fixed-variation", "--bc-steps", "300", "--dry-run").output)
    assert fixed["task_variation"] == 0 and fixed["action_repeat"] == 1 and fixed["bc_steps"] == 300
    assert fixed["resolved_learner"] == learner  # a protocol says nothing about the learner
    assert paper["keep_replay_buffer"] is False
    assert json.loads(invoke("train", "--keep-buffer", "--dry-run").output)["keep_replay_buffer"] is True
    result = invoke("train", "--protocol", "papr", "--dry-run")
    assert result.exit_code == 2 and "unknown --protocol 'papr'" in result.output and "fixed-variation" in result.output
    result = invoke("train", "--learner", "ibrl", "--dry-run")
    assert result.exit_code == 2 and "unknown learner 'ibrl'; choose one of koi, paper" in result.output


def test_a_format_1_config_migrates_to_its_learner_or_is_refused():
    from koi_sb3.runs.config import config_from_json

    assert config_from_json(TrainConfig(steps=5).to_json()) == TrainConfig(steps=5)
    format_1 = {"protocol": "paper", "task": "door-open-v3", "steps": 100, "bc_steps": 2000, "learning_starts": 6000,
                "bc_proposals": True, "proposal_margin": "calibrated", "margin_probes": "auto",
                "resolved_margin_probes": "pure", "critic_layer_norm": "auto", "resolved_critic_layer_norm": True,
                "demo_batch_fraction": "auto", "resolved_demo_batch_fraction": 0.5, "bc_alpha": 0.05,
                "net_arch": [256, 256], "return_gate": 0, "return_gate_z": 1.0, "held": "ignored"}
    migrated = config_from_json(format_1)
    assert (migrated.task, migrated.steps, migrated.learner, migrated.learner_kwargs) == (
        "door-open-v3", 100, "koi", {"bc_alpha": 0.05})
    public = config_from_json({**format_1, "bc_proposals": False, "resolved_critic_layer_norm": False,
                               "resolved_demo_batch_fraction": 0.0, "bc_alpha": 0.03})
    assert public.resolved_learner() == TrainConfig(learner="paper").resolved_learner()
    with pytest.raises(ValueError, match="made with `return_gate=3`, an option this koi-sb3 no longer has"):
        config_from_json({**format_1, "return_gate": 3})
    with pytest.raises(ValueError, match=r"config\.json has format 7"):
        config_from_json({**format_1, "format": 7})


def test_every_suite_gets_the_same_learner_and_only_meta_world_maps_its_inputs():
    from koi_sb3.runs.config import config_for_protocol
    from koi_sb3.runs.pipeline import learner_inputs

    paper = config_for_protocol("paper", task="drawer-open-v3")
    native = config_for_protocol("native", suite="gymnasium", task="Pendulum-v1")
    get_suite("gymnasium").check(native)
    assert paper.resolved_learner() == native.resolved_learner() == TrainConfig().resolved_learner()
    assert learner_inputs(paper)(np.zeros(39)).shape == (11,) and learner_inputs(native)(np.zeros(3)).shape == (3,)
    pixels = config_for_protocol("paper", task="drawer-open-v3", obs="pixels")
    assert get_suite("metaworld").input_map(pixels) is None  # auto: relative only for state vectors
    fixed = config_for_protocol("fixed-variation", task="drawer-open-v3")
    assert (fixed.policy_inputs, fixed.demo_length) == ("observation", "cut")
    with pytest.raises(ValueError, match=r"`demo_batch_fraction` must be in \[0, 1\), got 1.0"):
        TrainConfig(learner_kwargs={"demo_batch_fraction": 1.0})
    with pytest.raises(ValueError, match="unknown proposals 'pure'; choose one of off, ibrl, calibrated"):
        with_settings(paper, proposals="pure")
    assert with_settings(paper, proposals="ibrl").resolved_learner()["proposals"] == "ibrl"


def test_keystates_command(demo_file):
    result = invoke("keystates", demo_file, "--semantic", "info", "--motion", "flow")
    assert result.exit_code == 0, result.output
    saved = json.loads(demo_file.with_name("demos.keystates.json").read_text())
    assert saved["index_base"] == 0 and len(saved["demos"][0]["semantic"]) == 2
    assert demo_file.with_name("demos.keystates.png").exists() and demo_file.with_name("demos.marginal.png").exists()
    result = invoke("keystates", demo_file, "--semantic", "manual", "--indices", "5,500")
    assert result.exit_code == 2 and "0-based" in result.output


def test_train_evaluate_reward_plot(demo_file, tmp_path):
    run = tmp_path / "run"
    result = invoke("train", "--steps", "400", "--out", run, "--demos", demo_file, *TINY)
    assert result.exit_code == 0, result.output
    for name in ("config.json", "keystates.json", "evaluations.csv", "final_model.zip", "learning_curve.png",
                 "diagnostics.png", "logs/from_step_0/progress.csv", "checkpoints/latest.zip"):
        assert (run / name).exists(), name
    steps = [int(row["step"]) for row in csv.DictReader((run / "evaluations.csv").open())]
    assert steps == [0, 200, 400]
    assert not (run / "checkpoints" / "latest_replay_buffer.pkl").exists()  # finished: nothing will resume it
    assert not list((run / "checkpoints").glob("step_*.zip"))  # keep_checkpoints is off by default
    again = invoke("train", "--steps", "400", "--out", run, "--demos", demo_file)
    assert again.exit_code == 2 and "already holds a finished run of 400 steps: pass `--overwrite`" in again.output
    assert "`--resume` with a larger `--steps`" in again.output and "`--keep-buffer`" in again.output
    (run / "notes.txt").write_text("mine")
    again = invoke("train", "--steps", "400", "--out", run, "--demos", demo_file, "--overwrite", *TINY)
    assert again.exit_code == 0, again.output
    assert [int(row["step"]) for row in csv.DictReader((run / "evaluations.csv").open())] == [0, 200, 400]
    assert (run / "notes.txt").read_text() == "mine"  # only the run's own files are replaced
    again = invoke("train", "--out", run, "--resume")
    assert again.exit_code == 2 and "is a finished run of 400 steps: give a larger `--steps`" in again.output
    assert "`--keep-buffer`" in again.output and "pass `--overwrite`" in again.output

    rollout = tmp_path / "rollout.npz"
    result = invoke("evaluate", run / "final_model.zip", "--episodes", "1", "--save-rollout", rollout)
    assert result.exit_code == 0 and "success rate" in result.output and rollout.exists()
    invoke("keystates", demo_file)
    result = invoke("reward", demo_file, rollout, "--out", tmp_path / "ot.png")
    assert result.exit_code == 0 and "KOI" in result.output and (tmp_path / "ot.png").exists()
    result = invoke("plot", run, "--out", tmp_path / "curves.png")
    assert result.exit_code == 0 and (tmp_path / "curves.csv").exists()
    result = invoke("diagnose", run, "--out", tmp_path / "diag[koi].png")  # brackets are not rich markup
    assert result.exit_code == 0 and "diag[koi].png" in result.output and (tmp_path / "diag[koi].png").exists()
    header = next(line for line in result.output.splitlines() if "env step" in line)
    for name in ("q_data", "mc_return", "q_policy", "frac_policy_preferred"):  # whole, though not a tty
        assert name in header, header
    result = invoke("diagnose", tmp_path)
    assert result.exit_code == 2 and "is not a run directory" in result.output


@pytest.mark.slow
def test_relative_policy_inputs_train_on_full_observations_for_the_reward(demo_file, tmp_path):
    """The learner sees 11 relative values; the OT reward, the demos on disk and saved rollouts keep all 39."""
    run = tmp_path / "run"
    result = invoke("train", "--steps", "300", "--out", run, "--demos", demo_file, "--set", "policy_inputs=relative",
                    "--set", "keep_checkpoints=true", *TINY)
    assert result.exit_code == 0, result.output
    kept = sorted(path.name for path in (run / "checkpoints").glob("step_*.zip"))
    assert kept == ["step_200.zip"]  # checkpoint_every=200; the end of the run is final_model.zip and latest.zip
    assert KOIDDPG.load(run / "checkpoints" / kept[0], device="cpu").num_timesteps == 200
    model = KOIDDPG.load(run / "final_model.zip", device="cpu")
    assert model.observation_space.shape == (11,)
    demo = load_demos(demo_file)[0]
    assert np.allclose(model.demo_states[:len(demo.observations)].numpy(), relative_state(demo.observations), atol=1e-6)
    progress = csv.DictReader((run / "logs/from_step_0/progress.csv").open())
    rewards = [float(row["rollout/ot_reward_mean"]) for row in progress if row.get("rollout/ot_reward_mean")]
    assert rewards and all(np.isfinite(rewards))  # the OT reward ran (on the 39 values: its features need them)
    rollout = tmp_path / "rollout.npz"
    result = invoke("evaluate", run / "final_model.zip", "--episodes", "1", "--save-rollout", rollout)
    assert result.exit_code == 0, result.output
    assert load_demos(rollout)[0].observations.shape[1] == 39  # a demo for `koi-sb3 reward`, like any other
    result = invoke("train", "--out", tmp_path / "pixels", "--obs", "pixels", "--set", "policy_inputs=relative")
    assert result.exit_code == 2 and "policy_inputs=relative maps state observations" in result.output


class InterruptAt:
    """The progress protocol of `train`, pressing Ctrl-C at a given step."""

    def __init__(self, step):
        self.step = step

    def start(self, total, done):
        pass

    def advance(self, step):
        if step == self.step:
            raise KeyboardInterrupt

    def evaluated(self, step, result):
        pass


def test_ctrl_c_leaves_a_checkpoint_that_resume_continues(demo_file, tmp_path):
    config = TrainConfig(steps=600, demos=str(demo_file), max_episode_steps=60, bc_steps=20, eval_every=200,
                         eval_episodes=1, checkpoint_every=10_000,
                         learner_kwargs={"learning_starts": 100, "batch_size": 64})
    run = tmp_path / "run"
    first = train(config, run, progress=InterruptAt(350))
    assert first.interrupted and (run / "checkpoints" / "latest.zip").exists()
    state = json.loads((run / "checkpoints" / "state.json").read_text())
    assert state["num_timesteps"] == 350 and state["reward_scale"] > 0
    result = invoke("train", "--out", run, "--resume")
    assert result.exit_code == 0, result.output
    steps = [int(row["step"]) for row in csv.DictReader((run / "evaluations.csv").open())]
    assert steps == [0, 200, 400, 600]
    assert (run / "logs" / "from_step_350" / "progress.csv").exists()
    conflict = invoke("train", "--out", run, "--resume", "--task", "door-open-v3")
    assert conflict.exit_code == 2 and "conflicts" in conflict.output
    assert invoke("train", "--out", run, "--resume", "--set", "seed=3").exit_code == 2
    extend = invoke("train", "--out", run, "--resume", "--steps", "800")  # the buffer was deleted at the end
    assert extend.exit_code == 2 and "--keep-buffer" in extend.output


def test_missing_gl_library_names_the_debian_packages(tmp_path):
    # A GL backend whose library this machine lacks stands in for a machine without libEGL.
    import os
    import subprocess
    import sys

    env = {**os.environ, "MUJOCO_GL": "osmesa"}
    code = "from koi_sb3_cli.main import app; app()"
    result = subprocess.run([sys.executable, "-c", code, "collect", "--out", str(tmp_path)], env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    assert "apt-get install libegl1 libgl1 libegl-mesa0" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.slow
def test_resume_with_steps_extends_a_finished_run(demo_file, tmp_path):
    run = tmp_path / "run"
    first = invoke("train", "--steps", "300", "--out", run, "--demos", demo_file, "--keep-buffer", *TINY)
    assert first.exit_code == 0, first.output
    extended = invoke("train", "--out", run, "--resume", "--steps", "500")
    assert extended.exit_code == 0, extended.output
    steps = [int(row["step"]) for row in csv.DictReader((run / "evaluations.csv").open())]
    assert steps == [0, 200, 300, 400, 500]
    assert json.loads((run / "config.json").read_text())["steps"] == 500


def test_interrupted_or_failed_starts_can_be_run_again(demo_file, tmp_path, monkeypatch):
    from koi_sb3 import KOIDDPG

    run = tmp_path / "run"
    command = ["train", "--steps", "300", "--out", run, "--demos", demo_file, *TINY]
    missing = invoke("train", "--out", run, "--demos", tmp_path / "nope.npz", *TINY)
    assert missing.exit_code == 2 and "does not exist" in missing.output

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:  # Ctrl-C during BC pretraining
        patch.setattr(KOIDDPG, "pretrain_bc", interrupt)
        stopped = invoke(*command)
    assert stopped.exit_code == 130 and "run the same command again" in stopped.output
    assert "error" not in stopped.output
    assert invoke("train", "--out", run, "--resume", "--dry-run").exit_code == 0
    again = invoke(*command)
    assert again.exit_code == 0, again.output
    steps = [int(row["step"]) for row in csv.DictReader((run / "evaluations.csv").open())]
    assert steps == [0, 200, 300]  # nothing left over from the attempts


def test_ctrl_c_during_fine_tuning_exits_130_with_one_message(demo_file, tmp_path, monkeypatch):
    from koi_sb3_cli.progress import TrainingProgress

    def advance(self, step):
        if step >= 150:
            raise KeyboardInterrupt

    monkeypatch.setattr(TrainingProgress, "advance", advance)
    result = invoke("train", "--steps", "300", "--out", tmp_path / "run", "--demos", demo_file, *TINY)
    assert result.exit_code == 130 and "--resume" in result.output and "error" not in result.output


def test_commands_print_no_third_party_warnings(tmp_path):
    import os
    import subprocess
    import sys

    code = "from koi_sb3_cli.main import app; app()"
    result = subprocess.run([sys.executable, "-c", code, "collect", "--out", str(tmp_path)], capture_output=True,
                            text=True, timeout=300, env={**os.environ, "MUJOCO_GL": "egl"})
    assert result.returncode == 0, result.stderr
    assert "Warning" not in result.stderr and "warn(" not in result.stderr


def test_corrupt_input_files_get_one_line_and_leave_a_restartable_run(demo_file, tmp_path):
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(demo_file.read_bytes()[:300])  # truncated
    for command in (["keystates", corrupt], ["train", "--out", tmp_path / "run", "--demos", corrupt, *TINY]):
        result = invoke(*command)
        assert result.exit_code == 2, result.output
        assert str(corrupt) in result.output and "Traceback" not in result.output
        assert len(result.output.strip().splitlines()) == 1, result.output
    keys = tmp_path / "keys.json"
    keys.write_text("[1, 2]")
    result = invoke("reward", demo_file, demo_file, "--keystates", keys)
    assert result.exit_code == 2 and "not a koi-sb3 key-state file" in result.output
    good = invoke("train", "--steps", "200", "--out", tmp_path / "run", "--demos", demo_file, *TINY)
    assert good.exit_code == 0, good.output  # the failed attempt did not block the folder


def test_an_unknown_bc_weight_mode_is_refused_before_anything_is_written(tmp_path):
    result = invoke("train", "--set", "bc_weight_mode=bogus", "--out", tmp_path / "run")
    assert result.exit_code == 2
    assert "unknown bc_weight_mode 'bogus'; choose one of qfilter, constant, linear, off" in result.output
    result = invoke("train", "--set", "bc_loss_form=l3", "--out", tmp_path / "run")
    assert result.exit_code == 2 and "unknown bc_loss_form 'l3'; choose one of gaussian-nll, norm" in result.output
    assert not (tmp_path / "run").exists()


def test_the_cli_keeps_pot_from_loading_jax():
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("POT_BACKEND_DISABLE_")}
    code = ("import sys, koi_sb3_cli, ot; "
            "print('jax' in sys.modules, [type(b).__name__ for b in ot.backend.get_backend_list()])")
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False ['NumpyBackend', 'TorchBackend']"


@pytest.mark.parametrize("given, seen", [(None, "PASSIVE"), ("ACTIVE", "ACTIVE"), ("", None)])
def test_the_cli_sets_a_passive_openmp_wait_policy_before_torch_loads(given, seen):
    # OpenMP reads OMP_WAIT_POLICY once, when torch loads it: the CLI must set it before anything imports torch.
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if given is not None:
        env["OMP_WAIT_POLICY"] = given
    # `koi-sb3` runs koi_sb3_cli.main, and Python runs the package's __init__ before main's imports
    code = "import os, sys, koi_sb3_cli; print(repr((os.environ.get('OMP_WAIT_POLICY'), 'torch' in sys.modules)))"
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == repr((seen, False))  # set, and torch not yet loaded
    assert "libgomp" not in result.stderr  # no complaint about an empty value

"""The benchmark scripts' own logic (their runs are benchmarks, not tests)."""

import ast
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_sample_efficiency_set_wins_over_the_grid_settings_and_refuses_its_own_flags(tmp_path):
    script = load_script("sample_efficiency")
    parser = script.build_parser()
    args = parser.parse_args(["--tasks", "door-open-v3", "--methods", "koi", "rot", "--seeds", "2",
                              "--steps", "20000", "--root", str(tmp_path), "--variant", "v"])
    runs = script.grid_runs(args, script.parse_overrides(parser, ["checkpoint_every=2000", "keep_checkpoints=true"]))
    assert [(run.config.method, run.config.checkpoint_every, run.config.keep_checkpoints) for run in runs] == [
        ("koi", 2000, True), ("rot", 2000, True)]
    assert runs[1].run_dir == tmp_path / "door-open-v3" / "rot[v]" / "seed2"
    assert script.grid_runs(args, {})[0].config.checkpoint_every == 5000  # a quarter of the budget otherwise
    with pytest.raises(SystemExit):
        script.parse_overrides(parser, ["seed=3"])


def write_run(run_dir: Path, margins: list[str], share: str, returns: str) -> Path:
    """A run directory in koi-sb3 train's layout: logs/from_step_0/progress.csv and evaluations.csv."""
    (run_dir / "logs" / "from_step_0").mkdir(parents=True)
    lines = ["bc/loss,bc/step,time/fps,time/total_timesteps,proposals/margin,proposals/actor_share",
             "0.5,100,,,,"]
    lines += [f",,{90 + k},{600 * (k + 1)},{margin},{share}" for k, margin in enumerate(margins)]
    (run_dir / "logs" / "from_step_0" / "progress.csv").write_text("\n".join(lines) + "\n")
    (run_dir / "evaluations.csv").write_text(f"step,success_rate,mean_return,episodes\n0,1.0,{returns},50\n")
    return run_dir


def test_same_run_tells_a_changed_value_from_wall_clock_and_ignored_keys(tmp_path):
    script = load_script("same_run")
    a = write_run(tmp_path / "a", ["0.0", "0.0", "1.5"], "0.9", "2258.28163570562")
    b = write_run(tmp_path / "b", ["0.0", "0.0", "1.25"], "0.8", "2258.28163570562")  # other fps too
    through_two = script.compare_runs(a, b, 1200, {"proposals/actor_share"})
    assert through_two["same"] and through_two["rows_compared"] == 4  # bc 100, steps 600 and 1200, eval 0
    assert sorted(through_two["ignored_differences"]) == ["step 1200", "step 600"]
    assert script.compare_runs(a, b, 1200, set())["differing"] == {
        "step 600": ["proposals/actor_share"], "step 1200": ["proposals/actor_share"]}
    through_three = script.compare_runs(a, b, 1800, {"proposals/actor_share"})
    assert not through_three["same"] and through_three["differing"] == {"step 1800": ["proposals/margin"]}
    c = write_run(tmp_path / "c", ["0.0", "0.0", "1.5"], "0.9", "2258.2816357056")  # one digit less of a return
    assert script.compare_runs(a, c, 1800, set())["differing"] == {"eval 0": ["mean_return"]}


def test_torch_threads_runs_each_setting_in_its_own_environment_and_cleans_up(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(SCRIPTS))  # the script imports its neighbour cost.py, as when run from there
    script = load_script("torch_threads")
    record = tmp_path / "seen.txt"
    probe = ("import os, sys; from pathlib import Path; out = Path(sys.argv[sys.argv.index('--out') + 1]); "
             "out.mkdir(); Path(sys.argv[1]).write_text(repr((sys.argv[2:4], os.environ.get('OMP_WAIT_POLICY'), "
             "os.environ.get('OMP_NUM_THREADS'), str(out))))")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # the user's one-thread setting must not reach the default setting
    seconds = script.timed_run([sys.executable, "-c", probe, str(record)], 0, "PASSIVE")
    settings, policy, threads, run_dir = ast.literal_eval(record.read_text())
    assert seconds > 0 and settings == ["--set", f"torch_threads={os.cpu_count()}"]  # 0: a thread per core
    assert (policy, threads) == ("PASSIVE", None)
    assert not Path(run_dir).exists()  # each run's directory is removed after it is timed
    script.timed_run([sys.executable, "-c", probe, str(record)], 1, None)
    assert ast.literal_eval(record.read_text())[:3] == (["--set", "torch_threads=1"], None, None)
    with pytest.raises(subprocess.CalledProcessError):
        script.timed_run([sys.executable, "-c", "raise SystemExit(3)"], 1, None)


def test_torch_threads_parts_child_gets_its_threads_and_wait_policy(monkeypatch):
    monkeypatch.syspath_prepend(str(SCRIPTS))
    script = load_script("torch_threads")
    monkeypatch.setattr(script, "PARTS_CHILD", "import os, sys; print('noise'); print(repr({'threads': "
                        "float(sys.argv[1]), 'repeats': float(sys.argv[2]), 'passive': "
                        "float(os.environ.get('OMP_WAIT_POLICY') == 'PASSIVE')}))")
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")  # the user's policy must not reach a setting that names none
    assert script.timed_parts(1, None, 2) == {"threads": 1.0, "repeats": 2.0, "passive": 0.0}
    assert script.timed_parts(0, "PASSIVE", 1)["threads"] == float(os.cpu_count() or 1)
    assert script.timed_parts(0, "PASSIVE", 1)["passive"] == 1.0


def test_quickstart_time_runs_each_revision_from_its_own_checkout(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(SCRIPTS))  # it imports benchmarks/cost.py, as when run as a script
    script = load_script("quickstart_time")
    code = "import koi_sb3, koi_sb3_cli; print(koi_sb3.__file__); print(koi_sb3_cli.__file__)"
    with script.checkouts(["HEAD"]) as folders:
        tree = folders["HEAD"] / "tree"
        assert (tree / "setup.cfg").is_file()
        done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=script.launch_env(folders["HEAD"]),
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        files = [Path(line).resolve() for line in done.stdout.split()]
        assert files == [tree.resolve() / "koi_sb3" / "__init__.py", tree.resolve() / "cli" / "__init__.py"]
    assert not tree.exists()  # the worktree is removed
    listed = subprocess.run(["git", "-C", str(SCRIPTS.parent), "worktree", "list"], capture_output=True, text=True)
    assert str(tree) not in listed.stdout
    run = tmp_path / "run"
    (run / "logs" / "from_step_0").mkdir(parents=True)
    (run / "logs" / "from_step_0" / "progress.csv").write_text(
        "bc/loss,bc/step,time/time_elapsed,time/total_timesteps\n0.5,100,,\n,,3,600\n,,61,10000\n")
    assert script.fine_tuning_seconds(run) == 61.0
    bad = subprocess.run([sys.executable, str(SCRIPTS / "quickstart_time.py"), "--revisions", "no-such-revision"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--revisions: 'no-such-revision' is not a commit" in bad.stderr


def test_criteria_refuses_to_pool_one_seed_twice_with_a_message(tmp_path):
    record = {"task": "door-open-v3", "method": "koi[x]", "seeds": 1, "seed_ids": [0],
              "success_at": {"10000": {"mean": 1.0, "std": 0.0}}, "mean_success": {"mean": 1.0, "std": 0.0}}
    for name in ("first", "again"):
        (tmp_path / f"{name}.json").write_text(json.dumps({"results": [record]}))
    done = subprocess.run([sys.executable, str(SCRIPTS / "criteria.py"), str(tmp_path / "first.json"),
                           str(tmp_path / "again.json"), "--pool", "--koi", "koi[x]", "--rot", "rot[x]",
                           "--tasks", "door-open-v3"], capture_output=True, text=True)
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert "door-open-v3 koi[x] both hold seed(s) 0: pool each seed from one results file only" in done.stderr


def test_reward_families_auc_and_rank_correlation(monkeypatch):
    import numpy as np

    monkeypatch.syspath_prepend(str(SCRIPTS))  # it imports benchmarks/cost.py, as when run as a script
    script = load_script("reward_families")
    assert script.auc(np.array([3.0, 4.0]), np.array([1.0, 2.0])) == 1.0  # every success above every failure
    assert script.auc(np.array([1.0]), np.array([2.0, 3.0])) == 0.0
    assert script.auc(np.array([2.0, 5.0]), np.array([2.0, 1.0])) == pytest.approx((0.5 + 1 + 1 + 1) / 4)
    assert script.spearman(np.array([1.0, 2.0, 3.0]), np.array([10.0, 30.0, 20.0])) == pytest.approx(0.5)
    assert script.spearman(np.array([1.0, 1.0]), np.array([1.0, 2.0])) == 0.0


@pytest.mark.slow
def test_reward_families_scores_noisy_bc_episodes_of_a_screen_run(demo_file, tmp_path, monkeypatch):
    """A BC-only run as the screen makes it; every scorer scores every episode, and the table prints."""
    from clitools import invoke  # the CLI trains the run the script reads

    run = tmp_path / "screen" / "drawer-open-v3" / "bc" / "seed0"
    result = invoke("train", "--method", "bc", "--steps", "0", "--out", run, "--demos", demo_file,
                    "--set", "max_episode_steps=40", "--bc-steps", "50", "--eval-episodes", "1")
    assert result.exit_code == 0, result.output
    monkeypatch.syspath_prepend(str(SCRIPTS))
    script = load_script("reward_families")
    assert script.find_run(tmp_path / "screen", "drawer-open-v3") == run
    import numpy as np

    config, played = script.rollouts(run, 6)
    assert len(played) == 6 and all(states.shape == (40, 39) for states, _, _ in played)
    returns = script.scores(run, config, played)
    assert set(returns) == set(script.SCORERS)
    for name in ("koi", "rot", "temporal-ot", "temporal-ot+koi", "dtw"):
        assert (returns[name] <= 0).all(), name  # costs
    assert (returns["orca"] >= 0).all() and (returns["pwil"] > 0).all()
    assert not np.allclose(returns["koi"], returns["rot"])  # the key-state marginal is not the uniform one
    record = script.task_record(run, 6, np.random.default_rng(0))
    assert record["episodes"] == 6 and set(record["rewards"]) == set(script.SCORERS)
    summary = script.summarise([record])
    assert set(summary) == set(script.SCORERS) and all("spearman_interval" in e for e in summary.values())


def test_sweep_results_count_finished_runs_only_and_compare_paired_seeds(tmp_path, monkeypatch):
    """Run directories where a [[grid]] spec puts them: a finished run counts, one still going does not; the
    comparisons are paired on the seeds' shared BC, and the table prints every setting."""
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(f"root = {json.dumps(str(tmp_path / 'out'))}\n[[grid]]\nmethod = ['koi', 'rot']\n"
                         "seed = [0, 1, 2]\n[[grid]]\nmethod = ['rot']\nreward = ['pwil']\nseed = [0]\n"
                         "[fixed]\nsteps = 20\n")
    from run_dirs import write_run

    from koi_sb3.runs.sweep import load_spec

    for run in load_spec(spec_path).runs():
        if run.label == "koi" and run.config.seed == 2:
            continue  # never started
        final = {"koi": 0.8, "rot": 0.6, "rot reward=pwil": 0.7}[run.label]
        write_run(run, final, finished=not (run.label == "rot" and run.config.seed == 1))  # rot seed 1 still going
    monkeypatch.syspath_prepend(str(SCRIPTS))
    script, report = load_script("sweep_results"), load_script("report")
    results = script.sweep_results(spec_path, [("koi", "rot")])
    assert results["runs"] == {"finished": 5, "in_spec": 7} and results["revisions"] == ["abc1234" + "0" * 33]
    seeds = {r["method"]: r["seed_ids"] for r in results["records"]}
    assert seeds == {"koi": [0, 1], "rot": [0, 2], "rot reward=pwil": [0]}
    final = next(c for c in results["comparisons"] if c["score"] == "final_per_seed")
    assert final["paired"] and final["seeds"] == [1, 1] and not final["decided"]  # seed 0 is the only pair
    table = report.sweep_table(results)
    assert "| rot reward=pwil | 0 | 0.10 | 0.70 |" in table and "Finished runs: 5 of the spec's 7" in table
    with pytest.raises(SystemExit, match="no finished runs of dtw"):
        script.sweep_results(spec_path, [("koi", "dtw")])


def test_every_table_the_results_page_names_prints_from_its_results_file(monkeypatch):
    """Each `python benchmarks/report.py NAME ...` of docs/results.md prints a table, and each figure redraws."""
    import re

    monkeypatch.syspath_prepend(str(SCRIPTS))
    report = load_script("report")
    page = (SCRIPTS.parent / "docs" / "results.md").read_text()
    names = {n for line in re.findall(r"report\.py ((?:[a-z0-9_]+ ?)+)`", page) for n in line.split()}
    assert {"paper_tasks_koi_rot", "cost", "bc_screen", "reward_families", "learner_equality"} <= names
    for name in sorted(names):
        table = report.table(name)
        assert table.count("\n|") >= 2, name  # a header, its rule and rows
    figures = re.findall(r"report\.py --figure ([a-z0-9_]+)", page)
    assert figures == ["bin_picking_koi"]
    from koi_sb3.runs.plots import read_learning_curve_csv  # the figure's data reads back as its rows

    assert read_learning_curve_csv(SCRIPTS.parent / "docs" / "figures" / f"{figures[0]}.csv")[0]["method"] == "koi"

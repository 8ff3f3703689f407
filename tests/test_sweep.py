import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from clitools import invoke

from koi_sb3.runs.sweep import SweepSpec, load_spec, run_status, run_sweep

TINY = {"steps": 300, "bc_steps": 20, "max_episode_steps": 60, "learning_starts": 100, "batch_size": 64,
        "checkpoint_every": 100, "diagnostics_every": 100, "eval_every": 100, "eval_episodes": 1}


def toml_value(value):
    return json.dumps(value)  # JSON scalars and lists of them are TOML too


def write_spec(path, root, grid, fixed, **top):
    lines = [f"root = {toml_value(str(root))}", *(f"{k} = {toml_value(v)}" for k, v in top.items()), "[grid]"]
    lines += [f"{key} = {toml_value(values)}" for key, values in grid.items()]
    lines += ["[fixed]", *(f"{key} = {toml_value(value)}" for key, value in fixed.items())]
    path.write_text("\n".join(lines) + "\n")
    return path


def layout(root):
    """Every run directory under ROOT with the files it holds (names only)."""
    return {str(p.parent.relative_to(root)): sorted(q.name for q in p.parent.iterdir())
            for p in Path(root).glob("*/*/seed*/config.json")}


def test_seeds_share_a_setting_and_a_changed_setting_gets_a_new_directory(tmp_path):
    spec = SweepSpec.from_dict({"root": str(tmp_path), "grid": {"method": ["koi", "rot"], "seed": [0, 1]},
                                "fixed": {"steps": 500}})
    runs = spec.runs()
    assert [(r.config.method, r.config.seed) for r in runs] == [("koi", 0), ("koi", 1), ("rot", 0), ("rot", 1)]
    assert runs[0].run_dir.parent == runs[1].run_dir.parent != runs[2].run_dir.parent
    assert runs[0].run_dir == tmp_path / "drawer-open-v3" / runs[0].run_dir.parent.name / "seed0"
    assert all(r.config.learner_kwargs["torch_threads"] == 1 and r.config.protocol == "paper" for r in runs)
    threads = SweepSpec.from_dict({"root": str(tmp_path), "grid": {"method": ["koi", "rot"], "seed": [0, 1]},
                                   "fixed": {"steps": 500, "torch_threads": 2, "device": "cpu"}})
    assert [r.run_dir for r in threads.runs()] == [r.run_dir for r in runs]  # how a run executes is no setting
    tuned = SweepSpec.from_dict({"root": str(tmp_path), "grid": {"bc_alpha": [0.03, 0.1]}, "fixed": {"steps": 500}})
    assert [r.config.learner_kwargs["bc_alpha"] for r in tuned.runs()] == [0.03, 0.1]
    assert len({r.run_dir for r in tuned.runs()}) == 2
    longer = SweepSpec.from_dict({"root": str(tmp_path), "grid": {"method": ["koi", "rot"], "seed": [0, 1]},
                                  "fixed": {"steps": 600}})
    assert {r.run_dir for r in longer.runs()}.isdisjoint({r.run_dir for r in runs})
    again = SweepSpec.from_dict({"root": str(tmp_path), "grid": {"seed": [1, 0], "method": ["rot", "koi"]},
                                 "fixed": {"steps": 500}})
    assert {r.run_dir for r in again.runs()} == {r.run_dir for r in runs}  # the order of keys does not matter
    labelled = SweepSpec.from_dict({"root": str(tmp_path), "grid": {"features": ["standardized", "relative"]}})
    assert [r.label for r in labelled.runs()] == ["koi features=standardized", "koi features=relative"]


def test_several_grids_give_the_union_of_their_runs_each_once(tmp_path):
    spec = tmp_path / "two.toml"
    spec.write_text(textwrap.dedent(f"""\
        root = {toml_value(str(tmp_path / "out"))}
        [[grid]]
        method = ["koi", "rot"]
        seed = [0, 1]
        [[grid]]
        method = ["rot"]
        reward = ["ot", "pwil"]
        seed = [1, 2]
        [fixed]
        steps = 500
        """))
    runs = load_spec(spec).runs()
    assert [(r.label, r.config.reward, r.config.seed) for r in runs] == [
        ("koi", "ot", 0), ("koi", "ot", 1), ("rot", "ot", 0), ("rot", "ot", 1),  # rot seed 1 is the first grid's
        ("rot reward=ot", "ot", 2), ("rot reward=pwil", "pwil", 1), ("rot reward=pwil", "pwil", 2)]
    assert len({r.run_dir for r in runs}) == len(runs)
    one = SweepSpec.from_dict({"root": str(tmp_path / "out"), "grid": {"method": ["koi", "rot"], "seed": [0, 1]},
                               "fixed": {"steps": 500}})
    assert [r.run_dir for r in one.runs()] == [r.run_dir for r in runs[:4]]  # a table and one [[grid]] agree


def test_a_sweep_over_a_gymnasium_env(tmp_path):
    spec = write_spec(tmp_path / "pendulum.toml", tmp_path / "out", {"method": ["koi", "rot"]},
                      {"suite": "gymnasium", "task": "Pendulum-v1", "demos": "demos.npz", "semantic": "uniform"},
                      protocol="native")
    runs = load_spec(spec).runs()
    assert [r.run_dir.parent.parent.name for r in runs] == ["Pendulum-v1", "Pendulum-v1"]
    assert all(r.config.suite == "gymnasium" and r.config.features == "standardized" for r in runs)


@pytest.mark.parametrize(("text", "message"), [
    ("colour = 1\n", "unknown key(s) colour; a spec has root, protocol, workers, grid, fixed"),
    ("[grid]\nmethod = ['koi', 'gail']\n", "unknown method 'gail'"),
    ("[grid]\nlearning_rat = [0.1]\n", "unknown config field `learning_rat`"),
    ("[grid]\nseed = 3\n", "[grid] seed takes a non-empty list of values; got 3"),
    ("[grid]\nseed = [0]\n[fixed]\nseed = 1\n", "`seed` is in both [grid] and [fixed]"),
    ("[fixed]\nsteps = 'many'\n", "[fixed] `steps` takes an integer; got 'many'"),
    ("[fixed]\nproposals = 'mixed'\n", "unknown proposals 'mixed'; choose one of off, ibrl, calibrated"),
    ("[fixed]\nmargin_probes = 'pure'\n", "unknown config field `margin_probes`"),
    ("protocol = 'easy'\n", "unknown protocol 'easy'"),
    ("[grid]\ntask = ['drawer-opne-v3']\n", "unknown Meta-World task 'drawer-opne-v3'"),
    ("[grid]\nseed = [0, 0]\n", "resolve to the same config"),
    ("grid = 3\n", "[grid] must be a table of config fields, or [[grid]] several; got 3"),
    ("[[grid]]\nseed = [0]\n[[grid]]\nseed = [1]\n[fixed]\nseed = 2\n", "`seed` is in both [grid] and [fixed]"),
    ("[[grid]]\nseed = [0]\n[[grid]]\nmethod = ['gail']\n", "unknown method 'gail'"),
    ("protocol = 'native'\n[fixed]\nsuite = 'gymnasium'\ntask = 'Pendulm-v1'\n", "unknown gymnasium env 'Pendulm-v1'"),
    ("[fixed]\nsuite = 'gymnasium'\ntask = 'Pendulum-v1'\n", "unknown protocol for suite gymnasium 'paper'"),
    ("[grid\nseed = [0]\n", "is not valid TOML"),
])
def test_a_bad_spec_is_one_clear_error_and_writes_nothing(tmp_path, text, message):
    spec = tmp_path / "bad.toml"
    spec.write_text(f"root = {toml_value(str(tmp_path / 'out'))}\n" + text)
    with pytest.raises(ValueError, match=r"bad\.toml") as error:
        load_spec(spec)
    assert message in str(error.value)
    result = invoke("sweep", spec)
    assert result.exit_code == 2 and message in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
    assert invoke("sweep", tmp_path / "missing.toml").exit_code == 2


def test_local_sweep_runs_each_setting_reruns_nothing_and_summarises(tmp_path, demo_file):
    spec_path = write_spec(tmp_path / "spec.toml", tmp_path / "out", {"method": ["koi", "rot"], "seed": [0]},
                           {**TINY, "demos": str(demo_file)}, workers=2)
    result = invoke("sweep", spec_path, "--dry-run")
    assert result.exit_code == 0 and "2 new" in result.output and "would start 2" in result.output
    result = invoke("sweep", spec_path)
    assert result.exit_code == 0, result.output
    runs = load_spec(spec_path).runs()
    assert [run_status(r.run_dir) for r in runs] == ["done", "done"]
    for run in runs:
        assert json.loads((run.run_dir / "config.json").read_text())["method"] == run.config.method
        assert not (run.run_dir / "error.txt").exists()
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert sorted(r["method"] for r in summary["records"]) == ["koi", "rot"]
    assert all(r["success_at"] and r["last_step"] == [300] for r in summary["records"])
    assert (tmp_path / "out" / "learning_curves.png").exists()
    # Every existing command works on sweep output.
    assert invoke("plot", runs[0].run_dir, "--out", tmp_path / "curve.png").exit_code == 0

    stamps = {r.run_dir: (r.run_dir / "final_model.zip").stat().st_mtime_ns for r in runs}
    again = invoke("sweep", spec_path)
    assert again.exit_code == 0 and "0 to run" in again.output
    assert stamps == {r.run_dir: (r.run_dir / "final_model.zip").stat().st_mtime_ns for r in runs}
    assert [o.status for o in run_sweep(runs)] == ["skipped", "skipped"]


def test_the_summary_statistics_count_finished_runs_only(tmp_path):
    """The table shows a run still going at its last evaluation; its IQM and the comparison leave it out."""
    from run_dirs import write_run

    spec_path = write_spec(tmp_path / "spec.toml", tmp_path / "out", {"method": ["koi", "rot"], "seed": [0, 1]},
                           {"steps": 20})
    for run in load_spec(spec_path).runs():
        write_run(run, {"koi": 0.8, "rot": 0.6}[run.config.method] + 0.3 * (run.config.seed == 1),
                  finished=not (run.config.method == "rot" and run.config.seed == 1))
    result = invoke("sweep", spec_path, "--summary", "--compare", "koi", "rot")
    assert result.exit_code == 0, result.output
    assert "3 of 4 runs finished" in result.output
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    rot = next(r for r in summary["records"] if r["method"] == "rot")
    assert rot["seed_ids"] == [0, 1] and rot["finished_seed_ids"] == [0]
    assert rot["intervals"]["final"]["point"] == pytest.approx(0.6)  # seed 1's 0.9 is not final yet
    assert {c["seeds"][0] for c in summary["comparisons"]} == {1} and summary["runs"] == {"finished": 3, "in_spec": 4}
    assert invoke("sweep", spec_path, "--summary", "--compare", "koi", "dqn").exit_code == 2


@pytest.mark.slow
def test_a_failing_run_is_recorded_and_does_not_stop_the_others(tmp_path, demo_file):
    spec_path = write_spec(tmp_path / "spec.toml", tmp_path / "out",
                           {"demos": [str(demo_file), str(tmp_path / "no_such_demos.npz")]},
                           {**TINY, "method": "rot"}, workers=2)
    result = invoke("sweep", spec_path)
    assert result.exit_code == 1
    good, bad = load_spec(spec_path).runs()
    assert run_status(good.run_dir) == "done" and run_status(bad.run_dir) == "failed"
    assert "no_such_demos.npz" in (bad.run_dir / "error.txt").read_text()
    assert "failed" in result.output and "no_such_demos.npz" in result.output
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [f["run_dir"] for f in summary["failed"]] == [str(bad.run_dir)]
    assert invoke("sweep", spec_path, "--summary").exit_code == 1  # still listed until it succeeds


@pytest.mark.slow
def test_a_killed_run_resumes_from_its_checkpoint(tmp_path, demo_file):
    spec_path = write_spec(tmp_path / "spec.toml", tmp_path / "out", {"seed": [0]},
                           {**TINY, "steps": 1500, "checkpoint_every": 200, "method": "rot",
                            "demos": str(demo_file)}, workers=1)
    (run,) = load_spec(spec_path).runs()
    command = [str(Path(sys.executable).with_name("koi-sb3")), "sweep", str(spec_path)]
    process = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not (run.run_dir / "checkpoints" / "state.json").exists():
        assert time.time() < deadline and process.poll() is None, "the run never reached its first checkpoint"
        time.sleep(0.2)
    os.killpg(process.pid, signal.SIGKILL)  # the sweep and its worker, mid-run
    process.wait()
    assert run_status(run.run_dir) == "partial"
    checkpoint = json.loads((run.run_dir / "checkpoints" / "state.json").read_text())["num_timesteps"]
    result = invoke("sweep", spec_path)
    assert result.exit_code == 0, result.output
    assert run_status(run.run_dir) == "done"
    segments = sorted(int(p.name.split("_")[-1]) for p in (run.run_dir / "logs").glob("from_step_*"))
    assert segments[0] == 0 and segments[-1] >= checkpoint > 0  # it continued, it did not start again


@pytest.mark.slow
def test_ray_backend_writes_the_same_layout(tmp_path, demo_file):
    ray = pytest.importorskip("ray")
    fixed = {**TINY, "demos": str(demo_file)}
    local = write_spec(tmp_path / "local.toml", tmp_path / "local", {"method": ["koi", "rot"]}, fixed)
    on_ray = write_spec(tmp_path / "ray.toml", tmp_path / "ray", {"method": ["koi", "rot"]}, fixed)
    assert invoke("sweep", local).exit_code == 0
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        result = invoke("sweep", on_ray, "--backend", "ray")
    finally:
        ray.shutdown()
    assert result.exit_code == 0, result.output
    assert layout(tmp_path / "ray") == layout(tmp_path / "local") != {}
    assert json.loads((tmp_path / "ray" / "summary.json").read_text())["records"]


def _running(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (an unreaped dead process)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "State:\tZ" not in status


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_pool_workers_stop_when_the_sweep_process_dies(tmp_path):
    parent_script = tmp_path / "parent.py"
    parent_script.write_text(textwrap.dedent("""
        import os, time
        from koi_sb3.runs.sweep import worker_pool
        if __name__ == "__main__":
            with worker_pool(1) as pool:
                print(pool.submit(os.getpid).result(), flush=True)
                pool.submit(time.sleep, 120)  # a run that would go on for minutes
                time.sleep(120)
    """))
    parent = subprocess.Popen([sys.executable, str(parent_script)], stdout=subprocess.PIPE, text=True)
    assert parent.stdout is not None
    worker = int(parent.stdout.readline())
    assert _running(worker)
    parent.kill()  # as `kill -9` of the sweep: no clean-up code of its own runs
    parent.wait()
    deadline = time.time() + 30
    while _running(worker) and time.time() < deadline:
        time.sleep(0.2)
    assert not _running(worker), "the pool's worker outlived the sweep process"


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_sweep_whose_runs_are_all_done_starts_no_worker(tmp_path, monkeypatch, backend):
    import koi_sb3.runs.sweep as sweep_module

    spec = load_spec(write_spec(tmp_path / "spec.toml", tmp_path / "out", {"seed": [0, 1]}, {"demos": "d.npz"}))
    runs = spec.runs()
    for run in runs:  # what a finished run leaves
        run.run_dir.mkdir(parents=True)
        (run.run_dir / "final_model.zip").write_bytes(b"done")
    started = []
    monkeypatch.setattr(sweep_module, "worker_pool", lambda workers: started.append(workers))
    monkeypatch.setattr(sweep_module, "_run_on_pool", lambda *args: started.append("pool"))
    monkeypatch.setattr(sweep_module, "_run_on_ray", lambda *args: started.append("ray"))
    outcomes = run_sweep(runs, backend=backend, workers=2)
    assert started == [] and [o.status for o in outcomes] == ["skipped", "skipped"]
    runs[1].run_dir.joinpath("final_model.zip").unlink()  # one left to do: the same calls start a worker
    run_sweep(runs, backend=backend, workers=2)
    assert started == ["ray" if backend == "ray" else "pool"]

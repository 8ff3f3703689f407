"""The benchmark scripts' own logic (their runs are benchmarks, not tests)."""

import importlib.util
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

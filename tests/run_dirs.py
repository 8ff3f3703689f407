"""Run directories as a sweep leaves them, without training: config.json, evaluations.csv (BC at step 0, one
evaluation at the end) and, for a finished run, final_model.zip."""

import json


def write_run(run, final: float, finished: bool = True, revision: str = "abc1234" + "0" * 33):
    """``run`` a :class:`koi_sb3.runs.sweep.SweepRun`; its BC (step 0) succeeds on 10% and returns 10 + seed, so
    runs of one seed are paired."""
    run.run_dir.mkdir(parents=True)
    (run.run_dir / "config.json").write_text(json.dumps({"task": run.config.task, "seed": run.config.seed,
                                                         "git_revision": revision}))
    (run.run_dir / "evaluations.csv").write_text(
        f"step,success_rate,mean_return,episodes\n0,0.1,{10 + run.config.seed},10\n{run.config.steps},{final},5.0,10\n")
    if finished:
        (run.run_dir / "final_model.zip").write_bytes(b"")

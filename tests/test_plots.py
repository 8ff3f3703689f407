import csv
import json

import numpy as np
import pytest
from clitools import invoke

from koi_sb3.runs.plots import PANEL_NOTES, diagnostics_figure, learning_curve_data, plot_diagnostics


def write_progress(run_dir, rows):
    path = run_dir / "logs" / "from_step_0" / "progress.csv"
    path.parent.mkdir(parents=True)
    columns = sorted({key for row in rows for key in row})
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, columns)
        writer.writeheader()
        writer.writerows(rows)


def test_diagnostics_draw_the_margin_only_for_runs_that_calibrate_one(tmp_path):
    plain = [{"time/total_timesteps": step, "diag/q_data": -1.0 - step / 1000, "train/lambda": 0.3}
             for step in (1000, 2000)]
    calibrated = [{**row, "proposals/margin": step / 1000, "proposals/gap_actor": 2.0, "proposals/gap_bc": 1.0}
                  for row, step in zip(plain, (1000, 2000), strict=True)]
    write_progress(tmp_path / "plain", plain)
    write_progress(tmp_path / "calibrated", calibrated)
    drawn = plot_diagnostics(tmp_path / "plain", tmp_path / "plain.png")
    assert not any(key.startswith("proposals/") for key in drawn) and (tmp_path / "plain.png").stat().st_size > 0
    drawn = plot_diagnostics(tmp_path / "calibrated", tmp_path / "calibrated.png")
    assert list(drawn["proposals/margin"][1]) == [1.0, 2.0] and list(drawn["diag/q_data"][1]) == [-2.0, -3.0]
    assert (tmp_path / "calibrated.png").stat().st_size > 0


def test_diagnostics_put_shares_on_a_0_1_axis_mark_lone_records_and_say_what_each_panel_means():
    steps = np.array([6000.0, 8000.0, 10000.0])
    data = {"diag/q_data": (steps, np.array([-3.0, -2.5, -2.0])),
            "rollout/success_rate": (steps, np.array([1.0, 0.97, 0.99])),  # a one-episode dip
            "proposals/margin": (np.array([9000.0]), np.array([0.42]))}
    figure = diagnostics_figure(data)
    by_title = {axis.get_title().strip(): axis for axis in figure.axes}
    success = by_title["success of training episodes"]
    assert success.get_ylim() == (-0.05, 1.05)
    margin = by_title["calibrated proposal margin"]
    assert [text.get_text() for text in margin.get_legend().get_texts()] == ["margin = 0.42 (one record)"]
    assert margin.get_xlim()[0] <= 6000 and margin.get_xlim()[1] >= 10000  # the run's whole span
    for title, axis in by_title.items():
        assert PANEL_NOTES[title][0] in [text.get_text() for text in axis.texts]


def test_plot_groups_runs_by_setting_and_refuses_two_runs_of_one_seed(tmp_path):
    runs = []
    for k, bc_steps in enumerate([100, 200, 300, 400, 400]):
        run = tmp_path / f"run{k}"
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"task": "door-open-v3", "method": "koi", "seed": 0,
                                                     "bc_steps": bc_steps, "demos": f"d{k}.npz"}))
        (run / "evaluations.csv").write_text(f"step,success_rate,mean_return,episodes\n0,{k / 10},1.0,10\n")
        runs.append(run)
    result = invoke("plot", *runs[:4], "--out", tmp_path / "four.png")
    assert result.exit_code == 0, result.output
    for bc_steps in (100, 200, 300, 400):
        assert f"koi (bc_steps={bc_steps})" in result.output
    assert "4 seeds" not in result.output
    result = invoke("plot", *runs, "--out", tmp_path / "five.png")
    assert result.exit_code == 2 and "both seed 0 of koi (bc_steps=400)" in result.output
    with pytest.raises(ValueError, match="give one run directory per seed"):  # the library refuses the same way
        learning_curve_data(runs)

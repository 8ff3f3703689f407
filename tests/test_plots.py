import csv

from koi_sb3.plots import plot_diagnostics


def write_progress(run_dir, rows):
    path = run_dir / "logs" / "from_step_0" / "progress.csv"
    path.parent.mkdir(parents=True)
    columns = sorted({key for row in rows for key in row})
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, columns)
        writer.writeheader()
        writer.writerows(rows)


def test_diagnostics_draw_the_return_gate_only_for_gated_runs(tmp_path):
    plain = [{"time/total_timesteps": step, "diag/q_data": -1.0 - step / 1000, "train/lambda": 0.3}
             for step in (1000, 2000)]
    gated = [{**row, "gate/open": float(step == 2000), "gate/candidate_return": -9.0 + step / 1000,
              "gate/bc_return": -8.0} for row, step in zip(plain, (1000, 2000), strict=True)]
    write_progress(tmp_path / "plain", plain)
    write_progress(tmp_path / "gated", gated)
    drawn = plot_diagnostics(tmp_path / "plain", tmp_path / "plain.png")
    assert not any(key.startswith("gate/") for key in drawn) and (tmp_path / "plain.png").stat().st_size > 0
    drawn = plot_diagnostics(tmp_path / "gated", tmp_path / "gated.png")
    assert list(drawn["gate/open"][1]) == [0.0, 1.0] and list(drawn["gate/candidate_return"][1]) == [-8.0, -7.0]
    assert (tmp_path / "gated.png").stat().st_size > 0

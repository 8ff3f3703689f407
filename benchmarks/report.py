"""The results page's tables and figures, from the results files in docs/results and docs/figures.

    python benchmarks/report.py cost learner_equality          # print those tables (markdown)
    python benchmarks/report.py --figure bin_picking_koi       # redraw docs/figures/bin_picking_koi.png from its .csv

A results file names the benchmark that wrote it (its ``command``); the table is chosen by that
benchmark, so one function per benchmark turns its files into the table the results page shows,
followed by the line with the command, the machine and the date.
"""

from __future__ import annotations

import argparse
import json
import shlex
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "docs" / "results"
FIGURES = REPO / "docs" / "figures"


def source_line(data: dict[str, Any]) -> str:
    seconds = data.get("wall_seconds", data.get("seconds"))
    took = f", {seconds:.0f} s" if isinstance(seconds, int | float) and seconds else ""
    made = f"Command: `{data['command']}`" if data["command"].startswith("python ") else f"Made: {data['command']}"
    return f"{made} ({data['machine']}, {data['date']}{took})."


def learning_table(data: dict[str, Any]) -> str:
    """benchmarks/sample_efficiency.py: success at fixed steps and over all evaluations, mean +- std over seeds."""
    steps = list(data["results"][0]["success_at"])
    lines = ["| task | method | seeds | " + " | ".join(f"success @ {s}" for s in steps)
             + " | mean over all evaluations |", "|" + "---|" * (4 + len(steps))]
    for row in data["results"]:
        cells = " | ".join(f"{row['success_at'][s]['mean']:.2f} ± {row['success_at'][s]['std']:.2f}" for s in steps)
        overall = row.get("mean_success")
        overall_cell = f"{overall['mean']:.2f} ± {overall['std']:.2f}" if overall else "-"
        lines.append(f"| {row['task']} | {row['method']} | {row['seeds']} | {cells} | {overall_cell} |")
    return "\n".join(lines)


def pairs_table(data: dict[str, Any]) -> str:
    """Records of one method against another per task (benchmarks/sample_efficiency.py's, merged or not): BC, each
    method's mean success over all evaluations per seed, and the means over seeds."""
    methods = sorted({r["method"] for r in data["results"]})
    by_task: dict[str, dict[str, Any]] = {}
    for record in data["results"]:
        by_task.setdefault(record["task"], {})[record["method"]] = record
    lines = ["| task | BC per seed | " + " | ".join(f"{m} per seed" for m in methods) + " | "
             + " | ".join(f"{m}, mean" for m in methods) + " |", "|" + "---|" * (2 + 2 * len(methods))]
    for task, records in sorted(by_task.items()):
        first = records[methods[0]]
        order = sorted(range(len(first["seed_ids"])), key=lambda i: first["seed_ids"][i])
        bc = ", ".join(f"{first['bc_success'][i]:.2f}" for i in order)
        per_seed, means = [], []
        for method in methods:
            record = records.get(method)
            if record is None:
                per_seed.append("-")
                means.append("-")
                continue
            seeds = sorted(range(len(record["seed_ids"])), key=lambda i: record["seed_ids"][i])
            per_seed.append(", ".join(f"{record['mean_success_per_seed'][i]:.3f}" for i in seeds))
            means.append(f"{record['mean_success']['mean']:.3f}")
        cells = " | ".join(per_seed + means)
        lines.append(f"| {task.removesuffix('-v3')} | {bc} | {cells} |")
    return "\n".join(lines) + "\n\nMean success over all evaluations (step 0 is BC), seeds in order of their id."


def cost_tables(data: dict[str, Any]) -> str:
    """benchmarks/cost.py: the OT reward against a loop of POT calls, the wrapper, KOIDDPG against DDPG."""
    lines = []
    if "ot" in data:
        lines += ["| T | demos | loop of `ot.sinkhorn` (ms) | koi-sb3 (ms) | speed-up | largest reward difference |",
                  "|---|---|---|---|---|---|"]
    for row in data.get("ot", []):
        lines.append(f"| {row['T']} | {row['demos']} | {row['loop_ms']:.2f} | {row['ours_ms']:.2f} | "
                     f"{row['speedup']:.2f} | {row['max_reward_difference']:.1e} |")
    if "families" in data:
        lines += ["", "| reward | T | demos | ms per episode | ratio to `ot` |", "|---|---|---|---|---|"]
        for row in data["families"]:
            lines.append(f"| {row['reward']} | {row['T']} | {row['demos']} | {row['ms']:.2f} | {row['ratio']:.2f} |")
    if "wrapper" in data:
        lines += ["", "| env | bare steps/s | wrapped steps/s | overhead | OT per episode (ms) |",
                  "|---|---|---|---|---|"]
        for row in (data["wrapper"], data["wrapper_rendering"]):
            name = "drawer-open-v3, state obs" + (" + 84x84 render" if row["render"] else "")
            lines.append(f"| {name} | {row['bare_steps_per_s']:.0f} | {row['wrapped_steps_per_s']:.0f} | "
                         f"{row['overhead']:.1%} | {row['ot_ms_per_episode']:.2f} |")
    # cost.py writes one training comparison; --training-only one per layer width.
    trainings = data.get("training", [])
    for training in trainings if isinstance(trainings, list) else [trainings]:
        width = f", {training['width']} units" if "width" in training else ""
        lines += ["", f"| algorithm{width} | env steps/s | wall time per step against DDPG |", "|---|---|---|",
                  f"| SB3 DDPG | {training['ddpg']['steps_per_s']:.1f} | 1.00 |",
                  f"| KOIDDPG, Q-filtered BC term | {training['koiddpg']['steps_per_s']:.1f} | "
                  f"{training['wall_time_ratio']:.2f} |",
                  f"| KOIDDPG, BC term off | {training['koiddpg_regulariser_off']['steps_per_s']:.1f} | "
                  f"{training['wall_time_ratio_regulariser_off']:.2f} |"]
    return "\n".join(lines)


def learner_equality_table(data: dict[str, Any]) -> str:
    """benchmarks/learner_equality.py: two revisions trained side by side, compared value by value."""
    before, after = list(data["revisions"])
    lines = [f"| case | evaluations ({before} / {after}) | logged values compared | differing "
             "| final actor's outputs |",
             "|---|---|---|---|---|"]
    for case, result in data["results"].items():
        evaluations = result["evaluations"]
        shown = ", ".join(evaluations["before"])
        if evaluations["after"] != evaluations["before"]:
            shown += " / " + ", ".join(evaluations["after"])
        lines.append(f"| {case} | {shown} | {result['logged_values_compared']} | {len(result['logged_differences'])} "
                     f"| {'equal to the bit' if result['actor_outputs_equal'] else 'differ'} |")
    revisions = ", ".join(f"{name} = {commit[:7]}" for name, commit in data["revisions"].items())
    return "\n".join(lines) + f"\n\nRevisions: {revisions}."


def profile_table(data: dict[str, Any]) -> str:
    """benchmarks/profile_update.py: one update's time, fp32 against bf16, beside a plain-torch update."""
    lines = ["| units | precision | update (ms) | matrix products (ms) | optimiser (ms) | other operators (ms) "
             "| plain-torch update (ms) |", "|---|---|---|---|---|---|---|"]
    for precision, row in data["per_update"].items():
        lines.append(f"| {data['width']} | {precision} | {row['update_ms']:.1f} | {row['matmul_ms']:.1f} | "
                     f"{row['optimizer_ms']:.2f} | {row['other_ops_ms']:.1f} | {row['plain_torch_update_ms']:.1f} |")
    step = data["per_env_step_ms"]
    return "\n".join(lines) + (f"\n\nPer env step: the simulator {step['env_step']:.2f} ms, the policy's inference "
                               f"{step['policy_inference']:.2f} ms, the OT reward "
                               f"{step['ot_reward_per_step'] * 1000:.0f} us; "
                               f"replay sampling {step['replay_sampling_per_update']:.2f} ms an update. "
                               f"bf16 / fp32 update time: {1 / data['bf16_speedup_update']:.2f}.")


def torch_threads_table(data: dict[str, Any]) -> str:
    """benchmarks/torch_threads.py: one command's wall time per thread setting, on idle and on busy cores."""
    lines = ["| cores | setting | seconds | median / one thread's |", "|---|---|---|---|"]
    for condition, settings in data["seconds"].items():
        medians = data["median_seconds"][condition]
        one = medians["torch_threads=1"]
        for setting, seconds in settings.items():
            lines.append(f"| {condition} | {setting} | {', '.join(f'{s:.1f}' for s in seconds)} | "
                         f"{medians[setting] / one:.2f} |")
    return "\n".join(lines) + f"\n\nEach: `koi-sb3 {data['train_command']}`."


def quickstart_table(data: dict[str, Any]) -> str:
    """benchmarks/quickstart_time.py: README's first command, timed at each revision."""
    lines = ["| revision | wall seconds | CPU seconds | fine-tuning seconds | success at each evaluation |",
             "|---|---|---|---|---|"]
    for name, revision in data["revisions"].items():
        for run in revision["runs"]:
            lines.append(f"| {name} ({revision['commit'][:7]}) | {run['seconds']:.0f} | {run['cpu_seconds']:.0f} | "
                         f"{run['fine_tuning_seconds']:.0f} | {', '.join(f'{s:.2f}' for s in run['success'])} |")
    return "\n".join(lines) + f"\n\n`koi-sb3 train {data['train_args']}`."


def pixels_table(data: dict[str, Any]) -> str:
    """benchmarks/pixels.py: the pixel env, pixel training and the frame-once replay buffer."""
    env, training, buffer = data["env_steps_per_second"], data["training"], data["buffer"]
    return "\n".join([
        "| measure | value |", "|---|---|",
        f"| env agent steps/s, state / 84x84 pixels (stack 3) | {env['state']:.0f} / {env['pixels']:.0f} |",
        f"| `KOIDDPG(\"CnnPolicy\")` training, env steps/s ({training['device']}) / bare pixel env | "
        f"{training['train_steps_per_second']:.2f} / {training['bare_pixel_env_steps_per_second']:.0f} |",
        f"| replay for {buffer['steps']:,} steps: frame-once buffer / SB3's layout | "
        f"{buffer['frame_once_gb']:.2f} GB / {buffer['sb3_layout_gb']:.1f} GB ({buffer['ratio']:.1f}x) |",
        f"| peak resident memory: filling the frame-once buffer / the training process | "
        f"{buffer['fill_process_peak_rss_gb']:.2f} GB / {training['peak_rss_mb'] / 1024:.2f} GB |"])


def libero_experts_table(data: dict[str, Any]) -> str:
    """benchmarks/libero_experts.py: the scripted LIBERO experts on every init state."""
    lines = ["| task | success (init states) | steps to success: median / max | goal holds at the cap |",
             "|---|---|---|---|"]
    for row in data["results"]:
        lines.append(f"| {row['task']} | {row['successes']}/{row['init_states']} | {row['steps_median']:.0f} / "
                     f"{row['steps_max']} | {row['held_at_cap']}/{row['init_states']} |")
    return "\n".join(lines)


def reward_families_table(data: dict[str, Any]) -> str:
    """benchmarks/reward_families.py: how well each reward separates successful from failed BC episodes."""
    summary = data["summary"]
    tasks = [r["task"].removesuffix("-v3") for r in data["records"]]
    lines = ["| reward | mean AUC [95% CI] | mean Spearman with env return [95% CI] | "
             + " | ".join(f"AUC {t}" for t in tasks) + " |", "|" + "---|" * (3 + len(tasks))]
    for name, entry in sorted(summary.items(), key=lambda item: -item[1].get("auc", 0)):
        auc_cell = f"{entry['auc']:.2f} [{entry['auc_interval'][0]:.2f}, {entry['auc_interval'][1]:.2f}]" \
            if "auc" in entry else "-"
        per_task = [f"{r['rewards'][name]['auc']:.2f}" if "auc" in r["rewards"][name] else "-" for r in data["records"]]
        lines.append(f"| {name} | {auc_cell} | {entry['spearman']:.2f} [{entry['spearman_interval'][0]:.2f}, "
                     f"{entry['spearman_interval'][1]:.2f}] | " + " | ".join(per_task) + " |")
    outcomes = ", ".join(f"{r['task'].removesuffix('-v3')} {r['successes']}/{r['episodes']}" for r in data["records"])
    return "\n".join(lines) + f"\n\nSuccessful episodes: {outcomes}."


def bc_screen_table(data: dict[str, Any]) -> str:
    """benchmarks/bc_screen.py: BC's success from one demo on every task, in bands, each task with its success."""
    rows = sorted(data["tasks"], key=lambda r: (r["success"], r["task"]))
    bands = [("0.20 or less", 0.0, 0.2), ("0.21-0.79", 0.2, 0.8), ("0.80 or more", 0.8, 1.0)]
    lines = ["| BC success | tasks | each task's success |", "|---|---|---|"]
    for name, low, high in bands:
        inside = [r for r in rows if (low < r["success"] <= high) or (low == 0.0 and r["success"] == 0.0)]
        cells = ", ".join(f"{r['task'].removesuffix('-v3')} {r['success']:.2f}" for r in inside)
        lines.append(f"| {name} | {len(inside)} | {cells} |")
    return "\n".join(lines)


def sweep_table(data: dict[str, Any]) -> str:
    """benchmarks/sweep_results.py: per task and setting, each seed's BC and final success and the IQMs over seeds
    with their 95% intervals; then the probability of improvement of each comparison asked for."""
    from koi_sb3.runs.statistics import SCORES, Interval

    def cell(interval: dict[str, float] | None) -> str:
        return "-" if interval is None else Interval(**interval).cell()

    def per_seed(record: dict[str, Any], key: str) -> str:
        order = sorted(range(len(record["seed_ids"])), key=lambda i: record["seed_ids"][i])
        return ", ".join("-" if record[key][i] is None else f"{record[key][i]:.2f}" for i in order)

    lines = ["| task | setting | seeds | BC per seed | final per seed | final, IQM [95% CI] "
             "| actor alone final, IQM | mean over the evaluations, IQM |", "|" + "---|" * 8]
    for r in sorted(data["records"], key=lambda r: (r["task"], r["method"])):
        intervals, seeds = r["intervals"], ", ".join(map(str, sorted(r["seed_ids"])))
        lines.append(f"| {r['task'].removesuffix('-v3')} | {r['method']} | {seeds} | {per_seed(r, 'bc_success')} "
                     f"| {per_seed(r, 'final_per_seed')} | {cell(intervals['final'])} "
                     f"| {cell(intervals['actor final'])} | {cell(intervals['all evaluations'])} |")
    if data["comparisons"]:
        names = {key: name for name, key in SCORES.items()}
        lines += ["", "| task | method vs baseline | score | seeds | paired | P(method ahead) [95% CI] | decided |",
                  "|" + "---|" * 7]
        for c in data["comparisons"]:
            lines.append(f"| {c['task'].removesuffix('-v3')} | {c['method']} vs {c['baseline']} | {names[c['score']]} "
                         f"| {c['seeds'][0]} | {'yes' if c['paired'] else 'no'} "
                         f"| {cell(c['probability_of_improvement'])} | {'yes' if c['decided'] else 'no'} |")
    finished = data["runs"]
    lines += ["", f"Finished runs: {finished['finished']} of the spec's {finished['in_spec']} "
              f"({data['spec']}); code revisions: {', '.join(r[:7] for r in data['revisions'])}."]
    return "\n".join(lines)


TABLES: dict[str, Callable[[dict[str, Any]], str]] = {
    "reward_families.py": reward_families_table,
    "bc_screen.py": bc_screen_table,
    "sweep_results.py": sweep_table,
    "sample_efficiency.py": learning_table,
    "cost.py": cost_tables,
    "learner_equality.py": learner_equality_table,
    "profile_update.py": profile_table,
    "torch_threads.py": torch_threads_table,
    "quickstart_time.py": quickstart_table,
    "pixels.py": pixels_table,
    "libero_experts.py": libero_experts_table,
}


def table(name: str) -> str:
    """The markdown table of docs/results/NAME.json, chosen by the benchmark its command ran."""
    path = RESULTS / f"{name}.json"
    if not path.exists():
        known = ", ".join(sorted(p.stem for p in RESULTS.glob("*.json")))
        raise SystemExit(f"no results file {path}; the results files are: {known}")
    data = json.loads(path.read_text())
    script = Path(shlex.split(data["command"])[1]).name if data["command"].startswith("python ") else ""
    if script not in TABLES and "sources" in data:  # records merged from several sample_efficiency.py files
        return f"<!-- from docs/results/{path.name} -->\n{pairs_table(data)}\n\n{source_line(data)}"
    if script not in TABLES:
        raise SystemExit(f"{path.name} was written by {data['command']!r}, which has no table here "
                         f"(tables: {', '.join(TABLES)})")
    return f"<!-- from docs/results/{path.name} -->\n{TABLES[script](data)}\n\n{source_line(data)}"


def redraw_figure(name: str) -> Path:
    """docs/figures/NAME.png drawn again from docs/figures/NAME.csv (the rows the benchmark saved)."""
    from koi_sb3.runs.plots import learning_curve_figure, read_learning_curve_csv, save_figure

    csv_path = FIGURES / f"{name}.csv"
    if not csv_path.exists():
        raise SystemExit(f"no figure data {csv_path}; figures with data: "
                         + ", ".join(sorted(p.stem for p in FIGURES.glob("*.csv"))))
    return save_figure(learning_curve_figure(read_learning_curve_csv(csv_path)), csv_path.with_suffix(".png"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="*", help="results files (docs/results/NAME.json) to print tables of")
    parser.add_argument("--figure", action="append", default=[], help="redraw docs/figures/NAME.png from its .csv")
    args = parser.parse_args()
    if not args.names and not args.figure:
        parser.error("name a results file or a --figure")
    for name in args.names:
        print(table(name) + "\n")
    for name in args.figure:
        print(f"wrote {redraw_figure(name)}")


if __name__ == "__main__":
    main()

"""Markdown tables from the benchmark results in docs/results/*.json (for docs/benchmarks.md).

    python benchmarks/report.py cost sample_efficiency ablations bc_regulariser reward_ranking
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def steps_cell(values: list[int | None]) -> str:
    reached = [v for v in values if v is not None]
    listing = ", ".join("never" if v is None else str(v) for v in values)
    return f"{sum(reached) / len(reached):.0f} ({len(reached)}/{len(values)} seeds: {listing})" if reached \
        else f"never ({listing})"


def learning_table(data: dict[str, Any]) -> str:
    steps = list(data["results"][0]["success_at"])
    lines = ["| task | method | seeds | " + " | ".join(f"success @ {s}" for s in steps)
             + " | mean over all evaluations | steps to 50% | steps to 80% |",
             "|" + "---|" * (6 + len(steps))]
    for row in data["results"]:
        cells = " | ".join(f"{row['success_at'][s]['mean']:.2f} ± {row['success_at'][s]['std']:.2f}" for s in steps)
        overall = row.get("mean_success")
        overall_cell = f"{overall['mean']:.2f} ± {overall['std']:.2f}" if overall else "-"
        lines.append(f"| {row['task']} | {row['method']} | {row['seeds']} | {cells} | {overall_cell} | "
                     f"{steps_cell(row['steps_to_50'])} | {steps_cell(row['steps_to_80'])} |")
    return "\n".join(lines) + f"\n\nCommand: `{data['command']}` ({data['machine']}, {data['date']}, " \
                              f"{data['wall_seconds']} s)."


def collapse_table(data: dict[str, Any]) -> str:
    """Per seed: BC's success (step 0), the largest fall below it after BC, the final change, the last step."""
    def cells(values: list[float | None]) -> str:
        return ", ".join("-" if v is None else f"{v:+.2f}" for v in values)

    lines = ["| task | method | BC success per seed | largest fall below BC | final - BC | last step |",
             "|---|---|---|---|---|---|"]
    for row in data["results"]:
        if "bc_success" not in row:
            continue
        bc = ", ".join("-" if v is None else f"{v:.2f}" for v in row["bc_success"])
        lines.append(f"| {row['task']} | {row['method']} | {bc} | {cells(row['worst_drop_below_bc'])} | "
                     f"{cells(row['final_minus_bc'])} | {', '.join(str(v) for v in row['last_step'])} |")
    return "\n".join(lines)


def cost_tables(data: dict[str, Any]) -> str:
    lines = ["| T | demos | loop of `ot.sinkhorn` (ms) | ours (ms) | speed-up | largest reward difference |",
             "|---|---|---|---|---|---|"]
    for row in data["ot"]:
        lines.append(f"| {row['T']} | {row['demos']} | {row['loop_ms']:.2f} | {row['ours_ms']:.2f} | "
                     f"{row['speedup']:.2f} | {row['max_reward_difference']:.1e} |")
    lines += ["", "| env | bare steps/s | wrapped steps/s | overhead | OT per episode (ms) | OT / bare episode |",
              "|---|---|---|---|---|---|"]
    for row in (data["wrapper"], data["wrapper_rendering"]):
        name = "drawer-open-v3, state obs" + (" + 84x84 render" if row["render"] else "")
        lines.append(f"| {name} | {row['bare_steps_per_s']:.0f} | {row['wrapped_steps_per_s']:.0f} | "
                     f"{row['overhead']:.1%} | {row['ot_ms_per_episode']:.2f} | "
                     f"{row['ot_share_of_bare_episode']:.1%} |")
    training = data["training"]
    lines += ["", "| algorithm | env steps/s | peak RSS (MiB) | wall time per step vs DDPG |", "|---|---|---|---|",
              f"| SB3 DDPG | {training['ddpg']['steps_per_s']:.1f} | {training['ddpg']['peak_rss_mib']:.0f} | 1.00 |",
              f"| KOIDDPG, Q-filtered BC regulariser | {training['koiddpg']['steps_per_s']:.1f} | "
              f"{training['koiddpg']['peak_rss_mib']:.0f} | {training['wall_time_ratio']:.2f} |",
              f"| KOIDDPG, regulariser off | {training['koiddpg_regulariser_off']['steps_per_s']:.1f} | "
              f"{training['koiddpg_regulariser_off']['peak_rss_mib']:.0f} | "
              f"{training['wall_time_ratio_regulariser_off']:.2f} |"]
    return "\n".join(lines) + f"\n\nCommand: `{data['command']}` ({data['machine']}, {data['date']}, " \
                              f"{data['wall_seconds']} s)."


def ranking_table(data: dict[str, Any]) -> str:
    lines = ["| task | features | marginal | still | first subgoal | done | ordered |", "|---|---|---|---|---|---|---|"]
    for row in data["rows"]:
        summed = row["summed"]
        lines.append(f"| {row['task']} | {row['features']} | {row['method']} | {summed['still']:.3f} | "
                     f"{summed['first subgoal']:.3f} | {summed['done']:.3f} | {'yes' if row['ordered'] else 'no'} |")
    return "\n".join(lines) + f"\n\nCommand: `{data['command']}` ({data['machine']}, {data['date']})."


def main() -> None:
    for name in sys.argv[1:] or ["cost", "sample_efficiency", "ablations", "bc_regulariser", "reward_ranking"]:
        path = RESULTS / f"{name}.json"
        if not path.exists():
            print(f"<!-- {path.name}: not run yet -->\n")
            continue
        data = json.loads(path.read_text())
        print(f"<!-- from docs/results/{path.name} -->")
        tables = {"cost": cost_tables, "reward_ranking": ranking_table}.get(name, learning_table)
        print(tables(data))
        if tables is learning_table and any("bc_success" in row for row in data["results"]):
            print()
            print(collapse_table(data))
        print()


if __name__ == "__main__":
    main()

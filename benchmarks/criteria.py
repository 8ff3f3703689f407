"""Four criteria of fine-tuning on the six paper tasks, judged from results files of benchmarks/sample_efficiency.py.

    python benchmarks/criteria.py paper_tasks_koi_rot --koi koi --rot rot

Each NAME is docs/results/NAME.json (or a path to a .json file). KOI's runs are the records labelled
--koi, ROT's those labelled --rot; BC is each KOI run's step-0 evaluation. With --pool, records of
one task and label from several files are pooled as disjoint seeds (give each seed in one file only).
Prints a markdown table (criteria_table below) and a one-line count. The ahead-of-ROT cell
says whether each seed's pair started from one BC policy ("one BC": the step-0 evaluations returned the
same to every digit, where the results files keep that return) or, for files without it, whether
both ran on one CPU (config.json's ``cpu``): on another instruction set a seed can start from another BC.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from koi_sb3.runs.summary import pool_records

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


PAPER_TASKS = ("bin-picking-v3", "button-press-topdown-v3", "door-open-v3", "door-unlock-v3", "drawer-close-v3",
               "drawer-open-v3")


@dataclass(frozen=True)
class TaskVerdict:
    """The four paper-task criteria on one task, from :func:`summarise_runs` records (None: no record to judge).

    ``final_at_least_bc``: KOI's final success, mean over seeds, is at least BC's (the step-0 evaluation).
    ``no_collapse``: no evaluation of any KOI seed after step 0 falls more than ``max_fall`` below its BC.
    ``reaches_target``: KOI's final success, mean over seeds, is at least ``target``.
    ``ahead_of_rot``: KOI's mean success over all evaluations (mean over seeds) is above ROT's, both means
    taken over the seeds both have (``rot_comparison`` says which, and the two means).
    """

    task: str
    koi: Mapping[str, Any] | None
    rot: Mapping[str, Any] | None
    final_at_least_bc: bool | None
    no_collapse: bool | None
    reaches_target: bool | None
    ahead_of_rot: bool | None
    max_fall: float = 0.20
    target: float = 0.80
    rot_comparison: str = "not run"


def _final_success(record: Mapping[str, Any]) -> list[float | None]:
    return [None if b is None or d is None else b + d
            for b, d in zip(record["bc_success"], record["final_minus_bc"], strict=True)]


def compare_on_shared_seeds(koi: Mapping[str, Any], rot: Mapping[str, Any]) -> tuple[bool | None, str]:
    """Whether KOI's mean success over all evaluations is above ROT's on the seeds both records have, and a
    line saying what was compared.

    Records with ``seed_ids`` for every seed are compared on the seeds they share; records without them
    (results files written before seed ids were kept) only when both have as many seeds, taken to be the
    same ones (the grid runs seeds 0, 1, ...); otherwise the verdict is None.

    Example:
        >>> koi = {"seeds": 3, "seed_ids": [0, 1, 2], "mean_success_per_seed": [0.4, 0.3, 0.6]}
        >>> rot = {"seeds": 2, "seed_ids": [0, 1], "mean_success_per_seed": [0.3, 0.3]}
        >>> compare_on_shared_seeds(koi, rot)
        (True, '0.35 against 0.30 (seeds 0, 1)')
    """
    koi_ids, rot_ids = koi.get("seed_ids") or [], rot.get("seed_ids") or []
    koi_means, rot_means = koi.get("mean_success_per_seed") or [], rot.get("mean_success_per_seed") or []
    complete = all(len(ids) == record["seeds"] and None not in ids and len(means) == record["seeds"]
                   and None not in means
                   for ids, means, record in ((koi_ids, koi_means, koi), (rot_ids, rot_means, rot)))
    if complete:
        shared = sorted(set(koi_ids) & set(rot_ids))
        if not shared:
            return None, f"not judged: no seed in common (KOI {sorted(koi_ids)}, ROT {sorted(rot_ids)})"
        koi_mean = float(np.mean([m for i, m in zip(koi_ids, koi_means, strict=True) if i in shared]))
        rot_mean = float(np.mean([m for i, m in zip(rot_ids, rot_means, strict=True) if i in shared]))
        seeds = ", ".join(str(i) for i in shared) + _pairing_note(koi, rot, shared)
        return koi_mean > rot_mean, f"{_against(koi_mean, rot_mean)} (seeds {seeds})"
    koi_mean, rot_mean = koi["mean_success"]["mean"], rot["mean_success"]["mean"]

    def count(seeds: int) -> str:
        return f"{seeds} seed" + ("s" if seeds != 1 else "")

    if koi["seeds"] != rot["seeds"]:
        return None, (f"not judged: KOI {koi_mean:.2f} over {count(koi['seeds'])}, ROT {rot_mean:.2f} over "
                      f"{count(rot['seeds'])}, seed ids not all recorded")
    return bool(koi_mean > rot_mean), f"{_against(koi_mean, rot_mean)} ({count(koi['seeds'])} each)"


def _against(koi_mean: float, rot_mean: float) -> str:
    """"0.41 against 0.38", with a third or fourth decimal where two would show a difference as a tie.

    Example:
        >>> _against(0.9994, 0.9964), _against(0.41, 0.38), _against(1.0, 1.0)
        ('0.999 against 0.996', '0.41 against 0.38', '1.00 against 1.00')
    """
    digits = 2
    while digits < 4 and koi_mean != rot_mean and f"{koi_mean:.{digits}f}" == f"{rot_mean:.{digits}f}":
        digits += 1
    return f"{koi_mean:.{digits}f} against {rot_mean:.{digits}f}"


def _pairing_note(koi: Mapping[str, Any], rot: Mapping[str, Any], shared: Sequence[Any]) -> str:
    """Whether each shared seed's KOI and ROT runs started from one BC policy: "; one BC" or "; seed 2 from
    different BCs" where both records have each seed's step-0 return (equal to every digit: one BC), else
    "; on one CPU" or "; seeds 1, 2 on different CPUs" where both name each seed's CPU, else "".

    Runs of one seed on CPUs with other instruction sets can start from different BC policies (the kernels
    round differently), so only pairs from one BC compare like for like.

    Example:
        >>> koi = {"seeds": 2, "seed_ids": [0, 1], "bc_return_per_seed": [12.5, 30.25]}
        >>> _pairing_note(koi, {**koi, "bc_return_per_seed": [12.5, 31.0]}, [0, 1])
        '; seed 1 from different BCs'
    """
    def per_seed(record: Mapping[str, Any], key: str) -> dict[Any, Any]:
        return dict(zip(record["seed_ids"], record.get(key) or [None] * record["seeds"], strict=True))

    def differing(what: str, same: str, other: str) -> str | None:
        koi_of, rot_of = per_seed(koi, what), per_seed(rot, what)
        if any(koi_of[i] is None or rot_of[i] is None for i in shared):
            return None
        different = [str(i) for i in shared if koi_of[i] != rot_of[i]]
        if not different:
            return f"; {same}"
        return f"; seed{'s' if len(different) > 1 else ''} {', '.join(different)} {other}"

    by_bc = differing("bc_return_per_seed", "one BC", "from different BCs")
    by_cpu = differing("cpu_per_seed", "on one CPU", "on different CPUs")
    return by_bc if by_bc is not None else by_cpu or ""


def judge_criteria(records: Iterable[Mapping[str, Any]], koi_label: str, rot_label: str,
                   tasks: Sequence[str] = PAPER_TASKS, max_fall: float = 0.20, target: float = 0.80,
                   pool: bool = False) -> list[TaskVerdict]:
    """Judge the paper-task criteria per task, KOI's runs being those labelled ``koi_label``, ROT's ``rot_label``.

    Where several records share a task and label, the one with the most seeds is judged (the later one on
    a tie: one results file extending another), or with ``pool=True`` they are pooled as disjoint seeds
    (:func:`pool_records`; for batches of seeds run separately).

    Example:
        >>> koi = {"task": "drawer-close-v3", "method": "koi", "seeds": 1, "bc_success": [0.8],
        ...        "worst_drop_below_bc": [0.1], "final_minus_bc": [0.2], "mean_success": {"mean": 0.9}}
        >>> rot = {**koi, "method": "rot", "mean_success": {"mean": 0.7}}
        >>> verdict, = judge_criteria([koi, rot], "koi", "rot", tasks=["drawer-close-v3"])
        >>> verdict.final_at_least_bc, verdict.no_collapse, verdict.reaches_target, verdict.ahead_of_rot
        (True, True, True, True)
    """
    grouped: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for record in records:
        grouped.setdefault((record["task"], record["method"]), []).append(record)
    chosen: dict[tuple[str, str], Mapping[str, Any]] = {
        key: pool_records(group) if pool else max(reversed(group), key=lambda r: r["seeds"])
        for key, group in grouped.items()}
    verdicts = []
    for task in tasks:
        koi, rot = chosen.get((task, koi_label)), chosen.get((task, rot_label))
        final_at_least_bc = no_collapse = reaches_target = ahead = None
        comparison = "not run"
        if koi is not None and "bc_success" in koi:
            finals, bcs = _final_success(koi), koi["bc_success"]
            if None not in finals and None not in bcs:
                final = float(np.mean([f for f in finals if f is not None]))
                final_at_least_bc = bool(final >= np.mean(bcs) - 1e-9)
                reaches_target = bool(final >= target - 1e-9)
            drops = [d for d in koi["worst_drop_below_bc"] if d is not None]
            no_collapse = bool(max(drops) <= max_fall + 1e-9) if drops else None
        if koi is not None and rot is not None:
            ahead, comparison = compare_on_shared_seeds(koi, rot)
        verdicts.append(TaskVerdict(task, koi, rot, final_at_least_bc, no_collapse, reaches_target, ahead,
                                    max_fall, target, comparison))
    return verdicts


def criteria_table(verdicts: Sequence[TaskVerdict]) -> str:
    """A markdown table of :func:`judge_criteria`'s verdicts: one row per criterion, one column per task, and the
    number of tasks meeting each; every cell shows the per-seed numbers it was judged on (the thresholds are
    the first verdict's).

    Example:
        >>> print(criteria_table([TaskVerdict("t", None, None, None, None, None, None)]).splitlines()[0])
        | criterion | t | tasks met |
    """
    def mark(value: bool | None) -> str:
        return "not judged" if value is None else ("met" if value else "**not met**")

    def seeds(values: Sequence[float | None], signed: bool = False) -> str:
        return ", ".join("-" if v is None else (f"{v:+.2f}" if signed else f"{v:.2f}") for v in values)

    def count(values: list[bool | None]) -> str:
        judged = [v for v in values if v is not None]
        return f"{sum(judged)} of {len(judged)}"

    max_fall, target = (verdicts[0].max_fall, verdicts[0].target) if verdicts else (0.20, 0.80)
    header = "| criterion | " + " | ".join(v.task for v in verdicts) + " | tasks met |"
    rows = [header, "|" + "---|" * (len(verdicts) + 2)]
    cells: dict[str, list[str]] = {"seeds (KOI / ROT)": [], "final >= BC": [], "no fall": [], "target": [],
                                   "rot": []}
    for v in verdicts:
        koi, rot = v.koi, v.rot
        cells["seeds (KOI / ROT)"].append(f"{koi['seeds'] if koi else 0} / {rot['seeds'] if rot else 0}")
        if koi is None or "bc_success" not in koi:
            for key in ("final >= BC", "no fall", "target"):
                cells[key].append("not run")
        else:
            finals = _final_success(koi)
            cells["final >= BC"].append(f"{mark(v.final_at_least_bc)}: {seeds(koi['final_minus_bc'], True)}")
            cells["no fall"].append(f"{mark(v.no_collapse)}: {seeds(koi['worst_drop_below_bc'], True)}")
            cells["target"].append(f"{mark(v.reaches_target)}: {seeds(finals)}")
        cells["rot"].append("not run" if koi is None or rot is None else
                            v.rot_comparison if v.ahead_of_rot is None else
                            f"{mark(v.ahead_of_rot)}: {v.rot_comparison}")
    names = {"seeds (KOI / ROT)": ("seeds (KOI / ROT)", None),
             "final >= BC": ("KOI's final success (mean over seeds) at least BC's; per seed final - BC",
                             [v.final_at_least_bc for v in verdicts]),
             "no fall": (f"no evaluation more than {max_fall * 100:.0f} points below BC; per seed largest fall",
                         [v.no_collapse for v in verdicts]),
             "target": (f">= {target:.0%} success at the end (mean over seeds); per seed final",
                        [v.reaches_target for v in verdicts]),
             "rot": ("KOI ahead of ROT in mean success over all evaluations (means over the seeds both have)",
                     [v.ahead_of_rot for v in verdicts])}
    for key, (name, values) in names.items():
        rows.append(f"| {name} | " + " | ".join(cells[key]) + f" | {'' if values is None else count(values)} |")
    return "\n".join(rows)



def results_path(name: str) -> Path:
    path = Path(name) if name.endswith(".json") else RESULTS / f"{name}.json"
    if not path.is_file():
        raise SystemExit(f"no results file {path} (give a NAME of docs/results/NAME.json or a .json path)")
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", nargs="+", metavar="NAME")
    parser.add_argument("--koi", required=True, help="label of KOI's runs, e.g. koi[ibrl-relative]")
    parser.add_argument("--rot", required=True, help="label of ROT's runs, e.g. rot[ibrl-relative]")
    parser.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS))
    parser.add_argument("--pool", action="store_true",
                        help="pool records of one task and label from several files as disjoint seeds (default: "
                             "judge the one with the most seeds)")
    args = parser.parse_args()
    records = [row for name in args.results for row in json.loads(results_path(name).read_text())["results"]]
    labels = sorted({row["method"] for row in records})
    if args.koi not in labels:
        raise SystemExit(f"no run labelled {args.koi!r} in the results given; their labels: {', '.join(labels)}")
    if args.rot not in labels:  # the other criteria can still be judged
        print(f"note: no run labelled {args.rot!r} in the results given (their labels: {', '.join(labels)}); "
              "the ahead-of-ROT row is left unjudged", file=sys.stderr)
    try:
        verdicts = judge_criteria(records, args.koi, args.rot, tasks=args.tasks, pool=args.pool)
    except ValueError as error:  # records that cannot be pooled: say which, without a traceback
        raise SystemExit(f"criteria.py: {error}") from None
    print(criteria_table(verdicts))
    met = {name: sum(bool(getattr(v, name)) for v in verdicts)
           for name in ("final_at_least_bc", "no_collapse", "reaches_target", "ahead_of_rot")}
    print(f"\nCommand: `python {shlex.join(sys.argv)}`. Tasks met (of {len(verdicts)}): "
          + ", ".join(f"{k} {n}" for k, n in met.items()))


if __name__ == "__main__":
    main()

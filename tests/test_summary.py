"""The learning summaries, and the paper-task criteria of benchmarks/criteria.py, from run directories."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from koi_sb3.runs.summary import pool_records, summarise_runs

_CRITERIA = Path(__file__).resolve().parents[1] / "benchmarks" / "criteria.py"
_spec = importlib.util.spec_from_file_location("criteria", _CRITERIA)
criteria = importlib.util.module_from_spec(_spec)
sys.modules["criteria"] = criteria  # dataclasses look their module up by name
_spec.loader.exec_module(criteria)
criteria_table, judge_criteria = criteria.criteria_table, criteria.judge_criteria


def write_run(root: Path, task: str, label: str, seed: int, success: list[float],
              cpu: dict | None = None, bc_return: float | None = None) -> Path:
    """A run in koi-sb3 train's layout; its step-0 return is left blank (no BC identity to compare) unless given."""
    run = root / task / label / f"seed{seed}"
    run.mkdir(parents=True)
    config = {"task": task, "method": label.split("[")[0], "seed": seed} | ({"cpu": cpu} if cpu else {})
    (run / "config.json").write_text(json.dumps(config))
    step_zero = "" if bc_return is None else repr(bc_return)
    rows = "".join(f"{10000 * i},{s},{step_zero if i == 0 else 0.0},50\n" for i, s in enumerate(success))
    (run / "evaluations.csv").write_text("step,success_rate,mean_return,episodes\n" + rows)
    return run


def summarise(root: Path, curves: dict[tuple[str, str], list[list[float]]],
              cpus: dict[tuple[str, str], list[dict | None]] | None = None) -> list[dict]:
    groups = {key: [write_run(root, *key, seed, s, (cpus or {}).get(key, [None] * len(seeds))[seed])
                    for seed, s in enumerate(seeds)] for key, seeds in curves.items()}
    return summarise_runs(groups, [10000, 20000])


def test_criteria_follow_the_per_seed_curves(tmp_path: Path) -> None:
    records = summarise(tmp_path, {
        ("drawer-close-v3", "koi"): [[0.8, 0.6, 0.9], [0.6, 0.5, 0.9]],  # falls of 0.20 and 0.10: not > 20 points
        ("drawer-close-v3", "rot"): [[0.8, 0.8, 0.8], [0.6, 0.6, 0.6]],
        ("drawer-open-v3", "koi"): [[0.4, 0.1, 0.5], [0.4, 0.3, 0.3]],  # a 0.30 fall; final mean 0.4 = BC's
        ("drawer-open-v3", "rot"): [[0.4, 0.4, 0.4], [0.4, 0.4, 0.4]],
    })
    close, open_, bins = judge_criteria(records, "koi", "rot", tasks=["drawer-close-v3", "drawer-open-v3",
                                                                      "bin-picking-v3"])
    assert (close.final_at_least_bc, close.no_collapse, close.reaches_target, close.ahead_of_rot) == \
        (True, True, True, True)  # KOI's mean over evaluations (0.72) above ROT's (0.70)
    assert (open_.final_at_least_bc, open_.no_collapse, open_.reaches_target, open_.ahead_of_rot) == \
        (True, False, False, False)
    assert (bins.koi, bins.final_at_least_bc, bins.ahead_of_rot) == (None, None, None)
    table = criteria_table([close, open_, bins])
    assert "**not met**: +0.30, +0.10" in table  # the per-seed falls the verdict was judged on
    assert table.splitlines()[-1].endswith("| 1 of 2 |")  # ahead of ROT: judged on the two tasks with both
    assert "not run" in table


def test_ahead_of_rot_is_judged_on_the_seeds_both_have(tmp_path: Path) -> None:
    koi = summarise(tmp_path / "koi", {("bin-picking-v3", "koi"): [[0.0, 0.4], [0.0, 0.2], [0.0, 1.0]]})
    rot = summarise(tmp_path / "rot", {("bin-picking-v3", "rot"): [[0.0, 0.5], [0.0, 0.3]]})
    assert koi[0]["seed_ids"] == [0, 1, 2] and koi[0]["mean_success_per_seed"] == [0.2, 0.1, 0.5]
    verdict, = judge_criteria(koi + rot, "koi", "rot", tasks=["bin-picking-v3"])
    # over all seeds KOI (0.27) would be ahead of ROT (0.20); on seeds 0 and 1 it is behind (0.15 against 0.20)
    assert verdict.ahead_of_rot is False and verdict.rot_comparison == "0.15 against 0.20 (seeds 0, 1)"
    assert "**not met**: 0.15 against 0.20 (seeds 0, 1)" in criteria_table([verdict])
    old = [{key: value for key, value in record.items() if key not in ("seed_ids", "mean_success_per_seed")}
           for record in koi + rot]  # a results file from before seed ids were kept
    verdict, = judge_criteria(old, "koi", "rot", tasks=["bin-picking-v3"])
    assert verdict.ahead_of_rot is None and verdict.rot_comparison.startswith("not judged: KOI 0.27 over 3 seeds")
    assert "| 0 of 0 |" in criteria_table([verdict]).splitlines()[-1]
    verdict, = judge_criteria([{**old[0], "seeds": 1}, old[1]], "koi", "rot", tasks=["bin-picking-v3"])
    assert verdict.rot_comparison.endswith("over 1 seed, ROT 0.20 over 2 seeds, seed ids not all recorded")
    verdict, = judge_criteria([{**old[0], "method": "rot"}, old[0]], "koi", "rot", tasks=["bin-picking-v3"])
    assert verdict.ahead_of_rot is False and verdict.rot_comparison == "0.27 against 0.27 (3 seeds each)"
    near = {**old[1], "mean_success": {"mean": 0.8 / 3 - 0.001, "std": 0.0}, "seeds": 3}  # a tie at two decimals
    verdict, = judge_criteria([old[0], near], "koi", "rot", tasks=["bin-picking-v3"])
    assert verdict.ahead_of_rot is True and verdict.rot_comparison == "0.267 against 0.266 (3 seeds each)"


def test_the_record_with_most_seeds_is_judged(tmp_path: Path) -> None:
    one = summarise(tmp_path / "a", {("door-open-v3", "koi"): [[0.2, 0.0]]})
    three = summarise(tmp_path / "b", {("door-open-v3", "koi"): [[0.2, 0.2], [0.2, 0.3], [0.2, 0.4]]})
    for records in (one + three, three + one):
        verdict, = judge_criteria(records, "koi", "rot", tasks=["door-open-v3"])
        assert verdict.koi is not None and verdict.koi["seeds"] == 3
        assert verdict.final_at_least_bc and verdict.no_collapse and verdict.ahead_of_rot is None


@pytest.mark.parametrize("falls, expected", [([0.2, 0.0], True), ([0.21, 0.0], False)])
def test_a_fall_of_exactly_twenty_points_is_no_collapse(tmp_path: Path, falls: list[float],
                                                        expected: bool) -> None:
    curves = [[0.86, round(0.86 - f, 2), 0.9] for f in falls]
    verdict, = judge_criteria(summarise(tmp_path, {("drawer-close-v3", "koi"): curves}), "koi", "rot",
                              tasks=["drawer-close-v3"])
    assert verdict.no_collapse is expected


def test_pooled_batches_of_seeds_equal_one_summary_of_all(tmp_path: Path) -> None:
    curves = [[0.2, 0.0, 0.4], [0.3, 0.5, 0.1], [0.1, 0.1, 0.6]]
    whole, = summarise(tmp_path / "all", {("door-open-v3", "rot"): curves})
    first, = summarise(tmp_path / "first", {("door-open-v3", "rot"): curves[:2]})
    last, = summarise(tmp_path / "last", {("door-open-v3", "rot"): curves[2:]})
    with pytest.raises(ValueError, match=r"door-open-v3 rot both hold seed\(s\) 0: pool each seed from one results"):
        pool_records([first, last])  # both batches numbered their seed 0: one seed would count twice
    last = {**last, "seed_ids": [2]}
    pooled = pool_records([first, last])
    for key in ("seeds", "bc_success", "worst_drop_below_bc", "final_minus_bc", "steps_to_50", "last_step"):
        assert pooled[key] == whole[key]
    for stat in ("mean", "std"):
        assert pooled["mean_success"][stat] == pytest.approx(whole["mean_success"][stat])
        assert pooled["success_at"]["20000"][stat] == pytest.approx(whole["success_at"]["20000"][stat])
    verdict, = judge_criteria([first, last], "koi", "rot", tasks=["door-open-v3"], pool=True)
    assert verdict.rot is not None and verdict.rot["seeds"] == 3
    with pytest.raises(ValueError, match="one task and label"):
        pool_records([first, {**last, "method": "koi"}])


ZEN3 = {"model_name": "AMD EPYC", "family": 25, "model": 1, "speed_flags": ["avx2"]}
ZEN5 = {"model_name": "AMD EPYC", "family": 26, "model": 2, "speed_flags": ["avx2", "avx512_bf16", "avx512f"]}


def test_the_rot_comparison_says_whether_each_pair_ran_on_one_cpu(tmp_path: Path) -> None:
    curves = {("door-unlock-v3", "koi"): [[0.8, 0.9], [0.8, 0.7]], ("door-unlock-v3", "rot"): [[0.8, 0.8], [0.8, 0.8]]}
    cases = [({("door-unlock-v3", "koi"): [ZEN3, ZEN5], ("door-unlock-v3", "rot"): [ZEN3, ZEN5]}, "; on one CPU"),
             ({("door-unlock-v3", "koi"): [ZEN3, ZEN3], ("door-unlock-v3", "rot"): [ZEN3, ZEN5]},
              "; seed 1 on different CPUs"),
             ({("door-unlock-v3", "koi"): [ZEN5, ZEN3], ("door-unlock-v3", "rot"): [ZEN3, ZEN5]},
              "; seeds 0, 1 on different CPUs"),
             ({("door-unlock-v3", "koi"): [ZEN3, None], ("door-unlock-v3", "rot"): [ZEN3, ZEN3]}, "")]
    for number, (cpus, note) in enumerate(cases):
        records = summarise(tmp_path / str(number), curves, cpus)
        if number == 0:
            assert records[0]["cpu_per_seed"] == ["AMD EPYC (family 25 model 1; avx2)",
                                                  "AMD EPYC (family 26 model 2; avx2, avx512_bf16, avx512f)"]
        verdict, = judge_criteria(records, "koi", "rot", tasks=["door-unlock-v3"])
        assert verdict.rot_comparison == f"0.80 against 0.80 (seeds 0, 1{note})"


def test_the_rot_comparison_says_whether_each_pair_started_from_one_bc(tmp_path: Path) -> None:
    """Equal step-0 returns mean one BC policy even across CPUs (two AMD EPYCs computed one BC for door-open
    seed 2); they decide over the CPU names, which are the fallback."""
    task = "door-open-v3"
    koi = [write_run(tmp_path, task, "koi", seed, [0.82, 0.9], ZEN3, bc_return=r)
           for seed, r in enumerate([2345.2492505822183, 118.79291152199139])]
    rot = [write_run(tmp_path, task, "rot", seed, [0.82, 0.5], ZEN5, bc_return=r)
           for seed, r in enumerate([2345.2492505822183, 118.7929115219914])]  # seed 1: one digit off
    records = summarise_runs({(task, "koi"): koi, (task, "rot"): rot}, [10000])
    assert records[0]["bc_return_per_seed"] == [2345.2492505822183, 118.79291152199139]
    verdict, = judge_criteria(records, "koi", "rot", tasks=[task])
    assert verdict.rot_comparison == "0.86 against 0.66 (seeds 0, 1; seed 1 from different BCs)"
    seed_zero = [{**r, "seeds": 1, **{k: v[:1] for k, v in r.items() if isinstance(v, list)}} for r in records]
    verdict, = judge_criteria(seed_zero, "koi", "rot", tasks=[task])
    assert verdict.rot_comparison == "0.86 against 0.66 (seeds 0; one BC)"


def test_pooling_keeps_a_per_seed_list_that_only_a_later_record_has(tmp_path: Path) -> None:
    old, = summarise(tmp_path / "old", {("door-open-v3", "rot"): [[1.0, 1.0]]})
    del old["cpu_per_seed"]  # a results file from before CPUs were recorded
    new, = summarise(tmp_path / "new", {("door-open-v3", "rot"): [[0.9, 1.0]]}, {("door-open-v3", "rot"): [ZEN3]})
    new["seed_ids"] = [1]
    assert pool_records([old, new])["cpu_per_seed"] == [None, "AMD EPYC (family 25 model 1; avx2)"]

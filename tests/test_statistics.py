"""Evaluations of the actor alone beside the deployed policy, and the rliable statistics of the summaries."""

import csv
import json

import gymnasium as gym
import numpy as np
import pytest

from koi_sb3.runs.evaluation import record_evaluation
from koi_sb3.runs.plots import learning_curve_data
from koi_sb3.runs.statistics import compare_records, enough_seeds, interquartile_mean, probability_of_improvement
from koi_sb3.runs.summary import summarise_runs


class Reach(gym.Env):
    """Succeeds when the first action is positive (one step)."""

    observation_space = gym.spaces.Box(-1, 1, (1,))
    action_space = gym.spaces.Box(-1, 1, (1,))

    def reset(self, *, seed=None, options=None):
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        return np.zeros(1, dtype=np.float32), 1.0, True, False, {"is_success": bool(action[0] > 0)}


class Acts:
    def __init__(self, value):
        self.value = value

    def predict(self, observation, deterministic=True):
        return np.array([self.value]), None


class Deployed(Acts):
    """Acts +1 as deployed (BC's proposal wins); its actor alone acts -1."""

    def __init__(self, proposals_on):
        super().__init__(1.0)
        self.policy = Acts(-1.0)
        self.proposals = type("P", (), {"enabled": proposals_on})()


def test_the_actor_alone_is_evaluated_beside_the_deployed_policy(tmp_path):
    path = tmp_path / "evaluations.csv"
    record_evaluation(Deployed(proposals_on=True), Reach, 2, 0, path)
    record_evaluation(Deployed(proposals_on=False), Reach, 2, 10, path)
    rows = list(csv.DictReader(path.open()))
    assert (rows[0]["success_rate"], rows[0]["actor_success_rate"]) == ("1.0", "0.0")
    assert (rows[1]["success_rate"], rows[1]["actor_success_rate"]) == ("1.0", "1.0")  # no proposals: the same


def test_an_evaluations_file_without_actor_columns_keeps_its_header(tmp_path):
    path = tmp_path / "evaluations.csv"
    path.write_text("step,success_rate,mean_return,episodes\n0,0.5,1.0,2\n")
    record_evaluation(Deployed(proposals_on=True), Reach, 2, 10, path)
    assert path.read_text().splitlines() == ["step,success_rate,mean_return,episodes", "0,0.5,1.0,2",
                                             "10,1.0,1.0,2"]


def make_run(root, name, seed, deployed, actor, proposals="calibrated", bc_return=1.5):
    run = root / name / f"seed{seed}"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"task": "t", "method": name, "seed": seed,
                                                 "resolved_learner": {"proposals": proposals}}))
    lines = ["step,success_rate,mean_return,episodes,actor_success_rate,actor_mean_return"]
    for step, (d, a) in enumerate(zip(deployed, actor, strict=True)):
        lines.append(f"{step * 10},{d},{bc_return if step == 0 else 1.0},10,{a},1.0")
    (run / "evaluations.csv").write_text("\n".join(lines) + "\n")
    return run


def test_summaries_and_curves_keep_the_actor_alone(tmp_path):
    runs = [make_run(tmp_path, "koi", s, [0.2, 0.6, 0.8], [0.2, 0.4, 0.5 + 0.1 * s]) for s in range(2)]
    record = summarise_runs({("t", "koi"): runs}, [20])[0]
    assert record["final_per_seed"] == [0.8, 0.8]
    assert record["actor_final_per_seed"] == [0.5, 0.6]
    assert record["actor_mean_success_per_seed"] == pytest.approx([1.1 / 3, 1.2 / 3])
    methods = {row["method"] for row in learning_curve_data(runs)}
    assert methods == {"koi", "koi, actor alone"}
    plain = make_run(tmp_path, "rot", 0, [0.2, 0.3, 0.4], [0.2, 0.3, 0.4], proposals="off")
    assert {row["method"] for row in learning_curve_data([plain])} == {"rot"}


def test_iqm_is_the_mean_of_the_middle_half():
    scores = np.array([0.0, 0.1, 0.5, 0.6, 0.7, 0.8, 0.95, 1.0])
    assert interquartile_mean(scores, reps=200).point == pytest.approx(np.mean([0.5, 0.6, 0.7, 0.8]))


def test_paired_seeds_compare_seed_by_seed():
    """The seeds' BC levels differ a lot, the methods by a little and always the same way: paired, the method is
    ahead on every seed; unpaired, the spread between seeds hides it."""
    rng = np.random.default_rng(0)
    base = rng.uniform(0, 0.9, 8)
    koi, rot = base + 0.05, base + rng.normal(0, 0.01, 8)
    paired = probability_of_improvement(koi, rot, paired=True, reps=1000)
    unpaired = probability_of_improvement(koi, rot, paired=False, reps=1000)
    assert (paired.point, paired.low, paired.high) == (1.0, 1.0, 1.0)
    assert 0.5 < unpaired.point < 0.7 and not unpaired.excludes(0.5)
    mixed = probability_of_improvement(np.array([1.0, 0.0, 0.5, 0.5]), np.array([0.0, 1.0, 0.5, 0.4]), paired=True,
                                       reps=1000)
    assert mixed.point == pytest.approx((1 + 0 + 0.5 + 1) / 4)
    with pytest.raises(ValueError, match="seed by seed"):
        probability_of_improvement(koi, rot[:7], paired=True)


def test_compare_records_pairs_seeds_that_start_from_one_bc(tmp_path):
    koi = [make_run(tmp_path, "koi", s, [0.1, f], [0.1, 0.4], bc_return=10 + s)
           for s, f in enumerate([0.5, 0.55, 0.6, 0.65])]
    rot = [make_run(tmp_path, "rot", s, [0.1, f], [0.1, 0.3], bc_return=10 + s)
           for s, f in enumerate([0.3, 0.4, 0.5, 0.7])]
    records = summarise_runs({("t", "koi"): koi, ("t", "rot"): rot}, [10])
    row = compare_records(records, "koi", "rot", score="final_per_seed", reps=500)[0]
    assert row["paired"] and row["seeds"] == [4, 4]
    assert row["probability_of_improvement"]["point"] == pytest.approx(0.75)  # seeds 0-2 ahead, seed 3 behind
    other = [make_run(tmp_path, "rot2", s, [0.1, 0.3], [0.1, 0.3], bc_return=99.0) for s in range(4)]
    records = summarise_runs({("t", "koi"): koi, ("t", "rot2"): other}, [10])
    assert not compare_records(records, "koi", "rot2", score="final_per_seed", reps=200)[0]["paired"]


def test_seeds_too_few_to_decide_anything_are_not_decided(tmp_path):
    """Two seeds that agree bootstrap to an interval of width 0; only six paired seeds all on one side pass the
    exact sign test at 5%, and only then does a comparison count as decided."""
    def records(seeds):
        koi = [make_run(tmp_path, f"koi{seeds}", s, [0.1, 0.9], [0.1, 0.3], bc_return=10 + s) for s in range(seeds)]
        rot = [make_run(tmp_path, f"rot{seeds}", s, [0.1, 0.5], [0.1, 0.3], bc_return=10 + s) for s in range(seeds)]
        return summarise_runs({("t", "koi"): koi, ("t", "rot"): rot}, [10])

    two = compare_records(records(2), "koi", "rot", score="final_per_seed", reps=200)[0]
    assert two["paired"] and two["probability_of_improvement"] == {"point": 1.0, "low": 1.0, "high": 1.0}
    assert not two["decided"]
    assert not compare_records(records(5), "koi", "rot", score="final_per_seed", reps=200)[0]["decided"]
    assert compare_records(records(6), "koi", "rot", score="final_per_seed", reps=200)[0]["decided"]
    assert [enough_seeds(n, n, paired=False) for n in (3, 4)] == [False, True]

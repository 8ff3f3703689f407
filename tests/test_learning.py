"""Longer learning checks (`bash .ci/test.sh -m slow`, about 1 minute)."""

import pytest

from koi_sb3.runs.config import config_for_protocol
from koi_sb3.runs.pipeline import train


@pytest.mark.slow
def test_koi_fine_tuning_succeeds_on_drawer_open(tmp_path):
    # On the demo's own variation, seed 1's BC start fails on drawer-open; fine-tuning with IBRL's proposals and a
    # linearly decaying BC weight (1,000 seed steps) solves it by 2,000 steps.
    config = config_for_protocol("fixed-variation", task="drawer-open-v3", method="koi", steps=6000, seed=1,
                                 learner="paper", proposals="ibrl", bc_weight_mode="linear", learning_starts=1000)
    result = train(config, tmp_path / "run")
    assert result.final_evaluation is not None and result.final_evaluation.success_rate == 1.0

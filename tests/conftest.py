import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from envs import ContinuousCartPole, record_demo


@pytest.fixture
def cartpole_demo():
    return record_demo(ContinuousCartPole(max_steps=60), seed=0)

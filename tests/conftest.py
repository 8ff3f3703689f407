import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from clitools import invoke
from envs import ContinuousCartPole, record_demo


@pytest.fixture
def cartpole_demo():
    return record_demo(ContinuousCartPole(max_steps=60), seed=0)


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    """One scripted-expert drawer-open demo recorded by `koi-sb3 collect`, per test module."""
    folder = tmp_path_factory.mktemp("demos")
    result = invoke("collect", "--task", "drawer-open-v3", "--episodes", "1", "--out", folder)
    assert result.exit_code == 0, result.output
    return folder / "demos.npz"

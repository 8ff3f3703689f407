"""The package's layering: importing one layer does not pull in the ones above it."""

import subprocess
import sys


def test_importing_the_reward_layer_does_not_import_sb3():
    """`import koi_sb3.rewards` stays on its layer (numpy, POT): the package's names load lazily."""
    code = "import sys, koi_sb3.rewards; print('stable_baselines3' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"

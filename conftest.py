"""Set-up shared by the tests in tests/ and the doctests in koi_sb3/."""

import pytest


@pytest.fixture(autouse=True, scope="session")
def sb3_logs_under_pytest_tmp(tmp_path_factory):
    """Point SB3's default logger folder into pytest's own temporary tree.

    An SB3 ``learn()`` without a logger of its own makes an empty ``/tmp/SB3-<time>`` folder
    (``stable_baselines3.common.logger.configure``); a test run makes about a hundred of them.
    """
    patch = pytest.MonkeyPatch()
    patch.setenv("SB3_LOGDIR", str(tmp_path_factory.mktemp("sb3-logs")))
    yield
    patch.undo()

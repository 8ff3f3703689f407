"""koi-sb3: KOI (hybrid key-state guided online imitation, CoRL 2024) for Stable-Baselines3.

Subpackages, each importing only those before it: ``demos`` and ``choices`` (the data and the named
choices); ``ot`` (the OT reward and its features: numpy, POT) and ``keystates`` (OpenCV; a VLM
client); ``envs`` (env wrappers and pixels: gymnasium); ``learner`` (KOIDDPG, its presets, proposals,
buffers and networks: SB3, torch); ``suites`` (where envs and experts come from: Meta-World, any
gymnasium env, LIBERO); ``runs`` (config, the `koi-sb3 train` pipeline, run directories, sweeps,
summaries, plots); then the CLI. The names below load their subpackage on first use, so
``import koi_sb3.ot.rewards`` does not import SB3.

Example:
    >>> import koi_sb3
    >>> koi_sb3.KOIDDPG.__module__, koi_sb3.ot_rewards.__module__
    ('koi_sb3.learner.algorithm', 'koi_sb3.ot.rewards')
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

# OpenMP reads its wait policy once, when torch is first imported: PASSIVE lets torch's threads sleep
# between parallel regions instead of spinning (beside one busy core a BC run took 4.6x as long with
# OpenMP's default, 1.05x with PASSIVE). Set unless the environment names a policy; an empty value
# keeps OpenMP's own default. It takes effect where koi_sb3 is imported before torch.
if "OMP_WAIT_POLICY" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
elif not os.environ["OMP_WAIT_POLICY"]:
    del os.environ["OMP_WAIT_POLICY"]  # libgomp would warn about an empty value

__version__ = "1.0.0"

# Public name -> the module that defines it.
_EXPORTS = {
    "KOIDDPG": "koi_sb3.learner.algorithm",
    "EpisodeRewardReplayBuffer": "koi_sb3.learner.buffers",
    "Demonstration": "koi_sb3.demos",
    "load_demos": "koi_sb3.demos",
    "save_demos": "koi_sb3.demos",
    "Standardizer": "koi_sb3.ot.features",
    "KeyStates": "koi_sb3.keystates",
    "compute_key_states": "koi_sb3.keystates",
    "koi_weights": "koi_sb3.keystates",
    "OTRewarder": "koi_sb3.ot.rewards",
    "RewardScaler": "koi_sb3.ot.rewards",
    "best_demo_rewards": "koi_sb3.ot.rewards",
    "ot_rewards": "koi_sb3.ot.rewards",
    "KOIRewardWrapper": "koi_sb3.envs.wrapper",
}

__all__ = [
    "KOIDDPG",
    "Demonstration",
    "EpisodeRewardReplayBuffer",
    "KOIRewardWrapper",
    "KeyStates",
    "OTRewarder",
    "RewardScaler",
    "Standardizer",
    "__version__",
    "best_demo_rewards",
    "compute_key_states",
    "koi_weights",
    "load_demos",
    "ot_rewards",
    "save_demos",
]

if TYPE_CHECKING:
    from koi_sb3.demos import Demonstration, load_demos, save_demos
    from koi_sb3.envs.wrapper import KOIRewardWrapper
    from koi_sb3.keystates import KeyStates, compute_key_states, koi_weights
    from koi_sb3.learner.algorithm import KOIDDPG
    from koi_sb3.learner.buffers import EpisodeRewardReplayBuffer
    from koi_sb3.ot.features import Standardizer
    from koi_sb3.ot.rewards import OTRewarder, RewardScaler, best_demo_rewards, ot_rewards


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'koi_sb3' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # the next lookup is a plain attribute
    return value


def __dir__() -> list[str]:
    return __all__

"""koi-sb3: KOI (hybrid key-state guided online imitation, CoRL 2024) for Stable-Baselines3.

Layers, each adding one dependency: ``rewards`` and ``keystates`` (numpy, POT,
OpenCV), ``wrapper`` (gymnasium), ``algorithm`` (SB3, torch), and the CLI.
"""

from koi_sb3.algorithm import KOIDDPG
from koi_sb3.buffers import EpisodeRewardReplayBuffer
from koi_sb3.demos import Demonstration, load_demos, save_demos
from koi_sb3.features import Standardizer
from koi_sb3.keystates import KeyStates, compute_key_states, koi_weights
from koi_sb3.rewards import OTRewarder, RewardScaler, best_demo_rewards, ot_rewards
from koi_sb3.wrapper import KOIRewardWrapper

__version__ = "0.1.0"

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

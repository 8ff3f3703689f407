"""Network presets for KOIDDPG's actor and critics, as SB3 ``policy_kwargs``.

``"sb3"``: SB3's plain MLP on the observation. ``"public-code"``: the public KOI/ROT code's
shape: a trunk ``Linear -> LayerNorm -> Tanh`` to 50 features (one per network: actor and
critic each own theirs), then the hidden layers (1024, 1024 there).

Example:
    >>> import gymnasium as gym, torch as th
    >>> trunk = TrunkFeatures(gym.spaces.Box(-1, 1, (39,)), features_dim=50)
    >>> trunk(th.zeros(4, 39)).shape
    torch.Size([4, 50])
    >>> sorted(policy_kwargs_for("public-code", (1024, 1024)))
    ['features_extractor_class', 'features_extractor_kwargs', 'n_critics', 'net_arch', 'share_features_extractor']
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.td3.policies import TD3Policy

from koi_sb3.choices import NETWORKS, NetShape, check_choice

__all__ = ["NETWORKS", "KOIPolicy", "TrunkFeatures", "policy_kwargs_for"]



class TrunkFeatures(BaseFeaturesExtractor):
    """``(B, *obs_shape) -> (B, features_dim)``: flatten, Linear, LayerNorm, Tanh (DrQ-v2's trunk)."""

    def __init__(self, observation_space: gym.Space[Any], features_dim: int = 50) -> None:
        super().__init__(observation_space, features_dim)
        inputs = int(np.prod(observation_space.shape or (1,)))
        self.trunk = th.nn.Sequential(th.nn.Flatten(), th.nn.Linear(inputs, features_dim),
                                      th.nn.LayerNorm(features_dim), th.nn.Tanh())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.trunk(observations.float())


class KOIPolicy(TD3Policy):
    """SB3's TD3/DDPG MLP policy, with an optional LayerNorm after every hidden layer of each Q head.

    ``critic_layer_norm=True`` is RLPD's fix for critics that extrapolate to large values on
    actions the data does not cover (Ball et al., 2023); the actor is unchanged.

    Example:
        >>> from stable_baselines3.common.utils import ConstantSchedule
        >>> box = gym.spaces.Box(-1, 1, (3,))
        >>> policy = KOIPolicy(box, box, ConstantSchedule(1e-3), net_arch=[8, 8], critic_layer_norm=True)
        >>> [type(m).__name__ for m in policy.critic.q_networks[0]]
        ['Linear', 'LayerNorm', 'ReLU', 'Linear', 'LayerNorm', 'ReLU', 'Linear']
    """

    def __init__(self, *args: Any, critic_layer_norm: bool = False, **kwargs: Any) -> None:
        self.critic_layer_norm = critic_layer_norm
        super().__init__(*args, **kwargs)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> ContinuousCritic:
        critic = super().make_critic(features_extractor)
        if self.critic_layer_norm:
            for index, q_net in enumerate(critic.q_networks):
                layers: list[th.nn.Module] = []
                modules = list(q_net.children())
                for position, module in enumerate(modules):
                    layers.append(module)
                    if isinstance(module, th.nn.Linear) and position < len(modules) - 1:
                        layers.append(th.nn.LayerNorm(module.out_features))
                new_net = th.nn.Sequential(*layers).to(self.device)
                critic.q_networks[index] = new_net
                critic.add_module(f"qf{index}", new_net)
        return critic

    def set_training_mode(self, mode: bool) -> None:
        """SB3's, skipped when the actor and critic are already in ``mode``: SB3 calls it before every action,
        and each call would otherwise walk every submodule of the policy."""
        if self.training == mode and self.actor.training == mode and self.critic.training == mode:
            return
        super().set_training_mode(mode)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "critic_layer_norm": self.critic_layer_norm}


def policy_kwargs_for(net: NetShape, net_arch: Sequence[int], n_critics: int = 2, features_dim: int = 50,
                      critic_layer_norm: bool = False) -> dict[str, Any]:
    """SB3 ``policy_kwargs`` for a network preset (see the module docstring) for :class:`KOIPolicy`."""
    check_choice("net", net, NETWORKS)
    kwargs: dict[str, Any] = {"net_arch": list(net_arch), "n_critics": n_critics}
    if critic_layer_norm:
        kwargs["critic_layer_norm"] = True
    if net == "public-code":
        kwargs.update(features_extractor_class=TrunkFeatures, features_extractor_kwargs={"features_dim": features_dim},
                      share_features_extractor=False)
    return kwargs

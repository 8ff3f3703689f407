"""DrQ-v2's pixel encoder as SB3 features extractors, and the policy that shares it the DrQ-v2 way.

DrQ-v2 (and the public KOI/ROT code) encodes frames with one conv stack shared by actor and
critic, trained by the critic's loss alone: the actor reads the encoder's output detached.
Each network then has its own trunk ``Linear -> LayerNorm -> Tanh`` to 50 features. SB3's
own sharing (``share_features_extractor=True``) does the opposite (the actor's loss trains
it), so :class:`DrQPolicy` wires the extractors itself.

Example:
    >>> import gymnasium as gym, torch as th
    >>> space = gym.spaces.Box(0, 255, (9, 84, 84), dtype="uint8")
    >>> encoder = DrQEncoder(space)
    >>> encoder(th.zeros(2, 9, 84, 84)).shape   # values in [0, 255] -> (B, 32 * 35 * 35)
    torch.Size([2, 39200])
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.td3.policies import Actor

from koi_sb3.envs.pixels import PIXELS_KEY
from koi_sb3.learner.networks import KOIPolicy

__all__ = ["DrQEncoder", "DrQPolicy", "PixelFeatures", "is_pixel_space", "make_reward_features"]


def is_pixel_space(space: spaces.Space[Any]) -> bool:
    """A channel-first uint8 image Box, or a Dict holding one under ``"pixels"``."""
    if isinstance(space, spaces.Dict):
        return PIXELS_KEY in space.spaces and is_pixel_space(space[PIXELS_KEY])
    return isinstance(space, spaces.Box) and space.dtype == np.uint8 and len(space.shape) == 3


class DrQEncoder(th.nn.Module):
    """``(B, C, H, W)`` images with values in [0, 255] (uint8 or float) -> ``(B, repr_dim)``.

    Four 3x3 convolutions with 32 channels (the first with stride 2), ReLU after each, as in
    DrQ-v2; images are scaled to [-0.5, 0.5] first (here, not by SB3's preprocessing, so that a
    batch keeps its identity for :meth:`reuse_outputs`).
    """

    def __init__(self, image_space: spaces.Space[Any]) -> None:
        super().__init__()
        shape = image_space.shape
        assert shape is not None and len(shape) == 3
        self.convnet = th.nn.Sequential(
            th.nn.Conv2d(shape[0], 32, 3, stride=2), th.nn.ReLU(),
            th.nn.Conv2d(32, 32, 3, stride=1), th.nn.ReLU(),
            th.nn.Conv2d(32, 32, 3, stride=1), th.nn.ReLU(),
            th.nn.Conv2d(32, 32, 3, stride=1), th.nn.ReLU(),
            th.nn.Flatten())
        with th.no_grad():
            self.repr_dim = int(self.convnet(th.zeros(1, *shape)).shape[1])
        self._memo: dict[int, tuple[th.Tensor, th.Tensor]] | None = None

    def forward(self, images: th.Tensor) -> th.Tensor:
        if self._memo is None:
            return self.convnet(images / 255.0 - 0.5)
        hit = self._memo.get(id(images))
        if hit is not None and hit[0] is images:
            return hit[1].detach()
        encoded = self.convnet(images / 255.0 - 0.5)
        self._memo[id(images)] = (images, encoded)
        return encoded

    @contextlib.contextmanager
    def reuse_outputs(self) -> Iterator[None]:
        """Within the block, a batch encoded once is not encoded again: later calls get that output, detached.

        DrQ-v2's update encodes the batch once, trains the encoder with the critic's loss, and
        gives the actor those features detached; the next observations are encoded once for
        every target network. This gives SB3's separate networks the same, at a third of the
        convolutions.
        """
        self._memo = {}
        try:
            yield
        finally:
            self._memo = None


class PixelFeatures(BaseFeaturesExtractor):
    """``obs -> (B, features_dim)``: the (shared) encoder, then this network's own trunk.

    ``obs`` is a ``(B, C, H, W)`` image batch, or a Dict whose ``"pixels"`` are encoded and
    whose other entries (flattened) join the encoder's output before the trunk.
    ``detach``: the encoder gets no gradient through this extractor (the actor's, in DrQ-v2).
    """

    def __init__(self, observation_space: spaces.Space[Any], encoder: DrQEncoder, features_dim: int = 50,
                 detach: bool = False) -> None:
        super().__init__(observation_space, features_dim)
        self.encoder = encoder
        self.detach = detach
        extra = 0
        if isinstance(observation_space, spaces.Dict):
            extra = sum(spaces.flatdim(s) for key, s in observation_space.spaces.items() if key != PIXELS_KEY)
        self.trunk = th.nn.Sequential(th.nn.Linear(encoder.repr_dim + extra, features_dim),
                                      th.nn.LayerNorm(features_dim), th.nn.Tanh())

    def encode(self, observations: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        """The encoder's output (with the Dict's other entries appended), ``(B, repr_dim [+ extra])``."""
        images = observations[PIXELS_KEY] if isinstance(observations, dict) else observations
        encoded = self.encoder(images.float())
        if self.detach:
            encoded = encoded.detach()
        if isinstance(observations, dict):
            others = [observations[key].float().flatten(1) for key in sorted(observations) if key != PIXELS_KEY]
            encoded = th.cat([encoded, *others], dim=1)
        return encoded

    def forward(self, observations: Any) -> th.Tensor:
        return self.trunk(self.encode(observations))


class DrQPolicy(KOIPolicy):
    """:class:`koi_sb3.learner.networks.KOIPolicy` on pixels: one :class:`DrQEncoder` for actor and critic,
    trained by the critic's loss only (the actor's optimizer leaves it out, and the actor reads it
    detached); the targets read the same online encoder, as in DrQ-v2. ``features_dim`` is the
    trunks' width (50).

    :meth:`encoder_trained_by_actor` lets BC pretraining train the encoder through the actor,
    as the public code's BC does.
    """

    def __init__(self, observation_space: spaces.Space[Any], action_space: spaces.Box, *args: Any,
                 features_dim: int = 50, **kwargs: Any) -> None:
        if not is_pixel_space(observation_space):
            raise ValueError(f"DrQPolicy needs channel-first uint8 images (or a Dict with 'pixels'), got "
                             f"{observation_space}")
        image_space = observation_space[PIXELS_KEY] if isinstance(observation_space, spaces.Dict) else observation_space
        self.features_dim = features_dim
        self._image_space = image_space  # the encoder is made in _build: a Module cannot be set before Module.__init__
        kwargs["share_features_extractor"] = False
        kwargs["normalize_images"] = False  # the encoder scales them itself
        super().__init__(observation_space, action_space, *args, **kwargs)

    def _features(self, detach: bool) -> PixelFeatures:
        if "encoder" not in self._modules:
            self.encoder = DrQEncoder(self._image_space)
        return PixelFeatures(self.observation_space, self.encoder, self.features_dim, detach=detach)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> Actor:
        return super().make_actor(self._features(detach=True))

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> ContinuousCritic:
        return super().make_critic(self._features(detach=False))

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        shared = {id(p) for p in self.encoder.parameters()}
        self.actor.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            [p for p in self.actor.parameters() if id(p) not in shared], lr=lr_schedule(1), **self.optimizer_kwargs)

    def encoder_trained_by_actor(self, enabled: bool) -> None:
        """Let the actor's loss reach the encoder (BC pretraining) or not (fine-tuning)."""
        extractor = self.actor.features_extractor
        assert isinstance(extractor, PixelFeatures)
        extractor.detach = not enabled

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "features_dim": self.features_dim}


def make_reward_features(policy: DrQPolicy) -> th.nn.Module:
    """A frozen copy of the encoder and the actor's trunk: the features the OT reward compares."""
    extractor = copy.deepcopy(policy.actor.features_extractor)
    extractor.requires_grad_(False)
    extractor.eval()
    return extractor

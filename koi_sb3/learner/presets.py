"""Learner presets: every hyperparameter of :class:`koi_sb3.KOIDDPG`, by name, resolved in one place.

``KOIDDPG(..., learner="koi")`` and ``koi-sb3 train --learner koi`` both take their settings from
:func:`learner_settings`, so the learner a user builds from Python is the one the CLI builds for
the same env. A preset depends on the kind of observation only (state vectors or pixels), never
on the suite:

* ``koi`` (the default): the learner measured in docs/concepts.md: the public
  code's DDPG with BC pretraining and the Q-filter, plus IBRL's BC proposals with a margin
  calibrated on the critic's own errors (``proposals="calibrated"``) and RLPD's critic pieces
  (a LayerNorm critic, half of each batch from the demos). Pixels keep the proposals, measure the
  margin on every episode (``"calibrated-mixed"``) and leave RLPD's pieces off (a learned reward
  gives the demos no rewards to mix in).
* ``paper``: the public KOI/ROT code's learner: the same without proposals or RLPD's pieces.

Example:
    >>> settings = learner_settings("koi")
    >>> settings["proposals"], settings["critic_layer_norm"], settings["learning_starts"]
    ('calibrated', True, 6000)
    >>> learner_settings("koi", pixels=True)["proposals"], learner_settings("paper")["proposals"]
    ('calibrated-mixed', 'off')
    >>> learner_settings("koi", bc_alpha=0.1)["bc_alpha"]
    0.1
    >>> learner_settings("koi", bc_alfa=0.1)
    Traceback (most recent call last):
    ...
    ValueError: unknown learner setting `bc_alfa` (did you mean bc_alpha?); the settings are: augmentation_pad, ...
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from typing import Any

from koi_sb3.choices import (
    BC_LOSS_FORMS,
    BC_WEIGHT_MODES,
    NETWORKS,
    PRECISIONS,
    PROPOSAL_MODES,
    check_choice,
)

__all__ = ["LEARNERS", "LEARNER_SETTINGS", "learner_settings"]

# Each setting with what it does (the CLI's --set help and the docs' table).
LEARNER_SETTINGS: dict[str, str] = {
    "bc_weight_mode": "lam of the BC regulariser: qfilter (the paper, public code) | linear (linear(1, 0.1, 20000)) "
                      "| constant | off",
    "bc_alpha": "weight alpha of the BC regulariser",
    "bc_loss_form": "BC term: gaussian-nll (the public code) | norm (the paper's ||a_d - pi(s_d)||)",
    "bc_batch_size": "batch size of BC pretraining",
    "bc_learning_rate": "learning rate of BC pretraining",
    "exploration_std": "std of the Gaussian exploration noise on [-1, 1] actions",
    "target_policy_noise": "std of the noise on the critic target's next action (0 turns it off)",
    "target_noise_clip": "clip of that noise",
    "proposals": "off (the actor acts) | ibrl (the critic picks the actor's or BC's action) | calibrated (the "
                 "actor's must beat BC's by the critic's measured overrating of its choices, measured on pure "
                 "probe episodes) | calibrated-mixed (the same, measured on every episode)",
    "critic_layer_norm": "LayerNorm after every hidden layer of the Q heads (RLPD)",
    "demo_batch_fraction": "share of each batch drawn from the demos' own transitions (RLPD), in [0, 1)",
    "net": "network shape: sb3 (plain MLP) | public-code (Linear-LayerNorm-Tanh trunk to 50 features first)",
    "net_arch": "hidden layers of actor and critics (the paper: 1024, 1024)",
    "n_critics": "Q heads; the target takes their min",
    "learning_rate": "Adam learning rate of actor and critics",
    "buffer_size": "replay buffer size",
    "batch_size": "mini-batch size",
    "learning_starts": "env steps before the first update (the policy acts from the start)",
    "train_freq": "one update every this many env steps",
    "gradient_steps": "updates per train_freq env steps",
    "n_steps": "n-step returns",
    "gamma": "discount",
    "tau": "soft-update rate of the targets",
    "augmentation_pad": "DrQ's random shift of pixel batches, in pixels (0 turns it off)",
    "precision": "fp32 | bf16 (autocast of the forward passes in updates) | auto (bf16 where the device has it)",
    "diagnostics_every": "env steps between the diag/* records (0 turns them off)",
    "torch_threads": "torch CPU threads: 0 (auto: one for state observations, torch's default for pixels) or a count",
    "device": "torch device: auto (CUDA when there is one) | cpu | cuda | cuda:N",
}

_KOI: dict[str, Any] = {
    "bc_weight_mode": "qfilter", "bc_alpha": 0.03, "bc_loss_form": "gaussian-nll", "bc_batch_size": 256,
    "bc_learning_rate": 1e-4, "exploration_std": 0.1, "target_policy_noise": 0.1, "target_noise_clip": 0.3,
    "proposals": "calibrated", "critic_layer_norm": True, "demo_batch_fraction": 0.5, "net": "sb3",
    "net_arch": (256, 256), "n_critics": 2, "learning_rate": 1e-4, "buffer_size": 150_000, "batch_size": 256,
    "learning_starts": 6000, "train_freq": 2, "gradient_steps": 1, "n_steps": 3, "gamma": 0.99, "tau": 0.01,
    "augmentation_pad": 4, "precision": "fp32", "diagnostics_every": 5000, "torch_threads": 0, "device": "auto",
}
LEARNERS: dict[str, dict[str, Any]] = {
    "koi": _KOI,
    "paper": {**_KOI, "proposals": "off", "critic_layer_norm": False, "demo_batch_fraction": 0.0},
}
# What a preset changes for pixel observations: the margin is measured on every episode, and RLPD's pieces
# are off (the learner computes the OT rewards on its own features, so the demos have no rewards to mix in).
_PIXELS = {"critic_layer_norm": False, "demo_batch_fraction": 0.0}

_CHOICES: dict[str, tuple[str, ...]] = {"bc_weight_mode": BC_WEIGHT_MODES, "bc_loss_form": BC_LOSS_FORMS,
                                        "proposals": PROPOSAL_MODES, "net": NETWORKS, "precision": PRECISIONS}
_AT_LEAST_ONE = ("bc_batch_size", "n_critics", "buffer_size", "batch_size", "train_freq", "gradient_steps", "n_steps")
_AT_LEAST_ZERO = ("bc_alpha", "exploration_std", "target_policy_noise", "target_noise_clip", "learning_starts",
                  "augmentation_pad", "diagnostics_every", "torch_threads")


def learner_settings(learner: str = "koi", *, pixels: bool = False, **overrides: Any) -> dict[str, Any]:
    """The preset ``learner`` for state (or ``pixels``) observations with ``overrides`` on top, checked.

    Overrides that are None keep the preset's value. Every rule on a setting is checked here, once,
    for :class:`koi_sb3.KOIDDPG` and :class:`koi_sb3.runs.config.TrainConfig` alike; a ValueError names the
    setting and what it accepts.
    """
    check_choice("learner", learner, tuple(LEARNERS))
    for name in overrides:
        if name not in LEARNER_SETTINGS:
            close = difflib.get_close_matches(name, list(LEARNER_SETTINGS), n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise ValueError(f"unknown learner setting `{name}`{hint}; the settings are: "
                             f"{', '.join(sorted(LEARNER_SETTINGS))}")
    settings = dict(LEARNERS[learner])
    if pixels:
        settings.update(_PIXELS)
        if settings["proposals"] == "calibrated":
            settings["proposals"] = "calibrated-mixed"
    for name, value in overrides.items():
        if value is None:
            continue
        if isinstance(_KOI[name], float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)  # 1 for a float setting, as JSON and TOML give it
        settings[name] = tuple(value) if isinstance(value, list) else value
    _check(settings)
    return settings


def _check(settings: Mapping[str, Any]) -> None:
    for name, choices in _CHOICES.items():
        check_choice(name, settings[name], choices)
    for name in _AT_LEAST_ONE:
        _number(settings, name, int, minimum=1)
    for name in _AT_LEAST_ZERO:
        _number(settings, name, float if isinstance(LEARNERS["koi"][name], float) else int, minimum=0)
    for name in ("bc_learning_rate", "learning_rate", "gamma", "tau"):
        _number(settings, name, float, minimum=0)
    if not isinstance(settings["critic_layer_norm"], bool):
        raise ValueError(f"`critic_layer_norm` takes true or false, got {settings['critic_layer_norm']!r}")
    fraction = _number(settings, "demo_batch_fraction", float, minimum=0)
    if fraction >= 1:
        raise ValueError(f"`demo_batch_fraction` must be in [0, 1), got {fraction}")
    arch = settings["net_arch"]
    if not (isinstance(arch, tuple | list) and all(isinstance(u, int) and u >= 1 for u in arch)):
        raise ValueError(f"`net_arch` takes a list of layer widths such as [256, 256], got {arch!r}")
    if not isinstance(settings["device"], str):  # (KOIDDPG passes a torch.device as its name)
        raise ValueError(f"`device` takes a string such as auto, cpu or cuda:0, got {settings['device']!r}")


def _number(settings: Mapping[str, Any], name: str, kind: type, minimum: float) -> float:
    value = settings[name]
    kinds = (int, float) if kind is float else (int,)
    if isinstance(value, bool) or not isinstance(value, kinds):
        raise ValueError(f"`{name}` takes {'a number' if kind is float else 'an integer'}, got {value!r}")
    if value < minimum:
        raise ValueError(f"`{name}` must be >= {minimum:g}, got {value}")
    return float(value)


assert set(_KOI) == set(LEARNER_SETTINGS), "every setting is documented, and every documented one has a value"

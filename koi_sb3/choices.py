"""The named choices of the library, each defined once: a ``Literal`` type and its values.

Config, algorithm, key states and CLI import these, so a choice is spelled in one place,
type-checked by mypy where it is passed, and checked at run time by :func:`check_choice`.

Example:
    >>> BC_WEIGHT_MODES
    ('qfilter', 'constant', 'linear', 'off')
    >>> check_choice("bc_weight_mode", "bogus", BC_WEIGHT_MODES)
    Traceback (most recent call last):
    ...
    ValueError: unknown bc_weight_mode 'bogus'; choose one of qfilter, constant, linear, off
"""

from __future__ import annotations

from typing import Any, Literal, get_args

__all__ = [
    "BC_LOSS_FORMS", "BC_WEIGHT_MODES", "DEMO_LENGTHS", "FEATURES", "MARGINAL_PRESETS", "MOTION_SOURCES", "NETWORKS",
    "OBSERVATION_MODES", "PIXEL_REWARD_FEATURES", "POLICY_INPUTS", "PRECISIONS", "PROPOSAL_MODES", "SEMANTIC_SOURCES",
    "BCLossForm", "BCWeightMode", "DemoLength", "Features", "MarginalPreset", "MotionSource", "NetShape",
    "ObservationMode", "PixelRewardFeatures", "PolicyInputs", "Precision", "ProposalMode", "SemanticSourceName",
    "check_choice",
]

BCWeightMode = Literal["qfilter", "constant", "linear", "off"]
BCLossForm = Literal["gaussian-nll", "norm"]
Precision = Literal["fp32", "bf16", "auto"]
MotionSource = Literal["flow", "uniform", "state", "none"]
MarginalPreset = Literal["public-code", "paper"]
SemanticSourceName = Literal["auto", "info", "manual", "uniform", "uvd", "vlm"]
Features = Literal["relative", "standardized", "raw"]
ObservationMode = Literal["state", "pixels", "pixels+state"]
PolicyInputs = Literal["auto", "observation", "relative"]
DemoLength = Literal["auto", "full", "cut"]
PixelRewardFeatures = Literal["target-encoder", "random-encoder", "raw"]
NetShape = Literal["sb3", "public-code"]
ProposalMode = Literal["off", "ibrl", "calibrated", "calibrated-mixed"]

BC_WEIGHT_MODES: tuple[BCWeightMode, ...] = get_args(BCWeightMode)
BC_LOSS_FORMS: tuple[BCLossForm, ...] = get_args(BCLossForm)
PRECISIONS: tuple[Precision, ...] = get_args(Precision)
MOTION_SOURCES: tuple[MotionSource, ...] = get_args(MotionSource)
MARGINAL_PRESETS: tuple[MarginalPreset, ...] = get_args(MarginalPreset)
SEMANTIC_SOURCES: tuple[SemanticSourceName, ...] = get_args(SemanticSourceName)
FEATURES: tuple[Features, ...] = get_args(Features)
OBSERVATION_MODES: tuple[ObservationMode, ...] = get_args(ObservationMode)
POLICY_INPUTS: tuple[PolicyInputs, ...] = get_args(PolicyInputs)
DEMO_LENGTHS: tuple[DemoLength, ...] = get_args(DemoLength)
NETWORKS: tuple[NetShape, ...] = get_args(NetShape)
PROPOSAL_MODES: tuple[ProposalMode, ...] = get_args(ProposalMode)
PIXEL_REWARD_FEATURES: tuple[PixelRewardFeatures, ...] = get_args(PixelRewardFeatures)


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    """Raise a ValueError naming ``name``, ``value`` and the accepted ``choices`` unless ``value`` is one."""
    if value not in choices:
        raise ValueError(f"unknown {name} {value!r}; choose one of {', '.join(choices)}")

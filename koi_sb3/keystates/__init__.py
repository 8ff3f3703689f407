"""Key states and the KOI expert marginal (numpy and OpenCV only)."""

from koi_sb3.keystates.marginal import PRESETS, MarginalParameters, koi_weights
from koi_sb3.keystates.motion import (
    FarnebackParameters,
    flow_magnitudes,
    motion_key_states,
    state_change_magnitudes,
    uniform_motion_key_states,
)
from koi_sb3.keystates.record import (
    MOTION_SOURCES,
    KeyStates,
    compute_key_states,
    key_states_path,
    load_key_states,
    save_key_states,
)
from koi_sb3.keystates.semantic import (
    InfoFlagSemantic,
    ManualSemantic,
    SemanticSource,
    UniformSemantic,
    UVDSemantic,
    validate_key_states,
)

__all__ = [
    "MOTION_SOURCES",
    "PRESETS",
    "FarnebackParameters",
    "InfoFlagSemantic",
    "KeyStates",
    "ManualSemantic",
    "MarginalParameters",
    "SemanticSource",
    "UVDSemantic",
    "UniformSemantic",
    "compute_key_states",
    "flow_magnitudes",
    "key_states_path",
    "koi_weights",
    "load_key_states",
    "motion_key_states",
    "save_key_states",
    "state_change_magnitudes",
    "uniform_motion_key_states",
    "validate_key_states",
]

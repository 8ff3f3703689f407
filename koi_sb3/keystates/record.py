"""Key states of a demonstration, computed once and saved as JSON beside the demo.

Example:
    >>> import numpy as np
    >>> from koi_sb3.demos import Demonstration
    >>> from koi_sb3.keystates.semantic import ManualSemantic
    >>> demo = Demonstration(np.cumsum(np.ones((41, 2)), axis=0), np.zeros((40, 1)))
    >>> keys = compute_key_states(demo, ManualSemantic((20, 40)), motion="state")
    >>> keys.semantic, len(keys.weights)
    ((20, 40), 41)
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from koi_sb3._files import atomic_write_text
from koi_sb3.choices import MOTION_SOURCES, MarginalPreset, MotionSource, check_choice
from koi_sb3.demos import Demonstration
from koi_sb3.keystates.marginal import PRESETS, MarginalParameters, koi_weights
from koi_sb3.keystates.motion import (
    FarnebackParameters,
    flow_magnitudes,
    motion_key_states,
    state_change_magnitudes,
    uniform_motion_key_states,
)
from koi_sb3.keystates.semantic import SemanticSource, validate_key_states

__all__ = ["MOTION_SOURCES", "KeyStates", "compute_key_states", "key_states_path", "load_key_states",
           "save_key_states"]

FORMAT = "koi-sb3-keystates/1"


@dataclass(frozen=True)
class KeyStates:
    """Semantic and motion key states of one demonstration, and the marginal they give.

    Attributes:
        semantic: 0-based indices into ``demo.observations``, strictly increasing.
        motion: 0-based motion key states.
        weights: ``(N + 1,)`` the KOI marginal over the demo's states.
        semantic_source: how ``semantic`` was chosen (``{"source": ..., **parameters}``).
        motion_source: how ``motion`` was chosen.
        marginal: the :class:`MarginalParameters` used, as a dict.
        motion_magnitudes: ``(N + 1,)`` the motion curve, when one was computed.
    """

    semantic: tuple[int, ...]
    motion: tuple[int, ...]
    weights: np.ndarray
    semantic_source: dict[str, Any] = field(default_factory=dict)
    motion_source: dict[str, Any] = field(default_factory=dict)
    marginal: dict[str, Any] = field(default_factory=dict)
    motion_magnitudes: np.ndarray | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "semantic": list(self.semantic),
            "motion": list(self.motion),
            "weights": [float(w) for w in self.weights],
            "semantic_source": self.semantic_source,
            "motion_source": self.motion_source,
            "marginal": self.marginal,
            "motion_magnitudes": None if self.motion_magnitudes is None
            else [float(m) for m in self.motion_magnitudes],
        }

    @classmethod
    def from_json(cls, data: dict[str, Any], num_states: int | None = None) -> KeyStates:
        weights = np.asarray(data["weights"], dtype=np.float64)
        n = num_states if num_states is not None else len(weights)
        if len(weights) != n:
            raise ValueError(f"key-state weights have {len(weights)} entries but the demo has {n} states")
        magnitudes = data.get("motion_magnitudes")
        return cls(
            semantic=validate_key_states(data["semantic"], n, "semantic key states"),
            motion=validate_key_states(data["motion"], n, "motion key states"),
            weights=weights,
            semantic_source=dict(data.get("semantic_source", {})),
            motion_source=dict(data.get("motion_source", {})),
            marginal=dict(data.get("marginal", {})),
            motion_magnitudes=None if magnitudes is None else np.asarray(magnitudes, dtype=np.float64),
        )


def compute_key_states(
    demo: Demonstration,
    semantic: SemanticSource | None,
    motion: MotionSource = "flow",
    marginal: MarginalPreset | MarginalParameters = "public-code",
    *,
    motion_every: int = 5,
    farneback: FarnebackParameters | None = None,
) -> KeyStates:
    """Semantic key states from ``semantic``, motion key states inside their intervals, and the marginal.

    Args:
        demo: the demonstration.
        semantic: a :class:`SemanticSource`, or None for the uniform ROT marginal (no key states).
        motion: ``"flow"`` (Farneback on ``demo.frames``), ``"state"`` (largest state change,
            for envs without frames), ``"uniform"`` (every ``motion_every`` steps) or ``"none"``.
        marginal: a preset name (``"public-code"``, ``"paper"``) or :class:`MarginalParameters`.
        motion_every: spacing of the ``"uniform"`` motion ablation.
        farneback: optical-flow settings for ``"flow"``.
    """
    check_choice("motion source", motion, MOTION_SOURCES)
    parameters = PRESETS[marginal] if isinstance(marginal, str) and marginal in PRESETS else marginal
    if isinstance(parameters, str):
        raise ValueError(f"unknown marginal preset {parameters!r}; choose one of {sorted(PRESETS)}")
    if semantic is None:
        return KeyStates((), (), np.full(demo.num_states, 1.0 / demo.num_states),
                         {"source": "none"}, {"source": "none"}, parameters.as_dict())
    semantic_keys = semantic(demo)
    magnitudes: np.ndarray | None = None
    motion_record: dict[str, Any] = {"source": motion}
    if motion == "flow":
        if demo.frames is None:
            raise ValueError("motion source 'flow' needs rendered frames in the demo; use 'state' for a demo "
                             "without frames")
        farneback = farneback or FarnebackParameters()
        magnitudes = flow_magnitudes(demo.frames, farneback)
        motion_record["farneback"] = farneback.as_dict()
        motion_keys = motion_key_states(magnitudes, semantic_keys)
    elif motion == "state":
        magnitudes = state_change_magnitudes(demo.observations)
        motion_keys = motion_key_states(magnitudes, semantic_keys)
    elif motion == "uniform":
        motion_record["every"] = motion_every
        motion_keys = uniform_motion_key_states(demo.num_states, semantic_keys, motion_every)
    else:
        motion_keys = ()
    weights = koi_weights(demo.num_states, semantic_keys, motion_keys, parameters)
    return KeyStates(semantic_keys, motion_keys, weights, semantic.describe(), motion_record,
                     parameters.as_dict(), magnitudes)


def key_states_path(demo_path: str | os.PathLike[str]) -> Path:
    """Where the key states of ``demos.npz`` live: ``demos.keystates.json`` beside it."""
    demo_path = Path(demo_path)
    return demo_path.with_name(demo_path.stem + ".keystates.json")


def save_key_states(path: str | os.PathLike[str], key_states: Sequence[KeyStates]) -> None:
    """Write the key states of every demo in a file (one entry per demo) as JSON, atomically."""
    payload = {"format": FORMAT, "index_base": 0, "demos": [k.to_json() for k in key_states]}
    atomic_write_text(path, json.dumps(payload, indent=1) + "\n")


def load_key_states(path: str | os.PathLike[str], demos: Sequence[Demonstration] | None = None) -> list[KeyStates]:
    """Read key states written by :func:`save_key_states`; validated against ``demos`` when given."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"key-state file {path} does not exist (compute it with `koi-sb3 keystates`)")
    try:
        payload = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as error:
        raise ValueError(f"{path} is not valid UTF-8 JSON: {error}") from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not a koi-sb3 key-state file: expected format {FORMAT!r}")
    if payload.get("index_base") != 0:
        raise ValueError(f"{path}: index_base must be 0 (key-state indices are 0-based), got "
                         f"{payload.get('index_base')!r}")
    entries = payload.get("demos")
    if not isinstance(entries, list):
        raise ValueError(f"{path}: `demos` must be a list of key-state entries")
    if demos is not None and len(entries) != len(demos):
        raise ValueError(f"{path} holds key states for {len(entries)} demos but {len(demos)} were given")
    loaded = []
    for i, entry in enumerate(entries):
        try:
            if not isinstance(entry, dict):
                raise ValueError("an entry must be a JSON object")
            _check_weights(entry.get("weights"))
            loaded.append(KeyStates.from_json(entry, None if demos is None else demos[i].num_states))
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{path}: demo {i}: {error}") from error
    return loaded


def _check_weights(weights: Any) -> None:
    """A marginal: a non-empty list of finite, non-negative numbers summing to 1."""
    if not isinstance(weights, list) or not weights:
        raise ValueError("`weights` must be a non-empty list of numbers")
    if not all(isinstance(w, int | float) and not isinstance(w, bool) for w in weights):
        raise ValueError("`weights` must hold only numbers (null, strings and booleans are not weights)")
    array = np.asarray(weights, dtype=np.float64)
    if not np.isfinite(array).all() or (array < 0).any():
        raise ValueError("`weights` must be finite and >= 0")
    if abs(float(array.sum()) - 1.0) > 1e-6:
        raise ValueError(f"`weights` must sum to 1 (a marginal), got {float(array.sum()):.6g}")

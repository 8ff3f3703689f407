"""Expert demonstrations: one small data type and a pickle-free file format.

A :class:`Demonstration` follows the ``imitation`` library's ``Trajectory``
convention: ``observations`` has one more row than ``actions`` (it starts with
the reset observation), so ``observations[t + 1]`` is the state reached by
``actions[t]``. Key-state indices are indices into ``observations`` (and
``frames``, which render the same states).

File format (``.npz``, loaded with ``allow_pickle=False``)::

    format            "koi-sb3-demos/1"
    num_demos         D
    demo{k}/observations   (N_k + 1, d) float
    demo{k}/actions        (N_k, a) float
    demo{k}/frames         (N_k + 1, H, W, 3) uint8      optional
    demo{k}/info/{name}    (N_k,) numeric                 optional, one per info key

Example:
    >>> import numpy as np, tempfile, pathlib
    >>> demo = Demonstration(np.zeros((4, 2)), np.ones((3, 1)), infos={"success": np.array([0, 0, 1])})
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "demo.npz"
    >>> save_demos(path, [demo])
    >>> load_demos(path)[0].num_steps
    3
"""

from __future__ import annotations

import os
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from koi_sb3._files import atomic_write

__all__ = ["FORMAT", "Demonstration", "load_demos", "save_demos"]

FORMAT = "koi-sb3-demos/1"


@dataclass(frozen=True)
class Demonstration:
    """One expert episode.

    Attributes:
        observations: ``(N + 1, d)`` states, starting with the reset observation.
        actions: ``(N, a)`` actions; ``actions[t]`` leads from ``observations[t]`` to ``observations[t + 1]``.
        frames: ``(N + 1, H, W, 3)`` uint8 renders of ``observations``, or None.
        infos: per-step info values, each ``(N,)``: ``infos[k][t]`` came with ``observations[t + 1]``.
    """

    observations: np.ndarray
    actions: np.ndarray
    frames: np.ndarray | None = None
    infos: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        obs, actions = np.asarray(self.observations), np.asarray(self.actions)
        if obs.ndim != 2 or actions.ndim != 2:
            raise ValueError(
                f"`observations` must be (N + 1, d) and `actions` (N, a); got {obs.shape} and {actions.shape}"
            )
        if obs.shape[0] != actions.shape[0] + 1:
            raise ValueError(
                f"`observations` must have one more row than `actions` (it starts with the reset "
                f"observation); got {obs.shape[0]} observations and {actions.shape[0]} actions"
            )
        if actions.shape[0] < 1:
            raise ValueError("a demonstration needs at least one action")
        for name, array in (("observations", obs), ("actions", actions)):
            if array.dtype.kind not in "biuf":
                raise ValueError(f"`{name}` must be numeric, got dtype {array.dtype}")
            bad = ~np.isfinite(array)
            if bad.any():
                row, column = (int(i) for i in np.argwhere(bad)[0])
                raise ValueError(f"`{name}` must be finite: row {row}, column {column} is {array[row, column]} "
                                 f"({int(bad.sum())} non-finite values in all)")
        if self.frames is not None:
            frames = np.asarray(self.frames)
            if frames.ndim != 4 or frames.shape[0] != obs.shape[0] or frames.shape[-1] != 3:
                raise ValueError(f"`frames` must be (N + 1, H, W, 3) = ({obs.shape[0]}, H, W, 3), got {frames.shape}")
            if frames.dtype != np.uint8:
                raise ValueError(f"`frames` must be uint8 RGB, got {frames.dtype}")
        for name, values in self.infos.items():
            if np.asarray(values).shape != (actions.shape[0],):
                raise ValueError(f"info `{name}` must have shape ({actions.shape[0]},), got {np.shape(values)}")

    @property
    def num_steps(self) -> int:
        """N, the number of actions."""
        return int(self.actions.shape[0])

    @property
    def num_states(self) -> int:
        """N + 1, the number of observations (and frames)."""
        return int(self.observations.shape[0])


def save_demos(path: str | os.PathLike[str], demos: Sequence[Demonstration]) -> None:
    """Write demonstrations to a ``.npz`` file atomically (see the module docstring)."""
    if len(demos) == 0:
        raise ValueError("`demos` is empty: nothing to save")
    arrays: dict[str, np.ndarray] = {"format": np.array(FORMAT), "num_demos": np.array(len(demos))}
    for k, demo in enumerate(demos):
        arrays[f"demo{k}/observations"] = np.asarray(demo.observations)
        arrays[f"demo{k}/actions"] = np.asarray(demo.actions)
        if demo.frames is not None:
            arrays[f"demo{k}/frames"] = np.asarray(demo.frames)
        for name, values in demo.infos.items():
            arrays[f"demo{k}/info/{name}"] = np.asarray(values)
    for name, array in arrays.items():
        if array.dtype.kind not in "biufcUS":
            raise ValueError(f"`{name}` has dtype {array.dtype}: only numeric, boolean or string arrays can be "
                             "saved (the file must load without pickle)")
    atomic_write(path, lambda file: np.savez_compressed(file, **arrays))  # type: ignore[arg-type]


def load_demos(path: str | os.PathLike[str]) -> list[Demonstration]:
    """Read demonstrations written by :func:`save_demos` (no pickle involved)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"demo file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):  # a .npy array, not an .npz archive
                raise ValueError("it holds a single array, not an .npz archive")
            arrays = {name: data[name] for name in data.files}
    except (ValueError, OSError, EOFError, TypeError, KeyError, zipfile.BadZipFile, zlib.error) as error:
        raise ValueError(f"{path} is not a koi-sb3 demo file (.npz): {type(error).__name__}: {error}") from error
    if str(arrays.get("format", "")) != FORMAT:
        raise ValueError(f"{path} is not a koi-sb3 demo file: expected format {FORMAT!r}")
    count = arrays.get("num_demos")
    if count is None or count.shape != () or count.dtype.kind not in "iu" or int(count) < 1:
        raise ValueError(f"{path}: `num_demos` must be an integer >= 1, got {None if count is None else count!r}")
    demos = []
    for k in range(int(count)):
        prefix = f"demo{k}/"
        infos = {name[len(prefix + "info/"):]: values for name, values in arrays.items()
                 if name.startswith(prefix + "info/")}
        try:
            demos.append(Demonstration(
                observations=arrays[prefix + "observations"],
                actions=arrays[prefix + "actions"],
                frames=arrays.get(prefix + "frames"),
                infos=infos,
            ))
        except (ValueError, KeyError) as error:
            raise ValueError(f"{path}: demo {k} is not valid: {error}") from error
    return demos

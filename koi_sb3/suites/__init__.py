"""Env suites behind one interface (:class:`Suite`), found by name.

Built in: ``metaworld``, ``gymnasium`` and ``libero`` (LIBERO-Goal; installed by ``.ci/setup_libero.sh``).
A package adds its own suite through the
``koi_sb3.suites`` entry point group, naming a :class:`Suite` subclass::

    # the package's pyproject.toml
    [project.entry-points."koi_sb3.suites"]
    mysuite = "my_package.koi_suite:MySuite"

after which ``koi-sb3 train --suite mysuite --task ...`` (and ``get_suite("mysuite")``) use it.

Example:
    >>> get_suite("gymnasium").name
    'gymnasium'
    >>> get_suite("dmc")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: unknown suite 'dmc'; choose one of metaworld, gymnasium, libero (or register one under ...)
"""

from __future__ import annotations

import importlib
from importlib import metadata

from koi_sb3.suites.base import Suite

__all__ = ["ENTRY_POINT_GROUP", "Suite", "available_suites", "get_suite"]

ENTRY_POINT_GROUP = "koi_sb3.suites"
_BUILT_IN = {"metaworld": "koi_sb3.suites.metaworld:MetaWorldSuite",
             "gymnasium": "koi_sb3.suites.gymnasium:GymnasiumSuite",
             "libero": "koi_sb3.suites.libero:LiberoSuite"}


def available_suites() -> list[str]:
    """The built-in suites, then those registered under the entry point group."""
    registered = [entry.name for entry in metadata.entry_points(group=ENTRY_POINT_GROUP)]
    return [*_BUILT_IN, *(name for name in registered if name not in _BUILT_IN)]


def get_suite(name: str) -> Suite:
    """The suite called ``name`` (a fresh instance), or a ValueError listing the available ones."""
    if name in _BUILT_IN:
        module, _, attribute = _BUILT_IN[name].partition(":")
        return getattr(importlib.import_module(module), attribute)()
    entries = [entry for entry in metadata.entry_points(group=ENTRY_POINT_GROUP) if entry.name == name]
    if not entries:
        raise ValueError(f"unknown suite {name!r}; choose one of {', '.join(available_suites())} (or register one "
                         f"under the {ENTRY_POINT_GROUP} entry point group)")
    try:
        loaded = entries[0].load()
    except (ImportError, AttributeError) as error:
        raise ValueError(f"suite {name!r} is registered as {entries[0].value!r}, which does not load: "
                         f"{error}") from None
    suite = loaded() if isinstance(loaded, type) else loaded
    if not isinstance(suite, Suite):
        raise ValueError(f"suite {name!r} ({entries[0].value}) is not a koi_sb3.suites.Suite")
    return suite

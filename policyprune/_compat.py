"""Deprecated module paths of 0.1 (a flat package), kept importable for one release.

``import policyprune.gates`` still works and returns :mod:`policyprune.prune.gates` itself (the
same module object, so ``isinstance`` checks and monkeypatches agree), with a
``DeprecationWarning`` naming the new path.

Example:
    >>> import warnings, importlib
    >>> with warnings.catch_warnings(record=True) as w:
    ...     warnings.simplefilter("always")
    ...     mod = importlib.import_module("policyprune.scheme")
    >>> mod.__name__, "policyprune.prune.scheme" in str(w[-1].message)
    ('policyprune.prune.scheme', True)
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings
from types import ModuleType

#: old module path -> new module path
MOVED = {
    "policyprune.gates": "policyprune.prune.gates",
    "policyprune.scheme": "policyprune.prune.scheme",
    "policyprune.scoring": "policyprune.prune.scoring",
    "policyprune.width": "policyprune.prune.width",
    "policyprune.finetune": "policyprune.prune.finetune",
    "policyprune.schedules": "policyprune.sampling.schedules",
    "policyprune.solvers": "policyprune.sampling.solvers",
}


def warn_moved(old: str) -> ModuleType:
    """Import the new module for ``old`` with a deprecation warning; returns it."""
    new = MOVED[old]
    warnings.warn(
        f"{old} moved to {new}; the old path will be removed in policyprune 0.3",
        DeprecationWarning,
        stacklevel=3,
    )
    return importlib.import_module(new)


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, old: str) -> None:
        self.old = old

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        return warn_moved(self.old)

    def exec_module(self, module: ModuleType) -> None:  # already executed under its new name
        sys.modules[self.old] = module


class _AliasFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):  # noqa: ANN001 (importlib protocol)
        if fullname not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(fullname))


def install() -> None:
    """Put the alias finder on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _AliasFinder) for f in sys.meta_path):
        sys.meta_path.append(_AliasFinder())


__all__ = ["MOVED", "install", "warn_moved"]

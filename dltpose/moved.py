"""Old import paths of modules that moved, kept working for one release.

A package lists its moved modules once, ``{old dotted name: new dotted name}``, and calls
:func:`register` from its ``__init__``. Importing an old name then returns the *same* module
object as the new name (classes keep their identity, pickles keep loading) and warns with a
:class:`DeprecationWarning`; ``python -m OLD`` runs the new module's code as ``__main__``, so every
documented command keeps working. No files stand at the old paths, so each package's folder shows
only where the code lives now.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings
from types import ModuleType
from typing import Mapping

_MOVED: dict[str, str] = {}


class _AliasLoader(importlib.abc.Loader):
    """Loads an old name as the module imported under its new name."""

    def __init__(self, old: str, new: str):
        self.old, self.new = old, new

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        warnings.warn(f"{self.old} moved to {self.new}; the old name goes in the next release",
                      DeprecationWarning, stacklevel=3)
        return importlib.import_module(self.new)

    def exec_module(self, module: ModuleType) -> None:
        # The module was executed when it was imported under its new name.
        pass

    # runpy (``python -m OLD``) asks the loader for code to run in a fresh ``__main__``.
    def get_code(self, fullname: str):
        spec = importlib.util.find_spec(self.new)
        return spec.loader.get_code(self.new)

    def is_package(self, fullname: str) -> bool:
        return False


class _MovedFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname: str, path=None, target=None):
        new = _MOVED.get(fullname)
        if new is None:
            return None
        origin = importlib.util.find_spec(new)
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(fullname, new),
                                              origin=origin.origin if origin else None)


_FINDER = _MovedFinder()


def register(moves: Mapping[str, str]) -> None:
    """Make each old dotted module name import as its new one (see the module docstring)."""
    _MOVED.update(moves)
    if _FINDER not in sys.meta_path:
        sys.meta_path.insert(0, _FINDER)


def moved_modules() -> dict[str, str]:
    """``{old: new}`` for every module registered so far."""
    return dict(_MOVED)

"""
Import paths that moved, kept working for one minor version with a ``DeprecationWarning`` naming the new path.

A moved module is one entry of :data:`MOVED_MODULES`: its old name imports the new module object itself, so private
names and the class paths pickled in saved zips (``sb3_modap.common.diversity.MutualInformationRegularizer``)
resolve too. A name moved out of a module that stays is one entry of :data:`MOVED_NAMES`, served by that module's
``__getattr__`` (:func:`moved_attribute`). ``sb3_modap/__init__.py`` installs the finder; the old paths go in 0.3.0.

This table imports its targets by name only (``importlib``): it is no layer of its own, and the import tests exempt it.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
import warnings
from collections.abc import Iterator, Sequence
from types import ModuleType
from typing import Any

__all__ = ["MOVED_MODULES", "MOVED_NAMES", "install", "moved_attribute", "quiet_moved_paths"]

#: Old module (or package: its submodules follow it) -> new module.
MOVED_MODULES: dict[str, str] = {
    "sb3_modap.common.collection": "sb3_modap.datasets",
    "sb3_modap.common.diversity": "sb3_modap.modap.diversity",
    "sb3_modap.common.diagnostics": "sb3_modap.modap.diagnostics",
    "sb3_modap.common.sac": "sb3_modap.modap.sac",
}

#: Old module -> {name moved out of it: the module that now holds it}.
MOVED_NAMES: dict[str, dict[str, str]] = {
    "sb3_modap.common.data": {
        "check_spaces": "sb3_modap.common.dataset_lookup",
        "default_dataset_id": "sb3_modap.common.dataset_lookup",
        "make_env_from_dataset": "sb3_modap.common.dataset_lookup",
        "resolve_dataset": "sb3_modap.common.dataset_lookup",
        "_REMOTE_HOSTS": "sb3_modap.common.dataset_lookup",
        "_collect_hint": "sb3_modap.common.dataset_lookup",
        "_did_you_mean": "sb3_modap.common.dataset_lookup",
        "_downloads_disabled": "sb3_modap.common.dataset_lookup",
        "_env_of_dataset_id": "sb3_modap.common.dataset_lookup",
        "_known_dataset_ids": "sb3_modap.common.dataset_lookup",
        "_local_dataset_ids": "sb3_modap.common.dataset_lookup",
        "_not_found_message": "sb3_modap.common.dataset_lookup",
        "_remote_reachable": "sb3_modap.common.dataset_lookup",
        "DatasetNotFoundError": "sb3_modap.common.dataset_errors",
        "MUJOCO_DATASET_NAMES": "sb3_modap.common.d4rl",
    },
    "sb3_modap.common.buffers": {
        "OfflineSegmentBuffer": "sb3_modap.common.recurrent.buffers",
        "_REFRESH_STEPS_PER_PASS": "sb3_modap.common.recurrent.buffers",
    },
}

_REMOVED_IN = "0.3.0"

# > 0 inside quiet_moved_paths(): aliases are made without a warning and undone at the end
_quiet_depth = 0
_quiet_aliases: list[str] = []


def _new_module_name(fullname: str) -> str | None:
    """The module an old name now is (``None``: it did not move)."""
    if fullname in MOVED_MODULES:
        return MOVED_MODULES[fullname]
    package = fullname.rpartition(".")[0]
    while package:
        if package in MOVED_MODULES:
            return f"{MOVED_MODULES[package]}{fullname[len(package) :]}"
        package = package.rpartition(".")[0]
    return None


# frames of the import system (importlib.import_module's too), skipped to find the importing line
_IMPORT_SYSTEM = ("<frozen importlib", os.path.dirname(importlib.__file__) + os.sep)


def _warn(old: str, new: str, own_frames: int) -> None:
    """Warn at the line that used the old path: past ``own_frames`` of ours, then past the import system."""
    frame = sys._getframe(own_frames + 1)
    while frame.f_back is not None and frame.f_code.co_filename.startswith(_IMPORT_SYSTEM):
        frame = frame.f_back
    module_globals = frame.f_globals
    warnings.warn_explicit(
        f"{old} has moved to {new}; the old path is deprecated and goes in sb3-modap {_REMOVED_IN}.",
        DeprecationWarning,
        frame.f_code.co_filename,
        frame.f_lineno,
        module=module_globals.get("__name__", "<string>"),
        registry=module_globals.setdefault("__warningregistry__", {}),
    )


class _AliasLoader(importlib.abc.Loader):
    """Loads an old module name as the new module object (no second copy of the module)."""

    def __init__(self, new_name: str):
        self.new_name = new_name

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        if _quiet_depth > 0:
            _quiet_aliases.append(spec.name)
        else:
            _warn(spec.name, self.new_name, own_frames=1)
        return importlib.import_module(self.new_name)

    def exec_module(self, module: ModuleType) -> None:
        """Nothing to run: the new module is already imported."""


class _MovedModuleFinder(importlib.abc.MetaPathFinder):
    """Finds the old names of :data:`MOVED_MODULES` (first on ``sys.meta_path``: a moved package's new folder must
    not be searched for its old submodule names, which would import a second copy)."""

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        new_name = _new_module_name(fullname)
        if new_name is None or importlib.util.find_spec(new_name) is None:  # no such new module either: not ours
            return None
        return importlib.util.spec_from_loader(fullname, _AliasLoader(new_name))


def install() -> None:
    """Put the finder of the moved modules first on ``sys.meta_path`` (once)."""
    if not any(isinstance(finder, _MovedModuleFinder) for finder in sys.meta_path):
        sys.meta_path.insert(0, _MovedModuleFinder())


def moved_attribute(module_name: str, name: str) -> Any:
    """
    A name that moved out of ``module_name``, with a warning; what that module's ``__getattr__`` returns.

    :param module_name: the old module (its ``__name__``)
    :param name: the attribute asked for
    :return: the object, from the module that now holds it
    """
    new_module = MOVED_NAMES.get(module_name, {}).get(name)
    if new_module is None:
        raise AttributeError(f"module {module_name!r} has no attribute {name!r}")
    if _quiet_depth == 0:
        # our frames: this function and the old module's __getattr__
        _warn(f"{module_name}.{name}", f"{new_module}.{name}", own_frames=2)
    return getattr(importlib.import_module(new_module), name)


@contextlib.contextmanager
def quiet_moved_paths() -> Iterator[None]:
    """
    Resolve old paths without warnings, and forget the aliases made meanwhile: loading a zip that pickled an old
    class path (``load`` runs in this) warns no one, and a later import of the old path still warns.
    """
    global _quiet_depth
    _quiet_depth += 1
    try:
        yield
    finally:
        _quiet_depth -= 1
        if _quiet_depth == 0:
            while _quiet_aliases:
                _forget_alias(_quiet_aliases.pop())


def _forget_alias(old: str) -> None:
    module = sys.modules.pop(old, None)
    parent_name, _, child = old.rpartition(".")
    parent = sys.modules.get(parent_name)
    if module is None or parent is None:
        return
    # the import system set the alias on its parent too, unless that parent is a moved package whose attribute is
    # the new submodule itself (sb3_modap.datasets.recipe for sb3_modap.common.collection.recipe)
    is_alias = module.__name__ != f"{parent.__name__}.{child}"
    if is_alias and vars(parent).get(child) is module:
        delattr(parent, child)

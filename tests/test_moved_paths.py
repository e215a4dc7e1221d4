"""The old import paths of moved modules and names: they import, warn naming the new path, and give the same objects."""

from __future__ import annotations

import importlib
import sys
import warnings
import zipfile
from pathlib import Path

import pytest

import sb3_modap
from sb3_modap.common import moved_paths
from sb3_modap.common.moved_paths import MOVED_MODULES, MOVED_NAMES


def forget(old: str) -> None:
    """Drop an old name (and its old submodules) from the import system, so that importing it runs the finder again."""
    for name in [name for name in sys.modules if name == old or name.startswith(old + ".")]:
        del sys.modules[name]
    parent, _, child = old.rpartition(".")
    module = sys.modules.get(parent)
    alias = None if module is None else vars(module).get(child)
    if alias is not None and alias.__name__ != f"{module.__name__}.{child}":
        delattr(module, child)


OLD_MODULES = [
    *MOVED_MODULES,
    "sb3_modap.common.collection.episodes",
    "sb3_modap.common.collection.importers",
    "sb3_modap.common.collection.recipe",
    "sb3_modap.common.collection.sb3_models",
    "sb3_modap.common.collection.writing",
]


@pytest.mark.parametrize("old", OLD_MODULES)
def test_old_module_path_warns_and_is_the_new_module(old):
    forget(old)
    with pytest.warns(DeprecationWarning, match=rf"{old} has moved to sb3_modap\.") as record:
        module = importlib.import_module(old)
    new = moved_paths._new_module_name(old)
    assert module is importlib.import_module(new)
    assert new in str(record[0].message)
    assert record[0].filename == __file__  # the warning points at the importing line, not at the import system


def test_old_paths_give_the_same_objects_private_ones_included():
    forget("sb3_modap.common.diversity")
    forget("sb3_modap.common.collection")
    with pytest.warns(DeprecationWarning):
        from sb3_modap.common.collection import d4rl_recipe
        from sb3_modap.common.collection.recipe import _choose_medium
        from sb3_modap.common.diversity import MutualInformationRegularizer
    from sb3_modap.datasets import d4rl_recipe as new_recipe
    from sb3_modap.datasets.recipe import _choose_medium as new_choose_medium

    assert d4rl_recipe is new_recipe and _choose_medium is new_choose_medium
    assert MutualInformationRegularizer is sb3_modap.MutualInformationRegularizer
    # one module object under both names: no second copy of a class whose instances would differ
    assert sys.modules["sb3_modap.common.collection.recipe"] is sys.modules["sb3_modap.datasets.recipe"]


@pytest.mark.parametrize("old_module, name", [(module, name) for module, names in MOVED_NAMES.items() for name in names])
def test_moved_name_warns_and_is_the_same_object(old_module, name):
    module = importlib.import_module(old_module)
    new_module = MOVED_NAMES[old_module][name]
    with pytest.warns(DeprecationWarning, match=rf"{old_module}\.{name} has moved to {new_module}\.{name}") as record:
        value = getattr(module, name)
    assert value is getattr(importlib.import_module(new_module), name)
    assert record[0].filename == __file__


def test_from_import_of_a_moved_name_warns_at_the_importing_line():
    with pytest.warns(DeprecationWarning, match="common.recurrent.buffers.OfflineSegmentBuffer") as record:
        from sb3_modap.common.buffers import OfflineSegmentBuffer
    from sb3_modap.common.recurrent.buffers import OfflineSegmentBuffer as new

    assert OfflineSegmentBuffer is new and record[0].filename == __file__


def test_unknown_names_still_fail():
    from sb3_modap.common import buffers, data

    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        data.nothing  # noqa: B018
    with pytest.raises(ImportError):
        from sb3_modap.common.buffers import nothing  # noqa: F401
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("sb3_modap.common.collection.nothing")
    assert not hasattr(buffers, "also_nothing")


def test_quiet_resolution_warns_no_one_and_leaves_no_alias():
    forget("sb3_modap.common.diversity")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with moved_paths.quiet_moved_paths():
            module = importlib.import_module("sb3_modap.common.diversity")
            assert module.MutualInformationRegularizer is sb3_modap.MutualInformationRegularizer
    assert "sb3_modap.common.diversity" not in sys.modules
    assert "diversity" not in vars(sys.modules["sb3_modap.common"])
    with pytest.warns(DeprecationWarning):  # a later import of the old path still warns
        importlib.import_module("sb3_modap.common.diversity")


def test_new_paths_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for new in {*MOVED_MODULES.values(), *(new for names in MOVED_NAMES.values() for new in names.values())}:
            importlib.import_module(new)
        from sb3_modap.common.buffers import SegmentBuffer, concat_segments, masked_mean  # noqa: F401
        from sb3_modap.common.data import DatasetError, OfflineData, load_offline_data  # noqa: F401


@pytest.mark.parametrize("version", ["0.1.0", "0.2.0"])
def test_zips_that_pickled_old_paths_load_without_warnings(version):
    """0.1.0 and 0.2.0 pickled their regulariser as ``sb3_modap.common.diversity.MutualInformationRegularizer``: the
    zip loads (its actions: ``tests/test_policy_update.py``) with no deprecation warning and leaves no alias behind."""
    forget("sb3_modap.common.diversity")
    path = Path(__file__).resolve().parent / "data" / f"modap-{version}-pendulum.zip"
    assert b"sb3_modap.common.diversity" in zipfile.ZipFile(path).read("data")
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        model = sb3_modap.MoDAP.load(path, device="cpu")
    assert type(model.diversity_regularizer) is sb3_modap.MutualInformationRegularizer
    assert "sb3_modap.common.diversity" not in sys.modules

"""Load a model saved by any SB3, sb3-contrib or sb3-modap algorithm, finding the algorithm from the file when not given."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_modap.common.save_util import algorithm_classes, rank_algorithms

__all__ = ["load_sb3_model"]


def _saved_data(path: Path) -> dict[str, Any]:
    try:
        with zipfile.ZipFile(path) as archive:
            return json.loads(archive.read("data"))
    except (KeyError, ValueError, zipfile.BadZipFile):
        return {}


def load_sb3_model(path: str | Path, algo: str | None = None, device: str = "cpu") -> BaseAlgorithm:
    """
    Load a model saved with ``model.save()`` by any SB3, sb3-contrib or sb3-modap algorithm.

    :param path: path to the ``.zip`` file
    :param algo: algorithm name (``"sac"``, ``"tqc"``, ``"ppo_recurrent"``...), case-insensitive;
        ``None`` infers it from the saved policy class and parameters, then tries each likely algorithm's ``load``
    :param device: torch device to load the model on
    :return: the loaded model
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No saved model at {path}")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path} is not a zip file: pass a model saved with model.save() (a .zip), or 'random'")
    classes = algorithm_classes()
    if algo is not None:
        key = algo.lower().replace("-", "_")
        matches = [c for c in classes if key in (c.__name__.lower(), c.__module__.split(".")[-1])]
        if not matches:
            names = sorted(c.__name__ for c in classes)
            raise ValueError(f"Unknown algorithm {algo!r}; available: {', '.join(names)}")
        return matches[0].load(path, device=device)
    errors: dict[str, list[str]] = {}
    for cls in rank_algorithms(classes, _saved_data(path)):
        try:
            return cls.load(path, device=device)
        except Exception as exc:  # any failure means "not this algorithm": try the next one
            errors.setdefault(f"{type(exc).__name__}: {exc}", []).append(cls.__name__)
    # one line per distinct error, not one per algorithm
    tried = [f"{', '.join(names)}: {error}" for error, names in errors.items()]
    raise ValueError(f"Could not load {path} with any known algorithm; pass algo=... (--algo). Tried:\n" + "\n".join(tried))

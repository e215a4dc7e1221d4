"""Load a model saved by any SB3, sb3-contrib or sb3-modap algorithm, finding the algorithm from the file when not given."""

from __future__ import annotations

import base64
import importlib
import inspect
import json
import zipfile
from pathlib import Path
from typing import Any

import cloudpickle
from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = ["load_sb3_model"]


def _algorithm_classes() -> list[type[BaseAlgorithm]]:
    classes: list[type[BaseAlgorithm]] = []
    for package in ("stable_baselines3", "sb3_contrib", "sb3_modap"):
        try:
            module = importlib.import_module(package)
        except ImportError:
            continue
        for name in getattr(module, "__all__", dir(module)):
            obj = getattr(module, name, None)
            if isinstance(obj, type) and issubclass(obj, BaseAlgorithm) and obj not in classes:
                classes.append(obj)
    return classes


def _saved_data(path: Path) -> dict[str, Any]:
    try:
        with zipfile.ZipFile(path) as archive:
            return json.loads(archive.read("data"))
    except (KeyError, ValueError, zipfile.BadZipFile):
        return {}


def _saved_policy_class(data: dict[str, Any]) -> type | None:
    try:
        return cloudpickle.loads(base64.b64decode(data["policy_class"][":serialized:"].encode()))
    except Exception:  # an unreadable or missing entry only means no hint
        return None


def _rank_algorithms(classes: list[type[BaseAlgorithm]], data: dict[str, Any]) -> list[type[BaseAlgorithm]]:
    """Most likely first: algorithms whose policy aliases hold the saved policy class, then the share of saved arguments."""
    policy_class = _saved_policy_class(data)

    def score(cls: type[BaseAlgorithm]) -> tuple[int, float, int]:
        aliases = tuple(getattr(cls, "policy_aliases", {}).values())
        if policy_class is not None and policy_class in aliases:
            match = 2
        else:
            match = int(isinstance(policy_class, type) and issubclass(policy_class, aliases))
        # PPO and A2C share a policy class: tell them apart by their constructor arguments, which `save` keeps (the
        # more of them, the more specific: TD3 before DDPG, whose arguments are a subset).
        params = set(inspect.signature(cls.__init__).parameters) - {"self", "policy", "env", "device", "_init_setup_model"}
        saved = sum(name in data or f"_{name}" in data for name in params)
        return match, saved / max(len(params), 1), saved

    return sorted(classes, key=score, reverse=True)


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
    classes = _algorithm_classes()
    if algo is not None:
        key = algo.lower().replace("-", "_")
        matches = [c for c in classes if key in (c.__name__.lower(), c.__module__.split(".")[-1])]
        if not matches:
            names = sorted(c.__name__ for c in classes)
            raise ValueError(f"Unknown algorithm {algo!r}; available: {', '.join(names)}")
        return matches[0].load(path, device=device)
    errors: dict[str, list[str]] = {}
    for cls in _rank_algorithms(classes, _saved_data(path)):
        try:
            return cls.load(path, device=device)
        except Exception as exc:  # any failure means "not this algorithm": try the next one
            errors.setdefault(f"{type(exc).__name__}: {exc}", []).append(cls.__name__)
    # one line per distinct error, not one per algorithm
    tried = [f"{', '.join(names)}: {error}" for error, names in errors.items()]
    raise ValueError(f"Could not load {path} with any known algorithm; pass algo=... (--algo). Tried:\n" + "\n".join(tried))

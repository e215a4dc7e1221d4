"""Datasets shipped inside the package, so that sb3-modap runs with no network and no collection step."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from minari.storage.datasets_root_dir import get_dataset_path

from sb3_modap.common.dataset_errors import DatasetError

__all__ = [
    "EMBEDDED_BEHAVIOUR_RETURNS",
    "EMBEDDED_DATASETS",
    "EMBEDDED_RECIPES",
    "embedded_dataset_path",
    "ensure_embedded_dataset",
]

#: The default dataset of each env that has one: env id -> Minari dataset id.
EMBEDDED_DATASETS: dict[str, str] = {"Pendulum-v1": "sb3-modap/pendulum/medium-v0"}

#: Mean episode returns measured when the embedded datasets were made: dataset id -> (uniform random actions, over the
#: recipe's evaluation episodes: the dataset's ``ref_min_score``; the behaviour policy, over the dataset's episodes).
EMBEDDED_BEHAVIOUR_RETURNS: dict[str, tuple[float, float]] = {
    "sb3-modap/pendulum/medium-v0": (-1180.6949123866393, -752.0454367340099),
}

#: Keyword arguments of :func:`sb3_modap.datasets.d4rl_recipe` that made each embedded dataset
#: (``python -m sb3_modap.collect --recipe embedded`` runs them).
EMBEDDED_RECIPES: dict[str, dict[str, Any]] = {
    "sb3-modap/pendulum/medium-v0": dict(
        env_id="Pendulum-v1",
        prefix="sb3-modap/pendulum",
        train_steps=10_000,
        n_steps=10_000,
        checkpoint_freq=500,
        n_eval_episodes=20,
        n_trajectories=(),
        datasets=("medium",),
        seed=0,
    ),
}

_DATA_DIR = Path(__file__).resolve().parents[1] / "data"


def embedded_dataset_path(dataset_id: str) -> Path:
    """
    Where the package keeps an embedded dataset: a Minari dataset directory (with its ``data/`` folder).

    :param dataset_id: id of an embedded dataset
    :return: the directory inside the installed package
    """
    if dataset_id not in EMBEDDED_DATASETS.values():
        raise KeyError(f"{dataset_id!r} is not an embedded dataset; embedded ones: {sorted(EMBEDDED_DATASETS.values())}")
    return _DATA_DIR.joinpath(*dataset_id.split("/"))


def ensure_embedded_dataset(dataset_id: str) -> bool:
    """
    Install an embedded dataset into Minari's local datasets (``MINARI_DATASETS_PATH`` or ``~/.minari/datasets``)
    when it is not there yet, so that ``minari.load_dataset(dataset_id)`` finds it.

    :param dataset_id: a Minari dataset id
    :return: whether ``dataset_id`` is an embedded dataset (``False``: nothing was done)
    """
    if dataset_id not in EMBEDDED_DATASETS.values():
        return False
    source = embedded_dataset_path(dataset_id)
    try:
        target = get_dataset_path(dataset_id)
        if target.joinpath("data").exists():
            return True
        if not source.joinpath("data", "metadata.json").is_file():
            raise FileNotFoundError(
                f"The embedded dataset {dataset_id!r} is missing from the package (looked in {source}); "
                "reinstall sb3-modap or make it with `python -m sb3_modap.collect --recipe embedded`"
            )
        target.parent.mkdir(parents=True, exist_ok=True)
        # Copy next to the target and rename, so that a concurrent process never sees a half-copied dataset.
        staging = Path(tempfile.mkdtemp(prefix=f".{target.name}-", dir=target.parent))
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise _not_installable(dataset_id, source, exc) from exc
    try:
        shutil.copytree(source, staging / target.name, copy_function=shutil.copyfile)
        try:
            os.rename(staging / target.name, target)
        except OSError:
            if not target.joinpath("data").exists():
                raise
    except OSError as exc:
        raise _not_installable(dataset_id, source, exc) from exc
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return True


def _not_installable(dataset_id: str, source: Path, exc: OSError) -> Exception:
    store = os.environ.get("MINARI_DATASETS_PATH", os.path.join("~", ".minari", "datasets"))
    return DatasetError(
        f"Could not install the embedded dataset {dataset_id!r} into the Minari store {store} "
        f"({exc.strerror or exc}). Point MINARI_DATASETS_PATH at a writable folder "
        f"(e.g. `export MINARI_DATASETS_PATH=$HOME/minari-datasets`), or copy {source} there yourself."
    )

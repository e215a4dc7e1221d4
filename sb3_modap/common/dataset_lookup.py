"""Finding the Minari dataset to train on: an id resolved from the local store, the package's embedded sets or a
download, with messages that say what to do when there is none; its spaces checked against the env's; its env made.
"""

from __future__ import annotations

import difflib
import os
import socket
import threading

import gymnasium as gym
import minari
import numpy as np
from gymnasium import spaces

from sb3_modap.common.d4rl import MUJOCO_DATASET_NAMES, RECIPE_DATASETS, mujoco_dataset_id, mujoco_env_id
from sb3_modap.common.dataset_errors import DatasetError, DatasetNotFoundError
from sb3_modap.common.embedded import EMBEDDED_DATASETS, ensure_embedded_dataset
from sb3_modap.common.env_ids import split_env_id

__all__ = ["check_spaces", "default_dataset_id", "make_env_from_dataset", "resolve_dataset"]

# Hosts behind Minari's remotes (``MINARI_REMOTE``), probed before a download so that no network means a quick error.
_REMOTE_HOSTS = {"hf": "huggingface.co", "gcp": "storage.googleapis.com"}


def default_dataset_id(env_id: str) -> str | None:
    """
    The dataset MoDAP uses for ``env_id`` when ``dataset`` is not given.

    :param env_id: a Gymnasium env id such as ``"Hopper-v5"``
    :return: ``mujoco/<name>/medium-v0`` for the Gymnasium MuJoCo envs, the embedded dataset for its env,
        ``None`` when there is no default
    """
    if env_id in EMBEDDED_DATASETS:
        return EMBEDDED_DATASETS[env_id]
    return mujoco_dataset_id(env_id, "medium")


def _local_dataset_ids() -> list[str]:
    try:
        return sorted(minari.list_local_datasets())
    except Exception:  # a corrupt entry in the store must not hide the real error
        return []


def _downloads_disabled() -> bool:
    return bool(os.environ.get("SB3_MODAP_OFFLINE")) or os.environ.get("HF_HUB_OFFLINE") == "1"


def _remote_reachable(timeout: float) -> bool:
    remote = os.environ.get("MINARI_REMOTE", "hf://farama-minari")
    host = _REMOTE_HOSTS.get(remote.split("://")[0])
    if host is None:  # an unknown remote: let Minari try
        return True
    reachable: list[bool] = []

    def probe() -> None:
        try:
            with socket.create_connection((host, 443), timeout=timeout):
                reachable.append(True)
        except OSError:
            pass

    # in a thread: the socket timeout does not bound the DNS lookup
    thread = threading.Thread(target=probe, daemon=True)
    thread.start()
    thread.join(timeout)
    return bool(reachable)


def _known_dataset_ids() -> list[str]:
    """Ids a typo may have meant: the local ones, the embedded ones and Minari's MuJoCo datasets."""
    remote = [f"mujoco/{name}/{kind}-v0" for name in MUJOCO_DATASET_NAMES.values() for kind in ("simple", "medium", "expert")]
    return sorted({*_local_dataset_ids(), *EMBEDDED_DATASETS.values(), *remote})


def _did_you_mean(dataset_id: str) -> str:
    close = difflib.get_close_matches(dataset_id, _known_dataset_ids(), n=3, cutoff=0.75)
    return f"Did you mean {' or '.join(repr(c) for c in close)}?\n" if close else ""


def _env_of_dataset_id(dataset_id: str) -> str | None:
    """The env a dataset id names: a MuJoCo one, or that of an embedded dataset of the same namespace."""
    namespace = dataset_id.rpartition("/")[0]
    for env_id, embedded in EMBEDDED_DATASETS.items():
        if namespace and embedded.rpartition("/")[0] == namespace:
            return env_id
    return mujoco_env_id(dataset_id)


def _collect_hint(dataset_id: str, env_id: str | None = None) -> str:
    """A collect command for the env (given, or named by the id), writing under a ``local/`` namespace."""
    parts = dataset_id.split("/")
    env_id = env_id or _env_of_dataset_id(dataset_id) or "<EnvId>"
    if len(parts) >= 2:
        local = f"local/{parts[-2]}"
    elif env_id != "<EnvId>":
        local = f"local/{split_env_id(env_id)[1].lower()}"
    else:
        local = "local/<env>"
    return (
        f"Make a D4RL-style set locally ({', '.join(RECIPE_DATASETS)}) with:\n"
        f"  python -m sb3_modap.collect --recipe d4rl --env {env_id} --dataset-id {local}\n"
        f"then pass dataset='{local}/medium-v0'; or record any policy with\n"
        f"  python -m sb3_modap.collect --env {env_id} --policy random|model.zip --steps 100000 --dataset-id {local}/random-v0"
    )


def _not_found_message(dataset_id: str, reason: str, env_id: str | None = None) -> str:
    local = _local_dataset_ids()
    listed = "\n".join(f"  - {name}" for name in local) if local else "  (none)"
    return (
        f"Minari dataset '{dataset_id}' {reason}.\n{_did_you_mean(dataset_id)}"
        f"Local datasets (in {minari.storage.get_dataset_path()}):\n{listed}\n" + _collect_hint(dataset_id, env_id)
    )


def resolve_dataset(
    dataset: str | minari.MinariDataset, download: bool = True, timeout: float = 5.0, env_id: str | None = None
) -> minari.MinariDataset:
    """
    Return the Minari dataset named by ``dataset``.

    An id that is not in the local Minari store is installed from the package when it is the embedded default,
    otherwise downloaded with Minari when the remote answers within ``timeout`` seconds.

    :param dataset: a Minari dataset id (``"mujoco/hopper/medium-v0"``) or a ``minari.MinariDataset``
    :param download: whether to try Minari's download for ids that are not local
    :param timeout: seconds to wait for the remote before giving up
    :param env_id: the env the dataset is for, when known (named in the not-found hint)
    :return: the dataset
    """
    if isinstance(dataset, minari.MinariDataset):
        return dataset
    if not isinstance(dataset, str):
        raise TypeError(f"`dataset` must be a Minari dataset id or a minari.MinariDataset, not {type(dataset).__name__}")
    try:
        minari.dataset.minari_dataset.parse_dataset_id(dataset)
    except Exception as exc:
        raise DatasetNotFoundError(
            f"'{dataset}' is not a valid Minari dataset id: ids look like 'namespace/name-vN', e.g. "
            f"'mujoco/hopper/medium-v0'. {_did_you_mean(dataset)}".rstrip()
        ) from exc
    ensure_embedded_dataset(dataset)
    if dataset in _local_dataset_ids() or os.path.exists(os.path.join(minari.storage.get_dataset_path(dataset), "data")):
        try:
            return minari.load_dataset(dataset)
        except Exception as exc:
            raise DatasetError(f"Minari dataset '{dataset}' exists locally but could not be loaded: {exc}") from exc
    if not download:
        raise DatasetNotFoundError(_not_found_message(dataset, "is not in the local Minari store", env_id))
    if _downloads_disabled():
        raise DatasetNotFoundError(
            _not_found_message(
                dataset,
                "is not in the local Minari store (downloads are disabled by SB3_MODAP_OFFLINE/HF_HUB_OFFLINE)",
                env_id,
            )
        )
    if not _remote_reachable(timeout):
        raise DatasetNotFoundError(
            _not_found_message(
                dataset, f"is not in the local Minari store and Minari's remote did not answer within {timeout:g} s", env_id
            )
        )
    try:
        minari.download_dataset(dataset)
        return minari.load_dataset(dataset)
    except Exception as exc:
        raise DatasetNotFoundError(_not_found_message(dataset, f"could not be downloaded ({exc})", env_id)) from exc


def check_spaces(dataset: minari.MinariDataset, observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """
    Check that a dataset can train a policy for an environment with the given spaces.

    :param dataset: the Minari dataset
    :param observation_space: the environment's observation space
    :param action_space: the environment's action space
    """
    name = dataset.spec.dataset_id
    if not isinstance(action_space, spaces.Box):
        raise DatasetError(
            f"MoDAP needs a continuous (Box) action space, the env has {action_space}. "
            "Discrete actions are not supported: use a continuous-control env."
        )
    if not isinstance(dataset.action_space, spaces.Box):
        raise DatasetError(f"Dataset '{name}' has action space {dataset.action_space}; MoDAP needs Box actions.")
    if not isinstance(observation_space, spaces.Box) or not isinstance(dataset.observation_space, spaces.Box):
        raise DatasetError(
            f"MoDAP needs flat Box observations; the env has {observation_space} and dataset '{name}' has "
            f"{dataset.observation_space}. Flatten dict observations (gymnasium.wrappers.FlattenObservation) first."
        )
    for what, env_space, data_space in (
        ("observation", observation_space, dataset.observation_space),
        ("action", action_space, dataset.action_space),
    ):
        if env_space.shape != data_space.shape:
            raise DatasetError(
                f"The env's {what} space {env_space} (shape {env_space.shape}) does not match dataset '{name}''s "
                f"{what} space {data_space} (shape {data_space.shape}). Use the env the dataset was collected on"
                + (f" ({dataset.env_spec.id})" if dataset.env_spec is not None else "")
                + " or another dataset."
            )
    if not (
        np.allclose(action_space.low, dataset.action_space.low) and np.allclose(action_space.high, dataset.action_space.high)
    ):
        raise DatasetError(
            f"The env's action bounds [{action_space.low}, {action_space.high}] differ from dataset '{name}''s "
            f"[{dataset.action_space.low}, {dataset.action_space.high}]."
        )


def make_env_from_dataset(dataset: minari.MinariDataset, eval_env: bool = False) -> gym.Env:
    """
    Recover the dataset's environment, with a clear error when the dataset does not record one.

    :param dataset: the Minari dataset
    :param eval_env: use the dataset's evaluation env spec if it has one
    :return: the environment
    """
    try:
        return dataset.recover_environment(eval_env=eval_env)
    except Exception as exc:
        raise DatasetError(
            f"Dataset '{dataset.spec.dataset_id}' does not record an environment that can be made here ({exc}); pass `env=`."
        ) from exc

"""From Minari datasets to the arrays MoDAP trains on.

Minari episodes hold ``T + 1`` observations for ``T`` actions; everything here turns them into flat
transitions and fixed-length windows with validity masks, in float32 (Minari's MuJoCo datasets store
float64, which some torch pipelines silently fail to fit).
"""

from __future__ import annotations

import difflib
import os
import socket
import threading
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from gymnasium import spaces

# MUJOCO_DATASET_NAMES stays importable from here, where it used to live
from sb3_modap.common.d4rl import MUJOCO_DATASET_NAMES as MUJOCO_DATASET_NAMES
from sb3_modap.common.d4rl import RECIPE_DATASETS, mujoco_dataset_id, mujoco_env_id
from sb3_modap.common.env_ids import split_env_id

# Hosts behind Minari's remotes (``MINARI_REMOTE``), probed before a download so that no network means a quick error.
_REMOTE_HOSTS = {"hf": "huggingface.co", "gcp": "storage.googleapis.com"}


class DatasetError(ValueError):
    """A dataset that cannot be found, loaded or used with the given environment."""


class DatasetNotFoundError(DatasetError, FileNotFoundError):
    """A dataset id that is neither local nor downloadable."""


def default_dataset_id(env_id: str) -> str | None:
    """
    The dataset MoDAP uses for ``env_id`` when ``dataset`` is not given.

    :param env_id: a Gymnasium env id such as ``"Hopper-v5"``
    :return: ``mujoco/<name>/medium-v0`` for the Gymnasium MuJoCo envs, the embedded dataset for its env,
        ``None`` when there is no default
    """
    from sb3_modap.common.embedded import EMBEDDED_DATASETS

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
    from sb3_modap.common.embedded import EMBEDDED_DATASETS

    remote = [f"mujoco/{name}/{kind}-v0" for name in MUJOCO_DATASET_NAMES.values() for kind in ("simple", "medium", "expert")]
    return sorted({*_local_dataset_ids(), *EMBEDDED_DATASETS.values(), *remote})


def _did_you_mean(dataset_id: str) -> str:
    close = difflib.get_close_matches(dataset_id, _known_dataset_ids(), n=3, cutoff=0.75)
    return f"Did you mean {' or '.join(repr(c) for c in close)}?\n" if close else ""


def _env_of_dataset_id(dataset_id: str) -> str | None:
    """The env a dataset id names: a MuJoCo one, or that of an embedded dataset of the same namespace."""
    from sb3_modap.common.embedded import EMBEDDED_DATASETS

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
    from sb3_modap.common.embedded import ensure_embedded_dataset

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


@dataclass
class OfflineData:
    """
    Flat float32 transitions of a dataset, with the episode structure kept for sequence training.

    Transition ``i`` belongs to episode ``episode_index[i]`` at step ``step_index[i]``; episode ``e`` holds the
    transitions ``episode_starts[e] : episode_starts[e] + episode_lengths[e]``.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    episode_index: np.ndarray
    step_index: np.ndarray
    episode_starts: np.ndarray
    episode_lengths: np.ndarray
    dataset_id: str | None = None
    ref_min_score: float | None = None
    ref_max_score: float | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_episodes(
        cls,
        episodes: list[dict[str, np.ndarray]],
        dataset_id: str | None = None,
        ref_min_score: float | None = None,
        ref_max_score: float | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> OfflineData:
        """
        Offline data from episodes held as arrays (``T + 1`` observations and ``T`` actions each), in float32.

        :param episodes: dicts with ``observations``, ``actions``, ``rewards``, ``terminations``, ``truncations``
        :param dataset_id: the name shown in messages
        :param ref_min_score: the random policy's reference return (for normalised scores)
        :param ref_max_score: the expert policy's reference return
        :param metadata: extra information (``env_id``)
        :return: the flat transitions
        """
        flat = episodes_to_transitions(episodes)
        _check_finite(flat, dataset_id or "<arrays>")
        n = len(flat["rewards"])
        return cls(
            observations=flat["observations"].reshape(n, -1).astype(np.float32),
            actions=flat["actions"].reshape(n, -1).astype(np.float32),
            rewards=flat["rewards"].astype(np.float32),
            next_observations=flat["next_observations"].reshape(n, -1).astype(np.float32),
            terminations=flat["terminations"],
            truncations=flat["truncations"],
            episode_index=flat["episode_index"],
            step_index=flat["step_index"],
            episode_starts=flat["episode_starts"],
            episode_lengths=flat["episode_lengths"],
            dataset_id=dataset_id,
            ref_min_score=ref_min_score,
            ref_max_score=ref_max_score,
            metadata=dict(metadata or {}),
        )

    @property
    def n_transitions(self) -> int:
        return len(self.rewards)

    @property
    def n_episodes(self) -> int:
        return len(self.episode_lengths)

    @property
    def previous_actions(self) -> np.ndarray:
        """The action taken before each transition's observation, zeros at episode starts: ``(N, action_dim)``."""
        prev = np.zeros_like(self.actions)
        prev[1:] = self.actions[:-1]
        prev[self.step_index == 0] = 0.0
        return prev

    def window_indices(self, starts: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
        """
        Flat indices of the ``length`` transitions that follow each start, and which of them are in its episode.

        :param starts: flat transition indices, shape ``(B,)``
        :param length: window length
        :return: ``(indices, mask)``, both ``(B, length)``; indices past an episode's end repeat its last transition
        """
        starts = np.asarray(starts, dtype=np.int64)
        offsets = np.arange(length, dtype=np.int64)
        episode = self.episode_index[starts]
        remaining = self.episode_lengths[episode] - self.step_index[starts]  # (B,)
        mask = offsets[None, :] < remaining[:, None]
        indices = starts[:, None] + np.minimum(offsets[None, :], remaining[:, None] - 1)
        return indices, mask

    def windows(self, length: int, stride: int = 1) -> dict[str, np.ndarray]:
        """
        Every fixed-length window of the episodes (one starting every ``stride`` steps), with validity masks.

        :param length: window length
        :param stride: steps between window starts within an episode
        :return: arrays shaped ``(n_windows, length, ...)`` for each transition field, plus ``mask`` and ``starts``
        """
        starts = np.flatnonzero(self.step_index % stride == 0)
        indices, mask = self.window_indices(starts, length)
        out = {
            name: getattr(self, name)[indices]
            for name in ("observations", "actions", "rewards", "next_observations", "terminations", "truncations")
        }
        out["mask"] = mask
        out["starts"] = starts
        return out

    def normalized_score(self, returns: float | np.ndarray) -> float | np.ndarray | None:
        """D4RL-normalised score ``100 * (R - R_random) / (R_expert - R_random)``, ``None`` without reference scores."""
        return d4rl_score(returns, self.ref_min_score, self.ref_max_score)


def d4rl_score(returns: Any, ref_min: float | None, ref_max: float | None) -> Any:
    """
    D4RL-normalised score, as ``minari.get_normalized_score`` computes it, times 100.

    :param returns: undiscounted episode return(s)
    :param ref_min: the random policy's reference return
    :param ref_max: the expert policy's reference return
    :return: the score, or ``None`` when a reference is missing
    """
    if ref_min is None or ref_max is None:
        return None
    return 100.0 * (np.asarray(returns, dtype=np.float64) - ref_min) / (ref_max - ref_min)


def episodes_to_transitions(episodes: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """
    Flatten episodes (``T + 1`` observations, ``T`` actions each) into transitions, without a loop over steps.

    :param episodes: dicts with ``observations``, ``actions``, ``rewards``, ``terminations``, ``truncations``
    :return: flat arrays ``observations``, ``actions``, ``rewards``, ``next_observations``, ``terminations``,
        ``truncations``, ``episode_index``, ``step_index``, ``episode_starts``, ``episode_lengths``
    """
    lengths = np.array([len(ep["rewards"]) for ep in episodes], dtype=np.int64)
    all_obs = np.concatenate([np.asarray(ep["observations"]) for ep in episodes])
    episode_index = np.repeat(np.arange(len(episodes)), lengths)
    episode_starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    step_index = np.arange(lengths.sum(), dtype=np.int64) - episode_starts[episode_index]
    # each episode holds one more observation than transitions
    obs_index = episode_starts[episode_index] + episode_index + step_index
    return {
        "observations": all_obs[obs_index],
        "actions": np.concatenate([np.asarray(ep["actions"]) for ep in episodes]),
        "rewards": np.concatenate([np.asarray(ep["rewards"]) for ep in episodes]),
        "next_observations": all_obs[obs_index + 1],
        "terminations": np.concatenate([np.asarray(ep["terminations"]) for ep in episodes]).astype(bool),
        "truncations": np.concatenate([np.asarray(ep["truncations"]) for ep in episodes]).astype(bool),
        "episode_index": episode_index,
        "step_index": step_index,
        "episode_starts": episode_starts,
        "episode_lengths": lengths,
    }


def _check_finite(flat: dict[str, np.ndarray], dataset_id: str) -> None:
    for key in ("observations", "actions", "rewards", "next_observations"):
        values = flat[key].reshape(len(flat["rewards"]), -1)
        bad = ~np.isfinite(values).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DatasetError(
                f"Dataset '{dataset_id}' has non-finite {key} (NaN or inf) in {int(bad.sum())} transitions; the first "
                f"is in episode {int(flat['episode_index'][i])} at step {int(flat['step_index'][i])}. "
                "Clean the dataset (or drop those episodes with dataset.filter_episodes) before training."
            )


def load_offline_data(
    dataset: str | minari.MinariDataset,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
) -> OfflineData:
    """
    Load, validate and flatten a Minari dataset.

    :param dataset: a Minari dataset id or a ``minari.MinariDataset``
    :param observation_space: the env's observation space to check the dataset against (optional)
    :param action_space: the env's action space to check the dataset against (optional)
    :return: the dataset's transitions in float32
    """
    dataset = resolve_dataset(dataset)
    dataset_id = dataset.spec.dataset_id
    if observation_space is not None and action_space is not None:
        check_spaces(dataset, observation_space, action_space)
    elif not isinstance(dataset.action_space, spaces.Box):
        raise DatasetError(f"Dataset '{dataset_id}' has action space {dataset.action_space}; MoDAP needs Box actions.")
    if dataset.total_episodes == 0 or dataset.total_steps == 0:
        raise DatasetError(f"Dataset '{dataset_id}' is empty (no episodes or no steps).")
    episodes = [
        {
            "observations": ep.observations,
            "actions": ep.actions,
            "rewards": ep.rewards,
            "terminations": ep.terminations,
            "truncations": ep.truncations,
        }
        for ep in dataset.iterate_episodes()
        if len(ep.rewards) > 0
    ]
    if not episodes:
        raise DatasetError(f"Dataset '{dataset_id}' is empty (all its episodes have no steps).")
    expected = {"observations": dataset.observation_space.shape, "actions": dataset.action_space.shape}
    for number, ep in enumerate(episodes):
        if isinstance(ep["observations"], dict) or isinstance(ep["actions"], dict):
            raise DatasetError(f"Dataset '{dataset_id}' has dict observations or actions; MoDAP needs flat Box spaces.")
        for key, shape in expected.items():
            stored = np.shape(ep[key])
            if stored[1:] != tuple(shape or ()):
                raise DatasetError(
                    f"Dataset '{dataset_id}', episode {number}: stored {key} have shape {stored}, but the dataset's "
                    f"{key[:-1]} space has shape {shape} (expected ({stored[0]}, *{shape})). The dataset was written "
                    "with other spaces than it declares: re-create it."
                )
        if len(ep["observations"]) != len(ep["actions"]) + 1:
            raise DatasetError(
                f"Dataset '{dataset_id}', episode {number}: {len(ep['observations'])} observations for "
                f"{len(ep['actions'])} actions; Minari episodes hold one observation more than actions."
            )
    metadata = dataset.storage.metadata
    return OfflineData.from_episodes(
        episodes,
        dataset_id=dataset_id,
        ref_min_score=metadata.get("ref_min_score"),
        ref_max_score=metadata.get("ref_max_score"),
        metadata={"env_id": dataset.env_spec.id if dataset.env_spec is not None else None},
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

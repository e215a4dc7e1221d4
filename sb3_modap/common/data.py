"""From Minari datasets to the arrays MoDAP trains on.

Minari episodes hold ``T + 1`` observations for ``T`` actions; everything here turns them into flat
transitions and fixed-length windows with validity masks, in float32 (Minari's MuJoCo datasets store
float64, which some torch pipelines silently fail to fit). Finding the dataset is
:mod:`~sb3_modap.common.dataset_lookup`'s job.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import minari
import numpy as np
from gymnasium import spaces

from sb3_modap.common import dataset_lookup
from sb3_modap.common.dataset_errors import DatasetError
from sb3_modap.common.moved_paths import moved_attribute

__all__ = ["DatasetError", "OfflineData", "d4rl_score", "episodes_to_transitions", "load_offline_data"]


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

    :param dataset: a Minari dataset id (resolved with :func:`~sb3_modap.common.dataset_lookup.resolve_dataset`) or a
        ``minari.MinariDataset``
    :param observation_space: the env's observation space to check the dataset against (optional)
    :param action_space: the env's action space to check the dataset against (optional)
    :return: the dataset's transitions in float32
    """
    if not isinstance(dataset, minari.MinariDataset):
        dataset = dataset_lookup.resolve_dataset(dataset)
    dataset_id = dataset.spec.dataset_id
    if observation_space is not None and action_space is not None:
        dataset_lookup.check_spaces(dataset, observation_space, action_space)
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


def __getattr__(name: str) -> Any:
    # finding a dataset moved to sb3_modap.common.dataset_lookup (MOVED_NAMES)
    return moved_attribute(__name__, name)

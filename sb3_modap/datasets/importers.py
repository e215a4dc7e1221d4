"""
Import offline data that is not on Minari into the local Minari store: D4RL-layout hdf5 files, NeoRL's files, plain
numpy arrays and SB3 replay buffers.

Every importer reads flat transitions, checks them (keys, lengths, finite values, the env's spaces), cuts them into
episodes at terminals, timeouts and gaps between consecutive transitions, and writes a Minari dataset with
:func:`~sb3_modap.datasets.writing.write_dataset`. ``docs/datasets.md`` says which Gymnasium env pairs with
which source.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from gymnasium import spaces
from minari.data_collector import EpisodeBuffer
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.save_util import load_from_pkl

from sb3_modap.common.dataset_errors import DatasetError
from sb3_modap.common.env_ids import env_id_of
from sb3_modap.datasets.writing import check_dataset_id, resolve_ref_scores, write_dataset

__all__ = [
    "D4RL_KEYS",
    "NEORL_KEYS",
    "episodes_from_transitions",
    "import_arrays",
    "import_d4rl",
    "import_neorl",
    "import_npz",
    "import_replay_buffer",
    "read_d4rl",
    "read_neorl",
    "read_npz",
    "read_replay_buffer",
]

#: The arrays of a D4RL hdf5 file (``next_observations`` and ``timeouts`` are optional) and their roles.
D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")
_REQUIRED_D4RL_KEYS = ("observations", "actions", "rewards", "terminals")
#: NeoRL's keys (``get_dataset()``'s dict and its ``.npz`` files) and the D4RL names they map to.
NEORL_KEYS = {
    "obs": "observations",
    "action": "actions",
    "reward": "rewards",
    "done": "terminals",
    "next_obs": "next_observations",
}
# Other names plain .npz files use for the same arrays.
_NPZ_ALIASES = {
    **NEORL_KEYS,
    "observation": "observations",
    "terminated": "terminals",
    "terminations": "terminals",
    "dones": "terminals",
    "truncated": "timeouts",
    "truncations": "timeouts",
}
# |next_obs[i] - obs[i + 1]| above which consecutive transitions belong to different episodes.
_CONTINUITY_TOLERANCE = 1e-5


def _flat(name: str, values: Any, n: int | None = None) -> np.ndarray:
    """A per-transition scalar array ``(N,)`` from ``(N,)`` or ``(N, 1)``."""
    array = np.asarray(values)
    if array.ndim == 2 and array.shape[1] == 1:
        array = array[:, 0]
    if array.ndim != 1:
        raise DatasetError(f"`{name}` must hold one value per transition, shape (N,) or (N, 1); got shape {array.shape}")
    return array


def _check_finite(name: str, values: np.ndarray) -> None:
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if bad.any():
        raise DatasetError(
            f"`{name}` has non-finite values (NaN or inf) in {int(bad.sum())} transitions, the first at index "
            f"{int(np.flatnonzero(bad)[0])}: clean the data (or drop those transitions) before importing."
        )


def episodes_from_transitions(
    observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    terminals: np.ndarray,
    timeouts: np.ndarray | None = None,
    next_observations: np.ndarray | None = None,
    episode_ends: np.ndarray | None = None,
) -> tuple[list[EpisodeBuffer], dict[str, int]]:
    """
    Cut flat transitions into Minari episodes (``T + 1`` observations for ``T`` actions).

    An episode ends after a terminal (``terminated``), a timeout or a given episode end (``truncated``), after the
    last transition (``truncated`` unless terminal), and where ``next_observations[i]`` differs from
    ``observations[i + 1]`` (the data skip there: ``truncated``). Without ``next_observations``, the next observation
    of a transition is the following one, so the last transition of every episode has none and is dropped (its
    predecessor ends the episode, ``truncated``).

    :param observations: ``(N, *obs_shape)``
    :param actions: ``(N, *action_shape)``
    :param rewards: ``(N,)``
    :param terminals: ``(N,)`` bool, the episode terminated at this transition
    :param timeouts: ``(N,)`` bool, the episode was cut (time limit) after this transition
    :param next_observations: ``(N, *obs_shape)``, the observation after each transition
    :param episode_ends: ``(N,)`` bool, other known episode ends (truncations)
    :return: the episodes and counts: ``transitions`` kept, ``dropped`` (no next observation), ``gaps`` (episodes
        split where consecutive transitions do not connect)
    """
    n = len(rewards)
    terminals = terminals.astype(bool)
    ends = terminals.copy()
    if timeouts is not None:
        ends |= timeouts.astype(bool)
    if episode_ends is not None:
        ends |= episode_ends.astype(bool)
    ends[-1] = True
    gaps = 0
    if next_observations is not None and n > 1:
        flat_obs, flat_next = observations.reshape(n, -1), next_observations.reshape(n, -1)
        scale = np.maximum(1.0, np.abs(flat_obs[1:]))
        jump = (np.abs(flat_next[:-1] - flat_obs[1:]) > _CONTINUITY_TOLERANCE * scale).any(axis=1)
        gap = jump & ~ends[:-1]
        gaps = int(gap.sum())
        ends[:-1] |= gap
    stops = np.flatnonzero(ends) + 1
    starts = np.concatenate([[0], stops[:-1]])
    episodes: list[EpisodeBuffer] = []
    dropped = 0
    for start, stop in zip(starts.tolist(), stops.tolist(), strict=True):
        if next_observations is not None:
            episode_obs = np.concatenate([observations[start:stop], next_observations[stop - 1 : stop]])
            last = stop
        else:
            # the last transition's next observation is unknown: keep the transitions before it
            dropped += 1
            last = stop - 1
            if last <= start:
                continue
            episode_obs = observations[start : last + 1]
        episode_terminals = terminals[start:last].copy()
        if last != stop:
            episode_terminals[-1] = False
        truncations = np.zeros(last - start, dtype=bool)
        truncations[-1] = not episode_terminals[-1]
        episodes.append(
            EpisodeBuffer(
                id=len(episodes),
                observations=episode_obs,
                actions=actions[start:last],
                rewards=rewards[start:last].astype(np.float64),
                terminations=episode_terminals,
                truncations=truncations,
                infos={},
            )
        )
    kept = sum(len(episode.rewards) for episode in episodes)
    return episodes, {"transitions": kept, "dropped": dropped if next_observations is None else 0, "gaps": gaps}


def _make_env(env: str | gym.Env, env_kwargs: Mapping[str, Any] | None) -> tuple[gym.Env, bool]:
    if not isinstance(env, str):
        if env_kwargs:
            raise ValueError("env_kwargs apply to an env id: make the env with them yourself when you pass an env")
        return env, False
    try:
        return gym.make(env, **dict(env_kwargs or {})), True
    except gym.error.Error as exc:
        raise ValueError(f"Cannot make the Gymnasium env {env!r}: {exc}") from exc


def _space_hint(env: gym.Env, data_shape: tuple[int, ...]) -> str:
    """Why a MuJoCo observation may be off by the positions the env leaves out, and how to pair them."""
    env_shape = env.observation_space.shape or ()
    if len(data_shape) == 1 and len(env_shape) == 1 and 0 < data_shape[0] - env_shape[0] <= 2:
        return (
            f" The data have {data_shape[0] - env_shape[0]} more entries: they may hold the x(-y) position that the "
            "env leaves out (NeoRL's MuJoCo data do): make the env with "
            "env_kwargs={'exclude_current_positions_from_observation': False} (--env-kwargs "
            "'{\"exclude_current_positions_from_observation\": false}')."
        )
    name = env_id_of(env) or ""
    if name.startswith("Ant") and data_shape == (111,):
        return (
            " D4RL's Ant data (111 entries) hold 84 contact forces, all zero; Ant-v5's 105 hold 78 real ones: import "
            "the first 27 columns into Ant-v5 made without them (observation_columns=slice(0, 27), "
            "env_kwargs={'include_cfrc_ext_in_observation': False}; --obs-columns 0:27 --env-kwargs "
            "'{\"include_cfrc_ext_in_observation\": false}')."
        )
    return ""


def _check_against_env(
    env: gym.Env, observations: np.ndarray, actions: np.ndarray, next_observations: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The arrays in the env's dtypes, after checking their shapes against its spaces."""
    obs_space, action_space = env.observation_space, env.action_space
    if not isinstance(obs_space, spaces.Box) or not isinstance(action_space, spaces.Box):
        raise DatasetError(
            f"Imported data need an env with Box observations and actions; {env_id_of(env)} has "
            f"{obs_space} and {action_space}."
        )
    if observations.shape[1:] != obs_space.shape:
        raise DatasetError(
            f"The data's observations have shape {observations.shape[1:]} per transition, the env "
            f"{env_id_of(env)}'s observation space {obs_space} has shape {obs_space.shape}."
            + _space_hint(env, observations.shape[1:])
        )
    if actions.ndim == 1 and action_space.shape == (1,):
        actions = actions[:, None]
    if actions.shape[1:] != action_space.shape:
        raise DatasetError(
            f"The data's actions have shape {actions.shape[1:]} per transition, the env {env_id_of(env)}'s action "
            f"space {action_space} has shape {action_space.shape}."
        )
    outside = (actions < action_space.low - 1e-6) | (actions > action_space.high + 1e-6)
    if outside.any():
        warnings.warn(
            f"{int(outside.any(axis=tuple(range(1, actions.ndim))).sum())} actions lie outside the env's bounds "
            f"[{action_space.low}, {action_space.high}] (up to {float(np.max(np.abs(actions))):.3g}): they are kept, "
            "and clipped when MoDAP trains on them."
        )
    next_obs = None if next_observations is None else next_observations.astype(obs_space.dtype)
    return observations.astype(obs_space.dtype), actions.astype(action_space.dtype), next_obs


def _select_columns(name: str, values: np.ndarray | None, columns: slice | Sequence[int] | None) -> np.ndarray | None:
    if values is None or columns is None:
        return values
    if values.ndim != 2:
        raise DatasetError(f"observation_columns needs flat observations; `{name}` has shape {values.shape}")
    return values[:, columns]


def import_arrays(
    env: str | gym.Env,
    dataset_id: str,
    observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    terminals: np.ndarray,
    timeouts: np.ndarray | None = None,
    next_observations: np.ndarray | None = None,
    *,
    episode_ends: np.ndarray | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    observation_columns: slice | Sequence[int] | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    source: str = "numpy arrays",
    algorithm_name: str = "imported",
    description: str | None = None,
    overwrite: bool = False,
) -> minari.MinariDataset:
    """
    Write flat transitions (D4RL's layout) as a Minari dataset of ``env``.

    Episodes are cut at terminals, timeouts, ``episode_ends`` and gaps (see :func:`episodes_from_transitions`).

    :param env: the Gymnasium env id the data belong to (made with ``env_kwargs``), or an env
    :param dataset_id: Minari id of the new dataset, ``namespace/name-vK``
    :param observations: ``(N, *obs_shape)``
    :param actions: ``(N, *action_shape)``, in the env's units
    :param rewards: ``(N,)`` or ``(N, 1)``
    :param terminals: ``(N,)`` bool: the episode terminated at this transition
    :param timeouts: ``(N,)`` bool: the episode was cut after this transition (time limit)
    :param next_observations: ``(N, *obs_shape)``; without them the last transition of each episode is dropped
    :param episode_ends: ``(N,)`` bool: other episode ends (truncations)
    :param env_kwargs: keyword arguments of ``gymnasium.make`` (recorded in the dataset's env spec)
    :param observation_columns: keep only these observation columns (e.g. ``slice(0, 27)`` for D4RL's Ant)
    :param ref_min_score: reference return of a random policy; default: D4RL's for the env where known (give both
        or neither)
    :param ref_max_score: reference return of an expert policy
    :param source: what the data are, for the description
    :param algorithm_name: ``algorithm_name`` metadata
    :param description: ``description`` metadata; default: says where the data come from
    :param overwrite: replace a dataset with the same id instead of raising ``FileExistsError``
    :return: the new dataset
    """
    check_dataset_id(dataset_id, overwrite)
    observations, actions = np.asarray(observations), np.asarray(actions)
    rewards, terminals = _flat("rewards", rewards), _flat("terminals", terminals)
    arrays: dict[str, np.ndarray | None] = {
        "observations": observations,
        "actions": actions,
        "rewards": rewards,
        "terminals": terminals,
        "timeouts": None if timeouts is None else _flat("timeouts", timeouts),
        "next_observations": None if next_observations is None else np.asarray(next_observations),
        "episode_ends": None if episode_ends is None else _flat("episode_ends", episode_ends),
    }
    lengths = {key: len(value) for key, value in arrays.items() if value is not None}
    if len(set(lengths.values())) != 1:
        raise DatasetError(f"The arrays have different lengths (one entry per transition is needed): {lengths}")
    if len(rewards) == 0:
        raise DatasetError("The data hold no transitions")
    if observations.ndim < 2:
        raise DatasetError(f"`observations` must be (N, *obs_shape); got shape {observations.shape}")
    for key in ("observations", "actions", "rewards", "next_observations"):
        value = arrays[key]
        if value is not None:
            _check_finite(key, value.astype(np.float64))
    observations = _select_columns("observations", observations, observation_columns)  # type: ignore[assignment]
    next_obs = _select_columns("next_observations", arrays["next_observations"], observation_columns)
    made_env, own_env = _make_env(env, env_kwargs)
    try:
        observations, actions, next_obs = _check_against_env(made_env, observations, actions, next_obs)
        episodes, counts = episodes_from_transitions(
            observations, actions, rewards, terminals, arrays["timeouts"], next_obs, arrays["episode_ends"]
        )
        if not episodes:
            raise DatasetError("No episode is left: without next_observations, every episode needs two transitions")
        if counts["dropped"]:
            warnings.warn(
                f"Without next_observations, the last transition of each episode has no next observation: "
                f"{counts['dropped']} transitions were dropped."
            )
        env_id = env_id_of(made_env)
        refs, refs_source = resolve_ref_scores(env_id, ref_min_score, ref_max_score)
        if description is None:
            notes = [f"{counts['gaps']} splits where consecutive transitions do not connect"] if counts["gaps"] else []
            if counts["dropped"]:
                notes.append(f"{counts['dropped']} final transitions dropped (no next observation)")
            description = (
                f"{counts['transitions']} transitions ({len(episodes)} episodes) of {env_id} imported from {source}"
                + (f" ({'; '.join(notes)})" if notes else "")
                + (f"; reference scores: {refs_source}" if refs is not None else "")
                + ", by sb3_modap.collect."
            )
        return write_dataset(
            dataset_id,
            episodes,
            made_env,
            algorithm_name=algorithm_name,
            description=description,
            ref_scores=refs,
            overwrite=overwrite,
        )
    finally:
        if own_env:
            made_env.close()


# ---------------------------------------------------------------------- readers
def _require(arrays: Mapping[str, Any], keys: Sequence[str], path: str | os.PathLike, layout: str) -> None:
    missing = [key for key in keys if key not in arrays]
    if missing:
        raise DatasetError(
            f"{path} is not a {layout} file: it lacks {', '.join(repr(key) for key in missing)} "
            f"(it holds {', '.join(sorted(map(str, arrays))) or 'nothing'})."
        )


def read_d4rl(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """
    Read the arrays of a D4RL-layout hdf5 file (what ``env.get_dataset()`` returns, as D4RL stores it).

    :param path: the ``.hdf5`` file: top-level datasets ``observations``, ``actions``, ``rewards``, ``terminals``,
        and when present ``timeouts`` and ``next_observations`` (``infos/`` and ``metadata/`` are ignored)
    :return: the arrays, keyed as in the file
    """
    import h5py

    if not Path(path).is_file():
        raise FileNotFoundError(f"No D4RL file at {path}")
    try:
        with h5py.File(path, "r") as file:
            present = {key for key in file.keys() if isinstance(file[key], h5py.Dataset)}
            _require(dict.fromkeys(present), _REQUIRED_D4RL_KEYS, path, "D4RL-layout hdf5")
            arrays = {key: np.asarray(file[key][()]) for key in D4RL_KEYS if key in present}
    except OSError as exc:
        raise DatasetError(f"{path} is not an hdf5 file: {exc}") from exc
    if "timeouts" not in arrays:
        warnings.warn(f"{path} has no 'timeouts': episodes are split at terminals and where transitions do not connect")
    return arrays


def read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """
    Read flat transitions from a numpy ``.npz`` file.

    :param path: the file, with D4RL's names (``observations``, ``actions``, ``rewards``, ``terminals``, and
        optionally ``timeouts``, ``next_observations``) or the common aliases (``obs``, ``next_obs``, ``action``,
        ``reward``, ``done``/``dones``/``terminated``, ``truncated``)
    :return: the arrays, under D4RL's names
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"No .npz file at {path}")
    try:
        with np.load(path, allow_pickle=False) as file:
            stored = {key: np.asarray(file[key]) for key in file.files}
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path} is not a numpy .npz file: {exc}") from exc
    arrays: dict[str, np.ndarray] = {}
    for key, value in stored.items():
        name = key if key in D4RL_KEYS else _NPZ_ALIASES.get(key)
        if name is not None and name not in arrays:
            arrays[name] = value
    _require(arrays, _REQUIRED_D4RL_KEYS, path, "transitions .npz")
    return arrays


def read_neorl(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """
    Read one of NeoRL's data files (``.npz`` as NeoRL downloads them, or an ``.hdf5`` with the same keys).

    NeoRL stores ``obs``, ``next_obs``, ``action``, ``reward``, ``done`` (N rows each) and ``index``: in the files,
    the end (exclusive) of every trajectory; in the dicts of ``get_dataset()``, saved with ``np.savez``, the start of
    every trajectory (a leading 0). Both are read.

    :param path: the file
    :return: the arrays under D4RL's names, plus ``episode_ends``
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"No NeoRL file at {path}")
    if str(path).endswith((".h5", ".hdf5")):
        import h5py

        with h5py.File(path, "r") as file:
            stored = {key: np.asarray(file[key][()]) for key in file.keys() if isinstance(file[key], h5py.Dataset)}
    else:
        try:
            with np.load(path, allow_pickle=False) as file:
                stored = {key: np.asarray(file[key]) for key in file.files}
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{path} is not a NeoRL .npz file: {exc}") from exc
    _require(stored, ("obs", "next_obs", "action", "reward", "done", "index"), path, "NeoRL")
    arrays = {NEORL_KEYS[key]: stored[key] for key in NEORL_KEYS}
    n = len(np.asarray(stored["reward"]).reshape(len(stored["reward"]), -1))
    index = np.asarray(stored["index"]).astype(np.int64).ravel()
    if len(index) and (np.any(np.diff(index) <= 0) or index.min() < 0 or index.max() > n):
        raise DatasetError(f"{path}: NeoRL's 'index' must increase strictly within [0, {n}]; got {index[:5]}...")
    # trajectory ends: the file's index, or the starts after the first (get_dataset's dicts)
    stops = index[1:] if len(index) and index[0] == 0 else index
    episode_ends = np.zeros(n, dtype=bool)
    episode_ends[stops[stops > 0] - 1] = True
    arrays["episode_ends"] = episode_ends
    return arrays


def read_replay_buffer(
    path: str | os.PathLike, action_space: spaces.Box | None, scaled_actions: bool = True
) -> dict[str, np.ndarray]:
    """
    Read the transitions of an SB3 replay buffer saved by ``model.save_replay_buffer(path)``, oldest first.

    Off-policy algorithms store Box actions rescaled to ``[-1, 1]``: they are mapped back to ``action_space``'s
    bounds. ``dones`` end episodes; ``timeouts`` (``handle_timeout_termination``) mark those cut by a time limit.
    Each env of a multi-env buffer gives its own episodes.

    :param path: the ``.pkl`` file
    :param action_space: the env's action space (for ``scaled_actions``)
    :param scaled_actions: whether the stored actions are rescaled to ``[-1, 1]`` (as SB3's off-policy algorithms
        store them)
    :return: the arrays under D4RL's names, plus ``episode_ends`` (the end of each env's stream)
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"No replay buffer at {path}")
    try:
        buffer = load_from_pkl(Path(path))
    except Exception as exc:
        raise DatasetError(f"{path} could not be unpickled as an SB3 replay buffer: {exc}") from exc
    if isinstance(buffer, DictReplayBuffer):
        raise DatasetError(f"{path} is a DictReplayBuffer: dict observations are not supported (flatten them first)")
    if not isinstance(buffer, ReplayBuffer):
        raise DatasetError(f"{path} holds a {type(buffer).__name__}, not an SB3 ReplayBuffer")
    size = buffer.buffer_size if buffer.full else buffer.pos
    if size == 0:
        raise DatasetError(f"The replay buffer {path} is empty")
    # oldest first: a full buffer has wrapped around at `pos`
    order = np.r_[buffer.pos : buffer.buffer_size, 0 : buffer.pos] if buffer.full else np.arange(size)

    def stream(values: np.ndarray | None) -> np.ndarray | None:
        # (buffer_size, n_envs, ...) -> each env's transitions in time order, one env after the other
        return None if values is None else np.concatenate([values[order, env] for env in range(buffer.n_envs)])

    actions = stream(buffer.actions)
    assert actions is not None
    if scaled_actions:
        if action_space is None:
            raise ValueError("The env's action space is needed to unscale the replay buffer's actions")
        low, high = action_space.low, action_space.high
        actions = low + 0.5 * (actions.reshape(len(actions), *action_space.shape) + 1.0) * (high - low)
    dones = stream(buffer.dones).astype(bool)  # type: ignore[union-attr]
    timeouts = stream(getattr(buffer, "timeouts", None))
    timeouts = np.zeros_like(dones) if timeouts is None else timeouts.astype(bool)
    episode_ends = np.zeros(len(dones), dtype=bool)
    episode_ends[np.arange(1, buffer.n_envs + 1) * size - 1] = True
    arrays = {
        "observations": stream(buffer.observations),
        "actions": actions,
        "rewards": stream(buffer.rewards),
        "terminals": dones & ~timeouts,
        "timeouts": timeouts,
        "episode_ends": episode_ends,
    }
    # optimize_memory_usage=True keeps no next observations: the following observation is used instead
    next_obs = None if buffer.optimize_memory_usage else stream(buffer.next_observations)
    if next_obs is not None:
        arrays["next_observations"] = next_obs
    return arrays  # type: ignore[return-value]


# ---------------------------------------------------------------------- importers
def _import(
    arrays: Mapping[str, np.ndarray], env: str | gym.Env, dataset_id: str, source: str, **kwargs: Any
) -> minari.MinariDataset:
    return import_arrays(
        env,
        dataset_id,
        arrays["observations"],
        arrays["actions"],
        arrays["rewards"],
        arrays["terminals"],
        arrays.get("timeouts"),
        arrays.get("next_observations"),
        episode_ends=arrays.get("episode_ends"),
        source=source,
        **kwargs,
    )


def import_d4rl(path: str | os.PathLike, env: str | gym.Env, dataset_id: str, **kwargs: Any) -> minari.MinariDataset:
    """
    Import a D4RL-layout hdf5 file (see :func:`read_d4rl`) as a Minari dataset; reference scores default to D4RL's.

    :param path: the ``.hdf5`` file
    :param env: the Gymnasium env the data pair with (``docs/datasets.md``), e.g. ``"Hopper-v5"`` for
        ``hopper-medium-v2.hdf5``
    :param dataset_id: Minari id of the new dataset
    :param kwargs: the keyword arguments of :func:`import_arrays` (``ref_min_score``, ``overwrite``...)
    :return: the new dataset
    """
    check_dataset_id(dataset_id, kwargs.get("overwrite", False))
    kwargs.setdefault("algorithm_name", "D4RL")
    return _import(read_d4rl(path), env, dataset_id, f"the D4RL-layout file {Path(path).name}", **kwargs)


def import_neorl(path: str | os.PathLike, env: str | gym.Env, dataset_id: str, **kwargs: Any) -> minari.MinariDataset:
    """
    Import one of NeoRL's data files (see :func:`read_neorl`) as a Minari dataset.

    NeoRL's MuJoCo data (``HalfCheetah-v3``, ``Hopper-v3``, ``Walker2d-v3``) include the x position: pair them with
    the v5 env made with ``env_kwargs={"exclude_current_positions_from_observation": False}``. NeoRL publishes no
    reference-score table of its own for them; the default is D4RL's for the same env (the same reward), override it
    with ``ref_min_score``/``ref_max_score``.

    :param path: the ``.npz`` (or ``.hdf5``) file, e.g. ``Hopper-v3-low-100-train.npz``
    :param env: the Gymnasium env the data pair with
    :param dataset_id: Minari id of the new dataset
    :param kwargs: the keyword arguments of :func:`import_arrays`
    :return: the new dataset
    """
    check_dataset_id(dataset_id, kwargs.get("overwrite", False))
    kwargs.setdefault("algorithm_name", "NeoRL")
    return _import(read_neorl(path), env, dataset_id, f"the NeoRL file {Path(path).name}", **kwargs)


def import_npz(path: str | os.PathLike, env: str | gym.Env, dataset_id: str, **kwargs: Any) -> minari.MinariDataset:
    """
    Import flat transitions saved with ``np.savez`` (see :func:`read_npz` for the keys) as a Minari dataset.

    :param path: the ``.npz`` file
    :param env: the Gymnasium env the data belong to
    :param dataset_id: Minari id of the new dataset
    :param kwargs: the keyword arguments of :func:`import_arrays`
    :return: the new dataset
    """
    check_dataset_id(dataset_id, kwargs.get("overwrite", False))
    return _import(read_npz(path), env, dataset_id, f"the numpy file {Path(path).name}", **kwargs)


def import_replay_buffer(
    path: str | os.PathLike, env: str | gym.Env, dataset_id: str, scaled_actions: bool = True, **kwargs: Any
) -> minari.MinariDataset:
    """
    Import an SB3 replay buffer saved with ``model.save_replay_buffer(path)`` (see :func:`read_replay_buffer`).

    :param path: the ``.pkl`` file
    :param env: the Gymnasium env the buffer was filled in
    :param dataset_id: Minari id of the new dataset
    :param scaled_actions: the stored actions are rescaled to ``[-1, 1]`` (SB3's off-policy algorithms); ``False``
        for a buffer filled with the env's actions
    :param kwargs: the keyword arguments of :func:`import_arrays`
    :return: the new dataset
    """
    check_dataset_id(dataset_id, kwargs.get("overwrite", False))
    made_env, own_env = _make_env(env, kwargs.pop("env_kwargs", None))
    try:
        action_space = made_env.action_space
        if not isinstance(action_space, spaces.Box):
            raise DatasetError(f"Imported data need Box actions; the env has {action_space}")
        arrays = read_replay_buffer(path, action_space, scaled_actions)
        kwargs.setdefault("algorithm_name", "SB3 replay buffer")
        return _import(arrays, made_env, dataset_id, f"the SB3 replay buffer {Path(path).name}", **kwargs)
    finally:
        if own_env:
            made_env.close()

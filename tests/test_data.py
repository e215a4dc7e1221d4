"""The Minari data layer: conversion to transitions and windows, float32 output, scores and validation errors."""

from __future__ import annotations

import socket
import time
import uuid

import gymnasium as gym
import minari
import numpy as np
import pytest
from gymnasium import spaces
from minari.data_collector import EpisodeBuffer

from sb3_modap.common import dataset_errors
from sb3_modap.common.data import OfflineData, d4rl_score, episodes_to_transitions, load_offline_data
from sb3_modap.common.dataset_errors import DatasetError, DatasetNotFoundError
from sb3_modap.common.dataset_lookup import check_spaces, default_dataset_id, resolve_dataset

# Minari warns about the metadata hand-made datasets leave out (no env spec, no eval env).
pytestmark = pytest.mark.filterwarnings("ignore:.*(eval_env|env_spec is None).*:UserWarning")

OBS_SPACE = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float64)
ACT_SPACE = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

# (length, terminated at the end): terminated and truncated endings, lengths 1 and more.
EPISODES = [(3, True), (1, False), (4, False), (1, True)]
# The flat layout these episodes must give, written out by hand.
EPISODE_INDEX = [0, 0, 0, 1, 2, 2, 2, 2, 3]
STEP_INDEX = [0, 1, 2, 0, 0, 1, 2, 3, 0]
EPISODE_STARTS = [0, 3, 4, 8]
TERMINATIONS = [0, 0, 1, 0, 0, 0, 0, 0, 1]
TRUNCATIONS = [0, 0, 0, 1, 0, 0, 0, 1, 0]


def _obs(episode: int, t: int) -> list[float]:
    # exactly representable in float32, distinct for every (episode, t), and not a linear function of the flat index
    return [10.0 * episode + t, -(10.0 * episode + t) - 0.5, 0.25 * t + 1000.0 * episode]


def _action(episode: int, t: int) -> list[float]:
    return [0.125 * (t + 1), -0.25 * episode]


def _reward(episode: int, t: int) -> float:
    return 100.0 * episode + t + 0.5


def hand_built_episodes(dtype: type = np.float64) -> list[dict[str, np.ndarray]]:
    """Episodes with ``T + 1`` observations for ``T`` actions, as Minari stores them."""
    episodes = []
    for e, (length, terminated) in enumerate(EPISODES):
        ends = np.zeros(length, dtype=bool)
        ends[-1] = True
        episodes.append(
            dict(
                observations=np.array([_obs(e, t) for t in range(length + 1)], dtype=dtype),
                actions=np.array([_action(e, t) for t in range(length)], dtype=dtype),
                rewards=np.array([_reward(e, t) for t in range(length)], dtype=dtype),
                terminations=ends & terminated,
                truncations=ends & (not terminated),
            )
        )
    return episodes


def unique_id(tag: str) -> str:
    return f"test-data/{tag}-{uuid.uuid4().hex[:8]}/data-v0"


def make_dataset(
    tag: str,
    episodes: list[dict[str, np.ndarray]] | None = None,
    observation_space: spaces.Space = OBS_SPACE,
    action_space: spaces.Space = ACT_SPACE,
    **kwargs,
) -> minari.MinariDataset:
    """A Minari dataset with a unique id, made from full-array episode buffers (no env, no jax)."""
    episodes = hand_built_episodes() if episodes is None else episodes
    buffers = [
        EpisodeBuffer(
            id=i,
            observations=ep["observations"],
            actions=ep["actions"],
            rewards=list(ep["rewards"]),
            terminations=list(ep["terminations"]),
            truncations=list(ep["truncations"]),
            infos={},
        )
        for i, ep in enumerate(episodes)
    ]
    return minari.create_dataset_from_buffers(
        unique_id(tag),
        buffers,
        observation_space=observation_space,
        action_space=action_space,
        algorithm_name="hand-built",
        author="sb3-modap tests",
        author_email="tests@example.com",
        code_permalink="none",
        description="hand-built episodes for the data-layer tests",
        **kwargs,
    )


def expected_transitions() -> dict[str, np.ndarray]:
    """The transitions of :func:`hand_built_episodes`, built step by step."""
    out: dict[str, list] = {k: [] for k in ("observations", "next_observations", "actions", "rewards")}
    for e, (length, _) in enumerate(EPISODES):
        for t in range(length):
            out["observations"].append(_obs(e, t))
            out["next_observations"].append(_obs(e, t + 1))
            out["actions"].append(_action(e, t))
            out["rewards"].append(_reward(e, t))
    return {k: np.array(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def hand_built_data() -> OfflineData:
    return load_offline_data(make_dataset("hand-built"), OBS_SPACE, ACT_SPACE)


# ---------------------------------------------------------------------------------------------------- conversion
def test_episodes_to_transitions_matches_hand_built() -> None:
    flat = episodes_to_transitions(hand_built_episodes())
    expected = expected_transitions()
    for key, value in expected.items():
        np.testing.assert_array_equal(flat[key], value, err_msg=key)
    np.testing.assert_array_equal(flat["episode_index"], EPISODE_INDEX)
    np.testing.assert_array_equal(flat["step_index"], STEP_INDEX)
    np.testing.assert_array_equal(flat["episode_starts"], EPISODE_STARTS)
    np.testing.assert_array_equal(flat["episode_lengths"], [length for length, _ in EPISODES])
    np.testing.assert_array_equal(flat["terminations"], np.array(TERMINATIONS, dtype=bool))
    np.testing.assert_array_equal(flat["truncations"], np.array(TRUNCATIONS, dtype=bool))
    assert flat["terminations"].dtype == bool and flat["truncations"].dtype == bool


def test_load_offline_data_matches_hand_built(hand_built_data: OfflineData) -> None:
    data = hand_built_data
    expected = expected_transitions()
    assert data.n_transitions == 9 and data.n_episodes == 4
    for key, value in expected.items():
        np.testing.assert_array_equal(getattr(data, key), value.astype(np.float32), err_msg=key)
    np.testing.assert_array_equal(data.episode_index, EPISODE_INDEX)
    np.testing.assert_array_equal(data.step_index, STEP_INDEX)
    np.testing.assert_array_equal(data.episode_starts, EPISODE_STARTS)
    np.testing.assert_array_equal(data.episode_lengths, [length for length, _ in EPISODES])
    np.testing.assert_array_equal(data.terminations, np.array(TERMINATIONS, dtype=bool))
    np.testing.assert_array_equal(data.truncations, np.array(TRUNCATIONS, dtype=bool))
    # the next observation of a step is the observation of the next step inside an episode, never across episodes
    same_episode = data.episode_index[1:] == data.episode_index[:-1]
    np.testing.assert_array_equal(data.next_observations[:-1][same_episode], data.observations[1:][same_episode])
    assert not np.any(np.all(data.next_observations[:-1][~same_episode] == data.observations[1:][~same_episode], axis=1))
    assert data.dataset_id is not None and data.dataset_id.startswith("test-data/hand-built-")


def test_float64_data_come_out_float32_equal_in_value(hand_built_data: OfflineData) -> None:
    source = episodes_to_transitions(hand_built_episodes(np.float64))
    assert source["observations"].dtype == np.float64
    for key in ("observations", "actions", "rewards", "next_observations"):
        value = getattr(hand_built_data, key)
        assert value.dtype == np.float32, key
        # the hand-built values are exact in float32: the conversion must not change them
        np.testing.assert_array_equal(value.astype(np.float64), source[key], err_msg=key)


def test_float64_conversion_rounds_like_numpy() -> None:
    rng = np.random.default_rng(0)
    episode = dict(
        observations=rng.normal(size=(6, 3)) * 1e3,
        actions=rng.uniform(-1, 1, size=(5, 2)),
        rewards=rng.normal(size=5),
        terminations=np.array([0, 0, 0, 0, 1], dtype=bool),
        truncations=np.zeros(5, dtype=bool),
    )
    space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)
    data = load_offline_data(make_dataset("float64", [episode], action_space=space))
    np.testing.assert_array_equal(data.observations, episode["observations"][:-1].astype(np.float32))
    np.testing.assert_array_equal(data.next_observations, episode["observations"][1:].astype(np.float32))
    np.testing.assert_array_equal(data.actions, episode["actions"].astype(np.float32))
    np.testing.assert_array_equal(data.rewards, episode["rewards"].astype(np.float32))
    dtypes = {data.observations.dtype, data.actions.dtype, data.rewards.dtype, data.next_observations.dtype}
    assert dtypes == {np.dtype(np.float32)}


def test_previous_actions_zero_at_episode_starts(hand_built_data: OfflineData) -> None:
    prev = hand_built_data.previous_actions
    assert prev.shape == hand_built_data.actions.shape and prev.dtype == np.float32
    expected = np.array([_action(e, t - 1) if t > 0 else [0.0, 0.0] for e, t in zip(EPISODE_INDEX, STEP_INDEX, strict=True)])
    np.testing.assert_array_equal(prev, expected)
    np.testing.assert_array_equal(prev[np.array(STEP_INDEX) == 0], 0.0)


# Windows of length 3 starting at every transition of the hand-built set: flat indices and validity masks.
WINDOW_INDICES = [[0, 1, 2], [1, 2, 2], [2, 2, 2], [3, 3, 3], [4, 5, 6], [5, 6, 7], [6, 7, 7], [7, 7, 7], [8, 8, 8]]
WINDOW_MASKS = [[1, 1, 1], [1, 1, 0], [1, 0, 0], [1, 0, 0], [1, 1, 1], [1, 1, 1], [1, 1, 0], [1, 0, 0], [1, 0, 0]]


def test_window_indices_and_masks(hand_built_data: OfflineData) -> None:
    indices, mask = hand_built_data.window_indices(np.arange(9), 3)
    assert indices.shape == mask.shape == (9, 3) and mask.dtype == bool
    np.testing.assert_array_equal(indices, WINDOW_INDICES)
    np.testing.assert_array_equal(mask, np.array(WINDOW_MASKS, dtype=bool))
    # a subset of starts, in any order, gives the same rows
    indices, mask = hand_built_data.window_indices(np.array([6, 0, 3]), 3)
    np.testing.assert_array_equal(indices, np.array(WINDOW_INDICES)[[6, 0, 3]])
    np.testing.assert_array_equal(mask, np.array(WINDOW_MASKS, dtype=bool)[[6, 0, 3]])


def test_windows_values_and_masks(hand_built_data: OfflineData) -> None:
    data = hand_built_data
    windows = data.windows(3)
    np.testing.assert_array_equal(windows["starts"], np.arange(9))
    np.testing.assert_array_equal(windows["mask"], np.array(WINDOW_MASKS, dtype=bool))
    index = np.array(WINDOW_INDICES)
    for key in ("observations", "actions", "rewards", "next_observations", "terminations", "truncations"):
        assert windows[key].shape == (9, 3, *getattr(data, key).shape[1:]), key
        np.testing.assert_array_equal(windows[key], getattr(data, key)[index], err_msg=key)
    mask = windows["mask"]
    # every episode end is the last valid step of the windows that reach it: nothing valid after a termination
    ends = windows["terminations"] | windows["truncations"]
    last_valid = mask.sum(1) - 1
    reaches_end = mask.sum(1) < 3
    assert ends[reaches_end, last_valid[reaches_end]].all()
    for row in range(9):
        first_end = np.flatnonzero(ends[row])
        if len(first_end):
            assert not mask[row, first_end[0] + 1 :].any()
    # the window starting at ep 0 step 1 ends with the termination at its second step
    np.testing.assert_array_equal(windows["terminations"][1], [False, True, True])
    np.testing.assert_array_equal(windows["mask"][1], [True, True, False])


def test_windows_stride(hand_built_data: OfflineData) -> None:
    windows = hand_built_data.windows(2, stride=2)
    starts = np.flatnonzero(np.array(STEP_INDEX) % 2 == 0)
    np.testing.assert_array_equal(windows["starts"], starts)  # [0, 2, 3, 4, 6, 8]
    np.testing.assert_array_equal(windows["mask"], np.array(WINDOW_MASKS, dtype=bool)[starts, :2])
    np.testing.assert_array_equal(windows["observations"], hand_built_data.observations[np.array(WINDOW_INDICES)[starts, :2]])


# ---------------------------------------------------------------------------------------------------- scores, defaults
def test_normalized_score_matches_minari() -> None:
    # Minari records reference scores only for datasets with an env spec
    env = gym.make("Pendulum-v1")
    episodes = hand_built_episodes(np.float32)
    for ep in episodes:
        ep["actions"] = ep["actions"][:, :1]
    dataset = make_dataset(
        "scores",
        episodes,
        observation_space=env.observation_space,
        action_space=env.action_space,
        env="Pendulum-v1",
        ref_min_score=-20.272305,
        ref_max_score=3234.3,
    )
    data = load_offline_data(dataset)
    assert data.ref_min_score == pytest.approx(-20.272305) and data.ref_max_score == pytest.approx(3234.3)
    returns = np.array([-20.272305, 0.0, 1000.0, 3234.3, 5000.0])
    np.testing.assert_allclose(data.normalized_score(returns), minari.get_normalized_score(dataset, returns) * 100, rtol=1e-12)
    np.testing.assert_allclose(data.normalized_score(returns)[[0, 3]], [0.0, 100.0], atol=1e-9)
    assert float(data.normalized_score(1000.0)) == pytest.approx(float(minari.get_normalized_score(dataset, 1000.0)) * 100)


def test_normalized_score_none_without_references(hand_built_data: OfflineData) -> None:
    assert hand_built_data.ref_min_score is None and hand_built_data.ref_max_score is None
    assert hand_built_data.normalized_score(123.0) is None
    assert hand_built_data.normalized_score(np.array([1.0, 2.0])) is None
    assert d4rl_score(1.0, None, 10.0) is None and d4rl_score(1.0, 0.0, None) is None
    assert d4rl_score(5.0, 0.0, 10.0) == pytest.approx(50.0)


@pytest.mark.parametrize(
    "env_id, expected",
    [
        ("Hopper-v5", "mujoco/hopper/medium-v0"),
        ("Hopper-v4", "mujoco/hopper/medium-v0"),
        ("HalfCheetah-v5", "mujoco/halfcheetah/medium-v0"),
        ("Walker2d-v5", "mujoco/walker2d/medium-v0"),
        ("Ant-v5", "mujoco/ant/medium-v0"),
        ("Humanoid-v5", "mujoco/humanoid/medium-v0"),
        ("InvertedPendulum-v5", "mujoco/invertedpendulum/medium-v0"),
        ("Pendulum-v1", "sb3-modap/pendulum/medium-v0"),
        ("CartPole-v1", None),
        ("MountainCarContinuous-v0", None),
    ],
)
def test_default_dataset_id(env_id: str, expected: str | None) -> None:
    assert default_dataset_id(env_id) == expected


# ---------------------------------------------------------------------------------------------------- validation errors
def _no_network(*args, **kwargs):
    raise AssertionError("the data layer opened a network connection while offline")


def test_unknown_dataset_id_is_clear_and_fast(monkeypatch: pytest.MonkeyPatch) -> None:
    local = make_dataset("local")  # so that the message has a local dataset to list
    monkeypatch.delenv("SB3_MODAP_OFFLINE", raising=False)
    unknown = "nobody/does-not-exist-v0"
    start = time.perf_counter()
    with pytest.raises(DatasetNotFoundError) as info:
        resolve_dataset(unknown, timeout=2.0)
    elapsed = time.perf_counter() - start
    message = str(info.value)
    assert unknown in message
    assert local.spec.dataset_id in message, "the message must list the local datasets"
    assert "python -m sb3_modap.collect" in message, "the message must give the command that makes a dataset"
    assert elapsed < 10.0, f"an unknown id took {elapsed:.1f} s to fail"
    assert isinstance(info.value, DatasetError) and isinstance(info.value, FileNotFoundError)


def test_unknown_dataset_id_offline_env_var(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SB3_MODAP_OFFLINE", "1")
    monkeypatch.setattr(socket, "create_connection", _no_network)
    monkeypatch.setattr(minari, "download_dataset", _no_network)
    start = time.perf_counter()
    with pytest.raises(DatasetNotFoundError) as info:
        resolve_dataset("nobody/offline-v0")
    assert time.perf_counter() - start < 10.0
    message = str(info.value)
    assert "nobody/offline-v0" in message and "python -m sb3_modap.collect" in message and "Local datasets" in message


def test_unreachable_remote_gives_up_after_timeout(monkeypatch: pytest.MonkeyPatch) -> None:
    """A remote that does not answer: the probe's timeout bounds the wait, and Minari's download is not tried."""
    monkeypatch.delenv("SB3_MODAP_OFFLINE", raising=False)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    timeouts = []

    def hanging_connection(address, timeout=None, *args, **kwargs):
        timeouts.append(timeout)
        time.sleep(min(timeout, 0.5))
        raise TimeoutError("timed out")

    monkeypatch.setattr(socket, "create_connection", hanging_connection)
    monkeypatch.setattr(minari, "download_dataset", _no_network)
    with pytest.raises(DatasetNotFoundError, match="did not answer") as info:
        resolve_dataset("nobody/unreachable-v0", timeout=0.5)
    assert timeouts == [0.5]
    assert "nobody/unreachable-v0" in str(info.value)


def test_no_download_and_malformed_ids(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(socket, "create_connection", _no_network)
    with pytest.raises(DatasetNotFoundError, match="not in the local Minari store") as info:
        resolve_dataset("nobody/local-only-v0", download=False)
    assert "nobody/local-only-v0" in str(info.value)
    with pytest.raises(DatasetNotFoundError, match="not a valid Minari dataset id") as info:
        resolve_dataset("no version here")
    assert "no version here" in str(info.value)
    with pytest.raises(TypeError, match="Minari dataset id"):
        resolve_dataset(42)  # type: ignore[arg-type]


def test_resolve_accepts_dataset_and_local_id(hand_built_data: OfflineData) -> None:
    dataset = minari.load_dataset(hand_built_data.dataset_id)
    assert resolve_dataset(dataset) is dataset
    assert resolve_dataset(hand_built_data.dataset_id).spec.dataset_id == hand_built_data.dataset_id


def test_observation_shape_mismatch_names_both_spaces() -> None:
    dataset = make_dataset("obs-shape")
    env_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
    with pytest.raises(DatasetError) as info:
        load_offline_data(dataset, env_space, ACT_SPACE)
    message = str(info.value)
    assert "observation" in message and str(env_space) in message and str(dataset.observation_space) in message
    assert "(4,)" in message and "(3,)" in message and dataset.spec.dataset_id in message


def test_action_shape_mismatch_names_both_spaces() -> None:
    dataset = make_dataset("act-shape")
    env_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    with pytest.raises(DatasetError) as info:
        check_spaces(dataset, OBS_SPACE, env_space)
    message = str(info.value)
    assert "action" in message and str(env_space) in message and str(dataset.action_space) in message
    assert "(1,)" in message and "(2,)" in message


def test_real_env_mismatch_names_the_env_spaces() -> None:
    env = gym.make("MountainCarContinuous-v0")  # obs (2,), act (1,): neither matches
    with pytest.raises(DatasetError, match="observation") as info:
        load_offline_data(make_dataset("mountaincar"), env.observation_space, env.action_space)
    assert str(env.observation_space) in str(info.value)


def test_action_bounds_mismatch() -> None:
    dataset = make_dataset("act-bounds")
    with pytest.raises(DatasetError, match="action bounds"):
        check_spaces(dataset, OBS_SPACE, spaces.Box(-2.0, 2.0, shape=(2,), dtype=np.float32))


def test_discrete_env_action_space() -> None:
    dataset = make_dataset("discrete-env")
    with pytest.raises(DatasetError) as info:
        load_offline_data(dataset, OBS_SPACE, spaces.Discrete(3))
    message = str(info.value)
    assert "Box" in message and "Discrete" in message


def test_discrete_dataset_action_space() -> None:
    episodes = hand_built_episodes()
    for ep in episodes:
        ep["actions"] = np.arange(len(ep["rewards"])) % 3
    dataset = make_dataset("discrete-data", episodes, action_space=spaces.Discrete(3))
    with pytest.raises(DatasetError, match="Box") as info:
        load_offline_data(dataset)
    assert "Discrete" in str(info.value) and dataset.spec.dataset_id in str(info.value)
    with pytest.raises(DatasetError, match="Discrete"):
        check_spaces(dataset, OBS_SPACE, ACT_SPACE)


@pytest.mark.parametrize(
    "key, episode, index, bad, expected_field, expected_step",
    [
        ("observations", 2, 2, np.nan, "observations", 2),  # seen first as the observation of step 2
        ("observations", 0, 3, np.inf, "next_observations", 2),  # the last observation: only a next observation
        ("rewards", 2, 1, np.inf, "rewards", 1),
        ("rewards", 1, 0, np.nan, "rewards", 0),
        ("actions", 3, 0, -np.inf, "actions", 0),
    ],
)
def test_non_finite_values_name_episode_and_step(key, episode, index, bad, expected_field, expected_step) -> None:
    episodes = hand_built_episodes()
    if key == "observations":
        episodes[episode][key][index, 1] = bad
    elif key == "actions":
        episodes[episode][key][index, 0] = bad
    else:
        episodes[episode][key][index] = bad
    dataset = make_dataset(f"nonfinite-{key}", episodes, action_space=spaces.Box(-1.0, 1.0, (2,), np.float64))
    with pytest.raises(DatasetError) as info:
        load_offline_data(dataset)
    message = str(info.value)
    assert f"non-finite {expected_field}" in message
    assert f"episode {episode} " in message and f"step {expected_step}." in message
    assert "NaN or inf" in message


def test_empty_dataset() -> None:
    try:
        dataset = make_dataset("empty", [])
    except Exception as exc:  # pragma: no cover - depends on the Minari version
        pytest.skip(f"this Minari version cannot create an empty dataset ({exc})")
    assert dataset.total_episodes == 0
    with pytest.raises(DatasetError, match="empty") as info:
        load_offline_data(dataset, OBS_SPACE, ACT_SPACE)
    assert dataset.spec.dataset_id in str(info.value)


def test_dict_observation_space() -> None:
    obs_space = spaces.Dict({"position": spaces.Box(-1, 1, (2,), np.float32), "velocity": spaces.Box(-1, 1, (1,), np.float32)})
    length = 3
    episode = dict(
        observations={"position": np.zeros((length + 1, 2), np.float32), "velocity": np.zeros((length + 1, 1), np.float32)},
        actions=np.zeros((length, 2), np.float32),
        rewards=np.zeros(length),
        terminations=np.zeros(length, dtype=bool),
        truncations=np.array([False, False, True]),
    )
    dataset = make_dataset("dict-obs", [episode], observation_space=obs_space)
    with pytest.raises(DatasetError) as info:
        load_offline_data(dataset, obs_space, ACT_SPACE)
    message = str(info.value)
    assert "Box" in message and "Dict" in message and "FlattenObservation" in message
    with pytest.raises(DatasetError, match="dict observations"):
        load_offline_data(dataset)


def test_module_exports_errors() -> None:
    assert issubclass(dataset_errors.DatasetNotFoundError, dataset_errors.DatasetError)
    assert issubclass(dataset_errors.DatasetError, ValueError)

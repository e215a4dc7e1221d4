"""Importers of data that is not on Minari: D4RL-layout hdf5, NeoRL files, numpy arrays, SB3 replay buffers."""

import uuid

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
from stable_baselines3 import SAC
from test_modap import TINY as MODAP_TINY
from test_zoo import TINY, run_module

from sb3_modap import MoDAP
from sb3_modap.collect import main
from sb3_modap.common.d4rl import D4RL_REFERENCE_SCORES
from sb3_modap.common.dataset_errors import DatasetError
from sb3_modap.datasets.importers import (
    episodes_from_transitions,
    import_arrays,
    import_d4rl,
    import_neorl,
    import_npz,
    import_replay_buffer,
)


def new_id(name: str) -> str:
    return f"test/{name}/import{uuid.uuid4().hex[:8]}-v0"


def transitions(env_id: str, n_steps: int, max_episode_steps: int, seed: int = 0, **env_kwargs) -> dict:
    """Random-action transitions in D4RL's flat layout, with terminals, timeouts and next observations."""
    env = gym.make(env_id, max_episode_steps=max_episode_steps, **env_kwargs)
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    data: dict[str, list] = {
        key: [] for key in ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")
    }
    obs, _ = env.reset(seed=seed)
    for _ in range(n_steps):
        action = rng.uniform(low, high).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(data, (obs, action, reward, terminated, truncated and not terminated, next_obs), strict=True):
            data[key].append(value)
        obs = env.reset()[0] if terminated or truncated else next_obs
    arrays = {key: np.asarray(value) for key, value in data.items()}
    arrays["observations"] = arrays["observations"].astype(np.float32)  # as D4RL stores them
    arrays["next_observations"] = arrays["next_observations"].astype(np.float32)
    return arrays


def write_hdf5(path, arrays: dict, drop: tuple = ()) -> None:
    with h5py.File(path, "w") as file:
        for key, value in arrays.items():
            if key not in drop:
                file.create_dataset(key, data=value)
        file.create_group("infos").create_dataset("qpos", data=np.zeros((len(arrays["observations"]), 3)))


def episode_ends(arrays: dict) -> np.ndarray:
    ends = np.flatnonzero(arrays["terminals"] | arrays["timeouts"])
    return ends if ends[-1] == len(arrays["rewards"]) - 1 else np.append(ends, len(arrays["rewards"]) - 1)


@pytest.fixture(scope="module")
def hopper() -> dict:
    return transitions("Hopper-v5", 600, max_episode_steps=40)


def test_d4rl_file_is_split_at_terminals_and_timeouts(tmp_path, hopper):
    assert hopper["terminals"].any() and hopper["timeouts"].any()
    path = tmp_path / "hopper-random-v2.hdf5"
    write_hdf5(path, hopper)
    dataset_id = new_id("hopper")
    dataset = import_d4rl(path, "Hopper-v5", dataset_id)
    assert minari.load_dataset(dataset_id).total_steps == 600
    episodes = list(dataset.iterate_episodes())
    ends = episode_ends(hopper)
    assert len(episodes) == len(ends)
    start = 0
    for episode, end in zip(episodes, ends, strict=True):
        np.testing.assert_allclose(episode.observations[:-1], hopper["observations"][start : end + 1], rtol=1e-6)
        np.testing.assert_allclose(episode.observations[-1], hopper["next_observations"][end], rtol=1e-6)
        np.testing.assert_allclose(episode.actions, hopper["actions"][start : end + 1])
        assert episode.terminations[-1] == hopper["terminals"][end]
        assert episode.truncations[-1] == (not hopper["terminals"][end])
        assert not (episode.terminations[:-1] | episode.truncations[:-1]).any()
        start = end + 1
    metadata = dataset.storage.metadata
    assert (metadata["ref_min_score"], metadata["ref_max_score"]) == D4RL_REFERENCE_SCORES["Hopper"]
    assert dataset.spec.env_spec.id == "Hopper-v5"
    assert "hopper-random-v2.hdf5" in metadata["description"]


def test_d4rl_file_without_next_observations_drops_final_transitions(tmp_path, hopper):
    path = tmp_path / "old.hdf5"
    write_hdf5(path, hopper, drop=("next_observations",))
    with pytest.warns(UserWarning, match="dropped"):
        dataset = import_d4rl(path, "Hopper-v5", new_id("hopper"), ref_min_score=0.0, ref_max_score=1.0)
    n_episodes = len(episode_ends(hopper))
    assert dataset.total_steps == 600 - n_episodes
    assert dataset.storage.metadata["ref_max_score"] == 1.0
    episode = next(iter(dataset.iterate_episodes()))
    # the kept last transition's next observation is the following one of the data
    np.testing.assert_allclose(episode.observations[-1], hopper["observations"][len(episode)], rtol=1e-6)
    assert episode.truncations[-1] and not episode.terminations.any()


def test_gaps_between_transitions_split_episodes(hopper):
    n = 80
    shuffled = {key: value[:n][::-1].copy() for key, value in hopper.items()}
    episodes, counts = episodes_from_transitions(
        shuffled["observations"], shuffled["actions"], shuffled["rewards"], shuffled["terminals"],
        shuffled["timeouts"], shuffled["next_observations"],
    )  # fmt: skip
    # no transition connects to the next: each is an episode of its own
    assert len(episodes) == n and counts["gaps"] > 0
    assert sum(len(episode.rewards) for episode in episodes) == n


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda a: a.pop("rewards"), "lacks 'rewards'"),
        (lambda a: a.update(actions=a["actions"][:-3]), "different lengths"),
        (lambda a: a["observations"].__setitem__((7, 2), np.nan), "non-finite .* index 7"),
        (lambda a: a["rewards"].__setitem__(11, np.inf), "`rewards` has non-finite"),
    ],
)
def test_bad_d4rl_files(tmp_path, hopper, change, match):
    arrays = {key: value.copy() for key, value in hopper.items()}
    change(arrays)
    path = tmp_path / "bad.hdf5"
    write_hdf5(path, arrays)
    with pytest.raises(DatasetError, match=match):
        import_d4rl(path, "Hopper-v5", new_id("hopper"))


def test_env_whose_spaces_differ(tmp_path, hopper):
    path = tmp_path / "hopper.hdf5"
    write_hdf5(path, hopper)
    with pytest.raises(DatasetError, match=r"shape \(11,\) .* Walker2d-v5.* shape \(17,\)"):
        import_d4rl(path, "Walker2d-v5", new_id("walker2d"))
    with pytest.raises(DatasetError, match="not an hdf5 file"):
        (tmp_path / "text.hdf5").write_text("hello")
        import_d4rl(tmp_path / "text.hdf5", "Hopper-v5", new_id("hopper"))
    with pytest.raises(FileNotFoundError):
        import_d4rl(tmp_path / "missing.hdf5", "Hopper-v5", new_id("hopper"))


def test_neorl_file(tmp_path):
    # NeoRL's MuJoCo data hold the x position (exclude_current_positions_from_observation=False), shapes (N, 1)
    arrays = transitions("Hopper-v5", 300, max_episode_steps=30, exclude_current_positions_from_observation=False)
    ends = episode_ends(arrays) + 1
    neorl = {
        "obs": arrays["observations"],
        "next_obs": arrays["next_observations"],
        "action": arrays["actions"],
        "reward": arrays["rewards"][:, None],
        "done": arrays["terminals"][:, None],
        "index": ends,  # the files hold the end of each trajectory
    }
    path = tmp_path / "Hopper-v3-low-10-train.npz"
    np.savez(path, **neorl)
    # without the env kwarg, the error says what to do
    with pytest.raises(DatasetError, match="exclude_current_positions_from_observation"):
        import_neorl(path, "Hopper-v5", new_id("hopper"))
    kwargs = {"exclude_current_positions_from_observation": False}
    dataset = import_neorl(path, "Hopper-v5", new_id("hopper"), env_kwargs=kwargs)
    assert dataset.total_steps == 300 and dataset.total_episodes == len(ends)
    assert dataset.spec.env_spec.kwargs["exclude_current_positions_from_observation"] is False
    assert dataset.observation_space.shape == (12,)
    # get_dataset()'s dicts hold the start of each trajectory instead
    np.savez(path, **{**neorl, "index": np.concatenate([[0], ends[:-1]])})
    again = import_neorl(path, "Hopper-v5", new_id("hopper"), env_kwargs=kwargs)
    assert [len(e) for e in again.iterate_episodes()] == [len(e) for e in dataset.iterate_episodes()]
    np.savez(path, **{key: value for key, value in neorl.items() if key != "index"})
    with pytest.raises(DatasetError, match="lacks 'index'"):
        import_neorl(path, "Hopper-v5", new_id("hopper"), env_kwargs=kwargs)


def test_npz_and_arrays(tmp_path):
    arrays = transitions("Pendulum-v1", 200, max_episode_steps=50)
    path = tmp_path / "pendulum.npz"
    np.savez(path, obs=arrays["observations"], action=arrays["actions"], reward=arrays["rewards"],
             terminated=arrays["terminals"], truncated=arrays["timeouts"], next_obs=arrays["next_observations"])  # fmt: skip
    dataset = import_npz(path, "Pendulum-v1", new_id("pendulum"), ref_min_score=-1500.0, ref_max_score=-150.0)
    assert dataset.total_episodes == 4 and dataset.total_steps == 200
    # Python arrays: no reference scores known for Pendulum, none given
    dataset = import_arrays("Pendulum-v1", new_id("pendulum"), **arrays)
    assert "ref_min_score" not in dataset.storage.metadata
    with pytest.raises(DatasetError, match=r"actions have shape \(2,\)"):
        import_arrays("Pendulum-v1", new_id("pendulum"), **{**arrays, "actions": np.zeros((200, 2))})


def test_replay_buffer(tmp_path):
    env = gym.make("Pendulum-v1", max_episode_steps=40)
    model = SAC("MlpPolicy", env, buffer_size=150, learning_starts=500, seed=0)
    model.learn(200)  # wraps around the buffer: the oldest transition is at `pos`
    path = tmp_path / "buffer.pkl"
    model.save_replay_buffer(path)
    dataset = import_replay_buffer(path, "Pendulum-v1", new_id("pendulum"))
    assert dataset.total_steps == 150
    buffer = model.replay_buffer
    order = np.r_[buffer.pos : 150, 0 : buffer.pos]
    actions = np.concatenate([episode.actions for episode in dataset.iterate_episodes()])
    # stored in [-1, 1], imported in the env's units ([-2, 2])
    np.testing.assert_allclose(actions, 2.0 * buffer.actions[order, 0], rtol=1e-5)
    assert np.abs(actions).max() > 1.0
    lengths = [len(episode) for episode in dataset.iterate_episodes()]
    assert lengths[1:-1] == [40] * (len(lengths) - 2)


def test_cli_import_trains_with_modap_and_the_zoo(tmp_path, capsys):
    """A D4RL-layout file made here trains through MoDAP(...) and through the zoo."""
    arrays = transitions("Pendulum-v1", 1000, max_episode_steps=100)
    path = tmp_path / "pendulum-v2.hdf5"
    write_hdf5(path, arrays)
    dataset_id = new_id("pendulum")
    main(["--from-d4rl", str(path), "--env", "Pendulum-v1", "--dataset-id", dataset_id,
          "--ref-min-score", "-1500", "--ref-max-score", "-150"])  # fmt: skip
    assert f"wrote the Minari dataset {dataset_id}: 10 episodes, 1000 steps" in capsys.readouterr().out
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset_id, **MODAP_TINY)
    model.learn(40)
    assert model.num_timesteps == 40 and model.normalized_score(-150.0) == pytest.approx(100.0)
    # with the offline evaluation as a zoo callback
    callback = "callback:[{'sb3_modap.common.callbacks.OfflineEvalCallback': dict(eval_freq=20, n_starts=4, horizon=5)}]"
    stdout = run_module(
        "sb3_modap.train",
        *("--algo", "modap", "--env", "Pendulum-v1", "-f", "logs", "-n", "40", "--eval-freq", "-1", *TINY),
        f"dataset:'{dataset_id}'",
        callback,
        cwd=tmp_path,
    )
    assert stdout.count("| offline_eval/") == 2 and "model_return" in stdout
    assert MoDAP.load(tmp_path / "logs" / "modap" / "Pendulum-v1_1" / "Pendulum-v1.zip").dataset_id == dataset_id


def test_cli_errors(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--from-d4rl", str(tmp_path / "x.hdf5"), "--env", "Hopper-v5"])
    assert "needs --env and --dataset-id" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--from-npz", str(tmp_path / "x.npz"), "--env", "Hopper-v5", "--dataset-id", new_id("hopper")])
    assert "No .npz file" in capsys.readouterr().err

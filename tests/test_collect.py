import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch as th
from sb3_contrib import RecurrentPPO
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.save_util import load_from_pkl

from sb3_modap.collect import main
from sb3_modap.common.embedded import (
    EMBEDDED_BEHAVIOUR_RETURNS,
    EMBEDDED_DATASETS,
    EMBEDDED_RECIPES,
    embedded_dataset_path,
    ensure_embedded_dataset,
)
from sb3_modap.datasets import (
    D4RL_REFERENCE_SCORES,
    collect_dataset,
    d4rl_recipe,
    evaluate_returns,
    load_sb3_model,
    recipe,
    reference_scores,
)
from sb3_modap.datasets.episodes import replay_buffer_episodes
from sb3_modap.datasets.recipe import _choose_medium

REPO_ROOT = Path(__file__).resolve().parents[1]


def check_episodes(dataset: minari.MinariDataset, n_steps: int) -> list:
    episodes = list(dataset.iterate_episodes())
    assert dataset.total_steps == n_steps
    assert dataset.total_episodes == len(episodes)
    assert sum(len(episode) for episode in episodes) == n_steps
    for episode in episodes:
        assert len(episode.observations) == len(episode) + 1
        assert len(episode.actions) == len(episode.rewards) == len(episode)
        done = np.logical_or(episode.terminations, episode.truncations)
        # Episodes end at their first termination or truncation, the last one included (cut by the budget).
        assert done[-1] and not done[:-1].any()
    return episodes


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "InvertedPendulum-v5"])
def test_random_dataset(env_id):
    n_steps = 1100
    dataset_id = f"test/{env_id.lower()}/random-v0"
    collect_dataset(env_id, "random", n_steps, dataset_id, seed=3)
    dataset = minari.load_dataset(dataset_id)
    env = gym.make(env_id)
    assert dataset.observation_space == env.observation_space
    assert dataset.action_space == env.action_space
    assert dataset.spec.env_spec.id == env_id
    assert dataset.storage.metadata["algorithm_name"] == "uniform-random"
    assert "ref_min_score" not in dataset.storage.metadata
    episodes = check_episodes(dataset, n_steps)
    assert episodes[0].observations.dtype == env.observation_space.dtype
    if env_id == "Pendulum-v1":
        assert [len(e) for e in episodes] == [200] * 5 + [100]
        assert all(e.truncations[-1] for e in episodes)
    else:
        assert sum(bool(e.terminations[-1]) for e in episodes) >= len(episodes) - 1
    # Replaying the actions from the recorded reset seed gives back the recorded observations and rewards.
    episode = episodes[1]
    obs, _ = env.reset(seed=int(episode.id) + 3)
    np.testing.assert_array_equal(obs, episode.observations[0])
    for t, action in enumerate(episode.actions):
        obs, reward, *_ = env.step(action)
        np.testing.assert_allclose(obs, episode.observations[t + 1])
        assert reward == pytest.approx(episode.rewards[t])


def test_reference_scores():
    assert reference_scores("Hopper-v4") == reference_scores("Hopper-v5") == D4RL_REFERENCE_SCORES["Hopper"]
    assert reference_scores("Pendulum-v1") is None
    dataset = collect_dataset("Hopper-v5", "random", 30, "test/hopper/random-v0")
    assert dataset.storage.metadata["ref_min_score"] == pytest.approx(-20.272305)
    assert dataset.storage.metadata["ref_max_score"] == pytest.approx(3234.3)
    assert dataset.storage.metadata["dataset_id"] == "test/hopper/random-v0"
    assert np.asarray(next(dataset.iterate_episodes()).observations).dtype == np.float64
    given = collect_dataset("Pendulum-v1", "random", 10, "test/pendulum/refs-v0", ref_min_score=-1.0, ref_max_score=2.0)
    assert (given.storage.metadata["ref_min_score"], given.storage.metadata["ref_max_score"]) == (-1.0, 2.0)
    with pytest.raises(ValueError, match="both"):
        collect_dataset("Pendulum-v1", "random", 10, "test/pendulum/refs-v1", ref_max_score=2.0)


@pytest.fixture(scope="module")
def sac_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("models") / "sac.zip"
    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8]), seed=0).save(path)
    return path


def test_saved_model_policy(sac_path):
    model = SAC.load(sac_path)
    det = collect_dataset("Pendulum-v1", str(sac_path), 300, "test/pendulum/sac-det-v0", deterministic=True)
    assert det.storage.metadata["algorithm_name"] == "SAC"
    for episode in check_episodes(det, 300):
        expected, _ = model.predict(episode.observations[:-1], deterministic=True)
        np.testing.assert_allclose(episode.actions, expected, atol=1e-6)

    stochastic = [
        collect_dataset("Pendulum-v1", sac_path, 300, f"test/pendulum/sac-sto-v{i}", seed=seed)
        for i, seed in enumerate((1, 1, 2))
    ]
    actions = [np.concatenate([e.actions for e in d.iterate_episodes()]) for d in stochastic]
    np.testing.assert_array_equal(actions[0], actions[1])
    assert not np.allclose(actions[0], actions[2])
    first = next(stochastic[0].iterate_episodes())
    expected, _ = model.predict(first.observations[:-1], deterministic=True)
    assert not np.allclose(first.actions, expected)
    assert np.all(np.abs(actions[0]) <= 2.0)


def test_load_sb3_model(tmp_path, sac_path):
    ppo_path = tmp_path / "ppo.zip"
    PPO("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8]), n_steps=64, batch_size=32).save(ppo_path)
    assert isinstance(load_sb3_model(ppo_path), PPO)
    assert isinstance(load_sb3_model(sac_path), SAC)
    assert isinstance(load_sb3_model(sac_path, algo="sac"), SAC)
    with pytest.raises(ValueError, match="Unknown algorithm"):
        load_sb3_model(sac_path, algo="nope")
    with pytest.raises(FileNotFoundError):
        load_sb3_model(tmp_path / "missing.zip")
    lstm_path = tmp_path / "lstm.zip"
    lstm_kwargs = dict(lstm_hidden_size=8, net_arch=[8])
    RecurrentPPO("MlpLstmPolicy", "Pendulum-v1", policy_kwargs=lstm_kwargs, n_steps=32, batch_size=32).save(lstm_path)
    dataset = collect_dataset("Pendulum-v1", lstm_path, 250, "test/pendulum/lstm-v0", deterministic=True)
    assert dataset.storage.metadata["algorithm_name"] == "RecurrentPPO"
    check_episodes(dataset, 250)


def test_cli_subprocess():
    dataset_id = "test/cli/pendulum-random-v0"
    command = [sys.executable, "-m", "sb3_modap.collect", "--env", "Pendulum-v1", "--policy", "random"]
    command += ["--steps", "250", "--dataset-id", dataset_id, "--seed", "5", "--no-progress-bar"]
    result = subprocess.run(command, cwd=REPO_ROOT, env=dict(os.environ), capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert dataset_id in minari.list_local_datasets()
    dataset = minari.load_dataset(dataset_id)
    assert Path(os.environ["MINARI_DATASETS_PATH"], dataset_id).is_dir()
    check_episodes(dataset, 250)
    assert next(dataset.iterate_episodes()).id == 0
    assert "seed 5" in dataset.storage.metadata["description"]


def test_existing_dataset_and_bad_env(capsys):
    dataset_id = "test/errors/random-v0"
    collect_dataset("Pendulum-v1", "random", 20, dataset_id)
    with pytest.raises(FileExistsError, match=r"already exists.*overwrite"):
        collect_dataset("Pendulum-v1", "random", 30, dataset_id)
    assert minari.load_dataset(dataset_id).total_steps == 20
    collect_dataset("Pendulum-v1", "random", 30, dataset_id, overwrite=True)
    assert minari.load_dataset(dataset_id).total_steps == 30

    with pytest.raises(SystemExit) as error:
        main(["--env", "Pendulum-v1", "--steps", "10", "--dataset-id", dataset_id, "--no-progress-bar"])
    assert error.value.code == 1
    assert "already exists" in capsys.readouterr().err

    with pytest.raises(ValueError, match="NoSuchEnv-v0"):
        collect_dataset("NoSuchEnv-v0", "random", 10, "test/errors/bad-env-v0")
    with pytest.raises(SystemExit):
        main(["--env", "NoSuchEnv-v0", "--steps", "10", "--dataset-id", "test/errors/bad-env-v0"])
    assert "NoSuchEnv-v0" in capsys.readouterr().err
    with pytest.raises(ValueError, match="Malformed"):
        collect_dataset("Pendulum-v1", "random", 10, "no-version")
    with pytest.raises(SystemExit):
        main(["--env", "Pendulum-v1", "--dataset-id", "test/errors/x-v0"])
    assert "--steps" in capsys.readouterr().err


def test_policy_space_mismatch(sac_path):
    with pytest.raises(ValueError, match="observation_space"):
        collect_dataset("InvertedPendulum-v5", sac_path, 10, "test/errors/mismatch-v0")


@pytest.fixture
def expert_above_random(monkeypatch):
    """A few hundred SAC steps do not beat random actions on Pendulum, and the recipe refuses inverted reference
    scores: the measured random return is lowered so that these tests check the datasets the recipe writes."""
    measure = recipe.evaluate_returns

    def evaluate(env, policy, *args, **kwargs):
        returns = measure(env, policy, *args, **kwargs)
        return returns - 10_000.0 if policy is None else returns

    monkeypatch.setattr(recipe, "evaluate_returns", evaluate)


def test_d4rl_recipe(tmp_path, expert_above_random):
    datasets = d4rl_recipe(
        "Pendulum-v1",
        "test/recipe",
        train_steps=600,
        n_steps=400,
        checkpoint_freq=200,
        n_eval_episodes=2,
        n_trajectories=(1, 3),
        save_dir=tmp_path,
        sac_kwargs=dict(policy_kwargs=dict(net_arch=[16]), batch_size=32),
        verbose=0,
    )
    names = ["random", "medium", "medium-replay", "expert", "medium-expert", "medium-1traj", "medium-3traj"]
    assert sorted(datasets) == sorted(names)
    local = minari.list_local_datasets(prefix="test/recipe")
    assert sorted(local) == sorted(f"test/recipe/{name}-v0" for name in names)
    summary = json.loads((tmp_path / "recipe.json").read_text())
    assert [c["timesteps"] for c in summary["checkpoints"]] == [200, 400, 600]
    assert (tmp_path / "expert.zip").is_file() and (tmp_path / "medium.zip").is_file()
    for name, dataset in datasets.items():
        metadata = dataset.storage.metadata
        assert metadata["env_spec"] and dataset.spec.env_spec.id == "Pendulum-v1"
        assert metadata["ref_min_score"] == pytest.approx(summary["random_mean_return"])
        assert metadata["ref_max_score"] == pytest.approx(summary["expert_mean_return"])
        assert metadata["algorithm_name"] == ("uniform-random" if name == "random" else "SAC")
        assert f"'{name}'" in metadata["description"] and "measured by this recipe" in metadata["description"]
    for name in ("random", "medium", "expert"):
        check_episodes(datasets[name], 400)
    check_episodes(datasets["medium-expert"], 800)
    medium_steps = summary["medium_checkpoint"]["timesteps"]
    replay = check_episodes(datasets["medium-replay"], medium_steps)

    # The replay buffer's actions are the ones the env received: stepping Pendulum from each recorded state gives the
    # recorded next observation and reward.
    env = gym.make("Pendulum-v1").unwrapped
    env.reset(seed=0)
    actions = np.concatenate([e.actions for e in replay])
    assert np.abs(actions).max() > 1.0
    for episode in replay[:2]:
        for t in range(0, len(episode), 37):
            cos, sin, speed = episode.observations[t]
            env.state = np.array([np.arctan2(sin, cos), speed])
            obs, reward, *_ = env.step(episode.actions[t])
            np.testing.assert_allclose(obs, episode.observations[t + 1], atol=1e-5)
            assert reward == pytest.approx(episode.rewards[t], abs=1e-4)

    medium = list(datasets["medium"].iterate_episodes())
    subset = list(datasets["medium-3traj"].iterate_episodes())
    assert [len(e) for e in subset] == [200] * 3 and datasets["medium-1traj"].total_episodes == 1
    for a, b in zip(subset[:2], medium[:2], strict=True):
        np.testing.assert_array_equal(a.observations, b.observations)
    assert not np.allclose(subset[2].observations[0], subset[0].observations[0])

    with pytest.raises(FileExistsError, match="test/recipe/random-v0"):
        d4rl_recipe("Pendulum-v1", "test/recipe", train_steps=10, n_steps=10, save_dir=tmp_path, verbose=0)


def test_d4rl_recipe_cli(tmp_path, capsys, expert_above_random):
    sac_kwargs = json.dumps(dict(policy_kwargs=dict(net_arch=[8]), learning_starts=50, batch_size=32))
    args = ["--recipe", "d4rl", "--env", "Pendulum-v1", "--dataset-id", "test/cli-recipe", "--train-steps", "300"]
    args += ["--steps", "200", "--checkpoint-freq", "150", "--n-eval-episodes", "1", "--n-trajectories", "--datasets"]
    args += ["random", "medium", "--output-dir", str(tmp_path), "--sac-kwargs", sac_kwargs, "--version", "2"]
    main([*args, "--no-progress-bar"])
    assert sorted(minari.list_local_datasets(prefix="test/cli-recipe")) == [
        "test/cli-recipe/medium-v2",
        "test/cli-recipe/random-v2",
    ]
    assert json.loads((tmp_path / "recipe.json").read_text())["checkpoint_freq"] == 150

    with pytest.raises(SystemExit):
        main(["--recipe", "embedded", "--steps", "10"])
    assert "--steps" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--recipe", "d4rl", "--env", "Pendulum-v1", "--dataset-id", "x", "--policy", "model.zip"])
    assert "--policy" in capsys.readouterr().err


def test_recipe_replay_buffer_holds_the_last_rollout():
    """SAC finishes its last rollout past the budget: the buffer is sized for it, so it never wraps over the first
    transitions (medium-replay's start)."""
    assert recipe._overshoot("Pendulum-v1", {}) == 0
    assert recipe._overshoot("Pendulum-v1", {"train_freq": 7}) == 6
    assert recipe._overshoot("Pendulum-v1", {"train_freq": [2, "episode"]}) == 400  # JSON's form, 200-step episodes
    gym.register("test/NoTimeLimitPendulum-v0", entry_point="gymnasium.envs.classic_control:PendulumEnv")
    try:
        with pytest.raises(ValueError, match="no time limit"):
            recipe._overshoot("test/NoTimeLimitPendulum-v0", {"train_freq": (1, "episode")})
    finally:
        del gym.registry["test/NoTimeLimitPendulum-v0"]


def test_choose_medium():
    checkpoints = [{"timesteps": t, "mean_return": r} for t, r in [(1, -10.0), (2, 40.0), (3, 90.0)]]
    assert _choose_medium(checkpoints, (0.0, 100.0), 1 / 3)[0]["timesteps"] == 2
    with pytest.warns(UserWarning, match="No checkpoint reached"):
        medium, reached = _choose_medium(checkpoints, (0.0, 1000.0), 1 / 3)
    assert medium["timesteps"] == 3 and not reached


def test_evaluate_returns_is_reproducible():
    env = gym.make("Pendulum-v1")
    np.testing.assert_array_equal(evaluate_returns(env, None, 2, seed=4), evaluate_returns(env, None, 2, seed=4))


def test_embedded_dataset(tmp_path, monkeypatch):
    assert EMBEDDED_DATASETS == {"Pendulum-v1": "sb3-modap/pendulum/medium-v0"}
    dataset_id = EMBEDDED_DATASETS["Pendulum-v1"]
    shipped = embedded_dataset_path(dataset_id)
    size = sum(f.stat().st_size for f in shipped.rglob("*") if f.is_file())
    assert size < 2 * 1024**2

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "empty-root"))
    assert minari.list_local_datasets() == {}
    assert not ensure_embedded_dataset("test/not-embedded-v0")
    assert ensure_embedded_dataset(dataset_id)
    assert list(minari.list_local_datasets()) == [dataset_id]
    assert ensure_embedded_dataset(dataset_id)
    dataset = minari.load_dataset(dataset_id)
    assert dataset.spec.env_spec.id == "Pendulum-v1"
    env = gym.make("Pendulum-v1")
    assert dataset.observation_space == env.observation_space and dataset.action_space == env.action_space
    episodes = check_episodes(dataset, EMBEDDED_RECIPES[dataset_id]["n_steps"])

    random_return, behaviour_return = EMBEDDED_BEHAVIOUR_RETURNS[dataset_id]
    metadata = dataset.storage.metadata
    assert metadata["ref_min_score"] == pytest.approx(random_return)
    assert np.mean([e.rewards.sum() for e in episodes]) == pytest.approx(behaviour_return, abs=0.1)
    # Medium quality: clearly better than random actions, clearly worse than the expert.
    normalized = (behaviour_return - metadata["ref_min_score"]) / (metadata["ref_max_score"] - metadata["ref_min_score"])
    assert 0.2 < normalized < 0.8
    assert behaviour_return > random_return + 200


RECIPE_RESUME_SETTINGS = dict(
    train_steps=450,
    n_steps=200,
    checkpoint_freq=150,
    n_eval_episodes=1,
    n_trajectories=(),
    datasets=("medium-replay",),
    medium_fraction=2.0,  # never reached: the medium checkpoint is the best one, the replay buffer's length varies
    sac_kwargs=dict(policy_kwargs=dict(net_arch=[8]), learning_starts=50, batch_size=32),
    verbose=0,
)
BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def kill_recipe_after(monkeypatch, n_checkpoints, env_id, prefix, save_dir, **overrides):
    """Run the recipe until its ``n_checkpoints``-th checkpoint, then raise as a kill would; return the training state."""
    on_rollout_end = recipe._CheckpointEvaluation._on_rollout_end

    def killed(self):
        on_rollout_end(self)
        if len(self.checkpoints) == n_checkpoints:
            raise KeyboardInterrupt("killed")

    with monkeypatch.context() as patch:
        patch.setattr(recipe._CheckpointEvaluation, "_on_rollout_end", killed)
        with pytest.raises(KeyboardInterrupt):
            d4rl_recipe(env_id, prefix, save_dir=save_dir, **{**RECIPE_RESUME_SETTINGS, **overrides})
    return json.loads((save_dir / "training.json").read_text())


def final_buffer(save_dir):
    buffers = sorted((save_dir / "checkpoints").glob("replay_buffer_*_steps.pkl"))
    assert len(buffers) == 1  # older ones were removed
    return load_from_pkl(buffers[0])


@pytest.mark.parametrize(
    "env_id, sac_kwargs",
    [
        ("Pendulum-v1", {}),  # one 200-step episode cut at 300
        # MuJoCo, short episodes, a rollout per episode and as many gradient steps: checkpoints at episode ends
        ("InvertedPendulum-v5", dict(train_freq=(1, "episode"), gradient_steps=-1)),
        # still warming up with random actions at the kill, with a noise process that carries over the cut
        ("Pendulum-v1", dict(learning_starts=350, action_noise=OrnsteinUhlenbeckActionNoise(np.zeros(1), np.ones(1)))),
    ],
    ids=["pendulum", "mujoco-episodes", "warm-up-ou-noise"],
)
def test_d4rl_recipe_resumes_exactly_after_interruption(tmp_path, monkeypatch, expert_above_random, env_id, sac_kwargs):
    """A run killed after its second checkpoint goes on from it as the uninterrupted run would have: the same replay
    buffer, weights, optimiser states, evaluations and datasets."""
    settings = {**RECIPE_RESUME_SETTINGS, "sac_kwargs": {**RECIPE_RESUME_SETTINGS["sac_kwargs"], **sac_kwargs}}
    prefix = f"test/{env_id}-{len(sac_kwargs)}"
    with pytest.warns(UserWarning, match="No checkpoint reached"):
        whole = d4rl_recipe(env_id, f"{prefix}-whole", save_dir=tmp_path / "whole", **settings)
    state = kill_recipe_after(monkeypatch, 2, env_id, f"{prefix}-resumed", tmp_path / "killed", **settings)
    assert len(state["checkpoints"]) == 2
    assert not minari.list_local_datasets(prefix=f"{prefix}-resumed")
    with pytest.warns(UserWarning, match="No checkpoint reached") as caught:
        resumed = d4rl_recipe(env_id, f"{prefix}-resumed", save_dir=tmp_path / "killed", **settings)
    assert not [w for w in caught if "not exactly" in str(w.message)]

    summaries = [json.loads((tmp_path / name / "recipe.json").read_text()) for name in ("whole", "killed")]
    timesteps = [c["timesteps"] for c in summaries[1]["checkpoints"]]
    assert timesteps == [c["timesteps"] for c in summaries[0]["checkpoints"]] and len(timesteps) == 3
    assert [c["mean_return"] for c in summaries[1]["checkpoints"]] == [c["mean_return"] for c in summaries[0]["checkpoints"]]
    # the first two evaluations are the interrupted run's, kept, not redone
    assert [c["mean_return"] for c in summaries[1]["checkpoints"][:2]] == [c["mean_return"] for c in state["checkpoints"]]
    buffers = [final_buffer(tmp_path / name) for name in ("whole", "killed")]
    for field in BUFFER_FIELDS:
        np.testing.assert_array_equal(getattr(buffers[1], field), getattr(buffers[0], field), err_msg=field)
    experts = [SAC.load(tmp_path / name / "expert.zip") for name in ("whole", "killed")]
    assert experts[1]._n_updates == experts[0]._n_updates
    for key, value in experts[0].policy.state_dict().items():
        assert th.equal(experts[1].policy.state_dict()[key], value), key
    for optimizer in ("actor", "critic"):
        moments = [getattr(e, optimizer).optimizer.state_dict()["state"][0]["exp_avg"] for e in experts]
        assert th.equal(moments[0], moments[1])
    assert th.equal(experts[0].log_ent_coef, experts[1].log_ent_coef)
    medium_replay = [d["medium-replay"] for d in (whole, resumed)]
    check_episodes(medium_replay[1], summaries[1]["medium_checkpoint"]["timesteps"])
    for episode, reference in zip(medium_replay[1].iterate_episodes(), medium_replay[0].iterate_episodes(), strict=True):
        np.testing.assert_array_equal(episode.observations, reference.observations)
        np.testing.assert_array_equal(episode.truncations, reference.truncations)


def test_d4rl_recipe_resume_without_training_state(tmp_path, monkeypatch, expert_above_random):
    """A checkpoint without the generators and episode (an earlier version's) resumes with a warning, the cut episode
    stored as a truncation and the env restarted; a finished run trains nothing more; a larger budget and other
    settings."""
    state = kill_recipe_after(monkeypatch, 2, "Pendulum-v1", "test/resumed", tmp_path)
    last = state["checkpoints"][-1]
    Path(last.pop("training_state")).unlink()
    (tmp_path / "training.json").write_text(json.dumps(state))
    with pytest.warns(UserWarning, match="not exactly as the uninterrupted run") as caught:
        datasets = d4rl_recipe("Pendulum-v1", "test/resumed", save_dir=tmp_path, **RECIPE_RESUME_SETTINGS)
    assert any("No checkpoint reached" in str(w.message) for w in caught)
    summary = json.loads((tmp_path / "recipe.json").read_text())
    check_episodes(datasets["medium-replay"], summary["medium_checkpoint"]["timesteps"])
    state = json.loads((tmp_path / "training.json").read_text())
    assert state["finished"] and state["trained_steps"] == 450
    episodes = replay_buffer_episodes(final_buffer(tmp_path), 450, SAC.load(tmp_path / "expert.zip").policy)
    assert [len(e) for e in episodes] == [200, 100, 150] and bool(episodes[1].truncations[-1])
    assert not np.allclose(episodes[2].observations[0], episodes[1].observations[-1])
    # a rerun of a finished run trains nothing more: its expert is the same file
    before = (tmp_path / "expert.zip").read_bytes()
    with pytest.warns(UserWarning, match="No checkpoint reached") as caught:
        d4rl_recipe("Pendulum-v1", "test/resumed-again", save_dir=tmp_path, **RECIPE_RESUME_SETTINGS)
    assert not [w for w in caught if "not exactly" in str(w.message)]
    assert (tmp_path / "expert.zip").read_bytes() == before
    # a larger budget goes on from the last checkpoint, in a replay buffer grown to it
    with pytest.warns(UserWarning, match="No checkpoint reached"):
        d4rl_recipe("Pendulum-v1", "test/resumed-longer", save_dir=tmp_path, **{**RECIPE_RESUME_SETTINGS, "train_steps": 600})
    longer = json.loads((tmp_path / "training.json").read_text())
    assert [c["timesteps"] for c in longer["checkpoints"]] == [150, 300, 450, 600] and longer["trained_steps"] == 600

    with pytest.raises(ValueError, match="other settings"):
        d4rl_recipe("Pendulum-v1", "test/resumed-other", save_dir=tmp_path, **{**RECIPE_RESUME_SETTINGS, "seed": 1})


def test_d4rl_recipe_stops_at_medium(tmp_path, expert_above_random):
    datasets = d4rl_recipe(
        "Pendulum-v1",
        "test/stopped",
        train_steps=600,
        n_steps=200,
        checkpoint_freq=150,
        n_eval_episodes=1,
        n_trajectories=(),
        datasets=("medium", "medium-replay"),
        save_dir=tmp_path,
        ref_min_score=-100_000.0,
        ref_max_score=0.0,
        stop_at_medium=True,
        sac_kwargs=dict(policy_kwargs=dict(net_arch=[8]), learning_starts=50, batch_size=32),
        verbose=0,
    )
    summary = json.loads((tmp_path / "recipe.json").read_text())
    assert [c["timesteps"] for c in summary["checkpoints"]] == [150]
    assert datasets["medium-replay"].total_steps == 150
    with pytest.raises(ValueError, match="expert"):
        d4rl_recipe("Hopper-v5", "test/stopped2", train_steps=10, stop_at_medium=True, save_dir=tmp_path / "x")
    with pytest.raises(ValueError, match="reference scores"):
        d4rl_recipe("Pendulum-v1", "test/stopped3", train_steps=10, datasets=("medium",), stop_at_medium=True)

"""MoDAP end to end: construction, learning, diversity, logging, save/load, errors."""

from __future__ import annotations

import copy
import csv
import math
import os
import uuid

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch as th
from minari.data_collector import EpisodeBuffer
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecNormalize

from sb3_modap import DiversityRegularizer, MlpGruPolicy, MoDAP, OffSupportDisagreementRegularizer
from sb3_modap.common.dataset_errors import DatasetError
from sb3_modap.common.embedded import EMBEDDED_BEHAVIOUR_RETURNS, EMBEDDED_DATASETS
from sb3_modap.common.rollout import model_rollout
from sb3_modap.common.termination import get_termination_fn
from sb3_modap.modap import modap as modap_module

TINY = dict(
    n_models=2,
    n_init_models=3,
    rollout_length=3,
    rollout_batch_size=64,
    rollout_freq=16,
    batch_size=16,
    model_update_steps=2,
    diversity_batch_size=16,
    policy_kwargs=dict(net_arch=[16], gru_hidden_size=8),
    dynamics_kwargs=dict(net_arch=[16], max_epochs=2),
    seed=0,
)


def make_pendulum_dataset(n_episodes: int = 3, noise: float = 0.0, source: str | None = None) -> minari.MinariDataset:
    """A Pendulum-v1 dataset: uniform-random actions, or the episodes of ``source`` with observation noise."""
    rng = np.random.default_rng(0)
    buffers = []
    if source is not None:
        for i, ep in enumerate(minari.load_dataset(source).iterate_episodes()):
            obs = ep.observations + rng.normal(0.0, noise, ep.observations.shape)
            buffers.append(
                EpisodeBuffer(
                    id=i,
                    observations=obs,
                    actions=ep.actions,
                    rewards=ep.rewards,
                    terminations=ep.terminations,
                    truncations=ep.truncations,
                    infos={},
                )
            )
    else:
        env = gym.make("Pendulum-v1", max_episode_steps=50)
        for i in range(n_episodes):
            obs, _ = env.reset(seed=i)
            observations, actions, rewards = [obs], [], []
            for _ in range(50):
                action = rng.uniform(-2, 2, size=(1,)).astype(np.float32)
                obs, reward, *_ = env.step(action)
                observations.append(obs)
                actions.append(action)
                rewards.append(reward)
            buffers.append(
                EpisodeBuffer(
                    id=i,
                    observations=np.array(observations),
                    actions=np.array(actions),
                    rewards=np.array(rewards),
                    terminations=np.zeros(50, bool),
                    truncations=np.eye(50, dtype=bool)[-1],
                    infos={},
                )
            )
    return minari.create_dataset_from_buffers(
        f"test/pendulum/tiny{uuid.uuid4().hex[:8]}-v0",
        buffers,
        env="Pendulum-v1",
        algorithm_name="test",
        ref_min_score=-1500.0,
        ref_max_score=-150.0,
    )


@pytest.fixture(scope="module")
def dataset() -> minari.MinariDataset:
    return make_pendulum_dataset()


def params_of(model: MoDAP) -> list[th.Tensor]:
    return [p.detach().clone() for p in [*model.policy.parameters(), *model.dynamics.parameters()]]


def rollout_actions(model: MoDAP, seed: int = 3, n_steps: int = 15) -> np.ndarray:
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=seed)
    state, actions = None, []
    for step in range(n_steps):
        action, state = model.predict(obs, state=state, episode_start=np.array([step == 0]), deterministic=True)
        actions.append(action)
        obs, *_ = env.step(action)
    return np.array(actions)


@pytest.mark.parametrize("regularizer", ["mi", "disagreement", None])
def test_learn_and_predict(dataset, regularizer):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, diversity_regularizer=regularizer, **TINY)
    before = params_of(model)
    model.learn(40)
    assert model.num_timesteps == 40
    assert model.dynamics.is_fitted
    assert model.model_buffer is not None and len(model.model_buffer) > 0
    after = params_of(model)
    changed = [not th.equal(a, b) for a, b in zip(before, after)]
    assert any(changed)
    # batched observations from a VecEnv: one action and one state row per env
    vec_env = make_vec_env("Pendulum-v1", n_envs=3, seed=0)
    obs = vec_env.reset()
    actions, state = model.predict(obs, state=None, episode_start=np.ones(3, bool), deterministic=True)
    assert actions.shape == (3, 1) and state[0].shape == (1, 3, 8) and state[1].shape == (3, 1)
    assert np.all(np.abs(actions) <= 2.0)
    # the state matters: a reset at episode_start gives the zero-history action again
    fresh, _ = model.predict(obs, state=None, episode_start=np.ones(3, bool), deterministic=True)
    carried, _ = model.predict(obs, state=state, episode_start=np.zeros(3, bool), deterministic=True)
    reset, _ = model.predict(obs, state=state, episode_start=np.ones(3, bool), deterministic=True)
    np.testing.assert_allclose(reset, fresh, atol=1e-6)
    assert not np.allclose(carried, fresh)


def test_frozen_models_without_regularizer(dataset):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, diversity_regularizer=None, **TINY)
    model.pretrain_dynamics()
    fitted = [p.detach().clone() for p in model.dynamics.parameters()]
    model.learn(50)
    assert all(th.equal(a, b) for a, b in zip(fitted, model.dynamics.parameters()))
    assert 0.0 <= model.dynamics_stats["posterior_accuracy"] <= 1.0
    # the MI probe of frozen models can be switched off: no MI statistics, the disagreement still logged
    quiet = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, diversity_regularizer=None, diversity_probe=False, **TINY)
    quiet.learn(50)
    assert "posterior_accuracy" not in quiet.dynamics_stats and "diversity_loss" not in quiet.dynamics_stats
    assert quiet.dynamics_stats and all(math.isfinite(value) for value in quiet.dynamics_stats.values())
    # reset_num_timesteps starts the iteration count (the GRU-refresh schedule) again, as a new run would
    quiet.learn(20)
    assert quiet._iteration == 2 and quiet.num_timesteps == 20


def test_env_and_dataset_defaults(dataset):
    # env recovered from the dataset
    model = MoDAP("MlpGruPolicy", None, dataset=dataset, **TINY)
    assert model.observation_space.shape == (3,) and model.env_id == "Pendulum-v1"
    # dataset defaulted from the env: the embedded dataset of Pendulum-v1
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", **TINY)
    assert model.dataset_id == EMBEDDED_DATASETS["Pendulum-v1"]
    with pytest.raises(DatasetError, match="dataset="):
        MoDAP("MlpGruPolicy", "MountainCarContinuous-v0", **TINY)


@pytest.mark.parametrize(
    "env, dataset_id", [("Pendulum-v1", None), ("Pendulum-v1", EMBEDDED_DATASETS["Pendulum-v1"]), (None, "embedded")]
)
def test_one_dataset_resolution_per_construction(monkeypatch, env, dataset_id):
    """``MoDAP(...)`` resolves its dataset once, wherever the modules looked ``resolve_dataset`` up from."""
    import sys

    from sb3_modap.common import dataset_lookup

    calls = []
    original = dataset_lookup.resolve_dataset

    def counted(*args, **kwargs):
        calls.append(args[0])
        return original(*args, **kwargs)

    for module in list(sys.modules.values()):
        if getattr(module, "__name__", "").startswith("sb3_modap") and vars(module).get("resolve_dataset") is original:
            monkeypatch.setattr(module, "resolve_dataset", counted)
    dataset = EMBEDDED_DATASETS["Pendulum-v1"] if dataset_id == "embedded" else dataset_id
    model = MoDAP("MlpGruPolicy", env, dataset=dataset, **TINY)
    assert calls == [EMBEDDED_DATASETS["Pendulum-v1"]] and model.offline_data is not None
    # a model loaded without its data resolves the saved id once, at the first use
    calls.clear()
    model.set_dataset(EMBEDDED_DATASETS["Pendulum-v1"])
    assert len(calls) == 1


def test_logged_values(dataset, tmp_path):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    eval_callback = EvalCallback(gym.make("Pendulum-v1"), eval_freq=30, n_eval_episodes=1, verbose=0)
    model.learn(60, callback=eval_callback, log_interval=20)
    with open(tmp_path / "progress.csv") as file:
        rows = list(csv.DictReader(file))
    keys = {key for row in rows for key, value in row.items() if value != ""}
    for key in (
        "train/actor_loss",
        "train/critic_loss",
        "train/ent_coef",
        "dynamics/mle_loss",
        "dynamics/diversity_loss",
        "dynamics/posterior_accuracy",
        "rollout/reward_mean",
        "rollout/termination_rate",
        "rollout/data_reward_mean",
        "rollout/reward_gap",
        "train/q_real",
        "train/mc_return_real",
        "train/q_overestimation",
        "dynamics/mle_grad_norm",
        "dynamics/diversity_grad_norm",
        "dynamics/grad_norm_ratio",
        "dynamics/disagreement_start",
        "dynamics/disagreement_last",
        "eval/mean_reward",
        "eval/normalized_score",
    ):
        assert key in keys, f"{key} not logged"
    row = next(row for row in rows if row.get("eval/mean_reward"))
    expected = 100 * (float(row["eval/mean_reward"]) + 1500.0) / 1350.0
    assert float(row["eval/normalized_score"]) == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("with_env", [True, False])
def test_save_load_roundtrip(dataset, tmp_path, with_env):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    model.learn(40)
    path = tmp_path / "modap.zip"
    model.save(path)
    loaded = MoDAP.load(path, env=gym.make("Pendulum-v1") if with_env else None)
    np.testing.assert_allclose(rollout_actions(model), rollout_actions(loaded), atol=1e-6)
    probe_obs = np.random.default_rng(0).normal(size=(7, 3)).astype(np.float32)
    probe_act = np.random.default_rng(1).uniform(-2, 2, size=(7, 1)).astype(np.float32)
    for a, b in zip(model.dynamics.predict(probe_obs, probe_act), loaded.dynamics.predict(probe_obs, probe_act)):
        np.testing.assert_allclose(a, b, atol=1e-6)
    assert th.equal(model.dynamics.elite_indices, loaded.dynamics.elite_indices)
    assert loaded.dataset_id == model.dataset_id and loaded.offline_data is None  # loading touches no data
    assert loaded.log_ent_coef.item() == pytest.approx(model.log_ent_coef.item())
    mean_reward, _ = evaluate_policy(loaded, gym.make("Pendulum-v1"), n_eval_episodes=1)
    assert np.isfinite(mean_reward)
    # training continues from the loaded state, with the dataset reloaded from its id
    before = params_of(loaded)
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.num_timesteps == 60
    assert any(not th.equal(a, b) for a, b in zip(before, params_of(loaded)))


def test_load_with_another_dataset(dataset, tmp_path):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    model.save(tmp_path / "modap.zip")
    other = make_pendulum_dataset(n_episodes=2)
    loaded = MoDAP.load(tmp_path / "modap.zip", dataset=other.spec.dataset_id)
    assert loaded.offline_data is None and loaded.dataset_id == other.spec.dataset_id
    loaded.learn(20)
    assert loaded.offline_data is not None and loaded.offline_data.n_transitions == 100


def test_policy_save_load_alone(dataset, tmp_path):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    model.policy.save(tmp_path / "policy.pth")
    policy = MlpGruPolicy.load(tmp_path / "policy.pth")
    assert policy.gru_hidden_size == 8
    obs = np.zeros(3, np.float32)
    np.testing.assert_allclose(model.policy.predict(obs, deterministic=True)[0], policy.predict(obs, deterministic=True)[0])


def test_reproducible_under_seed(dataset):
    runs = []
    for _ in range(2):
        model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
        model.learn(40)
        runs.append(params_of(model))
    assert all(th.equal(a, b) for a, b in zip(*runs))


def test_deepcopy_of_a_trained_model_acts_and_trains_on_alone(dataset):
    """A trained model copies (``copy.deepcopy``, as Optuna callbacks and best-model trackers do): the copy acts as the
    original, and training it leaves the original's networks as they were."""
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    model.learn(40)
    assert model.policy.actor.actor.action_dist.distribution is None  # the last update's graph is not kept
    # nor the graph of a call outside train(), made by a user with gradients on
    model.policy.actor.action_log_prob(th.zeros(2, 3), th.zeros(2, model.policy.gru_hidden_size))
    assert model.policy.actor.actor.action_dist.distribution is not None
    copied = copy.deepcopy(model)
    np.testing.assert_array_equal(rollout_actions(model), rollout_actions(copied))
    original = params_of(model)
    copied.learn(20, reset_num_timesteps=False)
    assert all(th.equal(a, b) for a, b in zip(original, params_of(model)))
    assert any(not th.equal(a, b) for a, b in zip(original, params_of(copied)))


def test_pretrained_dynamics_is_shared_not_changed(dataset, tmp_path):
    first = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    first.pretrain_dynamics()
    ensemble_path = str(tmp_path / "ensemble.pt")
    first.dynamics.save(ensemble_path)
    pretrained = first.dynamics
    original = [p.detach().clone() for p in pretrained.parameters()]
    for seed, source in ((1, pretrained), (2, ensemble_path)):
        model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, dynamics=source, **{**TINY, "seed": seed})
        assert (model.n_models, model.n_init_models) == (TINY["n_models"], TINY["n_init_models"])
        model.learn(40)  # "mi": the model's copy of the elites is trained
        assert not all(th.equal(a, b) for a, b in zip(original, model.dynamics.parameters()))
    assert all(th.equal(a, b) for a, b in zip(original, pretrained.parameters()))
    with pytest.warns(UserWarning, match="ignored"):
        MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, dynamics=pretrained, **{**TINY, "n_models": 1})


def test_custom_regularizer(dataset):
    class ShrinkStd(DiversityRegularizer):
        def __init__(self):
            self.calls = 0

        def loss(self, dynamics, policy, start, termination_fn=None):
            self.calls += 1
            _, logstd = dynamics.forward_normalized(
                start.observations[:, 0], policy.unscale_action_tensor(start.actions[:, 0])
            )
            return logstd.mean(), {"mean_logstd": logstd.mean().item()}

    regularizer = ShrinkStd()
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, diversity_regularizer=regularizer, **TINY)
    model.learn(40)
    # iterations end at steps 16 and 32: two model updates of model_update_steps each
    assert regularizer.calls == 2 * TINY["model_update_steps"]
    assert "mean_logstd" in model.dynamics_stats


def test_off_support_disagreement_trains_and_is_saved_with_its_settings(dataset, tmp_path):
    regularizer = OffSupportDisagreementRegularizer(variance_ratio=8.0, state_noise=0.2)
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, diversity_regularizer=regularizer, **TINY)
    model.learn(40)
    # the elites moved apart off the data's actions, against the reference frozen before the first model update
    assert model.dynamics.has_reference and model.dynamics_stats["off_support_variance_ratio"] > 1.0
    model.save(tmp_path / "model.zip")
    loaded = MoDAP.load(tmp_path / "model.zip", dataset=dataset)
    assert isinstance(loaded.diversity_regularizer, OffSupportDisagreementRegularizer)
    assert loaded.diversity_regularizer.get_settings() == regularizer.get_settings()


def distance_to_nearest(points: th.Tensor, candidates: th.Tensor) -> th.Tensor:
    """Each point's distance to its nearest candidate (exact: cdist's matmul shortcut errs by ~1e-3)."""
    return th.cdist(points, candidates, compute_mode="donot_use_mm_for_euclid_dist").min(dim=1).values


@pytest.mark.parametrize("starts", ["data", "model"])
def test_diversity_starts(dataset, starts):
    class RecordStarts(DiversityRegularizer):
        def __init__(self):
            self.starts: list[th.Tensor] = []

        def loss(self, dynamics, policy, start, termination_fn=None):
            self.starts.append(start.observations[:, 0].clone())
            return dynamics.forward_normalized(start.observations[:, 0], start.actions[:, 0])[1].mean() * 0.0, {}

    regularizer = RecordStarts()
    settings = {**TINY, "rollout_horizon": 4 * TINY["rollout_length"], "diversity_starts": starts}
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, diversity_regularizer=regularizer, **settings)
    model.learn(TINY["rollout_freq"])
    starts_seen = th.cat(regularizer.starts)
    nearest = distance_to_nearest(starts_seen, model.real_buffer.observations)
    in_data = (nearest < 1e-6).float().mean().item()
    if starts == "data":
        assert in_data == 1.0
    else:
        # 3 of the 4 chained segments of each model rollout start on model-generated states
        assert in_data < 0.5
        segment_starts = model.model_buffer.storage["observations"][: len(model.model_buffer), 0]
        assert distance_to_nearest(starts_seen, segment_starts).max().item() < 1e-6
    assert model.diversity_starts == starts


def test_diversity_starts_saved_and_checked_at_load(dataset, tmp_path):
    message = "diversity_starts must be 'data' \\(dataset states\\) or 'model' \\(the model buffer's\\), got 'buffer'"
    with pytest.raises(ValueError, match=message):
        MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, diversity_starts="buffer", **TINY)
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, diversity_starts="model", **TINY)
    model.learn(TINY["rollout_freq"])
    model.save(tmp_path / "model.zip")
    assert MoDAP.load(tmp_path / "model.zip", dataset=dataset).diversity_starts == "model"
    # load's keyword arguments bypass the constructor: the misspelt value fails at the first model update
    loaded = MoDAP.load(tmp_path / "model.zip", dataset=dataset, diversity_starts="buffer")
    with pytest.raises(ValueError, match=message):
        loaded.learn(TINY["rollout_freq"], reset_num_timesteps=False)


def test_uncertainty_penalty_lowers_rollout_rewards(dataset):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    model.pretrain_dynamics()
    start = model.real_buffer.segments(th.arange(32))
    rewards = []
    for penalty in (0.0, 1.0):
        th.manual_seed(0)
        segments, stats = model_rollout(
            model.policy, model.dynamics, start, 3, model._termination, uncertainty_penalty=penalty
        )
        rewards.append(segments.rewards)
    assert th.all(rewards[1] < rewards[0])
    assert stats["uncertainty_mean"] > 0


def test_penalty_in_units_of_the_data_uncertainty_and_uncertainty_cutoff(dataset, tmp_path, monkeypatch):
    """``uncertainty_normalization="data"`` divides by the dataset's mean uncertainty; the quantile cut-off cuts
    rollouts; both are logged, saved and read back; a 0.2.0-style model without them rolls out as before."""
    settings = dict(uncertainty_penalty=1.0, uncertainty_normalization="data", rollout_uncertainty_quantile=0.5)
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **{**TINY, **settings})
    calls = []

    def recording_rollout(*args, **kwargs):
        calls.append((kwargs, model._uncertainty_reference()))  # the reference of the elites rolled out
        return model_rollout(*args, **kwargs)

    monkeypatch.setattr(modap_module, "model_rollout", recording_rollout)
    model.learn(TINY["rollout_freq"])
    scale, cutoff, data_mean = model._uncertainty_reference()
    data = model.real_buffer
    everything = model.dynamics.data_uncertainty(data.observations, data.actions)
    # the reference is the elites' uncertainty at evenly spaced dataset transitions (every one of this small set)
    assert len(data.observations) <= 10_000
    th.testing.assert_close(scale, everything.mean())
    th.testing.assert_close(cutoff, everything.quantile(0.5))
    assert data_mean == pytest.approx(float(everything.mean()))
    # the rollouts got them: the penalty divided by the data's mean uncertainty, the cut-off at its median
    for kwargs, (expected_scale, expected_cutoff, _) in calls:
        th.testing.assert_close(kwargs["uncertainty_scale"], expected_scale)
        th.testing.assert_close(kwargs["max_uncertainty"], expected_cutoff)
    assert calls and all(isinstance(kwargs["uncertainty_scale"], th.Tensor) for kwargs, _ in calls)
    logged = model.logger.name_to_value
    assert logged["rollout/data_uncertainty_mean"] > 0
    assert 0 < logged["rollout/truncation_rate"] <= 1
    model.save(tmp_path / "model.zip")
    loaded = MoDAP.load(tmp_path / "model.zip", dataset=dataset)
    assert (loaded.uncertainty_normalization, loaded.rollout_uncertainty_quantile) == ("data", 0.5)
    # a model saved before the settings existed: the class's defaults, no scale, no cut-off
    del loaded.__dict__["uncertainty_normalization"], loaded.__dict__["rollout_uncertainty_quantile"]
    assert loaded._uncertainty_reference() == (1.0, None, None)
    # set by load(**kwargs) (rl_zoo3's -i) without the constructor: checked at use
    for name, value, match in [
        ("rollout_uncertainty_quantile", 1.5, r"rollout_uncertainty_quantile must be in \[0, 1\]"),
        ("uncertainty_normalization", "Data", "uncertainty_normalization must be 'data'"),
    ]:
        bad = MoDAP.load(tmp_path / "model.zip", dataset=dataset, **{name: value})
        with pytest.raises(ValueError, match=match):
            bad.learn(TINY["rollout_freq"], reset_num_timesteps=False)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(uncertainty_normalization="max"), "uncertainty_normalization must be 'data'"),
        (dict(rollout_uncertainty_quantile=1.5), r"rollout_uncertainty_quantile must be in \[0, 1\]"),
        (dict(rollout_uncertainty_quantile=True), "rollout_uncertainty_quantile must be a quantile"),
        (dict(n_models=4, n_init_models=3), "n_models"),
        (dict(compile_update="max-autotune"), "compile_update must be True, False or a dict"),
        (dict(diversity_regularizer="entropy"), "diversity_regularizer"),
        (dict(real_ratio=1.5), "real_ratio"),
        (dict(rollout_length=0), "rollout_length"),
        (dict(dynamics_kwargs=dict(n_models=3)), "dynamics_kwargs"),
        (dict(batch_size=0), r"batch_size must be an integer >= 1, got 0"),
        (dict(batch_size=-4), "batch_size"),
        (dict(rollout_batch_size=0), "rollout_batch_size"),
        (dict(model_retain_iterations=0), "model_retain_iterations"),
        (dict(hidden_refresh_freq=0), "hidden_refresh_freq"),
        (dict(diversity_batch_size=0), "diversity_batch_size"),
        (dict(dynamics_batch_size=0), "dynamics_batch_size"),
        (dict(rollout_freq=0), "rollout_freq"),
        (dict(n_models=2.5), r"n_models must be an integer >= 1, got 2.5"),
        (dict(gamma=1.0), r"gamma must be in \[0, 1\), got 1.0"),
        (dict(tau=0.0), "tau"),
        (dict(obs_clip_margin=-0.1), "obs_clip_margin"),
        (dict(uncertainty_penalty=-1.0), "uncertainty_penalty"),
        (dict(diversity_coef=float("nan")), "diversity_coef must be a finite number"),
        (dict(model_update_steps=-1), r"model_update_steps must be an integer >= 0"),
    ],
)
def test_parameter_errors(dataset, kwargs, match):
    with pytest.raises(ValueError, match=match):
        MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **{**TINY, **kwargs})


def test_rollout_horizon_fills_the_buffer_with_chained_segments(dataset):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **{**TINY, "rollout_horizon": 3 * TINY["rollout_length"]})
    model.learn(4)
    # Pendulum never terminates: three segments per start, the buffer sized for them
    assert len(model.model_buffer) == 3 * TINY["rollout_batch_size"]
    assert model.model_buffer.capacity == 3 * TINY["rollout_batch_size"] * model.model_retain_iterations
    with pytest.raises(ValueError, match="rollout_horizon must be a multiple of rollout_length=3, got 4"):
        MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **{**TINY, "rollout_horizon": 4})


class ElitesAsAStandIn:
    """A rollout source doing what the default does, through the public ``model_rollout``: it records its calls."""

    def __init__(self):
        self.model: MoDAP | None = None
        self.starts: list[int] = []

    def rollout(self, policy, starts):
        model = self.model
        assert model is not None
        self.starts.append(len(starts.previous_actions))
        termination_fn = get_termination_fn(model.env_spec or model.env_id, model.termination_fn)
        segments, stats = model_rollout(
            policy, model.dynamics, starts, model.rollout_length, termination_fn, model.obs_clip_margin,
            model.uncertainty_penalty,
        )  # fmt: skip
        return segments, {**stats, "stand_in": 1.0}


def test_rollout_source_replaces_only_where_rollouts_come_from(dataset, tmp_path):
    source = ElitesAsAStandIn()
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, rollout_source=source, **TINY)
    source.model = model
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(40, log_interval=20)
    # one call per iteration (steps 0, 16 and 32), each with rollout_batch_size starts of the real data
    assert source.starts == [TINY["rollout_batch_size"]] * 3
    with open(tmp_path / "progress.csv") as file:
        assert any(row.get("rollout/stand_in") == "1.0" for row in csv.DictReader(file))
    # the same rollouts as the default source: the same training, to the bit
    default = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    default.set_logger(configure(str(tmp_path / "default"), ["csv"]))
    default.learn(40, log_interval=20)
    assert all(th.equal(a, b) for a, b in zip(params_of(model), params_of(default)))
    # not saved (it may hold an env): the loaded model rolls out in its elites, or in the source given to load
    model.save(tmp_path / "model.zip")
    assert MoDAP.load(tmp_path / "model.zip").rollout_source is None
    assert MoDAP.load(tmp_path / "model.zip", rollout_source=source).rollout_source is source
    with pytest.raises(TypeError, match=r"rollout_source must have a rollout\(policy, starts\)"):
        MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, rollout_source=lambda policy, starts: None, **TINY)


def test_integral_floats_are_ints(dataset):
    # YAML and rl_zoo3's -params give 2.0 for 2
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **{**TINY, "n_models": 2.0, "batch_size": 16.0})
    assert model.n_models == 2 and isinstance(model.n_models, int)
    assert model.batch_size == 16 and isinstance(model.batch_size, int)
    with pytest.raises(ValueError, match="total_timesteps"):
        model.learn(-1)


def test_log_interval_none_and_normalized_score_of_a_new_dataset(dataset, tmp_path):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    model.learn(20, log_interval=None)  # rl_zoo3's --log-interval -2 passes None, as SB3 accepts
    other = make_pendulum_dataset(n_episodes=2)
    other.storage.update_metadata({"ref_min_score": -1000.0, "ref_max_score": -200.0})
    model.set_dataset(minari.load_dataset(other.spec.dataset_id))
    # the logger reads the reference scores at each dump: none is stale after set_dataset
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(16, reset_num_timesteps=False, log_interval=None)
    model.logger.record("eval/mean_reward", -600.0)
    model.logger.dump(step=model.num_timesteps)
    with open(tmp_path / "progress.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert float(rows[-1]["eval/normalized_score"]) == pytest.approx(50.0)


def test_resumed_learn_regenerates_rollouts(dataset, tmp_path):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **{**TINY, "real_ratio": 0.25})
    model.learn(24)  # stops inside the second iteration
    model.save(tmp_path / "model.zip")
    loaded = MoDAP.load(tmp_path / "model.zip", dataset=dataset)
    assert loaded.model_buffer is None and loaded._iteration_start_step == 16
    with pytest.warns(UserWarning, match="rollout buffer is empty"):
        loaded.learn(4, reset_num_timesteps=False)
    # the minibatches mixed model segments again at once, instead of real data only until the next iteration
    assert loaded.model_buffer is not None and len(loaded.model_buffer) == TINY["rollout_batch_size"]
    assert loaded.num_timesteps == 28


def test_input_errors(dataset, tmp_path):
    with pytest.raises(ValueError, match="Box"):
        MoDAP("MlpGruPolicy", "CartPole-v1", dataset=dataset, **TINY)
    with pytest.raises(DatasetError, match="does-not-exist"):
        MoDAP("MlpGruPolicy", "Pendulum-v1", dataset="test/does-not-exist-v0", **TINY)
    with pytest.raises(DatasetError, match="observation space"):
        MoDAP("MlpGruPolicy", "MountainCarContinuous-v0", dataset=dataset, **TINY)
    with pytest.raises(ValueError, match="VecNormalize"):
        MoDAP("MlpGruPolicy", VecNormalize(make_vec_env("Pendulum-v1")), dataset=dataset, **TINY)
    corrupt = tmp_path / "corrupt.zip"
    corrupt.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="MoDAP"):
        MoDAP.load(corrupt)


@pytest.mark.slow
def test_learns_from_medium_data():
    """On the embedded medium Pendulum-v1 data, MoDAP beats the midpoint of random and behaviour returns."""
    dataset_id = EMBEDDED_DATASETS["Pendulum-v1"]
    random_return, behaviour_return = EMBEDDED_BEHAVIOUR_RETURNS[dataset_id]
    threshold = (random_return + behaviour_return) / 2
    env = gym.make("Pendulum-v1")
    model = MoDAP(
        "MlpGruPolicy",
        env,
        dataset=dataset_id,
        n_models=3,
        n_init_models=4,
        rollout_batch_size=2000,
        rollout_freq=250,
        batch_size=128,
        real_ratio=0.1,
        model_update_steps=10,
        diversity_batch_size=128,
        policy_kwargs=dict(net_arch=[64, 64], gru_hidden_size=16),
        dynamics_kwargs=dict(net_arch=[64, 64], max_epochs=30),
        seed=0,
    )
    untrained, _ = evaluate_policy(model, env, n_eval_episodes=10, deterministic=True)
    assert untrained < threshold, "the threshold must separate a learner that does not learn"
    model.learn(4000)
    mean_return, _ = evaluate_policy(model, env, n_eval_episodes=10, deterministic=True)
    assert mean_return >= threshold, f"return {mean_return:.0f} below the midpoint {threshold:.0f}"


@pytest.mark.slow
def test_diversity_regularizer_diversifies_deterministic_models(tmp_path):
    """On deterministic data (the embedded Pendulum), MI training makes the elites disagree where the policy's
    rollouts go; with the fidelity trust region (the default) no elite loses more than 25% on any dimension of the
    data, without it (0.2.0's "mi") the disagreement comes with damage. The literal scoring is saturated there."""
    settings = dict(
        n_models=3, n_init_models=4, rollout_batch_size=1000, rollout_freq=150, batch_size=128, diversity_coef=1.5,
        model_update_steps=50, diversity_batch_size=200, policy_kwargs=dict(net_arch=[64, 64], gru_hidden_size=16), seed=0,
    )  # fmt: skip
    dataset = EMBEDDED_DATASETS["Pendulum-v1"]
    pretrained = MoDAP(
        "MlpGruPolicy", "Pendulum-v1", dataset=dataset, dynamics_kwargs=dict(net_arch=[64, 64], max_epochs=30), **settings
    )
    pretrained.pretrain_dynamics()
    pretrained.dynamics.save(str(tmp_path / "ensemble.pt"))
    models = {}
    variants = {
        "none": dict(diversity_regularizer=None),
        "literal": dict(diversity_regularizer="mi_literal"),
        "mi": dict(diversity_regularizer="mi"),
        "unanchored": dict(diversity_regularizer="mi", fidelity_coef=0.0),
    }
    for name, kwargs in variants.items():
        models[name] = MoDAP(
            "MlpGruPolicy", "Pendulum-v1", dataset=dataset, dynamics=str(tmp_path / "ensemble.pt"), **kwargs, **settings
        )
        models[name].learn(601)
    # the same points for every model: steps of the frozen models' rollouts (off the data's support) and the data
    segments = models["none"].model_buffer.sample(2000, generator=th.Generator().manual_seed(0))
    obs, actions = segments.observations[:, 1:].reshape(-1, 3), segments.actions.reshape(-1, 1) * 2.0
    data = models["none"].real_buffer.data
    index = np.random.default_rng(0).choice(data.n_transitions, 3000, replace=False)
    off_support, worst_ratio, elite_mse = {}, {}, {}
    for name, model in models.items():
        off_support[name] = model.dynamics.disagreement(obs, actions).mean().item()
        mean, _ = model.dynamics.predict(data.observations[index], data.actions[index])
        elite_mse[name] = ((mean[:, :, :-1] - data.next_observations[index]) ** 2).mean(1)  # (elite, dimension)
    for name in models:
        worst_ratio[name] = float((elite_mse[name] / elite_mse["none"]).max())
    assert worst_ratio["mi"] <= 1.25, worst_ratio
    assert off_support["mi"] >= 1.15 * off_support["none"], off_support
    # the trust region is what holds fidelity: without it the elites disagree more, and lose it
    assert off_support["unanchored"] >= 2.0 * off_support["none"] and worst_ratio["unanchored"] > 1.25, worst_ratio
    assert off_support["literal"] < 2.0 * off_support["none"], off_support  # the literal scoring falls short
    assert models["mi"].dynamics_stats["grad_norm_ratio"] > 0.05  # L_div moves the models


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs CUDA")
def test_cuda(dataset):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, device="cuda", **TINY)
    model.learn(20)
    assert next(model.policy.parameters()).is_cuda and model.dynamics.device.type == "cuda"
    assert rollout_actions(model).shape == (15, 1)


if __name__ == "__main__":  # pragma: no cover
    pytest.main([os.path.abspath(__file__), "-v"])


def test_termination_rule_follows_env_kwargs():
    from sb3_modap.datasets import collect_dataset

    hopper = collect_dataset("Hopper-v5", "random", 300, f"test/hopper/random{uuid.uuid4().hex[:6]}-v0")
    fallen = th.zeros(1, 11)  # torso height 0: unhealthy
    action = th.zeros(1, 3)
    for kwargs, terminates in (({}, True), ({"terminate_when_unhealthy": False}, False)):
        model = MoDAP("MlpGruPolicy", gym.make("Hopper-v5", **kwargs), dataset=hopper, **TINY)
        assert bool(model._termination(fallen, action, fallen)) is terminates
    if "test/MyHopper-v0" not in gym.registry:
        gym.register("test/MyHopper-v0", entry_point="gymnasium.envs.mujoco.hopper_v5:HopperEnv", max_episode_steps=1000)
    with pytest.warns(UserWarning, match="collected on Hopper-v5"):
        MoDAP("MlpGruPolicy", gym.make("test/MyHopper-v0"), dataset=hopper, **TINY)

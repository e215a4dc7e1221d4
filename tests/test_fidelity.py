"""The diversity regularisers keep every elite faithful on every dimension of the data, and diverse off it."""

import uuid

import minari
import numpy as np
import pytest
import torch as th
from minari.data_collector import EpisodeBuffer

from sb3_modap import MoDAP
from sb3_modap.modap.diagnostics import fidelity_summary

PRECISE_NOISE, NOISY_NOISE = 1e-3, 0.3


def precise_and_noisy_dataset(
    n_episodes: int = 40, length: int = 50, action_bound: float = 1.0, pull: float = 0.8, gain: float = 0.05
) -> minari.MinariDataset:
    """Pendulum-shaped data: dimension 0 integrates the action almost without noise (predicted almost exactly),
    dimension 1 is mostly noise, dimension 2 a slow drift. The data's actions stay in [-0.3, 0.3] of [-2, 2]: the
    policy's rollouts, and the models, go where the data say nothing."""
    rng = np.random.default_rng(0)
    buffers = []
    for i in range(n_episodes):
        obs = np.zeros((length + 1, 3), np.float32)
        obs[0] = [rng.uniform(-0.2, 0.2), rng.normal(0, 0.5), rng.uniform(-1, 1)]
        actions = rng.uniform(-action_bound, action_bound, (length, 1)).astype(np.float32)
        for t in range(length):
            s = obs[t]
            obs[t + 1, 0] = pull * s[0] + gain * actions[t, 0] + rng.normal(0, PRECISE_NOISE)
            obs[t + 1, 1] = 0.5 * s[1] + rng.normal(0, NOISY_NOISE)
            obs[t + 1, 2] = np.clip(s[2] + 0.1 * rng.normal(), -1.5, 1.5)
        rewards = -(obs[1:, 0] ** 2) + 0.01 * rng.normal(size=length)
        buffers.append(
            EpisodeBuffer(
                id=i, observations=obs, actions=actions, rewards=rewards, terminations=np.zeros(length, bool),
                truncations=np.eye(length, dtype=bool)[-1], infos={},
            )
        )  # fmt: skip
    return minari.create_dataset_from_buffers(
        f"test/precise-noisy/{uuid.uuid4().hex[:8]}-v0", buffers, env="Pendulum-v1", algorithm_name="test"
    )


def per_elite_mse(model: MoDAP, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    mean, _ = model.dynamics.predict(obs, actions)
    return ((mean[:, :, :-1] - next_obs) ** 2).mean(1)  # (n_models, obs_dim)


def standardized_disagreement(model: MoDAP, obs: np.ndarray, actions: np.ndarray, data_var: np.ndarray) -> float:
    mean, _ = model.dynamics.predict(obs, actions)
    return float((mean[:, :, :-1].var(0) / data_var).mean())


@pytest.mark.slow
def test_regularisers_keep_the_precise_dimension_and_diversify_off_the_data(tmp_path):
    dataset = precise_and_noisy_dataset()
    settings = dict(
        n_models=3, n_init_models=4, rollout_length=5, rollout_batch_size=500, rollout_freq=100, batch_size=64,
        diversity_batch_size=128, model_update_steps=40, policy_kwargs=dict(net_arch=[32, 32], gru_hidden_size=8),
        seed=0, device="cpu",
    )  # fmt: skip
    pretrained = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, dynamics_kwargs=dict(net_arch=[64, 64]), **settings)
    pretrained.pretrain_dynamics()
    pretrained.dynamics.save(str(tmp_path / "ensemble.pt"))
    models = {
        name: MoDAP(
            "MlpGruPolicy", "Pendulum-v1", dataset=dataset, dynamics=str(tmp_path / "ensemble.pt"), **kwargs, **settings
        )
        for name, kwargs in {
            "frozen": dict(diversity_regularizer=None),
            "mi": dict(diversity_regularizer="mi"),
            "mi_unanchored": dict(diversity_regularizer="mi", fidelity_coef=0.0),
            "disagreement": dict(diversity_regularizer="disagreement"),
        }.items()
    }
    for model in models.values():
        model.learn(501)

    data = models["frozen"].real_buffer.data
    index = np.random.default_rng(1).choice(data.n_transitions, 1500, replace=False)
    obs, actions, next_obs = data.observations[index], data.actions[index], data.next_observations[index]
    # off the data: the data's states with actions the data never took
    magnitude = np.random.default_rng(2).uniform(1.2, 2.0, (len(obs), 1))
    off_actions = (magnitude * np.sign(np.random.default_rng(3).normal(size=(len(obs), 1)))).astype(np.float32)
    data_var = data.observations.var(0)

    frozen_mse = per_elite_mse(models["frozen"], obs, actions, next_obs)
    ratio = {
        name: per_elite_mse(models[name], obs, actions, next_obs) / frozen_mse
        for name in ("mi", "mi_unanchored", "disagreement")
    }
    disagreement = {name: standardized_disagreement(m, obs, off_actions, data_var) for name, m in models.items()}
    # the regulariser acts: unanchored, it damages the precise dimension (0.2.0's failure), and it moves the models
    assert ratio["mi_unanchored"][:, 0].max() > 1.25, ratio
    # with the trust region every elite stays within +25% on every dimension, and disagrees more off the data
    assert ratio["mi"].max() <= 1.25, ratio
    assert disagreement["mi"] >= 1.5 * disagreement["frozen"], disagreement
    assert disagreement["mi_unanchored"] >= disagreement["mi"], disagreement  # the price of fidelity
    # pushed apart off the data's actions only, the elites meet both targets: within +25%, and 2x the frozen spread
    assert ratio["disagreement"].max() <= 1.25, ratio
    assert disagreement["disagreement"] >= 2.0 * disagreement["frozen"], disagreement
    # the logged summary names the worst elite-dimension the same way
    logged = models["mi"].dynamics_stats
    assert logged["fidelity_worst_ratio"] >= 1.0 and 0 <= logged["fidelity_worst_dim"] <= 3


def test_fidelity_summary_names_the_worst_dimension():
    ratios = th.tensor([[1.0, 1.1, 0.9, 1.0], [1.0, 3.0, 1.2, 1.4]])
    summary = fidelity_summary(ratios)
    assert summary["fidelity_worst_ratio"] == pytest.approx(3.0) and summary["fidelity_worst_dim"] == 1.0


def test_fidelity_reference_is_saved_and_measured(tmp_path):
    """The reference is set before the first model update, travels with the zip and the ensemble file, and the
    trust region is a loss with gradients that is zero at the reference."""
    dataset = precise_and_noisy_dataset(n_episodes=4, length=20)
    model = MoDAP(
        "MlpGruPolicy", "Pendulum-v1", dataset=dataset, n_models=2, n_init_models=3, rollout_length=3, rollout_batch_size=32,
        rollout_freq=10, batch_size=16, diversity_batch_size=16, model_update_steps=2, seed=0, device="cpu",
        policy_kwargs=dict(net_arch=[8], gru_hidden_size=4), dynamics_kwargs=dict(net_arch=[8], max_epochs=2),
    )  # fmt: skip
    model.pretrain_dynamics()
    assert not model.dynamics.has_reference
    batch = model.real_buffer.sample_transitions(32)
    model.dynamics.set_reference()
    at_reference = model.dynamics.fidelity_loss(batch.observations, batch.actions)
    assert at_reference.item() == 0.0 and at_reference.requires_grad
    model.learn(21)
    moved = model.dynamics.fidelity_loss(batch.observations, batch.actions).item()
    assert moved > 0.0
    for path in (tmp_path / "model.zip", tmp_path / "ensemble.pt"):
        if path.suffix == ".zip":
            model.save(path)
            dynamics = MoDAP.load(path, device="cpu").dynamics
        else:
            model.dynamics.save(str(path))
            dynamics = type(model.dynamics).load(str(path), device="cpu")
        assert dynamics.has_reference
        assert dynamics.fidelity_loss(batch.observations, batch.actions).item() == pytest.approx(moved, rel=1e-5)
    # the reference moves with the ensemble (buffers), and copies keep it
    copied = model.dynamics.copy_for(3, 1, "cpu")
    assert copied.has_reference and copied.fidelity_loss(batch.observations, batch.actions).item() == pytest.approx(moved)
    copied.double()
    assert all(buffer.dtype == th.float64 for buffer in copied.reference.buffers())
    ratios = model.dynamics.fidelity_ratios(batch.observations, batch.actions, batch.next_observations, batch.rewards)
    assert ratios.shape == (2, 4) and bool((ratios > 0).all())
    assert set(model.dynamics_stats) >= {"fidelity_worst_ratio", "fidelity_worst_dim", "disagreement_std_data"}

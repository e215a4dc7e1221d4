"""Evaluation without a simulator, the logged pre-training of the ensemble and the normalised scores of evaluations."""

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.logger import configure
from test_modap import TINY as MODAP_TINY
from test_modap import make_pendulum_dataset

from sb3_modap import MoDAP
from sb3_modap.common.callbacks import NormalizedScoreCallback, OfflineEvalCallback
from sb3_modap.common.data import load_offline_data

# test_modap's settings, with evaluations at iteration ends and three epochs of pre-training
TINY = {**MODAP_TINY, "rollout_freq": 20, "dynamics_kwargs": dict(net_arch=[16], max_epochs=3)}


@pytest.fixture(scope="module")
def dataset():
    return make_pendulum_dataset()


def test_offline_eval_and_pretraining_are_logged(dataset, tmp_path):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = OfflineEvalCallback(eval_freq=20, n_starts=5, horizon=8)
    model.learn(40, callback=callback, log_interval=None)
    log = pd.read_csv(tmp_path / "progress.csv")

    # pre-training: one row per epoch, then the elites
    epochs = log.dropna(subset=["dynamics_pretrain/holdout_nll"])
    assert epochs["dynamics_pretrain/epoch"].tolist() == [1, 2, 3]
    assert (epochs["dynamics_pretrain/holdout_mse"] > 0).all()
    elites = log["dynamics_pretrain/elites"].dropna().tolist()
    assert elites == [str(model.dynamics.elite_indices.tolist())]
    best = model.dynamics.holdout_mse[model.dynamics.elite_indices].mean().item()
    assert log["dynamics_pretrain/elite_holdout_mse"].dropna().item() == pytest.approx(best, rel=1e-5)

    # two offline evaluations, at 20 and 40 gradient steps
    evals = log.dropna(subset=["offline_eval/model_return"])
    assert evals["time/total_timesteps"].tolist() == [20, 40]
    data = model.real_buffer.data
    for _, row in evals.iterrows():
        # 8 model steps of Pendulum (never terminates), each reward within the data's range
        assert row["offline_eval/model_episode_length"] == 8
        assert 8 * data.rewards.min() - 1e-3 <= row["offline_eval/model_return"] <= 8 * data.rewards.max() + 1e-3
        assert row["offline_eval/model_normalized_score"] == pytest.approx(
            model.normalized_score(row["offline_eval/model_return"]), rel=1e-5
        )
        assert np.isfinite(row["offline_eval/initial_value"])
        assert row["offline_eval/td_mse"] >= row["offline_eval/td_error"] ** 2 > 0
    assert callback.results["model_return"] == evals["offline_eval/model_return"].iloc[-1]


def test_offline_eval_is_reproducible_and_leaves_the_rng_alone(dataset):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    model.learn(20)
    callback = OfflineEvalCallback(eval_freq=1, n_starts=4, horizon=6, seed=3)
    callback.init_callback(model)
    state = th.get_rng_state()
    first = callback.evaluate()
    assert th.equal(state, th.get_rng_state())
    assert callback.evaluate() == first
    other = OfflineEvalCallback(n_starts=4, horizon=6, seed=4)
    other.init_callback(model)
    assert other.evaluate()["model_return"] != first["model_return"]
    # a held-out dataset of its own for the TD error
    held_out = OfflineEvalCallback(metrics=["td_error"], eval_dataset=load_offline_data(make_pendulum_dataset(n_episodes=3)))
    held_out.init_callback(model)
    assert set(held_out.evaluate()) == {"td_error", "td_mse"}


def test_offline_eval_measures_the_acting_actor(dataset):
    """With an averaged actor, model_return and initial_value measure it, as predict acts; td_error the critics."""
    settings = {**TINY, "seed": 2}

    def evaluate(model):
        callback = OfflineEvalCallback(n_starts=4, horizon=6, seed=3)
        callback.init_callback(model)
        return callback

    averaged = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, actor_average_tau=0.5, **settings).learn(20)
    trained_only = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, actor_average_tau=0.0, **settings).learn(20)
    acting = evaluate(averaged).evaluate()
    with averaged.policy.trained_actor_acting():
        trained = evaluate(averaged).evaluate()
    # training is the same with and without the average, so the trained actor's measures are those of a run without
    assert trained == evaluate(trained_only).evaluate()
    assert acting["model_return"] != trained["model_return"]
    assert acting["initial_value"] != trained["initial_value"]
    assert acting["td_error"] == trained["td_error"]


def test_offline_eval_arguments():
    with pytest.raises(ValueError, match="Unknown metrics"):
        OfflineEvalCallback(metrics=["return"])
    with pytest.raises(ValueError, match="positive"):
        OfflineEvalCallback(eval_freq=0)
    with pytest.raises(TypeError, match="needs a model-based offline algorithm"):
        OfflineEvalCallback().init_callback(SAC("MlpPolicy", "Pendulum-v1"))


def test_normalized_scores_stored_with_each_evaluation(dataset, tmp_path):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    eval_callback = EvalCallback(
        gym.make("Pendulum-v1"),
        eval_freq=20,
        n_eval_episodes=2,
        log_path=str(tmp_path),
        callback_after_eval=NormalizedScoreCallback(),
        verbose=0,
    )
    model.learn(40, callback=eval_callback)
    with np.load(tmp_path / "evaluations.npz") as file:
        assert file["results"].shape == file["normalized_results"].shape == (2, 2)
        np.testing.assert_allclose(file["normalized_results"], model.normalized_score(file["results"]))
        assert file["timesteps"].tolist() == [20, 40]


def test_learn_with_a_progress_bar_and_callbacks():
    """``learn(progress_bar=True)`` with a user callback: every callback is initialised once and called per step."""
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_modap import MoDAP

    class Counting(BaseCallback):
        def __init__(self):
            super().__init__()
            self.inits, self.steps = 0, 0

        def _init_callback(self) -> None:
            self.inits += 1

        def _on_step(self) -> bool:
            self.steps += 1
            return True

    model = MoDAP(
        "MlpGruPolicy", "Pendulum-v1", n_models=2, n_init_models=3, rollout_batch_size=64, rollout_freq=8, batch_size=16,
        policy_kwargs=dict(net_arch=[16], gru_hidden_size=8), dynamics_kwargs=dict(net_arch=[16], max_epochs=1), seed=0,
    )  # fmt: skip
    counting = Counting()
    model.learn(16, callback=[counting], progress_bar=True)
    assert (counting.inits, counting.steps, model.num_timesteps) == (1, 16, 16)

"""
Callbacks for offline training: evaluation without a simulator (:class:`OfflineEvalCallback`) and the normalised
score stored with each ``EvalCallback`` evaluation (:class:`NormalizedScoreCallback`).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from typing import Any

import minari
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback

from sb3_modap.common.buffers import masked_mean
from sb3_modap.common.data import OfflineData, load_offline_data
from sb3_modap.common.recurrent.buffers import OfflineSegmentBuffer
from sb3_modap.common.rollout import model_rollout
from sb3_modap.common.termination import get_termination_fn
from sb3_modap.common.type_aliases import SegmentSamples

__all__ = ["OFFLINE_EVAL_METRICS", "NormalizedScoreCallback", "OfflineEvalCallback", "attach_normalized_scores"]

#: What :class:`OfflineEvalCallback` can measure.
OFFLINE_EVAL_METRICS = ("model_return", "initial_value", "td_error")
# Longest model rollout of the model-based return when the data's episodes are longer (D4RL's horizon).
_MAX_HORIZON = 1000


class OfflineEvalCallback(BaseCallback):
    """
    Evaluate the policy without a simulator, every ``eval_freq`` gradient steps, logged under ``offline_eval/``.

    ``model_return`` and ``initial_value`` measure the actor that ``predict`` acts with (the averaged one of
    ``actor_average_tau > 0``), ``td_error`` the critics against the soft target they train on.

    - ``model_return``: the return of the policy in the elite models, rolled out for ``horizon`` steps from episode
      start states of the dataset (``offline_eval/model_return``, its normalised score ``model_normalized_score``
      when the dataset has reference scores, ``model_discounted_return`` and ``model_episode_length``);
    - ``initial_value``: the critics' estimate ``E_a~pi min_i Q_i(s_0, a)`` at the same start states
      (``offline_eval/initial_value``), to compare with ``model_discounted_return``;
    - ``td_error``: the critics' mean absolute TD error (and its square, ``td_mse``) on held-out real transitions,
      with the soft target of training: those of ``eval_dataset`` when given, else the transitions the dynamics
      ensemble held out when it was fitted (the critics do train on them: hold out a dataset of your own, e.g. one
      imported from another part of the data, for a true held-out error).

    Works with the algorithms of this package that have a ``real_buffer``, ``dynamics`` and a recurrent policy
    (``MoDAP``). In the zoo: ``callback: [{sb3_modap.common.callbacks.OfflineEvalCallback: {eval_freq: 10000}}]``.

    :param eval_freq: gradient steps between evaluations
    :param metrics: what to measure, among :data:`OFFLINE_EVAL_METRICS`
    :param n_starts: episode start states used (all the dataset's when it has fewer)
    :param horizon: model rollout length of ``model_return``; default: the dataset's longest episode, at most 1000
    :param eval_dataset: held-out data for ``td_error``: a Minari dataset id, a ``MinariDataset`` or ``OfflineData``
    :param n_transitions: transitions of the TD error (at most)
    :param seed: seed of the start states and of the rollouts' sampling (the same at every evaluation)
    :param verbose: 1 prints the results
    """

    # a model-based offline algorithm (MoDAP): its buffers, ensemble and recurrent policy are read
    model: Any

    def __init__(
        self,
        eval_freq: int = 10_000,
        metrics: Sequence[str] = OFFLINE_EVAL_METRICS,
        n_starts: int = 100,
        horizon: int | None = None,
        eval_dataset: str | minari.MinariDataset | OfflineData | None = None,
        n_transitions: int = 10_000,
        seed: int = 0,
        verbose: int = 0,
    ):
        super().__init__(verbose=verbose)
        unknown = set(metrics) - set(OFFLINE_EVAL_METRICS)
        if unknown:
            raise ValueError(f"Unknown metrics {sorted(unknown)}: choose among {OFFLINE_EVAL_METRICS}")
        if eval_freq < 1 or n_starts < 1 or n_transitions < 1 or (horizon is not None and horizon < 1):
            raise ValueError("eval_freq, n_starts, n_transitions and horizon must be positive")
        self.eval_freq, self.metrics, self.n_starts = eval_freq, tuple(metrics), n_starts
        self.horizon, self.eval_dataset, self.n_transitions, self.seed = horizon, eval_dataset, n_transitions, seed
        self.results: dict[str, float] = {}
        self._eval_buffer: OfflineSegmentBuffer | None = None

    def _init_callback(self) -> None:
        # real_buffer is a property that loads the data: look it up on the class
        missing = [name for name in ("dynamics", "rollout_length") if not hasattr(self.model, name)]
        missing += [] if hasattr(type(self.model), "real_buffer") else ["real_buffer"]
        if missing:
            raise TypeError(
                f"OfflineEvalCallback needs a model-based offline algorithm (MoDAP); {type(self.model).__name__} "
                f"has no {', '.join(missing)}"
            )

    def _on_step(self) -> bool:
        if self.n_calls % self.eval_freq == 0:
            self.evaluate()
        return True

    # ------------------------------------------------------------------ the measures
    def _generator(self) -> th.Generator:
        return th.Generator(device=self.model.device).manual_seed(self.seed)

    def _start_segments(self) -> SegmentSamples:
        """Segments from up to ``n_starts`` episode starts of the dataset (zero GRU states and previous actions)."""
        buffer = self.model.real_buffer
        starts = np.asarray(buffer.data.episode_starts)
        if len(starts) > self.n_starts:
            starts = np.sort(np.random.default_rng(self.seed).choice(starts, self.n_starts, replace=False))
        return buffer.segments(th.as_tensor(starts, device=buffer.device))

    @th.no_grad()
    def model_return(self) -> dict[str, float]:
        """
        :return: the policy's (stochastic) return in the elite models from the dataset's start states
        """
        model = self.model
        data = model.real_buffer.data
        horizon = self.horizon or int(min(data.episode_lengths.max(), _MAX_HORIZON))
        termination = get_termination_fn(model.env_spec or model.env_id, getattr(model, "termination_fn", None))
        model.policy.set_training_mode(False)
        segments, _ = model_rollout(
            model.policy,
            model.dynamics,
            self._start_segments(),
            horizon,
            termination,
            obs_clip_margin=getattr(model, "obs_clip_margin", 0.1),
            generator=self._generator(),
            actor=model.policy.acting_actor,
        )
        rewards = segments.rewards * segments.masks  # (n_starts, horizon)
        discounts = model.gamma ** th.arange(horizon, device=rewards.device, dtype=rewards.dtype)
        returns = rewards.sum(1)
        results = {
            "model_return": float(returns.mean()),
            "model_return_std": float(returns.std(unbiased=False)),
            "model_discounted_return": float((rewards * discounts).sum(1).mean()),
            "model_episode_length": float(segments.masks.sum(1).mean()),
        }
        score = model.normalized_score(results["model_return"])
        if score is not None:
            results["model_normalized_score"] = float(score)
        return results

    @th.no_grad()
    def initial_value(self) -> dict[str, float]:
        """
        :return: the critics' value estimate at the dataset's start states, for actions of the policy
        """
        policy = self.model.policy
        policy.set_training_mode(False)
        start = self._start_segments()
        obs, previous = start.observations[:, :1], start.previous_actions.unsqueeze(1)
        actor = policy.acting_actor
        actor_latent = actor.encoder(obs, previous, start.actor_hidden)
        critic_latent = policy.critic.encoder(obs, previous, start.critic_hidden)
        actions, _ = actor.action_log_prob(obs, actor_latent)
        values = policy.critic(obs, critic_latent, actions).min(dim=0).values
        return {"initial_value": float(values.mean())}

    def _held_out_segments(self) -> SegmentSamples:
        model = self.model
        generator = np.random.default_rng(self.seed)
        if self.eval_dataset is not None:
            if self._eval_buffer is None:
                data = self.eval_dataset
                if not isinstance(data, OfflineData):
                    data = load_offline_data(data, model.observation_space, model.action_space)
                assert isinstance(model.action_space, spaces.Box)
                self._eval_buffer = OfflineSegmentBuffer(
                    data, model.rollout_length, model.action_space, model.policy.gru_hidden_size, model.device
                )
            buffer = self._eval_buffer
            # the GRU states before each transition, with the current encoders
            buffer.refresh_hidden(model.policy.actor.encoder, model.policy.critic.encoder)
            indices = np.arange(len(buffer))
        else:
            buffer = model.real_buffer
            holdout = getattr(model.dynamics, "holdout_indices", None)
            if holdout is None:
                warnings.warn(
                    "The dynamics ensemble's holdout split is not known (a loaded model): the TD error is measured on "
                    "random training transitions. Pass eval_dataset= for held-out data."
                )
            indices = np.arange(len(buffer)) if holdout is None else np.asarray(holdout)
        if len(indices) > self.n_transitions:
            indices = generator.choice(indices, self.n_transitions, replace=False)
        return buffer.segments(th.as_tensor(np.asarray(indices), device=buffer.device))

    @th.no_grad()
    def td_error(self) -> dict[str, float]:
        """
        :return: the critics' TD error on held-out real transitions, with the soft target SAC trains on
        """
        model, policy = self.model, self.model.policy
        policy.set_training_mode(False)
        batch = self._held_out_segments()
        previous = th.cat([batch.previous_actions.unsqueeze(1), batch.actions], dim=1)
        actor_latent = policy.actor.encoder(batch.observations, previous, batch.actor_hidden)
        critic_latent = policy.critic.encoder(batch.observations, previous, batch.critic_hidden)
        target_latent = policy.critic_target.encoder(batch.observations, previous, batch.critic_hidden)[:, 1:]
        obs, next_obs = batch.observations[:, :-1], batch.observations[:, 1:]
        next_actions, next_log_prob = policy.actor.action_log_prob(next_obs, actor_latent[:, 1:])
        log_ent_coef = getattr(model, "log_ent_coef", None)
        ent_coef = th.exp(log_ent_coef) if log_ent_coef is not None else model.ent_coef_tensor
        next_q = policy.critic_target(next_obs, target_latent, next_actions).min(dim=0).values - ent_coef * next_log_prob
        target_q = batch.rewards + (1.0 - batch.terminations) * model.gamma * next_q
        errors = policy.critic(obs, critic_latent[:, :-1], batch.actions) - target_q  # (n_critics, B, k)
        return {
            "td_error": float(np.mean([masked_mean(e.abs(), batch.masks).item() for e in errors])),
            "td_mse": float(np.mean([masked_mean(e**2, batch.masks).item() for e in errors])),
        }

    def evaluate(self) -> dict[str, float]:
        """
        Measure the chosen metrics now and log them under ``offline_eval/``.

        :return: the results, also kept in :attr:`results`
        """
        results: dict[str, float] = {}
        # rollouts and sampled actions draw from torch's global generator: keep the training run's randomness as is
        devices = [self.model.device] if self.model.device.type == "cuda" else []
        with th.random.fork_rng(devices=devices):
            th.manual_seed(self.seed)
            for metric in self.metrics:
                results.update(getattr(self, metric)())
        self.results = results
        for key, value in results.items():
            self.logger.record(f"offline_eval/{key}", value)
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)
        if self.verbose >= 1:
            print(
                f"Offline evaluation at {self.num_timesteps} steps: " + ", ".join(f"{k}={v:.4g}" for k, v in results.items())
            )
        return results


class NormalizedScoreCallback(BaseCallback):
    """
    Store the normalised score of every evaluation next to the returns of an ``EvalCallback``: its ``evaluations.npz``
    gets ``normalized_results`` (the D4RL-normalised score of each episode, shaped like ``results``), so that curves
    can be drawn in normalised units (``python -m rl_zoo3.plots.all_plots ... -k normalized_results``).

    Give it as ``EvalCallback(..., callback_after_eval=NormalizedScoreCallback())`` (the zoo does it for MoDAP);
    nothing is written when the dataset has no reference scores or the ``EvalCallback`` has no ``log_path``.
    """

    parent: EvalCallback
    model: Any  # an OfflineAlgorithm: its normalized_score is read

    def _on_step(self) -> bool:
        parent = self.parent
        if not isinstance(parent, EvalCallback):
            raise TypeError("NormalizedScoreCallback must be an EvalCallback's callback_after_eval")
        if parent.log_path is None or not parent.evaluations_results:
            return True
        scores = self.model.normalized_score(np.asarray(parent.evaluations_results, dtype=np.float64))
        if scores is None:
            return True
        path = parent.log_path if parent.log_path.endswith(".npz") else parent.log_path + ".npz"
        stored: dict[str, Any] = {}
        if os.path.isfile(path):
            with np.load(path) as file:
                stored = {key: file[key] for key in file.files}
        np.savez(parent.log_path, **{**stored, "normalized_results": scores})
        return True


def attach_normalized_scores(eval_callback: EvalCallback) -> EvalCallback:
    """
    Add a :class:`NormalizedScoreCallback` after each evaluation of ``eval_callback`` (kept with one it already has).

    :param eval_callback: the ``EvalCallback``
    :return: the same callback
    """
    recorder = NormalizedScoreCallback()
    existing = eval_callback.callback
    eval_callback.callback = recorder if existing is None else CallbackList([existing, recorder])
    eval_callback.callback.parent = eval_callback
    recorder.parent = eval_callback
    return eval_callback

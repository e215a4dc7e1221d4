"""Diversity regularisers of the dynamics ensemble: the paper's mutual-information objective and the base class."""

from __future__ import annotations

import math
import warnings
from abc import ABC, abstractmethod
from typing import Any

import torch as th

from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.recurrent.policies import MlpGruPolicy
from sb3_modap.common.termination import TerminationFn, never_terminate
from sb3_modap.common.type_aliases import SegmentSamples


class DiversityRegularizer(ABC):
    """
    A loss on the dynamics ensemble computed from policy rollouts, minimised together with the MLE loss.

    Subclass it and pass an instance as ``MoDAP(..., diversity_regularizer=...)``. The instance is pickled into the
    model's zip, so keep its attributes plain settings (no tensors, no references to the model).
    """

    rollout_length: int | None = None

    @abstractmethod
    def loss(
        self,
        dynamics: DynamicsEnsemble,
        policy: MlpGruPolicy,
        start: SegmentSamples,
        termination_fn: TerminationFn = never_terminate,
    ) -> tuple[th.Tensor, dict[str, float]]:
        """
        :param dynamics: the ensemble (its elites are regularised)
        :param policy: the current policy, held fixed
        :param start: dataset start states with their recurrent states (``observations[:, 0]``, ``previous_actions``,
            ``actor_hidden``)
        :param termination_fn: the rollout termination function
        :return: a scalar loss with gradients into the elites, and statistics to log under ``dynamics/``
        """

    def get_settings(self) -> dict[str, Any]:
        """Settings shown in logs and saved with the model."""
        return dict(vars(self))


class MutualInformationRegularizer(DiversityRegularizer):
    """
    MoDAP's objective (Eq. 4): make the generating model identifiable from its own rollouts.

    For each elite ``m``, a ``k``-step trajectory ``tau`` is generated with reparameterised samples
    ``y_t = mu_m + sigma_m * eps`` of ``[s_{t+1} - s_t, r_t]`` (normalised), actions from the current actor treated
    as inputs (no gradient into the policy). Every elite ``m'`` scores it, ``l_m'(tau) = sum_t log P_m'(y_t | s_t, a_t)``;
    the policy terms of ``p(tau | m)`` are the same for every ``m'`` and cancel, so with a uniform prior

    ``log p(tau) - log p(tau | m) = logsumexp_m' l_m'(tau) - log n - l_m(tau)``,

    and the loss is its mean over trajectories and generating models. Log-likelihoods are computed in the
    normalised target space (the change of units is the same for every ``m'`` and cancels as well). Per-step
    log-likelihoods are clamped to ``[-log_prob_clip, log_prob_clip]`` before summing, so that one far-off
    prediction cannot dominate the posterior with an exploding gradient. Steps after a predicted termination
    do not count.

    :param rollout_length: ``k`` (``None``: the algorithm's ``rollout_length``)
    :param log_prob_clip: bound of the per-step log-likelihoods
    :param obs_clip_margin: widening of the state clipping range, as in the rollout generator
    :param obs_margin: deprecated name of ``obs_clip_margin``
    """

    def __init__(
        self,
        rollout_length: int | None = None,
        log_prob_clip: float = 100.0,
        obs_clip_margin: float = 0.1,
        obs_margin: float | None = None,
    ):
        if obs_margin is not None:
            warnings.warn("obs_margin is deprecated: use obs_clip_margin", DeprecationWarning, stacklevel=2)
            obs_clip_margin = obs_margin
        self.rollout_length = rollout_length
        self.log_prob_clip = log_prob_clip
        self.obs_clip_margin = obs_clip_margin

    def __setstate__(self, state: dict[str, Any]) -> None:
        # zips written by 0.1.0 pickled the margin under its old name
        if "obs_margin" in state:
            state["obs_clip_margin"] = state.pop("obs_margin")
        self.__dict__.update(state)

    def loss(
        self,
        dynamics: DynamicsEnsemble,
        policy: MlpGruPolicy,
        start: SegmentSamples,
        termination_fn: TerminationFn = never_terminate,
    ) -> tuple[th.Tensor, dict[str, float]]:
        n_models, batch = dynamics.n_models, len(start.previous_actions)
        k = self.rollout_length or start.actions.shape[1]
        device = start.observations.device
        # one trajectory per (generating model, start), flattened generator-major: (n_models * batch, ...)
        generator_index = th.arange(n_models, device=device).repeat_interleave(batch)
        obs = start.observations[:, 0].repeat(n_models, 1)
        previous = start.previous_actions.repeat(n_models, 1)
        hidden = start.actor_hidden.repeat(n_models, 1)
        alive = th.ones(n_models, batch, device=device)
        log_lik = th.zeros(n_models, n_models, batch, device=device)  # (generator m, scorer m', batch)
        for _ in range(k):
            with th.no_grad():
                scaled_action, hidden = policy.actor.step(obs.detach(), previous, hidden)
            action = policy.unscale_action_tensor(scaled_action)
            # every elite scores every trajectory's step: mean, logstd (scorer, generator * batch, out)
            step = dynamics.step(obs, action, generator_index, self.obs_clip_margin)
            step_ll = dynamics.normalized_log_prob(step.target.unsqueeze(0), step.mean, step.logstd)
            step_ll = step_ll.clamp(-self.log_prob_clip, self.log_prob_clip).reshape(n_models, n_models, batch)
            log_lik = log_lik + step_ll.transpose(0, 1) * alive.unsqueeze(1)
            with th.no_grad():
                terminated = termination_fn(obs, action, step.next_obs).float().reshape(n_models, batch)
            alive = alive * (1.0 - terminated)
            obs, previous = step.next_obs, scaled_action
        diagonal = th.arange(n_models, device=device)
        log_posterior = log_lik[diagonal, diagonal] - th.logsumexp(log_lik, dim=1)  # (generator, batch)
        loss = -(log_posterior.mean()) - math.log(n_models)
        accuracy = (log_lik.argmax(dim=1) == diagonal.unsqueeze(1)).float().mean()
        return loss, {"diversity_loss": loss.item(), "posterior_accuracy": accuracy.item()}


def make_diversity_regularizer(
    regularizer: str | DiversityRegularizer | None, obs_clip_margin: float = 0.1
) -> DiversityRegularizer | None:
    """
    :param regularizer: ``"mi"`` (or ``"mutual_information"``), ``None`` (or ``"none"``, ``"maple"``: no regulariser,
        MAPLE-style frozen models) or an instance
    :param obs_clip_margin: state clipping margin given to a regulariser made from a name
    :return: the regulariser instance, or ``None``
    """
    if regularizer is None or isinstance(regularizer, DiversityRegularizer):
        return regularizer
    if isinstance(regularizer, str) and regularizer.lower() in ("mi", "mutual_information"):
        return MutualInformationRegularizer(obs_clip_margin=obs_clip_margin)
    if isinstance(regularizer, str) and regularizer.lower() in ("none", "maple"):
        return None
    raise ValueError(
        f"Unknown diversity_regularizer {regularizer!r}: use 'mi' (MoDAP), None (MAPLE-style) "
        "or an instance of sb3_modap.common.diversity.DiversityRegularizer."
    )

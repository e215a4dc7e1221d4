"""Diversity regularisers of the dynamics ensemble: the paper's mutual-information objective and the base class."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any

import torch as th

from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.termination import TerminationFn, never_terminate
from sb3_modap.common.type_aliases import SegmentSamples

if TYPE_CHECKING:
    from sb3_modap.modap.policies import MlpGruPolicy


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
    :param obs_margin: widening of the state clipping range, as in the rollout generator
    """

    def __init__(self, rollout_length: int | None = None, log_prob_clip: float = 100.0, obs_margin: float = 0.1):
        self.rollout_length = rollout_length
        self.log_prob_clip = log_prob_clip
        self.obs_margin = obs_margin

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
        width = dynamics.obs_high - dynamics.obs_low
        low, high = dynamics.obs_low - self.obs_margin * width, dynamics.obs_high + self.obs_margin * width
        # one trajectory per (generating model, start): (n_models, batch, ...)
        obs = start.observations[:, 0].expand(n_models, -1, -1)
        previous = start.previous_actions.expand(n_models, -1, -1).reshape(n_models * batch, -1)
        hidden = start.actor_hidden.expand(n_models, -1, -1).reshape(n_models * batch, -1)
        alive = th.ones(n_models, batch, device=device)
        log_lik = th.zeros(n_models, n_models, batch, device=device)  # (generator m, scorer m', batch)
        diagonal = th.arange(n_models, device=device)
        for _ in range(k):
            with th.no_grad():
                scaled_action, hidden = policy.actor.step(obs.reshape(n_models * batch, -1).detach(), previous, hidden)
            action = policy.unscale_action_tensor(scaled_action).reshape(n_models, batch, -1)
            # every elite on every trajectory's step: (scorer, generator * batch, out)
            mean, logstd = dynamics.forward_normalized(
                obs.reshape(1, n_models * batch, -1).expand(n_models, -1, -1).reshape(n_models, n_models * batch, -1),
                action.reshape(1, n_models * batch, -1).expand(n_models, -1, -1),
            )
            mean = mean.reshape(n_models, n_models, batch, -1)  # (scorer, generator, batch, out)
            logstd = logstd.reshape(n_models, n_models, batch, -1)
            own_mean, own_logstd = mean[diagonal, diagonal], logstd[diagonal, diagonal]  # (generator, batch, out)
            target = own_mean + th.exp(own_logstd) * th.randn_like(own_mean)
            step_ll = dynamics.normalized_log_prob(target.unsqueeze(0), mean, logstd)  # (scorer, generator, batch)
            step_ll = step_ll.clamp(-self.log_prob_clip, self.log_prob_clip).transpose(0, 1)
            log_lik = log_lik + step_ll * alive.unsqueeze(1)
            next_obs, _ = dynamics.denormalize_target(obs, target)
            next_obs = next_obs.clamp(low, high)
            with th.no_grad():
                terminated = termination_fn(obs, action, next_obs).float()
            alive = alive * (1.0 - terminated)
            obs, previous = next_obs, scaled_action
        log_posterior = log_lik[diagonal, diagonal] - th.logsumexp(log_lik, dim=1)  # (generator, batch)
        loss = -(log_posterior.mean()) - math.log(n_models)
        accuracy = (log_lik.argmax(dim=1) == diagonal.unsqueeze(1)).float().mean()
        return loss, {"diversity_loss": loss.item(), "posterior_accuracy": accuracy.item()}


def make_diversity_regularizer(
    regularizer: str | DiversityRegularizer | None, obs_margin: float = 0.1
) -> DiversityRegularizer | None:
    """
    :param regularizer: ``"mi"`` (or ``"mutual_information"``), ``None`` (or ``"none"``, ``"maple"``: no regulariser,
        MAPLE-style frozen models) or an instance
    :param obs_margin: state clipping margin given to a regulariser made from a name
    :return: the regulariser instance, or ``None``
    """
    if regularizer is None or isinstance(regularizer, DiversityRegularizer):
        return regularizer
    if isinstance(regularizer, str) and regularizer.lower() in ("mi", "mutual_information"):
        return MutualInformationRegularizer(obs_margin=obs_margin)
    if isinstance(regularizer, str) and regularizer.lower() in ("none", "maple"):
        return None
    raise ValueError(
        f"Unknown diversity_regularizer {regularizer!r}: use 'mi' (MoDAP), None (MAPLE-style) "
        "or an instance of sb3_modap.common.diversity.DiversityRegularizer."
    )

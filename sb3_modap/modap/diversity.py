"""Diversity regularisers of the dynamics ensemble: the paper's mutual-information objective, an off-support
disagreement objective and the base class."""

from __future__ import annotations

import math
import warnings
from abc import ABC, abstractmethod
from typing import Any

import torch as th

from sb3_modap.common.dynamics import DynamicsEnsemble, ModelStep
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
    ) -> tuple[th.Tensor, dict[str, float | th.Tensor]]:
        """
        :param dynamics: the ensemble (its elites are regularised)
        :param policy: the current policy, held fixed
        :param start: dataset start states with their recurrent states (``observations[:, 0]``, ``previous_actions``,
            ``actor_hidden``)
        :param termination_fn: the rollout termination function
        :return: a scalar loss with gradients into the elites, and statistics to log under ``dynamics/`` (floats or
            0-d tensors: tensors stay on the device until the iteration's end)
        """

    def check(self, dynamics: DynamicsEnsemble) -> None:  # noqa: B027 (optional hook, no-op by default)
        """
        Refuse an ensemble this regulariser cannot score, before a model update's steps (which then skip the check).

        :param dynamics: the ensemble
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
    normalised target space (the change of units is the same for every ``m'`` and cancels as well), divided by
    ``temperature``. Per-step log-likelihoods are clamped to ``[-log_prob_clip, log_prob_clip]`` before summing, so
    that one far-off prediction cannot dominate the posterior with an exploding gradient. Steps after a predicted
    termination do not count.

    **Scoring.** ``"literal"`` scores with each elite's own Gaussian, ``P_m' = N(mu_m', sigma_m'^2)``: the paper's
    Eq. 4 as written. On deterministic data (MuJoCo) pre-trained elites predict stds far below the differences
    between their means, so each rollout is identified almost surely from the start, ``-log posterior ~ 0`` and the
    loss has no gradient: it trains the same models as no regulariser. ``"epistemic"`` (the default) scores every
    elite with one shared per-dimension scale, the elites' holdout RMSE of the mean prediction
    (:attr:`DynamicsEnsemble.epistemic_std`): ``l_m'(tau) = -sum_t ||(y_t - mu_m'(s_t, a_t)) / sigma_epi||^2 / 2``
    (the normalising constants are the same for every ``m'`` and cancel). It is the posterior of the generating
    model when each model's prediction is known only up to the error the data leave, so two models count as
    different where their means differ by more than the models' error on held-out data, and the loss keeps a
    gradient until they do. The policy terms still cancel (the scale does not depend on ``m'``). When the models
    are right (exact means, homoscedastic noise), the holdout RMSE is the noise std and both scorings agree. Its
    scale is smallest where the data are most precise, so the cheapest way to be identifiable is a small bias of
    each elite there (Hopper's height: per-elite error x497 without a trust region). ``"whitened"`` scores with one
    scale on every dimension, ``sqrt(temperature)`` times the data's spread of that target dimension
    (the targets are standardised): ``l_m'(tau) = -sum_t ||y_t - mu_m'(s_t, a_t)||^2 / (2 * temperature)``. No
    dimension is then cheaper to separate on than another in the data's own units, and the fidelity trust region
    holds every dimension on the data while the elites move apart where the data do not reach (``docs/diversity.md``).

    :param rollout_length: ``k`` (``None``: the algorithm's ``rollout_length``)
    :param log_prob_clip: bound of the per-step log-likelihoods
    :param obs_clip_margin: widening of the state clipping range, as in the rollout generator
    :param scoring: ``"epistemic"`` (shared holdout-error scale), ``"whitened"`` (one scale, the data's spread of each
        target dimension: the targets are standardised) or ``"literal"`` (each elite's own std, Eq. 4)
    :param temperature: log-likelihoods are divided by it (``> 1`` softens a saturated posterior; ``None``: 0.1 for
        the whitened scoring, a scale of 0.32 of the data's spread, measured in ``docs/diversity.md``; 1 otherwise)
    :param detach_states: score each generated step as a function of its own prediction only (no gradient through
        the model states that earlier steps generated)
    :param first_scored_step: steps before it are generated but not scored (``1``: not the steps taken from the
        dataset's own states, where ``L_MLE`` already holds the models; the last step is always scored)
    :param obs_margin: deprecated name of ``obs_clip_margin``
    :param action_source: the rollouts' actions: ``"policy"`` (the current actor's, the paper's) or ``"uniform"``
        (uniform in the action space: every step is then off the data's actions, where ``L_MLE`` and the fidelity
        trust region say nothing; pass ``first_scored_step=0`` to score the first step too)
    """

    SCORINGS = ("epistemic", "literal", "whitened")
    ACTION_SOURCES = ("policy", "uniform")
    WHITENED_TEMPERATURE = 0.1

    def __init__(
        self,
        rollout_length: int | None = None,
        log_prob_clip: float = 100.0,
        obs_clip_margin: float = 0.1,
        scoring: str = "epistemic",
        temperature: float | None = None,
        detach_states: bool = True,
        first_scored_step: int = 1,
        obs_margin: float | None = None,
        action_source: str = "policy",
    ):
        if obs_margin is not None:
            warnings.warn("obs_margin is deprecated: use obs_clip_margin", DeprecationWarning, stacklevel=2)
            obs_clip_margin = obs_margin
        if scoring not in self.SCORINGS:
            raise ValueError(f"scoring must be one of {self.SCORINGS}, got {scoring!r}")
        if temperature is None:
            temperature = self.WHITENED_TEMPERATURE if scoring == "whitened" else 1.0
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature!r}")
        if action_source not in self.ACTION_SOURCES:
            raise ValueError(f"action_source must be one of {self.ACTION_SOURCES}, got {action_source!r}")
        self.rollout_length = rollout_length
        self.log_prob_clip = log_prob_clip
        self.obs_clip_margin = obs_clip_margin
        self.scoring = scoring
        self.temperature = float(temperature)
        self.detach_states = detach_states
        self.first_scored_step = first_scored_step
        self.action_source = action_source

    def __setstate__(self, state: dict[str, Any]) -> None:
        # zips written by 0.1.0 pickled the margin under its old name, and scored literally
        if "obs_margin" in state:
            state["obs_clip_margin"] = state.pop("obs_margin")
        state.setdefault("scoring", "literal")
        state.setdefault("temperature", 1.0)
        state.setdefault("detach_states", False)
        state.setdefault("first_scored_step", 0)
        state.setdefault("action_source", "policy")
        self.__dict__.update(state)

    def __getstate__(self) -> dict[str, Any]:
        return {key: value for key, value in self.__dict__.items() if key != "_checked"}

    def get_settings(self) -> dict[str, Any]:
        return self.__getstate__()

    def check(self, dynamics: DynamicsEnsemble) -> None:
        if self.scoring != "epistemic":
            return
        # checked once per ensemble and measurement of its holdout errors: loss() calls it at every step
        measured = (id(dynamics), dynamics.holdout_mse_by_dim._version)
        if self.__dict__.get("_checked") == measured:
            return
        if not bool(th.isfinite(dynamics.epistemic_std).all()):
            raise ValueError(
                "The ensemble has no holdout errors (saved before sb3-modap 0.2.0?): call dynamics.set_holdout_errors(data) "
                "or refit it, or use MutualInformationRegularizer(scoring='literal')."
            )
        self.__dict__["_checked"] = measured

    def step_log_likelihood(self, dynamics: DynamicsEnsemble, step: ModelStep) -> th.Tensor:
        """
        Every elite's log-likelihood of each row's generated target, as this regulariser scores it.

        :param dynamics: the ensemble
        :param step: a :meth:`DynamicsEnsemble.step`
        :return: ``(n_models, batch)``, divided by ``temperature`` and clamped
        """
        target = step.target.unsqueeze(0)
        if self.scoring == "epistemic":
            log_lik = -0.5 * ((target - step.mean) / dynamics.epistemic_std).square().sum(-1)
        elif self.scoring == "whitened":
            # one scale for every dimension in the data's standardised units: no dimension is cheap to separate on
            log_lik = -0.5 * (target - step.mean).square().sum(-1)
        else:
            log_lik = dynamics.normalized_log_prob(target, step.mean, step.logstd)
        return (log_lik / self.temperature).clamp(-self.log_prob_clip, self.log_prob_clip)

    def loss(
        self,
        dynamics: DynamicsEnsemble,
        policy: MlpGruPolicy,
        start: SegmentSamples,
        termination_fn: TerminationFn = never_terminate,
    ) -> tuple[th.Tensor, dict[str, float | th.Tensor]]:
        self.check(dynamics)
        n_models, batch = dynamics.n_models, len(start.previous_actions)
        k = self.rollout_length or start.actions.shape[1]
        device = start.observations.device
        # one trajectory per (generating model, start), flattened generator-major: (n_models * batch, ...)
        first_scored = min(self.first_scored_step, k - 1)  # a one-step rollout still scores its step
        generator_index = th.arange(n_models, device=device).repeat_interleave(batch)
        obs = start.observations[:, 0].repeat(n_models, 1)
        previous = start.previous_actions.repeat(n_models, 1)
        hidden = start.actor_hidden.repeat(n_models, 1)
        alive = th.ones(n_models, batch, device=device)
        log_lik = th.zeros(n_models, n_models, batch, device=device)  # (generator m, scorer m', batch)
        for t in range(k):
            if self.action_source == "uniform":
                scaled_action = th.rand_like(previous) * 2.0 - 1.0
            else:
                with th.no_grad():
                    scaled_action, hidden = policy.actor.step(obs.detach(), previous, hidden)
            action = policy.unscale_action_tensor(scaled_action)
            # every elite scores every trajectory's step: mean, logstd (scorer, generator * batch, out)
            step = dynamics.step(obs, action, generator_index, self.obs_clip_margin)
            step_ll = self.step_log_likelihood(dynamics, step).reshape(n_models, n_models, batch)
            if t >= first_scored:
                log_lik = log_lik + step_ll.transpose(0, 1) * alive.unsqueeze(1)
            with th.no_grad():
                terminated = termination_fn(obs, action, step.next_obs).float().reshape(n_models, batch)
            alive = alive * (1.0 - terminated)
            # detached: each step's prediction is pushed for that step's identifiability only, not through the states
            # it led to (which would pull on the predictions at the data's own states, step 0)
            obs, previous = (step.next_obs.detach() if self.detach_states else step.next_obs), scaled_action
        diagonal = th.arange(n_models, device=device)
        log_posterior = log_lik[diagonal, diagonal] - th.logsumexp(log_lik, dim=1)  # (generator, batch)
        loss = -(log_posterior.mean()) - math.log(n_models)
        accuracy = (log_lik.argmax(dim=1) == diagonal.unsqueeze(1)).float().mean()
        return loss, {"diversity_loss": loss.detach(), "posterior_accuracy": accuracy}


class OffSupportDisagreementRegularizer(DiversityRegularizer):
    """
    Make the elites disagree where the data say nothing, and nowhere else: off the data's actions, each target
    dimension's variance across the elites' mean predictions is pushed up to ``variance_ratio`` times the pre-trained
    (reference) elites' variance at the same inputs; beyond that it gets no gradient.

    From each start (dataset states), a ``k``-step rollout takes actions drawn uniformly in the action space, so every
    step is off the data's actions, where ``L_MLE`` and the fidelity trust region (``MoDAP(fidelity_coef=...)``, which
    holds each elite on the data) say nothing; the next states are samples of a randomly drawn elite, detached. At
    each step and target dimension ``d`` (the normalised ``[next_obs - obs, reward]``, so in the data's spread),
    ``v_d`` is the variance across elites of the mean prediction, averaged over the live rows, and ``v^ref_d`` the
    same of the frozen pre-trained elites; the loss is ``mean_d relu(log(variance_ratio * v^ref_d) - log v_d)``,
    averaged over steps. The log makes the push relative, the same on a precise dimension as on a noisy one; the cap
    keeps the elites from moving apart without bound where nothing holds them, which would only make the rollouts
    worse. Its loss is 0 once the ensemble disagrees ``variance_ratio`` times as much as pre-trained off the data's
    actions. Not the paper's objective: a direct form of what its MI objective is meant to buy
    (``docs/diversity.md``).

    :param variance_ratio: the off-support disagreement aimed at, as a multiple of the pre-trained elites' (``> 1``)
    :param rollout_length: ``k`` (``None``: the algorithm's ``rollout_length``)
    :param obs_clip_margin: widening of the state clipping range, as in the rollout generator
    :param state_noise: the starts are the dataset states plus Gaussian noise of this many times the data's std of
        each state dimension, clipped to the rollouts' state range (``0``: the dataset states)
    """

    def __init__(
        self,
        variance_ratio: float = 4.0,
        rollout_length: int | None = None,
        obs_clip_margin: float = 0.1,
        state_noise: float = 0.0,
    ):
        if not variance_ratio > 1:
            raise ValueError(f"variance_ratio must be > 1 (a multiple of the pre-trained spread), got {variance_ratio!r}")
        if not state_noise >= 0:
            raise ValueError(f"state_noise must be >= 0 (a multiple of the data's std), got {state_noise!r}")
        self.variance_ratio = float(variance_ratio)
        self.rollout_length = rollout_length
        self.obs_clip_margin = obs_clip_margin
        self.state_noise = float(state_noise)

    def __setstate__(self, state: dict[str, Any]) -> None:
        state.setdefault("state_noise", 0.0)
        self.__dict__.update(state)

    def check(self, dynamics: DynamicsEnsemble) -> None:
        if not dynamics.has_reference:
            raise ValueError(
                "OffSupportDisagreementRegularizer measures the disagreement against the pre-trained elites: call "
                "dynamics.set_reference() first (MoDAP does before its first model update)."
            )

    def loss(
        self,
        dynamics: DynamicsEnsemble,
        policy: MlpGruPolicy,
        start: SegmentSamples,
        termination_fn: TerminationFn = never_terminate,
    ) -> tuple[th.Tensor, dict[str, float | th.Tensor]]:
        self.check(dynamics)
        k = self.rollout_length or start.actions.shape[1]
        obs = start.observations[:, 0]
        batch, device = len(obs), obs.device
        if self.state_noise > 0:
            low, high = dynamics.clip_bounds(self.obs_clip_margin)
            spread = dynamics.input_std[: dynamics.obs_dim]
            obs = (obs + self.state_noise * spread * th.randn_like(obs)).clamp(low, high)
        alive = th.ones(batch, device=device)
        log_target = math.log(self.variance_ratio)
        losses, ratios = [], []
        for _ in range(k):
            scaled_action = th.rand(batch, dynamics.action_dim, device=device) * 2.0 - 1.0
            action = policy.unscale_action_tensor(scaled_action)
            generator_index = th.randint(dynamics.n_models, (batch,), device=device)
            step = dynamics.step(obs, action, generator_index, self.obs_clip_margin)
            live = alive.sum()
            weight = alive / live.clamp_min(1.0)
            # (out,): the elites' variance of the mean, averaged over live rows, now and as pre-trained
            variance = (step.mean.var(dim=0, unbiased=False) * weight.unsqueeze(-1)).sum(0)
            reference = (dynamics.reference_mean(obs, action).var(dim=0, unbiased=False) * weight.unsqueeze(-1)).sum(0)
            log_gap = th.log(reference.clamp_min(1e-12)) + log_target - th.log(variance.clamp_min(1e-12))
            # a step where every row has terminated says nothing (no sync: its term is zeroed, not skipped)
            losses.append(th.relu(log_gap).mean() * (live > 0).float())
            ratios.append((variance / reference.clamp_min(1e-12)).detach().mean())
            with th.no_grad():
                alive = alive * (1.0 - termination_fn(obs, action, step.next_obs).float())
            obs = step.next_obs.detach()
        loss = th.stack(losses).mean()
        return loss, {"diversity_loss": loss.detach(), "off_support_variance_ratio": th.stack(ratios).mean()}


def make_diversity_regularizer(
    regularizer: str | DiversityRegularizer | None, obs_clip_margin: float = 0.1
) -> DiversityRegularizer | None:
    """
    :param regularizer: ``"mi"`` (or ``"mutual_information"``), ``"mi_whitened"`` (scored in the data's standardised
        units), ``"mi_literal"`` (Eq. 4 as written: each elite's own std), ``"disagreement"``
        (:class:`OffSupportDisagreementRegularizer`: disagreement off the data's actions, not the paper's), ``None``
        (or ``"none"``, ``"maple"``: no regulariser, MAPLE-style frozen models) or an instance
    :param obs_clip_margin: state clipping margin given to a regulariser made from a name
    :return: the regulariser instance, or ``None``
    """
    if regularizer is None or isinstance(regularizer, DiversityRegularizer):
        return regularizer
    name = regularizer.lower().replace("-", "_") if isinstance(regularizer, str) else None
    if name in ("mi", "mutual_information"):
        return MutualInformationRegularizer(obs_clip_margin=obs_clip_margin)
    if name == "mi_whitened":
        return MutualInformationRegularizer(obs_clip_margin=obs_clip_margin, scoring="whitened")
    if name == "mi_literal":
        # the paper's Eq. 4 as written: each elite scores with its own std, all k steps, gradients through the states
        return MutualInformationRegularizer(
            obs_clip_margin=obs_clip_margin, scoring="literal", detach_states=False, first_scored_step=0
        )
    if name in ("disagreement", "off_support_disagreement"):
        return OffSupportDisagreementRegularizer(obs_clip_margin=obs_clip_margin)
    if name in ("none", "maple"):
        return None
    raise ValueError(
        f"Unknown diversity_regularizer {regularizer!r}: use 'mi' (MoDAP), 'mi_whitened', 'mi_literal', 'disagreement', "
        "None (MAPLE-style) or an instance of sb3_modap.modap.diversity.DiversityRegularizer."
    )

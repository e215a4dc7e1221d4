"""Diagnostics logged during training: what the models and the critics get wrong, from tensors already at hand."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th

from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.recurrent.buffers import OfflineSegmentBuffer
from sb3_modap.common.recurrent.policies import MlpGruPolicy, RecurrentActor, RecurrentCritic
from sb3_modap.common.type_aliases import SegmentSamples


@th.no_grad()
def rollout_disagreement(dynamics: DynamicsEnsemble, policy: MlpGruPolicy, segments: SegmentSamples) -> dict[str, float]:
    """
    The elites' disagreement (:meth:`DynamicsEnsemble.disagreement`) at the first and the last valid step of segments.

    :param dynamics: the ensemble
    :param policy: the policy whose squashed actions the segments hold
    :param segments: model-rollout segments
    :return: ``disagreement_start`` and ``disagreement_last``, averaged over segments
    """
    last = (segments.masks.sum(1).long() - 1).clamp_min(0)
    rows = th.arange(len(last), device=last.device)
    result = {}
    for name, step in (("start", th.zeros_like(last)), ("last", last)):
        actions = policy.unscale_action_tensor(segments.actions[rows, step])
        result[f"disagreement_{name}"] = dynamics.disagreement(segments.observations[rows, step], actions).mean().item()
    return result


@th.no_grad()
def standardized_disagreement(dynamics: DynamicsEnsemble, obs: th.Tensor, actions: th.Tensor, data_var: th.Tensor) -> float:
    """
    The elites' variance of the predicted next state, each dimension divided by the data's variance of that dimension
    of the state, averaged over dimensions and states: a disagreement in which no dimension outweighs the others.

    :param dynamics: the ensemble
    :param obs: ``(batch, obs_dim)``
    :param actions: ``(batch, action_dim)`` in the env's units
    :param data_var: ``(obs_dim,)``, the data's per-dimension variance of the observations
    :return: the mean standardised variance
    """
    mean, _ = dynamics.forward_normalized(obs, actions)
    next_obs, _ = dynamics.denormalize_target(obs, mean)  # (n_models, batch, obs_dim)
    return (next_obs.var(0, unbiased=False) / data_var.clamp_min(1e-12)).mean().item()


@th.no_grad()
def fidelity_summary(ratios: th.Tensor) -> dict[str, float]:
    """
    The worst elite-dimension of :meth:`DynamicsEnsemble.fidelity_ratios`.

    :param ratios: ``(n_models, obs_dim + 1)``, each elite's in-support MSE over its reference's, reward last
    :return: ``fidelity_worst_ratio``, ``fidelity_worst_dim`` (the dimension's index; ``obs_dim`` is the reward) and
        ``fidelity_mean_ratio``
    """
    worst = int(ratios.max(0).values.argmax())
    return {
        "fidelity_worst_ratio": ratios[:, worst].max().item(),
        "fidelity_worst_dim": float(worst),
        "fidelity_mean_ratio": ratios.mean().item(),
    }


@th.no_grad()
def real_value_check(
    critic: RecurrentCritic,
    real_buffer: OfflineSegmentBuffer,
    returns_to_go: th.Tensor,
    n: int = 1024,
    starts: th.Tensor | None = None,
    actor: RecurrentActor | None = None,
) -> dict[str, float]:
    """
    The critics' Q on real transitions next to the data's Monte-Carlo return from them: overestimation shows as
    ``q_real`` far above ``mc_return_real`` (for a policy no better than the data's).

    :param critic: the recurrent critics (the minimum of their Q is reported)
    :param real_buffer: the real data, with the critics' GRU states
    :param returns_to_go: :meth:`OfflineSegmentBuffer.returns_to_go` of the same buffer
    :param n: transitions sampled
    :param starts: the transitions to check, ``(batch,)`` flat indices (``None``: ``n`` drawn uniformly)
    :param actor: the actor whose deterministic action's Q is also reported (``q_pi_real``; ``None``: not reported)
    :return: ``q_real``, ``mc_return_real`` and their difference ``q_overestimation``, means over the sample
    """
    starts = real_buffer.sample_indices(n) if starts is None else starts
    segments = real_buffer.segments(starts)
    first_obs, first_action = segments.observations[:, :1], segments.actions[:, :1]
    previous = segments.previous_actions.unsqueeze(1)
    latent = critic.encoder(first_obs, previous, segments.critic_hidden)
    q_real = critic(first_obs, latent, first_action).min(dim=0).values.mean().item()
    mc_return = returns_to_go[starts].mean().item()
    result = {"q_real": q_real, "mc_return_real": mc_return, "q_overestimation": q_real - mc_return}
    if actor is not None:
        actor_latent = actor.encoder(first_obs, previous, segments.actor_hidden)  # (batch, 1, hidden)
        action = actor.act(first_obs[:, 0], actor_latent[:, 0], deterministic=True)
        result["q_pi_real"] = critic(first_obs, latent, action.unsqueeze(1)).min(dim=0).values.mean().item()
    return result


def mean_statistics(stats_list: list[dict[str, Any]], device: th.device) -> dict[str, float]:
    """
    Each statistic's mean over steps. The tensor statistics are read with one host synchronisation (the steps keep
    them on the device); plain numbers are averaged on the host.

    :param stats_list: one dict per step with the same keys, of numbers or one-element tensors
    :param device: the device of the tensors
    :return: the means, as floats, in the keys' order (empty without steps)
    """
    if not stats_list:
        return {}
    keys = list(stats_list[-1])
    on_device = [key for key in keys if isinstance(stats_list[-1][key], th.Tensor)]
    means: dict[str, float] = {}
    if on_device:
        rows = [
            th.stack([th.as_tensor(stats[key], device=device).detach().float().reshape(()) for key in on_device])
            for stats in stats_list
        ]
        means.update(zip(on_device, th.stack(rows).mean(0).tolist()))
    for key in keys:
        if key not in means:
            means[key] = float(np.mean([float(stats[key]) for stats in stats_list]))
    return {key: means[key] for key in keys}

"""Model rollouts: the replay generator of the offline algorithms, and the seam a stand-in source plugs into."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch as th

from sb3_modap.common.buffers import SegmentBuffer
from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.recurrent.policies import MlpGruPolicy, RecurrentActor
from sb3_modap.common.termination import TerminationFn
from sb3_modap.common.type_aliases import SegmentSamples

__all__ = ["RolloutSource", "SegmentBuffer", "model_rollout"]  # SegmentBuffer: moved to sb3_modap.common.buffers


@runtime_checkable
class RolloutSource(Protocol):
    """
    Where an offline algorithm's rollouts come from (``MoDAP(rollout_source=...)``). The default rolls the policy out
    in the elite models (:func:`model_rollout`); a stand-in, such as the true simulator for a diagnostic, implements
    :meth:`rollout` and changes nothing else of the training.
    """

    def rollout(self, policy: MlpGruPolicy, starts: SegmentSamples) -> tuple[SegmentSamples, dict[str, float]]:
        """
        Roll ``policy`` out from ``starts``.

        :param policy: the policy (its actor acts in squashed ``[-1, 1]`` units, its GRU states carried along;
            ``policy.unscale_action_tensor`` gives the env's units)
        :param starts: start states drawn from the real data, ``k``-step segments: ``observations[:, 0]``,
            ``previous_actions``, ``actor_hidden`` and ``critic_hidden`` are the start
        :return: ``k``-step segments as :func:`model_rollout` returns them (squashed actions, masks 0 after a
            termination, the GRU states and previous action at each segment's first state) and statistics, logged
            under ``rollout/``
        """
        ...


@th.no_grad()
def model_rollout(
    policy: MlpGruPolicy,
    dynamics: DynamicsEnsemble,
    start: SegmentSamples,
    rollout_length: int,
    termination_fn: TerminationFn,
    obs_clip_margin: float = 0.1,
    uncertainty_penalty: float = 0.0,
    generator: th.Generator | None = None,
    chunk_size: int | None = None,
    horizon: int | None = None,
    uncertainty_scale: float | th.Tensor = 1.0,
    max_uncertainty: float | th.Tensor | None = None,
    actor: RecurrentActor | None = None,
) -> tuple[SegmentSamples, dict[str, float]]:
    """
    Roll the current actor out for ``rollout_length`` steps in the elite models, from all start states at once.

    Each start follows one elite drawn uniformly, stepped with :meth:`DynamicsEnsemble.step`: the next state is
    sampled from that elite and the reward is the mean of the elites' mean rewards (minus ``uncertainty_penalty``
    times the largest elite std norm over ``uncertainty_scale``, MAPLE-style). States are clipped to the data range
    widened by ``obs_clip_margin`` of its width, rewards to the data range (before the penalty).
    A segment stops at termination (later steps have mask 0), and a rollout at its first step whose uncertainty
    exceeds ``max_uncertainty`` (that step and the later ones have mask 0, TATU's truncation; a segment cut at its
    first step is dropped).

    :param policy: the MoDAP policy (its actor acts, with its GRU carried along; its critic's GRU state is carried too)
    :param dynamics: the ensemble
    :param start: start states; only ``observations[:, 0]``, ``previous_actions``, ``actor_hidden`` and
        ``critic_hidden`` are read
    :param rollout_length: ``k``
    :param termination_fn: ``(obs, action, next_obs) -> bool``, the action in the env's units
    :param obs_clip_margin: widening of the clipping range, as a fraction of the data range
    :param uncertainty_penalty: MAPLE/MOPO reward penalty coefficient
    :param uncertainty_scale: the uncertainty the penalty divides by (a dataset's mean uncertainty makes the
        coefficient a multiple of it, Neubay's normalisation; 1: the raw std norm, MOPO's and MAPLE's)
    :param max_uncertainty: stop each rollout at its first step whose uncertainty
        (:meth:`DynamicsEnsemble.penalty_uncertainty`) exceeds this (``None``: never)
    :param generator: torch generator for reproducible sampling
    :param chunk_size: starts rolled out together (``None``: 4096 on CPU, where large activations are slower than
        chunks that stay in cache, all at once on GPU)
    :param horizon: steps per start, a multiple of ``rollout_length`` (``None``: ``rollout_length``). Each start is
        rolled out that long in its elite and cut into consecutive ``rollout_length``-step segments, each carrying the
        actor's and the critic's GRU states and the previous action at its first state: the SAC update is the same,
        but the policy is trained on the states its own closed loop reaches up to ``horizon`` steps from the data.
        Segments that would start after a termination are dropped
    :param actor: the actor that acts (``None``: ``policy.actor``, the trained one; ``policy.acting_actor`` evaluates
        what ``predict`` acts with)
    :return: the segments and statistics (``reward_mean``, ``termination_rate``, ``data_reward_mean``, ``reward_gap``,
        ``uncertainty_mean``; with ``max_uncertainty``, ``truncation_rate``: the fraction of starts whose rollout was
        cut; with a longer ``horizon``, ``alive_at_horizon``: the fraction of starts neither terminated nor cut)
    """
    horizon = rollout_length if horizon is None else horizon
    if horizon < rollout_length or horizon % rollout_length:
        raise ValueError(f"horizon must be a multiple of rollout_length={rollout_length}, got {horizon}")
    n = len(start.previous_actions)
    if chunk_size is None:
        chunk_size = 4096 if start.previous_actions.device.type == "cpu" else n
    chunks, uncertainties, alive_at_horizon, truncations = [], [], 0, []
    for first in range(0, n, max(chunk_size, 1)):
        part = SegmentSamples(*(field[first : first + chunk_size] for field in start))
        elite: th.Tensor | None = None
        for _ in range(horizon // rollout_length):
            segments, uncertainty, truncated, part, elite = _rollout_chunk(
                policy, dynamics, part, rollout_length, termination_fn, obs_clip_margin, uncertainty_penalty, generator,
                elite, uncertainty_scale, max_uncertainty, actor if actor is not None else policy.actor,
            )  # fmt: skip
            chunks.append(segments)
            uncertainties.append(uncertainty)
            truncations.append(truncated)
            # the next segments start where these ended, from the starts still alive
            alive = segments.masks[:, -1] * (1.0 - segments.terminations[:, -1]) > 0
            part, elite = SegmentSamples(*(field[alive] for field in part)), elite[alive]
            if len(elite) == 0:
                break
        alive_at_horizon += len(elite) if elite is not None else 0
    segments = SegmentSamples(*(th.cat(fields, dim=0) for fields in zip(*chunks))) if len(chunks) > 1 else chunks[0]
    if max_uncertainty is not None:
        # a rollout cut at its first step leaves a segment with no valid step: nothing to train on
        kept = segments.masks[:, 0] > 0
        segments = SegmentSamples(*(field[kept] for field in segments))
    valid = segments.masks.sum()
    stats = {
        "termination_rate": float(segments.terminations.sum() / valid.clamp_min(1.0)),
        # the data's mean reward beside the rollouts': a large gap means the policy found what the models get wrong
        "data_reward_mean": float(dynamics.data_reward_mean),
    }
    if valid > 0:  # every step cut: no reward to report
        stats["reward_mean"] = float((segments.rewards * segments.masks).sum() / valid)
        stats["reward_gap"] = stats["reward_mean"] - stats["data_reward_mean"]
    if horizon > rollout_length:
        stats["alive_at_horizon"] = alive_at_horizon / max(n, 1)
    if uncertainty_penalty > 0 or max_uncertainty is not None:
        stats["uncertainty_mean"] = float(th.cat(uncertainties).mean())
    if max_uncertainty is not None:
        stats["truncation_rate"] = float(th.stack(truncations).sum()) / max(n, 1)
    return segments, stats


def _rollout_chunk(
    policy: MlpGruPolicy,
    dynamics: DynamicsEnsemble,
    start: SegmentSamples,
    rollout_length: int,
    termination_fn: TerminationFn,
    obs_clip_margin: float,
    uncertainty_penalty: float,
    generator: th.Generator | None,
    elite_choice: th.Tensor | None = None,
    uncertainty_scale: float | th.Tensor = 1.0,
    max_uncertainty: float | th.Tensor | None = None,
    actor: RecurrentActor | None = None,
) -> tuple[SegmentSamples, th.Tensor, th.Tensor, SegmentSamples, th.Tensor]:
    """
    :func:`model_rollout` on one chunk of starts (following ``elite_choice``, drawn uniformly when ``None``): the
    segments, the per-step mean uncertainties, the number of rollouts cut, the starts of the segments that follow
    (last state, last action, both GRU states) and the elite of each start; ``actor`` acts (default ``policy.actor``).
    """
    actor = actor if actor is not None else policy.actor
    obs = start.observations[:, 0]
    n, device = len(obs), obs.device
    if elite_choice is None:
        elite_choice = th.randint(dynamics.n_models, (n,), device=device, generator=generator)
    previous, hidden, critic_hidden = start.previous_actions, start.actor_hidden, start.critic_hidden
    alive = th.ones(n, device=device)
    observations, actions, rewards, terminations, masks = [obs], [], [], [], []
    uncertainties, truncated = [], th.zeros((), device=device)
    for _ in range(rollout_length):
        critic_hidden = policy.critic.encoder.step(obs, previous, critic_hidden)  # the state a next segment starts from
        action, hidden = actor.step(obs, previous, hidden)
        env_action = policy.unscale_action_tensor(action)
        step = dynamics.step(obs, env_action, elite_choice, obs_clip_margin, generator)
        reward = step.reward
        if uncertainty_penalty > 0 or max_uncertainty is not None:
            uncertainty = dynamics.penalty_uncertainty(step.logstd)
            reward = reward - (uncertainty_penalty / uncertainty_scale) * uncertainty
            # over the rows still rolling out: cut or terminated ones would bias the comparison with the data's
            uncertainties.append((uncertainty * alive).sum() / alive.sum().clamp_min(1.0))
            if max_uncertainty is not None:
                # cut before the step the models cannot tell: it and the later ones leave the segment
                still = alive * (uncertainty <= max_uncertainty).float()
                truncated = truncated + (alive - still).sum()
                alive = still
        terminated = termination_fn(obs, env_action, step.next_obs).float() * alive
        observations.append(step.next_obs)
        actions.append(action)
        rewards.append(reward)
        terminations.append(terminated)
        masks.append(alive)
        alive = alive * (1.0 - terminated)
        obs, previous = step.next_obs, action
    segments = SegmentSamples(
        observations=th.stack(observations, 1),
        actions=th.stack(actions, 1),
        previous_actions=start.previous_actions,
        rewards=th.stack(rewards, 1),
        terminations=th.stack(terminations, 1),
        masks=th.stack(masks, 1),
        actor_hidden=start.actor_hidden,
        critic_hidden=start.critic_hidden,
    )
    continuation = start._replace(
        observations=obs.unsqueeze(1), previous_actions=previous, actor_hidden=hidden, critic_hidden=critic_hidden
    )
    mean_uncertainties = th.stack(uncertainties) if uncertainties else th.zeros(0, device=device)
    return segments, mean_uncertainties, truncated, continuation, elite_choice

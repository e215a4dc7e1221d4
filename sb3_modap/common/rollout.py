"""Model rollouts: the replay generator of the offline algorithms."""

from __future__ import annotations

import torch as th

from sb3_modap.common.buffers import SegmentBuffer
from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.recurrent.policies import MlpGruPolicy
from sb3_modap.common.termination import TerminationFn
from sb3_modap.common.type_aliases import SegmentSamples

__all__ = ["SegmentBuffer", "model_rollout"]  # SegmentBuffer: moved to sb3_modap.common.buffers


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
) -> tuple[SegmentSamples, dict[str, float]]:
    """
    Roll the current actor out for ``rollout_length`` steps in the elite models, from all start states at once.

    Each start follows one elite drawn uniformly, stepped with :meth:`DynamicsEnsemble.step`: the next state is
    sampled from that elite and the reward is the mean of the elites' mean rewards (minus ``uncertainty_penalty``
    times the largest elite std norm, MAPLE-style). States are clipped to the data range widened by
    ``obs_clip_margin`` of its width, rewards to the data range (before the penalty).
    A segment stops at termination: later steps have mask 0.

    :param policy: the MoDAP policy (its actor acts, with its GRU carried along)
    :param dynamics: the ensemble
    :param start: start states; only ``observations[:, 0]``, ``previous_actions``, ``actor_hidden`` and
        ``critic_hidden`` are read
    :param rollout_length: ``k``
    :param termination_fn: ``(obs, action, next_obs) -> bool``, the action in the env's units
    :param obs_clip_margin: widening of the clipping range, as a fraction of the data range
    :param uncertainty_penalty: MAPLE/MOPO reward penalty coefficient
    :param generator: torch generator for reproducible sampling
    :param chunk_size: starts rolled out together (``None``: 4096 on CPU, where large activations are slower than
        chunks that stay in cache, all at once on GPU)
    :return: the segments and statistics (``reward_mean``, ``termination_rate``, ``data_reward_mean``, ``reward_gap``,
        ``uncertainty_mean``)
    """
    n = len(start.previous_actions)
    if chunk_size is None:
        chunk_size = 4096 if start.previous_actions.device.type == "cpu" else n
    chunks, uncertainties = [], []
    for first in range(0, n, max(chunk_size, 1)):
        part = SegmentSamples(*(field[first : first + chunk_size] for field in start))
        segments, uncertainty = _rollout_chunk(
            policy, dynamics, part, rollout_length, termination_fn, obs_clip_margin, uncertainty_penalty, generator
        )
        chunks.append(segments)
        uncertainties.append(uncertainty)
    segments = SegmentSamples(*(th.cat(fields, dim=0) for fields in zip(*chunks))) if len(chunks) > 1 else chunks[0]
    valid = segments.masks.sum()
    stats = {
        "reward_mean": float((segments.rewards * segments.masks).sum() / valid),
        "termination_rate": float(segments.terminations.sum() / valid),
        # the data's mean reward beside the rollouts': a large gap means the policy found what the models get wrong
        "data_reward_mean": float(dynamics.data_reward_mean),
    }
    stats["reward_gap"] = stats["reward_mean"] - stats["data_reward_mean"]
    if uncertainty_penalty > 0:
        stats["uncertainty_mean"] = float(th.cat(uncertainties).mean())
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
) -> tuple[SegmentSamples, th.Tensor]:
    """:func:`model_rollout` on one chunk of starts; returns the segments and the per-step uncertainties."""
    obs = start.observations[:, 0]
    n, device = len(obs), obs.device
    elite_choice = th.randint(dynamics.n_models, (n,), device=device, generator=generator)
    previous, hidden = start.previous_actions, start.actor_hidden
    alive = th.ones(n, device=device)
    observations, actions, rewards, terminations, masks = [obs], [], [], [], []
    uncertainties = []
    for _ in range(rollout_length):
        action, hidden = policy.actor.step(obs, previous, hidden)
        env_action = policy.unscale_action_tensor(action)
        step = dynamics.step(obs, env_action, elite_choice, obs_clip_margin, generator)
        reward = step.reward
        if uncertainty_penalty > 0:
            # MOPO/MAPLE penalty: the largest elite std norm of the next-state prediction, in the data's units
            uncertainty = (th.exp(step.logstd[..., :-1]) * dynamics.target_std[:-1]).norm(dim=-1).max(0).values
            reward = reward - uncertainty_penalty * uncertainty
            uncertainties.append(uncertainty.mean())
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
    return segments, th.stack(uncertainties) if uncertainties else th.zeros(0, device=device)

"""Model rollouts (the replay generator) and the FIFO buffer of k-step segments they fill."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch as th

from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.termination import TerminationFn
from sb3_modap.common.type_aliases import SegmentSamples

if TYPE_CHECKING:
    from sb3_modap.modap.policies import MlpGruPolicy


class SegmentBuffer:
    """
    Fixed-capacity FIFO of ``k``-step segments, kept on the training device.

    :param capacity: number of segments kept (the oldest are overwritten)
    :param rollout_length: segment length ``k``
    :param obs_dim: observation size
    :param action_dim: action size
    :param hidden_size: GRU hidden size
    :param device: torch device
    """

    def __init__(self, capacity: int, rollout_length: int, obs_dim: int, action_dim: int, hidden_size: int, device: th.device):
        self.capacity, self.rollout_length, self.device = capacity, rollout_length, device
        k = rollout_length
        shapes = {
            "observations": (k + 1, obs_dim),
            "actions": (k, action_dim),
            "previous_actions": (action_dim,),
            "rewards": (k,),
            "terminations": (k,),
            "masks": (k,),
            "actor_hidden": (hidden_size,),
            "critic_hidden": (hidden_size,),
        }
        self.storage = {name: th.zeros((capacity, *shape), device=device) for name, shape in shapes.items()}
        self.pos, self.full = 0, False

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(self, segments: SegmentSamples) -> None:
        """Append a batch of segments, overwriting the oldest once full."""
        n = len(segments.rewards)
        if n > self.capacity:  # only the newest fit
            segments = SegmentSamples(*(x[-self.capacity :] for x in segments))
            n = self.capacity
        index = (self.pos + th.arange(n, device=self.device)) % self.capacity
        for name, value in segments._asdict().items():
            self.storage[name][index] = value.detach().to(self.device, th.float32)
        self.full = self.full or self.pos + n >= self.capacity
        self.pos = (self.pos + n) % self.capacity

    def sample(self, batch_size: int, generator: th.Generator | None = None) -> SegmentSamples:
        """Uniformly sampled segments."""
        if len(self) == 0:
            raise RuntimeError("The segment buffer is empty: generate model rollouts first.")
        index = th.randint(len(self), (batch_size,), device=self.device, generator=generator)
        return SegmentSamples(**{name: value[index] for name, value in self.storage.items()})


@th.no_grad()
def model_rollout(
    policy: MlpGruPolicy,
    dynamics: DynamicsEnsemble,
    start: SegmentSamples,
    rollout_length: int,
    termination_fn: TerminationFn,
    obs_margin: float = 0.1,
    uncertainty_penalty: float = 0.0,
    generator: th.Generator | None = None,
    chunk_size: int | None = None,
) -> tuple[SegmentSamples, dict[str, float]]:
    """
    Roll the current actor out for ``rollout_length`` steps in the elite models, from all start states at once.

    Each start follows one elite drawn uniformly; the next state is sampled from that elite and the reward is the
    mean of the elites' mean rewards (minus ``uncertainty_penalty`` times the largest elite std norm, MAPLE-style).
    States are clipped to the data range widened by ``obs_margin`` of its width, rewards to the data range
    (before the penalty).
    A segment stops at termination: later steps have mask 0.

    :param policy: the MoDAP policy (its actor acts, with its GRU carried along)
    :param dynamics: the ensemble
    :param start: start states; only ``observations[:, 0]``, ``previous_actions``, ``actor_hidden`` and
        ``critic_hidden`` are read
    :param rollout_length: ``k``
    :param termination_fn: ``(obs, action, next_obs) -> bool``
    :param obs_margin: widening of the clipping range, as a fraction of the data range
    :param uncertainty_penalty: MAPLE/MOPO reward penalty coefficient
    :param generator: torch generator for reproducible sampling
    :param chunk_size: starts rolled out together (``None``: 4096 on CPU, where large activations are slower than
        chunks that stay in cache, all at once on GPU)
    :return: the segments and statistics (``reward_mean``, ``termination_rate``, ``uncertainty_mean``)
    """
    n = len(start.previous_actions)
    if chunk_size is None:
        chunk_size = 4096 if start.previous_actions.device.type == "cpu" else n
    chunks, uncertainties = [], []
    for first in range(0, n, max(chunk_size, 1)):
        part = SegmentSamples(*(field[first : first + chunk_size] for field in start))
        segments, uncertainty = _rollout_chunk(
            policy, dynamics, part, rollout_length, termination_fn, obs_margin, uncertainty_penalty, generator
        )
        chunks.append(segments)
        uncertainties.append(uncertainty)
    segments = SegmentSamples(*(th.cat(fields, dim=0) for fields in zip(*chunks))) if len(chunks) > 1 else chunks[0]
    valid = segments.masks.sum()
    stats = {
        "reward_mean": float((segments.rewards * segments.masks).sum() / valid),
        "termination_rate": float(segments.terminations.sum() / valid),
    }
    if uncertainty_penalty > 0:
        stats["uncertainty_mean"] = float(th.cat(uncertainties).mean())
    return segments, stats


def _rollout_chunk(
    policy: MlpGruPolicy,
    dynamics: DynamicsEnsemble,
    start: SegmentSamples,
    rollout_length: int,
    termination_fn: TerminationFn,
    obs_margin: float,
    uncertainty_penalty: float,
    generator: th.Generator | None,
) -> tuple[SegmentSamples, th.Tensor]:
    """:func:`model_rollout` on one chunk of starts; returns the segments and the per-step uncertainties."""
    obs = start.observations[:, 0]
    n, device = len(obs), obs.device
    width = dynamics.obs_high - dynamics.obs_low
    low, high = dynamics.obs_low - obs_margin * width, dynamics.obs_high + obs_margin * width
    elite_choice = th.randint(dynamics.n_models, (n,), device=device, generator=generator)
    rows = th.arange(n, device=device)
    previous, hidden = start.previous_actions, start.actor_hidden
    alive = th.ones(n, device=device)
    observations, actions, rewards, terminations, masks = [obs], [], [], [], []
    uncertainties = []
    for _ in range(rollout_length):
        action, hidden = policy.actor.step(obs, previous, hidden)
        mean, logstd = dynamics.forward_normalized(obs, policy.unscale_action_tensor(action))  # (n_models, n, obs_dim + 1)
        chosen_mean, chosen_logstd = mean[elite_choice, rows], logstd[elite_choice, rows]
        noise = th.randn(chosen_mean.shape, device=device, generator=generator)
        next_obs, _ = dynamics.denormalize_target(obs, chosen_mean + th.exp(chosen_logstd) * noise)
        next_obs = next_obs.clamp(low, high)
        reward = dynamics.denormalize_target(obs, mean)[1].mean(0).clamp(dynamics.reward_low, dynamics.reward_high)
        if uncertainty_penalty > 0:
            # MOPO/MAPLE penalty: the largest elite std norm of the next-state prediction, in the data's units
            uncertainty = (th.exp(logstd[..., :-1]) * dynamics.target_std[:-1]).norm(dim=-1).max(0).values
            reward = reward - uncertainty_penalty * uncertainty
            uncertainties.append(uncertainty.mean())
        terminated = termination_fn(obs, action, next_obs).float() * alive
        observations.append(next_obs)
        actions.append(action)
        rewards.append(reward)
        terminations.append(terminated)
        masks.append(alive)
        alive = alive * (1.0 - terminated)
        obs, previous = next_obs, action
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

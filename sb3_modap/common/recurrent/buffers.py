"""The real data as ``k``-step segments with the recurrent policy's GRU states before them (sb3-contrib keeps its
recurrent buffers here, beside the policies they serve)."""

from __future__ import annotations

import copy

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_modap.common.data import OfflineData
from sb3_modap.common.recurrent.policies import GruEncoder
from sb3_modap.common.type_aliases import SegmentSamples, TransitionSamples

__all__ = ["OfflineSegmentBuffer"]

# Steps of GRU input per pass when refreshing the hidden states: bounds the memory of one pass.
_REFRESH_STEPS_PER_PASS = 262_144


class OfflineSegmentBuffer:
    """
    The offline data on the training device, sampled as ``k``-step segments with the GRU states before them.

    A segment starting at transition ``i`` holds the ``k`` transitions that follow it in its episode; steps past the
    episode's end repeat its last transition and have mask 0. Actions are stored in the policy's squashed
    ``[-1, 1]`` scale (clipped: dataset actions may sit on or past the bounds), the previous action of an
    episode's first step is zero. The actor's and critic's GRU states before every real observation are
    recomputed by :meth:`refresh_hidden` (zero until then).

    :param data: the offline transitions
    :param rollout_length: segment length ``k``
    :param action_space: the env's action space (for the action scaling)
    :param hidden_size: GRU hidden size
    :param device: torch device
    """

    def __init__(
        self, data: OfflineData, rollout_length: int, action_space: spaces.Box, hidden_size: int, device: th.device | str
    ):
        self.data, self.rollout_length, self.device = data, rollout_length, th.device(device)
        low, high = action_space.low.reshape(-1), action_space.high.reshape(-1)

        def scaled(actions: np.ndarray) -> np.ndarray:
            return np.clip(2.0 * (actions - low) / (high - low) - 1.0, -1.0, 1.0).astype(np.float32)

        def tensor(x: np.ndarray) -> th.Tensor:
            return th.as_tensor(x, device=self.device)

        window_index, window_mask = data.window_indices(np.arange(data.n_transitions), rollout_length)
        self.observations = tensor(data.observations)  # (N, obs_dim)
        self.next_observations = tensor(data.next_observations)
        self.actions = tensor(data.actions)  # (N, action_dim), env units: the dynamics' inputs
        self.scaled_actions = tensor(scaled(data.actions))
        self.scaled_previous_actions = tensor(scaled(data.previous_actions) * (data.step_index > 0)[:, None])
        self.rewards = tensor(data.rewards)
        self.terminations = tensor(data.terminations.astype(np.float32))
        self.window_index = tensor(window_index)  # (N, k)
        self.window_mask = tensor(window_mask.astype(np.float32))
        self.actor_hidden = th.zeros(data.n_transitions, hidden_size, device=self.device)
        self.critic_hidden = th.zeros(data.n_transitions, hidden_size, device=self.device)
        # the encoders' weights of the last refresh (CPU copies): a resumed run recomputes the same states from them
        self.hidden_encoder_states: tuple[dict[str, th.Tensor], dict[str, th.Tensor]] | None = None

    def __len__(self) -> int:
        return self.data.n_transitions

    def segments(self, starts: th.Tensor) -> SegmentSamples:
        """
        The segments starting at the given transitions.

        :param starts: flat transition indices ``(batch,)``
        :return: the segments, ``observations`` holding ``s_0 .. s_k``
        """
        index = self.window_index[starts]  # (batch, k)
        return SegmentSamples(
            observations=th.cat([self.observations[starts].unsqueeze(1), self.next_observations[index]], dim=1),
            actions=self.scaled_actions[index],
            previous_actions=self.scaled_previous_actions[starts],
            rewards=self.rewards[index],
            terminations=self.terminations[index],
            masks=self.window_mask[starts],
            actor_hidden=self.actor_hidden[starts],
            critic_hidden=self.critic_hidden[starts],
        )

    def sample_indices(self, batch_size: int, generator: th.Generator | None = None) -> th.Tensor:
        """Uniformly drawn transition indices ``(batch_size,)``."""
        return th.randint(len(self), (batch_size,), device=self.device, generator=generator)

    def sample(self, batch_size: int, generator: th.Generator | None = None) -> SegmentSamples:
        """Segments from uniformly drawn starts (also the start states of model rollouts)."""
        return self.segments(self.sample_indices(batch_size, generator))

    def sample_transitions(self, batch_size: int, generator: th.Generator | None = None) -> TransitionSamples:
        """Uniformly drawn transitions, actions in the env's units (the minibatch of the dynamics' MLE loss)."""
        index = self.sample_indices(batch_size, generator)
        return TransitionSamples(
            observations=self.observations[index],
            actions=self.actions[index],
            next_observations=self.next_observations[index],
            rewards=self.rewards[index],
        )

    def returns_to_go(self, gamma: float) -> th.Tensor:
        """
        The data's discounted Monte-Carlo return from each transition to its episode's end: ``(N,)``.

        A truncated episode's return stops at its last step, so it underestimates the infinite-horizon value there.

        :param gamma: discount factor
        :return: the returns, on the buffer's device
        """
        data = self.data
        # sum_{i >= t} gamma^(i - t) r_i within each episode, from suffix sums of gamma^step * r (float64: long episodes)
        weighted = np.power(gamma, data.step_index, dtype=np.float64) * data.rewards
        suffix = np.cumsum(weighted[::-1])[::-1]
        ends = data.episode_starts + data.episode_lengths  # one past each episode's last transition
        after_end = np.append(suffix, 0.0)[ends[data.episode_index]]
        returns = (suffix - after_end) / np.power(gamma, data.step_index, dtype=np.float64)
        return th.as_tensor(returns.astype(np.float32), device=self.device)

    @th.no_grad()
    def refresh_hidden(
        self,
        actor_encoder: GruEncoder,
        critic_encoder: GruEncoder,
        encoder_states: tuple[dict[str, th.Tensor], dict[str, th.Tensor]] | None = None,
    ) -> None:
        """
        Recompute the GRU states before every real observation, running each encoder over whole episodes.

        Episodes are padded to the longest one and batched (chunks bound the memory), not stepped one by one.

        :param actor_encoder: the actor's GRU encoder
        :param critic_encoder: the critics' GRU encoder
        :param encoder_states: weights to run the encoders with instead of their own (copies are made): those of
            :attr:`hidden_encoder_states` saved with a run, so that a resumed run recomputes the same states
        """
        if encoder_states is not None:
            actor_encoder, critic_encoder = copy.deepcopy(actor_encoder), copy.deepcopy(critic_encoder)
            for encoder, state in zip((actor_encoder, critic_encoder), encoder_states):
                encoder.load_state_dict(state)
        data = self.data
        self.hidden_encoder_states = tuple(  # type: ignore[assignment]
            {name: value.detach().cpu().clone() for name, value in encoder.state_dict().items()}
            for encoder in (actor_encoder, critic_encoder)
        )
        max_len = int(data.episode_lengths.max())
        steps = th.arange(max_len, device=self.device)
        starts = th.as_tensor(data.episode_starts, device=self.device)
        lengths = th.as_tensor(data.episode_lengths, device=self.device)
        chunk = max(1, _REFRESH_STEPS_PER_PASS // max_len)
        for first in range(0, data.n_episodes, chunk):
            ep_starts, ep_lengths = starts[first : first + chunk], lengths[first : first + chunk]
            valid = steps.unsqueeze(0) < ep_lengths.unsqueeze(1)  # (chunk, max_len)
            index = (ep_starts.unsqueeze(1) + steps.unsqueeze(0)).clamp(max=len(self) - 1)
            obs, previous = self.observations[index], self.scaled_previous_actions[index]
            for encoder, out in ((actor_encoder, self.actor_hidden), (critic_encoder, self.critic_hidden)):
                zeros = th.zeros(len(index), out.shape[1], device=self.device)
                latent = encoder(obs, previous, zeros)  # (chunk, max_len, hidden): the state after each step
                before = th.cat([zeros.unsqueeze(1), latent[:, :-1]], dim=1)
                out[index[valid]] = before[valid]

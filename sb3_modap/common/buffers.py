"""Buffers of k-step segments: the real data (:class:`OfflineSegmentBuffer`) and model rollouts (:class:`SegmentBuffer`).

Both sample :class:`SegmentSamples` through ``sample(batch_size, generator)``, so that a SAC minibatch is the real
buffer's sample concatenated with the model buffer's (:func:`concat_segments`).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_modap.common.data import OfflineData
from sb3_modap.common.recurrent.policies import GruEncoder
from sb3_modap.common.type_aliases import SegmentSamples, TransitionSamples

__all__ = ["OfflineSegmentBuffer", "SegmentBuffer", "concat_segments", "masked_mean"]

# Steps of GRU input per pass when refreshing the hidden states: bounds the memory of one pass.
_REFRESH_STEPS_PER_PASS = 262_144


def concat_segments(*parts: SegmentSamples) -> SegmentSamples:
    """Concatenate batches of segments along the batch dimension."""
    if len(parts) == 1:
        return parts[0]
    return SegmentSamples(*(th.cat(fields, dim=0) for fields in zip(*parts)))


def masked_mean(values: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Mean of ``values`` over the steps where ``mask`` is 1 (0 when none is)."""
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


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

    def state_dict(self) -> dict[str, Any]:
        """The buffer's contents and position, on the CPU (what ``save_replay_buffer`` writes)."""
        return {
            "capacity": self.capacity,
            "rollout_length": self.rollout_length,
            "pos": self.pos,
            "full": self.full,
            "storage": {name: value.cpu() for name, value in self.storage.items()},
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any], capacity: int, *sizes: int, device: th.device) -> SegmentBuffer:
        """
        A buffer of ``capacity`` holding :meth:`state_dict`'s segments: the newest that fit, oldest first.

        :param state: a saved state
        :param capacity: the new buffer's capacity (the saved one's may differ)
        :param sizes: ``rollout_length, obs_dim, action_dim, hidden_size`` of the new buffer
        :param device: torch device
        :return: the buffer
        """
        rollout_length, obs_dim, action_dim, hidden_size = sizes
        if int(state["rollout_length"]) != rollout_length:
            raise ValueError(
                f"The saved model segments have rollout_length={state['rollout_length']}, the model {rollout_length}."
            )
        saved = cls(int(state["capacity"]), rollout_length, obs_dim, action_dim, hidden_size, device)
        saved.load_state_dict(state)
        if saved.capacity == capacity:
            return saved
        order = th.arange(saved.pos)
        if saved.full:
            order = th.cat([th.arange(saved.pos, saved.capacity), order])
        resized = cls(capacity, rollout_length, obs_dim, action_dim, hidden_size, device)
        resized.add(SegmentSamples(**{name: value[order.to(device)] for name, value in saved.storage.items()}))
        return resized

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """
        Restore :meth:`state_dict`'s contents (onto this buffer's device).

        :param state: a state of a buffer with the same capacity, segment length and sizes
        """
        for name, value in self.storage.items():
            saved = state["storage"].get(name)
            if saved is None or tuple(saved.shape) != tuple(value.shape):
                raise ValueError(
                    f"The saved segments' {name} have shape {None if saved is None else tuple(saved.shape)}, this "
                    f"buffer's {tuple(value.shape)}: the buffer was saved with other sizes (capacity, rollout_length, "
                    "spaces or gru_hidden_size)."
                )
        for name, value in self.storage.items():
            value.copy_(state["storage"][name])
        self.pos, self.full = int(state["pos"]), bool(state["full"])

    def sample(self, batch_size: int, generator: th.Generator | None = None) -> SegmentSamples:
        """Uniformly sampled segments."""
        if len(self) == 0:
            raise RuntimeError("The segment buffer is empty: generate model rollouts first.")
        index = th.randint(len(self), (batch_size,), device=self.device, generator=generator)
        return SegmentSamples(**{name: value[index] for name, value in self.storage.items()})

"""Buffers of k-step segments: model rollouts (:class:`SegmentBuffer`) and the helpers of segment minibatches.

The real data's buffer, which holds the recurrent policy's GRU states, is
:class:`~sb3_modap.common.recurrent.buffers.OfflineSegmentBuffer`. Both sample :class:`SegmentSamples` through
``sample(batch_size, generator)``, so that a SAC minibatch is the real buffer's sample concatenated with the model
buffer's (:func:`concat_segments`).
"""

from __future__ import annotations

from typing import Any

import torch as th

from sb3_modap.common.moved_paths import moved_attribute
from sb3_modap.common.type_aliases import SegmentSamples

__all__ = ["SegmentBuffer", "concat_segments", "masked_mean"]


def concat_segments(*parts: SegmentSamples) -> SegmentSamples:
    """Concatenate batches of segments along the batch dimension."""
    if len(parts) == 1:
        return parts[0]
    return SegmentSamples(*(th.cat(fields, dim=0) for fields in zip(*parts)))


def masked_mean(values: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Mean of ``values`` over the steps where ``mask`` is 1 (0 when none is)."""
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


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


def __getattr__(name: str) -> Any:
    # OfflineSegmentBuffer moved to sb3_modap.common.recurrent.buffers (MOVED_NAMES)
    return moved_attribute(__name__, name)

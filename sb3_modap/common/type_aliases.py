"""Common data structures of sb3-modap."""

from typing import NamedTuple

import torch as th


class SegmentSamples(NamedTuple):
    """
    A batch of ``k``-step segments, the unit of SAC updates in MoDAP.

    The recurrent encoders are unrolled over each segment from the stored start hidden states: step ``t`` feeds
    ``[observations[:, t], actions[:, t - 1]]`` (``previous_actions`` for ``t = 0``). Actions are in the policy's
    squashed ``[-1, 1]`` scale.
    """

    observations: th.Tensor  # (batch, k + 1, obs_dim): s_0 .. s_k
    actions: th.Tensor  # (batch, k, action_dim)
    previous_actions: th.Tensor  # (batch, action_dim): a_{-1}
    rewards: th.Tensor  # (batch, k)
    terminations: th.Tensor  # (batch, k), float
    masks: th.Tensor  # (batch, k), float: 1 for steps inside the segment
    actor_hidden: th.Tensor  # (batch, gru_hidden_size): actor GRU state before s_0
    critic_hidden: th.Tensor  # (batch, gru_hidden_size): critic GRU state before s_0


class TransitionSamples(NamedTuple):
    """A batch of real transitions, actions in the env's units (the dynamics models' inputs)."""

    observations: th.Tensor  # (batch, obs_dim)
    actions: th.Tensor  # (batch, action_dim)
    next_observations: th.Tensor  # (batch, obs_dim)
    rewards: th.Tensor  # (batch,)

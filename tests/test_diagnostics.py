"""The training diagnostics: the critics' value on real data against its Monte-Carlo return."""

from __future__ import annotations

import numpy as np
import torch as th

from helpers import ACT_DIM, HIDDEN, OBS_DIM, make_policy
from sb3_modap.common.data import OfflineData
from sb3_modap.common.recurrent.buffers import OfflineSegmentBuffer
from sb3_modap.modap.diagnostics import real_value_check


def random_episodes(lengths=(3, 5, 1)) -> OfflineData:
    rng = np.random.default_rng(0)
    return OfflineData.from_episodes(
        [
            dict(observations=rng.normal(size=(n + 1, OBS_DIM)), actions=rng.uniform(-2, 2, (n, ACT_DIM)),
                 rewards=rng.normal(size=n), terminations=np.arange(n) == n - 1, truncations=np.zeros(n, bool))
            for n in lengths
        ]
    )  # fmt: skip


def test_real_value_check_on_given_transitions_with_the_actor() -> None:
    policy = make_policy(action_bound=2.0)
    buffer = OfflineSegmentBuffer(random_episodes(), 2, policy.action_space, HIDDEN, "cpu")
    buffer.refresh_hidden(policy.actor.encoder, policy.critic.encoder)
    returns = buffer.returns_to_go(0.9)
    starts = th.tensor([0, 4, 5])
    check = real_value_check(policy.critic, buffer, returns, starts=starts, actor=policy.actor)
    # the same numbers by hand: one GRU step from each transition's stored state, then the critics' minimum
    obs, previous = buffer.observations[starts], buffer.scaled_previous_actions[starts]
    with th.no_grad():
        critic_latent = policy.critic.encoder.step(obs, previous, buffer.critic_hidden[starts])
        q_data = policy.critic(obs, critic_latent, buffer.scaled_actions[starts]).min(0).values
        actor_latent = policy.actor.encoder.step(obs, previous, buffer.actor_hidden[starts])
        q_pi = policy.critic(obs, critic_latent, policy.actor.act(obs, actor_latent, deterministic=True)).min(0).values
    assert abs(check["q_real"] - q_data.mean().item()) < 1e-5
    assert abs(check["q_pi_real"] - q_pi.mean().item()) < 1e-5
    assert abs(check["mc_return_real"] - returns[starts].mean().item()) < 1e-6
    assert abs(check["q_overestimation"] - (check["q_real"] - check["mc_return_real"])) < 1e-9
    # drawn transitions without an actor: what MoDAP logs every iteration
    drawn = real_value_check(policy.critic, buffer, returns, n=16)
    assert set(drawn) == {"q_real", "mc_return_real", "q_overestimation"}

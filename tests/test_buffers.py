"""The buffers of k-step segments: real-data windows, masks, previous actions and GRU states; the model-rollout FIFO."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from helpers import ACT_DIM, HIDDEN, OBS_DIM, make_policy
from sb3_modap.common.buffers import SegmentBuffer, concat_segments, masked_mean
from sb3_modap.common.data import OfflineData
from sb3_modap.common.recurrent.buffers import OfflineSegmentBuffer
from sb3_modap.common.type_aliases import SegmentSamples

EPISODE_LENGTHS = (3, 5, 1)


def episodes_data(lengths=EPISODE_LENGTHS, action_bound: float = 2.0) -> OfflineData:
    """Episodes whose observations are ``[episode, step, 0]`` and actions ``[episode + step / 10, -1]`` (env units)."""
    episodes = []
    for e, length in enumerate(lengths):
        steps = np.arange(length + 1)
        observations = np.stack([np.full(length + 1, e), steps, np.zeros(length + 1)], axis=1)
        actions = np.stack([e + steps[:-1] / 10, -np.ones(length)], axis=1) * action_bound / 4
        terminations = np.zeros(length, dtype=bool)
        terminations[-1] = e == 0  # the first episode terminates, the others are truncated
        episodes.append(
            dict(observations=observations, actions=actions, rewards=steps[:-1] + 100.0 * e,
                 terminations=terminations, truncations=~terminations & (steps[:-1] == length - 1))
        )  # fmt: skip
    return OfflineData.from_episodes(episodes, dataset_id="test/episodes-v0")


def action_space(bound: float = 2.0, low_shift: float = 0.0) -> spaces.Box:
    return spaces.Box(-bound + low_shift, bound, (ACT_DIM,), np.float32)


def test_windows_and_masks_across_episode_ends() -> None:
    data = episodes_data()
    buffer = OfflineSegmentBuffer(data, 3, action_space(), HIDDEN, "cpu")
    assert len(buffer) == sum(EPISODE_LENGTHS)
    # transition 1 of episode 0 (length 3): two steps left in its episode, the third repeats its last transition
    segments = buffer.segments(th.tensor([1, 3, 8]))
    assert segments.masks.tolist() == [[1, 1, 0], [1, 1, 1], [1, 0, 0]]
    # s_0 .. s_k: [episode, step]; past the end the last next-observation repeats
    assert segments.observations[0, :, 1].tolist() == [1, 2, 3, 3]
    assert segments.observations[0, :, 0].tolist() == [0, 0, 0, 0]
    assert segments.observations[1, :, 0].tolist() == [1, 1, 1, 1] and segments.observations[1, :, 1].tolist() == [0, 1, 2, 3]
    assert segments.observations[2, :, 0].tolist() == [2, 2, 2, 2]  # the one-step episode never reaches episode 1's data
    assert segments.rewards[1].tolist() == [100.0, 101.0, 102.0]
    # the terminal step of episode 0 is flagged; truncation is not a termination
    assert segments.terminations[0].tolist() == [0, 1, 1]
    assert segments.terminations[1].sum() == 0


def test_previous_actions_zero_at_episode_start_and_scaled() -> None:
    data = episodes_data(action_bound=2.0)
    # asymmetric bounds: the zero previous action must be zero in the policy's scale, not the env's zero scaled
    space = action_space(bound=2.0, low_shift=1.0)
    buffer = OfflineSegmentBuffer(data, 2, space, HIDDEN, "cpu")
    starts = th.tensor([0, 3, 8])  # the first step of each episode
    assert th.equal(buffer.segments(starts).previous_actions, th.zeros(3, ACT_DIM))
    later = buffer.segments(th.tensor([1, 4]))
    low, high = space.low, space.high
    expected = np.clip(2 * (data.actions[[0, 3]] - low) / (high - low) - 1, -1, 1)
    np.testing.assert_allclose(later.previous_actions.numpy(), expected, rtol=1e-6)
    # segment actions are in the squashed scale, env-unit actions feed the dynamics
    expected_actions = np.clip(2 * (data.actions[[1, 4]] - low) / (high - low) - 1, -1, 1)
    np.testing.assert_allclose(later.actions[:, 0].numpy(), expected_actions, rtol=1e-6)
    transitions = buffer.sample_transitions(64, generator=th.Generator().manual_seed(0))
    rows = transitions.observations[:, 1].long() + th.as_tensor(data.episode_starts)[transitions.observations[:, 0].long()]
    np.testing.assert_allclose(transitions.actions.numpy(), data.actions[rows.numpy()])
    np.testing.assert_allclose(transitions.next_observations.numpy(), data.next_observations[rows.numpy()])


def test_refreshed_hidden_states_equal_a_step_by_step_gru() -> None:
    data = episodes_data()
    policy = make_policy(action_bound=2.0)
    buffer = OfflineSegmentBuffer(data, 2, policy.action_space, HIDDEN, "cpu")
    assert th.equal(buffer.actor_hidden, th.zeros(len(buffer), HIDDEN))  # zero until refreshed
    buffer.refresh_hidden(policy.actor.encoder, policy.critic.encoder)
    for encoder, refreshed in ((policy.actor.encoder, buffer.actor_hidden), (policy.critic.encoder, buffer.critic_hidden)):
        for start, length in zip(data.episode_starts, data.episode_lengths):
            hidden = th.zeros(1, HIDDEN)
            previous = th.zeros(1, ACT_DIM)
            for i in range(start, start + length):
                # the state *before* observation i, then one GRU step on [s_i, a_{i-1}]
                th.testing.assert_close(refreshed[i : i + 1], hidden, atol=1e-5, rtol=1e-5)
                with th.no_grad():
                    hidden = encoder.step(buffer.observations[i : i + 1], previous, hidden)
                previous = buffer.scaled_actions[i : i + 1]
    # the segments carry those states
    th.testing.assert_close(buffer.segments(th.tensor([4])).actor_hidden, buffer.actor_hidden[4:5])


def test_refresh_in_chunks_matches_one_pass(monkeypatch: pytest.MonkeyPatch) -> None:
    import sb3_modap.common.recurrent.buffers as buffers

    data = episodes_data(lengths=(4, 2, 6, 3))
    policy = make_policy(action_bound=2.0)
    one_pass = OfflineSegmentBuffer(data, 2, policy.action_space, HIDDEN, "cpu")
    one_pass.refresh_hidden(policy.actor.encoder, policy.critic.encoder)
    monkeypatch.setattr(buffers, "_REFRESH_STEPS_PER_PASS", 6)  # one episode per pass
    chunked = OfflineSegmentBuffer(data, 2, policy.action_space, HIDDEN, "cpu")
    chunked.refresh_hidden(policy.actor.encoder, policy.critic.encoder)
    th.testing.assert_close(chunked.actor_hidden, one_pass.actor_hidden)
    th.testing.assert_close(chunked.critic_hidden, one_pass.critic_hidden)


def test_real_and_model_buffers_share_one_sampling_interface() -> None:
    data = episodes_data()
    real = OfflineSegmentBuffer(data, 2, action_space(), HIDDEN, "cpu")
    model = SegmentBuffer(16, 2, OBS_DIM, ACT_DIM, HIDDEN, th.device("cpu"))
    model.add(real.sample(16, generator=th.Generator().manual_seed(1)))
    parts = [buffer.sample(n, generator=th.Generator().manual_seed(0)) for buffer, n in ((real, 3), (model, 5))]
    batch = concat_segments(*parts)
    assert isinstance(batch, SegmentSamples) and len(batch.rewards) == 8
    for field, first, second in zip(batch, *parts):
        assert th.equal(field, th.cat([first, second])), "concat_segments keeps the order of the parts"
    # the same generator state draws the same segments
    again = real.sample(3, generator=th.Generator().manual_seed(0))
    assert all(th.equal(a, b) for a, b in zip(again, parts[0]))


def test_masked_mean() -> None:
    values = th.tensor([[1.0, 2.0, 100.0], [3.0, 4.0, 5.0]])
    mask = th.tensor([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0]])
    assert masked_mean(values, mask).item() == pytest.approx(3.0)
    assert masked_mean(values, th.zeros_like(mask)).item() == 0.0


def tagged_segments(tags: list[int], k: int = 2, dtype: th.dtype = th.float32) -> SegmentSamples:
    """Segments whose every entry equals their tag."""
    tag = th.tensor(tags, dtype=dtype)
    n = len(tags)

    def filled(*shape: int) -> th.Tensor:
        return tag.reshape(n, *([1] * len(shape))).expand(n, *shape).clone()

    return SegmentSamples(
        observations=filled(k + 1, OBS_DIM),
        actions=filled(k, ACT_DIM),
        previous_actions=filled(ACT_DIM),
        rewards=filled(k),
        terminations=filled(k),
        masks=filled(k),
        actor_hidden=filled(HIDDEN),
        critic_hidden=filled(HIDDEN),
    )


def stored_tags(buffer: SegmentBuffer) -> list[int]:
    tags = buffer.storage["rewards"][:, 0]
    for name, value in buffer.storage.items():
        assert (value == tags.reshape(-1, *([1] * (value.dim() - 1)))).all(), f"{name} out of step with the others"
    return [int(t) for t in tags[: len(buffer)]]


def test_segment_buffer_fifo_order_and_capacity() -> None:
    buffer = SegmentBuffer(5, 2, OBS_DIM, ACT_DIM, HIDDEN, th.device("cpu"))
    assert len(buffer) == 0
    with pytest.raises(RuntimeError, match="empty"):
        buffer.sample(4)
    buffer.add(tagged_segments([1, 2, 3]))
    assert len(buffer) == 3 and not buffer.full and stored_tags(buffer) == [1, 2, 3]
    buffer.add(tagged_segments([4, 5, 6, 7]))  # fills the last two slots, then overwrites the two oldest
    assert len(buffer) == 5 and buffer.full and buffer.pos == 2
    assert stored_tags(buffer) == [6, 7, 3, 4, 5]
    buffer.add(tagged_segments([8]))
    assert stored_tags(buffer) == [6, 7, 8, 4, 5] and buffer.pos == 3
    buffer.add(tagged_segments(list(range(10, 17)), dtype=th.float64))  # more than the capacity: the newest 5 are kept
    assert len(buffer) == 5
    assert sorted(stored_tags(buffer)) == [12, 13, 14, 15, 16]
    assert stored_tags(buffer) == [14, 15, 16, 12, 13] and buffer.pos == 3  # written from slot 3 on, wrapping
    assert all(value.dtype == th.float32 for value in buffer.storage.values())


def test_segment_buffer_sample() -> None:
    buffer = SegmentBuffer(8, 2, OBS_DIM, ACT_DIM, HIDDEN, th.device("cpu"))
    buffer.add(tagged_segments([1, 2, 3]))
    batch = buffer.sample(50, generator=th.Generator().manual_seed(0))
    assert isinstance(batch, SegmentSamples)
    assert batch.observations.shape == (50, 3, OBS_DIM) and batch.actions.shape == (50, 2, ACT_DIM)
    assert batch.rewards.shape == batch.masks.shape == (50, 2) and batch.actor_hidden.shape == (50, HIDDEN)
    assert set(batch.rewards[:, 0].tolist()) == {1.0, 2.0, 3.0}  # only stored segments, never the empty slots
    again = buffer.sample(50, generator=th.Generator().manual_seed(0))
    assert all(th.equal(a, b) for a, b in zip(batch, again, strict=True))


def test_returns_to_go_are_discounted_within_episodes() -> None:
    data = episodes_data()
    returns = OfflineSegmentBuffer(data, 2, action_space(), HIDDEN, "cpu").returns_to_go(0.9).numpy()
    for start, length in zip(data.episode_starts, data.episode_lengths):
        for t in range(length):
            rewards = data.rewards[start + t : start + length]
            expected = float(np.sum(rewards * 0.9 ** np.arange(len(rewards))))
            assert returns[start + t] == pytest.approx(expected, rel=1e-5)

"""Model rollouts, the replay generator: shapes, units, termination masks, clipping, one elite per start, seeding."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from helpers import ACT_DIM, HIDDEN, OBS_DIM, constant_ensemble, make_policy, make_start, random_ensemble, set_ranges
from sb3_modap.common.buffers import SegmentBuffer
from sb3_modap.common.rollout import model_rollout
from sb3_modap.common.termination import never_terminate
from sb3_modap.common.type_aliases import SegmentSamples


def test_rollout_shapes_and_fields() -> None:
    policy, ensemble = make_policy(), random_ensemble()
    start = make_start(th.randn(32, OBS_DIM))
    segments, stats = model_rollout(policy, ensemble, start, 4, never_terminate)
    assert isinstance(segments, SegmentSamples)
    assert segments.observations.shape == (32, 5, OBS_DIM)
    assert segments.actions.shape == (32, 4, ACT_DIM)
    assert segments.previous_actions.shape == (32, ACT_DIM)
    for name in ("rewards", "terminations", "masks"):
        assert getattr(segments, name).shape == (32, 4), name
    assert segments.actor_hidden.shape == segments.critic_hidden.shape == (32, HIDDEN)
    th.testing.assert_close(segments.observations[:, 0], start.observations[:, 0])
    for name in ("previous_actions", "actor_hidden", "critic_hidden"):
        assert th.equal(getattr(segments, name), getattr(start, name)), name
    assert segments.actions.abs().max() <= 1.0  # the policy's squashed scale
    assert (segments.masks == 1).all() and (segments.terminations == 0).all()
    assert all(t.dtype == th.float32 for t in segments)
    assert set(stats) == {"reward_mean", "termination_rate", "data_reward_mean", "reward_gap"}
    assert stats["termination_rate"] == 0.0
    assert stats["reward_gap"] == pytest.approx(stats["reward_mean"] - float(ensemble.data_reward_mean))
    # the segments fit the FIFO buffer as they are
    buffer = SegmentBuffer(64, 4, OBS_DIM, ACT_DIM, HIDDEN, th.device("cpu"))
    buffer.add(segments)
    assert len(buffer) == 32 and th.equal(buffer.storage["observations"][:32], segments.observations)


def test_rollout_feeds_actions_in_env_units() -> None:
    policy, ensemble = make_policy(action_bound=2.0), random_ensemble()
    seen = []
    original = ensemble.forward_normalized

    def spy(obs, actions, members="elites"):
        seen.append(actions.clone())
        return original(obs, actions, members)

    ensemble.forward_normalized = spy  # type: ignore[method-assign]
    segments, _ = model_rollout(policy, ensemble, make_start(th.randn(8, OBS_DIM)), 3, never_terminate)
    th.testing.assert_close(th.stack(seen, 1), 2.0 * segments.actions)


def test_rollout_masks_after_custom_termination() -> None:
    """Even rows terminate at step 1, every row at step 3: masks are 1 up to and including the terminating step."""
    n, k = 10, 5
    calls = []

    def termination_fn(obs, action, next_obs):
        step = len(calls)
        calls.append(step)
        done = th.zeros(len(next_obs), dtype=th.bool)
        if step == 1:
            done[::2] = True
        if step >= 3:
            done[:] = True
        return done

    segments, stats = model_rollout(make_policy(), random_ensemble(), make_start(th.randn(n, OBS_DIM)), k, termination_fn)
    assert calls == list(range(k))
    even, odd = segments.masks[::2], segments.masks[1::2]
    th.testing.assert_close(even, th.tensor([[1.0, 1.0, 0.0, 0.0, 0.0]]).expand(5, -1))
    th.testing.assert_close(odd, th.tensor([[1.0, 1.0, 1.0, 1.0, 0.0]]).expand(5, -1))
    th.testing.assert_close(segments.terminations[::2], th.tensor([[0.0, 1.0, 0.0, 0.0, 0.0]]).expand(5, -1))
    th.testing.assert_close(segments.terminations[1::2], th.tensor([[0.0, 0.0, 0.0, 1.0, 0.0]]).expand(5, -1))
    assert stats["termination_rate"] == pytest.approx(10 / segments.masks.sum().item())


def test_rollout_masks_after_threshold_termination() -> None:
    """Deterministic dynamics obs[0] += 0.3 per step, termination when obs[0] > 1: the step is known per row."""
    n, k, delta = 12, 6, 0.3
    deltas = np.tile([delta, 0.0, 0.0], (3, 1))
    ensemble = constant_ensemble(deltas, np.zeros(3), elites=[0, 1, 2])
    start_obs = th.zeros(n, OBS_DIM)
    start_obs[:, 0] = th.linspace(-1.0, 0.95, n)

    segments, _ = model_rollout(
        make_policy(), ensemble, make_start(start_obs), k, lambda obs, action, next_obs: next_obs[..., 0] > 1.0
    )
    path = start_obs[:, :1].numpy() + delta * np.arange(1, k + 1)  # obs[0] after each step: (n, k)
    np.testing.assert_allclose(segments.observations[:, 1:, 0].numpy(), path, atol=1e-5)
    crossed = path > 1.0
    first = np.where(crossed.any(1), crossed.argmax(1), k)  # the terminating step, k when none
    steps = np.arange(k)
    np.testing.assert_array_equal(segments.masks.numpy(), (steps[None] <= first[:, None]).astype(np.float32))
    np.testing.assert_array_equal(segments.terminations.numpy(), (steps[None] == first[:, None]).astype(np.float32))
    assert (first < k).any() and (first == k).any() and len(set(first.tolist())) > 3


@pytest.mark.parametrize("obs_clip_margin", [0.0, 0.1, 0.25])
def test_rollout_clips_observations_and_rewards(obs_clip_margin: float) -> None:
    # obs[0] rises by 0.5, obs[1] falls by 0.5 per step, in a data range of [-1, 1]: clipped at 1 + 2 * margin
    deltas = np.tile([0.5, -0.5, 0.0], (3, 1))
    ensemble = constant_ensemble(deltas, np.array([5.0, 6.0, 7.0]), elites=[0, 1, 2])
    set_ranges(ensemble, obs_range=1.0, reward_range=(-1.0, 2.0))
    segments, _ = model_rollout(make_policy(), ensemble, make_start(th.zeros(4, OBS_DIM)), 4, never_terminate, obs_clip_margin)
    bound = 1.0 + 2.0 * obs_clip_margin
    expected = np.minimum(0.5 * np.arange(5), bound)
    np.testing.assert_allclose(segments.observations[:, :, 0].numpy(), np.tile(expected, (4, 1)), atol=1e-6)
    np.testing.assert_allclose(segments.observations[:, :, 1].numpy(), -np.tile(expected, (4, 1)), atol=1e-6)
    assert segments.observations.abs().max() <= bound + 1e-6
    np.testing.assert_array_equal(segments.rewards.numpy(), 2.0)  # the mean reward 6 clipped to the data's maximum

    # rewards below the data range are clipped to its minimum
    with th.no_grad():
        ensemble.output_layer.bias[:, 0, OBS_DIM] = -9.0
    segments, _ = model_rollout(make_policy(), ensemble, make_start(th.zeros(4, OBS_DIM)), 2, never_terminate, obs_clip_margin)
    np.testing.assert_array_equal(segments.rewards.numpy(), -1.0)


def test_rollout_one_elite_per_start() -> None:
    """Each start follows exactly one elite for all its steps; the reward is the elites' mean reward for every start."""
    n, k = 600, 4
    deltas = np.outer(0.01 * np.arange(1, 6), [1.0, 2.0, 3.0])  # member m moves by (m + 1) * [0.01, 0.02, 0.03]
    rewards = np.arange(5, dtype=np.float64)
    elites = [4, 1, 3]
    ensemble = constant_ensemble(deltas, rewards, elites=elites)
    th.manual_seed(0)
    segments, _ = model_rollout(make_policy(), ensemble, make_start(th.randn(n, OBS_DIM)), k, never_terminate)
    steps = (segments.observations[:, 1:] - segments.observations[:, :-1]).numpy()  # (n, k, obs_dim)
    distance = np.abs(steps[:, :, None, :] - deltas[None, None]).max(-1)  # (n, k, n_init_models)
    member = distance.argmin(-1)  # the member each step followed
    assert (distance.min(-1) < 1e-5).all(), "a step followed no member"
    assert (member == member[:, :1]).all(), "a start switched members during its rollout"
    assert set(np.unique(member)) == set(elites), "starts followed a non-elite member, or an elite was never drawn"
    counts = np.bincount(member[:, 0], minlength=5)[elites]
    assert counts.min() > 150, f"elites are not drawn uniformly: {counts}"
    np.testing.assert_allclose(segments.rewards.numpy(), rewards[elites].mean(), rtol=1e-6)


def test_rollout_reproducible_under_seed() -> None:
    policy, ensemble = make_policy(), random_ensemble()
    start = make_start(th.randn(64, OBS_DIM))

    def run(seed: int, generator_seed: int | None = None) -> SegmentSamples:
        th.manual_seed(seed)
        generator = None if generator_seed is None else th.Generator().manual_seed(generator_seed)
        return model_rollout(policy, ensemble, start, 5, never_terminate, generator=generator)[0]

    first, again, other = run(0), run(0), run(1)
    for a, b in zip(first, again, strict=True):
        assert th.equal(a, b)
    assert not th.equal(first.observations, other.observations)
    for a, b in zip(run(0, generator_seed=3), run(0, generator_seed=3), strict=True):
        assert th.equal(a, b)
    assert not th.equal(run(0, generator_seed=3).observations, run(0, generator_seed=4).observations)


def test_rollout_uncertainty_penalty() -> None:
    policy, ensemble = make_policy(), random_ensemble()
    start = make_start(th.randn(32, OBS_DIM))
    th.manual_seed(0)
    plain, plain_stats = model_rollout(policy, ensemble, start, 3, never_terminate)
    th.manual_seed(0)
    penalised, stats = model_rollout(policy, ensemble, start, 3, never_terminate, uncertainty_penalty=0.5)
    assert th.equal(plain.observations, penalised.observations)
    assert (penalised.rewards < plain.rewards).all()
    assert stats["uncertainty_mean"] > 0 and "uncertainty_mean" not in plain_stats


def test_rollout_penalty_scale_divides_the_uncertainty() -> None:
    """A penalty of 0.5 over a scale of 2 takes off what a penalty of 0.25 on the raw uncertainty does."""
    policy, ensemble = make_policy(), random_ensemble()
    start = make_start(th.randn(32, OBS_DIM))
    th.manual_seed(0)
    raw, _ = model_rollout(policy, ensemble, start, 3, never_terminate, uncertainty_penalty=0.25)
    th.manual_seed(0)
    scaled, _ = model_rollout(policy, ensemble, start, 3, never_terminate, uncertainty_penalty=0.5, uncertainty_scale=2.0)
    th.testing.assert_close(scaled.rewards, raw.rewards)


def test_rollout_stops_at_the_first_step_above_max_uncertainty() -> None:
    """Masks fall to 0 at a row's first step whose uncertainty exceeds the cut-off and stay 0; no later segment."""
    policy, ensemble = make_policy(), random_ensemble()
    n, k = 64, 4
    start = make_start(th.randn(n, OBS_DIM))
    seen = []
    original = ensemble.penalty_uncertainty

    def spy(logstd: th.Tensor) -> th.Tensor:
        seen.append(original(logstd))
        return seen[-1]

    ensemble.penalty_uncertainty = spy  # type: ignore[method-assign]
    th.manual_seed(0)
    _, free_stats = model_rollout(policy, ensemble, start, k, never_terminate, max_uncertainty=float("inf"))
    cutoff = th.stack(seen).median()
    seen.clear()
    th.manual_seed(0)
    segments, stats = model_rollout(policy, ensemble, start, k, never_terminate, max_uncertainty=cutoff, horizon=2 * k)
    expected = (th.stack(seen[:k], 1) <= cutoff).float().cumprod(1)  # the first segment's steps, rows in order
    assert 0 < expected.sum() < expected.numel()  # some rows cut, some not
    # rows cut at their first step leave no segment; the others keep theirs, masked from the cut on
    started = expected[:, 0] > 0
    assert not started.all()
    first = segments.masks[: int(started.sum())]
    assert th.equal(first, expected[started])
    second = segments.masks[int(started.sum()) :]
    assert 0 < len(second) <= int(expected[:, -1].sum()) and (second[:, 0] > 0).all()  # only rows alive to the end go on
    assert free_stats["truncation_rate"] == 0.0 and stats["truncation_rate"] > 0
    assert stats["alive_at_horizon"] < 1.0
    # every step cut: no segment, no reward to report, finite rates
    everything_cut, cut_stats = model_rollout(policy, ensemble, start, k, never_terminate, max_uncertainty=-1.0)
    assert len(everything_cut.masks) == 0 and "reward_mean" not in cut_stats
    assert cut_stats["truncation_rate"] == 1.0 and np.isfinite(cut_stats["termination_rate"])


def test_long_rollout_is_cut_into_chained_segments() -> None:
    """horizon = 3 k: three k-step segments per start, each starting where the last ended, GRU states carried."""
    policy, ensemble = make_policy(), random_ensemble()
    n, k = 6, 2
    start = make_start(th.randn(n, OBS_DIM))
    th.manual_seed(0)
    segments, stats = model_rollout(policy, ensemble, start, k, never_terminate, horizon=3 * k)
    assert segments.observations.shape == (3 * n, k + 1, OBS_DIM)
    first, second, third = (SegmentSamples(*(x[i * n : (i + 1) * n] for x in segments)) for i in range(3))
    assert th.equal(first.actor_hidden, start.actor_hidden) and th.equal(first.critic_hidden, start.critic_hidden)
    for before, after in ((first, second), (second, third)):
        th.testing.assert_close(after.observations[:, 0], before.observations[:, -1])
        th.testing.assert_close(after.previous_actions, before.actions[:, -1])
        # the stored states are those of the GRUs unrolled over the earlier segment
        previous = th.cat([before.previous_actions.unsqueeze(1), before.actions[:, :-1]], dim=1)
        with th.no_grad():
            actor_z = policy.actor.encoder(before.observations[:, :-1], previous, before.actor_hidden)[:, -1]
            critic_z = policy.critic.encoder(before.observations[:, :-1], previous, before.critic_hidden)[:, -1]
        th.testing.assert_close(after.actor_hidden, actor_z)
        th.testing.assert_close(after.critic_hidden, critic_z)
    assert stats["alive_at_horizon"] == 1.0


def test_long_rollout_drops_segments_after_termination() -> None:
    n, k = 8, 2
    calls = []

    def termination_fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        calls.append(1)  # even rows end at the second step of their first segment
        done = th.zeros(len(next_obs), dtype=th.bool)
        if len(calls) == 2:
            done[::2] = True
        return done

    start = make_start(th.randn(n, OBS_DIM))
    segments, stats = model_rollout(make_policy(), random_ensemble(), start, k, termination_fn, horizon=2 * k)
    assert len(segments.rewards) == n + n // 2  # the ended rows get no second segment
    assert stats["alive_at_horizon"] == 0.5
    with pytest.raises(ValueError, match="multiple"):
        model_rollout(make_policy(), random_ensemble(), start, k, termination_fn, horizon=3)

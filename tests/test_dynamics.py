"""The dynamics ensemble (fit, elites, inspection API, save/load), the model rollouts and the segment buffer."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from sb3_modap.common.data import OfflineData
from sb3_modap.common.dynamics import DynamicsEnsemble, EnsembleLinear
from sb3_modap.common.rollout import SegmentBuffer, model_rollout
from sb3_modap.common.termination import never_terminate
from sb3_modap.common.type_aliases import SegmentSamples
from sb3_modap.modap.policies import MlpGruPolicy

OBS_DIM, ACT_DIM = 3, 2

# A known linear-Gaussian system: s' = A s + B a + N(0, diag(SIGMA)^2), r = c.s + d.a + N(0, REWARD_SIGMA^2).
A = np.array([[0.9, 0.1, 0.0], [-0.2, 0.8, 0.1], [0.0, 0.3, 0.7]])
B = np.array([[0.5, 0.0], [0.0, -0.4], [0.3, 0.2]])
C = np.array([1.0, -0.5, 0.25])
D = np.array([0.2, -0.1])
SIGMA = np.array([0.1, 0.2, 0.3])
REWARD_SIGMA = 0.3
TRUE_STD = np.append(SIGMA, REWARD_SIGMA)  # (obs_dim + 1,)

# What a model of that system must achieve, per elite and per output dimension of [next_obs, reward]:
MEAN_TOLERANCE = 0.35  # RMSE of the predicted mean against the true mean, in units of the true noise std
STD_TOLERANCE = 1.25  # predicted std within a factor of the true one


def linear_system_inputs(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs and the true mean of ``[next_obs, reward]``: ``(obs, actions, true_mean)``."""
    obs = rng.normal(size=(n, OBS_DIM))
    actions = rng.uniform(-1.0, 1.0, size=(n, ACT_DIM))
    true_mean = np.concatenate([obs @ A.T + actions @ B.T, (obs @ C + actions @ D)[:, None]], axis=1)
    return obs, actions, true_mean


def offline_data(obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, next_obs: np.ndarray) -> OfflineData:
    n = len(rewards)
    f32 = np.float32
    return OfflineData(
        observations=obs.astype(f32),
        actions=actions.astype(f32),
        rewards=rewards.astype(f32),
        next_observations=next_obs.astype(f32),
        terminations=np.zeros(n, dtype=bool),
        truncations=np.zeros(n, dtype=bool),
        episode_index=np.zeros(n, dtype=np.int64),
        step_index=np.arange(n),
        episode_starts=np.array([0]),
        episode_lengths=np.array([n]),
    )


def linear_system_data(n: int, seed: int) -> OfflineData:
    rng = np.random.default_rng(seed)
    obs, actions, true_mean = linear_system_inputs(n, rng)
    sample = true_mean + TRUE_STD * rng.normal(size=true_mean.shape)
    return offline_data(obs, actions, sample[:, -1], sample[:, :-1])


def small_ensemble(**kwargs) -> DynamicsEnsemble:
    kwargs = {
        "n_init_models": 4,
        "n_models": 3,
        "net_arch": [64, 64],
        "max_epochs": 60,
        "max_epochs_since_update": 10,
        "device": "cpu",
        **kwargs,
    }
    return DynamicsEnsemble(OBS_DIM, ACT_DIM, **kwargs)


@pytest.fixture(scope="module")
def linear_data() -> OfflineData:
    return linear_system_data(5000, seed=0)


@pytest.fixture(scope="module")
def fitted(linear_data: OfflineData) -> tuple[DynamicsEnsemble, dict, list[th.Tensor]]:
    """An ensemble fitted on the linear system, its fit info and every holdout evaluation the fit made."""
    th.manual_seed(0)
    ensemble = small_ensemble()
    calls: list[th.Tensor] = []
    original = ensemble.holdout_losses

    def recording_holdout_losses(*args):
        mse = original(*args)
        calls.append(mse.clone())
        return mse

    ensemble.holdout_losses = recording_holdout_losses  # type: ignore[method-assign]
    info = ensemble.fit(linear_data, seed=0)
    del ensemble.holdout_losses
    return ensemble, info, calls


def model_errors(ensemble: DynamicsEnsemble, seed: int = 123) -> tuple[np.ndarray, np.ndarray]:
    """Per elite and output dim: RMSE of the mean / true std, and mean predicted std / true std, on fresh inputs."""
    obs, actions, true_mean = linear_system_inputs(2000, np.random.default_rng(seed))
    mean, std = ensemble.predict(obs, actions)
    rmse = np.sqrt(((mean - true_mean) ** 2).mean(axis=1)) / TRUE_STD
    return rmse, std.mean(axis=1) / TRUE_STD


def within_tolerance(rmse: np.ndarray, std_ratio: np.ndarray) -> bool:
    return bool((rmse < MEAN_TOLERANCE).all() and (std_ratio < STD_TOLERANCE).all() and (std_ratio > 1 / STD_TOLERANCE).all())


# ---------------------------------------------------------------------------------------------------- fitting
def test_recovers_linear_gaussian_system(fitted, linear_data: OfflineData) -> None:
    ensemble, info, _ = fitted
    assert ensemble.is_fitted and 0 < info["epochs"] <= 60
    rmse, std_ratio = model_errors(ensemble)
    assert rmse.shape == std_ratio.shape == (3, OBS_DIM + 1)
    assert within_tolerance(rmse, std_ratio), f"mean RMSE / sigma {rmse.round(3)}, std ratio {std_ratio.round(3)}"

    # the same checks fail for an untrained ensemble that only knows the data's normalisation ...
    untrained = small_ensemble()
    untrained.set_normalizers(linear_data)
    assert not within_tolerance(*model_errors(untrained))
    assert model_errors(untrained)[0].max() > 3 * MEAN_TOLERANCE
    # ... and for the fitted one with its std off by 1.5x, or its mean shifted by a noise std
    _, std_ratio = model_errors(ensemble)
    assert not within_tolerance(rmse, 1.5 * std_ratio)
    assert not within_tolerance(rmse + 1.0, std_ratio)


def test_log_prob_of_true_transitions_matches_true_density(fitted) -> None:
    """In the data's units, the mean log-density of fresh samples approaches the true system's (minus its entropy)."""
    ensemble, _, _ = fitted
    rng = np.random.default_rng(7)
    obs, actions, true_mean = linear_system_inputs(4000, rng)
    sample = true_mean + TRUE_STD * rng.normal(size=true_mean.shape)
    log_prob = ensemble.log_prob(obs, actions, sample[:, :-1], sample[:, -1])
    expected = -np.sum(0.5 + np.log(TRUE_STD) + 0.5 * math.log(2 * math.pi))
    assert log_prob.mean(axis=1) == pytest.approx(np.full(3, expected), abs=0.15)


def test_fit_keeps_each_members_best_weights(fitted, linear_data: OfflineData) -> None:
    ensemble, info, calls = fitted
    per_epoch = th.stack(calls)  # (1 + epochs, n_init_models): before training, then after every epoch
    assert len(per_epoch) == info["epochs"] + 1
    best = per_epoch.min(0).values
    np.testing.assert_allclose(info["holdout_mse"], best.numpy(), rtol=1e-6)
    np.testing.assert_allclose(ensemble.holdout_mse.numpy(), best.numpy(), rtol=1e-6)
    # the weights left in the ensemble are those best epochs' weights
    holdout = ensemble._tensors(linear_data, ensemble.holdout_indices)
    np.testing.assert_allclose(ensemble.holdout_losses(*holdout).numpy(), best.numpy(), rtol=1e-4)
    # early stopping: no 1% improvement of any member in the last max_epochs_since_update epochs (unless capped)
    if info["epochs"] < ensemble.max_epochs:
        before = per_epoch[: -ensemble.max_epochs_since_update].min(0).values
        last = per_epoch[-ensemble.max_epochs_since_update :]
        assert ((before - last) / before <= 0.01).all()


def test_elites_have_the_lowest_holdout_mse(fitted) -> None:
    ensemble, info, _ = fitted
    mse = ensemble.holdout_mse.numpy()
    elites = ensemble.elite_indices.numpy()
    np.testing.assert_array_equal(elites, np.argsort(mse)[: ensemble.n_models])
    np.testing.assert_array_equal(info["elite_indices"], elites)
    others = np.setdiff1d(np.arange(ensemble.n_init_models), elites)
    assert mse[elites].max() <= mse[others].min()


def test_elite_selection_drops_corrupted_members(fitted, linear_data: OfflineData) -> None:
    ensemble = copy.deepcopy(fitted[0])
    # 4 members, 3 elites: corrupting the best member must push it out, and nothing else
    best = int(ensemble.elite_indices[0])
    with th.no_grad():
        ensemble.output_layer.weight[best] += th.randn_like(ensemble.output_layer.weight[best])
    ensemble.max_epochs = 0  # no training: selection only
    info = ensemble.fit(linear_data, seed=1)
    assert info["epochs"] == 0
    assert set(ensemble.elite_indices.tolist()) == set(range(ensemble.n_init_models)) - {best}
    assert int(np.argmax(info["holdout_mse"])) == best


def test_parameter_errors() -> None:
    with pytest.raises(ValueError, match="n_models"):
        DynamicsEnsemble(OBS_DIM, ACT_DIM, n_init_models=3, n_models=4, device="cpu")
    with pytest.raises(ValueError, match="n_models"):
        DynamicsEnsemble(OBS_DIM, ACT_DIM, n_init_models=3, n_models=0, device="cpu")
    with pytest.raises(ValueError, match="members"):
        small_ensemble().forward_normalized(th.zeros(2, OBS_DIM), th.zeros(2, ACT_DIM), members="best")


# ---------------------------------------------------------------------------------------------------- inspection API
def test_predict_and_log_prob_shapes_and_units(fitted) -> None:
    ensemble, _, _ = fitted
    rng = np.random.default_rng(3)
    obs, actions, _ = linear_system_inputs(7, rng)
    next_obs, rewards = rng.normal(size=(7, OBS_DIM)), rng.normal(size=7)
    mean, std = ensemble.predict(obs, actions)
    assert mean.shape == std.shape == (3, 7, OBS_DIM + 1)
    assert mean.dtype == std.dtype == np.float32 and (std > 0).all()
    log_prob = ensemble.log_prob(obs, actions, next_obs, rewards)
    assert log_prob.shape == (3, 7)
    # the diagonal Gaussian density of predict's (mean, std), in the data's units, computed by hand
    x = np.concatenate([next_obs, rewards[:, None]], axis=1)[None]
    mean64, std64 = mean.astype(np.float64), std.astype(np.float64)
    expected = (-0.5 * ((x - mean64) / std64) ** 2 - np.log(std64) - 0.5 * math.log(2 * math.pi)).sum(-1)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-4, atol=1e-3)
    # torch inputs and a (batch, 1) reward column give the same answer
    tensors = [th.as_tensor(v, dtype=th.float32) for v in (obs, actions, next_obs, rewards[:, None])]
    np.testing.assert_allclose(ensemble.log_prob(*tensors), log_prob, rtol=1e-6)


def test_sample_is_reparameterised_and_matches_predict(fitted) -> None:
    ensemble = copy.deepcopy(fitted[0])
    obs, actions, _ = linear_system_inputs(4, np.random.default_rng(4))
    mean, std = ensemble.predict(obs, actions)
    obs_t, act_t = th.as_tensor(obs, dtype=th.float32), th.as_tensor(actions, dtype=th.float32)
    next_obs, reward, _ = ensemble.sample(obs_t, act_t, deterministic=True)
    np.testing.assert_allclose(th.cat([next_obs, reward[..., None]], -1).detach().numpy(), mean, rtol=1e-5, atol=1e-5)
    # many samples of one input: their spread is predict's std
    many_obs, many_act = obs_t[:1].expand(20000, -1), act_t[:1].expand(20000, -1)
    generator = th.Generator().manual_seed(0)
    next_obs, reward, target = ensemble.sample(many_obs, many_act, generator=generator)
    assert next_obs.shape == (3, 20000, OBS_DIM) and reward.shape == (3, 20000) and target.shape == (3, 20000, OBS_DIM + 1)
    samples = th.cat([next_obs, reward[..., None]], -1).detach()
    np.testing.assert_allclose(samples.std(1).numpy(), std[:, 0], rtol=0.05)
    np.testing.assert_allclose(samples.mean(1).numpy(), mean[:, 0], atol=0.05 * std[:, 0].max())
    # gradients flow through the sample into the members' parameters
    ensemble.zero_grad()
    ensemble.sample(obs_t, act_t)[0].sum().backward()
    assert ensemble.output_layer.weight.grad is not None and ensemble.output_layer.weight.grad.abs().sum() > 0


def test_nll_loss_matches_formula() -> None:
    th.manual_seed(0)
    ensemble = small_ensemble(net_arch=[8])
    obs, actions, next_obs, rewards = th.randn(5, OBS_DIM), th.randn(5, ACT_DIM), th.randn(5, OBS_DIM), th.randn(5)
    loss = ensemble.nll_loss(obs, actions, next_obs, rewards, members="all")
    mean, logstd = ensemble.forward_normalized(obs, actions, "all")
    target = ensemble.normalize_target(obs, next_obs, rewards)
    expected = sum(
        (((mean[m] - target) / logstd[m].exp()) ** 2 + 2 * logstd[m]).mean() for m in range(ensemble.n_init_models)
    ) + ensemble.logstd_bound_coef * (ensemble.max_logstd.sum() - ensemble.min_logstd.sum())
    assert loss.shape == () and loss.item() == pytest.approx(expected.item(), rel=1e-5)


@pytest.mark.parametrize("members", [None, [2, 0], [1]])
def test_ensemble_linear_equals_member_loop(members: list[int] | None) -> None:
    th.manual_seed(0)
    layer = EnsembleLinear(4, 6, 5)
    assert layer.weight.shape == (4, 6, 5) and layer.bias.shape == (4, 1, 5)
    index = list(range(4)) if members is None else members
    x = th.randn(len(index), 9, 6)
    out = layer(x, None if members is None else th.tensor(members))
    assert out.shape == (len(index), 9, 5)
    for row, m in enumerate(index):
        expected = F.linear(x[row], layer.weight[m].T, layer.bias[m, 0])
        th.testing.assert_close(out[row], expected, rtol=1e-5, atol=1e-6)


def test_ensemble_forward_equals_member_loop(fitted) -> None:
    ensemble = fitted[0]
    obs, actions = th.randn(11, OBS_DIM), th.randn(11, ACT_DIM)
    with th.no_grad():
        mean, logstd = ensemble.forward_normalized(obs, actions, "all")
        assert mean.shape == logstd.shape == (ensemble.n_init_models, 11, OBS_DIM + 1)
        x = (th.cat([obs, actions], -1) - ensemble.input_mean) / ensemble.input_std
        for m in range(ensemble.n_init_models):
            h = x
            for layer in ensemble.hidden_layers:
                h = F.silu(F.linear(h, layer.weight[m].T, layer.bias[m, 0]))
            out = F.linear(h, ensemble.output_layer.weight[m].T, ensemble.output_layer.bias[m, 0])
            mean_m, logstd_m = out.chunk(2, dim=-1)
            logstd_m = ensemble.max_logstd[0] - F.softplus(ensemble.max_logstd[0] - logstd_m)
            logstd_m = ensemble.min_logstd[0] + F.softplus(logstd_m - ensemble.min_logstd[0])
            th.testing.assert_close(mean[m], mean_m, rtol=1e-5, atol=1e-5)
            th.testing.assert_close(logstd[m], logstd_m, rtol=1e-5, atol=1e-5)
        # elites and an explicit selection are rows of "all"; one batch per member equals a shared batch
        th.testing.assert_close(ensemble.forward_normalized(obs, actions)[0], mean[ensemble.elite_indices])
        th.testing.assert_close(ensemble.forward_normalized(obs, actions, th.tensor([3, 1]))[0], mean[[3, 1]])
        per_member = ensemble.forward_normalized(obs.expand(4, -1, -1), actions.expand(4, -1, -1), "all")[0]
        th.testing.assert_close(per_member, mean)


# ---------------------------------------------------------------------------------------------------- save / load
def test_save_load_round_trip(fitted, tmp_path) -> None:
    ensemble = fitted[0]
    path = str(tmp_path / "dynamics.pt")
    ensemble.save(path)
    loaded = DynamicsEnsemble.load(path, device="cpu")
    assert loaded.is_fitted and loaded.net_arch == ensemble.net_arch and loaded.activation_fn is nn.SiLU
    assert (loaded.n_init_models, loaded.n_models) == (ensemble.n_init_models, ensemble.n_models)
    for name, value in ensemble.state_dict().items():
        assert th.equal(loaded.state_dict()[name], value), name
    obs, actions, _ = linear_system_inputs(16, np.random.default_rng(5))
    for a, b in zip(ensemble.predict(obs, actions), loaded.predict(obs, actions), strict=True):
        np.testing.assert_array_equal(a, b)
    next_obs, rewards = obs + 0.1, np.ones(16)
    np.testing.assert_array_equal(
        ensemble.log_prob(obs, actions, next_obs, rewards), loaded.log_prob(obs, actions, next_obs, rewards)
    )


def test_save_load_keeps_non_default_settings(tmp_path) -> None:
    ensemble = DynamicsEnsemble(2, 1, n_init_models=3, n_models=2, net_arch=[5, 7, 4], activation_fn=nn.Tanh, device="cpu")
    path = str(tmp_path / "custom.pt")
    ensemble.save(path)
    loaded = DynamicsEnsemble.load(path)
    assert loaded.activation_fn is nn.Tanh and loaded.net_arch == [5, 7, 4] and loaded.n_models == 2
    obs, actions = np.random.default_rng(0).normal(size=(3, 2)), np.zeros((3, 1))
    np.testing.assert_array_equal(ensemble.predict(obs, actions)[0], loaded.predict(obs, actions)[0])


def test_load_corrupt_file_is_clear(fitted, tmp_path) -> None:
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a torch file")
    with pytest.raises(ValueError, match=r"not a dynamics ensemble saved by DynamicsEnsemble\.save") as info:
        DynamicsEnsemble.load(str(garbage))
    assert str(garbage) in str(info.value)

    other = tmp_path / "other.pt"
    th.save({"something": th.zeros(2)}, str(other))
    with pytest.raises(ValueError, match="not a dynamics ensemble"):
        DynamicsEnsemble.load(str(other))

    truncated = tmp_path / "truncated.pt"
    fitted[0].save(str(truncated))
    truncated.write_bytes(truncated.read_bytes()[:200])
    with pytest.raises(ValueError, match="not a dynamics ensemble"):
        DynamicsEnsemble.load(str(truncated))


# ---------------------------------------------------------------------------------------------------- rollouts
HIDDEN = 8


def make_policy(action_bound: float = 1.0) -> MlpGruPolicy:
    th.manual_seed(0)
    return MlpGruPolicy(
        spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32),
        spaces.Box(-action_bound, action_bound, (ACT_DIM,), np.float32),
        lambda _: 3e-4,
        net_arch=[16],
        gru_hidden_size=HIDDEN,
    )


def make_start(obs: th.Tensor, seed: int = 0) -> SegmentSamples:
    """Start states: only ``observations[:, 0]``, ``previous_actions`` and the hidden states are read."""
    generator = th.Generator().manual_seed(seed)
    n = len(obs)
    return SegmentSamples(
        observations=obs[:, None].float(),
        actions=th.zeros(n, 1, ACT_DIM),
        previous_actions=th.rand(n, ACT_DIM, generator=generator) * 2 - 1,
        rewards=th.zeros(n, 1),
        terminations=th.zeros(n, 1),
        masks=th.ones(n, 1),
        actor_hidden=th.randn(n, HIDDEN, generator=generator),
        critic_hidden=th.randn(n, HIDDEN, generator=generator),
    )


def set_ranges(ensemble: DynamicsEnsemble, obs_range: float = 1e6, reward_range: tuple[float, float] = (-1e6, 1e6)) -> None:
    ensemble.obs_low.fill_(-obs_range)
    ensemble.obs_high.fill_(obs_range)
    ensemble.reward_low.fill_(reward_range[0])
    ensemble.reward_high.fill_(reward_range[1])


def constant_ensemble(deltas: np.ndarray, rewards: np.ndarray, elites: list[int]) -> DynamicsEnsemble:
    """Members that predict a fixed ``next_obs - obs`` and reward each, with a negligible std (~1e-13)."""
    n_init = len(deltas)
    ensemble = DynamicsEnsemble(OBS_DIM, ACT_DIM, n_init_models=n_init, n_models=len(elites), net_arch=[8], device="cpu")
    with th.no_grad():
        ensemble.output_layer.weight.zero_()
        ensemble.output_layer.bias[:, 0, :OBS_DIM] = th.as_tensor(deltas, dtype=th.float32)
        ensemble.output_layer.bias[:, 0, OBS_DIM] = th.as_tensor(rewards, dtype=th.float32)
        ensemble.output_layer.bias[:, 0, OBS_DIM + 1 :] = -40.0
        ensemble.min_logstd.fill_(-30.0)
        ensemble.elite_indices.copy_(th.as_tensor(elites))
    set_ranges(ensemble)
    return ensemble


def random_ensemble() -> DynamicsEnsemble:
    th.manual_seed(1)
    ensemble = DynamicsEnsemble(OBS_DIM, ACT_DIM, n_init_models=4, n_models=3, net_arch=[16], device="cpu")
    set_ranges(ensemble, obs_range=10.0, reward_range=(-5.0, 5.0))
    return ensemble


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
    assert set(stats) == {"reward_mean", "termination_rate"} and stats["termination_rate"] == 0.0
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


@pytest.mark.parametrize("obs_margin", [0.0, 0.1, 0.25])
def test_rollout_clips_observations_and_rewards(obs_margin: float) -> None:
    # obs[0] rises by 0.5, obs[1] falls by 0.5 per step, in a data range of [-1, 1]: clipped at 1 + 2 * margin
    deltas = np.tile([0.5, -0.5, 0.0], (3, 1))
    ensemble = constant_ensemble(deltas, np.array([5.0, 6.0, 7.0]), elites=[0, 1, 2])
    set_ranges(ensemble, obs_range=1.0, reward_range=(-1.0, 2.0))
    segments, _ = model_rollout(make_policy(), ensemble, make_start(th.zeros(4, OBS_DIM)), 4, never_terminate, obs_margin)
    bound = 1.0 + 2.0 * obs_margin
    expected = np.minimum(0.5 * np.arange(5), bound)
    np.testing.assert_allclose(segments.observations[:, :, 0].numpy(), np.tile(expected, (4, 1)), atol=1e-6)
    np.testing.assert_allclose(segments.observations[:, :, 1].numpy(), -np.tile(expected, (4, 1)), atol=1e-6)
    assert segments.observations.abs().max() <= bound + 1e-6
    np.testing.assert_array_equal(segments.rewards.numpy(), 2.0)  # the mean reward 6 clipped to the data's maximum

    # rewards below the data range are clipped to its minimum
    with th.no_grad():
        ensemble.output_layer.bias[:, 0, OBS_DIM] = -9.0
    segments, _ = model_rollout(make_policy(), ensemble, make_start(th.zeros(4, OBS_DIM)), 2, never_terminate, obs_margin)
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


# ---------------------------------------------------------------------------------------------------- segment buffer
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

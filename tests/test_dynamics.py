"""The dynamics ensemble: fit, elites, the model step, inspection API, save/load."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch as th
from torch import nn
from torch.nn import functional as F

from helpers import ACT_DIM, OBS_DIM, constant_ensemble, offline_data, random_ensemble
from sb3_modap.common.data import OfflineData
from sb3_modap.common.dynamics import DynamicsEnsemble, EnsembleLinear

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


def linear_system_data(n: int, seed: int) -> OfflineData:
    rng = np.random.default_rng(seed)
    obs, actions, true_mean = linear_system_inputs(n, rng)
    sample = true_mean + TRUE_STD * rng.normal(size=true_mean.shape)
    return offline_data(obs, actions, sample[:, -1], sample[:, :-1])


def set_wide_ranges(ensemble: DynamicsEnsemble) -> None:
    """Clipping ranges that never bind."""
    ensemble.obs_low.fill_(-1e6), ensemble.obs_high.fill_(1e6)
    ensemble.reward_low.fill_(-1e6), ensemble.reward_high.fill_(1e6)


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
    original = ensemble.holdout_errors

    def recording_holdout_errors(*args):
        errors = original(*args)
        calls.append(errors.clone())
        return errors

    ensemble.holdout_errors = recording_holdout_errors  # type: ignore[method-assign]
    info = ensemble.fit(linear_data, seed=0)
    del ensemble.holdout_errors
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
    # (1 + epochs, n_init_models, obs_dim + 1): before training, then after every epoch, and no pass after the last
    per_epoch_by_dim = th.stack(calls)
    assert len(per_epoch_by_dim) == info["epochs"] + 1
    per_epoch = per_epoch_by_dim.mean(-1)
    best = per_epoch.min(0).values
    np.testing.assert_allclose(info["holdout_mse"], best.numpy(), rtol=1e-6)
    np.testing.assert_allclose(ensemble.holdout_mse.numpy(), best.numpy(), rtol=1e-6)
    # the weights left in the ensemble are those best epochs' weights
    holdout = ensemble._tensors(linear_data, ensemble.holdout_indices)
    np.testing.assert_allclose(ensemble.holdout_losses(*holdout).numpy(), best.numpy(), rtol=1e-4)
    # the stored per-dimension errors are each member's best epoch's, as measured again on the kept weights
    best_epoch = per_epoch.argmin(0)
    expected_by_dim = per_epoch_by_dim[best_epoch, th.arange(len(best_epoch))]
    np.testing.assert_allclose(ensemble.holdout_mse_by_dim.numpy(), expected_by_dim.numpy(), rtol=1e-6)
    np.testing.assert_allclose(ensemble.holdout_mse_by_dim.numpy(), ensemble.holdout_errors(*holdout).numpy(), rtol=1e-4)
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


def test_step_samples_each_rows_elite_and_matches_predict(fitted) -> None:
    ensemble = copy.deepcopy(fitted[0])
    set_wide_ranges(ensemble)
    obs, actions, _ = linear_system_inputs(1, np.random.default_rng(4))
    mean, std = ensemble.predict(obs, actions)  # (n_models, 1, obs_dim + 1)
    n = 30000
    obs_t = th.as_tensor(obs, dtype=th.float32).expand(n, -1)
    act_t = th.as_tensor(actions, dtype=th.float32).expand(n, -1)
    model_index = th.arange(n) % ensemble.n_models
    step = ensemble.step(obs_t, act_t, model_index, generator=th.Generator().manual_seed(0))
    assert step.next_obs.shape == (n, OBS_DIM) and step.reward.shape == (n,) and step.target.shape == (n, OBS_DIM + 1)
    assert step.mean.shape == step.logstd.shape == (ensemble.n_models, n, OBS_DIM + 1)
    for m in range(ensemble.n_models):
        rows = step.next_obs[model_index == m].detach()
        # each row is a sample of its own elite: predict's mean and std of that elite
        np.testing.assert_allclose(rows.mean(0).numpy(), mean[m, 0, :OBS_DIM], atol=0.05 * std[m, 0].max())
        np.testing.assert_allclose(rows.std(0).numpy(), std[m, 0, :OBS_DIM], rtol=0.05)
    # the reward is the mean of the elites' mean rewards, the same for every row of one input
    np.testing.assert_allclose(step.reward.detach().numpy(), mean[:, 0, -1].mean(), rtol=1e-5)


def test_step_is_reparameterised_into_the_generating_elites_only() -> None:
    th.manual_seed(0)
    ensemble = DynamicsEnsemble(OBS_DIM, ACT_DIM, n_init_models=4, n_models=3, net_arch=[8], device="cpu")
    set_wide_ranges(ensemble)
    ensemble.elite_indices.copy_(th.tensor([3, 0, 2]))
    obs, actions = th.randn(6, OBS_DIM), th.randn(6, ACT_DIM)
    ensemble.step(obs, actions, th.tensor([0, 0, 2, 2, 0, 2])).next_obs.sum().backward()
    grad = ensemble.output_layer.weight.grad.abs().sum(dim=(1, 2))  # per member
    # elites 0 and 2 (members 3 and 2) generated rows; elite 1 (member 0) and the non-elite member 1 did not
    assert grad[3] > 0 and grad[2] > 0 and grad[0] == 0 and grad[1] == 0


@pytest.mark.parametrize("obs_clip_margin", [0.0, 0.5])
def test_step_clips_to_the_widened_data_range(obs_clip_margin: float) -> None:
    deltas = np.array([[5.0, -5.0, 0.1], [0.0, 0.0, 0.0]])
    ensemble = constant_ensemble(deltas, np.array([10.0, -10.0]), elites=[0, 1])
    ensemble.obs_low.fill_(-1.0), ensemble.obs_high.fill_(1.0)
    ensemble.reward_low.fill_(-2.0), ensemble.reward_high.fill_(3.0)
    low, high = ensemble.clip_bounds(obs_clip_margin)
    assert th.allclose(high, th.full((OBS_DIM,), 1.0 + 2.0 * obs_clip_margin)) and th.allclose(low, -high)
    with th.no_grad():
        step = ensemble.step(th.zeros(2, OBS_DIM), th.zeros(2, ACT_DIM), th.tensor([0, 1]), obs_clip_margin)
    bound = 1.0 + 2.0 * obs_clip_margin
    np.testing.assert_allclose(step.next_obs[0].numpy(), [bound, -bound, 0.1], atol=1e-5)
    np.testing.assert_allclose(step.next_obs[1].numpy(), [0.0, 0.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(step.reward.numpy(), [0.0, 0.0], atol=1e-4)  # mean of 10 and -10, inside [-2, 3]


def test_sample_is_deprecated_but_works(fitted) -> None:
    ensemble = fitted[0]
    obs_t, act_t = th.zeros(2, OBS_DIM), th.zeros(2, ACT_DIM)
    with pytest.warns(DeprecationWarning, match="step"):
        next_obs, reward, _ = ensemble.sample(obs_t, act_t, deterministic=True)
    mean, _ = ensemble.predict(obs_t.numpy(), act_t.numpy())
    np.testing.assert_allclose(th.cat([next_obs, reward[..., None]], -1).detach().numpy(), mean, rtol=1e-5, atol=1e-5)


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


@pytest.mark.parametrize("with_reference", [False, True])
def test_loads_a_state_dict_with_the_reference_as_extra_state(with_reference: bool) -> None:
    """Builds between 0.2.0 and 0.3.0 saved the fidelity reference as ``_extra_state``: it lands in the buffers."""
    source = random_ensemble()
    source.holdout_mse_by_dim.fill_(0.5)
    state = {k: v for k, v in source.state_dict().items() if not k.startswith("reference")}
    params = {name: param.detach().clone() + 1.0 for name, param in source.named_parameters()}
    state["_extra_state"] = {"params": params, "mse_by_dim": th.full((3, OBS_DIM + 1), 0.25)} if with_reference else None
    loaded = DynamicsEnsemble(OBS_DIM, ACT_DIM, n_init_models=4, n_models=3, net_arch=[16], device="cpu")
    loaded.load_state_dict(state)
    assert loaded.has_reference is with_reference
    for name, param in loaded.named_parameters():
        assert th.equal(param, dict(source.named_parameters())[name])
        if with_reference:
            assert th.equal(loaded.reference.get_buffer("p__" + name.replace(".", "__")), params[name])

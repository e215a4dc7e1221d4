"""The diversity regularisers: the MI loss against values worked by hand, its gradients, names and settings."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch as th

from helpers import ACT_DIM, OBS_DIM, constant_ensemble, make_policy, make_start
from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.termination import never_terminate
from sb3_modap.modap.diagnostics import mean_statistics
from sb3_modap.modap.diversity import (
    DiversityRegularizer,
    MutualInformationRegularizer,
    OffSupportDisagreementRegularizer,
    make_diversity_regularizer,
)

K = 3


def gaussian_ensemble(deltas: np.ndarray, logstd: float, holdout_rmse: float = 1.0) -> tuple[DynamicsEnsemble, float]:
    """Elites predicting a constant normalised mean each and one shared std; returns it with that std."""
    ensemble = constant_ensemble(deltas, np.zeros(len(deltas)), elites=list(range(len(deltas))))
    ensemble.holdout_mse_by_dim.fill_(holdout_rmse**2)
    with th.no_grad():
        ensemble.output_layer.bias[:, 0, OBS_DIM + 1 :] = logstd
        ensemble.min_logstd.fill_(-10.0)
        ensemble.max_logstd.fill_(2.0)
        _, out_logstd = ensemble.forward_normalized(th.zeros(1, OBS_DIM), th.zeros(1, ACT_DIM))
    sigma = float(out_logstd.exp()[0, 0, 0])
    assert th.allclose(out_logstd.exp(), th.tensor(sigma)), "one std for every member and dimension"
    return ensemble, sigma


def mi_loss(
    ensemble: DynamicsEnsemble, n_starts: int, seed: int = 0, scoring: str = "literal", **kwargs
) -> tuple[th.Tensor, dict[str, float]]:
    """The loss over all K steps (the formulas below), unless ``kwargs`` say otherwise."""
    start, policy = make_start(th.zeros(n_starts, OBS_DIM), seed=seed), make_policy()
    th.manual_seed(seed)
    kwargs = {"first_scored_step": 0, **kwargs}
    regularizer = MutualInformationRegularizer(rollout_length=K, scoring=scoring, **kwargs)
    loss, stats = regularizer.loss(ensemble, policy, start, never_terminate)
    return loss, {key: float(value) for key, value in stats.items()}


@pytest.mark.parametrize("scoring", MutualInformationRegularizer.SCORINGS)
def test_identical_models_give_zero_loss(scoring: str) -> None:
    ensemble, _ = gaussian_ensemble(np.tile([0.3, -0.2, 0.1], (3, 1)), logstd=-1.0)
    loss, stats = mi_loss(ensemble, 64, scoring=scoring)
    # the posterior is uniform: -log(1/n) - log n = 0
    assert abs(loss.item()) < 1e-5
    assert stats["diversity_loss"] == pytest.approx(loss.item())


def test_two_models_match_the_closed_form() -> None:
    # means differing by delta in one dimension, shared std sigma: for k steps the log-likelihood ratio of the other
    # model is -k delta^2 / (2 sigma^2) + (delta / sigma) sqrt(k) Z, Z ~ N(0, 1), so
    # L_MI = E[softplus(-k delta^2 / (2 sigma^2) + (delta / sigma) sqrt(k) Z)] - log 2
    delta = 0.5
    ensemble, sigma = gaussian_ensemble(np.array([[0.0, 0.0, 0.0], [delta, 0.0, 0.0]]), logstd=-0.7)
    loss, stats = mi_loss(ensemble, 20000)
    z = np.random.default_rng(0).normal(size=2_000_000)
    ratio = -K * delta**2 / (2 * sigma**2) + (delta / sigma) * math.sqrt(K) * z
    expected = np.logaddexp(0.0, ratio).mean() - math.log(2)
    assert loss.item() == pytest.approx(expected, abs=0.01)
    # accuracy: the generating model is the most probable when the ratio is negative
    assert stats["posterior_accuracy"] == pytest.approx((ratio < 0).mean(), abs=0.01)


@pytest.mark.parametrize("first_scored_step", [1, 2, 5])
def test_first_scored_step_drops_the_first_steps(first_scored_step: int) -> None:
    # the steps before first_scored_step are generated, not scored: the closed form with fewer steps (at least one)
    delta = 0.5
    ensemble, sigma = gaussian_ensemble(np.array([[0.0, 0.0, 0.0], [delta, 0.0, 0.0]]), logstd=-0.7)
    loss, _ = mi_loss(ensemble, 20000, first_scored_step=first_scored_step)
    scored = max(K - first_scored_step, 1)
    z = np.random.default_rng(0).normal(size=2_000_000)
    ratio = -scored * delta**2 / (2 * sigma**2) + (delta / sigma) * math.sqrt(scored) * z
    assert loss.item() == pytest.approx(np.logaddexp(0.0, ratio).mean() - math.log(2), abs=0.01)


def test_epistemic_scoring_matches_the_closed_form() -> None:
    # a shared scale s scores samples y = mu_m + sigma eps: the other model's log-likelihood ratio over k steps is
    # -k delta^2 / (2 s^2) + (delta sigma / s^2) sqrt(k) Z
    delta, scale = 0.5, 0.8
    ensemble, sigma = gaussian_ensemble(np.array([[0.0, 0.0, 0.0], [delta, 0.0, 0.0]]), logstd=-1.5, holdout_rmse=scale)
    loss, _ = mi_loss(ensemble, 20000, scoring="epistemic")
    z = np.random.default_rng(0).normal(size=2_000_000)
    ratio = -K * delta**2 / (2 * scale**2) + (delta * sigma / scale**2) * math.sqrt(K) * z
    assert loss.item() == pytest.approx(np.logaddexp(0.0, ratio).mean() - math.log(2), abs=0.01)


@pytest.mark.parametrize("temperature", [None, 0.5])
def test_whitened_scoring_matches_the_closed_form(temperature: float | None) -> None:
    # one scale on every dimension, sqrt(temperature) in the standardised target units (0.1 unless given), whatever
    # the holdout errors: the epistemic closed form with s = sqrt(temperature)
    delta = 0.5
    ensemble, sigma = gaussian_ensemble(np.array([[0.0, 0.0, 0.0], [delta, 0.0, 0.0]]), logstd=-1.5, holdout_rmse=5.0)
    loss, _ = mi_loss(ensemble, 20000, scoring="whitened", temperature=temperature)
    scale = math.sqrt(0.1 if temperature is None else temperature)
    z = np.random.default_rng(0).normal(size=2_000_000)
    ratio = -K * delta**2 / (2 * scale**2) + (delta * sigma / scale**2) * math.sqrt(K) * z
    assert loss.item() == pytest.approx(np.logaddexp(0.0, ratio).mean() - math.log(2), abs=0.01)
    named = make_diversity_regularizer("mi_whitened")
    assert isinstance(named, MutualInformationRegularizer) and (named.scoring, named.temperature) == ("whitened", 0.1)
    assert MutualInformationRegularizer().temperature == 1.0  # the epistemic default keeps its own


def test_literal_scoring_saturates_where_epistemic_keeps_a_gradient() -> None:
    # the regime measured on MuJoCo data: tiny stds next to the elites' differences identify every rollout
    deltas = 0.2 * np.eye(3)
    gradients = {}
    for scoring in MutualInformationRegularizer.SCORINGS:
        ensemble, _ = gaussian_ensemble(deltas, logstd=-6.0, holdout_rmse=0.3)
        loss, stats = mi_loss(ensemble, 128, scoring=scoring)
        loss.backward()
        gradients[scoring] = ensemble.output_layer.bias.grad.norm().item()
        if scoring == "literal":
            assert loss.item() == pytest.approx(-math.log(3), abs=1e-4)
            assert stats["posterior_accuracy"] == 1.0
        else:
            assert loss.item() > -math.log(3) + 0.1  # models 0.2 apart, error scale 0.3: not yet identified
    assert gradients["literal"] < 1e-6 < 0.01 < gradients["epistemic"]


def test_epistemic_scoring_needs_holdout_errors() -> None:
    ensemble, _ = gaussian_ensemble(np.eye(3), logstd=-1.0)
    ensemble.holdout_mse_by_dim.fill_(float("nan"))  # an ensemble saved before 0.2.0
    with pytest.raises(ValueError, match="set_holdout_errors"):
        mi_loss(ensemble, 8, scoring="epistemic")
    assert mi_loss(ensemble, 8, scoring="literal")[0].isfinite()


def elites_0_1_3_of_four() -> DynamicsEnsemble:
    """A small random ensemble (seed 0) whose elites are members 0, 1 and 3, with wide ranges and holdout errors."""
    th.manual_seed(0)
    ensemble = DynamicsEnsemble(OBS_DIM, ACT_DIM, n_init_models=4, n_models=3, net_arch=[16], device="cpu")
    ensemble.obs_low.fill_(-10.0), ensemble.obs_high.fill_(10.0)
    ensemble.reward_low.fill_(-10.0), ensemble.reward_high.fill_(10.0)
    ensemble.elite_indices.copy_(th.tensor([0, 1, 3]))
    ensemble.holdout_mse_by_dim.fill_(0.1)
    return ensemble


def test_gradients_reach_the_elites_not_the_policy() -> None:
    ensemble = elites_0_1_3_of_four()
    policy = make_policy()
    loss, _ = MutualInformationRegularizer(rollout_length=K).loss(
        ensemble, policy, make_start(th.randn(32, OBS_DIM)), never_terminate
    )
    loss.backward()
    member_grad = ensemble.output_layer.weight.grad.abs().sum(dim=(1, 2))
    assert (member_grad[[0, 1, 3]] > 0).all() and member_grad[2] == 0  # the non-elite member is untouched
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in policy.parameters())


def test_uniform_actions_leave_the_actor_out_and_fill_the_action_space(monkeypatch) -> None:
    """``action_source="uniform"`` rolls out with actions drawn uniformly in the action space (the actor is not
    called), and its loss still reaches the elites; ``"policy"`` calls the actor; another value is refused."""
    th.manual_seed(0)
    ensemble = DynamicsEnsemble(OBS_DIM, ACT_DIM, n_init_models=4, n_models=3, net_arch=[16], device="cpu")
    ensemble.obs_low.fill_(-10.0), ensemble.obs_high.fill_(10.0)
    ensemble.reward_low.fill_(-10.0), ensemble.reward_high.fill_(10.0)
    ensemble.holdout_mse_by_dim.fill_(0.1)
    policy, start = make_policy(), make_start(th.randn(256, OBS_DIM))
    seen: list[th.Tensor] = []
    step = ensemble.step
    monkeypatch.setattr(ensemble, "step", lambda obs, action, *args: seen.append(action) or step(obs, action, *args))
    actor_calls: list[int] = []
    actor_step = policy.actor.step
    monkeypatch.setattr(policy.actor, "step", lambda *args: actor_calls.append(1) or actor_step(*args))
    loss, _ = MutualInformationRegularizer(rollout_length=K, action_source="uniform").loss(ensemble, policy, start)
    loss.backward()
    assert not actor_calls and ensemble.output_layer.weight.grad.abs().sum() > 0
    actions = th.cat(seen)
    low, high = th.as_tensor(policy.action_space.low), th.as_tensor(policy.action_space.high)
    assert (actions >= low).all() and (actions <= high).all()
    assert (actions.amin(0) < low + 0.1 * (high - low)).all() and (actions.amax(0) > high - 0.1 * (high - low)).all()
    MutualInformationRegularizer(rollout_length=K).loss(ensemble, policy, start)
    assert len(actor_calls) == K
    with pytest.raises(ValueError, match="action_source must be one of"):
        MutualInformationRegularizer(action_source="random")
    assert MutualInformationRegularizer(action_source="uniform").get_settings()["action_source"] == "uniform"


def test_steps_after_termination_do_not_count() -> None:
    ensemble, _ = gaussian_ensemble(np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]]), logstd=-0.7)
    start, policy = make_start(th.zeros(4000, OBS_DIM)), make_policy()
    th.manual_seed(0)
    always = MutualInformationRegularizer(rollout_length=1, first_scored_step=0).loss(
        ensemble, policy, start, never_terminate
    )[0]

    def terminate_at_once(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return th.ones(next_obs.shape[:-1], dtype=th.bool)

    th.manual_seed(0)
    regularizer = MutualInformationRegularizer(rollout_length=4, first_scored_step=0)
    first_step_only = regularizer.loss(ensemble, policy, start, terminate_at_once)[0]
    # terminated after its first step, a 4-step rollout scores as a 1-step one
    assert first_step_only.item() == pytest.approx(always.item(), abs=1e-5)


def test_make_diversity_regularizer_names() -> None:
    assert isinstance(make_diversity_regularizer("mi"), MutualInformationRegularizer)
    assert isinstance(make_diversity_regularizer("Mutual_Information"), MutualInformationRegularizer)
    assert make_diversity_regularizer(None) is None and make_diversity_regularizer("maple") is None
    custom = MutualInformationRegularizer(log_prob_clip=5.0)
    assert make_diversity_regularizer(custom) is custom
    assert make_diversity_regularizer("mi", obs_clip_margin=0.3).obs_clip_margin == 0.3  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="Unknown diversity_regularizer 'entropy'"):
        make_diversity_regularizer("entropy")


def test_old_margin_name_still_works() -> None:
    with pytest.warns(DeprecationWarning, match="obs_clip_margin"):
        regularizer = MutualInformationRegularizer(obs_margin=0.2)
    assert regularizer.obs_clip_margin == 0.2
    # a regulariser pickled by 0.1.0 (in a saved zip) has the old attribute name
    old = MutualInformationRegularizer()
    old.__dict__ = {"rollout_length": None, "log_prob_clip": 100.0, "obs_margin": 0.25}
    restored = pickle.loads(pickle.dumps(old))
    assert restored.obs_clip_margin == 0.25 and "obs_margin" not in restored.get_settings()
    assert restored.scoring == "literal"  # what 0.1.0 trained with: never changed silently
    assert restored.action_source == "policy"  # the actor's actions, as every version before the option
    with pytest.raises(ValueError, match="scoring"):
        MutualInformationRegularizer(scoring="entropy")


def test_custom_regularizer_is_abstract() -> None:
    with pytest.raises(TypeError):
        DiversityRegularizer()  # type: ignore[abstract]


def test_mean_statistics_mixes_device_tensors_and_numbers() -> None:
    steps = [
        {"loss": th.tensor(1.0), "accuracy": th.tensor([0.5]), "count": 2},
        {"loss": th.tensor(3.0), "accuracy": th.tensor([1.0]), "count": 16777217},
    ]
    means = mean_statistics(steps, th.device("cpu"))
    assert list(means) == ["loss", "accuracy", "count"]
    assert means["loss"] == 2.0 and means["accuracy"] == 0.75
    assert means["count"] == (2 + 16777217) / 2  # plain numbers keep the host's float64
    assert all(type(value) is float for value in means.values()) and mean_statistics([], th.device("cpu")) == {}


def test_the_holdout_check_runs_once_per_measurement(monkeypatch) -> None:
    ensemble, _ = gaussian_ensemble(np.eye(3), logstd=-1.0)
    regularizer = MutualInformationRegularizer(rollout_length=K, scoring="epistemic")
    syncs: list[int] = []
    original = th.Tensor.all
    monkeypatch.setattr(th.Tensor, "all", lambda self, *args, **kwargs: syncs.append(1) or original(self, *args, **kwargs))
    regularizer.check(ensemble)
    regularizer.check(ensemble)
    assert len(syncs) == 1
    ensemble.holdout_mse_by_dim.fill_(float("nan"))  # measured again (here: lost): checked again, and refused
    with pytest.raises(ValueError, match="set_holdout_errors"):
        regularizer.check(ensemble)
    assert "_checked" not in regularizer.get_settings() and "_checked" not in regularizer.__getstate__()


def scaled_copy(deltas: np.ndarray, rewards: np.ndarray, scale: float) -> DynamicsEnsemble:
    """Constant elites whose pre-trained reference is themselves, then moved apart ``scale`` times."""
    ensemble = constant_ensemble(deltas, rewards, elites=list(range(len(deltas))))
    ensemble.holdout_mse_by_dim.fill_(0.01)
    ensemble.set_reference()
    with th.no_grad():
        ensemble.output_layer.bias[:, 0, : OBS_DIM + 1] *= scale
    return ensemble


@pytest.mark.parametrize("scale", [1.0, 1.5, 3.0])
def test_off_support_disagreement_matches_the_closed_form(scale: float) -> None:
    # constant means: each dimension's variance across elites is scale^2 times the reference's at every input, so the
    # loss is relu(log(ratio) - 2 log(scale)) on every dimension (the reward too), at every step
    deltas, rewards = np.array([[0.3, -0.2, 0.1], [-0.1, 0.4, 0.0], [0.2, 0.1, -0.3]]), np.array([0.5, -0.5, 0.1])
    ensemble = scaled_copy(deltas, rewards, scale)
    regularizer = OffSupportDisagreementRegularizer(variance_ratio=4.0, rollout_length=K)
    loss, stats = regularizer.loss(ensemble, make_policy(), make_start(th.zeros(32, OBS_DIM)), never_terminate)
    assert loss.item() == pytest.approx(max(0.0, math.log(4.0) - 2 * math.log(scale)), abs=1e-5)
    assert float(stats["off_support_variance_ratio"]) == pytest.approx(scale**2, rel=1e-4)


def test_off_support_disagreement_moves_the_elites_apart_off_the_data_actions_up_to_its_target(monkeypatch) -> None:
    ensemble = elites_0_1_3_of_four()
    regularizer = OffSupportDisagreementRegularizer(variance_ratio=3.0, rollout_length=2)
    policy, start = make_policy(), make_start(th.randn(128, OBS_DIM))
    with pytest.raises(ValueError, match="set_reference"):
        regularizer.loss(ensemble, policy, start)
    ensemble.set_reference()
    actor_calls: list[int] = []
    actor_step = policy.actor.step
    monkeypatch.setattr(policy.actor, "step", lambda *args: actor_calls.append(1) or actor_step(*args))
    loss, stats = regularizer.loss(ensemble, policy, start)
    assert loss.item() == pytest.approx(math.log(3.0), abs=1e-5) and float(stats["off_support_variance_ratio"]) == 1.0
    loss.backward()
    member_grad = ensemble.output_layer.weight.grad.abs().sum(dim=(1, 2))
    assert (member_grad[[0, 1, 3]] > 0).all() and member_grad[2] == 0  # the non-elite member is untouched
    assert not actor_calls and all(p.grad is None for p in policy.parameters())  # uniform actions, not the actor's
    optimizer = th.optim.Adam(ensemble.parameters(), lr=3e-3)

    def train(steps: int) -> tuple[float, float]:
        for _ in range(steps):
            optimizer.zero_grad()
            loss, stats = regularizer.loss(ensemble, policy, start)
            loss.backward()
            optimizer.step()
        return loss.item(), float(stats["off_support_variance_ratio"])

    loss_reached, ratio_reached = train(300)
    assert loss_reached < 0.05 and ratio_reached > 3.0 * 0.9  # apart by the target (every dimension: the loss is 0)
    # past it there is no push: the disagreement stops growing (what is left is Adam's momentum running out)
    loss_after, ratio_after = train(300)
    assert loss_after < 0.05 and ratio_after < 1.5 * ratio_reached, (ratio_reached, ratio_after)


def test_off_support_disagreement_settings_and_name() -> None:
    named = make_diversity_regularizer("disagreement", obs_clip_margin=0.3)
    assert isinstance(named, OffSupportDisagreementRegularizer) and named.obs_clip_margin == 0.3
    assert named.get_settings() == {"variance_ratio": 4.0, "rollout_length": None, "obs_clip_margin": 0.3, "state_noise": 0.0}
    assert pickle.loads(pickle.dumps(named)).get_settings() == named.get_settings()
    with pytest.raises(ValueError, match="variance_ratio must be > 1"):
        OffSupportDisagreementRegularizer(variance_ratio=0.5)
    with pytest.raises(ValueError, match="state_noise must be >= 0"):
        OffSupportDisagreementRegularizer(state_noise=-1.0)


def test_off_support_disagreement_starts_near_the_data_states_with_state_noise(monkeypatch) -> None:
    ensemble = scaled_copy(np.array([[0.3, -0.2, 0.1], [-0.1, 0.4, 0.0]]), np.array([0.5, -0.5]), 1.0)
    ensemble.obs_low.fill_(-100.0), ensemble.obs_high.fill_(100.0)
    with th.no_grad():
        ensemble.input_std[:OBS_DIM] = th.tensor([1.0, 2.0, 4.0])
    seen: list[th.Tensor] = []
    step = ensemble.step
    monkeypatch.setattr(ensemble, "step", lambda obs, action, *args: seen.append(obs) or step(obs, action, *args))
    data_states = th.full((4000, OBS_DIM), 3.0)
    for noise in (0.0, 0.5):
        seen.clear()
        regularizer = OffSupportDisagreementRegularizer(rollout_length=1, state_noise=noise)
        regularizer.loss(ensemble, make_policy(), make_start(data_states), never_terminate)
        offset = seen[0] - data_states
        # the first step's states: the dataset's, moved by noise times the data's std of each dimension
        assert th.allclose(offset.std(0), noise * th.tensor([1.0, 2.0, 4.0]), rtol=0.05, atol=1e-6), offset.std(0)
        assert offset.mean(0).abs().max() < 0.1


def test_off_support_disagreement_steps_after_every_row_terminated_count_zero() -> None:
    deltas, rewards = np.array([[0.3, -0.2, 0.1], [-0.1, 0.4, 0.0]]), np.array([0.5, -0.5])
    ensemble = scaled_copy(deltas, rewards, 1.0)

    def terminate_at_once(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return th.ones(next_obs.shape[:-1], dtype=th.bool)

    regularizer = OffSupportDisagreementRegularizer(variance_ratio=4.0, rollout_length=3)
    loss, _ = regularizer.loss(ensemble, make_policy(), make_start(th.zeros(16, OBS_DIM)), terminate_at_once)
    # only the first step has live rows: log(4) there, nothing after, averaged over the 3 steps
    assert loss.item() == pytest.approx(math.log(4.0) / 3, abs=1e-5)

"""The SAC update's implementation choices keep its numbers, and zips saved by earlier versions act as they did."""

import io
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th

from helpers import load_script
from sb3_modap import MoDAP

DATA = Path(__file__).resolve().parent / "data"
TINY = dict(
    n_models=2, n_init_models=3, rollout_length=3, rollout_batch_size=64, rollout_freq=25, batch_size=16,
    diversity_batch_size=16, model_update_steps=2, dynamics_kwargs=dict(net_arch=[16], max_epochs=1),
)  # fmt: skip


@pytest.mark.parametrize("version", ["0.1.0", "0.2.0"])
def test_saved_zip_acts_as_when_saved(version):
    """Zips of 0.1.0 and of 0.2.0 (made by tests/data/README.md's command) give the actions recorded at saving."""
    recorded = np.load(DATA / f"modap-{version}-pendulum.npz")
    model = MoDAP.load(DATA / f"modap-{version}-pendulum.zip", device="cpu")
    state = None
    for t, expected in enumerate(recorded["actions"]):
        episode_start = np.array([t == 0, False, t == 3])
        obs = recorded["observations"][t]
        actions, state = model.predict(obs, state=state, episode_start=episode_start, deterministic=True)
        np.testing.assert_allclose(actions, expected, rtol=0, atol=1e-6)


@pytest.mark.parametrize("version", ["0.1.0", "0.2.0"])
def test_saved_zip_keeps_its_algorithm_for_settings_added_later(version, tmp_path):
    """A setting the zip predates takes the value of the algorithm it was trained with, not today's default (the
    fidelity trust region did not exist: off); a value given to load wins; a new zip keeps what it saved."""
    path = DATA / f"modap-{version}-pendulum.zip"
    model = MoDAP.load(path, device="cpu")
    assert (model.fidelity_coef, model.actor_bc_coef, model.bc_warmup_steps) == (0.0, 0.0, 0)
    with open(path, "rb") as file:  # from a file object too, as SB3 allows
        from_file = MoDAP.load(io.BytesIO(file.read()), device="cpu")
    assert (from_file.fidelity_coef, from_file.actor_bc_coef, from_file.real_ratio) == (0.0, 0.0, model.real_ratio)
    assert (model.uncertainty_normalization, model.rollout_uncertainty_quantile) == (None, None)
    assert MoDAP.load(path, device="cpu", fidelity_coef=2.0).fidelity_coef == 2.0
    model.fidelity_coef = 1.0
    model.save(tmp_path / "resaved.zip")
    assert MoDAP.load(tmp_path / "resaved.zip", device="cpu").fidelity_coef == 1.0


@pytest.mark.parametrize("version", ["0.1.0", "0.2.0"])
def test_saved_zip_trains_on_with_its_adam_state_and_step(version):
    """Zips saved with Adam's per-tensor loop load with their moments and step counts and train on with the loop
    (their parameter groups carry it, whatever today's default), taking a step from the loaded state."""
    path = DATA / f"modap-{version}-pendulum.zip"
    model = MoDAP.load(path, device="cpu")
    for name in ("actor", "critic"):
        optimizer = getattr(model, name).optimizer
        assert all(not group["fused"] for group in optimizer.param_groups)  # what Adam.step reads
        with zipfile.ZipFile(path) as archive:
            saved = th.load(io.BytesIO(archive.read(f"{name}.optimizer.pth")), weights_only=False)["state"]
        loaded = optimizer.state_dict()["state"]
        assert saved.keys() == loaded.keys() and len(saved) > 0
        for key, state in saved.items():
            for field in ("step", "exp_avg", "exp_avg_sq"):
                th.testing.assert_close(loaded[key][field], state[field], rtol=0, atol=0)
        params = [p for group in optimizer.param_groups for p in group["params"]]
        before = [p.detach().clone() for p in params]
        for param in params:
            param.grad = th.ones_like(param)
        optimizer.step()
        assert all(not th.equal(a, b) for a, b in zip(before, params, strict=True))
        stepped = optimizer.state_dict()["state"]
        assert all(stepped[key]["step"].item() == state["step"].item() + 1 for key, state in saved.items())


def test_update_of_a_saved_zip_gives_the_losses_and_networks_of_0_2_0():
    """Three updates of the 0.2.0 zip on a fixed minibatch give the losses and parameters that 0.2.0's code gave
    (``make_update_reference.py``, run from 0.2.0's checkout): today's update, split into its graphs, computes the
    same numbers. (0.1.0's update drew the actor's samples in another order, so its own numbers differ.)"""
    reference = np.load(DATA / "modap-0.2.0-pendulum-update.npz")
    assert str(reference["made_at"]).startswith("de2d72c")  # 0.2.0's code made it, not today's
    replay = load_script(DATA / "make_update_reference.py")
    arrays = {key.split("/", 1)[1]: reference[key] for key in reference.files if key.startswith("batch/")}
    model = MoDAP.load(DATA / "modap-0.2.0-pendulum.zip", device="cpu")
    before = {name: value.detach().clone() for name, value in model.policy.state_dict().items()}
    losses, params = replay.train_on(model, arrays)
    for name in replay.LOSSES:
        assert losses[name] == pytest.approx(float(reference[f"loss/{name}"]), rel=1e-6, abs=1e-7), name
    assert params.keys() == {key.split("/", 1)[1] for key in reference.files if key.startswith("param/")}
    for name, value in params.items():
        np.testing.assert_allclose(value, reference[f"param/{name}"], rtol=1e-6, atol=1e-7, err_msg=name)
    # the comparison can fail: the updates moved the networks, and another minibatch gives other losses
    assert any(not np.array_equal(before[name].numpy(), value) for name, value in params.items())
    other, _ = replay.train_on(MoDAP.load(DATA / "modap-0.2.0-pendulum.zip", device="cpu"), replay.fixed_minibatch(model, 1))
    assert all(other[name] != pytest.approx(losses[name], rel=1e-3) for name in ("actor_loss", "critic_loss"))


def _trained(optimizer_kwargs: dict | None, learning_rate: float = 3e-4, **kwargs: Any) -> MoDAP:
    model = MoDAP(
        "MlpGruPolicy", "Pendulum-v1", seed=3, device="cpu", diversity_regularizer=None, learning_rate=learning_rate, **TINY,
        policy_kwargs=dict(net_arch=[16], gru_hidden_size=8, optimizer_kwargs=optimizer_kwargs), **kwargs,
    )  # fmt: skip
    model.learn(40)
    return model


def _fused(model: MoDAP) -> list[bool]:
    return [bool(group["fused"]) for name in ("actor", "critic") for group in getattr(model, name).optimizer.param_groups]


def test_fused_adam_update_matches_the_per_tensor_one(tmp_path):
    """Adam's fused step (the default, also beside other optimiser arguments) trains the same networks as its
    per-tensor loop (``optimizer_kwargs=dict(fused=False)``), within float tolerance; a zip keeps its step."""
    fused, loop = _trained(dict(eps=1e-8)), _trained(dict(fused=False))
    assert all(_fused(fused)) and not any(_fused(loop))
    for model, name in ((fused, "fused"), (loop, "loop")):
        model.save(tmp_path / name)
        assert _fused(MoDAP.load(tmp_path / name, device="cpu")) == _fused(model)
    for a, b in zip(fused.policy.parameters(), loop.policy.parameters(), strict=True):
        th.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    # and the comparison can fail: training moved the networks
    untrained = _trained(dict(fused=True), learning_rate=0.0)
    assert any(not th.equal(a, b) for a, b in zip(fused.policy.parameters(), untrained.policy.parameters()))


def test_compiled_update_trains_the_networks_of_the_eager_one(tmp_path):
    """``compile_update`` runs the update's graphs through ``torch.compile`` and trains the same networks as the eager
    update, the BC warm start and the BC term included, within float tolerance; the compiled graphs are not saved, and
    a loaded zip compiles again. (``aot_eager``: dynamo's graphs and autograd's compiled backward without inductor's
    code generation, which takes a minute at these sizes on a cold cache; ``benchmarks/compile_probe.py`` runs it.)"""
    options = dict(backend="aot_eager")
    settings = dict(bc_warmup_steps=10, actor_bc_coef=1.0)
    th._dynamo.utils.counters.clear()
    compiled, eager = _trained(None, compile_update=options, **settings), _trained(None, **settings)
    assert th._dynamo.utils.counters["stats"]["unique_graphs"] >= 3  # dynamo captured the three graphs
    assert not th._dynamo.utils.counters["graph_break"]  # the GRUs traced, each graph whole
    assert not th._dynamo.config.allow_rnn  # set only while the update's graphs run
    for a, b in zip(compiled.policy.parameters(), eager.policy.parameters(), strict=True):
        th.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    compiled.save(tmp_path / "compiled.zip")
    loaded = MoDAP.load(tmp_path / "compiled.zip", device="cpu")
    assert loaded.compile_update == options and loaded._compiled_update_graphs is None
    loaded.learn(5, reset_num_timesteps=False)
    assert loaded._compiled_update_graphs is not None
    # a copy (deepcopy, pickle) compiles its own graphs: the original's call the original's networks
    assert loaded.__getstate__()["_compiled_update_graphs"] is None


def test_critic_and_encoder_shortcuts_equal_the_sb3_modules():
    """One concatenation in the critic and one GRU input for three encoders compute what SB3's modules compute."""
    policy_kwargs = dict(net_arch=[16], gru_hidden_size=8)
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", seed=0, device="cpu", **TINY, policy_kwargs=policy_kwargs)
    generator = th.Generator().manual_seed(0)
    obs, latent = th.randn(4, 5, 3, generator=generator), th.randn(4, 5, 8, generator=generator)
    actions, hidden = th.rand(4, 5, 1, generator=generator) * 2 - 1, th.randn(4, 8, generator=generator)
    critic = model.critic
    features = th.cat([obs, latent], dim=-1).reshape(-1, 11)
    sb3_q = th.stack([q.reshape(4, 5) for q in critic.critic(features, actions.reshape(-1, 1))])
    th.testing.assert_close(critic(obs, latent, actions), sb3_q, rtol=0, atol=0)
    encoder = model.actor.encoder
    unrolled = encoder.unroll(encoder.inputs(obs, actions), hidden)
    th.testing.assert_close(unrolled, encoder(obs, actions, hidden), rtol=0, atol=0)


def _bc_error(model: MoDAP) -> float:
    """Squared distance of the actor's mean action to the data's on real segments (their GRU states included)."""
    batch = model.real_buffer.sample(256, generator=th.Generator().manual_seed(0))
    previous = th.cat([batch.previous_actions.unsqueeze(1), batch.actions], dim=1)
    with th.no_grad():
        latent = model.actor.encoder(batch.observations, previous, batch.actor_hidden)[:, :-1]
        obs = batch.observations[:, :-1]
        mean = model.actor.act(obs.reshape(-1, obs.shape[-1]), latent.reshape(-1, latent.shape[-1]), True)
    return float(
        ((mean.reshape(batch.actions.shape) - batch.actions).square().sum(-1) * batch.masks).sum() / batch.masks.sum()
    )


def test_actor_bc_term_pulls_the_actor_to_the_data():
    """With ``actor_bc_coef`` the actor's mean action moves to the data's; 0 is plain SAC."""
    models = {}
    for coef in (0.0, 5.0):
        models[coef] = MoDAP(
            "MlpGruPolicy", "Pendulum-v1", seed=0, device="cpu", diversity_regularizer=None, actor_bc_coef=coef,
            real_ratio=0.5, **TINY, policy_kwargs=dict(net_arch=[32], gru_hidden_size=8),
        )  # fmt: skip
        models[coef].learn(300)
    assert _bc_error(models[5.0]) < 0.6 * _bc_error(models[0.0])
    with pytest.raises(ValueError, match="actor_bc_coef"):
        MoDAP("MlpGruPolicy", "Pendulum-v1", actor_bc_coef=-1.0)


def test_log_likelihood_of_the_actors_own_samples_is_their_log_prob():
    model = MoDAP(
        "MlpGruPolicy", "Pendulum-v1", seed=0, device="cpu", **TINY, policy_kwargs=dict(net_arch=[32], gru_hidden_size=8)
    )
    obs, latent = th.randn(4, 6, 3), th.randn(4, 6, 8)
    with th.no_grad():
        actions, log_prob = model.actor.action_log_prob(obs, latent)
        th.testing.assert_close(model.actor.log_likelihood(obs, latent, actions), log_prob, rtol=1e-4, atol=1e-3)


def test_log_likelihood_of_saturated_data_actions_is_bounded():
    """Data actions at exactly +-1 (a saturated behaviour policy): a finite likelihood with bounded gradients."""
    model = MoDAP(
        "MlpGruPolicy", "Pendulum-v1", seed=0, device="cpu", **TINY, policy_kwargs=dict(net_arch=[32], gru_hidden_size=8)
    )
    obs, latent = th.randn(8, 3), th.randn(8, 8)
    log_prob = model.actor.log_likelihood(obs, latent, th.ones(8, 1))
    log_prob.sum().backward()
    grads = [p.grad for p in model.actor.parameters() if p.grad is not None]
    assert th.isfinite(log_prob).all() and log_prob.min() > -50
    assert all(th.isfinite(g).all() for g in grads) and max(float(g.abs().max()) for g in grads) < 1e3


def test_bc_warm_start_imitates_on_real_minibatches_then_hands_over():
    """``bc_warmup_steps``: all-real minibatches and a likelihood-trained actor, closer to the data than plain SAC's (no
    actor BC term) after as many steps; afterwards the minibatches mix in model segments again."""
    models, imitated_at = {}, []
    for warmup in (0, 200):
        models[warmup] = MoDAP(
            "MlpGruPolicy", "Pendulum-v1", seed=0, device="cpu", diversity_regularizer=None, bc_warmup_steps=warmup,
            actor_bc_coef=0.0, learning_rate=1e-3, **TINY, policy_kwargs=dict(net_arch=[32], gru_hidden_size=8),
        )  # fmt: skip
        model, likelihood = models[warmup], models[warmup].actor.log_likelihood

        def spy(*args, model=model, likelihood=likelihood):
            imitated_at.append(model._n_updates)
            return likelihood(*args)

        model.actor.log_likelihood = spy  # type: ignore[method-assign]
        model.learn(200)
    warm = models[200]
    assert _bc_error(warm) < 0.6 * _bc_error(models[0])
    warm.learn(50, reset_num_timesteps=False)
    assert imitated_at == list(range(200))  # exactly the first 200 updates imitate; none of the plain model's
    # the warm start is over after its 200 updates: model segments again; within it, real segments only
    assert warm._n_updates == 250 and warm._n_real(16) == round(warm.real_ratio * 16) < 16
    warm.bc_warmup_steps = 251
    assert warm._n_real(16) == 16
    with pytest.raises(ValueError, match="bc_warmup_steps"):
        MoDAP("MlpGruPolicy", "Pendulum-v1", bc_warmup_steps=-1)


def _actor_vector(actor: th.nn.Module) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in actor.parameters()])


def test_averaged_actor_acts_while_the_trained_one_trains_as_without_it(tmp_path):
    """``actor_average_tau``: training (the trained actor's weights) is the same as without it; ``predict`` acts with
    the average, which lags the trained actor; save/load keeps it, a zip saved without it starts it from the loaded
    actor, and loading with 0 acts with the trained actor."""
    models = {}
    for tau in (0.0, 0.05):
        models[tau] = MoDAP(
            "MlpGruPolicy", "Pendulum-v1", seed=0, device="cpu", diversity_regularizer=None, actor_average_tau=tau, **TINY,
            policy_kwargs=dict(net_arch=[16], gru_hidden_size=8),
        )  # fmt: skip
        models[tau].learn(50)
    plain, averaged = models[0.0], models[0.05]
    assert plain.policy.actor_average is None and averaged.policy.acting_actor is averaged.policy.actor_average
    th.testing.assert_close(_actor_vector(averaged.actor), _actor_vector(plain.actor), rtol=0, atol=0)
    lag = (_actor_vector(averaged.policy.actor_average) - _actor_vector(averaged.actor)).norm()
    assert lag > 1e-3 * _actor_vector(averaged.actor).norm()
    obs = np.random.default_rng(0).uniform(-1, 1, size=(4, 3)).astype(np.float32)
    acted = averaged.predict(obs, deterministic=True)[0]
    trained_acts = plain.predict(obs, deterministic=True)[0]
    assert not np.allclose(acted, trained_acts, atol=1e-5)
    with averaged.policy.trained_actor_acting():
        np.testing.assert_allclose(averaged.predict(obs, deterministic=True)[0], trained_acts, rtol=0, atol=1e-6)

    averaged.save(tmp_path / "averaged.zip")
    loaded = MoDAP.load(tmp_path / "averaged.zip", device="cpu")
    assert loaded.actor_average_tau == 0.05
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], acted, rtol=0, atol=1e-6)
    without = MoDAP.load(tmp_path / "averaged.zip", device="cpu", actor_average_tau=0.0)
    assert without.policy.actor_average is None
    np.testing.assert_allclose(without.predict(obs, deterministic=True)[0], trained_acts, rtol=0, atol=1e-6)
    plain.set_parameters(str(tmp_path / "averaged.zip"))  # a plain model takes an averaged zip's trained actor
    np.testing.assert_allclose(plain.predict(obs, deterministic=True)[0], trained_acts, rtol=0, atol=1e-6)

    plain.save(tmp_path / "plain.zip")
    started = MoDAP.load(tmp_path / "plain.zip", device="cpu", actor_average_tau=0.05)
    th.testing.assert_close(_actor_vector(started.policy.actor_average), _actor_vector(plain.actor), rtol=0, atol=0)
    plain.actor_average_tau = 0.05  # set after construction: the next predict keeps an average, from the trained actor
    np.testing.assert_allclose(plain.predict(obs, deterministic=True)[0], trained_acts, rtol=0, atol=1e-6)
    assert plain.policy.actor_average is not None
    with pytest.raises(ValueError, match="actor_average_tau"):
        MoDAP("MlpGruPolicy", "Pendulum-v1", actor_average_tau=1.5)
    with pytest.raises(ValueError, match="actor_average_tau"):
        MoDAP("MlpGruPolicy", "Pendulum-v1", policy_kwargs=dict(keep_actor_average=True))


def test_averaged_actor_is_the_plain_mean_until_one_over_tau_updates():
    """Before ``1 / tau`` updates the average is the mean of the actors after each update so far (no weight left on
    the initial actor); tau=1 acts with the trained actor."""
    model = MoDAP(
        "MlpGruPolicy", "Pendulum-v1", seed=0, device="cpu", diversity_regularizer=None, actor_average_tau=1e-4, **TINY,
        policy_kwargs=dict(net_arch=[16], gru_hidden_size=8),
    )  # fmt: skip
    model.learn(25)
    n_before, mean_before = model._n_updates, _actor_vector(model.policy.actor_average)
    actors = []
    for _ in range(4):
        model.train(1, batch_size=16)
        actors.append(_actor_vector(model.actor))
    expected = (n_before * mean_before + sum(actors)) / (n_before + len(actors))
    th.testing.assert_close(_actor_vector(model.policy.actor_average), expected, rtol=1e-5, atol=1e-6)
    model.actor_average_tau = 1.0
    model.train(1, batch_size=16)
    th.testing.assert_close(_actor_vector(model.policy.actor_average), _actor_vector(model.actor), rtol=0, atol=0)

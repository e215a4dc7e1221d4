"""MoDAP: Model-based Diverse Adaptive Policy learning (Choi et al., IJCAI-24)."""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import Any, ClassVar

import minari
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import polyak_update

from sb3_modap.common.buffers import SegmentBuffer, concat_segments, masked_mean
from sb3_modap.common.checks import as_float
from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.offline_algorithm import OfflineAlgorithm
from sb3_modap.common.recurrent.buffers import OfflineSegmentBuffer
from sb3_modap.common.rollout import RolloutSource, model_rollout
from sb3_modap.common.termination import TerminationFn, get_termination_fn
from sb3_modap.common.type_aliases import SegmentSamples, TransitionSamples
from sb3_modap.modap.arguments import (
    check_arguments,
    check_compile_update,
    check_diversity_starts,
    check_uncertainty_settings,
)
from sb3_modap.modap.diagnostics import (
    fidelity_summary,
    mean_statistics,
    real_value_check,
    rollout_disagreement,
    standardized_disagreement,
)
from sb3_modap.modap.diversity import DiversityRegularizer, MutualInformationRegularizer, make_diversity_regularizer
from sb3_modap.modap.policies import MlpGruPolicy, RecurrentActor, RecurrentCritic
from sb3_modap.modap.sac import entropy_coefficient_step, make_entropy_coefficient


def _tracing_rnns(compiled: Callable[..., Any]) -> Callable[..., Any]:
    """``compiled`` called with dynamo tracing the GRUs instead of breaking the graph at each (``allow_rnn``, set only
    around these calls: tracing happens at the first call and at recompilations)."""

    @functools.wraps(compiled)
    def call(*args: Any) -> Any:
        with th._dynamo.config.patch(allow_rnn=True):
            return compiled(*args)

    return call


class MoDAP(OfflineAlgorithm):
    """
    Model-based Diverse Adaptive Policy learning (MoDAP) for offline RL.

    An ensemble of probabilistic dynamics models, pre-trained on a Minari dataset, generates ``k``-step rollouts of a
    recurrent (GRU) SAC policy that adapts to the model it is in. After each iteration of policy updates, the elite
    models are trained with ``L_MLE + diversity_coef * L_div``, where ``L_div`` (the paper's mutual-information
    objective, Eq. 4) makes each model's rollouts identifiable; ``diversity_regularizer=None`` keeps the models frozen
    (MAPLE-style training, the paper's ablation).

    Paper: https://www.ijcai.org/proceedings/2024/0429 (Choi, Zhao, Zhang, Song, Bian, Kim, IJCAI-24).

    ``learn(total_timesteps)`` counts policy gradient steps (no environment step is taken); the env only gives the
    spaces and serves evaluation callbacks.

    :param policy: the policy model to use (``"MlpGruPolicy"``)
    :param env: the environment (the dataset's space shapes and action bounds must match; a different env id warns;
        its spec, kwargs included, picks the rollout termination rule), a Gymnasium id, or ``None`` to recover it
        from the dataset
    :param dataset: a Minari dataset id or ``minari.MinariDataset``; ``None`` uses the env's default dataset
        (``mujoco/<name>/medium-v0`` for the MuJoCo envs, the embedded dataset for ``Pendulum-v1``)
    :param learning_rate: learning rate of the actor, critics and entropy coefficient (or a schedule)
    :param batch_size: segments per SAC minibatch
    :param tau: soft update coefficient of the target critics
    :param gamma: discount factor
    :param ent_coef: entropy coefficient, ``"auto"`` (or ``"auto_0.1"``) to learn it
    :param target_entropy: target entropy when learning ``ent_coef`` (``"auto"``: ``-dim(A)``)
    :param target_update_interval: update the target critics every this many gradient steps
    :param n_models: number of elite models (the MDPs of the set)
    :param n_init_models: number of models trained before elite selection
    :param rollout_length: ``k``, the length of the SAC segments (and of each model rollout unless ``rollout_horizon``)
    :param rollout_horizon: steps of each model rollout, a multiple of ``k``, cut into ``k``-step segments that carry
        their GRU states: the policy trains on the states its closed loop reaches that far from the data (``None``: ``k``)
    :param rollout_batch_size: start states per rollout
    :param rollout_freq: policy gradient steps per iteration (a rollout starts each iteration)
    :param model_retain_iterations: the model buffer holds the segments of this many iterations
    :param real_ratio: fraction of real-data segments in each minibatch (MAPLE's and the paper's 0.05 leaves the critics
        to bootstrap almost only from model states; the default, 0.5, is the one measured on D4RL-quality data,
        ``docs/results.md``)
    :param hidden_refresh_freq: recompute the GRU states of the real data every this many iterations
    :param diversity_regularizer: ``"mi"`` (MoDAP), ``"mi_whitened"`` (MoDAP's MI scored in the data's standardised
        units, ``docs/diversity.md``), ``"disagreement"`` (the elites pushed apart off the data's actions, up to a
        multiple of their pre-trained disagreement: not the paper's objective), ``None`` (frozen models, MAPLE-style)
        or a ``DiversityRegularizer``.
        The MI loss scores every elite on every elite's rollouts: its cost grows as
        ``n_models**2 * diversity_batch_size * rollout_length`` ensemble passes per model update step
    :param diversity_coef: ``lambda``, the weight of the diversity loss
    :param fidelity_coef: weight of the trust region that keeps every elite faithful on the data while the
        regulariser moves it: each elite's squared move from its pre-trained mean prediction on the MLE minibatch,
        per dimension over that dimension's pre-trained holdout MSE, summed
        (:meth:`DynamicsEnsemble.fidelity_loss`). The MI loss gains at most ``diversity_coef * n_models *
        log(n_models)`` in all, so no elite-dimension's mean squared move exceeds that over ``fidelity_coef`` of its
        holdout MSE (a loose worst case; the measured frontier is in ``docs/diversity.md``); 0 turns it off (0.2.0's
        ``"mi"``)
    :param diversity_batch_size: start states per diversity-loss evaluation
    :param diversity_starts: where the diversity loss's rollouts start: ``"data"`` (dataset states, where ``L_MLE``
        also holds the models) or ``"model"`` (the start states of the model buffer's segments: where the policies of
        the last ``model_retain_iterations`` iterations went in the models, up to ``rollout_horizon`` steps from the
        data; dataset states until the buffer has segments)
    :param model_update_steps: ensemble gradient steps per iteration (with a regulariser)
    :param dynamics_batch_size: real transitions per MLE minibatch of the model updates
    :param actor_bc_coef: weight of a behaviour-cloning term in the actor's loss (TD3+BC's, in SAC form): the mean
        squared distance of the actor's mean action to the data's action (squashed units) on the minibatch's real
        segments, times the minibatch's mean ``|Q|`` (so that the weight does not depend on the reward scale);
        ``1 / alpha`` is TD3+BC's ``alpha`` (the default, 1.0, for its alpha of 1: with ``actor_average_tau=0.001``,
        the setting measured on D4RL-quality data); 0 for none (the paper's MoDAP)
    :param bc_warmup_steps: gradient steps of a behaviour-cloning warm start (CQL's policy warm-up): their
        minibatches are all real segments and the actor maximises the likelihood of the data's actions (with SAC's
        entropy term), while the critics and the entropy coefficient train as usual; logged as
        ``train/bc_warmup_nll``. It counts the model's updates over its whole life (a loaded model past it does not
        warm up again); rollouts and model updates run during it as usual; 0 (default) for none
    :param actor_average_tau: Polyak weight of each gradient step's actor in an averaged actor that ``predict`` acts
        with: an exponential moving average of the actor's weights over about ``1 / actor_average_tau`` updates (as
        Diffusion-QL evaluates its EMA actor), the plain mean of the actors so far during the first ``1 /
        actor_average_tau`` (so no pull towards the initial weights). The rollouts and the losses use the trained
        actor, so training is unchanged (``OfflineEvalCallback`` measures the averaged one, as ``predict`` acts with
        it); default 0.001 (the measured setting, with ``actor_bc_coef=1.0``); 0 acts with the trained actor (the
        paper's MoDAP). Needs a policy with ``set_actor_average`` (``MlpGruPolicy``)
    :param uncertainty_penalty: MAPLE/MOPO reward penalty coefficient (0 for MoDAP, 0.25 for MAPLE's D4RL default)
    :param uncertainty_normalization: ``"data"`` divides the penalty's uncertainty by its mean over the dataset's
        transitions, measured at each rollout (Neubay's normalisation): ``uncertainty_penalty`` is then the reward
        taken off at the data's own uncertainty, the same on every env; ``None`` (default): the raw std norm
        (MOPO's, MAPLE's). It acts through the penalty: with ``uncertainty_penalty=0`` it changes nothing
    :param rollout_uncertainty_quantile: stop each model rollout at its first step whose uncertainty exceeds this
        quantile of the dataset's (1.0: its maximum; TATU's and Neubay's truncation), measured at each rollout; that
        step and the later ones leave the segment; ``None`` (default): rollouts run their full horizon
    :param obs_clip_margin: rollout states are clipped to the data range widened by this fraction of its width
    :param dynamics: a pre-trained ``DynamicsEnsemble`` (or the path of one saved with ``DynamicsEnsemble.save``)
        to start from (copied: the caller's ensemble is never changed); its sizes replace ``n_models``,
        ``n_init_models`` and ``dynamics_kwargs`` (with a warning when they differ); ``None`` trains one on the first
        ``learn()``
    :param dynamics_kwargs: keyword arguments of ``DynamicsEnsemble`` (``net_arch``, ``max_epochs``,
        ``learning_rate``, ``weight_decay``, ...)
    :param termination_fn: ``(obs, action, next_obs) -> bool tensor``; ``None`` picks the env's rule
    :param policy_kwargs: keyword arguments of the policy (``net_arch``, ``gru_hidden_size``, ...)
    :param stats_window_size: SB3's episode-statistics window (unused: offline training runs no episodes)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: seed of the pseudo-random generators
    :param device: ``"auto"``, ``"cpu"`` or ``"cuda"``
    :param diversity_probe: with frozen models (no regulariser, or ``model_update_steps=0``), still evaluate the MI
        objective once per iteration without gradients, logged as ``dynamics/diversity_loss`` and
        ``dynamics/posterior_accuracy`` to compare with MoDAP runs (one MI loss evaluation per iteration; ``False``
        skips it)
    :param rollout_source: where each iteration's rollouts come from: an object with
        ``rollout(policy, starts) -> (segments, stats)`` (:class:`~sb3_modap.common.rollout.RolloutSource`), given
        ``rollout_batch_size`` start states of the real data; ``None`` (default) rolls out in the elite models
        (:func:`~sb3_modap.common.rollout.model_rollout` with the settings above). A stand-in (the true simulator, for a
        diagnostic) changes nothing else of the training; the rollout settings (``rollout_horizon``, the penalty, its
        normalisation and the cut-off) are then the source's to apply. Not saved: pass it to ``load`` again
    :param compile_update: run the SAC update's three graphs (actor pass, critic loss, actor loss) through
        ``torch.compile`` (``True``, or a dict of its keyword arguments): the first updates compile them (from a few
        seconds with inductor's cache warm to about a minute without; on the CPU it needs a C++ compiler), the
        losses stay the same within float tolerance (``docs/results.md``: 1.04-1.11x the update rate on one CPU
        thread at the ``cpu`` protocol's sizes; not measured on a GPU). Saved with the model: on a machine without
        a compiler, ``load(path, compile_update=False)``
    :param _init_setup_model: whether to build the networks at creation
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpGruPolicy": MlpGruPolicy}
    # Settings added after 0.1.0, at the value that reproduces a zip saved before each existed: load sets it when the
    # zip lacks it (SB3's load would give the constructor's default, which may be another algorithm: fidelity_coef)
    _settings_added_later = (
        "rollout_horizon", "fidelity_coef", "actor_bc_coef", "diversity_starts", "uncertainty_normalization",
        "rollout_uncertainty_quantile", "bc_warmup_steps", "diversity_probe", "actor_average_tau",
    )  # fmt: skip
    rollout_horizon: int | None = None
    fidelity_coef: float = 0.0
    actor_bc_coef: float = 0.0
    diversity_starts: str = "data"
    uncertainty_normalization: str | None = None
    rollout_uncertainty_quantile: float | None = None
    bc_warmup_steps: int = 0
    diversity_probe: bool = True
    actor_average_tau: float = 0.0
    policy: MlpGruPolicy
    actor: RecurrentActor
    critic: RecurrentCritic
    critic_target: RecurrentCritic
    dynamics: DynamicsEnsemble

    def __init__(
        self,
        policy: str | type[MlpGruPolicy],
        env: GymEnv | str | None = None,
        dataset: str | minari.MinariDataset | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        ent_coef: str | float = "auto",
        target_entropy: str | float = "auto",
        target_update_interval: int = 1,
        n_models: int = 5,
        n_init_models: int = 7,
        rollout_length: int = 5,
        rollout_horizon: int | None = None,
        rollout_batch_size: int = 50_000,
        rollout_freq: int = 1000,
        model_retain_iterations: int = 5,
        real_ratio: float = 0.5,
        hidden_refresh_freq: int = 4,
        diversity_regularizer: str | DiversityRegularizer | None = "mi",
        diversity_coef: float = 1.5,
        fidelity_coef: float = 1.0,
        diversity_batch_size: int = 128,
        diversity_starts: str = "data",
        model_update_steps: int = 50,
        dynamics_batch_size: int = 256,
        actor_bc_coef: float = 1.0,
        bc_warmup_steps: int = 0,
        actor_average_tau: float = 0.001,
        uncertainty_penalty: float = 0.0,
        uncertainty_normalization: str | None = None,
        rollout_uncertainty_quantile: float | None = None,
        obs_clip_margin: float = 0.1,
        dynamics: DynamicsEnsemble | str | None = None,
        dynamics_kwargs: dict[str, Any] | None = None,
        termination_fn: TerminationFn | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        diversity_probe: bool = True,
        rollout_source: RolloutSource | None = None,
        compile_update: bool | dict[str, Any] = False,
        _init_setup_model: bool = True,
    ):
        # the arguments with a range or a set of values, checked (args); the others are used as given
        args = check_arguments(locals())
        super().__init__(
            policy,
            env,
            dataset,
            learning_rate,
            batch_size=args["batch_size"],
            tau=args["tau"],
            gamma=args["gamma"],
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            load_dataset=_init_setup_model,
        )
        self.ent_coef = ent_coef
        self.target_entropy = target_entropy
        self.target_update_interval = args["target_update_interval"]
        self.n_models = args["n_models"]
        self.n_init_models = args["n_init_models"]
        self.rollout_length = args["rollout_length"]
        self.rollout_horizon = args["rollout_horizon"]
        self.rollout_batch_size = args["rollout_batch_size"]
        self.rollout_freq = args["rollout_freq"]
        self.model_retain_iterations = args["model_retain_iterations"]
        self.real_ratio = args["real_ratio"]
        self.hidden_refresh_freq = args["hidden_refresh_freq"]
        self.obs_clip_margin = args["obs_clip_margin"]
        self.diversity_regularizer = make_diversity_regularizer(diversity_regularizer, obs_clip_margin=self.obs_clip_margin)
        self.diversity_coef = args["diversity_coef"]
        self.fidelity_coef = args["fidelity_coef"]
        self.diversity_batch_size = args["diversity_batch_size"]
        self.diversity_starts = args["diversity_starts"]
        self.model_update_steps = args["model_update_steps"]
        self.dynamics_batch_size = args["dynamics_batch_size"]
        self.actor_bc_coef = args["actor_bc_coef"]
        self.bc_warmup_steps = args["bc_warmup_steps"]
        self.actor_average_tau = args["actor_average_tau"]
        self.uncertainty_penalty = args["uncertainty_penalty"]
        self.uncertainty_normalization = args["uncertainty_normalization"]
        self.rollout_uncertainty_quantile = args["rollout_uncertainty_quantile"]
        self.dynamics_kwargs = dict(dynamics_kwargs or {})
        self.termination_fn = termination_fn
        self.diversity_probe = bool(diversity_probe)
        self.rollout_source = rollout_source
        self.compile_update = args["compile_update"]
        # the compiled graphs and the options they were compiled with (not saved: a loaded model compiles again)
        self._compiled_update_graphs: tuple[str, tuple[Any, Any, Any]] | None = None
        self._pretrained_dynamics = DynamicsEnsemble.load(dynamics, device="cpu") if isinstance(dynamics, str) else dynamics
        # the last model update's statistics (also logged under dynamics/)
        self.dynamics_stats: dict[str, float] = {}
        if _init_setup_model:
            self._setup_model()

    @property
    def iteration_length(self) -> int:
        return self.rollout_freq

    @property
    def _segments_per_start(self) -> int:
        return (self.rollout_horizon or self.rollout_length) // self.rollout_length

    @property
    def _model_buffer_capacity(self) -> int:
        """Segments the model buffer keeps: those of the last ``model_retain_iterations`` iterations' rollouts."""
        return self.rollout_batch_size * self._segments_per_start * self.model_retain_iterations

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        assert self.observation_space is not None and self.action_space is not None
        if "keep_actor_average" in self.policy_kwargs:
            raise ValueError("Set MoDAP's actor_average_tau instead of policy_kwargs['keep_actor_average']")
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs
        ).to(self.device)
        self._sync_actor_average()  # before a zip's parameters load: they may hold one
        self._create_aliases()
        self.target_entropy, self.log_ent_coef, self.ent_coef_optimizer, self.ent_coef_tensor = make_entropy_coefficient(
            self.ent_coef, self.target_entropy, self.action_space, self.device, self.lr_schedule(1)
        )
        self._setup_dynamics()
        self._real_buffer: OfflineSegmentBuffer | None = None
        self._returns_to_go: th.Tensor | None = None
        self.model_buffer: SegmentBuffer | None = None  # model-rollout segments
        self._termination: TerminationFn = get_termination_fn(self.env_spec or self.env_id, self.termination_fn)

    def _setup_dynamics(self) -> None:
        assert self.observation_space is not None and self.action_space is not None
        obs_dim, action_dim = int(np.prod(self.observation_space.shape or ())), int(np.prod(self.action_space.shape or ()))
        pretrained = getattr(self, "_pretrained_dynamics", None)
        if pretrained is None:
            kwargs = dict(n_init_models=self.n_init_models, n_models=self.n_models, device=self.device)
            self.dynamics = DynamicsEnsemble(obs_dim, action_dim, **kwargs, **self.dynamics_kwargs)  # type: ignore[arg-type]
            return
        # a copy: model updates must not change the caller's ensemble (the paper reuses one across seeds)
        self.dynamics, self._pretrained_dynamics = pretrained.copy_for(obs_dim, action_dim, self.device), None
        kwargs = self.dynamics.settings()
        if (self.n_models, self.n_init_models) != (kwargs["n_models"], kwargs["n_init_models"]) or self.dynamics_kwargs:
            warnings.warn(
                f"The given dynamics ensemble sets the models: {kwargs['n_models']} elites of {kwargs['n_init_models']}"
                f" (n_models={self.n_models}, n_init_models={self.n_init_models} and dynamics_kwargs are ignored)."
            )
        self.n_models, self.n_init_models = kwargs.pop("n_models"), kwargs.pop("n_init_models")
        self.dynamics_kwargs = {key: value for key, value in kwargs.items() if key not in ("obs_dim", "action_dim")}

    def _sync_actor_average(self) -> RecurrentActor | None:
        """The policy's averaged actor as ``actor_average_tau`` asks (also after it changed): kept, a copy of the
        trained actor where there was none, or dropped at 0."""
        tau = as_float("actor_average_tau", self.actor_average_tau, 0.0, 1.0, False, False)
        set_average = getattr(self.policy, "set_actor_average", None)
        if set_average is None:
            if tau > 0:
                raise TypeError(
                    "actor_average_tau needs a policy with set_actor_average (MlpGruPolicy's), got "
                    f"{type(self.policy).__name__}: pass actor_average_tau=0 to act with the trained actor"
                )
            return None
        set_average(tau > 0)
        return self.policy.actor_average

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        self._sync_actor_average()
        return super().predict(observation, state, episode_start, deterministic)

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target

    # ------------------------------------------------------------------ data
    def _on_dataset_change(self) -> None:
        self._real_buffer, self._returns_to_go = None, None

    @property
    def real_buffer(self) -> OfflineSegmentBuffer:
        """The dataset as k-step segments on the training device, with GRU states; built on first use (loads the data)."""
        if getattr(self, "_real_buffer", None) is None:
            assert isinstance(self.action_space, spaces.Box)
            self._real_buffer = OfflineSegmentBuffer(
                self._require_offline_data(), self.rollout_length, self.action_space, self.policy.gru_hidden_size, self.device
            )
            saved, self._saved_hidden_encoders = getattr(self, "_saved_hidden_encoders", None), None
            self._real_buffer.refresh_hidden(self.actor.encoder, self.critic.encoder, saved)
        assert self._real_buffer is not None
        return self._real_buffer

    # ------------------------------------------------------------------ training
    def _n_real(self, batch_size: int) -> int:
        """How many of a minibatch's segments :meth:`_sample_batch` draws from the real data (they come first)."""
        if self.model_buffer is None or len(self.model_buffer) == 0 or self._n_updates < self.bc_warmup_steps:
            return batch_size
        return round(self.real_ratio * batch_size)

    def _sample_batch(self, batch_size: int) -> SegmentSamples:
        """A SAC minibatch: ``real_ratio`` of real segments, the rest from the model buffer (all real while it is empty
        and during the BC warm start)."""
        real_buffer = self.real_buffer
        n_real = self._n_real(batch_size)
        if n_real == batch_size:
            return real_buffer.sample(batch_size)
        assert self.model_buffer is not None
        parts = [real_buffer.sample(n_real)] if n_real > 0 else []
        return concat_segments(*parts, self.model_buffer.sample(batch_size - n_real))

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """
        SAC updates on minibatches of k-step segments, the GRUs unrolled from each segment's start state.

        :param gradient_steps: number of gradient steps
        :param batch_size: segments per minibatch
        """
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer, self.ent_coef_optimizer]
        self._update_learning_rate([optimizer for optimizer in optimizers if optimizer is not None])
        # with terminations a return can stop anywhere between 0 and the infinite-horizon bounds (tensors: no sync)
        # penalised rewards go below the data's: no lower bound then, or it would undo the penalty
        q_low = self.dynamics.reward_low.clamp(max=0.0) / (1.0 - self.gamma) if self.uncertainty_penalty == 0 else -th.inf
        q_high = self.dynamics.reward_high.clamp(min=0.0) / (1.0 - self.gamma)
        names = ("actor_loss", "critic_loss", "ent_coef", "ent_coef_loss", "actor_bc_loss", "bc_warmup_nll")
        stats: dict[str, list[th.Tensor]] = {name: [] for name in names}
        actor_average = self._sync_actor_average()
        actor_pass, critic_loss_of, actor_loss_of = self._update_graphs()
        for _ in range(gradient_steps):
            n_real = self._n_real(batch_size)
            batch = self._sample_batch(batch_size)
            gru_inputs, actor_latent, all_actions, all_log_prob = actor_pass(batch)
            log_prob = all_log_prob[:, :-1]
            ent_coef, ent_coef_loss = entropy_coefficient_step(
                self.log_ent_coef, self.ent_coef_optimizer, self.ent_coef_tensor, log_prob, float(self.target_entropy),
                batch.masks,
            )  # fmt: skip
            critic_loss, critic_latent = critic_loss_of(
                batch, gru_inputs, all_actions[:, 1:].detach(), all_log_prob[:, 1:].detach(), ent_coef, q_low, q_high
            )
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            warming_up = self._n_updates < self.bc_warmup_steps
            actor_loss, bc_loss, warmup_nll = actor_loss_of(
                batch, actor_latent, critic_latent, all_actions[:, :-1], log_prob, ent_coef, n_real, warming_up
            )
            if warmup_nll is not None:
                stats["bc_warmup_nll"].append(warmup_nll)
            if bc_loss is not None:
                stats["actor_bc_loss"].append(bc_loss)
            self.actor.optimizer.zero_grad()
            # gradients of the actor's parameters only: the critics' weight gradients would be thrown away
            actor_params = [p for group in self.actor.optimizer.param_groups for p in group["params"]]
            for param, grad in zip(actor_params, th.autograd.grad(actor_loss, actor_params)):
                param.grad = grad
            self.actor.optimizer.step()
            if actor_average is not None:
                # the mean of all actors so far until 1 / tau updates, then the moving average: no pull to the init
                weight = max(self.actor_average_tau, 1.0 / (self._n_updates + 1))
                polyak_update(self.actor.parameters(), actor_average.parameters(), weight)

            self._n_updates += 1
            self._watch_losses(actor_loss=actor_loss, critic_loss=critic_loss)  # on the device: no synchronisation
            if self._n_updates % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            for name, value in (("actor_loss", actor_loss), ("critic_loss", critic_loss), ("ent_coef", ent_coef)):
                stats[name].append(value.detach())
            if ent_coef_loss is not None:
                stats["ent_coef_loss"].append(ent_coef_loss)
        self.actor.forget_last_distribution()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for name, values in stats.items():
            if values:
                self.record_on_device(f"train/{name}", th.stack(values).mean())

    def __getstate__(self) -> dict[str, Any]:
        # the compiled graphs call this object's networks: a copy (deepcopy, pickle) compiles its own
        return {**self.__dict__, "_compiled_update_graphs": None}

    def _update_graphs(self) -> tuple[Any, Any, Any]:
        """The update's three graphs (:meth:`_actor_pass`, :meth:`_critic_loss`, :meth:`_actor_loss`), compiled once
        with ``torch.compile`` when ``compile_update`` is set."""
        graphs = (self._actor_pass, self._critic_loss, self._actor_loss)
        compile_update = check_compile_update(self.compile_update)  # load(path, compile_update=...) sets it unchecked
        if compile_update is False:
            return graphs
        options = {} if compile_update is True else compile_update
        if self._compiled_update_graphs is None or self._compiled_update_graphs[0] != repr(options):
            actor_pass, critic_loss, actor_loss = (_tracing_rnns(th.compile(graph, **options)) for graph in graphs)
            self._compiled_update_graphs = (repr(options), (actor_pass, critic_loss, actor_loss))
        return self._compiled_update_graphs[1]

    def _actor_pass(self, batch: SegmentSamples) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """The GRU inputs ``[s_t, a_{t-1}]`` (t = 0..k, read by all three encoders), the actor's latent states and one
        actor pass over ``s_0 .. s_k``: the first k for the losses, the last k (detached) for the targets."""
        previous = th.cat([batch.previous_actions.unsqueeze(1), batch.actions], dim=1)
        gru_inputs = self.actor.encoder.inputs(batch.observations, previous)
        actor_latent = self.actor.encoder.unroll(gru_inputs, batch.actor_hidden)  # (B, k + 1, H)
        all_actions, all_log_prob = self.actor.action_log_prob(batch.observations, actor_latent)  # (B, k + 1, A)
        return gru_inputs, actor_latent, all_actions, all_log_prob

    def _critic_loss(
        self,
        batch: SegmentSamples,
        gru_inputs: th.Tensor,
        next_actions: th.Tensor,
        next_log_prob: th.Tensor,
        ent_coef: th.Tensor,
        q_low: float | th.Tensor,
        q_high: th.Tensor,
    ) -> tuple[th.Tensor, th.Tensor]:
        """The critics' TD loss against the target critics, and the critics' latent states (detached, for the actor)."""
        critic_latent = self.critic.encoder.unroll(gru_inputs, batch.critic_hidden)
        with th.no_grad():
            target_latent = self.critic_target.encoder.unroll(gru_inputs, batch.critic_hidden)[:, 1:]
            next_q = self.critic_target(batch.observations[:, 1:], target_latent, next_actions).min(dim=0).values
            next_q = next_q - ent_coef * next_log_prob
            target_q = batch.rewards + (1.0 - batch.terminations) * self.gamma * next_q
            target_q = target_q.clamp(min=q_low).clamp(max=q_high)
        current_q = self.critic(batch.observations[:, :-1], critic_latent[:, :-1], batch.actions)  # (n_critics, B, k)
        critic_loss = 0.5 * sum(masked_mean((q - target_q) ** 2, batch.masks) for q in current_q)
        assert isinstance(critic_loss, th.Tensor)
        return critic_loss, critic_latent.detach()

    def _actor_loss(
        self,
        batch: SegmentSamples,
        actor_latent: th.Tensor,
        critic_latent: th.Tensor,
        actions_pi: th.Tensor,
        log_prob: th.Tensor,
        ent_coef: th.Tensor,
        n_real: int,
        warming_up: bool,
    ) -> tuple[th.Tensor, th.Tensor | None, th.Tensor | None]:
        """The actor's loss (by the critics' heads as just updated, on their encoder's latent states from before the
        step, detached), its BC term and the warm start's NLL (``None`` when not computed, both detached). Compiled,
        its backward also computes the critics' weight gradients, which the eager update skips."""
        obs, mask = batch.observations[:, :-1], batch.masks
        if warming_up:
            # the warm start: every segment is real, the actor imitates the data's actions
            data_log_prob = self.actor.log_likelihood(obs, actor_latent[:, :-1], batch.actions)
            return masked_mean(ent_coef * log_prob - data_log_prob, mask), None, -masked_mean(data_log_prob, mask).detach()
        q_pi = self.critic(obs, critic_latent[:, :-1], actions_pi).min(dim=0).values
        actor_loss = masked_mean(ent_coef * log_prob - q_pi, mask)
        if self.actor_bc_coef == 0 or n_real == 0:
            return actor_loss, None, None
        # TD3+BC in SAC form, on the real segments: the mean action against the data's (both in [-1, 1])
        real_obs, real_latent = obs[:n_real], actor_latent[:n_real, :-1]
        real_mean = self.actor.act(
            real_obs.reshape(-1, real_obs.shape[-1]), real_latent.reshape(-1, real_latent.shape[-1]), True
        ).reshape(batch.actions[:n_real].shape)
        bc_loss = masked_mean((real_mean - batch.actions[:n_real]).square().mean(-1), mask[:n_real])
        actor_loss = actor_loss + self.actor_bc_coef * masked_mean(q_pi.abs(), mask).detach() * bc_loss
        return actor_loss, bc_loss.detach(), None

    def _generate_rollouts(self) -> None:
        """One iteration's rollouts from ``rollout_source`` (the elites by default) into the segment buffer."""
        if self.model_buffer is None:
            dims = (self.dynamics.obs_dim, self.dynamics.action_dim, self.policy.gru_hidden_size)
            self.model_buffer = SegmentBuffer(self._model_buffer_capacity, self.rollout_length, *dims, self.device)
        self.policy.set_training_mode(False)
        starts = self.real_buffer.sample(self.rollout_batch_size)
        source = self.rollout_source
        segments, stats = self._model_rollout(self.policy, starts) if source is None else source.rollout(self.policy, starts)
        self.model_buffer.add(segments)
        for name, value in stats.items():
            self.logger.record(f"rollout/{name}", value)
        if self._returns_to_go is None:
            self._returns_to_go = self.real_buffer.returns_to_go(self.gamma)
        for name, value in real_value_check(self.critic, self.real_buffer, self._returns_to_go).items():
            self.logger.record(f"train/{name}", value)

    def _model_rollout(self, policy: MlpGruPolicy, starts: SegmentSamples) -> tuple[SegmentSamples, dict[str, float]]:
        """The default rollout source: :func:`model_rollout` in the elites, with this model's rollout settings."""
        scale, cutoff, data_mean = self._uncertainty_reference()
        segments, stats = model_rollout(
            policy,
            self.dynamics,
            starts,
            self.rollout_length,
            self._termination,
            self.obs_clip_margin,
            self.uncertainty_penalty,
            horizon=self._segments_per_start * self.rollout_length,
            uncertainty_scale=scale,
            max_uncertainty=cutoff,
        )
        if data_mean is not None:
            stats["data_uncertainty_mean"] = data_mean
        return segments, stats

    def _data_uncertainty(self) -> th.Tensor:
        """The elites' penalty uncertainty at (up to) 10,000 of the dataset's transitions, evenly spaced: no draw."""
        buffer = self.real_buffer
        n = len(buffer.observations)
        index = th.linspace(0, n - 1, min(n, 10_000), device=buffer.observations.device).long()
        return self.dynamics.data_uncertainty(buffer.observations[index], buffer.actions[index])

    def _uncertainty_reference(self) -> tuple[float | th.Tensor, th.Tensor | None, float | None]:
        """The penalty's divisor (``uncertainty_normalization``), the rollouts' cut-off
        (``rollout_uncertainty_quantile``) and the dataset's mean uncertainty, from the current elites (``1.0, None,
        None`` without either setting)."""
        # load(path, rollout_uncertainty_quantile=...) (rl_zoo3's -i) sets the attributes without the constructor's check
        normalization, quantile = check_uncertainty_settings(self.uncertainty_normalization, self.rollout_uncertainty_quantile)
        if normalization is None and quantile is None:
            return 1.0, None, None
        uncertainty = self._data_uncertainty()
        mean = uncertainty.mean().clamp_min(1e-8)
        cutoff = None if quantile is None else th.quantile(uncertainty, quantile)
        return (mean if normalization == "data" else 1.0), cutoff, float(mean)

    def _mle_loss(self, batch: TransitionSamples | None = None) -> th.Tensor:
        """The elites' Gaussian NLL on a minibatch of real transitions (summed over elites)."""
        if batch is None:
            batch = self.real_buffer.sample_transitions(self.dynamics_batch_size)
        return self.dynamics.nll_loss(batch.observations, batch.actions, batch.next_observations, batch.rewards, "elites")

    def _diversity_start_states(self) -> SegmentSamples:
        """A batch of start states of the diversity loss's rollouts (``diversity_starts``)."""
        model_buffer = self.model_buffer
        # load(path, diversity_starts=...) sets the attribute without the constructor's check
        starts = check_diversity_starts(self.diversity_starts)
        if starts == "model" and model_buffer is not None and len(model_buffer) > 0:
            return model_buffer.sample(self.diversity_batch_size)
        return self.real_buffer.sample(self.diversity_batch_size)

    def _update_dynamics(self) -> None:
        """The model update of an iteration: ``L_MLE + diversity_coef * L_div`` on the elites (none without a regulariser)."""
        # load(path, diversity_regularizer="mi") (rl_zoo3's -i) sets the attribute to a str
        regularizer = self.diversity_regularizer = make_diversity_regularizer(
            self.diversity_regularizer, obs_clip_margin=self.obs_clip_margin
        )
        self.policy.set_training_mode(False)
        frozen = regularizer is None or self.model_update_steps == 0
        # frozen models (MAPLE-style): one no-grad evaluation of the MI objective, for comparison with MoDAP runs
        probe = MutualInformationRegularizer(self.rollout_length, obs_clip_margin=self.obs_clip_margin)
        scorer = probe if regularizer is None or frozen else regularizer
        steps = (1 if self.diversity_probe else 0) if frozen else self.model_update_steps
        fidelity_coef = self.fidelity_coef
        if not frozen and not self.dynamics.has_reference:
            # the reference of the fidelity trust region, diagnostics and regularisers: the ensemble as pre-trained
            self.dynamics.set_reference()
        if steps > 0:
            scorer.check(self.dynamics)
        stats_list: list[dict[str, Any]] = []
        self.dynamics.train(not frozen)
        for _ in range(steps):
            with th.set_grad_enabled(not frozen):
                batch = self.real_buffer.sample_transitions(self.dynamics_batch_size)
                mle = self._mle_loss(batch)
                start = self._diversity_start_states()
                div_loss, div_stats = scorer.loss(self.dynamics, self.policy, start, self._termination)
            stats: dict[str, Any] = {**div_stats, "mle_loss": mle.detach() / self.dynamics.n_models}
            if not frozen:
                # both losses summed over the elites: each model minimises its own L_MLE + lambda * L_div
                losses = {"mle": mle, "diversity": self.diversity_coef * self.dynamics.n_models * div_loss}
                if fidelity_coef > 0:
                    fidelity = self.dynamics.fidelity_loss(batch.observations, batch.actions)
                    losses["fidelity"] = fidelity_coef * fidelity
                    stats["fidelity_loss"] = fidelity.detach() / self.dynamics.n_models
                norms = self.dynamics.optimize(losses)
                stats.update({f"{name}_grad_norm": norm for name, norm in norms.items()})
                stats["grad_norm_ratio"] = norms["diversity"] / norms["mle"].clamp_min(1e-12)
            stats_list.append(stats)
        self.dynamics.eval()
        self.dynamics_stats = mean_statistics(stats_list, self.device)
        self.dynamics_stats.update(self._model_diagnostics())
        for key, value in self.dynamics_stats.items():
            self.logger.record(f"dynamics/{key}", value)

    def _model_diagnostics(self, n: int = 2048) -> dict[str, float]:
        """
        What the model update did, per elite and per dimension: fidelity on real data against the pre-trained elites
        (when the models train) and the disagreement standardised by the data's spread, on real data and on the
        model buffer's segment starts (off the data, up to ``rollout_horizon`` steps out).
        """
        # a generator of its own, seeded by the update count: the diagnostics draw nothing from the training's
        # random streams (a run with them is the run without them) and a resumed run draws the same
        generator = th.Generator(device=self.device).manual_seed(int(self.seed or 0) + self._n_updates)
        real = self.real_buffer.sample_transitions(n, generator=generator)
        data_var = self.real_buffer.observations.var(0, unbiased=False)
        result: dict[str, float] = {}
        if self.dynamics.has_reference:
            ratios = self.dynamics.fidelity_ratios(real.observations, real.actions, real.next_observations, real.rewards)
            result.update(fidelity_summary(ratios))
        result["disagreement_std_data"] = standardized_disagreement(self.dynamics, real.observations, real.actions, data_var)
        if self.model_buffer is not None and len(self.model_buffer) > 0:
            segments = self.model_buffer.sample(self.diversity_batch_size)  # the global stream, as 0.2.0 drew it
            result.update(rollout_disagreement(self.dynamics, self.policy, segments))
            actions = self.policy.unscale_action_tensor(segments.actions[:, 0])
            result["disagreement_std_model"] = standardized_disagreement(
                self.dynamics, segments.observations[:, 0], actions, data_var
            )
        return result

    def pretrain_dynamics(self, progress_bar: bool = False) -> dict[str, Any]:
        """
        Train the ensemble on the dataset and select the elites (``learn()`` does it first when needed).

        :param progress_bar: show a progress bar over epochs
        :return: the fit summary (epochs, holdout MSE per member, elite indices)
        """
        logger = getattr(self, "_logger", None)  # configured by learn(); None when called before it
        summary = self.dynamics.fit(self._require_offline_data(), logger, progress_bar, self.seed, self.verbose)
        if self.verbose >= 1:
            print(f"Dynamics ensemble trained in {summary['epochs']} epochs; elites {summary['elite_indices'].tolist()}")
        return summary

    # ------------------------------------------------------------------ the offline loop's hooks
    def _on_learn_start(self, progress_bar: bool) -> None:
        if not self.dynamics.is_fitted:
            self.pretrain_dynamics(progress_bar=progress_bar)
        else:
            self.dynamics.ensure_holdout_errors(self._require_offline_data())
        if self._iteration_start_step is not None and (self.model_buffer is None or len(self.model_buffer) == 0):
            # a resumed run whose model segments were not saved: regenerate them rather than train on real data only
            warnings.warn("The model-rollout buffer is empty (not saved with the model): generating rollouts now.")
            self._generate_rollouts()

    def _on_iteration_start(self) -> None:
        if self._iteration % self.hidden_refresh_freq == 0:
            self.real_buffer.refresh_hidden(self.actor.encoder, self.critic.encoder)
        self._generate_rollouts()

    def _on_iteration_end(self) -> None:
        self._update_dynamics()

    # ------------------------------------------------------------------ save / load
    def _resume_buffer(self) -> SegmentBuffer | None:
        return getattr(self, "model_buffer", None)

    def _replay_buffer_state(self) -> dict[str, Any] | None:
        # after load_replay_buffer and before the real buffer is rebuilt, the loaded states are still pending
        encoder_states = getattr(getattr(self, "_real_buffer", None), "hidden_encoder_states", None)
        encoder_states = encoder_states or getattr(self, "_saved_hidden_encoders", None)
        buffer = None if self.model_buffer is None else self.model_buffer.state_dict()
        return None if buffer is None else {"model_buffer": buffer, "hidden_encoder_states": encoder_states}

    def _set_replay_buffer_state(self, state: dict[str, Any]) -> None:
        sizes = (self.rollout_length, self.dynamics.obs_dim, self.dynamics.action_dim, self.policy.gru_hidden_size)
        self.model_buffer = SegmentBuffer.from_state_dict(
            state["model_buffer"], self._model_buffer_capacity, *sizes, device=self.device
        )
        # the real GRU states of the saved run's last refresh, recomputed when the real buffer is (re)built
        self._saved_hidden_encoders, self._real_buffer = state.get("hidden_encoder_states"), None

    def _excluded_save_params(self) -> list[str]:
        # the rollout source is the caller's object (an env, say): not saved, load(path, rollout_source=...) sets it
        excluded = ["actor", "critic", "critic_target", "dynamics", "_real_buffer", "model_buffer", "_termination"]
        return [
            *super()._excluded_save_params(),
            *excluded,
            "_returns_to_go",
            "_pretrained_dynamics",
            "_saved_hidden_encoders",
            "rollout_source",
            "_compiled_update_graphs",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "actor.optimizer", "critic.optimizer", "dynamics", "dynamics.optimizer"]
        if self.ent_coef_optimizer is not None:
            return [*state_dicts, "ent_coef_optimizer"], ["log_ent_coef"]
        return state_dicts, ["ent_coef_tensor"]

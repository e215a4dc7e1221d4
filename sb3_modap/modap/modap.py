"""MoDAP: Model-based Diverse Adaptive Policy learning (Choi et al., IJCAI-24)."""

from __future__ import annotations

import copy
import io
import pathlib
import time
import warnings
from collections import deque
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import minari
import numpy as np
import torch as th
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from stable_baselines3.common import utils
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ProgressBarCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_modap.common.data import (
    DatasetError,
    OfflineData,
    check_spaces,
    d4rl_score,
    default_dataset_id,
    load_offline_data,
    make_env_from_dataset,
    resolve_dataset,
)
from sb3_modap.common.diversity import DiversityRegularizer, MutualInformationRegularizer, make_diversity_regularizer
from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.rollout import SegmentBuffer, model_rollout
from sb3_modap.common.termination import TerminationFn, get_termination_fn
from sb3_modap.common.type_aliases import SegmentSamples
from sb3_modap.modap.policies import MlpGruPolicy, RecurrentActor, RecurrentCritic

SelfMoDAP = TypeVar("SelfMoDAP", bound="MoDAP")


class _NormalizedScoreLogger(Logger):
    """SB3 logger that adds ``eval/normalized_score`` next to ``eval/mean_reward`` whenever an evaluation is dumped."""

    def __init__(self, base: Logger, ref_scores: tuple[float | None, float | None]):
        super().__init__(base.dir, base.output_formats)
        self.level = base.level
        self.ref_scores = ref_scores

    def dump(self, step: int = 0) -> None:
        if "eval/mean_reward" in self.name_to_value and "eval/normalized_score" not in self.name_to_value:
            score = d4rl_score(self.name_to_value["eval/mean_reward"], *self.ref_scores)
            if score is not None:
                self.record("eval/normalized_score", float(score))
        super().dump(step)


def _env_spec(env: GymEnv | str | None) -> EnvSpec | None:
    if env is None or isinstance(env, str):
        return None
    if isinstance(env, VecEnv):
        return env.get_attr("spec")[0]
    return env.spec


def _env_id(env: GymEnv | str | None) -> str | None:
    if env is None:
        return None
    if isinstance(env, str):
        return env
    if isinstance(env, VecEnv):
        specs = env.get_attr("spec")
        return specs[0].id if specs and specs[0] is not None else None
    return env.spec.id if env.spec is not None else None


class MoDAP(OffPolicyAlgorithm):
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
    :param rollout_length: rollout horizon ``k``, also the length of the SAC segments
    :param rollout_batch_size: start states per rollout
    :param rollout_freq: policy gradient steps per iteration (a rollout starts each iteration)
    :param model_retain_iterations: the model buffer holds the segments of this many iterations
    :param real_ratio: fraction of real-data segments in each minibatch
    :param hidden_refresh_freq: recompute the GRU states of the real data every this many iterations
    :param diversity_regularizer: ``"mi"`` (MoDAP), ``None`` (frozen models, MAPLE-style) or a ``DiversityRegularizer``.
        The MI loss scores every elite on every elite's rollouts: its cost grows as
        ``n_models**2 * diversity_batch_size * rollout_length`` ensemble passes per model update step
    :param diversity_coef: ``lambda``, the weight of the diversity loss
    :param diversity_batch_size: dataset start states per diversity-loss evaluation
    :param model_update_steps: ensemble gradient steps per iteration (with a regulariser)
    :param dynamics_batch_size: real transitions per MLE minibatch of the model updates
    :param uncertainty_penalty: MAPLE/MOPO reward penalty coefficient (0 for MoDAP, 0.25 for MAPLE's D4RL default)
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
    :param _init_setup_model: whether to build the networks at creation
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpGruPolicy": MlpGruPolicy}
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
        rollout_batch_size: int = 50_000,
        rollout_freq: int = 1000,
        model_retain_iterations: int = 5,
        real_ratio: float = 0.05,
        hidden_refresh_freq: int = 4,
        diversity_regularizer: str | DiversityRegularizer | None = "mi",
        diversity_coef: float = 1.0,
        diversity_batch_size: int = 1000,
        model_update_steps: int = 50,
        dynamics_batch_size: int = 256,
        uncertainty_penalty: float = 0.0,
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
        _init_setup_model: bool = True,
    ):
        self._check_arguments(n_models, n_init_models, rollout_length, real_ratio, dynamics_kwargs, diversity_coef)
        minari_dataset = None
        if _init_setup_model:
            _check_action_space(env)
            if dataset is None:
                env_id = _env_id(env)
                dataset = default_dataset_id(env_id) if env_id is not None else None
                if dataset is None:
                    raise DatasetError(
                        f"There is no default dataset for env {env_id!r}: pass `dataset=` (a Minari dataset id or "
                        "minari.MinariDataset); `python -m sb3_modap.collect` makes one from any Gymnasium env."
                    )
            minari_dataset = resolve_dataset(dataset)
            if env is None:
                env = make_env_from_dataset(minari_dataset)
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate,
            buffer_size=1,
            learning_starts=0,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            support_multi_env=True,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
        )
        self.ent_coef, self.target_entropy, self.target_update_interval = ent_coef, target_entropy, target_update_interval
        self.log_ent_coef: th.Tensor | None = None
        self.ent_coef_optimizer: th.optim.Adam | None = None
        self.n_models, self.n_init_models = n_models, n_init_models
        self.rollout_length, self.rollout_batch_size, self.rollout_freq = rollout_length, rollout_batch_size, rollout_freq
        self.model_retain_iterations, self.real_ratio, self.hidden_refresh_freq = (
            model_retain_iterations,
            real_ratio,
            hidden_refresh_freq,
        )
        self.diversity_regularizer = make_diversity_regularizer(diversity_regularizer, obs_margin=obs_clip_margin)
        self.diversity_coef, self.diversity_batch_size = diversity_coef, diversity_batch_size
        self.model_update_steps, self.dynamics_batch_size = model_update_steps, dynamics_batch_size
        self.uncertainty_penalty, self.obs_clip_margin = uncertainty_penalty, obs_clip_margin
        self.dynamics_kwargs = dict(dynamics_kwargs or {})
        self.termination_fn = termination_fn
        self._pretrained_dynamics = DynamicsEnsemble.load(dynamics, device="cpu") if isinstance(dynamics, str) else dynamics
        # the spec (kwargs included) picks the termination rule, also after loading without env
        self.env_spec = _env_spec(self.env)
        self.env_id = _env_id(self.env) or _env_id(env)
        self.offline_data: OfflineData | None = None
        self.dataset_id: str | None = None
        self.ref_scores: tuple[float | None, float | None] = (None, None)
        self._iteration = 0
        # the last model update's statistics (also logged under dynamics/)
        self.dynamics_stats: dict[str, float] = {}
        self._last_rollout_step: int | None = None
        if minari_dataset is not None:
            assert self.observation_space is not None and self.action_space is not None
            check_spaces(minari_dataset, self.observation_space, self.action_space)
            data_spec = minari_dataset.env_spec
            if data_spec is not None and self.env_id is not None and data_spec.id != self.env_id:
                warnings.warn(
                    f"Dataset '{minari_dataset.spec.dataset_id}' was collected on {data_spec.id}, the env is {self.env_id}: "
                    "their spaces match, but the dynamics, rewards and reference scores may not."
                )
            self.set_dataset(minari_dataset)
        if _init_setup_model:
            self._setup_model()

    @staticmethod
    def _check_arguments(
        n_models: int,
        n_init_models: int,
        rollout_length: int,
        real_ratio: float,
        dynamics_kwargs: dict[str, Any] | None,
        diversity_coef: float,
    ) -> None:
        if not 0 < n_models <= n_init_models:
            raise ValueError(f"Need 0 < n_models <= n_init_models, got n_models={n_models}, n_init_models={n_init_models}")
        if rollout_length < 1:
            raise ValueError(f"rollout_length must be >= 1, got {rollout_length}")
        if not 0.0 <= real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {real_ratio}")
        if diversity_coef < 0:
            raise ValueError(f"diversity_coef must be >= 0, got {diversity_coef}")
        for key in ("n_models", "n_init_models", "obs_dim", "action_dim", "device"):
            if key in (dynamics_kwargs or {}):
                raise ValueError(f"Pass {key!r} to MoDAP itself, not in dynamics_kwargs")

    # ------------------------------------------------------------------ data
    def set_dataset(self, dataset: str | minari.MinariDataset) -> None:
        """
        Use ``dataset`` for the next ``learn()`` (checked against the model's spaces).

        :param dataset: a Minari dataset id or ``minari.MinariDataset``
        """
        minari_dataset = resolve_dataset(dataset)
        assert self.observation_space is not None and self.action_space is not None
        self.offline_data = load_offline_data(minari_dataset, self.observation_space, self.action_space)
        self.dataset_id = self.offline_data.dataset_id
        self.ref_scores = (self.offline_data.ref_min_score, self.offline_data.ref_max_score)
        self.env_id = self.env_id or self.offline_data.metadata.get("env_id")
        self._real: dict[str, th.Tensor] | None = None

    def normalized_score(self, returns: float | np.ndarray) -> Any:
        """D4RL-normalised score of episode return(s) (``None`` when the dataset has no reference scores)."""
        return d4rl_score(returns, *self.ref_scores)

    def _real_tensors(self) -> dict[str, th.Tensor]:
        """The offline data on the training device, with k-step windows for every start."""
        if getattr(self, "_real", None) is None:
            if self.offline_data is None:
                if self.dataset_id is None:
                    raise DatasetError("This model has no dataset: call model.set_dataset(...) before learn().")
                self.set_dataset(self.dataset_id)
            data = self.offline_data
            assert data is not None
            window_index, window_mask = data.window_indices(np.arange(data.n_transitions), self.rollout_length)
            tensors = {
                "observations": data.observations,
                "next_observations": data.next_observations,
                "actions": data.actions,
                "previous_actions": data.previous_actions,
                "rewards": data.rewards,
                "terminations": data.terminations.astype(np.float32),
                "window_index": window_index,
                "window_mask": window_mask.astype(np.float32),
            }
            real = {name: th.as_tensor(value, device=self.device) for name, value in tensors.items()}
            real["scaled_actions"] = self.policy.scale_action_tensor(real["actions"])
            real["scaled_previous_actions"] = self.policy.scale_action_tensor(real["previous_actions"]) * (
                th.as_tensor(data.step_index > 0, device=self.device).float().unsqueeze(-1)
            )
            self._real = real
            self._refresh_real_hidden()
        assert self._real is not None
        return self._real

    @th.no_grad()
    def _refresh_real_hidden(self) -> None:
        """Run both GRUs over every dataset episode, batched over episodes: the state before each real observation."""
        real, data = self._real, self.offline_data
        assert real is not None and data is not None
        max_len = int(data.episode_lengths.max())
        steps = th.arange(max_len, device=self.device)
        starts = th.as_tensor(data.episode_starts, device=self.device)
        lengths = th.as_tensor(data.episode_lengths, device=self.device)
        hidden_size = self.policy.gru_hidden_size
        out = {name: th.zeros(data.n_transitions, hidden_size, device=self.device) for name in ("actor", "critic")}
        chunk = max(1, 262_144 // max_len)  # episodes per GRU pass, to bound memory
        for first in range(0, data.n_episodes, chunk):
            ep_starts, ep_lengths = starts[first : first + chunk], lengths[first : first + chunk]
            valid = steps.unsqueeze(0) < ep_lengths.unsqueeze(1)  # (chunk, max_len)
            index = (ep_starts.unsqueeze(1) + steps.unsqueeze(0)).clamp(max=data.n_transitions - 1)
            obs, prev = real["observations"][index], real["scaled_previous_actions"][index]
            zeros = th.zeros(len(index), hidden_size, device=self.device)
            for name, encoder in (("actor", self.policy.actor.encoder), ("critic", self.policy.critic.encoder)):
                latent = encoder(obs, prev, zeros)  # (chunk, max_len, hidden)
                before = th.cat([zeros.unsqueeze(1), latent[:, :-1]], dim=1)
                out[name][index[valid]] = before[valid]
        real["actor_hidden"], real["critic_hidden"] = out["actor"], out["critic"]

    def _real_segments(self, starts: th.Tensor) -> SegmentSamples:
        real = self._real_tensors()
        index = real["window_index"][starts]  # (batch, k)
        return SegmentSamples(
            observations=th.cat([real["observations"][index[:, :1]], real["next_observations"][index]], dim=1),
            actions=real["scaled_actions"][index],
            previous_actions=real["scaled_previous_actions"][starts],
            rewards=real["rewards"][index],
            terminations=real["terminations"][index],
            masks=real["window_mask"][starts],
            actor_hidden=real["actor_hidden"][starts],
            critic_hidden=real["critic_hidden"][starts],
        )

    def _random_starts(self, n: int) -> th.Tensor:
        assert self.offline_data is not None
        return th.randint(self.offline_data.n_transitions, (n,), device=self.device)

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        assert self.observation_space is not None and self.action_space is not None
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs
        ).to(self.device)
        self._create_aliases()
        if self.target_entropy == "auto":
            self.target_entropy = -float(np.prod(self.action_space.shape or ()))
        else:
            self.target_entropy = float(self.target_entropy)
        if isinstance(self.ent_coef, str) and self.ent_coef.startswith("auto"):
            init_value = float(self.ent_coef.split("_")[1]) if "_" in self.ent_coef else 1.0
            if init_value <= 0.0:
                raise ValueError("The initial value of ent_coef must be greater than 0")
            self.log_ent_coef = th.log(th.ones(1, device=self.device) * init_value).requires_grad_(True)
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1))
        else:
            self.ent_coef_tensor = th.tensor(float(self.ent_coef), device=self.device)
        self._setup_dynamics()
        self.model_buffer: SegmentBuffer | None = None
        self._termination: TerminationFn = get_termination_fn(
            getattr(self, "env_spec", None) or self.env_id, self.termination_fn
        )

    def _setup_dynamics(self) -> None:
        assert self.observation_space is not None and self.action_space is not None
        obs_dim, action_dim = int(np.prod(self.observation_space.shape or ())), int(np.prod(self.action_space.shape or ()))
        pretrained = getattr(self, "_pretrained_dynamics", None)
        if pretrained is not None:
            if (pretrained.obs_dim, pretrained.action_dim) != (obs_dim, action_dim):
                raise ValueError(
                    f"The given dynamics ensemble models obs_dim={pretrained.obs_dim}, action_dim={pretrained.action_dim}; "
                    f"the env has {obs_dim} and {action_dim}."
                )
            # a copy: model updates must not change the caller's ensemble (the paper reuses one across seeds)
            self.dynamics = copy.deepcopy(pretrained).to(self.device)
            self._pretrained_dynamics = None
            kwargs = self.dynamics._constructor_kwargs()
            if (self.n_models, self.n_init_models) != (kwargs["n_models"], kwargs["n_init_models"]) or self.dynamics_kwargs:
                warnings.warn(
                    f"The given dynamics ensemble sets the models: {kwargs['n_models']} elites of {kwargs['n_init_models']}"
                    f" (n_models={self.n_models}, n_init_models={self.n_init_models} and dynamics_kwargs are ignored)."
                )
            self.n_models, self.n_init_models = kwargs.pop("n_models"), kwargs.pop("n_init_models")
            kwargs.pop("obs_dim"), kwargs.pop("action_dim")
            self.dynamics_kwargs = kwargs
        else:
            self.dynamics = DynamicsEnsemble(
                obs_dim,
                action_dim,
                n_init_models=self.n_init_models,
                n_models=self.n_models,
                device=self.device,
                **self.dynamics_kwargs,
            )

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target

    # ------------------------------------------------------------------ training
    def _ent_coef(self, log_prob: th.Tensor, mask: th.Tensor) -> tuple[th.Tensor, float | None]:
        if self.ent_coef_optimizer is None or self.log_ent_coef is None:
            return self.ent_coef_tensor, None
        ent_coef = th.exp(self.log_ent_coef.detach())
        assert isinstance(self.target_entropy, float)
        loss = -(self.log_ent_coef * _masked_mean((log_prob + self.target_entropy).detach(), mask))
        self.ent_coef_optimizer.zero_grad()
        loss.backward()
        self.ent_coef_optimizer.step()
        return ent_coef, loss.item()

    def _sample_batch(self, batch_size: int) -> SegmentSamples:
        n_real = (
            batch_size if self.model_buffer is None or len(self.model_buffer) == 0 else round(self.real_ratio * batch_size)
        )
        parts = []
        if n_real > 0:
            parts.append(self._real_segments(self._random_starts(n_real)))
        if n_real < batch_size:
            assert self.model_buffer is not None
            parts.append(self.model_buffer.sample(batch_size - n_real))
        if len(parts) == 1:
            return parts[0]
        return SegmentSamples(*(th.cat(fields, dim=0) for fields in zip(*parts)))

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """
        SAC updates on minibatches of k-step segments, the GRUs unrolled from each segment's start state.

        :param gradient_steps: number of gradient steps
        :param batch_size: segments per minibatch
        """
        self.policy.set_training_mode(True)
        optimizers: list[th.optim.Optimizer] = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        # with terminations a return can stop anywhere between 0 and the infinite-horizon bounds
        q_low = min(float(self.dynamics.reward_low), 0.0) / (1.0 - self.gamma)
        q_high = max(float(self.dynamics.reward_high), 0.0) / (1.0 - self.gamma)
        stats: dict[str, list[float]] = {"actor_loss": [], "critic_loss": [], "ent_coef": [], "ent_coef_loss": []}
        for _ in range(gradient_steps):
            batch = self._sample_batch(batch_size)
            # GRU inputs at each step: [s_t, a_{t-1}], t = 0..k
            previous = th.cat([batch.previous_actions.unsqueeze(1), batch.actions], dim=1)
            actor_latent = self.actor.encoder(batch.observations, previous, batch.actor_hidden)  # (B, k + 1, H)
            critic_latent = self.critic.encoder(batch.observations, previous, batch.critic_hidden)
            obs, next_obs, mask = batch.observations[:, :-1], batch.observations[:, 1:], batch.masks

            actions_pi, log_prob = self.actor.action_log_prob(obs, actor_latent[:, :-1])  # (B, k, A), (B, k)
            ent_coef, ent_coef_loss = self._ent_coef(log_prob, mask)

            with th.no_grad():
                next_actions, next_log_prob = self.actor.action_log_prob(next_obs, actor_latent[:, 1:])
                target_latent = self.critic_target.encoder(batch.observations, previous, batch.critic_hidden)[:, 1:]
                next_q = self.critic_target(next_obs, target_latent, next_actions).min(dim=0).values
                next_q = next_q - ent_coef * next_log_prob
                target_q = batch.rewards + (1.0 - batch.terminations) * self.gamma * next_q
                target_q = target_q.clamp(q_low, q_high)

            current_q = self.critic(obs, critic_latent[:, :-1], batch.actions)  # (n_critics, B, k)
            critic_loss = 0.5 * sum(_masked_mean((q - target_q) ** 2, mask) for q in current_q)
            assert isinstance(critic_loss, th.Tensor)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            q_pi = self.critic(obs, critic_latent[:, :-1].detach(), actions_pi).min(dim=0).values
            actor_loss = _masked_mean(ent_coef * log_prob - q_pi, mask)
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            self._n_updates += 1
            if self._n_updates % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            stats["actor_loss"].append(actor_loss.item())
            stats["critic_loss"].append(critic_loss.item())
            stats["ent_coef"].append(ent_coef.item())
            if ent_coef_loss is not None:
                stats["ent_coef_loss"].append(ent_coef_loss)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for name, values in stats.items():
            if values:
                self.logger.record(f"train/{name}", float(np.mean(values)))

    def _generate_rollouts(self) -> None:
        """One iteration's model rollouts into the segment buffer."""
        if self.model_buffer is None:
            self.model_buffer = SegmentBuffer(
                self.rollout_batch_size * self.model_retain_iterations,
                self.rollout_length,
                self.dynamics.obs_dim,
                self.dynamics.action_dim,
                self.policy.gru_hidden_size,
                self.device,
            )
        self.policy.set_training_mode(False)
        segments, stats = model_rollout(
            self.policy,
            self.dynamics,
            self._real_segments(self._random_starts(self.rollout_batch_size)),
            self.rollout_length,
            self._termination,
            obs_margin=self.obs_clip_margin,
            uncertainty_penalty=self.uncertainty_penalty,
        )
        self.model_buffer.add(segments)
        for name, value in stats.items():
            self.logger.record(f"rollout/{name}", value)

    def _update_dynamics(self) -> None:
        """The model update of an iteration: ``L_MLE + diversity_coef * L_div`` on the elites (none without a regulariser)."""
        real = self._real_tensors()
        # load(path, diversity_regularizer="mi") (rl_zoo3's -i) sets the attribute to a str
        regularizer = self.diversity_regularizer = make_diversity_regularizer(
            self.diversity_regularizer, obs_margin=self.obs_clip_margin
        )
        if regularizer is None or self.model_update_steps == 0:
            # frozen models: measure what the MI objective would see, for comparison with MoDAP runs
            with th.no_grad():
                _, stats = MutualInformationRegularizer(self.rollout_length, obs_margin=self.obs_clip_margin).loss(
                    self.dynamics,
                    self.policy,
                    self._real_segments(self._random_starts(self.diversity_batch_size)),
                    self._termination,
                )
                mle = self._mle_loss(real)
            self.dynamics_stats = {"mle_loss": mle.item() / self.dynamics.n_models, **stats}
            for key, value in self.dynamics_stats.items():
                self.logger.record(f"dynamics/{key}", value)
            return
        self.policy.set_training_mode(False)
        self.dynamics.train()
        mle_losses, div_stats = [], []
        for _ in range(self.model_update_steps):
            mle = self._mle_loss(real)
            div_loss, stats = regularizer.loss(
                self.dynamics,
                self.policy,
                self._real_segments(self._random_starts(self.diversity_batch_size)),
                self._termination,
            )
            # both losses summed over the elites: each model minimises its own L_MLE + lambda * L_div
            loss = mle + self.diversity_coef * self.dynamics.n_models * div_loss
            self.dynamics.optimizer.zero_grad()
            loss.backward()
            self.dynamics.optimizer.step()
            mle_losses.append(mle.item() / self.dynamics.n_models)
            div_stats.append(stats)
        self.dynamics.eval()
        self.dynamics_stats = {"mle_loss": float(np.mean(mle_losses))}
        self.dynamics_stats.update({key: float(np.mean([s[key] for s in div_stats])) for key in div_stats[-1]})
        for key, value in self.dynamics_stats.items():
            self.logger.record(f"dynamics/{key}", value)

    def _mle_loss(self, real: dict[str, th.Tensor]) -> th.Tensor:
        idx = self._random_starts(self.dynamics_batch_size)
        return self.dynamics.nll_loss(
            real["observations"][idx], real["actions"][idx], real["next_observations"][idx], real["rewards"][idx], "elites"
        )

    def pretrain_dynamics(self, progress_bar: bool = False) -> dict[str, Any]:
        """
        Train the ensemble on the dataset and select the elites (``learn()`` does it first when needed).

        :param progress_bar: show a progress bar over epochs
        :return: the fit summary (epochs, holdout MSE per member, elite indices)
        """
        self._real_tensors()
        assert self.offline_data is not None
        summary = self.dynamics.fit(
            self.offline_data, logger=None, progress_bar=progress_bar, seed=self.seed, verbose=self.verbose
        )
        if self.verbose >= 1:
            print(f"Dynamics ensemble trained in {summary['epochs']} epochs; elites {summary['elite_indices'].tolist()}")
        return summary

    def learn(
        self: SelfMoDAP,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "MoDAP",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMoDAP:
        """
        Offline training: ``total_timesteps`` policy gradient steps (no environment step is taken).

        :param total_timesteps: number of policy gradient steps
        :param callback: callback(s) called after every gradient step (``EvalCallback``, ``CheckpointCallback``, ...)
        :param log_interval: dump the logs every this many gradient steps
        :param tb_log_name: the name of the run for tensorboard
        :param reset_num_timesteps: whether to reset the step counter
        :param progress_bar: display a progress bar (tqdm and rich)
        :return: the trained model
        """
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        self._real_tensors()
        if not self.dynamics.is_fitted:
            self.pretrain_dynamics(progress_bar=progress_bar)
        callback.on_training_start(locals(), globals())
        start_time, start_updates = time.time(), self._n_updates
        while self.num_timesteps < total_timesteps:
            if self._last_rollout_step is None or self.num_timesteps - self._last_rollout_step >= self.rollout_freq:
                if self._last_rollout_step is not None:
                    self._update_dynamics()
                self._iteration += 1
                if self._iteration % self.hidden_refresh_freq == 0:
                    self._refresh_real_hidden()
                self._generate_rollouts()
                self._last_rollout_step = self.num_timesteps
            self.train(gradient_steps=1, batch_size=self.batch_size)
            self.num_timesteps += 1
            callback.update_locals(locals())
            if not callback.on_step():
                break
            if log_interval > 0 and self.num_timesteps % log_interval == 0:
                self._dump_logs_offline(start_time, start_updates)
        callback.on_training_end()
        return self

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        # offline: no env reset, so that a model loaded without env keeps training
        self.start_time = time.time_ns()
        if self.ep_info_buffer is None or reset_num_timesteps:
            self.ep_info_buffer = deque(maxlen=self._stats_window_size)
            self.ep_success_buffer = deque(maxlen=self._stats_window_size)
        if reset_num_timesteps:
            self.num_timesteps = 0
            self._episode_num = 0
            self._last_rollout_step = None
        else:
            total_timesteps += self.num_timesteps
        self._total_timesteps = total_timesteps
        self._num_timesteps_at_start = self.num_timesteps
        if not self._custom_logger:
            self._logger = utils.configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
        if not isinstance(self._logger, _NormalizedScoreLogger):
            self._logger = _NormalizedScoreLogger(self._logger, self.ref_scores)
        callback = self._init_callback(callback, progress_bar=False)
        if progress_bar:
            callback = CallbackList([callback, _GradientStepProgressBar()])
            callback.init_callback(self)
        return total_timesteps, callback

    def _dump_logs_offline(self, start_time: float, start_updates: int) -> None:
        elapsed = max(time.time() - start_time, 1e-8)
        self.logger.record("time/iterations", self._iteration)
        self.logger.record("time/updates_per_second", int((self._n_updates - start_updates) / elapsed))
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)

    # ------------------------------------------------------------------ save / load
    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMoDAP],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfMoDAP:
        """
        Load a model saved with :meth:`save` (SB3's ``load``); the dataset is not loaded until the next ``learn()``.

        :param path: the zip file
        :param env: the environment (optional: prediction and evaluation work without it)
        :param device: the device to load onto
        :param custom_objects: objects replacing saved ones, as in SB3
        :param print_system_info: print the system info of the saving and loading machines
        :param force_reset: reset the env before training (SB3)
        :param kwargs: attributes to set on the loaded model, as in SB3; ``dataset=`` (an id or a ``MinariDataset``)
            replaces the saved dataset for further training
        :return: the model
        """
        dataset = kwargs.pop("dataset", None)
        try:
            model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        except FileNotFoundError:
            raise
        except Exception as exc:
            raise ValueError(
                f"Could not load a MoDAP model from {path!r}: {exc}. Is it a zip written by MoDAP.save()?"
            ) from exc
        if isinstance(dataset, minari.MinariDataset):
            model.set_dataset(dataset)
        elif dataset is not None:
            # an id is resolved at the next learn(): loading touches no data
            model.dataset_id, model.offline_data, model._real = dataset, None, None
        return model

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "actor",
            "critic",
            "critic_target",
            "dynamics",
            "offline_data",
            "model_buffer",
            "_real",
            "_termination",
            "_pretrained_dynamics",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "actor.optimizer", "critic.optimizer", "dynamics", "dynamics.optimizer"]
        if self.ent_coef_optimizer is not None:
            state_dicts.append("ent_coef_optimizer")
            return state_dicts, ["log_ent_coef"]
        return state_dicts, ["ent_coef_tensor"]


class _GradientStepProgressBar(ProgressBarCallback):
    """Progress over gradient steps: one per call, whatever the env (possibly none)."""

    def _on_step(self) -> bool:
        self.pbar.update(1)
        return True


def _masked_mean(values: th.Tensor, mask: th.Tensor) -> th.Tensor:
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def _check_action_space(env: GymEnv | str | None) -> None:
    if env is None:
        return
    if isinstance(env, VecNormalize) and env.norm_obs:
        raise ValueError(
            "The env normalises observations (VecNormalize with norm_obs=True) but the dataset holds raw ones: "
            "the policy would act on observations it never saw. Use VecNormalize(..., norm_obs=False) or no VecNormalize."
        )
    if isinstance(env, str):
        try:
            space = gym.spec(env).make().action_space
        except Exception as exc:
            raise ValueError(f"Could not make env {env!r}: {exc}") from exc
    else:
        space = env.action_space
    if not isinstance(space, spaces.Box):
        raise ValueError(
            f"MoDAP needs a continuous (Box) action space, the env has {space}. "
            "Discrete actions are not supported: use a continuous-control env."
        )

"""Recurrent (GRU) SAC policy of MoDAP."""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator, Mapping
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy, ContinuousCritic
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import Actor
from torch import nn

# how far inside [-1, 1] the data's actions are clipped before their likelihood (atanh(1 - 1e-3) = 3.8)
SATURATION_MARGIN = 1e-3


def _fused_adam_supported() -> bool:
    """Whether this torch has Adam's fused step for both the CPU and CUDA (the CPU's came with torch 2.4)."""
    try:
        from torch.utils._foreach_utils import _get_fused_kernels_supported_devices
    except ImportError:  # a private helper of torch's: without it, the per-tensor loop
        return False
    return {"cpu", "cuda"} <= set(_get_fused_kernels_supported_devices())


class GruEncoder(nn.Module):
    """
    Encodes the history into ``z_t = GRU([s_t, a_{t-1}], z_{t-1})``, with ``z_{-1} = 0`` and ``a_{-1} = 0``.

    :param obs_dim: observation size
    :param action_dim: action size
    :param hidden_size: GRU hidden size
    """

    def __init__(self, obs_dim: int, action_dim: int, hidden_size: int):
        super().__init__()
        self.hidden_size = hidden_size
        self.gru = nn.GRU(obs_dim + action_dim, hidden_size, batch_first=True)

    def forward(self, observations: th.Tensor, previous_actions: th.Tensor, hidden: th.Tensor) -> th.Tensor:
        """
        :param observations: ``(batch, length, obs_dim)``
        :param previous_actions: ``(batch, length, action_dim)``, the action before each observation
        :param hidden: ``(batch, hidden_size)``, the state before the first observation
        :return: ``(batch, length, hidden_size)``, the state after each observation
        """
        return self.unroll(self.inputs(observations, previous_actions), hidden)

    @staticmethod
    def inputs(observations: th.Tensor, previous_actions: th.Tensor) -> th.Tensor:
        """The GRU's input ``[s_t, a_{t-1}]``: computed once when several encoders read the same history."""
        return th.cat([observations, previous_actions], dim=-1)

    def unroll(self, inputs: th.Tensor, hidden: th.Tensor) -> th.Tensor:
        """:meth:`forward` on inputs made by :meth:`inputs`: ``(batch, length, obs_dim + action_dim)``."""
        out, _ = self.gru(inputs, hidden.unsqueeze(0).contiguous())
        return out

    def step(self, observation: th.Tensor, previous_action: th.Tensor, hidden: th.Tensor) -> th.Tensor:
        """One step: ``(batch, obs_dim), (batch, action_dim), (batch, hidden) -> (batch, hidden)``."""
        return self(observation.unsqueeze(1), previous_action.unsqueeze(1), hidden)[:, 0]


def _augmented_space(observation_space: spaces.Box, hidden_size: int) -> spaces.Box:
    dim = int(np.prod(observation_space.shape)) + hidden_size
    return spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)


class RecurrentActor(nn.Module):
    """
    Adaptive actor ``pi(a | s_t, z_t)``: a GRU history encoder followed by SB3's tanh-Gaussian SAC ``Actor``.

    :param encoder: the GRU encoder
    :param actor: SB3 SAC actor acting on ``[s_t, z_t]``
    """

    optimizer: th.optim.Optimizer
    encoder: GruEncoder
    actor: Actor

    def __init__(self, encoder: GruEncoder, actor: Actor):
        super().__init__()
        self.encoder = encoder
        self.actor = actor

    def action_log_prob(self, observations: th.Tensor, latent: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Sampled squashed actions and their log-probabilities for states ``s`` with history encodings ``z``."""
        flat_obs, flat_latent = observations.reshape(-1, observations.shape[-1]), latent.reshape(-1, latent.shape[-1])
        actions, log_prob = self.actor.action_log_prob(th.cat([flat_obs, flat_latent], dim=-1))
        return actions.reshape(*observations.shape[:-1], -1), log_prob.reshape(observations.shape[:-1])

    def log_likelihood(self, observations: th.Tensor, latent: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """
        Log-probability of given squashed actions (the data's, in ``[-1, 1]``) under the actor's tanh-Gaussian.

        The actions are first clipped to ``±(1 - 1e-3)``: at a saturated action (common in data of a SAC behaviour
        policy) the inverse tanh is unbounded, and its likelihood would pull the mean and the std without limit.

        :param observations: ``(*batch, obs_dim)``
        :param latent: ``(*batch, hidden_size)``, the history encodings
        :param actions: ``(*batch, action_dim)``
        :return: ``(*batch,)``
        """
        flat = th.cat([observations.reshape(-1, observations.shape[-1]), latent.reshape(-1, latent.shape[-1])], dim=-1)
        mean_actions, log_std, kwargs = self.actor.get_action_dist_params(flat)
        distribution = self.actor.action_dist.proba_distribution(mean_actions, log_std, **kwargs)
        inside = actions.reshape(-1, actions.shape[-1]).clamp(-1.0 + SATURATION_MARGIN, 1.0 - SATURATION_MARGIN)
        return distribution.log_prob(inside).reshape(observations.shape[:-1])

    def forget_last_distribution(self) -> None:
        """Drop the distribution SB3's action distribution keeps from its last call: after an update it holds that
        update's autograd graph, which keeps the graph's memory alive and makes ``copy.deepcopy`` of the model fail."""
        for name in ("distribution", "gaussian_actions"):  # what SB3's tanh-Gaussian keeps
            if hasattr(self.actor.action_dist, name):
                setattr(self.actor.action_dist, name, None)

    def __getstate__(self) -> dict[str, Any]:
        # a copy or pickle never carries the last call's graph, whoever made that call (SB3 keeps it as a cache)
        self.forget_last_distribution()
        return super().__getstate__()

    def act(self, observations: th.Tensor, latent: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self.actor(th.cat([observations, latent], dim=-1), deterministic=deterministic)

    def step(
        self, observation: th.Tensor, previous_action: th.Tensor, hidden: th.Tensor, deterministic: bool = False
    ) -> tuple[th.Tensor, th.Tensor]:
        """Update the history with ``s_t`` and act: returns ``(a_t, z_t)``, ``a_t`` in ``[-1, 1]``."""
        latent = self.encoder.step(observation, previous_action, hidden)
        return self.act(observation, latent, deterministic), latent


class RecurrentCritic(nn.Module):
    """
    Twin critics ``Q_i(s_t, a_t, z_t)`` sharing one GRU history encoder of their own (not the actor's).

    :param encoder: the GRU encoder
    :param critic: SB3 ``ContinuousCritic`` acting on ``[s_t, z_t]`` and the action
    """

    optimizer: th.optim.Optimizer
    encoder: GruEncoder
    critic: ContinuousCritic

    def __init__(self, encoder: GruEncoder, critic: ContinuousCritic):
        super().__init__()
        self.encoder = encoder
        self.critic = critic

    def forward(self, observations: th.Tensor, latent: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q-values of every critic: ``(n_critics, *batch_shape)``."""
        batch_shape = observations.shape[:-1]
        # one concatenation: SB3's ContinuousCritic.forward would add a second one of the features with the actions
        q_input = th.cat([observations, latent, actions], dim=-1)
        q_input = q_input.reshape(-1, q_input.shape[-1])
        return th.stack([q_net(q_input).reshape(batch_shape) for q_net in self.critic.q_networks])


class MlpGruPolicy(BasePolicy):
    """
    Recurrent SAC policy of MoDAP: GRU history encoders (separate for the actor and the critics), a tanh-Gaussian
    actor ``pi(a | s_t, z_t)``, twin critics ``Q(s_t, a_t, z_t)`` and their targets.

    ``predict`` works like sb3-contrib's recurrent policies; its ``state`` is ``(hidden, previous_action)``, with
    ``hidden`` shaped ``(1, n_envs, gru_hidden_size)`` and ``previous_action`` ``(n_envs, action_dim)`` (squashed).

    :param observation_space: observation space (flat Box)
    :param action_space: action space (Box)
    :param lr_schedule: learning rate schedule
    :param net_arch: hidden layers of the actor and critic MLPs (a list, or a dict with ``pi`` and ``qf``); ``None``:
        ``DEFAULTS_FOR_NONE["net_arch"]``, ``[256, 256]``
    :param activation_fn: activation of the MLPs
    :param gru_hidden_size: size of the GRU hidden state ``z``
    :param log_std_init: initial log-std of the actor
    :param clip_mean: clip the Gaussian mean of the actor (SB3 SAC's default)
    :param n_critics: number of critics
    :param optimizer_class: optimizer of the actor and the critics
    :param optimizer_kwargs: its keyword arguments, except the learning rate. Adam and AdamW take their fused step
        unless these set ``fused`` or ``foreach`` (``dict(fused=False)``: the per-tensor loop) or torch has no fused
        step for both the CPU and CUDA. A zip keeps the step it was saved with: its optimiser's parameter groups
        carry it (zips of 0.1.0 and 0.2.0 train on with the loop)
    :param keep_actor_average: keep ``actor_average``, an average of the actor's weights that :meth:`predict` acts
        with (the algorithm updates it, :meth:`set_actor_average`; rollouts and the losses use ``actor``)
    """

    # what an argument left at ``None`` stands for (the benchmark names jobs by it, so a change renames them)
    DEFAULTS_FOR_NONE: ClassVar[dict[str, Any]] = {"net_arch": [256, 256]}

    actor: RecurrentActor
    actor_average: RecurrentActor | None
    critic: RecurrentCritic
    critic_target: RecurrentCritic

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        gru_hidden_size: int = 128,
        log_std_init: float = -3.0,
        clip_mean: float = 2.0,
        n_critics: int = 2,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        keep_actor_average: bool = False,
    ):
        optimizer_kwargs = dict(optimizer_kwargs or {})
        if optimizer_class in (th.optim.Adam, th.optim.AdamW) and not {"fused", "foreach"} & set(optimizer_kwargs):
            # Adam's fused step: 1.04-1.07x the update rate of its per-tensor loop at the `cpu` protocol's sizes
            # (benchmarks/update_profile.py), where torch has it for the CPU and CUDA (2.4 on)
            optimizer_kwargs["fused"] = _fused_adam_supported()
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class=FlattenExtractor,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=False,
        )
        if net_arch is None:
            net_arch = copy.deepcopy(self.DEFAULTS_FOR_NONE["net_arch"])
        self.net_arch = net_arch
        actor_arch, critic_arch = (net_arch["pi"], net_arch["qf"]) if isinstance(net_arch, dict) else (net_arch, net_arch)
        self.activation_fn = activation_fn
        self.gru_hidden_size = gru_hidden_size
        self.log_std_init, self.clip_mean, self.n_critics = log_std_init, clip_mean, n_critics
        self.obs_dim = int(np.prod(observation_space.shape))
        self.action_dim = int(np.prod(action_space.shape))
        self._actor_arch, self._critic_arch = actor_arch, critic_arch
        self._build(lr_schedule)
        self._acting_with_trained_actor = False
        self.set_actor_average(keep_actor_average)

    def _encoder(self) -> GruEncoder:
        return GruEncoder(self.obs_dim, self.action_dim, self.gru_hidden_size)

    def make_actor(self) -> RecurrentActor:
        space = _augmented_space(self.observation_space, self.gru_hidden_size)  # type: ignore[arg-type]
        actor = Actor(
            space,
            self.action_space,  # type: ignore[arg-type]
            net_arch=self._actor_arch,
            features_extractor=FlattenExtractor(space),
            features_dim=space.shape[0],
            activation_fn=self.activation_fn,
            log_std_init=self.log_std_init,
            clip_mean=self.clip_mean,
            normalize_images=False,
        )
        return RecurrentActor(self._encoder(), actor).to(self.device)

    def make_critic(self) -> RecurrentCritic:
        space = _augmented_space(self.observation_space, self.gru_hidden_size)  # type: ignore[arg-type]
        critic = ContinuousCritic(
            space,
            self.action_space,  # type: ignore[arg-type]
            net_arch=self._critic_arch,
            features_extractor=FlattenExtractor(space),
            features_dim=space.shape[0],
            activation_fn=self.activation_fn,
            normalize_images=False,
            n_critics=self.n_critics,
            share_features_extractor=False,
        )
        return RecurrentCritic(self._encoder(), critic).to(self.device)

    def _build(self, lr_schedule: Schedule) -> None:
        kwargs = self.optimizer_kwargs
        self.actor = self.make_actor()
        self.actor.optimizer = self.optimizer_class(self.actor.parameters(), lr=lr_schedule(1), **kwargs)  # type: ignore[call-arg]
        self.critic = self.make_critic()
        self.critic_target = self.make_critic()
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.critic.optimizer = self.optimizer_class(self.critic.parameters(), lr=lr_schedule(1), **kwargs)  # type: ignore[call-arg]
        self.critic_target.train(False)

    def set_actor_average(self, keep: bool) -> None:
        """
        Keep an averaged actor (a copy of the trained actor when there is none yet) or drop it.

        :param keep: whether :meth:`predict` acts with an averaged actor
        """
        if not keep:
            self.actor_average = None
        elif getattr(self, "actor_average", None) is None:
            # a copy, not a new actor: drawing new weights would move the random streams
            self.actor_average = copy.deepcopy(self.actor).requires_grad_(False).train(False)
            del self.actor_average.optimizer

    @property
    def acting_actor(self) -> RecurrentActor:
        """The actor :meth:`predict` acts with: the averaged one if kept, else the trained one."""
        if self.actor_average is None or self._acting_with_trained_actor:
            return self.actor
        return self.actor_average

    @contextlib.contextmanager
    def trained_actor_acting(self) -> Iterator[None]:
        """Within it, :meth:`predict` acts with the trained actor, also when an averaged one is kept (to compare them)."""
        previous, self._acting_with_trained_actor = self._acting_with_trained_actor, True
        try:
            yield
        finally:
            self._acting_with_trained_actor = previous

    def load_state_dict(self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False) -> Any:
        # an averaged actor kept where the saved policy had none (saved before it existed, or without it) starts from
        # the loaded actor, as it does at construction; a saved one not kept is dropped (acting with the trained actor)
        saved_average = any(key.startswith("actor_average.") for key in state_dict)
        if self.actor_average is not None and not saved_average:
            actor = {key.removeprefix("actor."): value for key, value in state_dict.items() if key.startswith("actor.")}
            state_dict = {**state_dict, **{f"actor_average.{key}": value for key, value in actor.items()}}
        elif self.actor_average is None and saved_average:
            state_dict = {key: value for key, value in state_dict.items() if not key.startswith("actor_average.")}
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                gru_hidden_size=self.gru_hidden_size,
                log_std_init=self.log_std_init,
                clip_mean=self.clip_mean,
                n_critics=self.n_critics,
                lr_schedule=self._dummy_schedule,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                keep_actor_average=self.actor_average is not None,
            )
        )
        for key in ("features_extractor_class", "features_extractor_kwargs", "normalize_images", "squash_output"):
            data.pop(key, None)
        return data

    def set_training_mode(self, mode: bool) -> None:
        self.actor.train(mode)
        self.critic.train(mode)
        self.training = mode

    # ------------------------------------------------------------------ action scaling in torch
    def scale_action_tensor(self, action: th.Tensor) -> th.Tensor:
        """From the env's units to ``[-1, 1]`` (clipped: dataset actions may sit on or past the bounds)."""
        low, high = self._bounds(action)
        return (2.0 * (action - low) / (high - low) - 1.0).clamp(-1.0, 1.0)

    def unscale_action_tensor(self, scaled_action: th.Tensor) -> th.Tensor:
        """From ``[-1, 1]`` to the env's units."""
        low, high = self._bounds(scaled_action)
        return low + 0.5 * (scaled_action + 1.0) * (high - low)

    def _bounds(self, like: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        # cached per device and dtype: the rollouts and the MI loss unscale every step (a copy to the GPU each time)
        cache: dict[tuple[th.device, th.dtype], tuple[th.Tensor, th.Tensor]] = self.__dict__.setdefault("_bounds_cache", {})
        key = (like.device, like.dtype)
        if key not in cache:
            assert isinstance(self.action_space, spaces.Box)
            cache[key] = (
                th.as_tensor(self.action_space.low, device=like.device, dtype=like.dtype).reshape(-1),
                th.as_tensor(self.action_space.high, device=like.device, dtype=like.dtype).reshape(-1),
            )
        return cache[key]

    # ------------------------------------------------------------------ acting
    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """Act from a zero history (each call a new episode); use :meth:`predict` with ``state`` to carry it."""
        obs = th.as_tensor(observation).float().reshape(-1, self.obs_dim)
        hidden = th.zeros(len(obs), self.gru_hidden_size, device=obs.device)
        previous = th.zeros(len(obs), self.action_dim, device=obs.device)
        return self.acting_actor.step(obs, previous, hidden, deterministic)[0]

    def initial_state(self, n_envs: int) -> tuple[np.ndarray, np.ndarray]:
        """The state at an episode start: zero history and zero previous action."""
        return (
            np.zeros((1, n_envs, self.gru_hidden_size), dtype=np.float32),
            np.zeros((n_envs, self.action_dim), dtype=np.float32),
        )

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """
        Action from an observation and the recurrent state, as in sb3-contrib's recurrent policies.

        :param observation: one observation, or a batch of them (one per env of a VecEnv)
        :param state: ``(hidden, previous_action)`` returned by the last call, ``None`` at the start
        :param episode_start: whether each observation starts a new episode (its state is reset)
        :param deterministic: the mean action instead of a sample
        :return: the action(s) in the env's units and the next state
        """
        self.set_training_mode(False)
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        obs_tensor = obs_tensor.float().reshape(-1, self.obs_dim)  # type: ignore[union-attr]
        n_envs = obs_tensor.shape[0]
        if state is None:
            state = self.initial_state(n_envs)
        if episode_start is None:
            episode_start = np.zeros(n_envs, dtype=bool)
        hidden_np, previous_np = state[0], state[1]
        if hidden_np.shape != (1, n_envs, self.gru_hidden_size) or previous_np.shape != (n_envs, self.action_dim):
            raise ValueError(
                f"state must be (hidden (1, {n_envs}, {self.gru_hidden_size}), previous_action ({n_envs}, {self.action_dim})) "
                f"as returned by predict, got shapes {hidden_np.shape} and {previous_np.shape}"
            )
        with th.no_grad():
            keep = 1.0 - th.as_tensor(np.asarray(episode_start, dtype=np.float32).reshape(n_envs, 1), device=self.device)
            hidden = th.as_tensor(hidden_np[0], dtype=th.float32, device=self.device) * keep
            previous = th.as_tensor(previous_np, dtype=th.float32, device=self.device) * keep
            scaled_action, hidden = self.acting_actor.step(obs_tensor, previous, hidden, deterministic)
        scaled = scaled_action.cpu().numpy()
        next_state = (hidden.cpu().numpy()[None], scaled.astype(np.float32))
        actions = self.unscale_action(scaled).reshape((-1, *(self.action_space.shape or ())))
        if not vectorized_env:
            actions = actions.squeeze(axis=0)
        return actions, next_state

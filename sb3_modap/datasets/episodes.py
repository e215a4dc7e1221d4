"""Run a policy (or uniform random actions) for env episodes; cut an SB3 replay buffer into episodes."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from minari.data_collector import EpisodeBuffer
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from tqdm.auto import tqdm

__all__ = ["evaluate_returns", "make_env", "replay_buffer_episodes", "run_episodes"]


def make_env(env_id: str) -> gym.Env:
    """
    :param env_id: Gymnasium env id
    :return: ``gymnasium.make(env_id)``, raising a ``ValueError`` that names the id when it cannot be made
    """
    try:
        return gym.make(env_id)
    except gym.error.Error as exc:
        raise ValueError(f"Cannot make the Gymnasium env {env_id!r}: {exc}") from exc


class _Actor:
    """Chooses actions from uniform noise or a model's ``predict``, keeping a recurrent state across steps."""

    def __init__(self, policy: BaseAlgorithm | BasePolicy | None, action_space: spaces.Space, deterministic: bool) -> None:
        self.policy = policy
        self.action_space = action_space
        self.deterministic = deterministic
        self.reset()

    def reset(self) -> None:
        self.state: Any = None
        self.episode_start = np.ones((1,), dtype=bool)

    def __call__(self, observation: Any) -> Any:
        if self.policy is None:
            return self.action_space.sample()
        action, self.state = self.policy.predict(
            observation, state=self.state, episode_start=self.episode_start, deterministic=self.deterministic
        )
        self.episode_start = np.zeros((1,), dtype=bool)
        return action


def _stack(items: list) -> Any:
    if isinstance(items[0], dict):
        return {key: _stack([item[key] for item in items]) for key in items[0]}
    if isinstance(items[0], tuple):
        return tuple(_stack([item[i] for item in items]) for i in range(len(items[0])))
    return np.asarray(items)


def _check_policy_spaces(policy: BaseAlgorithm | BasePolicy, env: gym.Env) -> None:
    for name in ("observation_space", "action_space"):
        policy_space, env_space = getattr(policy, name, None), getattr(env, name)
        if policy_space is not None and getattr(policy_space, "shape", None) != getattr(env_space, "shape", None):
            raise ValueError(f"The policy's {name} {policy_space} does not match the env's {env_space}")


def run_episodes(
    env: gym.Env,
    policy: BaseAlgorithm | BasePolicy | None,
    n_steps: int | None = None,
    n_episodes: int | None = None,
    *,
    deterministic: bool = False,
    seed: int = 0,
    first_episode: int = 0,
    progress_bar: bool = False,
    desc: str | None = None,
) -> tuple[list[EpisodeBuffer], bool]:
    """
    Step ``env`` until ``n_steps`` transitions or ``n_episodes`` episodes, whichever comes first.

    Episode ``i`` resets with seed ``seed + first_episode + i``; the action space is seeded with ``seed``.

    :param env: environment to run in
    :param policy: model or policy with SB3's ``predict`` (recurrent ones included); ``None`` for uniform random actions
    :param n_steps: step budget; ``None`` for episodes only
    :param n_episodes: episode budget; ``None`` for steps only
    :param deterministic: use the policy's deterministic actions
    :param seed: reset seed of the first episode, and seed of the action space
    :param first_episode: index of the first episode, to continue the reset seeds of an earlier run
    :param progress_bar: show a progress bar
    :param desc: the progress bar's label
    :return: the episodes, and whether the last one was cut by the step budget (it is then marked truncated)
    """
    if n_steps is None and n_episodes is None:
        raise ValueError("Give n_steps or n_episodes")
    if (n_steps is not None and n_steps < 1) or (n_episodes is not None and n_episodes < 1):
        raise ValueError(f"Nothing to collect: n_steps={n_steps}, n_episodes={n_episodes}")
    if policy is not None:
        _check_policy_spaces(policy, env)
    env.action_space.seed(seed)
    actor = _Actor(policy, env.action_space, deterministic)
    episodes: list[EpisodeBuffer] = []
    cut = False
    step = 0
    total = n_steps if n_steps is not None else n_episodes
    with tqdm(total=total, desc=desc, unit="step" if n_steps is not None else "episode", disable=not progress_bar) as bar:
        while (n_steps is None or step < n_steps) and (n_episodes is None or len(episodes) < n_episodes):
            episode_seed = seed + first_episode + len(episodes)
            observation, _ = env.reset(seed=episode_seed)
            actor.reset()
            observations, actions, rewards, terminations, truncations = [observation], [], [], [], []
            done = False
            while not done:
                action = actor(observation)
                observation, reward, terminated, truncated, _ = env.step(action)
                step += 1
                if n_steps is not None:
                    bar.update()
                if not (terminated or truncated) and n_steps is not None and step >= n_steps:
                    truncated = cut = True
                observations.append(observation)
                actions.append(action)
                rewards.append(float(reward))
                terminations.append(bool(terminated))
                truncations.append(bool(truncated))
                done = terminated or truncated
            if n_steps is None:
                bar.update()
            action_array = _stack(actions)
            if isinstance(env.action_space, spaces.Box | spaces.Discrete | spaces.MultiDiscrete | spaces.MultiBinary):
                action_array = action_array.astype(env.action_space.dtype, copy=False)
            episodes.append(
                EpisodeBuffer(
                    id=len(episodes),
                    seed=episode_seed,
                    observations=_stack(observations),
                    actions=action_array,
                    rewards=rewards,
                    terminations=terminations,
                    truncations=truncations,
                    infos={},
                )
            )
    return episodes, cut


def evaluate_returns(
    env: gym.Env,
    policy: BaseAlgorithm | BasePolicy | None,
    n_episodes: int = 10,
    deterministic: bool = False,
    seed: int = 0,
) -> np.ndarray:
    """
    Episode returns of a policy, with reset seeds ``seed, seed + 1, ...`` so that policies are compared on the same starts.

    :param env: environment to run in
    :param policy: model or policy with SB3's ``predict``; ``None`` for uniform random actions
    :param n_episodes: number of episodes
    :param deterministic: use deterministic actions
    :param seed: seed of the first reset (and of the action space for random actions)
    :return: the ``n_episodes`` undiscounted returns
    """
    # Evaluating a stochastic policy draws from torch's global generator: keep a training run's randomness untouched.
    with th.random.fork_rng(devices=[]):
        th.manual_seed(seed)
        episodes, _ = run_episodes(env, policy, n_episodes=n_episodes, deterministic=deterministic, seed=seed)
    return np.array([np.sum(episode.rewards) for episode in episodes])


def replay_buffer_episodes(buffer: ReplayBuffer, n_transitions: int, policy: BasePolicy) -> list[EpisodeBuffer]:
    """
    Cut the first transitions of a single-env SB3 replay buffer into episodes, with the actions the env received.

    :param buffer: an off-policy algorithm's replay buffer
    :param n_transitions: how many of its first transitions to cut; the last episode is marked truncated when it
        does not end there
    :param policy: the policy that filled it, to unscale its ``[-1, 1]`` actions
    :return: the episodes
    """
    if buffer.n_envs != 1:
        raise ValueError("Only single-env replay buffers can be split into episodes")
    if not buffer.full and n_transitions > buffer.pos:
        raise ValueError(f"The replay buffer holds {buffer.pos} transitions, fewer than {n_transitions}")
    observations = buffer.observations[:n_transitions, 0]
    next_observations = buffer.next_observations[:n_transitions, 0]
    # Off-policy algorithms store Box actions rescaled to [-1, 1].
    actions = policy.unscale_action(buffer.actions[:n_transitions, 0]).astype(policy.action_space.dtype)
    rewards = buffer.rewards[:n_transitions, 0].astype(np.float64)
    dones = buffer.dones[:n_transitions, 0].astype(bool)
    timeouts = getattr(buffer, "timeouts", np.zeros_like(buffer.dones))[:n_transitions, 0].astype(bool)
    ends = np.flatnonzero(dones)
    if len(ends) == 0 or ends[-1] != n_transitions - 1:
        ends = np.append(ends, n_transitions - 1)
    episodes: list[EpisodeBuffer] = []
    start = 0
    for end in ends.tolist():
        stop = end + 1
        truncations = timeouts[start:stop].copy()
        terminations = dones[start:stop] & ~truncations
        if not dones[end]:
            truncations[-1] = True
        episodes.append(
            EpisodeBuffer(
                id=len(episodes),
                observations=np.concatenate([observations[start:stop], next_observations[end : end + 1]]),
                actions=actions[start:stop],
                rewards=rewards[start:stop],
                terminations=terminations,
                truncations=truncations,
                infos={},
            )
        )
        start = stop
    return episodes

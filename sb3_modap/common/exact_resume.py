"""
Exact resumption of an SB3 off-policy run from a checkpoint taken mid-training.

SB3's zip and replay buffer keep the weights, optimisers, counters and the last observation, but not the random
generators nor the environment's simulator state, so a reloaded model would restart its env and draw other numbers.
Here a checkpoint also keeps the generators, and the env's interrupted episode is replayed: reset from the same seed
or generator, then stepped with the actions the replay buffer holds. For a deterministic simulator (MuJoCo) that
rebuilds the exact state, checked against the observation the zip saved.
"""

from __future__ import annotations

import copy
import random
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv

__all__ = ["EpisodeStartRecorder", "restore_training_state", "training_state"]


class EpisodeStartRecorder(gym.Wrapper):
    """
    Records what replays the current episode: the reset's seed and options, the env's generator before the reset,
    and the number of steps since.

    :param env: the training env (SB3 puts its ``Monitor`` outside this wrapper)
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.reset_seed: int | None = None
        self.reset_options: dict[str, Any] | None = None
        self.generator_before_reset: np.random.Generator | None = None
        self.episode_steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        self.reset_seed, self.reset_options = seed, copy.deepcopy(options)
        # the private attribute: the public getter would seed an unseeded env as a side effect
        self.generator_before_reset = copy.deepcopy(getattr(self.unwrapped, "_np_random", None))
        self.episode_steps = 0
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        self.episode_steps += 1
        return self.env.step(action)


def _recorder(model: OffPolicyAlgorithm) -> tuple[gym.Env, EpisodeStartRecorder] | None:
    """The outermost env of a single-env ``DummyVecEnv`` and the recorder inside it, if the model has one."""
    vec_env = model.get_env()
    if not isinstance(vec_env, DummyVecEnv) or vec_env.num_envs != 1:
        return None
    outer = vec_env.envs[0]
    layer: gym.Env = outer
    while True:
        if isinstance(layer, EpisodeStartRecorder):
            return outer, layer
        if not isinstance(layer, gym.Wrapper):
            return None
        layer = layer.env


def training_state(model: OffPolicyAlgorithm, pending_gradient_steps: int) -> dict[str, Any]:
    """
    What a reloaded zip and replay buffer lack to go on exactly: the global and action-space generators, and how to
    replay the env's current episode. Take it when SB3 calls ``on_rollout_end``, after anything else that draws.

    :param model: a single-env off-policy model whose training env is wrapped in :class:`EpisodeStartRecorder`
    :param pending_gradient_steps: the gradient steps SB3 runs next, before the next rollout (0 for none)
    :return: a picklable state for :func:`restore_training_state`
    """
    found = _recorder(model)
    if found is None:
        raise ValueError("training_state needs a single-env DummyVecEnv whose env is wrapped in EpisodeStartRecorder")
    recorder = found[1]
    return {
        "torch": th.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "action_space": copy.deepcopy(getattr(model.action_space, "_np_random", None)),
        "episode": {
            "seed": recorder.reset_seed,
            "options": copy.deepcopy(recorder.reset_options),
            "generator": copy.deepcopy(recorder.generator_before_reset),
            "steps": recorder.episode_steps,
        },
        "pending_gradient_steps": int(pending_gradient_steps),
    }


def restore_training_state(model: OffPolicyAlgorithm, state: dict[str, Any], done: int) -> str | None:
    """
    Replay the interrupted episode in ``model``'s env and restore the generators of :func:`training_state`.

    The model must come from the checkpoint's zip (its ``_last_obs`` is the observation to reach) with the
    checkpoint's replay buffer, which holds ``done`` transitions. Run ``state["pending_gradient_steps"]`` gradient
    steps before the next rollout, once ``learn`` has set up the logger.

    :param model: the reloaded model, its env wrapped in :class:`EpisodeStartRecorder`
    :param state: the checkpoint's :func:`training_state`
    :param done: the transitions in the replay buffer
    :return: ``None`` when the episode was rebuilt exactly; otherwise why not (the env is then left to reset)
    """
    found = _recorder(model)
    if found is None:
        return "the env is not a single env wrapped in EpisodeStartRecorder"
    outer, _ = found
    episode = state["episode"]
    steps = int(episode["steps"])
    buffer = model.replay_buffer
    assert buffer is not None
    if steps > done:
        return f"the episode has {steps} steps but the replay buffer only {done} transitions"
    if episode["seed"] is None and episode["generator"] is None:
        return "the env was reset without a seed or generator"
    if episode["generator"] is not None:
        outer.unwrapped.np_random = copy.deepcopy(episode["generator"])
    obs, _ = outer.reset(seed=episode["seed"], options=copy.deepcopy(episode["options"]))
    start = done - steps
    # the env received the unscaled actions; the buffer holds them in [-1, 1]
    actions = model.policy.unscale_action(buffer.actions[start:done, 0]).astype(model.action_space.dtype)
    for step, action in enumerate(actions):
        obs, reward, terminated, truncated, _ = outer.step(action)
        row = start + step
        if (terminated or truncated) and step < steps - 1:
            return f"the replayed episode ended after {step + 1} of its {steps} steps"
        same_reward = np.float32(reward) == buffer.rewards[row, 0]
        if not (
            same_reward
            and np.array_equal(np.asarray(obs, dtype=buffer.next_observations.dtype), buffer.next_observations[row, 0])
        ):
            return f"the replayed episode parts from the replay buffer at its step {step + 1} (a stochastic env?)"
    saved = model._last_obs
    if not isinstance(saved, np.ndarray):
        return "the checkpoint saved no array observation to check the replayed episode against"
    if not np.array_equal(np.asarray(obs).reshape(saved.shape), saved):
        return "the replayed episode does not reach the observation the checkpoint saved"
    reset_seeds = getattr(model.get_env(), "_reset_seeds", None)
    if reset_seeds is not None:
        # SB3's load seeded the env's next reset; the uninterrupted run's first reset had used that seed up
        reset_seeds()
    th.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    model.action_space._np_random = copy.deepcopy(state["action_space"])
    return None

"""
Termination functions for model rollouts.

A learned dynamics model predicts the next observation but not whether the episode ends there, so rollouts
need the environment's termination rule written as a function of ``(obs, action, next_obs)``. The built-in
rules reproduce the Gymnasium MuJoCo envs' ``terminated`` flag (v5, and v2-v4 where the rule is the same),
evaluated on ``next_obs``, the observation after the step.

All functions take torch tensors with any leading batch dimensions, ``(..., obs_dim)`` and
``(..., action_dim)``, and return a bool tensor of shape ``next_obs.shape[:-1]`` on the same device, computed
with vectorised ops only. Numpy arrays are not accepted: convert them with ``th.as_tensor`` first.

Where the observation does not hold all the state the env checks, the rule is the closest one the
observation allows:

- Hopper: the env's ``healthy_state_range`` check uses the raw joint velocities, the observation clips them to
  ``[-10, 10]``; with the default range ``(-100, 100)`` a velocity beyond 100 terminates the env but cannot be
  seen in the observation.
- Ant: the env checks that the whole state vector is finite, including the x-y position the default
  observation leaves out; here every entry of ``next_obs`` must be finite instead.
- InvertedDoublePendulum: the env reads the tip height from ``data.site_xpos``, which MuJoCo's RK4 step does
  not recompute at the final ``qpos``; the rule here computes the height from the observed hinge angles. The
  two differ by about 1e-4 typically and up to about 0.01 in fast motions, so only transitions that close to
  the threshold may disagree with the env (about 1 in 3000 terminations with random actions).
"""

from __future__ import annotations

import inspect
import os
import warnings
from collections.abc import Callable

import gymnasium as gym
import torch as th
from gymnasium.envs.registration import EnvSpec
from stable_baselines3.common.vec_env import VecEnv

from sb3_modap.common.env_ids import env_class_name, env_id_and_kwargs, split_env_id

TerminationFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]

# Env versions whose termination rules the built-in functions were checked against.
_MAX_CHECKED_VERSION = 5


def never_terminate(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """
    The termination function of envs that never terminate (HalfCheetah, Swimmer, Reacher, Pusher, ...).

    :param obs: observations before the step, shape ``(..., obs_dim)``
    :param action: actions, shape ``(..., action_dim)``
    :param next_obs: observations after the step, shape ``(..., obs_dim)``
    :return: all-``False`` bool tensor of shape ``next_obs.shape[:-1]``
    """
    return th.zeros(next_obs.shape[:-1], dtype=th.bool, device=next_obs.device)


def _outside_open(x: th.Tensor, low: float, high: float) -> th.Tensor:
    # The envs test ``low < x < high``; written as its negation so that NaN is unhealthy, as in the envs.
    return ~((x > low) & (x < high))


def hopper_termination(
    healthy_state_range: tuple[float, float] = (-100.0, 100.0),
    healthy_z_range: tuple[float, float] = (0.7, float("inf")),
    healthy_angle_range: tuple[float, float] = (-0.2, 0.2),
    terminate_when_unhealthy: bool = True,
    exclude_current_positions_from_observation: bool = True,
) -> TerminationFn:
    """
    Build the termination function of ``Hopper`` (v2-v5): unhealthy when the torso height, the torso angle or
    any entry of the state but the x-z position leaves its open range.

    The observation clips joint velocities to ``[-10, 10]``, so a ``healthy_state_range`` bound of magnitude
    10 or more can only be checked on the velocities up to 10 (see the module docstring).

    :param healthy_state_range: open range for every entry of ``obs[1:]`` (``obs[2:]`` with positions)
    :param healthy_z_range: open range for the torso height ``obs[0]`` (``obs[1]``)
    :param healthy_angle_range: open range for the torso angle ``obs[1]`` (``obs[2]``)
    :param terminate_when_unhealthy: if ``False``, the env never terminates
    :param exclude_current_positions_from_observation: whether the x position is left out of the observation
    :return: the termination function
    """
    if not terminate_when_unhealthy:
        return never_terminate
    offset = 0 if exclude_current_positions_from_observation else 1
    min_state, max_state = healthy_state_range

    def termination_fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        state = next_obs[..., offset + 1 :]
        return (
            ~((state > min_state) & (state < max_state)).all(dim=-1)
            | _outside_open(next_obs[..., offset], *healthy_z_range)
            | _outside_open(next_obs[..., offset + 1], *healthy_angle_range)
        )

    return termination_fn


def walker2d_termination(
    healthy_z_range: tuple[float, float] = (0.8, 2.0),
    healthy_angle_range: tuple[float, float] = (-1.0, 1.0),
    terminate_when_unhealthy: bool = True,
    exclude_current_positions_from_observation: bool = True,
) -> TerminationFn:
    """
    Build the termination function of ``Walker2d`` (v2-v5): unhealthy when the torso height or angle leaves
    its open range.

    :param healthy_z_range: open range for the torso height ``obs[0]`` (``obs[1]`` with positions)
    :param healthy_angle_range: open range for the torso angle ``obs[1]`` (``obs[2]``)
    :param terminate_when_unhealthy: if ``False``, the env never terminates
    :param exclude_current_positions_from_observation: whether the x position is left out of the observation
    :return: the termination function
    """
    if not terminate_when_unhealthy:
        return never_terminate
    offset = 0 if exclude_current_positions_from_observation else 1

    def termination_fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return _outside_open(next_obs[..., offset], *healthy_z_range) | _outside_open(
            next_obs[..., offset + 1], *healthy_angle_range
        )

    return termination_fn


def ant_termination(
    healthy_z_range: tuple[float, float] = (0.2, 1.0),
    terminate_when_unhealthy: bool = True,
    exclude_current_positions_from_observation: bool = True,
) -> TerminationFn:
    """
    Build the termination function of ``Ant`` (v2-v5): unhealthy when the torso height leaves its *closed*
    range or the state is not finite (here: any entry of ``next_obs``, see the module docstring).

    :param healthy_z_range: closed range for the torso height ``obs[0]`` (``obs[2]`` with positions)
    :param terminate_when_unhealthy: if ``False``, the env never terminates
    :param exclude_current_positions_from_observation: whether the x-y position is left out of the observation
    :return: the termination function
    """
    if not terminate_when_unhealthy:
        return never_terminate
    z_index = 0 if exclude_current_positions_from_observation else 2
    min_z, max_z = healthy_z_range

    def termination_fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        z = next_obs[..., z_index]
        return ~(next_obs.isfinite().all(dim=-1) & (z >= min_z) & (z <= max_z))

    return termination_fn


def humanoid_termination(
    healthy_z_range: tuple[float, float] = (1.0, 2.0),
    terminate_when_unhealthy: bool = True,
    exclude_current_positions_from_observation: bool = True,
) -> TerminationFn:
    """
    Build the termination function of ``Humanoid`` (v2-v5): unhealthy when the torso height leaves its open
    range.

    :param healthy_z_range: open range for the torso height ``obs[0]`` (``obs[2]`` with positions)
    :param terminate_when_unhealthy: if ``False``, the env never terminates
    :param exclude_current_positions_from_observation: whether the x-y position is left out of the observation
    :return: the termination function
    """
    if not terminate_when_unhealthy:
        return never_terminate
    z_index = 0 if exclude_current_positions_from_observation else 2

    def termination_fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return _outside_open(next_obs[..., z_index], *healthy_z_range)

    return termination_fn


def inverted_pendulum_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """
    The termination function of ``InvertedPendulum`` (v2-v5): the pole angle ``obs[1]`` beyond 0.2 rad, or
    any non-finite observation.

    :param obs: observations before the step, shape ``(..., 4)``
    :param action: actions, shape ``(..., 1)``
    :param next_obs: observations after the step, shape ``(..., 4)``
    :return: bool tensor of shape ``next_obs.shape[:-1]``
    """
    return ~next_obs.isfinite().all(dim=-1) | (next_obs[..., 1].abs() > 0.2)


# Pole lengths and tip height threshold from ``inverted_double_pendulum.xml`` and the env's ``step``.
_DOUBLE_PENDULUM_POLE_LENGTHS = (0.6, 0.6)
_DOUBLE_PENDULUM_MIN_TIP_HEIGHT = 1.0


def inverted_double_pendulum_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """
    The termination function of ``InvertedDoublePendulum`` (v2-v5): the height of the tip of the second pole
    at or below 1.

    The observation is ``[x, sin q1, sin q2, cos q1, cos q2, ...]`` with ``q1`` the hinge angle of the first
    pole from vertical and ``q2`` that of the second relative to the first; both poles are 0.6 long and the
    cart is at height 0, so the tip height is ``0.6 cos q1 + 0.6 cos(q1 + q2)``. The env reads it from MuJoCo,
    slightly behind the observed angles (see the module docstring).

    :param obs: observations before the step, shape ``(..., obs_dim)``
    :param action: actions, shape ``(..., 1)``
    :param next_obs: observations after the step, shape ``(..., obs_dim)``
    :return: bool tensor of shape ``next_obs.shape[:-1]``
    """
    sin1, sin2, cos1, cos2 = next_obs[..., 1], next_obs[..., 2], next_obs[..., 3], next_obs[..., 4]
    length1, length2 = _DOUBLE_PENDULUM_POLE_LENGTHS
    tip_height = length1 * cos1 + length2 * (cos1 * cos2 - sin1 * sin2)
    return tip_height <= _DOUBLE_PENDULUM_MIN_TIP_HEIGHT


# Envs whose rule depends on the env's kwargs: the factory and the default model file.
_FACTORIES: dict[str, tuple[Callable[..., TerminationFn], str]] = {
    "Hopper": (hopper_termination, "hopper.xml"),
    "Walker2d": (walker2d_termination, "walker2d.xml"),
    "Ant": (ant_termination, "ant.xml"),
    "Humanoid": (humanoid_termination, "humanoid.xml"),
}

_BUILTIN_FNS: dict[str, TerminationFn] = {
    **{name: factory() for name, (factory, _) in _FACTORIES.items()},
    "InvertedPendulum": inverted_pendulum_termination,
    "InvertedDoublePendulum": inverted_double_pendulum_termination,
    "HalfCheetah": never_terminate,
    "Swimmer": never_terminate,
    "Reacher": never_terminate,
    "Pusher": never_terminate,
    "HumanoidStandup": never_terminate,
    # classic control: Pendulum is time-limited only
    "Pendulum": never_terminate,
}

_DEFAULT_XML_FILES = {
    **{name: xml for name, (_, xml) in _FACTORIES.items()},
    "InvertedPendulum": "inverted_pendulum.xml",
    "InvertedDoublePendulum": "inverted_double_pendulum.xml",
}

TERMINATION_FNS: dict[str, TerminationFn] = dict(_BUILTIN_FNS)
"""Termination functions keyed by env name without namespace or version (``"Hopper"``)."""


def _name_and_version(env_id: str) -> tuple[str, int | None]:
    try:
        _, name, version = split_env_id(env_id)
    except ValueError:  # not a Gymnasium id, so no env has it; a function registered under it is still found
        return env_id, None
    return name, version


def register_termination_fn(env_name: str, fn: TerminationFn) -> None:
    """
    Register the termination function used for an env, replacing any built-in one.

    :param env_name: the env name, with or without namespace and version (``"MyEnv"``, ``"MyEnv-v0"``); the
        function serves every version and namespace
    :param fn: function of ``(obs, action, next_obs)`` tensors with leading batch dims, returning a bool tensor
        of shape ``next_obs.shape[:-1]``
    """
    if not callable(fn):
        raise TypeError(f"The termination function for {env_name!r} must be callable, got {fn!r}")
    TERMINATION_FNS[_name_and_version(env_name)[0]] = fn


def _lookup_name(name: str) -> str | None:
    if name in TERMINATION_FNS:
        return name
    by_lower = {key.lower(): key for key in TERMINATION_FNS}
    # D4RL-style dataset ids such as "hopper-medium-replay-v2" name the env by their first word.
    for candidate in (name.lower(), name.split("-")[0].lower()):
        if candidate in by_lower:
            return by_lower[candidate]
    return None


def _fallback_warning(what: str) -> None:
    warnings.warn(
        f"No termination function known for {what}: model rollouts will never terminate. "
        "Pass your own with termination_fn=fn, fn(obs, action, next_obs) -> bool tensor of shape next_obs.shape[:-1], "
        "or register it with sb3_modap.common.termination.register_termination_fn(env_name, fn)."
    )


def get_termination_fn(
    env: str | gym.Env | EnvSpec | VecEnv | None,
    termination_fn: TerminationFn | None = None,
) -> TerminationFn:
    """
    The termination function to use for model rollouts in ``env``.

    A given ``termination_fn`` wins. Otherwise the env is looked up in :data:`TERMINATION_FNS` by its name
    without namespace and version (case-insensitive; a D4RL-style id such as ``"hopper-medium-v2"`` by its
    first word). For the built-in Hopper, Walker2d, Ant and Humanoid rules, the kwargs of the env's spec
    (``terminate_when_unhealthy``, ``healthy_*_range``, ``exclude_current_positions_from_observation``) are
    applied. Unknown envs get :func:`never_terminate`, with a warning.

    :param env: an env id (``"Hopper-v5"``), a ``gymnasium.Env`` (wrapped or not), its ``EnvSpec``, a
        Stable-Baselines3 ``VecEnv``, or ``None``
    :param termination_fn: a user-given function of ``(obs, action, next_obs)``, returned as is
    :return: the termination function
    """
    if termination_fn is not None:
        if not callable(termination_fn):
            raise TypeError(f"termination_fn must be callable, got {termination_fn!r}")
        return termination_fn
    if env is None:
        _fallback_warning("an unspecified env")
        return never_terminate
    env_id, kwargs = env_id_and_kwargs(env)
    if env_id is None:
        assert not isinstance(env, str | EnvSpec)
        env_id = env_class_name(env)
        warnings.warn(
            f"The env {env!r} has no spec: using the termination rule of {env_id!r} with its default kwargs, "
            "pass termination_fn= if the env was built with other ones."
        )
    name, version = _name_and_version(env_id)
    key = _lookup_name(name)
    if key is None:
        _fallback_warning(f"the env {env_id!r}")
        return never_terminate
    fn = TERMINATION_FNS[key]
    if fn is not _BUILTIN_FNS.get(key):
        return fn
    if version is not None and version > _MAX_CHECKED_VERSION:
        warnings.warn(
            f"The termination rule of {key} was written for versions up to v{_MAX_CHECKED_VERSION}, "
            f"check it holds for {env_id!r} or pass termination_fn=."
        )
    xml_file = kwargs.pop("xml_file", None)
    if isinstance(xml_file, str) and key in _DEFAULT_XML_FILES and os.path.basename(xml_file) != _DEFAULT_XML_FILES[key]:
        warnings.warn(
            f"The env {env_id!r} uses the model {xml_file!r}: its termination rule assumes the default "
            f"{_DEFAULT_XML_FILES[key]!r} layout, pass termination_fn= if that does not hold."
        )
    if key in _FACTORIES:
        factory = _FACTORIES[key][0]
        names = inspect.signature(factory).parameters
        rule_kwargs = {k: v for k, v in kwargs.items() if k in names}
        if rule_kwargs:
            return factory(**rule_kwargs)
    return fn


__all__ = [
    "TERMINATION_FNS",
    "TerminationFn",
    "ant_termination",
    "get_termination_fn",
    "hopper_termination",
    "humanoid_termination",
    "inverted_double_pendulum_termination",
    "inverted_pendulum_termination",
    "never_terminate",
    "register_termination_fn",
    "walker2d_termination",
]

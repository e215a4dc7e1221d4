"""
Env ids and specs, read the same way everywhere: the name and version an id names, and the id and make kwargs of
an env however it is given (an id, a ``gymnasium.Env`` wrapped or not, its ``EnvSpec``, an SB3 ``VecEnv``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import EnvSpec, parse_env_id
from stable_baselines3.common.vec_env import VecEnv

__all__ = [
    "EnvLike",
    "env_class_name",
    "env_id_and_kwargs",
    "env_id_of",
    "env_name",
    "env_spec_of",
    "env_version",
    "split_env_id",
]

EnvLike = gym.Env | VecEnv | EnvSpec | str | None


def split_env_id(env_id: str) -> tuple[str | None, str, int | None]:
    """
    The namespace, name and version of an env id: gymnasium's ``parse_env_id``, also for the ``module:EnvId``
    ids that ``gymnasium.make`` accepts (the module is dropped, as ``make`` imports it and looks up ``EnvId``).

    :param env_id: an id such as ``"Hopper-v5"``, ``"ALE/Pong-v5"``, ``"Hopper"`` or ``"my_package:MyEnv-v0"``
    :return: ``(namespace, name, version)``; namespace and version are ``None`` where the id has none
    """
    if not isinstance(env_id, str):
        raise TypeError(f"An env id must be a string, got {type(env_id).__name__}")
    try:
        return parse_env_id(env_id.rpartition(":")[2])
    except gym.error.Error as exc:
        raise ValueError(f"Malformed env id {env_id!r}: ids are [module:][namespace/]name[-vVERSION]") from exc


def env_name(env_id: str) -> str:
    """
    :param env_id: an env id, see :func:`split_env_id`
    :return: its name without module, namespace and version: ``"Hopper"`` for ``"Hopper-v5"``, ``"Pong"`` for
        ``"ALE/Pong-v5"``
    """
    return split_env_id(env_id)[1]


def env_version(env_id: str) -> int | None:
    """
    :param env_id: an env id, see :func:`split_env_id`
    :return: its version (``5`` for ``"Hopper-v5"``), ``None`` for an unversioned id
    """
    return split_env_id(env_id)[2]


def env_spec_of(env: EnvLike) -> EnvSpec | None:
    """
    The spec an env was made from.

    :param env: a ``gymnasium.Env`` (wrapped or not), an ``EnvSpec`` (returned as is), an SB3 ``VecEnv`` (the spec
        of its first env), an env id or ``None``
    :return: the spec, or ``None`` for an id, ``None`` and an env made without ``gymnasium.make``
    """
    if env is None or isinstance(env, str):
        # an id's make kwargs are the registered ones: leave the registry alone, the id says it all
        return None
    if isinstance(env, EnvSpec):
        return env
    if isinstance(env, VecEnv):
        return env.get_attr("spec", indices=[0])[0]
    if isinstance(env, gym.Env):
        return env.spec
    raise TypeError(f"Expected an env id, a gymnasium.Env, an EnvSpec or a VecEnv, got {type(env).__name__}")


def env_id_of(env: EnvLike) -> str | None:
    """
    :param env: an env id (returned as is), or an env, spec or ``VecEnv`` as for :func:`env_spec_of`
    :return: the env id, or ``None`` where there is no spec
    """
    if isinstance(env, str):
        return env
    spec = env_spec_of(env)
    return None if spec is None else spec.id


def env_id_and_kwargs(env: EnvLike) -> tuple[str | None, dict[str, Any]]:
    """
    :param env: an env id, or an env, spec or ``VecEnv`` as for :func:`env_spec_of`
    :return: the env id and the keyword arguments it was made with (a copy of the spec's: ``{}`` for an id);
        ``(None, {})`` where there is no spec
    """
    if isinstance(env, str):
        return env, {}
    spec = env_spec_of(env)
    return (None, {}) if spec is None else (spec.id, dict(spec.kwargs))


def env_class_name(env: gym.Env | VecEnv) -> str:
    """
    A name for an env without a spec, from the class of the unwrapped env: ``"Hopper"`` for ``HopperEnv()``.

    :param env: a ``gymnasium.Env`` or a ``VecEnv`` (its first env)
    :return: the class name without its ``Env`` suffix
    """
    unwrapped = env.get_attr("unwrapped", indices=[0])[0] if isinstance(env, VecEnv) else env.unwrapped
    return type(unwrapped).__name__.removesuffix("Env")

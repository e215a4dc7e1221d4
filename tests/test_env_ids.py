import gymnasium as gym
import pytest
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from gymnasium.envs.registration import EnvSpec, parse_env_id
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_modap.common.env_ids import (
    env_class_name,
    env_id_and_kwargs,
    env_id_of,
    env_name,
    env_spec_of,
    env_version,
    split_env_id,
)


@pytest.mark.parametrize(
    "env_id, expected",
    [
        ("Hopper-v5", (None, "Hopper", 5)),
        ("Hopper", (None, "Hopper", None)),
        ("ALE/Pong-v5", ("ALE", "Pong", 5)),
        ("gymnasium.envs.mujoco:Hopper-v5", (None, "Hopper", 5)),
        ("my_package.envs:my-ns/My-Env-v12", ("my-ns", "My-Env", 12)),
        # D4RL-style ids: the name keeps every word but the version
        ("hopper-medium-replay-v2", (None, "hopper-medium-replay", 2)),
        ("CartPole-v10", (None, "CartPole", 10)),
    ],
)
def test_split_env_id(env_id, expected):
    assert split_env_id(env_id) == expected
    assert env_name(env_id) == expected[1]
    assert env_version(env_id) == expected[2]


def test_split_env_id_agrees_with_gymnasium():
    for env_id in gym.registry:
        assert split_env_id(env_id) == parse_env_id(env_id)
        # what gymnasium.make does with a module prefix: import the module, then look up the rest
        assert split_env_id(f"gymnasium.envs:{env_id}") == parse_env_id(env_id)


@pytest.mark.parametrize("env_id", ["", "My Env-v1", "mujoco/hopper/medium-v0", "a/b/c"])
def test_malformed_env_id(env_id):
    with pytest.raises(ValueError, match="Malformed env id"):
        split_env_id(env_id)


def test_env_id_must_be_a_string():
    with pytest.raises(TypeError):
        split_env_id(gym.spec("Pendulum-v1"))  # type: ignore[arg-type]


def _forms():
    made = gym.make("Pendulum-v1", g=9.0)
    return {
        "id": ("Pendulum-v1", None, "Pendulum-v1", {}),
        "spec": (made.spec, made.spec, "Pendulum-v1", {"g": 9.0}),
        "env": (made, made.spec, "Pendulum-v1", {"g": 9.0}),
        "wrapped": (gym.wrappers.ClipAction(made), made.spec, "Pendulum-v1", {"g": 9.0}),
        "vec": (DummyVecEnv([lambda: gym.make("Pendulum-v1", g=9.0)]), made.spec, "Pendulum-v1", {"g": 9.0}),
        "vec-normalize": (VecNormalize(DummyVecEnv([lambda: made])), made.spec, "Pendulum-v1", {"g": 9.0}),
        "no-spec": (PendulumEnv(), None, None, {}),
        "vec-no-spec": (DummyVecEnv([PendulumEnv]), None, None, {}),
        "none": (None, None, None, {}),
    }


@pytest.mark.parametrize("form", list(_forms()))
def test_env_forms(form):
    env, spec, env_id, kwargs = _forms()[form]
    found = env_spec_of(env)
    if spec is None:
        assert found is None
    else:
        # a wrapper's spec lists the wrapper too: compare what the rules read, id and kwargs
        assert isinstance(found, EnvSpec) and found.id == spec.id and found.kwargs == spec.kwargs
    assert env_id_of(env) == env_id
    assert env_id_and_kwargs(env) == (env_id, kwargs)


def test_kwargs_are_a_copy():
    spec = gym.make("Pendulum-v1", g=9.0).spec
    _, kwargs = env_id_and_kwargs(spec)
    kwargs["g"] = 1.0
    assert spec.kwargs["g"] == 9.0


def test_env_class_name():
    assert env_class_name(PendulumEnv()) == "Pendulum"
    assert env_class_name(gym.wrappers.ClipAction(gym.make("Pendulum-v1"))) == "Pendulum"
    assert env_class_name(DummyVecEnv([PendulumEnv])) == "Pendulum"


def test_not_an_env():
    with pytest.raises(TypeError, match="Expected an env id"):
        env_spec_of(object())  # type: ignore[arg-type]

import functools
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.registration import EnvSpec
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_modap.common import termination
from sb3_modap.common.d4rl import MUJOCO_DATASET_NAMES
from sb3_modap.common.termination import (
    TERMINATION_FNS,
    get_termination_fn,
    hopper_termination,
    inverted_double_pendulum_termination,
    never_terminate,
    register_termination_fn,
)

N_STEPS = 2000
HOPPER_ENTRY_POINT = "gymnasium.envs.mujoco.hopper_v5:HopperEnv"


@functools.cache
def collect(env_id: str, n_steps: int = N_STEPS, seed: int = 0, **make_kwargs) -> tuple[np.ndarray, ...]:
    """Step the real env with uniform random actions, resetting at episode ends: (obs, action, next_obs, terminated)."""
    env = gym.make(env_id, **make_kwargs)
    rng = np.random.default_rng(seed)
    observations, actions, next_observations, terminals = [], [], [], []
    obs, _ = env.reset(seed=seed)
    for _ in range(n_steps):
        action = rng.uniform(env.action_space.low, env.action_space.high)
        next_obs, _, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        next_observations.append(next_obs)
        terminals.append(terminated)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return np.array(observations), np.array(actions), np.array(next_observations), np.array(terminals)


def predict(fn, data: tuple[np.ndarray, ...], dtype: th.dtype = th.float64) -> np.ndarray:
    obs, actions, next_obs, _ = (th.as_tensor(x, dtype=dtype) for x in data)
    done = fn(obs, actions, next_obs)
    assert done.dtype == th.bool and done.shape == next_obs.shape[:-1]
    return done.numpy()


# Non-default kwargs are chosen so that each part of a rule (both ends of every range) is hit by some transition.
TERMINATING_CASES = [
    ("Hopper-v5", {}),
    ("Hopper-v5", {"healthy_angle_range": (-1.0, 1.0), "healthy_state_range": (-5.0, 5.0)}),
    ("Hopper-v5", {"exclude_current_positions_from_observation": False, "healthy_z_range": (0.9, 1.3)}),
    ("Hopper-v4", {}),
    ("Walker2d-v5", {}),
    ("Walker2d-v5", {"healthy_angle_range": (-2.0, 2.0), "healthy_z_range": (0.9, 1.3)}),
    ("Walker2d-v5", {"exclude_current_positions_from_observation": False}),
    ("Walker2d-v4", {}),
    ("Ant-v5", {}),
    ("Ant-v5", {"healthy_z_range": (0.5, 0.9), "exclude_current_positions_from_observation": False}),
    ("Ant-v5", {"include_cfrc_ext_in_observation": False, "healthy_z_range": (0.3, 0.8)}),
    ("Ant-v4", {}),
    ("Ant-v4", {"use_contact_forces": True, "healthy_z_range": (0.3, 0.8)}),
    ("Humanoid-v5", {}),
    ("Humanoid-v5", {"exclude_current_positions_from_observation": False, "healthy_z_range": (1.0, 1.41)}),
    ("Humanoid-v4", {}),
    ("InvertedPendulum-v5", {}),
    ("InvertedPendulum-v4", {}),
]


@pytest.mark.filterwarnings("ignore:.*is out of date")
@pytest.mark.parametrize("dtype", [th.float64, th.float32])
@pytest.mark.parametrize("env_id,make_kwargs", TERMINATING_CASES, ids=lambda x: x if isinstance(x, str) else str(x))
def test_matches_env_terminated(env_id, make_kwargs, dtype):
    data = collect(env_id, **make_kwargs)
    terminated = data[3]
    assert terminated.sum() >= 3, "too few terminations to test the rule"
    env = gym.make(env_id, **make_kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fn = get_termination_fn(env)
    np.testing.assert_array_equal(predict(fn, data, dtype), terminated)


@pytest.mark.filterwarnings("ignore:.*is out of date")
@pytest.mark.parametrize("env_id", ["InvertedDoublePendulum-v5", "InvertedDoublePendulum-v4"])
def test_inverted_double_pendulum(env_id):
    data = collect(env_id)
    terminated = data[3]
    assert terminated.sum() >= 3
    assert get_termination_fn(env_id) is inverted_double_pendulum_termination
    done = predict(inverted_double_pendulum_termination, data)
    # The env reads the tip height from MuJoCo's last RK4 stage, up to ~0.01 from the observed angles' height:
    # only transitions that close to the threshold may disagree.
    next_obs = data[2]
    q1 = np.arctan2(next_obs[:, 1], next_obs[:, 3])
    q2 = np.arctan2(next_obs[:, 2], next_obs[:, 4])
    tip_height = 0.6 * np.cos(q1) + 0.6 * np.cos(q1 + q2)
    np.testing.assert_array_equal(done, tip_height <= 1.0)
    near_threshold = np.abs(tip_height - 1.0) < 0.02
    np.testing.assert_array_equal(done[~near_threshold], terminated[~near_threshold])
    assert (done != terminated).sum() <= max(1, 0.01 * terminated.sum())


NEVER_TERMINATING = ["HalfCheetah-v5", "Swimmer-v5", "Reacher-v5", "Pusher-v5", "HumanoidStandup-v5", "HalfCheetah-v4"]


def test_every_mujoco_dataset_env_is_checked_against_the_env():
    # the envs of Minari's mujoco/* datasets (and of the zoo configs): each rule is checked on the real v5 env here
    checked = {env_id for env_id, _ in TERMINATING_CASES} | set(NEVER_TERMINATING) | {"InvertedDoublePendulum-v5"}
    assert {f"{name}-v5" for name in MUJOCO_DATASET_NAMES} <= checked


@pytest.mark.parametrize("env_id", NEVER_TERMINATING)
@pytest.mark.filterwarnings("ignore:.*is out of date")
def test_never_terminating_envs(env_id):
    data = collect(env_id, n_steps=300)
    assert not data[3].any()
    fn = get_termination_fn(env_id)
    assert fn is never_terminate
    assert not predict(fn, data).any()


def test_terminate_when_unhealthy_false():
    data = collect("Hopper-v5", terminate_when_unhealthy=False)
    assert not data[3].any()
    # The default rule would end some of these transitions: the kwarg matters on this data.
    assert predict(TERMINATION_FNS["Hopper"], data).any()
    fn = get_termination_fn(gym.make("Hopper-v5", terminate_when_unhealthy=False))
    assert fn is never_terminate


@pytest.mark.parametrize("env_id", ["CartPole-v1", "ALE/Pong-v5", "mujoco/hopper/medium-v0", "antmaze-umaze-v2"])
def test_unknown_env_warns_and_never_terminates(env_id):
    with pytest.warns(UserWarning, match="termination_fn="):
        fn = get_termination_fn(env_id)
    assert fn is never_terminate


def test_none_env_warns():
    with pytest.warns(UserWarning, match="termination_fn="):
        assert get_termination_fn(None) is never_terminate


def test_user_fn_wins():
    def my_fn(obs, action, next_obs):
        return next_obs[..., 0] > 0

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert get_termination_fn("Hopper-v5", termination_fn=my_fn) is my_fn
        assert get_termination_fn("CartPole-v1", termination_fn=my_fn) is my_fn
        assert get_termination_fn(None, termination_fn=my_fn) is my_fn
    with pytest.raises(TypeError):
        get_termination_fn("Hopper-v5", termination_fn="not a function")


def test_register(monkeypatch):
    monkeypatch.setattr(termination, "TERMINATION_FNS", dict(TERMINATION_FNS))

    def my_fn(obs, action, next_obs):
        return next_obs[..., 0] > 0

    register_termination_fn("my_package:my-ns/MyEnv-v0", my_fn)
    assert termination.TERMINATION_FNS["MyEnv"] is my_fn
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert get_termination_fn("MyEnv-v3") is my_fn
        assert get_termination_fn("other-ns/MyEnv") is my_fn
    # A name that is no Gymnasium id still finds its function.
    register_termination_fn("My Env", my_fn)
    assert get_termination_fn("My Env") is my_fn
    # A registered function replaces a built-in rule, whatever the spec's kwargs.
    register_termination_fn("Hopper", my_fn)
    assert get_termination_fn(gym.make("Hopper-v5", healthy_z_range=(0.5, 2.0))) is my_fn
    with pytest.raises(TypeError):
        register_termination_fn("Other", 3)
    assert "MyEnv" not in TERMINATION_FNS


@pytest.mark.parametrize(
    "env",
    [
        "Hopper-v5",
        "Hopper",
        "hopper-medium-replay-v2",
        "gymnasium.envs.mujoco:Hopper-v5",
        gym.spec("Hopper-v5"),
        pytest.param("make", id="wrapped-env"),
        pytest.param("vec", id="vec-env"),
    ],
)
def test_env_forms(env):
    if env == "make":
        env = gym.wrappers.ClipAction(gym.make("Hopper-v5"))
    elif env == "vec":
        env = DummyVecEnv([lambda: gym.make("Hopper-v5")])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert get_termination_fn(env) is TERMINATION_FNS["Hopper"]


@pytest.mark.parametrize("make", [HopperEnv, lambda: DummyVecEnv([HopperEnv])], ids=["env", "vec-env"])
def test_env_without_spec_warns(make):
    with pytest.warns(UserWarning, match="no spec"):
        fn = get_termination_fn(make())
    assert fn is TERMINATION_FNS["Hopper"]


@pytest.mark.parametrize("form", ["spec", "vec-env"])
def test_spec_kwargs_build_rule(form):
    spec = EnvSpec("Hopper-v5", entry_point=HOPPER_ENTRY_POINT, kwargs={"healthy_z_range": (0.9, 2.0)})
    fn = get_termination_fn(spec if form == "spec" else DummyVecEnv([spec.make]))
    z = th.tensor([0.85, 0.95, 2.5])
    next_obs = th.zeros(3, 11)
    next_obs[:, 0] = z
    np.testing.assert_array_equal(fn(next_obs, th.zeros(3, 3), next_obs).numpy(), [True, False, True])
    np.testing.assert_array_equal(TERMINATION_FNS["Hopper"](next_obs, th.zeros(3, 3), next_obs).numpy(), [False, False, False])


def test_warns_on_custom_model_and_new_version():
    spec = EnvSpec("Hopper-v5", entry_point=HOPPER_ENTRY_POINT, kwargs={"xml_file": "/x/my_hopper.xml"})
    with pytest.warns(UserWarning, match="my_hopper.xml"):
        assert get_termination_fn(spec) is TERMINATION_FNS["Hopper"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        spec = EnvSpec("Hopper-v5", entry_point=HOPPER_ENTRY_POINT, kwargs={"xml_file": "hopper.xml"})
        get_termination_fn(spec)
    with pytest.warns(UserWarning, match="v5"):
        get_termination_fn("Hopper-v6")


@pytest.mark.parametrize("name", sorted(TERMINATION_FNS))
def test_leading_batch_dims(name):
    obs_dims = {"InvertedPendulum": 4, "InvertedDoublePendulum": 9}
    obs_dim = obs_dims.get(name, 27)
    generator = th.Generator().manual_seed(0)
    obs = th.randn(3, 7, obs_dim, generator=generator)
    next_obs = th.randn(3, 7, obs_dim, generator=generator)
    next_obs[..., 0] = th.rand(3, 7, generator=generator) * 2.5
    next_obs[0, 0, -1] = float("nan")
    actions = th.randn(3, 7, 2, generator=generator)
    fn = TERMINATION_FNS[name]
    done = fn(obs, actions, next_obs)
    assert done.shape == (3, 7) and done.dtype == th.bool
    flat = fn(obs.reshape(21, obs_dim), actions.reshape(21, 2), next_obs.reshape(21, obs_dim))
    np.testing.assert_array_equal(done.reshape(21).numpy(), flat.numpy())
    single = th.stack([fn(obs[i, j], actions[i, j], next_obs[i, j]) for i in range(3) for j in range(7)])
    np.testing.assert_array_equal(single.numpy(), flat.numpy())
    # Results stay on the input's device (the meta device stands in for a GPU).
    meta = fn(obs.to("meta"), actions.to("meta"), next_obs.to("meta"))
    assert meta.device.type == "meta" and meta.shape == (3, 7)


def test_leading_batch_dims_on_env_data():
    data = collect("Hopper-v5")
    obs, actions, next_obs, terminated = (th.as_tensor(x[:1800]) for x in data)
    fn = get_termination_fn("Hopper-v5")
    done = fn(obs.reshape(3, 600, -1), actions.reshape(3, 600, -1), next_obs.reshape(3, 600, -1))
    assert done.shape == (3, 600)
    np.testing.assert_array_equal(done.reshape(-1).numpy(), terminated.numpy())


def test_non_finite():
    nan_obs = th.full((2, 11), 1.0)
    nan_obs[0, 0] = float("nan")
    nan_obs[1, 5] = float("nan")
    assert hopper_termination()(nan_obs, th.zeros(2, 3), nan_obs).all()
    ant_obs = th.zeros(2, 105)
    ant_obs[:, 0] = 0.5
    ant_obs[1, 100] = float("inf")
    np.testing.assert_array_equal(TERMINATION_FNS["Ant"](ant_obs, th.zeros(2, 8), ant_obs).numpy(), [False, True])
    pendulum_obs = th.zeros(2, 4)
    pendulum_obs[1, 3] = float("nan")
    np.testing.assert_array_equal(
        TERMINATION_FNS["InvertedPendulum"](pendulum_obs, th.zeros(2, 1), pendulum_obs).numpy(), [False, True]
    )

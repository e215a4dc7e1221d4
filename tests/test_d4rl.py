import gymnasium as gym
import pytest

from sb3_modap.common.d4rl import (
    D4RL_REFERENCE_SCORES,
    MUJOCO_DATASET_NAMES,
    mujoco_dataset_id,
    mujoco_env_id,
    reference_scores,
)


@pytest.mark.parametrize("env_id", ["Hopper-v4", "Hopper-v5", "Hopper", "gymnasium.envs.mujoco:Hopper-v5"])
def test_reference_scores_any_version(env_id):
    assert reference_scores(env_id) == (-20.272305, 3234.3)


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "Humanoid-v5", "not an id", "mujoco/hopper/medium-v0", None])
def test_no_reference_scores(env_id):
    assert reference_scores(env_id) is None


@pytest.mark.parametrize("name", sorted(MUJOCO_DATASET_NAMES))
def test_mujoco_tables_name_real_envs(name):
    # each env has a v5 Gymnasium env, which Minari's MuJoCo datasets are recorded on
    assert gym.spec(f"{name}-v5").entry_point.startswith("gymnasium.envs.mujoco")
    dataset_id = mujoco_dataset_id(f"{name}-v4")
    assert dataset_id == f"mujoco/{MUJOCO_DATASET_NAMES[name]}/medium-v0"
    assert mujoco_env_id(dataset_id) == f"{name}-v5"


def test_reference_scores_are_for_mujoco_envs():
    assert set(D4RL_REFERENCE_SCORES) <= set(MUJOCO_DATASET_NAMES)
    assert all(ref_min < ref_max for ref_min, ref_max in D4RL_REFERENCE_SCORES.values())


def test_mujoco_dataset_id():
    assert mujoco_dataset_id("Walker2d-v5", "expert") == "mujoco/walker2d/expert-v0"
    assert mujoco_dataset_id("Pendulum-v1") is None
    assert mujoco_dataset_id("not an id") is None


@pytest.mark.parametrize(
    "dataset_id, env_id",
    [
        ("local/hopper/expert-v1", "Hopper-v5"),
        ("me/HalfCheetah/medium-v0", "HalfCheetah-v5"),
        ("sb3-modap/pendulum/medium-v0", None),
        ("hopper-medium-v0", None),
    ],
)
def test_mujoco_env_id(dataset_id, env_id):
    assert mujoco_env_id(dataset_id) == env_id

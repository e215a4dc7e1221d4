"""
D4RL's tables in one place: its reference scores, the names of Minari's MuJoCo datasets (D4RL's successors) and the
datasets of the D4RL recipe (:func:`sb3_modap.datasets.d4rl_recipe`).
"""

from __future__ import annotations

from sb3_modap.common.env_ids import env_name

__all__ = [
    "D4RL_REFERENCE_SCORES",
    "MEDIUM_FRACTION",
    "MUJOCO_DATASET_NAMES",
    "RECIPE_DATASETS",
    "mujoco_dataset_id",
    "mujoco_env_id",
    "reference_scores",
]

#: D4RL reference returns ``(ref_min_score, ref_max_score)``, keyed by env name (any version).
D4RL_REFERENCE_SCORES: dict[str, tuple[float, float]] = {
    "Hopper": (-20.272305, 3234.3),
    "HalfCheetah": (-280.178953, 12135.0),
    "Walker2d": (1.629008, 4592.3),
    "Ant": (-325.6, 3879.7),
}

#: Minari's MuJoCo datasets ``mujoco/<name>/<kind>-v0``: the ``<name>`` of each Gymnasium env name (every env has
#: ``medium`` and ``expert`` datasets; Ant, HalfCheetah, Hopper, Humanoid, HumanoidStandup and Walker2d also ``simple``).
MUJOCO_DATASET_NAMES: dict[str, str] = {
    "Ant": "ant",
    "HalfCheetah": "halfcheetah",
    "Hopper": "hopper",
    "Humanoid": "humanoid",
    "HumanoidStandup": "humanoidstandup",
    "InvertedDoublePendulum": "inverteddoublependulum",
    "InvertedPendulum": "invertedpendulum",
    "Pusher": "pusher",
    "Reacher": "reacher",
    "Swimmer": "swimmer",
    "Walker2d": "walker2d",
}

# Minari's MuJoCo datasets were recorded on the v5 envs, and are at version 0.
_MUJOCO_ENV_VERSION = 5
_MUJOCO_DATASET_VERSION = 0

#: Datasets written by the D4RL recipe (besides the ``medium-<N>traj`` subsets).
RECIPE_DATASETS = ("random", "medium", "medium-replay", "expert", "medium-expert")

#: Normalised return of D4RL's *medium* policy: about a third of the way from random to expert.
MEDIUM_FRACTION = 1.0 / 3.0


def _name_or_none(env_id: str | None) -> str | None:
    if env_id is None:
        return None
    try:
        return env_name(env_id)
    except ValueError:
        return None


def reference_scores(env_id: str | None) -> tuple[float, float] | None:
    """
    D4RL reference scores of an environment, whatever its version (``Hopper-v4`` and ``Hopper-v5`` alike).

    :param env_id: Gymnasium env id
    :return: ``(ref_min_score, ref_max_score)``, or ``None`` when D4RL has none for this env
    """
    name = _name_or_none(env_id)
    return None if name is None else D4RL_REFERENCE_SCORES.get(name)


def mujoco_dataset_id(env_id: str, kind: str = "medium") -> str | None:
    """
    The Minari MuJoCo dataset of an env.

    :param env_id: Gymnasium env id, any version (``"Hopper-v5"``)
    :param kind: ``"medium"``, ``"expert"``, ``"simple"``...
    :return: ``mujoco/<name>/<kind>-v0``, or ``None`` when Minari has no MuJoCo datasets for this env
    """
    name = MUJOCO_DATASET_NAMES.get(_name_or_none(env_id) or "")
    return None if name is None else f"mujoco/{name}/{kind}-v{_MUJOCO_DATASET_VERSION}"


def mujoco_env_id(dataset_id: str) -> str | None:
    """
    The env of a dataset whose id names a MuJoCo env the way Minari's do, whatever its namespace.

    :param dataset_id: a dataset id such as ``"mujoco/hopper/medium-v0"`` or ``"local/hopper/expert-v1"``
    :return: the env id its datasets are recorded on (``"Hopper-v5"``), ``None`` when the id names no MuJoCo env
    """
    parts = dataset_id.split("/")
    if len(parts) < 2:
        return None
    names = {dataset_name: name for name, dataset_name in MUJOCO_DATASET_NAMES.items()}
    name = names.get(parts[-2].lower())
    return None if name is None else f"{name}-v{_MUJOCO_ENV_VERSION}"

"""Write Minari datasets: the episodes of any policy (:func:`collect_dataset`), or given episodes."""

from __future__ import annotations

import contextlib
import os
import shutil
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import gymnasium as gym
import minari
from minari.data_collector import EpisodeBuffer
from minari.dataset.minari_dataset import parse_dataset_id
from minari.namespace import create_namespace, list_local_namespaces
from minari.storage.datasets_root_dir import get_dataset_path
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.utils import set_random_seed

from sb3_modap.common.d4rl import reference_scores
from sb3_modap.common.env_ids import env_id_of
from sb3_modap.common.save_util import atomic_directory
from sb3_modap.datasets.episodes import make_env, run_episodes
from sb3_modap.datasets.sb3_models import load_sb3_model

__all__ = ["PolicyLike", "check_dataset_id", "collect_dataset", "resolve_ref_scores", "write_dataset"]

AUTHOR = "sb3-modap"
_VERSION = (Path(__file__).resolve().parents[1] / "version.txt").read_text().strip()
CODE_PERMALINK = f"sb3_modap.datasets (sb3-modap {_VERSION})"

PolicyLike = str | BaseAlgorithm | BasePolicy


def check_dataset_id(dataset_id: str, overwrite: bool) -> None:
    """
    Check, before any work, that a dataset can be written under this id.

    :param dataset_id: Minari dataset id, ``(namespace/)name-vK``
    :param overwrite: whether an existing dataset with this id may be replaced
    """
    try:
        parse_dataset_id(dataset_id)
    except (TypeError, ValueError) as exc:  # minari raises TypeError for a missing version
        raise ValueError(
            f"Malformed dataset id {dataset_id!r}: ids are (NAMESPACE/)NAME-vVERSION, e.g. local/hopper/medium-v0"
        ) from exc
    path = get_dataset_path(dataset_id)
    if path.exists() and not overwrite:
        raise FileExistsError(
            f"The Minari dataset {dataset_id!r} already exists at {path}. "
            "Pass overwrite=True (--overwrite on the command line) to replace it, or choose another id or version."
        )


def resolve_ref_scores(
    env_id: str | None, ref_min_score: float | None, ref_max_score: float | None
) -> tuple[tuple[float, float] | None, str]:
    """
    :param env_id: Gymnasium env id, for D4RL's reference scores
    :param ref_min_score: the user's reference return of a random policy (give both or neither)
    :param ref_max_score: the user's reference return of an expert policy
    :return: the reference scores (the user's, else D4RL's, else ``None``) and where they come from
    """
    if (ref_min_score is None) != (ref_max_score is None):
        raise ValueError("Give both ref_min_score and ref_max_score, or neither")
    if ref_min_score is not None and ref_max_score is not None:
        if not float(ref_min_score) < float(ref_max_score):
            raise ValueError(
                f"ref_min_score ({ref_min_score}) must be below ref_max_score ({ref_max_score}): the random policy's "
                "reference return first, the expert's second"
            )
        return (float(ref_min_score), float(ref_max_score)), "given by the user"
    d4rl = reference_scores(env_id)
    if d4rl is not None:
        return d4rl, "D4RL's reference scores"
    return None, ""


def write_dataset(
    dataset_id: str,
    episodes: Sequence[EpisodeBuffer],
    env: gym.Env,
    *,
    algorithm_name: str,
    description: str,
    ref_scores: tuple[float, float] | None,
    overwrite: bool,
    author: str | None = AUTHOR,
    author_email: str | None = None,
    code_permalink: str | None = CODE_PERMALINK,
    num_episodes_average_score: int = 100,
) -> minari.MinariDataset:
    """
    Write episodes as a Minari dataset of ``env``; every dataset sb3-modap makes is written here.

    :param dataset_id: Minari id of the new dataset
    :param episodes: the episodes, renumbered from 0 in this order
    :param env: the env they were collected in (its spec, also as eval env, and its spaces go in the metadata)
    :param algorithm_name: ``algorithm_name`` metadata
    :param description: ``description`` metadata
    :param ref_scores: ``(ref_min_score, ref_max_score)`` metadata, or ``None`` for none
    :param overwrite: replace a dataset with the same id instead of raising ``FileExistsError``
    :param author: ``author`` metadata
    :param author_email: ``author_email`` metadata
    :param code_permalink: ``code_permalink`` metadata
    :param num_episodes_average_score: ``num_episodes_average_score`` metadata
    :return: the new dataset
    """
    path = get_dataset_path(dataset_id)
    if path.exists() and not overwrite:
        check_dataset_id(dataset_id, overwrite)
    buffers = [
        EpisodeBuffer(
            id=i,
            seed=episode.seed,
            observations=episode.observations,
            actions=episode.actions,
            rewards=episode.rewards,
            terminations=episode.terminations,
            truncations=episode.truncations,
            infos=episode.infos,
        )
        for i, episode in enumerate(episodes)
    ]
    ref_min, ref_max = ref_scores if ref_scores is not None else (None, None)
    namespace = parse_dataset_id(dataset_id)[0]
    if namespace is not None and namespace not in list_local_namespaces():
        create_namespace(namespace)  # in the real store: the staging one below is thrown away
    # Written into a hidden staging store beside the target (Minari skips hidden folders), then swapped in: a failed
    # write leaves an existing dataset as it was and no folder behind.
    with atomic_directory(path, f"the Minari dataset {dataset_id!r}") as staging:
        with _minari_store(staging / ".store"), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="`author_email` is set to None")
            minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                env=env.spec,
                eval_env=env.spec,
                algorithm_name=algorithm_name,
                author=author,
                author_email=author_email,
                code_permalink=code_permalink,
                observation_space=env.observation_space,
                action_space=env.action_space,
                ref_min_score=ref_min,
                ref_max_score=ref_max,
                num_episodes_average_score=num_episodes_average_score,
                description=description,
            )
        for entry in (staging / ".store").joinpath(*dataset_id.split("/")).iterdir():
            os.rename(entry, staging / entry.name)
        shutil.rmtree(staging / ".store")
    return minari.load_dataset(dataset_id)


@contextlib.contextmanager
def _minari_store(root: Path) -> Iterator[None]:
    """Point Minari at another datasets folder for the duration (``MINARI_DATASETS_PATH``)."""
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def _load_policy(
    policy: PolicyLike, algo: str | None, deterministic: bool
) -> tuple[BaseAlgorithm | BasePolicy | None, str, str]:
    """The model to act with (``None``: random actions), its name and a phrase saying where the actions come from."""
    mode = "deterministic" if deterministic else "stochastic"
    if isinstance(policy, str) and policy == "random":
        if deterministic:
            warnings.warn("deterministic=True has no effect on random actions")
        if algo is not None:
            warnings.warn(f"algo={algo!r} has no effect on random actions: it names the algorithm of a saved model")
        return None, "uniform-random", "uniform random actions"
    if isinstance(policy, str | Path):
        model = load_sb3_model(policy, algo)
        return model, type(model).__name__, f"{mode} actions of the {type(model).__name__} model {policy}"
    if hasattr(policy, "predict"):
        return policy, type(policy).__name__, f"{mode} actions of a {type(policy).__name__}"
    raise TypeError(f"policy must be 'random', a path to a saved model, or a model with predict(); got {policy!r}")


def collect_dataset(
    env: str | gym.Env,
    policy: PolicyLike,
    n_steps: int | None,
    dataset_id: str,
    deterministic: bool = False,
    seed: int = 0,
    algorithm_name: str | None = None,
    description: str | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    overwrite: bool = False,
    n_episodes: int | None = None,
    algo: str | None = None,
    author: str | None = AUTHOR,
    author_email: str | None = None,
    code_permalink: str | None = CODE_PERMALINK,
    progress_bar: bool = False,
) -> minari.MinariDataset:
    """
    Collect a Minari dataset by running a policy in a Gymnasium environment.

    Episodes end on ``terminated`` or ``truncated``; the episode running when the step budget is spent is
    marked truncated. Episode ``i`` resets with seed ``seed + i``. Observations are stored as the env returns them.

    :param env: Gymnasium env id, or an env (not closed here)
    :param policy: ``"random"`` for uniform random actions, the path of a model saved by any SB3 / sb3-contrib
        algorithm, or a model or policy with SB3's ``predict`` (recurrent ones included)
    :param n_steps: number of transitions to collect
    :param dataset_id: Minari id of the new dataset, ``namespace/name-vK``
    :param deterministic: use the policy's deterministic actions
    :param seed: seed of the resets, of the random actions and of torch's sampling of stochastic actions
    :param algorithm_name: ``algorithm_name`` metadata; default: ``"uniform-random"`` or the model's class name
    :param description: ``description`` metadata; default: one sentence saying how the data was collected
    :param ref_min_score: reference return of a random policy; default: D4RL's where known (give both or neither)
    :param ref_max_score: reference return of an expert policy; default: D4RL's where known
    :param overwrite: replace a dataset with the same id instead of raising ``FileExistsError``
    :param n_episodes: stop after this many episodes (instead of, or as well as, ``n_steps``)
    :param algo: algorithm of a saved model (``"sac"``, ``"ppo"``...); default: inferred from the file
    :param author: ``author`` metadata
    :param author_email: ``author_email`` metadata
    :param code_permalink: ``code_permalink`` metadata
    :param progress_bar: show a progress bar
    :return: the new dataset
    """
    check_dataset_id(dataset_id, overwrite)
    own_env = isinstance(env, str)
    env = make_env(env) if isinstance(env, str) else env
    try:
        env_id = env_id_of(env)
        refs, _ = resolve_ref_scores(env_id, ref_min_score, ref_max_score)
        model, policy_name, source = _load_policy(policy, algo, deterministic)
        set_random_seed(seed)
        episodes, _ = run_episodes(
            env,
            model,
            n_steps,
            n_episodes,
            deterministic=deterministic,
            seed=seed,
            progress_bar=progress_bar,
            desc=f"collect {dataset_id}",
        )
        if description is None:
            description = (
                f"{sum(len(e) for e in episodes)} transitions ({len(episodes)} episodes) of {env_id}: {source}"
                f" (seed {seed}), collected by sb3_modap.collect."
            )
        return write_dataset(
            dataset_id,
            episodes,
            env,
            algorithm_name=algorithm_name or policy_name,
            description=description,
            ref_scores=refs,
            overwrite=overwrite,
            author=author,
            author_email=author_email,
            code_permalink=code_permalink,
        )
    finally:
        if own_env:
            env.close()

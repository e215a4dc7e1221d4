"""Make Minari datasets from Gymnasium environments: random or saved SB3 policies, and a D4RL-style recipe."""

from __future__ import annotations

import base64
import importlib
import inspect
import json
import shutil
import warnings
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cloudpickle
import gymnasium as gym
import minari
import numpy as np
import torch as th
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec, parse_env_id
from minari.data_collector import EpisodeBuffer
from minari.dataset.minari_dataset import parse_dataset_id
from minari.storage.datasets_root_dir import get_dataset_path
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.utils import set_random_seed
from tqdm.auto import tqdm

__all__ = [
    "D4RL_REFERENCE_SCORES",
    "RECIPE_DATASETS",
    "collect_dataset",
    "d4rl_recipe",
    "evaluate_returns",
    "load_sb3_model",
    "reference_scores",
]

#: D4RL reference returns ``(ref_min_score, ref_max_score)``, keyed by env name (any version).
D4RL_REFERENCE_SCORES: dict[str, tuple[float, float]] = {
    "Hopper": (-20.272305, 3234.3),
    "HalfCheetah": (-280.178953, 12135.0),
    "Walker2d": (1.629008, 4592.3),
    "Ant": (-325.6, 3879.7),
}

#: Datasets written by :func:`d4rl_recipe` (besides the ``medium-<N>traj`` subsets).
RECIPE_DATASETS = ("random", "medium", "medium-replay", "expert", "medium-expert")

# Evaluation episodes use reset seeds far from the collection ones so they never share initial states.
_EVAL_SEED_OFFSET = 1_000_000
_AUTHOR = "sb3-modap"
_VERSION = (Path(__file__).resolve().parents[1] / "version.txt").read_text().strip()
_CODE_PERMALINK = f"sb3_modap.common.collection (sb3-modap {_VERSION})"

PolicyLike = str | BaseAlgorithm | BasePolicy


def reference_scores(env_id: str | None) -> tuple[float, float] | None:
    """
    D4RL reference scores of an environment, whatever its version (``Hopper-v4`` and ``Hopper-v5`` alike).

    :param env_id: Gymnasium env id
    :return: ``(ref_min_score, ref_max_score)``, or ``None`` when D4RL has none for this env
    """
    if env_id is None:
        return None
    try:
        _, name, _ = parse_env_id(env_id)
    except gym.error.Error:
        return None
    return D4RL_REFERENCE_SCORES.get(name)


def _make_env(env_id: str) -> gym.Env:
    try:
        return gym.make(env_id)
    except gym.error.Error as exc:
        raise ValueError(f"Cannot make the Gymnasium env {env_id!r}: {exc}") from exc


def _check_dataset_id(dataset_id: str, overwrite: bool) -> None:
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


def _algorithm_classes() -> list[type[BaseAlgorithm]]:
    classes: list[type[BaseAlgorithm]] = []
    for package in ("stable_baselines3", "sb3_contrib", "sb3_modap"):
        try:
            module = importlib.import_module(package)
        except ImportError:
            continue
        for name in getattr(module, "__all__", dir(module)):
            obj = getattr(module, name, None)
            if isinstance(obj, type) and issubclass(obj, BaseAlgorithm) and obj not in classes:
                classes.append(obj)
    return classes


def _saved_data(path: Path) -> dict[str, Any]:
    try:
        with zipfile.ZipFile(path) as archive:
            return json.loads(archive.read("data"))
    except (KeyError, ValueError, zipfile.BadZipFile):
        return {}


def _saved_policy_class(data: dict[str, Any]) -> type | None:
    try:
        return cloudpickle.loads(base64.b64decode(data["policy_class"][":serialized:"].encode()))
    except Exception:  # an unreadable or missing entry only means no hint
        return None


def _rank_algorithms(classes: list[type[BaseAlgorithm]], data: dict[str, Any]) -> list[type[BaseAlgorithm]]:
    """Most likely first: algorithms whose policy aliases hold the saved policy class, then the share of saved arguments."""
    policy_class = _saved_policy_class(data)

    def score(cls: type[BaseAlgorithm]) -> tuple[int, float, int]:
        aliases = tuple(getattr(cls, "policy_aliases", {}).values())
        if policy_class is not None and policy_class in aliases:
            match = 2
        else:
            match = int(isinstance(policy_class, type) and issubclass(policy_class, aliases))
        # PPO and A2C share a policy class: tell them apart by their constructor arguments, which `save` keeps (the
        # more of them, the more specific: TD3 before DDPG, whose arguments are a subset).
        params = set(inspect.signature(cls.__init__).parameters) - {"self", "policy", "env", "device", "_init_setup_model"}
        saved = sum(name in data or f"_{name}" in data for name in params)
        return match, saved / max(len(params), 1), saved

    return sorted(classes, key=score, reverse=True)


def load_sb3_model(path: str | Path, algo: str | None = None, device: str = "cpu") -> BaseAlgorithm:
    """
    Load a model saved with ``model.save()`` by any SB3, sb3-contrib or sb3-modap algorithm.

    :param path: path to the ``.zip`` file
    :param algo: algorithm name (``"sac"``, ``"tqc"``, ``"ppo_recurrent"``...), case-insensitive;
        ``None`` infers it from the saved policy class and parameters, then tries each likely algorithm's ``load``
    :param device: torch device to load the model on
    :return: the loaded model
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No saved model at {path}")
    classes = _algorithm_classes()
    if algo is not None:
        key = algo.lower().replace("-", "_")
        matches = [c for c in classes if key in (c.__name__.lower(), c.__module__.split(".")[-1])]
        if not matches:
            names = sorted(c.__name__ for c in classes)
            raise ValueError(f"Unknown algorithm {algo!r}; available: {', '.join(names)}")
        return matches[0].load(path, device=device)
    errors = []
    for cls in _rank_algorithms(classes, _saved_data(path)):
        try:
            return cls.load(path, device=device)
        except Exception as exc:  # any failure means "not this algorithm": try the next one
            errors.append(f"{cls.__name__}: {type(exc).__name__}: {exc}")
    raise ValueError(f"Could not load {path} with any known algorithm; pass algo=... (--algo). Tried:\n" + "\n".join(errors))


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


def _rollout(
    env: gym.Env,
    actor: _Actor,
    n_steps: int | None,
    n_episodes: int | None = None,
    seed: int = 0,
    first_episode: int = 0,
    progress_bar: bool = False,
    desc: str | None = None,
) -> tuple[list[EpisodeBuffer], bool]:
    """
    Step ``env`` until ``n_steps`` transitions or ``n_episodes`` episodes; episode ``i`` resets with seed ``seed + i``.

    :return: the episodes, and whether the last one was cut by the step budget (it is then marked truncated)
    """
    if n_steps is None and n_episodes is None:
        raise ValueError("Give n_steps or n_episodes")
    if (n_steps is not None and n_steps < 1) or (n_episodes is not None and n_episodes < 1):
        raise ValueError(f"Nothing to collect: n_steps={n_steps}, n_episodes={n_episodes}")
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
    env.action_space.seed(seed)
    # Evaluating a stochastic policy draws from torch's global generator: keep a training run's randomness untouched.
    with th.random.fork_rng(devices=[]):
        th.manual_seed(seed)
        episodes, _ = _rollout(env, _Actor(policy, env.action_space, deterministic), None, n_episodes, seed=seed)
    return np.array([np.sum(episode.rewards) for episode in episodes])


def _write_dataset(
    dataset_id: str,
    episodes: Sequence[EpisodeBuffer],
    env: gym.Env,
    *,
    algorithm_name: str,
    description: str,
    ref_scores: tuple[float, float] | None,
    overwrite: bool,
    author: str | None = _AUTHOR,
    author_email: str | None = None,
    code_permalink: str | None = _CODE_PERMALINK,
    num_episodes_average_score: int = 100,
) -> minari.MinariDataset:
    path = get_dataset_path(dataset_id)
    if path.exists():
        if not overwrite:
            _check_dataset_id(dataset_id, overwrite)
        shutil.rmtree(path)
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
    env_spec: EnvSpec | None = env.spec
    ref_min, ref_max = ref_scores if ref_scores is not None else (None, None)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="`author_email` is set to None")
        return minari.create_dataset_from_buffers(
            dataset_id,
            buffers,
            env=env_spec,
            eval_env=env_spec,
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


def _resolve_ref_scores(
    env_id: str | None, ref_min_score: float | None, ref_max_score: float | None
) -> tuple[tuple[float, float] | None, str]:
    if (ref_min_score is None) != (ref_max_score is None):
        raise ValueError("Give both ref_min_score and ref_max_score, or neither")
    if ref_min_score is not None and ref_max_score is not None:
        return (float(ref_min_score), float(ref_max_score)), "given by the user"
    d4rl = reference_scores(env_id)
    if d4rl is not None:
        return d4rl, "D4RL's reference scores"
    return None, ""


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
    author: str | None = _AUTHOR,
    author_email: str | None = None,
    code_permalink: str | None = _CODE_PERMALINK,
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
    _check_dataset_id(dataset_id, overwrite)
    own_env = isinstance(env, str)
    env = _make_env(env) if isinstance(env, str) else env
    try:
        env_id = env.spec.id if env.spec is not None else None
        refs, _ = _resolve_ref_scores(env_id, ref_min_score, ref_max_score)
        model: BaseAlgorithm | BasePolicy | None
        if isinstance(policy, str) and policy == "random":
            model, policy_name, source = None, "uniform-random", "uniform random actions"
            if deterministic:
                warnings.warn("deterministic=True has no effect on random actions")
        elif isinstance(policy, str | Path):
            model = load_sb3_model(policy, algo)
            policy_name = type(model).__name__
            source = f"{'deterministic' if deterministic else 'stochastic'} actions of the {policy_name} model {policy}"
        elif hasattr(policy, "predict"):
            model, policy_name = policy, type(policy).__name__
            source = f"{'deterministic' if deterministic else 'stochastic'} actions of a {policy_name}"
        else:
            raise TypeError(f"policy must be 'random', a path to a saved model, or a model with predict(); got {policy!r}")
        if model is not None:
            _check_policy_spaces(model, env)
        set_random_seed(seed)
        env.action_space.seed(seed)
        episodes, _ = _rollout(
            env,
            _Actor(model, env.action_space, deterministic),
            n_steps,
            n_episodes,
            seed=seed,
            progress_bar=progress_bar,
            desc=f"collect {dataset_id}",
        )
        if description is None:
            description = (
                f"{sum(len(e) for e in episodes)} transitions ({len(episodes)} episodes) of {env_id}: {source}"
                f" (seed {seed}), collected by sb3_modap.collect."
            )
        return _write_dataset(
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


def _check_policy_spaces(model: BaseAlgorithm | BasePolicy, env: gym.Env) -> None:
    for name in ("observation_space", "action_space"):
        model_space, env_space = getattr(model, name, None), getattr(env, name)
        if model_space is not None and getattr(model_space, "shape", None) != getattr(env_space, "shape", None):
            raise ValueError(f"The policy's {name} {model_space} does not match the env's {env_space}")


def _replay_buffer_episodes(buffer: ReplayBuffer, n_transitions: int, policy: BasePolicy) -> list[EpisodeBuffer]:
    """Cut the first ``n_transitions`` of a single-env SB3 replay buffer into episodes, with the actions the env received."""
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


class _CheckpointEvaluation(BaseCallback):
    """Every ``freq`` steps, save the model and evaluate it on fixed starts."""

    def __init__(
        self, eval_env: gym.Env, freq: int, save_dir: Path, n_eval_episodes: int, deterministic: bool, seed: int, verbose: int
    ) -> None:
        super().__init__(verbose)
        self.eval_env = eval_env
        self.freq = freq
        self.save_dir = save_dir
        self.n_eval_episodes = n_eval_episodes
        self.deterministic = deterministic
        self.seed = seed
        self.checkpoints: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        if self.n_calls % self.freq == 0:
            path = self.save_dir / f"sac_{self.num_timesteps}_steps.zip"
            self.model.save(path)
            returns = evaluate_returns(self.eval_env, self.model, self.n_eval_episodes, self.deterministic, self.seed)
            self.checkpoints.append({"timesteps": self.num_timesteps, "path": str(path), "mean_return": float(returns.mean())})
            if self.verbose > 0:
                print(f"checkpoint {self.num_timesteps} steps: mean return {returns.mean():.1f} +/- {returns.std():.1f}")
        return True


def _choose_medium(
    checkpoints: list[dict[str, Any]], refs: tuple[float, float], fraction: float
) -> tuple[dict[str, Any], bool]:
    ref_min, ref_max = refs
    for checkpoint in checkpoints:
        checkpoint["normalized"] = (checkpoint["mean_return"] - ref_min) / (ref_max - ref_min)
    reached = [c for c in checkpoints if c["normalized"] >= fraction]
    if reached:
        return reached[0], True
    best = max(checkpoints, key=lambda c: c["mean_return"])
    warnings.warn(
        f"No checkpoint reached a normalised return of {fraction:.2f}; the medium policy is the best one"
        f" ({best['timesteps']} steps, normalised {best['normalized']:.2f}). Train longer (train_steps)."
    )
    return best, False


class _RecipeWriter:
    """Rolls out the recipe's policies and writes its datasets with a shared description of the recipe."""

    def __init__(
        self,
        env: gym.Env,
        ids: dict[str, str],
        refs: tuple[float, float],
        description: str,
        n_eval_episodes: int,
        deterministic: bool,
        seed: int,
        overwrite: bool,
        progress_bar: bool,
    ) -> None:
        self.env = env
        self.ids = ids
        self.refs = refs
        self.description = description
        self.n_eval_episodes = n_eval_episodes
        self.deterministic = deterministic
        self.seed = seed
        self.overwrite = overwrite
        self.progress_bar = progress_bar

    def rollout(self, policy: SAC | None, name: str, **kwargs: Any) -> tuple[list[EpisodeBuffer], bool]:
        set_random_seed(self.seed)
        self.env.action_space.seed(self.seed)
        actor = _Actor(policy, self.env.action_space, self.deterministic)
        return _rollout(self.env, actor, seed=self.seed, progress_bar=self.progress_bar, desc=name, **kwargs)

    def write(
        self, name: str, episodes: Sequence[EpisodeBuffer], algorithm_name: str, details: str, cut: bool = False
    ) -> minari.MinariDataset:
        """Write a dataset; ``cut``: its last episode was cut short by the step budget."""
        env_id = self.env.spec.id if self.env.spec is not None else "the env"
        complete = episodes[:-1] if cut else episodes
        returns = f"{np.mean([np.sum(e.rewards) for e in complete]):.1f}" if complete else "n/a"
        return _write_dataset(
            self.ids[name],
            episodes,
            self.env,
            algorithm_name=algorithm_name,
            description=(
                f"D4RL-style {name!r} dataset of {env_id} (sb3_modap d4rl recipe): {details}; mean return of its"
                f" {len(complete)} complete episodes: {returns}. {self.description}"
            ),
            ref_scores=self.refs,
            overwrite=self.overwrite,
            num_episodes_average_score=self.n_eval_episodes,
        )


def _train_behaviour(
    env_id: str,
    train_steps: int,
    checkpoint_freq: int,
    save_dir: Path,
    n_eval_episodes: int,
    deterministic: bool,
    seed: int,
    sac_kwargs: dict[str, Any] | None,
    progress_bar: bool,
    verbose: int,
) -> tuple[SAC, list[dict[str, Any]]]:
    sac_kwargs = dict(sac_kwargs or {})
    sac_kwargs["buffer_size"] = max(int(sac_kwargs.get("buffer_size", 0)), train_steps)
    sac_kwargs.setdefault("verbose", 0)
    model = SAC("MlpPolicy", _make_env(env_id), seed=seed, device="cpu", **sac_kwargs)
    callback = _CheckpointEvaluation(
        _make_env(env_id),
        checkpoint_freq,
        save_dir / "checkpoints",
        n_eval_episodes,
        deterministic,
        seed + _EVAL_SEED_OFFSET,
        verbose,
    )
    model.learn(train_steps, callback=callback, progress_bar=progress_bar)
    model.save(save_dir / "expert.zip")
    return model, callback.checkpoints


def d4rl_recipe(
    env_id: str,
    prefix: str,
    train_steps: int = 1_000_000,
    n_steps: int = 1_000_000,
    checkpoint_freq: int | None = None,
    n_eval_episodes: int = 10,
    n_trajectories: Sequence[int] = (10, 100),
    datasets: Sequence[str] = RECIPE_DATASETS,
    medium_fraction: float = 1.0 / 3.0,
    deterministic: bool = False,
    seed: int = 0,
    save_dir: str | Path | None = None,
    version: int = 0,
    sac_kwargs: dict[str, Any] | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    overwrite: bool = False,
    progress_bar: bool = False,
    verbose: int = 1,
) -> dict[str, minari.MinariDataset]:
    """
    Make D4RL-style datasets of an environment with an SB3 SAC behaviour policy trained here.

    SAC (``MlpPolicy``) trains for ``train_steps`` steps, saving and evaluating a checkpoint every
    ``checkpoint_freq`` steps under ``save_dir/checkpoints``. With reference scores ``ref_min``/``ref_max``
    (D4RL's where known, otherwise the measured mean returns of random actions and of the final policy),
    the *medium* policy is the first checkpoint whose normalised mean return
    ``(R - ref_min) / (ref_max - ref_min)`` reaches ``medium_fraction`` (the best checkpoint, with a warning,
    if none does). The datasets, with ids ``<prefix>/<name>-v<version>``, are:

    - ``random``: uniform random actions, ``n_steps`` transitions;
    - ``medium``: the medium policy, ``n_steps`` transitions;
    - ``medium-replay``: the SAC replay buffer up to the medium checkpoint (warm-up random steps included);
    - ``expert``: the final policy, ``n_steps`` transitions;
    - ``medium-expert``: ``medium`` followed by ``expert``;
    - ``medium-<N>traj`` for each ``N`` in ``n_trajectories``: the first ``N`` complete episodes of the medium
      policy (those of ``medium``, extended by more episodes when it has fewer), NeoRL-style small datasets.

    A summary (returns of every checkpoint, the chosen one, reference scores, ids) is written to
    ``save_dir/recipe.json``.

    :param env_id: Gymnasium env id with Box observation and action spaces
    :param prefix: namespace of the datasets, e.g. ``local/hopper``
    :param train_steps: SAC training budget in env steps
    :param n_steps: transitions in each of ``random``, ``medium`` and ``expert``
    :param checkpoint_freq: steps between checkpoints; default ``train_steps // 50``
    :param n_eval_episodes: episodes per evaluation (random actions, checkpoints, final policy)
    :param n_trajectories: sizes of the ``medium-<N>traj`` subsets; empty for none
    :param datasets: which of :data:`RECIPE_DATASETS` to write
    :param medium_fraction: normalised return that defines the medium policy (D4RL: about 1/3)
    :param deterministic: collect (and evaluate) with deterministic actions; default stochastic, for coverage
    :param seed: seed of SAC, the resets and the action sampling
    :param save_dir: where checkpoints, ``expert.zip``, ``medium.zip`` and ``recipe.json`` go;
        default ``logs/collect/<env_id>``
    :param version: version ``K`` of the ids ``<prefix>/<name>-vK``
    :param sac_kwargs: extra keyword arguments of ``SAC`` (``buffer_size`` is raised to ``train_steps`` so that
        the replay buffer keeps every transition)
    :param ref_min_score: reference return of a random policy (give both or neither)
    :param ref_max_score: reference return of an expert policy
    :param overwrite: replace existing datasets with the same ids
    :param progress_bar: show progress bars
    :param verbose: 0 for no output, 1 to print checkpoints and choices
    :return: the datasets written, by name (``"medium"``, ``"medium-100traj"``...)
    """
    unknown = set(datasets) - set(RECIPE_DATASETS)
    if unknown:
        raise ValueError(f"Unknown recipe datasets {sorted(unknown)}; choose among {RECIPE_DATASETS}")
    checkpoint_freq = checkpoint_freq or max(1, train_steps // 50)
    if not 1 <= checkpoint_freq <= train_steps:
        raise ValueError(f"Need 1 <= checkpoint_freq <= train_steps, got {checkpoint_freq} and {train_steps}")
    if any(n < 1 for n in n_trajectories):
        raise ValueError(f"n_trajectories must be positive, got {list(n_trajectories)}")
    names = list(datasets) + [f"medium-{n}traj" for n in sorted(set(n_trajectories))]
    ids = {name: f"{prefix.rstrip('/')}/{name}-v{version}" for name in names}
    for dataset_id in ids.values():
        _check_dataset_id(dataset_id, overwrite)
    env = _make_env(env_id)
    if not isinstance(env.action_space, spaces.Box) or not isinstance(env.observation_space, spaces.Box):
        raise ValueError(
            f"The d4rl recipe needs Box observation and action spaces; {env_id} has {env.observation_space} and"
            f" {env.action_space}"
        )
    refs, refs_source = _resolve_ref_scores(env_id, ref_min_score, ref_max_score)
    save_dir = Path(save_dir) if save_dir is not None else Path("logs", "collect", env_id)
    (save_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    log = print if verbose > 0 else (lambda *args, **kwargs: None)

    eval_seed = seed + _EVAL_SEED_OFFSET
    random_returns = evaluate_returns(env, None, n_eval_episodes, seed=eval_seed)
    log(f"random actions: mean return {random_returns.mean():.1f} +/- {random_returns.std():.1f}")
    model, checkpoints = _train_behaviour(
        env_id, train_steps, checkpoint_freq, save_dir, n_eval_episodes, deterministic, seed, sac_kwargs, progress_bar, verbose
    )
    expert_returns = evaluate_returns(env, model, n_eval_episodes, deterministic, eval_seed)
    log(f"final (expert) policy: mean return {expert_returns.mean():.1f} +/- {expert_returns.std():.1f}")
    if refs is None:
        refs = (float(random_returns.mean()), float(expert_returns.mean()))
        refs_source = (
            "measured by this recipe: ref_min_score is the mean return of uniform random actions and ref_max_score"
            f" that of the final SAC policy, over {n_eval_episodes} episodes"
        )
    medium, reached = _choose_medium(checkpoints, refs, medium_fraction)
    log(
        f"medium policy: checkpoint at {medium['timesteps']} steps, mean return {medium['mean_return']:.1f}"
        f" (normalised {medium['normalized']:.2f}; reference scores {refs[0]:.1f} / {refs[1]:.1f}, {refs_source})"
    )
    medium_model = SAC.load(medium["path"], device="cpu")
    shutil.copyfile(medium["path"], save_dir / "medium.zip")

    mode = "deterministic" if deterministic else "stochastic"
    recipe = (
        f"SAC (MlpPolicy) trained for {train_steps} steps with seed {seed}, a checkpoint every {checkpoint_freq} steps"
        f" evaluated with {mode} actions over {n_eval_episodes} episodes; mean returns: random actions"
        f" {random_returns.mean():.1f}, medium checkpoint {medium['mean_return']:.1f}, final policy"
        f" {expert_returns.mean():.1f}. Reference scores {refs[0]:.6g} / {refs[1]:.6g}: {refs_source}."
    )
    writer = _RecipeWriter(env, ids, refs, recipe, n_eval_episodes, deterministic, seed, overwrite, progress_bar)
    if reached:
        med = f"the checkpoint at {medium['timesteps']} steps, the first with normalised return >= {medium_fraction:.2f}"
    else:
        med = f"the best checkpoint ({medium['timesteps']} steps; none reached normalised return {medium_fraction:.2f})"
    medium_details = f"{mode} actions of the medium SAC policy ({med}, mean return {medium['mean_return']:.1f})"
    expert_details = f"{mode} actions of the final SAC policy (mean return {expert_returns.mean():.1f})"
    written = _write_recipe_datasets(
        writer,
        model,
        medium_model,
        medium["timesteps"],
        n_steps,
        datasets,
        n_trajectories,
        medium_details,
        expert_details,
        log,
    )
    summary = {
        "env_id": env_id,
        "seed": seed,
        "train_steps": train_steps,
        "n_steps": n_steps,
        "checkpoint_freq": checkpoint_freq,
        "n_eval_episodes": n_eval_episodes,
        "deterministic": deterministic,
        "ref_min_score": refs[0],
        "ref_max_score": refs[1],
        "ref_scores_source": refs_source,
        "random_mean_return": float(random_returns.mean()),
        "expert_mean_return": float(expert_returns.mean()),
        "medium_checkpoint": medium,
        "checkpoints": checkpoints,
        "datasets": {name: ids[name] for name in written},
    }
    (save_dir / "recipe.json").write_text(json.dumps(summary, indent=2))
    for name, dataset in written.items():
        log(f"wrote {ids[name]}: {dataset.total_episodes} episodes, {dataset.total_steps} steps")
    log(f"checkpoints and summary in {save_dir}")
    env.close()
    return written


def _write_recipe_datasets(
    writer: _RecipeWriter,
    model: SAC,
    medium_model: SAC,
    medium_timesteps: int,
    n_steps: int,
    datasets: Sequence[str],
    n_trajectories: Sequence[int],
    medium_details: str,
    expert_details: str,
    log: Any,
) -> dict[str, minari.MinariDataset]:
    written: dict[str, minari.MinariDataset] = {}
    if "random" in datasets:
        episodes, cut = writer.rollout(None, "random", n_steps=n_steps)
        details = f"{n_steps} steps of uniform random actions"
        written["random"] = writer.write("random", episodes, "uniform-random", details, cut)
    medium_episodes: list[EpisodeBuffer] = []
    medium_cut = False
    if {"medium", "medium-expert"} & set(datasets) or n_trajectories:
        medium_episodes, medium_cut = writer.rollout(medium_model, "medium", n_steps=n_steps)
    if "medium" in datasets:
        written["medium"] = writer.write("medium", medium_episodes, "SAC", f"{n_steps} steps of {medium_details}", medium_cut)
    if "medium-replay" in datasets:
        assert model.replay_buffer is not None
        episodes = _replay_buffer_episodes(model.replay_buffer, medium_timesteps, model.policy)
        details = (
            f"the SAC replay buffer up to the medium checkpoint: {medium_timesteps} transitions,"
            f" the first {model.learning_starts} of them uniform random warm-up actions"
        )
        cut = not model.replay_buffer.dones[medium_timesteps - 1, 0]
        written["medium-replay"] = writer.write("medium-replay", episodes, "SAC", details, cut)
    if {"expert", "medium-expert"} & set(datasets):
        expert_episodes, expert_cut = writer.rollout(model, "expert", n_steps=n_steps)
        if "expert" in datasets:
            details = f"{n_steps} steps of {expert_details}"
            written["expert"] = writer.write("expert", expert_episodes, "SAC", details, expert_cut)
        if "medium-expert" in datasets:
            details = f"{n_steps} steps of {medium_details} followed by {n_steps} steps of {expert_details}"
            # The medium part's cut episode is not the last one: count it with the complete ones.
            episodes = medium_episodes + expert_episodes
            written["medium-expert"] = writer.write("medium-expert", episodes, "SAC", details, expert_cut)
    complete = medium_episodes[:-1] if medium_cut else list(medium_episodes)
    next_episode = len(medium_episodes)
    for n in sorted(set(n_trajectories)):
        if len(complete) < n:
            log(
                f"medium-{n}traj: the medium dataset has {len(complete)} complete episodes,"
                f" collecting {n - len(complete)} more"
            )
            # Continue the medium dataset's reset seeds so that the extra episodes start elsewhere.
            extra, _ = writer.rollout(
                medium_model, f"medium-{n}traj", n_steps=None, n_episodes=n - len(complete), first_episode=next_episode
            )
            next_episode += len(extra)
            complete += extra
        details = f"the first {n} complete episodes of {medium_details}, a NeoRL-style small dataset"
        written[f"medium-{n}traj"] = writer.write(f"medium-{n}traj", complete[:n], "SAC", details)
    return written

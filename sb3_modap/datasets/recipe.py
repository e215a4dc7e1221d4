"""The D4RL recipe: train an SB3 SAC behaviour policy, then write D4RL-style datasets of its checkpoints."""

from __future__ import annotations

import copy
import json
import shutil
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from gymnasium import spaces
from minari.data_collector import EpisodeBuffer
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.utils import set_random_seed

from sb3_modap.common.d4rl import MEDIUM_FRACTION, RECIPE_DATASETS
from sb3_modap.common.env_ids import env_id_of
from sb3_modap.common.exact_resume import EpisodeStartRecorder, restore_training_state, training_state
from sb3_modap.common.save_util import atomic_path
from sb3_modap.datasets.episodes import evaluate_returns, make_env, replay_buffer_episodes, run_episodes
from sb3_modap.datasets.writing import check_dataset_id, resolve_ref_scores, write_dataset

__all__ = ["d4rl_recipe"]

# Evaluation episodes use reset seeds far from the collection ones so they never share initial states.
_EVAL_SEED_OFFSET = 1_000_000
# Files of a resumable training run: its state beside the checkpoints, each checkpoint's replay buffer named by its step
_TRAINING_STATE = "training.json"


def _buffer_name(timesteps: int) -> str:
    return f"replay_buffer_{timesteps}_steps.pkl"


def _training_state_name(timesteps: int) -> str:
    return f"training_state_{timesteps}_steps.pkl"


def _make_training_env(env_id: str) -> gym.Env:
    """The env SAC trains in: recording its episodes' starts, so that a resumed run can rebuild the cut one."""
    return EpisodeStartRecorder(make_env(env_id))


def _json_safe(value: Any) -> Any:
    """``value`` as JSON keeps it (tuples as lists, classes as their repr): how settings are stored and compared."""
    return json.loads(json.dumps(value, default=repr))


class _CheckpointEvaluation(BaseCallback):
    """
    Every ``freq`` steps, save the model and its replay buffer (atomically) and evaluate the model on fixed starts.

    What it has seen is kept in ``save_dir/training.json`` so that an interrupted run resumes from its last checkpoint,
    with the generators and the env's episode of :func:`training_state`. A resumed run's ``resumed`` holds what
    ``learn`` would otherwise lose at its start: the gradient steps the checkpoint owes (SB3 trains after a rollout
    ends) and the zip's action noise (``learn`` resets it). With ``stop_fraction``, training stops at the first
    checkpoint whose normalised mean return reaches it.
    """

    def __init__(
        self,
        eval_env: gym.Env,
        freq: int,
        save_dir: Path,
        n_eval_episodes: int,
        deterministic: bool,
        seed: int,
        verbose: int,
        checkpoints: list[dict[str, Any]] | None = None,
        stop_fraction: float | None = None,
        refs: tuple[float, float] | None = None,
        run_settings: dict[str, Any] | None = None,
        resumed: _ResumedRun | None = None,
    ) -> None:
        super().__init__(verbose)
        self.resumed = resumed
        self.eval_env = eval_env
        self.freq = freq
        self.save_dir = save_dir
        self.n_eval_episodes = n_eval_episodes
        self.deterministic = deterministic
        self.seed = seed
        self.checkpoints: list[dict[str, Any]] = list(checkpoints or [])
        self.stop_fraction = stop_fraction
        self.refs = refs
        self.run_settings = dict(run_settings or {})
        done = self.checkpoints[-1]["timesteps"] if self.checkpoints else 0
        self.next_checkpoint = (done // freq + 1) * freq
        # a run interrupted right after its medium checkpoint stops at once when resumed
        reached = self.checkpoints[-1].get("normalized", -np.inf) if self.checkpoints else -np.inf
        self.stop = stop_fraction is not None and reached >= stop_fraction

    def _on_training_start(self) -> None:
        if self.resumed is None:
            return
        assert isinstance(self.model, SAC)
        # learn() reset the noise process mid-episode; the uninterrupted run's goes on
        self.model.action_noise = self.resumed.action_noise
        # the gradient steps the uninterrupted run took right after the checkpoint's rollout
        if self.resumed.pending_gradient_steps > 0:
            self.model.train(gradient_steps=self.resumed.pending_gradient_steps, batch_size=self.model.batch_size)
        self.resumed = None

    def _on_step(self) -> bool:
        return not self.stop

    def _on_rollout_end(self) -> None:
        # After the rollout's transitions are stored (on_step comes before), so the replay buffer holds exactly
        # num_timesteps of them; num_timesteps, not n_calls, so a resumed run keeps the first one's checkpoint grid.
        if self.num_timesteps < self.next_checkpoint:
            return
        self.next_checkpoint = (self.num_timesteps // self.freq + 1) * self.freq
        checkpoint_dir = self.save_dir / "checkpoints"
        path = checkpoint_dir / f"sac_{self.num_timesteps}_steps.zip"
        with atomic_path(path, "the SAC checkpoint") as tmp:
            self.model.save(tmp)
        buffer = checkpoint_dir / _buffer_name(self.num_timesteps)
        with atomic_path(buffer, "the SAC replay buffer") as tmp:
            assert isinstance(self.model, SAC)
            save_to_pkl(tmp, self.model.replay_buffer)
        returns = evaluate_returns(self.eval_env, self.model, self.n_eval_episodes, self.deterministic, self.seed)
        mean_return = float(returns.mean())
        # taken after the evaluation, and with the gradient steps SB3 takes next, so that a resumed run goes on exactly
        learning = self.num_timesteps > self.model.learning_starts
        gradient_steps = self.model.gradient_steps
        if gradient_steps < 0:
            gradient_steps = self.locals["num_collected_steps"] * self.training_env.num_envs
        resume_path = checkpoint_dir / _training_state_name(self.num_timesteps)
        with atomic_path(resume_path, "the SAC run's generators and episode") as tmp:
            save_to_pkl(tmp, training_state(self.model, gradient_steps if learning else 0))
        checkpoint: dict[str, Any] = {
            "timesteps": self.num_timesteps, "path": str(path), "replay_buffer": str(buffer),
            "training_state": str(resume_path), "mean_return": mean_return,
        }  # fmt: skip
        if self.refs is not None:
            checkpoint["normalized"] = (mean_return - self.refs[0]) / (self.refs[1] - self.refs[0])
        self.checkpoints.append(checkpoint)
        _write_state(self.save_dir, {**self.run_settings, "timesteps": self.num_timesteps, "checkpoints": self.checkpoints})
        # the state names this step's buffer now: older ones are no longer needed (one buffer is all of the run)
        for current, name in ((buffer, _buffer_name), (resume_path, _training_state_name)):
            for old in checkpoint_dir.glob(name(0).replace("0", "*")):
                if old != current:
                    old.unlink()
        if self.verbose > 0:
            norm = f" (normalised {checkpoint['normalized']:.3f})" if "normalized" in checkpoint else ""
            print(f"checkpoint {self.num_timesteps} steps: mean return {returns.mean():.1f} +/- {returns.std():.1f}{norm}")
        if self.stop_fraction is not None and checkpoint.get("normalized", -np.inf) >= self.stop_fraction:
            if self.verbose > 0:
                print(f"normalised return {checkpoint['normalized']:.3f} >= {self.stop_fraction:.3f}: training stops")
            self.stop = True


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


@dataclass
class _RecipeWriter:
    """Runs the recipe's policies and writes its datasets with a shared description of the recipe."""

    env: gym.Env
    ids: dict[str, str]
    refs: tuple[float, float]
    description: str
    n_eval_episodes: int
    deterministic: bool
    seed: int
    overwrite: bool
    progress_bar: bool

    def run(self, policy: SAC | None, name: str, **kwargs: Any) -> tuple[list[EpisodeBuffer], bool]:
        """Run episodes of ``policy`` (``None``: random actions) for the dataset ``name``, from the recipe's seed."""
        set_random_seed(self.seed)
        return run_episodes(
            self.env,
            policy,
            deterministic=self.deterministic,
            seed=self.seed,
            progress_bar=self.progress_bar,
            desc=name,
            **kwargs,
        )

    def write(
        self, name: str, episodes: Sequence[EpisodeBuffer], algorithm_name: str, details: str, cut: bool = False
    ) -> minari.MinariDataset:
        """Write a dataset; ``cut``: its last episode was cut short by the step budget."""
        env_id = env_id_of(self.env) or "the env"
        complete = episodes[:-1] if cut else episodes
        returns = f"{np.mean([np.sum(e.rewards) for e in complete]):.1f}" if complete else "n/a"
        return write_dataset(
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


def _write_state(save_dir: Path, state: dict[str, Any]) -> None:
    with atomic_path(save_dir / _TRAINING_STATE, "the recipe's training state") as tmp:
        tmp.write_text(json.dumps(state, indent=2))


def _resumable_state(save_dir: Path, run_settings: dict[str, Any]) -> dict[str, Any] | None:
    """The training state of an interrupted run with the same settings in ``save_dir``, or ``None`` for a fresh start."""
    state_path = save_dir / _TRAINING_STATE
    if not state_path.exists():
        return None
    try:
        state = json.loads(state_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(
            f"{state_path} is not valid JSON ({exc}); delete it (and {save_dir}/checkpoints) to start over"
        ) from exc
    changed = {key: (state.get(key), value) for key, value in run_settings.items() if state.get(key) != value}
    if changed:
        details = ", ".join(f"{key}: {old!r} there, {new!r} now" for key, (old, new) in changed.items())
        raise ValueError(
            f"{save_dir} holds an interrupted recipe run with other settings ({details}). Use another --output-dir,"
            " or the same settings to resume it."
        )
    if not state.get("checkpoints"):
        return None
    last = state["checkpoints"][-1]
    # (a missing training state only makes the resume inexact, with a warning)
    needed_files = [Path(last["path"]), Path(last.get("replay_buffer", ""))]
    if state.get("finished"):
        needed_files.append(save_dir / "expert.zip")  # used when the budget is not raised
    for needed in needed_files:
        if not needed.exists():
            raise FileNotFoundError(f"{state_path} names {needed}, which is missing: the run cannot resume from it")
    return state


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
    stop_fraction: float | None = None,
    refs: tuple[float, float] | None = None,
) -> tuple[SAC, list[dict[str, Any]]]:
    sac_kwargs = copy.deepcopy(dict(sac_kwargs or {}))  # SB3 adds keys to policy_kwargs: never the caller's dict
    if isinstance(sac_kwargs.get("train_freq"), list):  # JSON's (--sac-kwargs) form of SB3's (n, unit) tuple
        sac_kwargs["train_freq"] = tuple(sac_kwargs["train_freq"])
    sac_kwargs["buffer_size"] = max(int(sac_kwargs.get("buffer_size", 0)), train_steps + _overshoot(env_id, sac_kwargs))
    sac_kwargs.setdefault("verbose", 0)
    run_settings = {
        "env_id": env_id,
        "seed": seed,
        "checkpoint_freq": checkpoint_freq,
        "n_eval_episodes": n_eval_episodes,
        "deterministic": deterministic,
        "sac_kwargs": _json_safe({key: value for key, value in sac_kwargs.items() if key not in ("buffer_size", "verbose")}),
    }
    state = _resumable_state(save_dir, run_settings)
    # finished with at least this budget: nothing to train (a larger budget goes on from the last checkpoint)
    finished = state is not None and bool(state.get("finished")) and state.get("trained_steps", 0) >= train_steps
    resumed = None
    if state is None:
        model = SAC("MlpPolicy", _make_training_env(env_id), seed=seed, device="cpu", **sac_kwargs)
        done = 0
    else:
        done = int(state["timesteps"])
        last = state["checkpoints"][-1]
        # a finished run's final policy is its expert.zip (trained past the last checkpoint when the budget is not on
        # the checkpoint grid); its replay buffer is the last checkpoint's, which holds every medium-replay step
        policy = save_dir / "expert.zip" if finished else Path(last["path"])
        resume_path = Path(last["training_state"]) if "training_state" in last else None
        model, resumed = _resume_sac(
            policy, Path(last["replay_buffer"]), resume_path, env_id, seed, done, sac_kwargs["buffer_size"],
            training_goes_on=not finished,
        )  # fmt: skip
        if verbose > 0:
            print(f"resuming the SAC run in {save_dir} from its checkpoint at {done} steps")
    callback = _CheckpointEvaluation(
        make_env(env_id),
        checkpoint_freq,
        save_dir,
        n_eval_episodes,
        deterministic,
        seed + _EVAL_SEED_OFFSET,
        verbose,
        checkpoints=None if state is None else state["checkpoints"],
        stop_fraction=stop_fraction,
        refs=refs,
        run_settings=run_settings,
        resumed=resumed,
    )
    if not finished:
        model.learn(
            max(train_steps - done, 0), callback=callback, progress_bar=progress_bar, reset_num_timesteps=state is None
        )
        with atomic_path(save_dir / "expert.zip", "the final SAC policy") as tmp:
            model.save(tmp)
        final = {**run_settings, "timesteps": done if state else 0, "checkpoints": callback.checkpoints}
        if callback.checkpoints:
            final["timesteps"] = callback.checkpoints[-1]["timesteps"]
        _write_state(save_dir, {**final, "finished": True, "trained_steps": int(model.num_timesteps)})
    return model, callback.checkpoints


@dataclass
class _ResumedRun:
    """What a run resumed exactly owes at the start of ``learn``: its gradient steps and its action noise."""

    pending_gradient_steps: int
    action_noise: ActionNoise | None


def _overshoot(env_id: str, sac_kwargs: dict[str, Any]) -> int:
    """Steps SAC may take past its budget: it finishes its last rollout, so the replay buffer must hold them too."""
    train_freq = sac_kwargs.get("train_freq", 1)
    frequency, unit = (train_freq, "step") if isinstance(train_freq, int) else tuple(train_freq)
    if unit == "step":
        return int(frequency) - 1
    max_steps = gym.spec(env_id).max_episode_steps
    if max_steps is None:
        raise ValueError(
            f"train_freq={train_freq!r} counts episodes, but {env_id} has no time limit to bound them; count steps"
            " (an int) instead"
        )
    return int(frequency) * int(max_steps)


def _resume_sac(
    path: Path,
    buffer_path: Path,
    state_path: Path | None,
    env_id: str,
    seed: int,
    done: int,
    buffer_size: int,
    training_goes_on: bool = True,
) -> tuple[SAC, _ResumedRun | None]:
    """
    Load the SAC checkpoint at ``path`` with the replay buffer of step ``done``, grown to ``buffer_size`` rows (a
    larger budget than the interrupted run's).

    If training goes on: with the checkpoint's training state at ``state_path``, the interrupted episode is rebuilt
    and the generators restored, so that the run goes on as the uninterrupted one; otherwise (or if the env does not
    replay exactly) the episode the interruption cut is marked truncated, the env restarts, and a warning says so.

    :return: the model and, when resumed exactly, what it owes at the start of ``learn``
    """
    # force_reset=False keeps the zip's last observation, which the rebuilt episode must reach
    model = SAC.load(path, env=_make_training_env(env_id), device="cpu", force_reset=False, buffer_size=buffer_size)
    model.load_replay_buffer(buffer_path)
    buffer = model.replay_buffer
    assert buffer is not None
    held = buffer.buffer_size if buffer.full and buffer.pos == 0 else buffer.pos  # full: exactly its size, no wrap
    if held != done or (buffer.full and buffer.pos != 0):
        raise ValueError(
            f"The replay buffer {buffer_path} holds {buffer.pos} transitions{' (wrapped)' if buffer.full else ''}, the"
            f" checkpoint {done}: they are not of one moment; delete {buffer_path.parent.parent} to start over"
        )
    if buffer.buffer_size < buffer_size:
        # the pickled buffer keeps its own size: grow it, so that the longer run keeps every transition
        for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
            array = getattr(buffer, name)
            grown = np.zeros((buffer_size, *array.shape[1:]), dtype=array.dtype)
            grown[:held] = array[:held]
            setattr(buffer, name, grown)
        buffer.buffer_size, buffer.pos, buffer.full = buffer_size, held, False
    if not training_goes_on:
        return model, None
    why_not: str | None
    if state_path is None:
        why_not = "the checkpoint has no training state (made by an earlier version)"
    elif not state_path.exists():
        why_not = f"its training state {state_path} is missing"
    else:
        state = load_from_pkl(state_path)
        action_noise = copy.deepcopy(model.action_noise)
        why_not = restore_training_state(model, state, done)
        if why_not is None:
            return model, _ResumedRun(int(state["pending_gradient_steps"]), action_noise)
    warnings.warn(
        f"The SAC run resumes from step {done} but not exactly as the uninterrupted run would have: {why_not}. The"
        " env restarts, and an episode the interruption cut is stored as a time-limit truncation.",
        stacklevel=4,
    )
    last = (held - 1) % buffer.buffer_size
    if not buffer.dones[last, 0]:
        # The env restarts here: the interrupted episode ends as a time-limit cut (bootstrapped, not a termination).
        buffer.dones[last, 0] = 1.0
        buffer.timeouts[last, 0] = 1.0
    model._last_obs = None  # type: ignore[assignment]  # learn() then resets the fresh env
    model.set_random_seed(seed + done)
    return model, None


def d4rl_recipe(
    env_id: str,
    prefix: str,
    train_steps: int = 1_000_000,
    n_steps: int = 1_000_000,
    checkpoint_freq: int | None = None,
    n_eval_episodes: int = 10,
    n_trajectories: Sequence[int] = (10, 100),
    datasets: Sequence[str] = RECIPE_DATASETS,
    medium_fraction: float = MEDIUM_FRACTION,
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
    stop_at_medium: bool = False,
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

    The run is resumable: every checkpoint saves the SAC model, its replay buffer, its random generators and how to
    rebuild the env's current episode, and ``save_dir/training.json``, atomically. A rerun with the same settings and
    ``save_dir`` goes on from the last checkpoint exactly as the uninterrupted run would have (for a deterministic
    simulator such as MuJoCo, on the same torch build and thread count); where the episode cannot be rebuilt, a
    warning says so and the cut episode is stored as a time-limit truncation. A larger ``train_steps`` goes on from
    the last checkpoint too (a learning-rate schedule then stretches to the new budget).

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
    :param stop_at_medium: stop training at the first checkpoint that reaches ``medium_fraction`` (needs known
        reference scores; ``expert`` and ``medium-expert`` are then not available)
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
        check_dataset_id(dataset_id, overwrite)
    env = make_env(env_id)
    if not isinstance(env.action_space, spaces.Box) or not isinstance(env.observation_space, spaces.Box):
        raise ValueError(
            f"The d4rl recipe needs Box observation and action spaces; {env_id} has {env.observation_space} and"
            f" {env.action_space}"
        )
    refs, refs_source = resolve_ref_scores(env_id, ref_min_score, ref_max_score)
    if stop_at_medium:
        if refs is None:
            raise ValueError(
                f"stop_at_medium needs reference scores to tell when a checkpoint is medium; {env_id} has none known:"
                " give ref_min_score and ref_max_score (--ref-min-score/--ref-max-score)"
            )
        if {"expert", "medium-expert"} & set(datasets):
            raise ValueError("stop_at_medium ends training at the medium policy: drop 'expert' and 'medium-expert'")
    save_dir = Path(save_dir) if save_dir is not None else Path("logs", "collect", env_id)
    (save_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    log = print if verbose > 0 else (lambda *args, **kwargs: None)

    eval_seed = seed + _EVAL_SEED_OFFSET
    random_returns = evaluate_returns(env, None, n_eval_episodes, seed=eval_seed)
    log(f"random actions: mean return {random_returns.mean():.1f} +/- {random_returns.std():.1f}")
    model, checkpoints = _train_behaviour(
        env_id,
        train_steps,
        checkpoint_freq,
        save_dir,
        n_eval_episodes,
        deterministic,
        seed,
        sac_kwargs,
        progress_bar,
        verbose,
        stop_fraction=medium_fraction if stop_at_medium else None,
        refs=refs,
    )
    expert_returns = evaluate_returns(env, model, n_eval_episodes, deterministic, eval_seed)
    log(f"final (expert) policy: mean return {expert_returns.mean():.1f} +/- {expert_returns.std():.1f}")
    if refs is None:
        if expert_returns.mean() <= random_returns.mean():
            raise ValueError(
                f"The final SAC policy's mean return ({expert_returns.mean():.1f} over {n_eval_episodes} episodes) is not "
                f"above that of random actions ({random_returns.mean():.1f}): the reference scores would be inverted. "
                "Train longer (train_steps, --train-steps) or with other sac_kwargs, or give ref_min_score and "
                f"ref_max_score (--ref-min-score/--ref-max-score). The checkpoints are in {save_dir}."
            )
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
        f"SAC (MlpPolicy) trained for {int(model.num_timesteps)} steps (budget {train_steps}) with seed {seed}, a"
        f" checkpoint every {checkpoint_freq} steps"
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
        "trained_steps": int(model.num_timesteps),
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
    with atomic_path(save_dir / "recipe.json", "the recipe summary") as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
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
    log: Callable[..., None],
) -> dict[str, minari.MinariDataset]:
    written: dict[str, minari.MinariDataset] = {}
    if "random" in datasets:
        episodes, cut = writer.run(None, "random", n_steps=n_steps)
        details = f"{n_steps} steps of uniform random actions"
        written["random"] = writer.write("random", episodes, "uniform-random", details, cut)
    medium_episodes: list[EpisodeBuffer] = []
    medium_cut = False
    if {"medium", "medium-expert"} & set(datasets) or n_trajectories:
        medium_episodes, medium_cut = writer.run(medium_model, "medium", n_steps=n_steps)
    if "medium" in datasets:
        written["medium"] = writer.write("medium", medium_episodes, "SAC", f"{n_steps} steps of {medium_details}", medium_cut)
    if "medium-replay" in datasets:
        assert model.replay_buffer is not None
        episodes = replay_buffer_episodes(model.replay_buffer, medium_timesteps, model.policy)
        details = (
            f"the SAC replay buffer up to the medium checkpoint: {medium_timesteps} transitions,"
            f" the first {model.learning_starts} of them uniform random warm-up actions"
        )
        cut = not model.replay_buffer.dones[medium_timesteps - 1, 0]
        written["medium-replay"] = writer.write("medium-replay", episodes, "SAC", details, cut)
    if {"expert", "medium-expert"} & set(datasets):
        expert_episodes, expert_cut = writer.run(model, "expert", n_steps=n_steps)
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
            extra, _ = writer.run(
                medium_model, f"medium-{n}traj", n_steps=None, n_episodes=n - len(complete), first_episode=next_episode
            )
            next_episode += len(extra)
            complete += extra
        details = f"the first {n} complete episodes of {medium_details}, a NeoRL-style small dataset"
        written[f"medium-{n}traj"] = writer.write(f"medium-{n}traj", complete[:n], "SAC", details)
    return written

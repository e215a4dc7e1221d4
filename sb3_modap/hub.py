"""
Share MoDAP agents on the Hugging Face Hub with rl_zoo3's tools: ``python -m sb3_modap.push_to_hub`` and
``python -m sb3_modap.load_from_hub`` (rl_zoo3's ``push_to_hub``/``load_from_hub`` with ``"modap"`` registered and a
model card that names the dataset and the normalised score). See ``docs/hub.md``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from copy import deepcopy
from pathlib import Path
from pprint import pformat
from typing import Any

import yaml

from sb3_modap.zoo import ALGO, register, with_defaults

__all__ = ["make_model_card", "model_card", "patched_model_card", "push_main", "require_hub"]

_HUB_INSTALL = 'pip install -e ".[hub]"'


def require_hub() -> Any:
    """
    Import rl_zoo3's ``push_to_hub`` module with the installed hub integration.

    rl_zoo3 2.9 imports ``generate_metadata`` from ``huggingface_sb3.push_to_hub``, which its own dependency
    (``sb3-team-hf-integration`` 3.2, the only release, holding the ``huggingface_sb3`` module) names
    ``_generate_metadata``; the older ``huggingface-sb3`` 3.0 keeps the name but pins ``huggingface_hub<1``, which
    ``sb3-team-hf-integration`` cannot use. No released pair imports, so the name is provided here when missing.

    :return: the ``rl_zoo3.push_to_hub`` module
    """
    try:
        # the module: the package's `push_to_hub` attribute is the function of that name
        hf_push = importlib.import_module("huggingface_sb3.push_to_hub")
    except ImportError as exc:
        raise ImportError(f"Sharing on the hub needs sb3-modap's hub extra: {_HUB_INSTALL} ({exc})") from exc
    if not hasattr(hf_push, "generate_metadata") and hasattr(hf_push, "_generate_metadata"):

        def generate_metadata(model_name: str, env_id: str, mean_reward: float, std_reward: float) -> dict[str, Any]:
            return hf_push._generate_metadata(model_name, env_id, mean_reward, std_reward).to_dict()

        hf_push.generate_metadata = generate_metadata  # type: ignore[attr-defined]
    import rl_zoo3.push_to_hub

    return rl_zoo3.push_to_hub


def model_card(
    model: Any,
    env_id: str,
    organization: str,
    mean_reward: float,
    std_reward: float,
    hyperparams: dict[str, Any],
    env_kwargs: dict[str, Any],
    repo_name: str | None = None,
) -> tuple[str, dict[str, Any]]:
    """
    The model card of a MoDAP agent: its dataset, return and normalised score, and the commands that replay and
    retrain it.

    :param model: the trained model (its ``dataset_id`` and ``normalized_score``)
    :param env_id: Gymnasium env id
    :param organization: the hub organisation (or user) of the repository
    :param mean_reward: mean evaluation return
    :param std_reward: its standard deviation
    :param hyperparams: the zoo hyperparameters of the run
    :param env_kwargs: the env's keyword arguments
    :param repo_name: the repository's name when it is not rl_zoo3's default ``modap-<env>``
    :return: the card (markdown) and its metadata (the README's yaml header)
    """
    from huggingface_hub.repocard import metadata_eval_result

    dataset_id = getattr(model, "dataset_id", None) or "unknown"
    score = model.normalized_score(mean_reward)
    score_line = (
        f"D4RL-normalised score **{float(score):.1f}** (100 = the dataset's expert reference return)"
        if score is not None
        else "no normalised score (the dataset has no reference returns)"
    )
    name_flag = f" -name {repo_name}" if repo_name else ""
    metadata: dict[str, Any] = {
        "library_name": "stable-baselines3",
        "tags": [env_id, "offline-reinforcement-learning", "model-based-reinforcement-learning", "sb3-modap", "modap"],
        "datasets": [dataset_id],
        **metadata_eval_result(
            model_pretty_name="MoDAP",
            task_pretty_name="reinforcement-learning",
            task_id="reinforcement-learning",
            metrics_pretty_name="mean_reward",
            metrics_id="mean_reward",
            metrics_value=f"{mean_reward:.2f} +/- {std_reward:.2f}",
            dataset_pretty_name=env_id,
            dataset_id=env_id,
        ),
    }
    if score is not None:
        metrics = metadata["model-index"][0]["results"][0]["metrics"]
        metrics.append({"type": "normalized_score", "value": round(float(score), 2), "name": "normalized_score"})
    card = f"""
# **MoDAP** agent for **{env_id}**, trained offline on `{dataset_id}`

A MoDAP (Model-based Diverse Adaptive Policy learning, Choi et al., IJCAI-24) agent trained with sb3-modap
(Stable-Baselines3 style, RL Zoo integration) on the Minari dataset `{dataset_id}`, without stepping the env.
Evaluated on {env_id}: return {mean_reward:.2f} +/- {std_reward:.2f}; {score_line}.

## Usage (sb3-modap with the RL Zoo)

Install sb3-modap with its hub extra (`{_HUB_INSTALL}` in a clone of sb3-modap), then:

```bash
# download the model into logs/ (rl_zoo3's layout), then replay it
python -m sb3_modap.load_from_hub --algo modap --env {env_id} -orga {organization}{name_flag} -f logs/
python -m sb3_modap.enjoy --algo modap --env {env_id} -f logs/
```

## Training (offline, with the RL Zoo)

```bash
python -m sb3_modap.train --algo modap --env {env_id} -params dataset:"'{dataset_id}'" -f logs/
# upload the model (and a video unless --no-render)
python -m sb3_modap.push_to_hub --algo modap --env {env_id} -f logs/ -orga {organization}{name_flag}
```

`{dataset_id}` must be in the local Minari store (`python -m sb3_modap.collect --help` makes or imports datasets).

## Hyperparameters

```python
{pformat(hyperparams)}
```
"""
    if env_kwargs:
        card += f"""
## Environment arguments

```python
{pformat(env_kwargs)}
```
"""
    return card, metadata


def make_model_card(model: Any, repo_name: str | None = None) -> Callable[..., tuple[str, dict[str, Any]]]:
    """
    :param model: the trained model
    :param repo_name: the repository's name when it is not the default
    :return: a function with the signature of rl_zoo3's ``generate_model_card``, writing :func:`model_card`
    """

    def generate_model_card(
        algo_name: str,
        algo_class_name: str,
        organization: str,
        env_id: str,
        mean_reward: float,
        std_reward: float,
        hyperparams: dict[str, Any],
        env_kwargs: dict[str, Any],
    ) -> tuple[str, dict[str, Any]]:
        return model_card(model, env_id, organization, mean_reward, std_reward, hyperparams, env_kwargs, repo_name)

    return generate_model_card


@contextlib.contextmanager
def patched_model_card(model: Any, repo_name: str | None = None) -> Iterator[Any]:
    """
    rl_zoo3's ``push_to_hub`` module, writing sb3-modap's model card while the context is open.

    :param model: the trained model
    :param repo_name: the repository's name when it is not the default
    :return: the module (its ``package_to_hub`` evaluates, writes the repository folder and uploads it)
    """
    zoo_push = require_hub()
    original = zoo_push.generate_model_card
    zoo_push.generate_model_card = make_model_card(model, repo_name)
    try:
        yield zoo_push
    finally:
        zoo_push.generate_model_card = original


def _parser() -> argparse.ArgumentParser:
    """rl_zoo3's ``push_to_hub`` flags."""
    from huggingface_sb3 import EnvironmentName
    from rl_zoo3.utils import StoreDict

    parser = argparse.ArgumentParser(prog="python -m sb3_modap.push_to_hub", description="Upload a MoDAP agent")
    parser.add_argument("--env", help="Environment ID", type=EnvironmentName, required=True)
    parser.add_argument("-f", "--folder", help="Log folder", type=str, required=True)
    parser.add_argument("--algo", help="RL Algorithm", type=str, default=ALGO, choices=[ALGO])
    parser.add_argument("-n", "--n-timesteps", help="Number of timesteps for the video recording", default=1000, type=int)
    parser.add_argument("--n-eval-episodes", help="Evaluation episodes of the model card", default=10, type=int)
    parser.add_argument("--num-threads", help="Number of threads for PyTorch (-1 to use default)", default=-1, type=int)
    parser.add_argument("--n-envs", help="Number of environments", default=1, type=int)
    parser.add_argument("--exp-id", help="Experiment ID (default: 0: latest, -1: no exp folder)", default=0, type=int)
    parser.add_argument("--verbose", help="Verbose mode (0: no output, 1: INFO)", default=1, type=int)
    parser.add_argument("--no-render", action="store_true", default=False, help="Do not render (no video)")
    parser.add_argument(
        "--deterministic", action="store_true", default=False,
        help="Use deterministic actions (the default here; accepted as in rl_zoo3, excludes --stochastic)",
    )  # fmt: skip
    parser.add_argument("--device", help="PyTorch device to be use (ex: cpu, cuda...)", default="auto", type=str)
    parser.add_argument("--load-best", action="store_true", default=False, help="Load best model instead of last model")
    parser.add_argument("--load-checkpoint", type=int, help="Load the checkpoint of this many gradient steps")
    parser.add_argument("--load-last-checkpoint", action="store_true", default=False, help="Load the last checkpoint")
    parser.add_argument("--stochastic", action="store_true", default=False, help="Use stochastic actions")
    parser.add_argument("--seed", help="Random generator seed", type=int, default=0)
    parser.add_argument("--env-kwargs", type=str, nargs="+", action=StoreDict, help="Keyword arguments of the env")
    parser.add_argument("-orga", "--organization", help="Huggingface hub organization", type=str, required=True)
    parser.add_argument("-name", "--repo-name", help="Huggingface hub repository name, by default 'modap-<env>'", type=str)
    parser.add_argument("-m", "--commit-message", help="Commit message", default="Initial commit", type=str)
    parser.add_argument("--local-repo-path", help="Where the repository folder is built", default="hub", type=str)
    return parser


def push_main(argv: Sequence[str] | None = None) -> str:
    """
    Run ``python -m sb3_modap.push_to_hub``: rl_zoo3's ``push_to_hub`` for MoDAP (load the run's model, evaluate it
    on the env, build the repository folder under ``--local-repo-path`` with sb3-modap's model card, upload it).

    :param argv: the arguments (default ``sys.argv[1:]``), sb3-modap's defaults added (``--algo modap``)
    :return: the repository's URL
    """
    import torch as th
    from huggingface_sb3 import ModelName, ModelRepoId
    from rl_zoo3 import ALGOS, get_saved_hyperparams
    from rl_zoo3.utils import create_test_env, get_model_path
    from stable_baselines3.common.utils import set_random_seed

    register()
    parser = _parser()
    args = parser.parse_args(with_defaults(sys.argv[1:] if argv is None else argv, "push_to_hub"))
    if args.deterministic and args.stochastic:
        parser.error("--deterministic and --stochastic exclude each other")
    env_name = args.env
    _, model_path, log_path = get_model_path(
        args.exp_id, args.folder, args.algo, env_name, args.load_best, args.load_checkpoint, args.load_last_checkpoint
    )
    print(f"Loading {model_path}")
    set_random_seed(args.seed)
    if args.num_threads > 0:
        th.set_num_threads(args.num_threads)
    hyperparams, maybe_stats_path = get_saved_hyperparams(os.path.join(log_path, env_name), test_mode=True)
    env_kwargs: dict[str, Any] = {}
    args_path = Path(log_path, env_name, "args.yml")
    if args_path.is_file():
        with open(args_path) as file:
            env_kwargs = yaml.load(file, Loader=yaml.UnsafeLoader).get("env_kwargs") or {}
    if not args.no_render:
        env_kwargs.update(render_mode="rgb_array")
    if args.env_kwargs is not None:
        env_kwargs.update(args.env_kwargs)
    eval_env = create_test_env(
        env_name.gym_id,
        n_envs=args.n_envs,
        stats_path=maybe_stats_path,
        seed=args.seed,
        log_dir=None,
        should_render=not args.no_render,
        hyperparams=deepcopy(hyperparams),
        env_kwargs=env_kwargs,
    )
    model = ALGOS[args.algo].load(model_path, env=eval_env, device=args.device, seed=args.seed)
    model_name = ModelName(args.algo, env_name)
    repo_id = ModelRepoId(args.organization, args.repo_name or model_name)
    print(f"Uploading to {repo_id}, make sure to have the rights")
    with patched_model_card(model, args.repo_name) as zoo_push:
        return zoo_push.package_to_hub(
            model,
            model_name,
            args.algo,
            type(model).__name__,
            Path(log_path),
            hyperparams,
            env_kwargs,
            env_name,
            eval_env,
            repo_id=repo_id,
            commit_message=args.commit_message,
            is_deterministic=not args.stochastic,
            n_eval_episodes=args.n_eval_episodes,
            token=None,
            local_repo_path=args.local_repo_path,
            video_length=args.n_timesteps,
            generate_video=not args.no_render,
        )

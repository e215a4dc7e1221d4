"""Make Minari datasets from the command line: ``python -m sb3_modap.collect --help``.

Examples::

    # 10k transitions of uniform random actions
    python -m sb3_modap.collect --env Pendulum-v1 --policy random --steps 10000 --dataset-id local/pendulum/random-v0
    # a saved SB3 model, deterministic actions
    python -m sb3_modap.collect --env Hopper-v5 --policy logs/sac_hopper.zip --steps 100000 \\
        --dataset-id local/hopper/sac-v0 --deterministic
    # D4RL-style random / medium / medium-replay / expert / medium-expert / medium-<N>traj datasets
    python -m sb3_modap.collect --recipe d4rl --env Hopper-v5 --dataset-id local/hopper --train-steps 1000000
    # the dataset shipped with sb3-modap (sb3-modap/pendulum/medium-v0)
    python -m sb3_modap.collect --recipe embedded --export-dir sb3_modap/data
    # import data that is not on Minari (docs/datasets.md: which env pairs with which source)
    python -m sb3_modap.collect --from-d4rl hopper-medium-v2.hdf5 --env Hopper-v5 --dataset-id d4rl/hopper/medium-v2
    python -m sb3_modap.collect --from-neorl Hopper-v3-low-100-train.npz --env Hopper-v5 \\
        --env-kwargs '{"exclude_current_positions_from_observation": false}' --dataset-id neorl/hopper/low-100-v0
    python -m sb3_modap.collect --from-npz transitions.npz --env Pendulum-v1 --dataset-id my/pendulum/data-v0
    python -m sb3_modap.collect --from-replay-buffer sac_replay_buffer.pkl --env Hopper-v5 --dataset-id my/hopper/sac-v0
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from sb3_modap.common.d4rl import MEDIUM_FRACTION, RECIPE_DATASETS
from sb3_modap.common.embedded import EMBEDDED_DATASETS, EMBEDDED_RECIPES
from sb3_modap.datasets import collect_dataset, d4rl_recipe
from sb3_modap.datasets.importers import import_d4rl, import_neorl, import_npz, import_replay_buffer

PROG = "python -m sb3_modap.collect"
# Options of the d4rl recipe that `--recipe embedded` fixes.
_RECIPE_OPTIONS = ("train_steps", "steps", "checkpoint_freq", "n_trajectories", "n_eval_episodes", "datasets", "seed")


def make_parser() -> argparse.ArgumentParser:
    """
    :return: the parser of ``python -m sb3_modap.collect``
    """
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Make a Minari dataset (written where Minari keeps them: MINARI_DATASETS_PATH or ~/.minari/datasets).",
        epilog="examples:" + __doc__.split("Examples::", 1)[1] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--env", help="Gymnasium env id (--recipe embedded: default Pendulum-v1)")
    parser.add_argument(
        "--policy", default="random", help="'random' (default) or the path of a model saved by an SB3 algorithm"
    )
    parser.add_argument("--algo", help="algorithm of --policy (sac, td3, ppo, tqc...); default: inferred from the file")
    parser.add_argument(
        "--dataset-id",
        help="id of the new dataset, NAMESPACE/NAME-vK; with --recipe d4rl the namespace of its datasets, e.g. local/hopper",
    )
    parser.add_argument("--steps", type=int, help="transitions to collect (--recipe d4rl: per dataset, default 1000000)")
    parser.add_argument("--episodes", type=int, help="episodes to collect (instead of, or as well as, --steps)")
    parser.add_argument("--deterministic", action="store_true", help="use the policy's deterministic actions")
    parser.add_argument("--seed", type=int, help="seed of resets and action sampling (default 0)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing datasets with the same ids")
    parser.add_argument("--description", help="description metadata (default: says how the data was collected)")
    parser.add_argument("--ref-min-score", type=float, help="reference return of a random policy (default: D4RL's if known)")
    parser.add_argument("--ref-max-score", type=float, help="reference return of an expert policy (default: D4RL's if known)")
    parser.add_argument("--no-progress-bar", action="store_true", help="hide progress bars")

    recipe = parser.add_argument_group("recipes")
    recipe.add_argument(
        "--recipe",
        choices=("d4rl", "embedded"),
        help="d4rl: train SAC and write D4RL-style datasets; embedded: remake the dataset shipped with sb3-modap",
    )
    recipe.add_argument("--train-steps", type=int, help="SAC training steps (default 1000000)")
    recipe.add_argument("--checkpoint-freq", type=int, help="steps between evaluated checkpoints (default train-steps / 50)")
    recipe.add_argument(
        "--n-trajectories", type=int, nargs="*", help="sizes N of the medium-<N>traj subsets (default 10 100; none: empty)"
    )
    recipe.add_argument(
        "--stop-at-medium",
        action="store_true",
        help="stop SAC at the first checkpoint reaching --medium-fraction (no expert datasets then)",
    )
    recipe.add_argument("--n-eval-episodes", type=int, help="episodes per evaluation (default 10)")
    recipe.add_argument("--datasets", nargs="+", choices=RECIPE_DATASETS, help="datasets to write (default all)")
    recipe.add_argument(
        "--medium-fraction", type=float, default=MEDIUM_FRACTION, help="normalised return of the medium policy (default 1/3)"
    )
    recipe.add_argument("--output-dir", help="checkpoints and recipe.json (default logs/collect/<env>)")
    recipe.add_argument("--version", type=int, default=0, help="version K of the recipe's ids <prefix>/<name>-vK (default 0)")
    recipe.add_argument(
        "--sac-kwargs", type=json.loads, help="SAC keyword arguments as JSON, e.g. '{\"learning_rate\": 1e-3}'"
    )
    recipe.add_argument("--export-dir", help="--recipe embedded: also copy the dataset to EXPORT_DIR/<dataset id>")

    imports = parser.add_argument_group("imports (with --env and --dataset-id; docs/datasets.md)")
    sources = imports.add_mutually_exclusive_group()
    for flag, what in IMPORT_SOURCES.items():
        sources.add_argument(flag, metavar="FILE", help=what)
    imports.add_argument("--env-kwargs", type=json.loads, help="gymnasium.make keyword arguments of --env, as JSON")
    imports.add_argument("--obs-columns", help="keep only these observation columns, START:STOP (e.g. 0:27)")
    imports.add_argument(
        "--raw-actions", action="store_true", help="--from-replay-buffer: the buffer holds env actions, not [-1, 1] ones"
    )
    return parser


# The import flags and what each reads.
IMPORT_SOURCES = {
    "--from-d4rl": "a D4RL-layout hdf5 file (observations, actions, rewards, terminals, timeouts, next_observations)",
    "--from-neorl": "a NeoRL data file (.npz: obs, next_obs, action, reward, done, index)",
    "--from-npz": "flat transitions saved with numpy.savez (D4RL's key names, or obs/action/reward/done...)",
    "--from-replay-buffer": "an SB3 replay buffer saved with model.save_replay_buffer (.pkl)",
}


def _run_import(args: argparse.Namespace, parser: argparse.ArgumentParser) -> bool:
    """Run the import the flags ask for; ``False`` when they ask for none."""
    chosen = [(flag, getattr(args, flag[2:].replace("-", "_"))) for flag in IMPORT_SOURCES]
    chosen = [(flag, path) for flag, path in chosen if path is not None]
    if not chosen:
        return False
    flag, path = chosen[0]
    if not args.env or not args.dataset_id:
        parser.error(f"{flag} needs --env and --dataset-id")
    if args.recipe or args.policy != "random" or args.steps or args.episodes:
        parser.error(f"{flag} imports a file: drop --recipe, --policy, --steps and --episodes")
    columns = None
    if args.obs_columns:
        start, _, stop = args.obs_columns.partition(":")
        columns = slice(int(start) if start else None, int(stop) if stop else None)
    kwargs = dict(
        env_kwargs=args.env_kwargs,
        observation_columns=columns,
        ref_min_score=args.ref_min_score,
        ref_max_score=args.ref_max_score,
        description=args.description,
        overwrite=args.overwrite,
    )
    if flag == "--from-replay-buffer":
        kwargs["scaled_actions"] = not args.raw_actions
    importer = {
        "--from-d4rl": import_d4rl,
        "--from-neorl": import_neorl,
        "--from-npz": import_npz,
        "--from-replay-buffer": import_replay_buffer,
    }[flag]
    dataset = importer(path, args.env, args.dataset_id, **kwargs)
    print(f"wrote the Minari dataset {args.dataset_id}: {dataset.total_episodes} episodes, {dataset.total_steps} steps")
    return True


def _fixed_flags(args: argparse.Namespace) -> dict[str, bool]:
    return {
        "--dataset-id": args.dataset_id is not None,
        "--policy": args.policy != "random",
        "--algo": args.algo is not None,
        "--episodes": args.episodes is not None,
        "--deterministic": args.deterministic,
    }


def _run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    progress_bar = not args.no_progress_bar
    if _run_import(args, parser):
        return
    if args.recipe is None:
        if not args.env or not args.dataset_id:
            parser.error("--env and --dataset-id are required")
        if args.steps is None and args.episodes is None:
            parser.error("give --steps (or --episodes)")
        if args.algo is not None and args.policy == "random":
            parser.error("--algo names the algorithm of a saved model: it has no effect with --policy random")
        collect_dataset(
            args.env,
            args.policy,
            args.steps,
            args.dataset_id,
            deterministic=args.deterministic,
            seed=args.seed or 0,
            description=args.description,
            ref_min_score=args.ref_min_score,
            ref_max_score=args.ref_max_score,
            overwrite=args.overwrite,
            n_episodes=args.episodes,
            algo=args.algo,
            progress_bar=progress_bar,
        )
        print(f"wrote the Minari dataset {args.dataset_id}")
        return
    if args.recipe == "embedded":
        given = [f"--{name.replace('_', '-')}" for name in _RECIPE_OPTIONS if getattr(args, name) is not None]
        given += [option for option, value in _fixed_flags(args).items() if value]
        if given:
            parser.error(f"--recipe embedded fixes its settings: drop {', '.join(given)}")
        env_id = args.env or "Pendulum-v1"
        if env_id not in EMBEDDED_DATASETS:
            parser.error(f"no embedded dataset for {env_id}; embedded ones: {EMBEDDED_DATASETS}")
        dataset_id = EMBEDDED_DATASETS[env_id]
        d4rl_recipe(
            **EMBEDDED_RECIPES[dataset_id], save_dir=args.output_dir, overwrite=args.overwrite, progress_bar=progress_bar
        )
        if args.export_dir:
            from minari.storage.datasets_root_dir import get_dataset_path

            target = Path(args.export_dir).joinpath(*dataset_id.split("/"))
            if target.exists():
                shutil.rmtree(target)
            shutil.copytree(get_dataset_path(dataset_id), target)
            print(f"copied {dataset_id} to {target}")
        return
    if not args.env or not args.dataset_id:
        parser.error("--recipe d4rl needs --env and --dataset-id (the namespace of its datasets, e.g. local/hopper)")
    if args.policy != "random" or args.algo or args.episodes:
        parser.error("--recipe d4rl trains its own policy: drop --policy, --algo and --episodes")
    n_trajectories = (10, 100) if args.n_trajectories is None else tuple(args.n_trajectories)
    d4rl_recipe(
        args.env,
        args.dataset_id,
        train_steps=args.train_steps or 1_000_000,
        n_steps=args.steps or 1_000_000,
        checkpoint_freq=args.checkpoint_freq,
        n_eval_episodes=args.n_eval_episodes or 10,
        n_trajectories=n_trajectories,
        # --stop-at-medium has no expert: its default datasets are the others
        datasets=tuple(args.datasets or [name for name in RECIPE_DATASETS if not (args.stop_at_medium and "expert" in name)]),
        medium_fraction=args.medium_fraction,
        deterministic=args.deterministic,
        seed=args.seed or 0,
        save_dir=args.output_dir,
        version=args.version,
        sac_kwargs=args.sac_kwargs,
        ref_min_score=args.ref_min_score,
        ref_max_score=args.ref_max_score,
        overwrite=args.overwrite,
        progress_bar=progress_bar,
        stop_at_medium=args.stop_at_medium,
    )


def main(argv: list[str] | None = None) -> None:
    """
    Run ``python -m sb3_modap.collect``.

    :param argv: command-line arguments (default ``sys.argv[1:]``)
    """
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        _run(args, parser)
    except (ValueError, KeyError, FileExistsError, FileNotFoundError) as exc:
        parser.exit(1, f"{PROG}: error: {exc}\n")


if __name__ == "__main__":
    main(sys.argv[1:])

"""
``python -m sb3_modap.benchmark``: MoDAP against MAPLE-mode over datasets, seeds and a sweep grid.

Each (dataset, method, seed, sweep point) is one job, a Ray task; every seed and method of a dataset (and sweep
point's ensemble settings) starts from one shared, pre-trained ensemble. Results go to ``--results DIR``: one JSON per
job under ``jobs/``, ``table.md``, ``curves.png`` and, for a sweep, ``sweep.png``. Rerunning the same command skips
finished jobs and resumes the others from their last checkpoint. ``docs/benchmark.md`` has the details.

Examples::

    python -m sb3_modap.benchmark --datasets local/hopper/medium-v0 --methods mi maple --seeds 0 1 --results runs/hopper
    python -m sb3_modap.benchmark --datasets sb3-modap/pendulum/medium-v0 --protocol tiny --no-ray --results runs/smoke
    python -m sb3_modap.benchmark --datasets local/hopper/medium-v0 --methods mi --sweep n_models=5,10,20 \\
        rollout_length=1,5,10 --results runs/fig1
    python -m sb3_modap.benchmark --protocol paper --address auto --gpus-per-job 0.25 --datasets mujoco/hopper/medium-v0 ...
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from sb3_modap.benchmark.report import dataset_scores, folder_results, write_reports
from sb3_modap.benchmark.runner import run_suite
from sb3_modap.benchmark.spec import METHODS, PROTOCOLS, build_suite, parse_sweep


def make_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m sb3_modap.benchmark``."""
    from rl_zoo3.utils import StoreDict

    parser = argparse.ArgumentParser(
        prog="python -m sb3_modap.benchmark", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--datasets", nargs="+", required=True, metavar="ID", help="Minari dataset ids")
    parser.add_argument("--methods", nargs="+", default=["mi", "maple"], choices=sorted(METHODS), help="default: mi maple")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument(
        "--protocol", default="cpu", choices=sorted(PROTOCOLS),
        help="preset sizes, steps and evaluation grid: paper (1M steps, the paper's sizes, for GPUs), cpu (reduced "
        "sizes and 50-step rollouts in 5-step segments, 15k steps), tiny (seconds); the flags below override it",
    )  # fmt: skip
    parser.add_argument("--steps", type=int, help="policy gradient steps per job")
    parser.add_argument("--eval-freq", type=int, help="evaluate (and checkpoint) every this many gradient steps")
    parser.add_argument("--eval-episodes", type=int, help="episodes per evaluation")
    parser.add_argument(
        "--checkpoint-freq", type=int, help="checkpoint at the first evaluation this many steps after the last one "
        "(default: every evaluation)",
    )  # fmt: skip
    parser.add_argument(
        "--results", required=True, metavar="DIR", help="results folder (on a shared file system for a cluster)"
    )
    parser.add_argument(
        "-params", "--hyperparams", dest="params", nargs="+", action=StoreDict, default={}, metavar="KEY:VALUE",
        help="MoDAP constructor overrides in rl_zoo3's syntax (values are Python expressions), e.g. diversity_coef:3.0",
    )  # fmt: skip
    parser.add_argument(
        "--sweep",
        nargs="+",
        metavar="KEY=V1,V2",
        help="a grid of constructor settings, e.g. n_models=5,10,20 rollout_length=1,5,10",
    )
    parser.add_argument("--address", help="Ray cluster address (`auto` for the cluster of this node); default: a local Ray")
    parser.add_argument("--no-ray", action="store_true", help="run the jobs one after the other in this process")
    parser.add_argument("--num-cpus", type=int, help="CPUs of the local Ray (default: all cores, one job each)")
    parser.add_argument("--cpus-per-job", type=float, default=1.0)
    parser.add_argument(
        "--max-retries", type=int, default=1,
        help="times Ray reruns a job whose worker or node died (it resumes from its last checkpoint); default 1",
    )  # fmt: skip
    parser.add_argument("--gpus-per-job", type=float, default=0.0, help="GPUs each job reserves (0.25: four jobs per GPU)")
    parser.add_argument(
        "--device", help="torch device of the jobs (default: cuda with --gpus-per-job > 0 or --no-ray, else cpu)"
    )
    parser.add_argument("--ensemble-seed", type=int, default=0, help="seed of the shared ensembles' fits")
    parser.add_argument("--progress-interval", type=float, default=30.0, help="seconds between progress lines")
    parser.add_argument("--dry-run", action="store_true", help="list the jobs and ensembles, run nothing")
    return parser


def main(argv: list[str] | None = None) -> int:
    """
    Run the suite the command line describes, then write its outputs.

    :param argv: the arguments (``None``: ``sys.argv[1:]``)
    :return: the exit status: 0 when every job finished, 1 when one failed
    """
    args = make_parser().parse_args(argv)
    if args.max_retries < 0:
        raise SystemExit(f"--max-retries must be 0 or more, got {args.max_retries}")
    if args.no_ray and args.address:
        raise SystemExit("--no-ray and --address exclude each other")
    # Ray jobs without a GPU of their own run on the CPU: "auto" would put every one on the node's GPU
    device = args.device or ("auto" if args.no_ray or args.gpus_per_job > 0 else "cpu")
    try:
        jobs, ensembles = build_suite(
            args.datasets, args.methods, args.seeds, os.path.abspath(args.results), protocol=args.protocol,
            params=args.params, sweep=parse_sweep(args.sweep), steps=args.steps, eval_freq=args.eval_freq,
            eval_episodes=args.eval_episodes, device=device, ensemble_seed=args.ensemble_seed,
            checkpoint_freq=args.checkpoint_freq,
        )  # fmt: skip
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from exc
    if args.dry_run:
        for spec in ensembles:
            print(f"ensemble {spec.path}: {spec.dataset} {spec.kwargs}")
        for job in jobs:
            print(f"job {job.job_id}: {job.steps} steps, {job.kwargs}")
        return 0
    from sb3_modap.benchmark.job import read_json, write_json

    # every command run into this folder, oldest first (a suite.json of one run, as 0.2.0 wrote it, becomes the first)
    suite_path = os.path.join(args.results, "suite.json")
    previous = read_json(suite_path) or {}
    runs = previous.get("runs", [previous] if previous else [])
    run = {"argv": sys.argv if argv is None else argv, "args": vars(args), "started": time.time()}
    write_json(suite_path, {"runs": [*runs, {**run, "jobs": [j.job_id for j in jobs]}]})
    results = run_suite(
        jobs, ensembles, use_ray=not args.no_ray, address=args.address, cpus_per_job=args.cpus_per_job,
        gpus_per_job=args.gpus_per_job, num_cpus=args.num_cpus, progress_interval=args.progress_interval,
        max_retries=args.max_retries,
    )  # fmt: skip
    # the folder's reports cover every finished job in it, this command's and earlier ones' (other methods, sweeps)
    reported = folder_results(args.results, results)
    if len(reported) > len(results):
        print(f"[benchmark] the reports also cover {len(reported) - len(results)} finished jobs of earlier runs here")
    for path in write_reports(reported, args.results, dataset_scores([r["dataset"] for r in reported if "dataset" in r])):
        print(f"[benchmark] wrote {path}")
    with open(os.path.join(args.results, "table.md")) as file:
        print(file.read(), end="")
    return 1 if any(result.get("status") != "done" for result in results) else 0


if __name__ == "__main__":
    sys.exit(main())

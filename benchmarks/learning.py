"""Learning curves: MAPLE-mode (with and without the 0.25 penalty) and MoDAP on locally made medium datasets.

The long-rollout protocol of the learning diagnostics, run through the benchmark suite (``python -m
sb3_modap.benchmark``): every method and seed of a dataset starts from one shared pre-trained ensemble; each job writes
its normalised-score curve; the suite writes ``table.md`` and ``curves.png``. CPU protocol (reduced sizes and 50-step
model rollouts cut into 5-step segments), about 85 minutes on 2 cores per dataset for 3 methods x 2 seeds x 15k steps::

    python benchmarks/learning.py                                   # Hopper and Walker2d, seeds 0 1
    python benchmarks/learning.py --datasets local/hopper/medium-v0 --steps 22500   # extends finished jobs

An extended job starts from its last checkpoint with fresh model rollouts (a finished job keeps no rollout buffer).

Rerunning the same command resumes unfinished jobs and skips finished ones. The datasets are made with the recipe
(``benchmarks/datasets.md``). Results go to ``benchmarks/results/learning/<dataset>/``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sb3_modap.benchmark.__main__ import main as benchmark_main
from sb3_modap.benchmark.spec import slug

RESULTS = Path(__file__).resolve().parent / "results" / "learning"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", nargs="+", default=["local/hopper/medium-v0", "local/walker2d/medium-v0"])
    parser.add_argument("--seeds", nargs="+", default=["0", "1"])
    parser.add_argument("--steps", default="15000", help="a larger value extends finished jobs from their last checkpoint")
    parser.add_argument("--eval-freq", default="2500")
    parser.add_argument("--no-ray", action="store_true", help="run the jobs one after another in this process")
    args, extra = parser.parse_known_args()
    status = 0
    for dataset in args.datasets:  # one results folder (table, curves, jobs, ensemble) per dataset
        argv = [
            "--datasets", dataset, "--methods", "none", "mi", "maple", "--seeds", *args.seeds,
            "--protocol", "cpu", "--steps", args.steps, "--eval-freq", args.eval_freq, "--eval-episodes", "5",
            "--results", str(RESULTS / slug(dataset)), *(["--no-ray"] if args.no_ray else []), *extra,
        ]  # fmt: skip
        status = max(status, benchmark_main(argv))
    return status


if __name__ == "__main__":
    raise SystemExit(main())

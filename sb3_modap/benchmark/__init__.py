"""
The benchmark suite: MoDAP against MAPLE-mode over datasets, seeds and a sweep grid, on Ray or in-process.

``python -m sb3_modap.benchmark --help`` runs it (``docs/benchmark.md``); the pieces are reusable:
:func:`build_suite` (the jobs and their shared ensembles), :func:`run_job` (one job, anywhere, without Ray),
:func:`pretrain_ensemble`, :func:`run_suite` and :func:`write_reports`.
"""

from sb3_modap.benchmark.job import job_status, pretrain_ensemble, run_job
from sb3_modap.benchmark.report import plot_curves, plot_sweep, write_reports, write_table
from sb3_modap.benchmark.runner import run_suite
from sb3_modap.benchmark.spec import METHODS, PROTOCOLS, EnsembleSpec, JobSpec, build_suite, parse_sweep

__all__ = [
    "METHODS",
    "PROTOCOLS",
    "EnsembleSpec",
    "JobSpec",
    "build_suite",
    "job_status",
    "parse_sweep",
    "plot_curves",
    "plot_sweep",
    "pretrain_ensemble",
    "run_job",
    "run_suite",
    "write_reports",
    "write_table",
]

"""Running a suite: finished jobs skipped, each shared ensemble fitted once before its jobs, jobs on Ray or in-process."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from typing import Any

from sb3_modap.benchmark.job import failed_result, job_status, pretrain_ensemble_safely, run_job_safely, write_json
from sb3_modap.benchmark.spec import EnsembleSpec, JobSpec

Task = tuple[str, Any]  # ("ensemble", EnsembleSpec) or ("job", JobSpec)


def _number(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f}"


def _format_duration(seconds: float) -> str:
    seconds = round(seconds)
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


class Progress:
    """
    Jobs done, running, queued and failed, with an ETA from the mean duration of the jobs finished so far.

    :param total: jobs to run in this session (finished ones excluded)
    :param slots: tasks that run at once
    :param log: where progress lines go
    :param results_dir: ``progress.json`` is kept there too (for watching a run from elsewhere)
    """

    def __init__(self, total: int, slots: int, log: Callable[[str], None], results_dir: str):
        self.total, self.slots, self.log = total, max(1, slots), log
        self.path = os.path.join(results_dir, "progress.json")
        self.start = time.time()
        self.done = self.failed = 0
        self.durations: list[float] = []
        self.pending: dict[str, float | None] = {}  # task name -> when it started running (None: queued)

    def _start_queued(self) -> None:
        # tasks start in submission order as slots free up: the first `slots` pending ones are running
        for name in list(self.pending)[: self.slots]:
            if self.pending[name] is None:
                self.pending[name] = time.time()

    def submitted(self, name: str) -> None:
        self.pending[name] = None
        self._start_queued()

    def finished(self, name: str, ok: bool | None) -> None:
        """``ok`` is ``None`` for a task that is not a job (an ensemble fit)."""
        started = self.pending.pop(name, None)
        self._start_queued()
        if ok is None:
            return
        if ok:
            self.done += 1
            if started is not None:
                self.durations.append(time.time() - started)
        else:
            self.failed += 1

    def eta(self) -> float | None:
        """Seconds left: the queued jobs' mean duration spread over the slots, plus what the running ones have left."""
        remaining = self.total - self.done - self.failed
        if remaining == 0:
            return 0.0
        if not self.durations:
            return None
        mean = sum(self.durations) / len(self.durations)
        ages = [time.time() - started for started in self.pending.values() if started is not None]
        running_left = max((max(mean - age, 0.0) for age in ages), default=0.0)
        queued = max(remaining - len(ages), 0)
        return running_left + mean * math.ceil(queued / self.slots)

    def report(self, waiting: int = 0) -> None:
        """
        Print the progress line (and keep it in ``progress.json``).

        :param waiting: jobs not submitted yet (their ensemble is being fitted), counted as queued
        """
        running = min(len(self.pending), self.slots)
        queued = len(self.pending) - running + waiting
        eta = self.eta()
        eta_text = "unknown (no job finished yet)" if eta is None else _format_duration(eta)
        line = (
            f"[benchmark] {self.done}/{self.total} done, {running} running, {queued} queued, {self.failed} failed; "
            f"elapsed {_format_duration(time.time() - self.start)}, ETA {eta_text}"
        )
        self.log(line)
        write_json(
            self.path,
            {"done": self.done, "running": running, "queued": queued, "failed": self.failed, "total": self.total,
             "eta_s": eta, "updated": time.time(), "line": line},
        )  # fmt: skip


class LocalRunner:
    """Runs the tasks one after the other in this process, in submission order."""

    slots = 1

    def __init__(self) -> None:
        self.queue: list[Task] = []

    def submit(self, task: Task) -> None:
        self.queue.append(task)

    @property
    def pending(self) -> int:
        return len(self.queue)

    def wait(self, timeout: float) -> list[tuple[Task, dict[str, Any]]]:
        task = self.queue.pop(0)
        kind, spec = task
        return [(task, pretrain_ensemble_safely(spec) if kind == "ensemble" else run_job_safely(spec))]

    def close(self) -> None:
        pass


class RayRunner:
    """
    Runs each task as a Ray task: on the cluster at ``address``, or on a local Ray with one worker per core.

    :param address: a Ray cluster address (``None``: start a local Ray)
    :param cpus_per_job: CPUs each task reserves
    :param gpus_per_job: GPUs each task reserves (fractions share a GPU)
    :param num_cpus: CPUs of the local Ray (``None``: all cores)
    """

    def __init__(self, address: str | None, cpus_per_job: float, gpus_per_job: float, num_cpus: int | None = None):
        try:
            import ray
        except ImportError as exc:
            raise SystemExit(
                'Ray is not installed: `pip install -e ".[benchmark]"` (or `pip install ray`), or run with --no-ray.'
            ) from exc
        self.ray = ray
        if address is None:
            ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
        resources = ray.cluster_resources()
        slots = resources.get("CPU", 1) / cpus_per_job if cpus_per_job > 0 else math.inf
        if gpus_per_job > 0:
            slots = min(slots, resources.get("GPU", 0) / gpus_per_job)
            if resources.get("GPU", 0) < gpus_per_job:
                raise SystemExit(f"--gpus-per-job {gpus_per_job}, but the Ray cluster has {resources.get('GPU', 0)} GPUs")
        self.slots = max(1, int(slots))
        # a crashed worker is retried once (the job resumes from its checkpoint); Python errors are results, not retries
        decorate = ray.remote(num_cpus=cpus_per_job, num_gpus=gpus_per_job, max_retries=1)
        self.remote: dict[str, Any] = {"ensemble": decorate(pretrain_ensemble_safely), "job": decorate(run_job_safely)}
        self.refs: dict[Any, Task] = {}

    def submit(self, task: Task) -> None:
        kind, spec = task
        self.refs[self.remote[kind].remote(spec)] = task

    @property
    def pending(self) -> int:
        return len(self.refs)

    def wait(self, timeout: float) -> list[tuple[Task, dict[str, Any]]]:
        ready, _ = self.ray.wait(list(self.refs), num_returns=1, timeout=timeout)
        finished = []
        for ref in ready:
            task = self.refs.pop(ref)
            try:
                finished.append((task, self.ray.get(ref)))
            except Exception as exc:  # the worker died (out of memory, node lost): no result came back
                finished.append((task, {"status": "failed", "error": f"{type(exc).__name__}: {exc}", "traceback": ""}))
        return finished

    def close(self) -> None:
        self.ray.shutdown()


def _name(task: Task) -> str:
    kind, spec = task
    return f"{kind}:{spec.path if kind == 'ensemble' else spec.job_id}"


def run_suite(
    jobs: list[JobSpec],
    ensembles: list[EnsembleSpec],
    use_ray: bool = True,
    address: str | None = None,
    cpus_per_job: float = 1.0,
    gpus_per_job: float = 0.0,
    num_cpus: int | None = None,
    progress_interval: float = 30.0,
    log: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    """
    Run the unfinished jobs of a suite: skip finished ones, resume the others from their checkpoints, pre-train each
    missing shared ensemble once (before the jobs that need it), and keep going when a job fails.

    :param jobs: the jobs (:func:`~sb3_modap.benchmark.spec.build_suite`)
    :param ensembles: the ensembles they share
    :param use_ray: run each task as a Ray task (``False``: one after the other in this process)
    :param address: a Ray cluster address (``None``: a local Ray)
    :param cpus_per_job: CPUs each Ray task reserves
    :param gpus_per_job: GPUs each Ray task reserves
    :param num_cpus: CPUs of the local Ray (``None``: all cores)
    :param progress_interval: seconds between progress lines while nothing finishes
    :param log: where progress lines go
    :return: the result of every job, in the order of ``jobs`` (finished, failed or skipped)
    """
    results: dict[str, dict[str, Any]] = {}
    todo: list[JobSpec] = []
    resumed = 0
    for job in jobs:
        status, result = job_status(job)
        if status == "done":
            assert result is not None
            results[job.job_id] = result
        else:
            todo.append(job)
            resumed += status == "resume"
    by_path = {ensemble.path: ensemble for ensemble in ensembles}
    to_fit = [
        by_path[path] for path in dict.fromkeys(job.ensemble for job in todo if job.ensemble) if not os.path.exists(path)
    ]
    log(
        f"[benchmark] {len(jobs)} jobs: {len(jobs) - len(todo)} finished (skipped), {resumed} to resume from a "
        f"checkpoint, {len(todo) - resumed} to start; {len(to_fit)} shared ensembles to pre-train"
    )
    if not todo:
        return [results[job.job_id] for job in jobs]

    runner: LocalRunner | RayRunner = RayRunner(address, cpus_per_job, gpus_per_job, num_cpus) if use_ray else LocalRunner()
    progress = Progress(len(todo), runner.slots, log, jobs[0].results_dir)
    waiting: dict[str, list[JobSpec]] = {spec.path: [] for spec in to_fit}

    def submit(task: Task) -> None:
        runner.submit(task)
        progress.submitted(_name(task))

    try:
        for spec in to_fit:
            submit(("ensemble", spec))
        for job in todo:
            if job.ensemble in waiting:
                waiting[job.ensemble].append(job)
            else:
                submit(("job", job))
        progress.report(waiting=sum(map(len, waiting.values())))
        last_report = time.time()
        while runner.pending:
            finished = runner.wait(timeout=progress_interval)
            for task, result in finished:
                kind, spec = task
                if kind == "ensemble":
                    progress.finished(_name(task), None)
                    ok = result.get("status") != "failed"
                    fit = f"fitted in {result.get('fit_s', 0):.0f} s" if ok else f"failed: {result.get('error')}"
                    log(f"[benchmark] ensemble {os.path.basename(spec.path)} ({spec.dataset}) {fit}")
                    for job in waiting.pop(spec.path):
                        if ok:
                            submit(("job", job))
                        else:
                            reason = {**result, "error": f"pre-training its ensemble failed: {result.get('error')}"}
                            results[job.job_id] = failed_result(job, reason)
                            progress.finished(_name(("job", job)), False)
                else:
                    if result.get("status") == "failed" and not os.path.exists(spec.result_path):
                        result = failed_result(spec, result)  # a crashed worker wrote nothing
                    results[spec.job_id] = result
                    ok = result.get("status") == "done"
                    progress.finished(_name(task), ok)
                    summary = (
                        f"final score {_number(result.get('final_score'))} at step {result.get('steps')}"
                        if ok
                        else f"FAILED: {result.get('error')}"
                    )
                    log(f"[benchmark] job {spec.job_id}: {summary}")
            if finished or time.time() - last_report >= progress_interval:
                progress.report(waiting=sum(map(len, waiting.values())))
                last_report = time.time()
    finally:
        runner.close()
    return [results[job.job_id] for job in jobs]

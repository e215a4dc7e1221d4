"""Running a suite: finished jobs skipped, each shared ensemble fitted once before its jobs, jobs on Ray or in-process."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from typing import Any

from sb3_modap.benchmark.job import (
    JOB_PROGRESS_FILE,
    failed_result,
    job_status,
    pretrain_ensemble_safely,
    read_json,
    run_job_safely,
    write_json,
)
from sb3_modap.benchmark.spec import EnsembleSpec, JobSpec

Task = tuple[str, Any]  # ("ensemble", EnsembleSpec) or ("job", JobSpec)


def _number(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f}"


def _format_duration(seconds: float) -> str:
    seconds = round(seconds)
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


class Progress:
    """
    Jobs done, running, queued and failed; a line per running task (a job's step, last score, updates/s and ETA from
    its own ``progress.json``; an ensemble's pre-training and for how long); the suite's ETA from the running jobs'
    remaining steps at their own rates and the queued ones' steps at the mean rate.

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
        self.tasks: dict[str, Task] = {}
        self.rates: list[float] = []  # updates/s of the jobs finished in this session

    def _start_queued(self) -> None:
        # tasks start in submission order as slots free up: the first `slots` pending ones are running
        for name in list(self.pending)[: self.slots]:
            if self.pending[name] is None:
                self.pending[name] = time.time()

    def submitted(self, name: str, task: Task | None = None) -> None:
        self.pending[name] = None
        if task is not None:
            self.tasks[name] = task
        self._start_queued()

    def finished(self, name: str, ok: bool | None, result: dict[str, Any] | None = None) -> None:
        """``ok`` is ``None`` for a task that is not a job (an ensemble fit)."""
        started = self.pending.pop(name, None)
        self.tasks.pop(name, None)
        self._start_queued()
        if ok is None:
            return
        if ok:
            self.done += 1
            if started is not None:
                self.durations.append(time.time() - started)
            if result is not None and result.get("updates_per_s"):
                self.rates.append(float(result["updates_per_s"]))
        else:
            self.failed += 1

    def _running(self) -> list[tuple[str, float]]:
        return [(name, started) for name, started in self.pending.items() if started is not None]

    def _job_progress(self, name: str) -> dict[str, Any] | None:
        kind, spec = self.tasks.get(name, ("", None))
        if kind != "job":
            return None
        return read_json(os.path.join(spec.checkpoint_dir, JOB_PROGRESS_FILE))

    def task_lines(self) -> list[str]:
        """One line per running task."""
        lines = []
        for name, started in self._running():
            kind, spec = self.tasks.get(name, (name.split(":", 1)[0], None))
            age = _format_duration(time.time() - started)
            if kind == "ensemble":
                label = os.path.basename(spec.path) if spec is not None else name
                lines.append(f"[benchmark]   ensemble {label}: pre-training, {age} so far")
                continue
            job_id = spec.job_id if spec is not None else name
            progress = self._job_progress(name)
            if progress is None or (progress.get("step", 0) == 0 and progress.get("updates_per_s") is None):
                lines.append(f"[benchmark]   job {job_id}: starting ({age} so far)")
                continue
            score = progress.get("normalized_score")
            score = progress.get("mean_return") if score is None else score
            rate = progress.get("updates_per_s")
            eta = progress.get("eta_s")
            lines.append(
                f"[benchmark]   job {job_id}: step {progress['step']}/{progress['steps']}, last score {_number(score)},"
                f" {_number(rate)} updates/s, ETA {'unknown' if eta is None else _format_duration(eta)}"
            )
        return lines

    def eta(self, waiting_steps: int = 0) -> float | None:
        """
        Seconds left: the running jobs' remaining steps at their own rates, then the queued jobs' steps at the mean
        rate over the slots (the mean duration of finished jobs where no rate is known yet).

        :param waiting_steps: steps of the jobs not submitted yet (their ensemble is being fitted)
        """
        remaining = self.total - self.done - self.failed
        if remaining == 0:
            return 0.0
        running_left: list[float] = []
        rates, unreported = list(self.rates), []
        for name, _ in self._running():
            progress = self._job_progress(name)
            if progress is not None and progress.get("eta_s") is not None:
                running_left.append(float(progress["eta_s"]))
                rates.append(float(progress["updates_per_s"]))
            elif self.tasks.get(name, ("", None))[0] == "job":
                unreported.append(self.tasks[name][1])
        queued = [spec for name, (kind, spec) in self.tasks.items() if kind == "job" and self.pending.get(name) is None]
        if rates:
            rate = sum(rates) / len(rates)
            running_left += [spec.steps / rate for spec in unreported]  # started, no evaluation yet
            queued_s = (sum(spec.steps for spec in queued) + waiting_steps) / rate / self.slots
            return max(running_left, default=0.0) + queued_s
        if not self.durations:
            return None
        mean = sum(self.durations) / len(self.durations)
        ages = [time.time() - started for _, started in self._running()]
        left = max((max(mean - age, 0.0) for age in ages), default=0.0)
        return left + mean * math.ceil(max(remaining - len(ages), 0) / self.slots)

    def report(self, waiting: list[JobSpec] | None = None) -> None:
        """
        Print the progress lines (and keep them in ``progress.json``).

        :param waiting: jobs not submitted yet (their ensemble is being fitted), counted as queued
        """
        waiting = waiting or []
        running = min(len(self.pending), self.slots)
        queued = len(self.pending) - running + len(waiting)
        fitting = sum(1 for name, _ in self._running() if name.startswith("ensemble:"))
        eta = self.eta(sum(spec.steps for spec in waiting))
        eta_text = "unknown (no job has reported a rate yet)" if eta is None else _format_duration(eta)
        jobs_running = running - fitting
        what = f"{jobs_running} running" + (f", {fitting} ensemble(s) pre-training" if fitting else "")
        line = (
            f"[benchmark] {self.done}/{self.total} done, {what}, {queued} queued, {self.failed} failed; "
            f"elapsed {_format_duration(time.time() - self.start)}, ETA {eta_text}"
        )
        tasks = self.task_lines()
        for text in (line, *tasks):
            self.log(text)
        write_json(
            self.path,
            {"done": self.done, "running": jobs_running, "pretraining": fitting, "queued": queued,
             "failed": self.failed, "total": self.total, "eta_s": eta, "updated": time.time(), "line": line,
             "tasks": tasks,
             "jobs": {name.split(":", 1)[1]: self._job_progress(name) for name, _ in self._running()
                      if name.startswith("job:")}},
        )  # fmt: skip


class LocalRunner:
    """Runs the tasks one after the other in this process, in submission order."""

    slots = 1
    description = "no Ray: one task at a time in this process"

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
    :param max_retries: times a task whose worker or node died is rerun (a job resumes from its checkpoint)
    """

    def __init__(
        self,
        address: str | None,
        cpus_per_job: float,
        gpus_per_job: float,
        num_cpus: int | None = None,
        max_retries: int = 1,
    ):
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
        nodes = [node for node in ray.nodes() if node.get("Alive")]
        self.description = (
            f"Ray at {address or 'a local instance'}: {len(nodes)} node(s), {resources.get('CPU', 0):g} CPUs,"
            f" {resources.get('GPU', 0):g} GPUs; {self.slots} task(s) at once"
        )
        # a crashed worker is retried (the job resumes from its checkpoint); Python errors are results, not retries
        decorate = ray.remote(num_cpus=cpus_per_job, num_gpus=gpus_per_job, max_retries=max_retries)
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
    max_retries: int = 1,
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
    :param max_retries: times Ray reruns a task whose worker or node died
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

    runner: LocalRunner | RayRunner = (
        RayRunner(address, cpus_per_job, gpus_per_job, num_cpus, max_retries) if use_ray else LocalRunner()
    )
    log(f"[benchmark] {runner.description}")
    progress = Progress(len(todo), runner.slots, log, jobs[0].results_dir)
    waiting: dict[str, list[JobSpec]] = {spec.path: [] for spec in to_fit}

    def submit(task: Task) -> None:
        runner.submit(task)
        progress.submitted(_name(task), task)

    try:
        for spec in to_fit:
            submit(("ensemble", spec))
        for job in todo:
            if job.ensemble in waiting:
                waiting[job.ensemble].append(job)
            else:
                submit(("job", job))
        progress.report(waiting=[job for jobs in waiting.values() for job in jobs])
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
                    if result.get("status") == "failed" and "job_id" not in result:
                        # a worker that died on every attempt returned nothing of the job (an earlier attempt's
                        # JSON may be there): the failure becomes the job's result, named, so the report lists it
                        result = failed_result(spec, result)
                    results[spec.job_id] = result
                    ok = result.get("status") == "done"
                    progress.finished(_name(task), ok, result)
                    summary = (
                        f"final score {_number(result.get('final_score'))} at step {result.get('steps')}"
                        if ok
                        else f"FAILED: {result.get('error')}"
                    )
                    log(f"[benchmark] job {spec.job_id}: {summary}")
            if finished or time.time() - last_report >= progress_interval:
                progress.report(waiting=[job for jobs in waiting.values() for job in jobs])
                last_report = time.time()
    finally:
        runner.close()
    return [results[job.job_id] for job in jobs]

"""The suite under faults, on a local Ray and on a 2-node Ray cluster on this machine: a killed worker, a killed
driver and a lost node each lose nothing, and the resumed jobs end with the curves of runs that were never
interrupted."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import minari
import pytest
from test_modap import make_pendulum_dataset

from sb3_modap import MoDAP
from sb3_modap.benchmark import build_suite, run_suite

# tiny jobs slowed down to a few seconds each (larger minibatches, more evaluation episodes), so that a fault lands mid-job
STEPS, EVAL_FREQ, EPISODES, PARAMS = 200, 25, 2, {"batch_size": 256}
SHORT = ["--protocol", "tiny", "--steps", str(STEPS), "--eval-freq", str(EVAL_FREQ), "--eval-episodes", str(EPISODES)]
SHORT += ["--checkpoint-freq", str(EVAL_FREQ), "-params", "batch_size:256"]


@pytest.fixture(scope="module")
def dataset() -> minari.MinariDataset:
    return make_pendulum_dataset()


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory) -> dict[str, list[float]]:
    """The curves of the same jobs run without a fault, in this process."""
    results = tmp_path_factory.mktemp("reference")
    jobs, ensembles = build_suite(
        [dataset.spec.dataset_id], ["mi", "maple"], [0], str(results), protocol="tiny", params=PARAMS, steps=STEPS,
        eval_freq=EVAL_FREQ, eval_episodes=EPISODES, checkpoint_freq=EVAL_FREQ,
    )  # fmt: skip
    return {r["job_id"]: [p["mean_return"] for p in r["curve"]] for r in run_suite(jobs, ensembles, use_ray=False, log=print)}


def command(dataset, results: Path, *extra: str) -> list[str]:
    line = [sys.executable, "-m", "sb3_modap.benchmark", "--datasets", dataset.spec.dataset_id, "--methods", "mi", "maple"]
    return [*line, "--seeds", "0", "--results", str(results), "--progress-interval", "2", *SHORT, *extra]


def job_progress(results: Path) -> dict[str, dict]:
    found = {}
    for path in (results / "jobs").glob("*/progress.json"):
        try:
            found[path.parent.name] = json.loads(path.read_text())
        except (json.JSONDecodeError, FileNotFoundError):
            continue  # being replaced
    return found


def wait_for(condition, process: subprocess.Popen, timeout: float = 300.0) -> dict:
    deadline = time.time() + timeout
    while time.time() < deadline:
        found = condition()
        if found:
            return found
        if process.poll() is not None:
            out = process.stdout.read() if process.stdout else ""
            raise AssertionError(f"the suite ended (rc {process.returncode}) before the fault: {out[-3000:]}")
        time.sleep(0.2)
    process.kill()
    out = process.stdout.read() if process.stdout else ""
    raise AssertionError(f"timed out waiting for the jobs to reach the fault's step: {out[-3000:]}")


def past_step(results: Path, step: int, attempt: int = 1):
    def condition():
        return {job: p for job, p in job_progress(results).items() if p["step"] >= step and p["attempt"] == attempt}

    return condition


def final_curves(results: Path) -> dict[str, dict]:
    return {path.stem: json.loads(path.read_text()) for path in (results / "jobs").glob("*.json")}


def check_against_reference(results: Path, reference: dict[str, list[float]]) -> dict[str, dict]:
    finished = final_curves(results)
    assert sorted(finished) == sorted(reference)
    for job_id, result in finished.items():
        assert result["status"] == "done", result.get("error")
        assert [p["step"] for p in result["curve"]] == list(range(0, STEPS + 1, EVAL_FREQ))
        assert [p["mean_return"] for p in result["curve"]] == reference[job_id], job_id
    assert (results / "table.md").exists() and (results / "curves.png").stat().st_size > 0
    return finished


ENV = dict(os.environ, OMP_NUM_THREADS="1")


@pytest.mark.slow
def test_killed_driver_resumes_exactly(dataset, reference, tmp_path):
    """SIGKILL of the suite's own process (no Ray: the jobs run in it) mid-job; the same command then resumes."""
    results = tmp_path / "results"
    process = subprocess.Popen(
        command(dataset, results, "--no-ray"), env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    wait_for(past_step(results, 2 * EVAL_FREQ), process)
    process.send_signal(signal.SIGKILL)
    process.wait()
    rerun = subprocess.run(command(dataset, results, "--no-ray"), env=ENV, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stdout[-3000:] + rerun.stderr[-3000:]
    assert "1 to resume from a checkpoint" in rerun.stdout, rerun.stdout
    finished = check_against_reference(results, reference)
    assert max(result["attempts"] for result in finished.values()) == 2


@pytest.fixture
def cluster():
    """A head and a worker node of 1 CPU each, on this machine (Ray's own multi-node test set-up)."""
    pytest.importorskip("ray", reason="Ray is the benchmark extra: pip install -e '.[benchmark]'")
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    yield cluster
    cluster.shutdown()


@pytest.mark.slow
def test_cluster_killed_worker_and_lost_node(dataset, reference, cluster, tmp_path):
    """Two jobs over two nodes through --address: a job's worker is SIGKILLed mid-run, then the worker node is removed
    (with whatever runs on it). Ray retries, the jobs resume from their checkpoints, and the curves equal the
    uninterrupted ones."""
    results = tmp_path / "results"
    process = subprocess.Popen(
        command(dataset, results, "--address", cluster.address, "--max-retries", "3"),
        env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip

    def one_mid_run() -> dict:
        # a job that has checkpointed and has steps left: killing it must cost a resume
        progress = job_progress(results)
        return {job: p for job, p in progress.items() if EVAL_FREQ <= p.get("checkpointed_step", 0) <= STEPS - 2 * EVAL_FREQ}

    killed_job, killed = next(iter(wait_for(one_mid_run, process).items()))
    os.kill(killed["pid"], signal.SIGKILL)

    # the killed job resumes (a second attempt reports, or has already finished), then the worker node goes
    def resumed() -> bool:
        progress = job_progress(results).get(killed_job, {})
        return progress.get("attempt", 1) >= 2 or (results / "jobs" / f"{killed_job}.json").exists()

    wait_for(resumed, process)
    worker_node = next(node for node in cluster.list_all_nodes() if node is not cluster.head_node)
    cluster.remove_node(worker_node)
    out, _ = process.communicate(timeout=400)
    assert process.returncode == 0, out[-4000:]
    finished = check_against_reference(results, reference)
    assert finished[killed_job]["attempts"] >= 2
    # progress lines a user reads: one per running job, with its step, score, rate and ETA
    assert "updates/s, ETA" in out and f"job {killed_job}: step" in out


def test_corrupted_checkpoint_is_an_error_not_a_result(dataset, tmp_path, monkeypatch):
    """A checkpoint zip that cannot be read fails the job with an error naming it and what to do; it is never read as a
    shorter run. After the folder is deleted, the job runs again from scratch."""
    jobs, ensembles = build_suite(
        [dataset.spec.dataset_id], ["maple"], [0], str(tmp_path), protocol="tiny", steps=50, eval_freq=25,
        eval_episodes=1,
    )  # fmt: skip
    train = MoDAP.train

    def crash_after_the_first_checkpoint(self, gradient_steps, batch_size=256):
        if self.num_timesteps >= 30:
            raise RuntimeError("killed")
        return train(self, gradient_steps, batch_size)

    monkeypatch.setattr(MoDAP, "train", crash_after_the_first_checkpoint)
    [crashed] = run_suite(jobs, ensembles, use_ray=False, log=lambda line: None)
    assert crashed["status"] == "failed" and crashed["host"]
    monkeypatch.setattr(MoDAP, "train", train)
    checkpoint = Path(jobs[0].checkpoint_dir) / "model.zip"
    checkpoint.write_bytes(checkpoint.read_bytes()[:100])  # truncated, as a disk fault would leave it
    [failed] = run_suite(jobs, ensembles, use_ray=False, log=lambda line: None)
    assert failed["status"] == "failed"
    assert str(checkpoint) in failed["error"] and "delete" in failed["error"]
    shutil.rmtree(jobs[0].checkpoint_dir)
    [result] = run_suite(jobs, ensembles, use_ray=False, log=lambda line: None)
    assert result["status"] == "done" and result["resumed_from"] is None and result["steps"] == 50

"""The benchmark suite: ``python -m sb3_modap.benchmark`` on a local Ray, resume, failure isolation and the outputs."""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import minari
import numpy as np
import pandas as pd
import pytest
from matplotlib.axes import Axes
from test_modap import make_pendulum_dataset

from helpers import load_script
from sb3_modap import MoDAP
from sb3_modap.benchmark import build_suite, parse_sweep, run_suite, write_reports
from sb3_modap.benchmark.__main__ import main
from sb3_modap.benchmark.job import saves_model_buffer
from sb3_modap.benchmark.report import (
    data_level_rows,
    dataset_scores,
    episodes_below_level,
    folder_results,
    late_scores,
    with_trained_actor_results,
)
from sb3_modap.benchmark.spec import resolved_settings
from sb3_modap.common.data import load_offline_data
from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.modap.policies import MlpGruPolicy

ROOT = Path(__file__).resolve().parents[1]

# the tiny protocol, shorter: 50 gradient steps, evaluated at 0, 25 and 50
SHORT = ["--protocol", "tiny", "--steps", "50", "--eval-freq", "25", "--eval-episodes", "1"]


@pytest.fixture(scope="module")
def dataset() -> minari.MinariDataset:
    return make_pendulum_dataset()


def job_results(results_dir: Path) -> list[dict]:
    return [json.loads(path.read_text()) for path in sorted((results_dir / "jobs").glob("*.json"))]


# about 55 s on 2 cores, of which ~6 s start Ray and ~10 s import torch and SB3 in its workers
@pytest.mark.slow
def test_ray_suite_then_rerun_skips(dataset, tmp_path):
    pytest.importorskip("ray", reason="Ray is the benchmark extra: pip install -e '.[benchmark]'")
    results = tmp_path / "results"
    command = [sys.executable, "-m", "sb3_modap.benchmark", "--datasets", dataset.spec.dataset_id, "--methods", "mi", "maple"]
    command += ["--seeds", "0", "--results", str(results), "--num-cpus", "2", "--progress-interval", "5", *SHORT]
    command += ["-params", "diversity_coef:2.0"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    start = time.time()
    # a loaded machine starts Ray's workers slowly: minutes, not seconds
    first = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900)
    first_s = time.time() - start
    assert first.returncode == 0, first.stdout[-4000:] + first.stderr[-4000:]
    assert "2/2 done, 0 running, 0 queued, 0 failed" in first.stdout
    jobs = job_results(results)
    assert [(job["method"], job["status"]) for job in jobs] == [("maple", "done"), ("mi", "done")]
    maple, mi = jobs
    assert (maple["regularizer"], maple["uncertainty_penalty"]) == (None, 0.25)
    assert (mi["regularizer"], mi["uncertainty_penalty"], mi["diversity_coef"]) == ("MutualInformationRegularizer", 0.0, 2.0)
    for job in jobs:
        assert [point["step"] for point in job["curve"]] == [0, 25, 50]
        assert job["steps"] == 50 and job["final_score"] == job["curve"][-1]["normalized_score"]
        assert job["provenance"]["sb3_modap"] and job["updates_per_s"] > 0
    # one shared ensemble for both methods
    assert len(list((results / "ensembles").glob("*.pt"))) == 1
    assert {job["settings"]["ensemble"] for job in jobs} == {str(next((results / "ensembles").glob("*.pt")))}
    assert (results / "curves.png").stat().st_size > 0
    assert "MoDAP (mi)" in (results / "table.md").read_text()

    mtimes = [path.stat().st_mtime for path in sorted((results / "jobs").glob("*.json"))]
    start = time.time()
    second = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    second_s = time.time() - start
    assert second.returncode == 0, second.stderr[-4000:]
    assert "2 jobs: 2 finished (skipped), 0 to resume from a checkpoint, 0 to start" in second.stdout
    assert [path.stat().st_mtime for path in sorted((results / "jobs").glob("*.json"))] == mtimes
    # nothing to run: Ray is not even started
    assert "Started a local Ray instance" not in second.stdout + second.stderr
    print(f"Ray suite: {first_s:.1f} s, rerun {second_s:.1f} s")


def test_resume_from_checkpoint(dataset, tmp_path, monkeypatch):
    jobs, ensembles = build_suite(
        [dataset.spec.dataset_id], ["mi"], [0], str(tmp_path), protocol="tiny", steps=100, eval_freq=25, eval_episodes=1,
        checkpoint_freq=50,
    )  # fmt: skip
    train, calls = MoDAP.train, []

    def failing_train(self, gradient_steps, batch_size=256):
        calls.append(self.num_timesteps)
        if len(calls) > 80 and not os.environ.get("RESUMED"):
            raise RuntimeError("node lost")
        return train(self, gradient_steps, batch_size)

    monkeypatch.setattr(MoDAP, "train", failing_train)
    [failed] = run_suite(jobs, ensembles, use_ray=False, log=lambda line: None)
    assert failed["status"] == "failed" and failed["error"] == "RuntimeError: node lost"
    assert "failing_train" in failed["traceback"]
    assert json.loads(Path(jobs[0].result_path).read_text())["status"] == "failed"
    # the checkpoint's buffer is named by its step, so a resumed model is never paired with another step's buffer
    saved = sorted(os.listdir(jobs[0].checkpoint_dir))
    assert ("model_buffer-50.pkl" in saved) == saves_model_buffer(MoDAP) and "model.zip" in saved

    monkeypatch.setenv("RESUMED", "1")
    calls.clear()
    [result] = run_suite(jobs, ensembles, use_ray=False, log=lambda line: None)
    assert result["status"] == "done", result.get("traceback")
    # resumed from the last checkpoint (step 50: the evaluation at 75 was not one): the last 50 steps trained again
    assert result["resumed_from"] == 50 and calls[0] == 50 and len(calls) == 50
    assert result["attempts"] == 2 and result["trained_steps"] == 100
    assert [point["step"] for point in result["curve"]] == [0, 25, 50, 75, 100]
    # episode lengths survive the resume, in the result and in SB3's evaluations.npz (no zero placeholders)
    lengths = [point["lengths"] for point in result["curve"]]
    assert all(len(episodes) == 1 and episodes[0] > 0 for episodes in lengths)
    saved_lengths = np.load(os.path.join(jobs[0].checkpoint_dir, "evaluations.npz"))["ep_lengths"]
    np.testing.assert_array_equal(saved_lengths, lengths)
    assert result["model_buffer"] == ("restored" if saves_model_buffer(MoDAP) else "regenerated")
    # a finished job keeps its model and its logs, not its rollouts
    assert sorted(os.listdir(jobs[0].checkpoint_dir)) == ["evaluations.npz", "logs", "model.zip", "state.json"]
    # SB3's CSV log, at each iteration's end (50 steps) and evaluation, one folder per attempt: the first one is kept
    logs = Path(jobs[0].checkpoint_dir, "logs")
    assert sorted(os.listdir(logs)) == ["from-000000000", "from-000000050"]
    first, second = (pd.read_csv(logs / name / "progress.csv") for name in sorted(os.listdir(logs)))
    assert 50 in set(first["train/n_updates"]) and first["train/n_updates"].max() < 100
    assert 100 in set(second["train/n_updates"]) and second["train/n_updates"].min() > 50
    assert "eval/mean_reward" in second.columns
    assert {"train/critic_loss", "rollout/reward_mean", "dynamics/mle_loss"} <= set(second.columns)


def test_off_grid_last_evaluation(dataset, tmp_path):
    # a run that does not end on the evaluation grid is evaluated at its last step, in the result and in SB3's npz
    jobs, ensembles = build_suite(
        [dataset.spec.dataset_id], ["none"], [0], str(tmp_path), protocol="tiny", steps=30, eval_freq=25,
        eval_episodes=1, params={"actor_average_tau": 0.0},
    )  # fmt: skip
    [result] = run_suite(jobs, ensembles, use_ray=False, log=lambda line: None)
    assert result["status"] == "done", result.get("traceback")
    assert [point["step"] for point in result["curve"]] == [0, 25, 30]
    saved = np.load(os.path.join(jobs[0].checkpoint_dir, "evaluations.npz"))
    np.testing.assert_array_equal(saved["timesteps"], [0, 25, 30])
    np.testing.assert_array_equal(saved["ep_lengths"], [point["lengths"] for point in result["curve"]])
    assert "trained_actor_normalized_score" not in result["curve"][-1]


def test_averaged_actor_jobs_evaluate_the_trained_actor_beside_it(dataset, tmp_path):
    """With ``actor_average_tau`` a job's curve also scores the trained actor, on the same starts: at step 0 the two
    are one actor, so the two scores agree there."""
    jobs, ensembles = build_suite(
        [dataset.spec.dataset_id], ["none"], [0], str(tmp_path), protocol="tiny", steps=50, eval_freq=25,
        eval_episodes=1, params={"actor_average_tau": 0.05},
    )  # fmt: skip
    [result] = run_suite(jobs, ensembles, use_ray=False, log=lambda line: None)
    assert result["status"] == "done", result.get("traceback")
    first, last = result["curve"][0], result["curve"][-1]
    assert first["trained_actor_mean_return"] == pytest.approx(first["mean_return"])
    assert last["trained_actor_mean_return"] != pytest.approx(last["mean_return"], abs=1e-6)
    table = open(write_reports([result], str(tmp_path))[0]).read()
    assert "frozen models (none), trained actor" in table and "frozen models (none) |" in table
    listed = with_trained_actor_results([result])
    assert [r["method"] for r in listed] == ["none", "none:trained-actor"]
    assert listed[1]["final_return"] == last["trained_actor_mean_return"]
    # the per-episode returns are the averaged actor's: the trained actor's row does not carry them
    assert "returns" in listed[0]["curve"][-1] and "returns" not in listed[1]["curve"][-1]
    assert [r["method"] for r in with_trained_actor_results(listed)] == ["none", "none:trained-actor"]  # once


def test_episodes_below_the_data_level_from_when_a_seed_reached_it_and_the_late_median_episode():
    """Each episode is scored with its job's own normalisation (from its curve), counted from the seed's first
    evaluation at the data's level on, per sweep point; a trained-actor row (no per-episode returns) counts nothing."""

    def job(seed: int, returns: list[list[float]], scale: float) -> dict:
        curve = [
            dict(
                step=10 * i,
                returns=r,
                mean_return=float(np.mean(r)),
                normalized_score=scale * float(np.mean(r)),
                trained_actor_mean_return=0.0,
                trained_actor_normalized_score=0.0,
            )
            for i, r in enumerate(returns)
        ]
        return dict(job_id=f"j{seed}", dataset="d", method="mi", seed=seed, point={"x": 1}, status="done", curve=curve)

    # level 40: seed 0 reaches it at step 10 (mean 50), then one episode of four is below 20; seed 1 (returns in
    # other units, the same scores) the same; seed 2 never reaches it and counts nothing
    results = [
        job(0, [[0, 0], [100, 0], [100, 100]], 1.0),
        job(1, [[0, 0], [10, 0], [10, 10]], 10.0),
        job(2, [[0, 0], [10, 0], [20, 0]], 1.0),
    ]
    [row] = episodes_below_level(results, {"d": 40.0})
    assert (row["point"], row["below"], row["episodes"]) == ("x=1", 2, 8)
    assert episodes_below_level(results, {"d": 40.0}, fraction=0.1)[0]["below"] == 2  # 0 < 4: still below
    assert episodes_below_level(results, {"d": 200.0}) == []  # no seed at the level
    trained_actors = with_trained_actor_results(results)[3:]
    assert len(trained_actors) == 3 and episodes_below_level(trained_actors, {"d": 40.0}) == []
    # from step 10 on: seed 0's episodes 100, 0, 100, 100 (median 100, mean of evaluations 75); seed 1 the same in
    # other units; seed 2's 10, 0, 20, 0 (median 5)
    late = {row["seed"]: row for row in late_scores(results, 10)}
    assert [(late[s]["median_episode"], late[s]["mean"], late[s]["evaluations"]) for s in (0, 1, 2)] == [
        (100.0, 75.0, 2), (100.0, 75.0, 2), (5.0, 7.5, 2)]  # fmt: skip
    assert late_scores(results, 30) == []
    assert {row["median_episode"] for row in late_scores(trained_actors, 10)} == {None}


def test_failure_isolation_and_shared_ensemble(dataset, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SB3_MODAP_OFFLINE", "1")
    fit, fits = DynamicsEnsemble.fit, []

    def counting_fit(self, *args, **kwargs):
        fits.append(self.n_init_models)
        return fit(self, *args, **kwargs)

    monkeypatch.setattr(DynamicsEnsemble, "fit", counting_fit)
    results = tmp_path / "results"
    argv = ["--datasets", dataset.spec.dataset_id, "test/missing/none-v0", "--methods", "mi", "none", "--seeds", "0"]
    status = main([*argv, "--results", str(results), "--no-ray", *SHORT])
    assert status == 1
    jobs = {(job["dataset"], job["method"]): job for job in job_results(results)}
    assert len(jobs) == 4
    for method in ("mi", "none"):
        assert jobs[(dataset.spec.dataset_id, method)]["status"] == "done"
        missing = jobs[("test/missing/none-v0", method)]
        assert missing["status"] == "failed"
        assert missing["error"].startswith("pre-training its ensemble failed") and "test/missing/none-v0" in missing["error"]
    # the good dataset's ensemble was fitted once for both methods
    assert fits == [3]
    table = (results / "table.md").read_text()
    assert "2 failed job(s)" in table and "test/missing/none-v0" in table
    assert f"| `{dataset.spec.dataset_id}` | MoDAP (mi) |" in table
    assert "0 failed" not in capsys.readouterr().out.splitlines()[-1]

    # a rerun reuses the saved ensemble and the finished jobs, and retries the failed ones
    ensemble = next((results / "ensembles").glob("*.pt"))
    mtime = ensemble.stat().st_mtime
    assert main([*argv, "--results", str(results), "--no-ray", *SHORT]) == 1
    assert fits == [3] and ensemble.stat().st_mtime == mtime
    assert "2 finished (skipped), 0 to resume from a checkpoint, 2 to start" in capsys.readouterr().out

    # another method into the same folder: the table keeps the earlier runs' rows, suite.json every command
    more = ["--datasets", dataset.spec.dataset_id, "--methods", "maple", "--seeds", "0"]
    assert main([*more, "--results", str(results), "--no-ray", *SHORT]) == 0
    assert "the reports also cover 2 finished jobs of earlier runs" in capsys.readouterr().out
    table = (results / "table.md").read_text()
    for label in ("MoDAP (mi)", "frozen models (none)", "MAPLE-mode (maple)"):
        assert f"| `{dataset.spec.dataset_id}` | {label} |" in table
    runs = json.loads((results / "suite.json").read_text())["runs"]
    assert [run["args"]["methods"] for run in runs] == [["mi", "none"], ["mi", "none"], ["maple"]]


def test_build_suite_grid_and_ensembles(tmp_path):
    sweep = parse_sweep(["n_models=5,10,20", "rollout_length=1,5"])
    assert sweep == [
        {"n_models": 5, "rollout_length": 1}, {"n_models": 5, "rollout_length": 5},
        {"n_models": 10, "rollout_length": 1}, {"n_models": 10, "rollout_length": 5},
        {"n_models": 20, "rollout_length": 1}, {"n_models": 20, "rollout_length": 5},
    ]  # fmt: skip
    jobs, ensembles = build_suite(
        ["a/b/c-v0", "d/e/f-v0"], ["mi", "maple"], [0, 1], str(tmp_path), protocol="cpu", sweep=sweep
    )
    assert len(jobs) == 2 * 6 * 2 * 2 and len({job.job_id for job in jobs}) == len(jobs)
    # one ensemble per dataset and n_models, whatever the rollout length, method and seed
    assert len(ensembles) == 2 * 3
    assert sorted({(e.dataset, e.kwargs["n_models"], e.kwargs["n_init_models"]) for e in ensembles})[:3] == [
        ("a/b/c-v0", 5, 7), ("a/b/c-v0", 10, 12), ("a/b/c-v0", 20, 22),
    ]  # fmt: skip
    maple = next(job for job in jobs if job.method == "maple")
    assert maple.kwargs["diversity_regularizer"] is None and maple.kwargs["uncertainty_penalty"] == 0.25
    assert maple.kwargs["policy_kwargs"] == {"net_arch": [128, 128], "gru_hidden_size": 64}
    # the same suite gives the same names (a rerun finds its jobs); other settings give others
    again, _ = build_suite(["a/b/c-v0", "d/e/f-v0"], ["mi", "maple"], [0, 1], str(tmp_path), protocol="cpu", sweep=sweep)
    assert [job.job_id for job in again] == [job.job_id for job in jobs]
    other, _ = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path), params={"diversity_coef": 3.0})
    assert other[0].job_id not in {job.job_id for job in jobs} and other[0].kwargs["diversity_coef"] == 3.0
    # MAPLE's penalty is its hyperparameter: a sweep sets it for maple (and mi) jobs, never for none (errors below)
    penalties, _ = build_suite(
        ["a/b/c-v0"], ["maple"], [0], str(tmp_path), protocol="cpu", sweep=parse_sweep(["uncertainty_penalty=0.25,1"])
    )
    assert [job.kwargs["uncertainty_penalty"] for job in penalties] == [0.25, 1]
    assert penalties[1].kwargs["diversity_regularizer"] is None and penalties[1].job_id != penalties[0].job_id
    longer, _ = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path), steps=99)
    assert longer[0].job_id == build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path))[0][0].job_id
    # a setting added later names a job only when set: at its neutral value the names of earlier suites stand
    plain = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path))[0][0].job_id
    neutral, _ = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path), params={"actor_average_tau": 0.0})
    averaged, _ = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path), params={"actor_average_tau": 0.001})
    assert neutral[0].job_id == plain != averaged[0].job_id
    # a regulariser given as an instance is named by its settings: the same settings, the same job, in any process
    from sb3_modap.modap.diversity import MutualInformationRegularizer

    by_instance = resolved_settings({"diversity_regularizer": MutualInformationRegularizer()})
    assert by_instance == resolved_settings({"diversity_regularizer": MutualInformationRegularizer()})
    assert by_instance == resolved_settings({"diversity_regularizer": "mi"})  # "mi" is this instance
    uniform = resolved_settings({"diversity_regularizer": MutualInformationRegularizer(action_source="uniform")})
    assert uniform["diversity_regularizer"][1]["action_source"] == "uniform"
    assert "action_source" not in resolved_settings({"diversity_regularizer": "mi"})["diversity_regularizer"][1]
    # a speed-only setting leaves the job as it is: it may resume compiled
    compiled, _ = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path), params={"compile_update": True})
    assert compiled[0].job_id == plain and compiled[0].kwargs["compile_update"] is True
    assert "actor_average_tau" not in resolved_settings({"actor_average_tau": 0.0})


def test_job_and_ensemble_names_follow_the_defaults_inside_policy_and_dynamics_kwargs(tmp_path, monkeypatch):
    """A default inside ``policy_kwargs`` that moves renames the jobs; one inside ``dynamics_kwargs`` renames the jobs
    and their shared ensemble. At today's defaults nothing is added, so that the names of earlier suites stand."""
    from sb3_modap.benchmark import spec

    for protocol in spec.PROTOCOLS.values():
        assert spec.with_moved_nested_defaults(protocol["kwargs"]) == protocol["kwargs"]
    assert spec.with_moved_nested_defaults({}) == {}
    for name, at_naming in spec._NESTED_DEFAULTS_AT_NAMING.items():
        # a new constructor argument would be named in every job from now on: record its neutral default there
        assert set(spec.nested_defaults(name)) == set(at_naming), name
    (job,), _ = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path), protocol="cpu")
    today = spec.nested_defaults

    def moved(setting: str, key: str, value: Any) -> Any:
        return lambda name: {**today(name), **({key: value} if name == setting else {})}

    monkeypatch.setattr(spec, "nested_defaults", moved("policy_kwargs", "log_std_init", -2.0))
    (policy_moved,), _ = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path), protocol="cpu")
    assert policy_moved.job_id != job.job_id and policy_moved.ensemble == job.ensemble
    assert resolved_settings(policy_moved.kwargs)["policy_kwargs"]["log_std_init"] == -2.0
    # set by the job, a setting is named as given, whatever the default
    given = {**job.kwargs["policy_kwargs"], "log_std_init": -2.0}
    assert resolved_settings({"policy_kwargs": given})["policy_kwargs"] == given
    monkeypatch.setattr(spec, "nested_defaults", moved("dynamics_kwargs", "learning_rate", 3e-4))
    (dynamics_moved,), _ = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path), protocol="cpu")
    assert dynamics_moved.job_id != job.job_id and dynamics_moved.ensemble != job.ensemble
    monkeypatch.setattr(spec, "nested_defaults", today)
    # what an argument left at None stands for is a default too: the policy's layers when net_arch is not given
    no_layers = {"policy_kwargs": {"gru_hidden_size": 16}}
    (unset,), _ = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path), params=no_layers)
    monkeypatch.setattr(MlpGruPolicy, "DEFAULTS_FOR_NONE", {"net_arch": [64, 64]})
    (layers_moved,), _ = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path), params=no_layers)
    assert layers_moved.job_id != unset.job_id
    assert resolved_settings(layers_moved.kwargs)["policy_kwargs"]["net_arch"] == [64, 64]


def test_protocols_keep_the_papers_algorithm_whatever_the_defaults(tmp_path):
    """MoDAP's defaults are the setting measured on D4RL-quality data; the paper and cpu presets write the paper's
    algorithm out (no actor BC term, the trained actor acting, real ratio 0.05), so that a change of default moves no
    preset, nor the names of its jobs."""
    defaults = inspect.signature(MoDAP).parameters
    measured = {"actor_bc_coef": 1.0, "actor_average_tau": 0.001, "real_ratio": 0.5}
    assert {name: defaults[name].default for name in measured} == measured
    papers = {"actor_bc_coef": 0.0, "actor_average_tau": 0.0, "real_ratio": 0.05}
    for protocol in ("paper", "cpu"):
        (job,), _ = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path), protocol=protocol)
        assert {name: job.kwargs[name] for name in papers} == papers, protocol
        # the averaged actor's neutral value leaves it out of the name, as before it existed
        assert "actor_average_tau" not in resolved_settings(job.kwargs)
    (job,), _ = build_suite(["a/b/c-v0"], ["mi"], [0], str(tmp_path), protocol="cpu", params=measured)
    assert {name: job.kwargs[name] for name in measured} == measured


def test_job_names_follow_what_a_regularizer_name_means(tmp_path, monkeypatch):
    """A job's name digests every setting it runs with, the regulariser's own too: when a default or the meaning of a
    name changes, the suite starts new jobs instead of reporting earlier results under the new meaning."""
    from sb3_modap.modap.diversity import MutualInformationRegularizer

    def job_ids() -> dict[str, str]:
        jobs, _ = build_suite(["a/b/c-v0"], ["mi_whitened", "maple"], [0], str(tmp_path), protocol="cpu")
        return {job.method: job.job_id for job in jobs}

    before = job_ids()
    assert before == job_ids()
    monkeypatch.setattr(MutualInformationRegularizer, "WHITENED_TEMPERATURE", 0.3)
    after = job_ids()
    assert after["mi_whitened"] != before["mi_whitened"] and after["maple"] == before["maple"]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(params={"uncertainty_penalty": 1.0}), "which --methods mi maple sets: .* may come from --sweep"),
        (dict(sweep=[{"uncertainty_penalty": 1.0}], methods=["maple", "none"]), "which --methods none sets"),
        (dict(params={"seed": 3}), "which the benchmark sets itself"),
        (dict(params={"n_model": 3}), "not an argument of MoDAP"),
        (dict(sweep=[{"diversity_regularizer": "mi"}]), "which --methods mi maple sets"),
        (dict(protocol="gpu"), "Unknown protocol 'gpu'"),
        (dict(steps=0), "--steps must be a positive integer"),
    ],
)
def test_build_suite_errors(tmp_path, kwargs, message):
    methods = kwargs.pop("methods", ["mi", "maple"])
    with pytest.raises(ValueError, match=message):
        build_suite(["a/b/c-v0"], methods, [0], str(tmp_path), **kwargs)


def test_parse_sweep_keeps_commas_inside_brackets():
    grid = parse_sweep(["policy_kwargs={'net_arch': [64, 64]},{'net_arch': [32]}", "target_update_interval=1,2"])
    assert [point["policy_kwargs"]["net_arch"] for point in grid] == [[64, 64], [64, 64], [32], [32]]
    assert [point["target_update_interval"] for point in grid] == [1, 2, 1, 2]


def test_parse_sweep_errors():
    with pytest.raises(ValueError, match="key=v1,v2"):
        parse_sweep(["n_models"])
    with pytest.raises(ValueError, match="not an argument of MoDAP"):
        parse_sweep(["n_modles=5,10"])
    with pytest.raises(ValueError, match="twice"):
        parse_sweep(["n_models=5", "n_models=10"])


def fake_result(method: str, seed: int, scores: list[float], point: dict | None = None) -> dict:
    curve = [{"step": 10 * i, "mean_return": s * 10, "normalized_score": s} for i, s in enumerate(scores)]
    return {
        "job_id": f"d-{method}-{seed}-{point}", "status": "done", "dataset": "d/x/medium-v0", "method": method, "seed": seed,
        "point": point or {}, "steps": curve[-1]["step"], "curve": curve, "final_score": scores[-1],
        "final_return": scores[-1] * 10, "updates_per_s": 20.0, "wall_s": 5.0,
    }  # fmt: skip


def test_reports(tmp_path):
    results = [
        fake_result("mi", 0, [0.0, 10.0, 40.0]),
        fake_result("mi", 1, [0.0, 20.0, 60.0]),
        fake_result("maple", 0, [0.0, 5.0, 30.0]),
        {"job_id": "d-maple-1", "status": "failed", "error": "RuntimeError: node lost\nmore", "dataset": "d/x/medium-v0"},
    ]
    paths = write_reports(results, str(tmp_path))
    assert [os.path.basename(path) for path in paths] == ["table.md", "curves.png"]
    table = (tmp_path / "table.md").read_text()
    assert "| `d/x/medium-v0` | MoDAP (mi) | 50.0 ± 10.0 | 2 | 20 | 20.0 | 5 |" in table
    assert "| `d/x/medium-v0` | MAPLE-mode (maple) | 30.0 ± 0.0 | 1 | 20 |" in table
    assert "1 failed job(s)" in table and "- `d-maple-1`: RuntimeError: node lost\n" in table
    # each seed's curve
    assert "| method | seed | 0 | 10 | 20 |" in table and "| MoDAP (mi) | 1 | 0.0 | 20.0 | 60.0 |" in table
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"
    assert not (tmp_path / "sweep.png").exists()
    # with the behaviour data's level: a line under the table (and a dashed line in the curves)
    write_reports(results, str(tmp_path), {"d/x/medium-v0": 14.25})
    table = (tmp_path / "table.md").read_text()
    assert "The behaviour data (mean episode return, normalised): `d/x/medium-v0` 14.2." in table
    # reaching and holding it: MoDAP's seeds reach 14.25 at step 20 and 10; none holds it over 3 evaluations (0 is first)
    assert "| `d/x/medium-v0` (14.2) |  | MoDAP (mi) | 20 | 20 / 10 | 0 of 2 | 21.7 |" in table


def test_folder_results_keep_one_job_per_seed(tmp_path):
    """Jobs of another version (other settings under the same labels, another name) are not averaged with this run's."""
    (tmp_path / "jobs").mkdir()
    older = {**fake_result("mi", 0, [0.0, 1.0]), "job_id": "d-mi-0-older"}
    other_seed = {**fake_result("mi", 1, [0.0, 2.0]), "job_id": "d-mi-1-older"}
    for result in (older, other_seed):
        (tmp_path / "jobs" / f"{result['job_id']}.json").write_text(json.dumps(result))
    ours = [{**fake_result("mi", 0, [0.0, 5.0]), "job_id": "d-mi-0-new"}]
    assert [r["job_id"] for r in folder_results(str(tmp_path), ours)] == ["d-mi-0-new", "d-mi-1-older"]
    assert [r["job_id"] for r in folder_results(str(tmp_path), [])] == ["d-mi-0-older", "d-mi-1-older"]


def test_data_level_rows():
    results = [
        fake_result("mi", 0, [0.0, 50.0, 45.0, 60.0]),  # reaches 50 at 10, holds (45 >= 0.8 * 50)
        fake_result("mi", 1, [0.0, 30.0, 39.0, 70.0]),  # reaches at 30; 30 < 40 breaks the hold
        fake_result("maple", 0, [0.0, 10.0, 20.0, 30.0]),  # never reaches
    ]
    rows = {row["method"]: row for row in data_level_rows(results, {"d/x/medium-v0": 50.0})}
    assert rows["mi"]["reached_at"] == [10, 30] and rows["mi"]["held"] == [True, False]
    assert rows["mi"]["last_mean"] == pytest.approx((155 / 3 + 139 / 3) / 2)
    assert rows["maple"]["reached_at"] == [None] and rows["maple"]["held"] == [False] and rows["mi"]["steps"] == [30, 30]
    # a level at or below 0 must be kept whole; a dataset without a level is left out
    assert data_level_rows(results[2:], {"d/x/medium-v0": 10.0})[0]["held"] == [True]
    assert data_level_rows([fake_result("maple", 0, [-9.0, -4.0, -3.0, -6.0])], {"d/x/medium-v0": -5.0})[0]["held"] == [False]
    assert data_level_rows([fake_result("maple", 0, [-9.0, -4.0, -3.0, -5.0])], {"d/x/medium-v0": -5.0})[0]["held"] == [True]
    assert data_level_rows(results, {"other/x/medium-v0": 50.0}) == []


def test_dataset_scores():
    # the embedded Pendulum dataset has reference scores; a missing dataset is left out, not an error
    embedded = "sb3-modap/pendulum/medium-v0"
    data = load_offline_data(embedded)
    returns = [data.rewards[start : start + length].sum() for start, length in zip(data.episode_starts, data.episode_lengths)]
    scores = dataset_scores([embedded, "test/missing/none-v0", embedded])
    assert list(scores) == [embedded] and data.ref_min_score is not None
    assert scores[embedded] == pytest.approx(float(data.normalized_score(np.mean(returns))), rel=1e-5)
    assert 35 < scores[embedded] < 50  # benchmarks/datasets.md: 41.7


def test_sweep_report(tmp_path):
    results = [
        fake_result("mi", seed, [0.0, n + k + seed], {"n_models": n, "rollout_length": k})
        for n in (5, 10) for k in (1, 5, 10) for seed in (0, 1)
    ]  # fmt: skip
    paths = write_reports(results, str(tmp_path))
    assert [os.path.basename(path) for path in paths] == ["table.md", "curves.png", "sweep.png"]
    table = (tmp_path / "table.md").read_text()
    assert "| `d/x/medium-v0` | n_models=10 rollout_length=5 | MoDAP (mi) | 15.5 ± 0.5 | 2 |" in table
    assert (tmp_path / "sweep.png").read_bytes()[:4] == b"\x89PNG"


def test_sweep_report_mixed_sweeps(tmp_path, monkeypatch):
    # one folder, two sweeps over different keys, one of them with a non-numeric value: a panel each
    results = [fake_result("maple", 0, [0.0, 3.0 * penalty], {"uncertainty_penalty": penalty}) for penalty in (1.0, 2.5)]
    results += [fake_result("none", 0, [0.0, 4.0], {"rollout_horizon": horizon}) for horizon in (None, 50)]
    results += [fake_result("mi", 0, [0.0, size], {"net_arch": [size]}) for size in (32, 64)]  # unhashable values
    results.append(fake_result("none", 0, [0.0, 5.0], {}))  # the unswept reference
    panels, tick_labels = [], []
    monkeypatch.setattr(Axes, "errorbar", lambda self, xs, means, **kwargs: panels.append((list(xs), list(means))))
    set_labels = Axes.set_xticklabels
    monkeypatch.setattr(
        Axes, "set_xticklabels", lambda self, labels, **kwargs: tick_labels.append(labels) or set_labels(self, labels)
    )
    paths = write_reports(results, str(tmp_path))
    assert os.path.basename(paths[-1]) == "sweep.png"
    assert panels == [
        ([1.0, 2.5], [3.0, 7.5]),  # maple's penalties on a numeric axis
        ([0, 1], [4.0, 4.0]),  # none's horizons None and 50 at evenly spaced ticks
        ([0, 1], [32.0, 64.0]),  # mi's lists, by their text
    ]
    assert tick_labels == [["None", "50"], ["[32]", "[64]"]]


def learning_job(method: str, point: dict, scores: list[float], dataset: str = "d") -> dict:
    """A finished suite job's result, evaluated every 10 updates (what ``learning_report`` reads)."""
    curve = [dict(step=10 * i, mean_return=s, normalized_score=s) for i, s in enumerate(scores)]
    return dict(job_id=f"{dataset}-{method}{point}", dataset=dataset, method=method, seed=0, point=point, status="done",
                curve=curve, final_score=scores[-1])  # fmt: skip


def test_learning_report_compares_the_methods_at_one_sweep_point():
    """MoDAP at two sweep points against MAPLE-mode at one: each point is its own comparison, neither overwrites the
    other (the report once kept whichever point came last)."""
    learning_report = load_script(ROOT / "benchmarks" / "learning_report.py")
    results = [
        learning_job("maple", {"x": 1}, [0, 50, 50, 50]),
        learning_job("mi", {"x": 1}, [0, 40, 40, 40]),
        learning_job("mi", {"x": 2}, [0, 60, 60, 60]),
    ]
    text = learning_report.report(results, {"d": 45.0}, every=10)
    assert "ahead or level on 0 of 1 datasets (`d` 40.0 against 50.0)" in text
    text = learning_report.report([*results, learning_job("maple", {"x": 2}, [0, 55, 55, 55])], {"d": 45.0}, every=10)
    assert "ahead or level on 1 of 2 datasets (`d` (x=1) 40.0 against 50.0; `d` (x=2) 60.0 against 55.0)" in text


def test_learning_report_names_the_datasets_it_has_no_level_for():
    learning_report = load_script(ROOT / "benchmarks" / "learning_report.py")
    results = [learning_job("maple", {}, [0, 50, 50, 50], dataset) for dataset in ("d", "e")]
    text = learning_report.report(results, {"d": 45.0}, every=10)
    assert "No data level for `e`" in text
    assert "`d`" in text.split("No data level")[0]  # the levelled dataset is still in the level table
    assert "No data level" not in learning_report.report(results, {"d": 45.0, "e": 45.0}, every=10)


def test_learning_report_regenerates_its_block_of_a_document_and_keeps_the_rest():
    learning_report = load_script(ROOT / "benchmarks" / "learning_report.py")
    document = "# Results\nbefore\n<!-- hopper -->\nold report\nold table\n<!-- /hopper -->\nafter\n"
    updated = learning_report.replace_block(document, "hopper", "new report\n")
    assert updated == "# Results\nbefore\n<!-- hopper -->\nnew report\n<!-- /hopper -->\nafter\n"
    assert learning_report.replace_block(updated, "hopper", "new report") == updated
    for broken in (document.replace("<!-- /hopper -->", ""), document + "<!-- hopper -->\n"):
        with pytest.raises(ValueError, match="<!-- hopper -->"):
            learning_report.replace_block(broken, "hopper", "new report")

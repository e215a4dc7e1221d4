"""Optuna across machines: two ``python -m sb3_modap.train -optimize`` workers on one study in a real PostgreSQL."""

from __future__ import annotations

import glob
import itertools
import os
import pwd
import shutil
import socket
import subprocess
import sys
import tempfile
from collections.abc import Iterator

import optuna
import pytest
from test_zoo import ENV_ID, TINY

# PostgreSQL refuses to run as root: as root, the server runs as the first of these users that exists
SERVER_USERS = ("postgres", "nobody")


def postgres_binary(name: str) -> str | None:
    """``name`` (initdb, pg_ctl) on the PATH, or in Debian's /usr/lib/postgresql/<version>/bin."""
    found = shutil.which(name)
    if found is not None:
        return found
    candidates = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"), key=lambda path: int(path.split("/")[4]))
    return candidates[-1] if candidates else None


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def postgres_url() -> Iterator[str]:
    """A throwaway PostgreSQL server on 127.0.0.1 (trust authentication), stopped and deleted after the test."""
    initdb, pg_ctl = postgres_binary("initdb"), postgres_binary("pg_ctl")
    if initdb is None or pg_ctl is None:
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl) not found on the PATH: apt-get install postgresql")
    pytest.importorskip("psycopg2", reason="the PostgreSQL driver: pip install psycopg2-binary (in the tests extra)")
    user = None
    if os.geteuid() == 0:
        user = next((name for name in SERVER_USERS if _user_exists(name)), None)
        if user is None:
            pytest.skip(f"running as root, and none of the users {SERVER_USERS} exists to run PostgreSQL as")
    # not under pytest's tmp_path: its parent folders are private to this user, and the server may run as another
    root = tempfile.mkdtemp(prefix="sb3-modap-postgres-")
    if user is not None:
        entry = pwd.getpwnam(user)
        os.chown(root, entry.pw_uid, entry.pw_gid)
    data, port = os.path.join(root, "data"), free_port()

    def run(*args: str) -> None:
        result = subprocess.run(args, user=user, cwd=root, capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, f"{' '.join(args)} failed:\n{result.stdout}\n{result.stderr}"

    try:
        run(initdb, "-D", data, "-U", "optuna", "--auth=trust", "-E", "UTF8", "--no-sync")
        options = f"-c listen_addresses=127.0.0.1 -p {port} -k {root} -c fsync=off"
        run(pg_ctl, "-D", data, "-l", os.path.join(root, "server.log"), "-o", options, "-w", "-t", "60", "start")
        try:
            yield f"postgresql://optuna@127.0.0.1:{port}/postgres"
        finally:
            run(pg_ctl, "-D", data, "-m", "immediate", "-w", "stop")
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _user_exists(name: str) -> bool:
    try:
        pwd.getpwnam(name)
    except KeyError:
        return False
    return True


@pytest.mark.slow  # about 55 s on 2 cores
def test_two_workers_share_one_study(postgres_url, tmp_path):
    study_name = "modap-postgres"
    # created once, as docs/zoo.md says, before the workers (two workers creating the schema at once could race)
    optuna.create_study(storage=postgres_url, study_name=study_name, direction="maximize")
    assert TINY[:2] == ["--seed", "0"]
    workers = []
    for worker in range(2):
        cwd = tmp_path / f"worker{worker}"
        cwd.mkdir()
        command = [sys.executable, "-m", "sb3_modap.train", "--algo", "modap", "--env", ENV_ID, "-f", "logs", "-n", "60"]
        command += ["-optimize", "--n-trials", "2", "--n-evaluations", "1", "--storage", postgres_url]
        command += ["--study-name", study_name, "--sampler", "random", "--pruner", "none", "--no-optim-plots"]
        # each worker its own seed: identically seeded samplers would propose the same trials
        command += ["--verbose", "0", "--seed", str(worker), *TINY[2:]]
        env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
        workers.append(subprocess.Popen(command, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outputs = [worker.communicate(timeout=600) for worker in workers]
    for worker, (stdout, stderr) in zip(workers, outputs):
        assert worker.returncode == 0, f"worker failed:\n{stdout[-3000:]}\n{stderr[-3000:]}"

    trials = optuna.load_study(study_name=study_name, storage=postgres_url).trials
    # every trial recorded once: 2 workers x 2 trials, numbered 0..3 without gaps or duplicates
    assert len(trials) == 4
    assert sorted(trial.number for trial in trials) == [0, 1, 2, 3]
    assert len({trial._trial_id for trial in trials}) == 4
    assert all(trial.state == optuna.trial.TrialState.COMPLETE for trial in trials)
    assert all(
        set(trial.params) == {"diversity_coef", "rollout_length", "real_ratio", "learning_rate", "n_models"}
        for trial in trials
    )
    # the workers ran at the same time: some two trials overlap
    spans = sorted((trial.datetime_start, trial.datetime_complete) for trial in trials)
    assert any(later_start < end for (_, end), (later_start, _) in itertools.pairwise(spans))

"""Sharing on the Hugging Face Hub: everything up to the network call (the hub's API is replaced by a local fake)."""

import argparse
import json
import os
import runpy
import sys
import zipfile
from pathlib import Path

import huggingface_sb3
import numpy as np
import pytest
import yaml
from requests.exceptions import HTTPError
from test_zoo import TINY, run_module

from sb3_modap import MoDAP
from sb3_modap.common.embedded import EMBEDDED_DATASETS
from sb3_modap.hub import push_main, require_hub

ENV_ID = "Pendulum-v1"
ORGANIZATION = "test-org"
REPO = f"modap-{ENV_ID}"


class FakeHfApi:
    """The three calls rl_zoo3's ``package_to_hub`` makes, without a network."""

    calls: list[tuple] = []

    def create_repo(self, token=None, repo_id=None, private=False, exist_ok=True):
        self.calls.append(("create_repo", repo_id))
        return f"https://huggingface.co/{repo_id}"

    def snapshot_download(self, repo_id, local_dir):
        Path(local_dir).mkdir(parents=True, exist_ok=True)  # an empty new repository

    def upload_folder(self, repo_id, folder_path, commit_message):
        self.calls.append(("upload_folder", repo_id, Path(folder_path).resolve(), commit_message))


@pytest.fixture(scope="module")
def pushed(tmp_path_factory) -> argparse.Namespace:
    """A tiny zoo run, pushed with the hub's API faked."""
    workdir = tmp_path_factory.mktemp("hub")
    run_module("sb3_modap.train", "--env", ENV_ID, "-f", "logs", "-n", "60", "--eval-freq", "30", *TINY, cwd=workdir)
    zoo_push = require_hub()
    FakeHfApi.calls = []
    cwd = os.getcwd()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(zoo_push, "HfApi", FakeHfApi)
        os.chdir(workdir)
        try:
            url = push_main(["--env", ENV_ID, "-f", "logs", "-orga", ORGANIZATION, "--no-render", "--n-eval-episodes", "2"])
        finally:
            os.chdir(cwd)
    return argparse.Namespace(workdir=workdir, url=url, repo_dir=workdir / "hub" / REPO, calls=list(FakeHfApi.calls))


def test_push_builds_the_repository_and_uploads_it(pushed):
    assert pushed.url == f"https://huggingface.co/{ORGANIZATION}/{REPO}"
    assert pushed.calls == [
        ("create_repo", f"{ORGANIZATION}/{REPO}"),
        ("upload_folder", f"{ORGANIZATION}/{REPO}", pushed.repo_dir.resolve(), "Initial commit"),
    ]
    for name in (f"{REPO}.zip", "config.yml", "args.yml", "env_kwargs.yml", "results.json", "README.md"):
        assert (pushed.repo_dir / name).is_file(), name
    with zipfile.ZipFile(pushed.repo_dir / "train_eval_metrics.zip") as archive:
        archive.extract("evaluations.npz", pushed.workdir / "metrics")
    with np.load(pushed.workdir / "metrics" / "evaluations.npz") as file:
        assert file["normalized_results"].shape == file["results"].shape == (2, 1)


def test_model_card_names_dataset_score_and_commands(pushed):
    readme = (pushed.repo_dir / "README.md").read_text()
    _, header, card = readme.split("---\n", 2)
    metadata = yaml.safe_load(header)
    dataset_id = EMBEDDED_DATASETS[ENV_ID]
    assert metadata["datasets"] == [dataset_id]
    results = json.loads((pushed.repo_dir / "results.json").read_text())
    model = MoDAP.load(pushed.repo_dir / f"{REPO}.zip")
    score = float(model.normalized_score(results["mean_reward"]))
    metrics = {m["type"]: m["value"] for m in metadata["model-index"][0]["results"][0]["metrics"]}
    assert metrics["normalized_score"] == pytest.approx(score, abs=0.01)
    assert f"trained offline on `{dataset_id}`" in card
    assert f"D4RL-normalised score **{score:.1f}**" in card
    assert f"python -m sb3_modap.load_from_hub --algo modap --env {ENV_ID} -orga {ORGANIZATION} -f logs/" in card
    assert f"python -m sb3_modap.enjoy --algo modap --env {ENV_ID} -f logs/" in card
    assert "rl_zoo3.enjoy" not in card


def test_load_from_hub_then_enjoy(pushed, monkeypatch):
    # the card's commands: download into rl_zoo3's layout (files served from the pushed folder), then replay
    def fake_download(repo_id, filename):
        assert repo_id == f"{ORGANIZATION}/{REPO}"
        path = pushed.repo_dir / filename
        if not path.is_file():
            raise HTTPError(f"404 {filename}")
        return str(path)

    monkeypatch.setattr(huggingface_sb3, "load_from_hub", fake_download)
    monkeypatch.chdir(pushed.workdir)
    monkeypatch.setattr(sys, "argv", ["load_from_hub", "--env", ENV_ID, "-orga", ORGANIZATION, "-f", "downloaded/"])
    runpy.run_module("sb3_modap.load_from_hub", run_name="__main__")
    run_dir = pushed.workdir / "downloaded" / "modap" / f"{ENV_ID}_1"
    assert (run_dir / f"{ENV_ID}.zip").is_file() and (run_dir / ENV_ID / "config.yml").is_file()
    stdout = run_module(
        "sb3_modap.enjoy", "--env", ENV_ID, "-f", "downloaded/", "--no-render", "-n", "200", cwd=pushed.workdir
    )
    assert "Episode Reward" in stdout


def test_push_refuses_other_algorithms(capsys):
    with pytest.raises(SystemExit):
        push_main(["--algo", "sac", "--env", ENV_ID, "-f", "logs", "-orga", ORGANIZATION])
    assert "invalid choice: 'sac'" in capsys.readouterr().err


def test_push_refuses_deterministic_with_stochastic(capsys):
    with pytest.raises(SystemExit):
        push_main(["--env", ENV_ID, "-f", "logs", "-orga", ORGANIZATION, "--deterministic", "--stochastic"])
    assert "--deterministic and --stochastic exclude each other" in capsys.readouterr().err

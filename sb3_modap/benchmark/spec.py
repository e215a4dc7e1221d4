"""What a benchmark suite runs: the protocols, the methods, the sweep grid, the jobs and their shared ensembles."""

from __future__ import annotations

import ast
import hashlib
import inspect
import itertools
import json
import os
import re
from dataclasses import asdict, dataclass, field
from typing import Any

# Constructor settings of each protocol, on top of MoDAP's defaults; with the gradient steps and evaluation grid.
# "paper": the paper's D4RL settings, written out so that a change of MoDAP's defaults does not move the preset (the
# paper has no actor BC term, no averaged actor and a real ratio of 0.05), for GPUs. "cpu": the same algorithm at
# reduced sizes for 2 CPU cores, with the long rollouts of the learning diagnostics (1,000 starts x 50 steps cut into
# 5-step segments: the model steps of 10,000 x 5) that made Hopper learn (benchmarks/results/learning/). The setting
# measured to learn on D4RL-quality data is MoDAP's default: -params actor_bc_coef:1.0 actor_average_tau:0.001
# real_ratio:0.5. "tiny": seconds per job, to check a set-up end to end. The regulariser's own settings
# (diversity_coef, ...) stay MoDAP's defaults in all three.
PROTOCOLS: dict[str, dict[str, Any]] = {
    "paper": dict(
        steps=1_000_000,
        eval_freq=10_000,
        eval_episodes=10,
        kwargs=dict(
            n_models=5, n_init_models=7, rollout_length=5, rollout_batch_size=50_000, rollout_freq=1000,
            real_ratio=0.05, actor_bc_coef=0.0, actor_average_tau=0.0, batch_size=256, learning_rate=3e-4,
            diversity_batch_size=1000,
            model_update_steps=50, policy_kwargs=dict(net_arch=[256, 256], gru_hidden_size=128),
            dynamics_kwargs=dict(net_arch=[200, 200, 200, 200]),
        ),
    ),
    "cpu": dict(
        steps=15_000,
        eval_freq=2_500,
        eval_episodes=5,
        kwargs=dict(
            n_models=5, n_init_models=7, rollout_length=5, rollout_horizon=50, rollout_batch_size=1000,
            rollout_freq=1000, real_ratio=0.05, actor_bc_coef=0.0, actor_average_tau=0.0, batch_size=128,
            diversity_batch_size=256,
            model_update_steps=20,
            policy_kwargs=dict(net_arch=[128, 128], gru_hidden_size=64),
            dynamics_kwargs=dict(net_arch=[200, 200, 200, 200], max_epochs=15),
        ),
    ),
    "tiny": dict(
        steps=200,
        eval_freq=100,
        eval_episodes=2,
        kwargs=dict(
            n_models=2, n_init_models=3, rollout_length=3, rollout_batch_size=256, rollout_freq=50, batch_size=32,
            diversity_batch_size=64, model_update_steps=2, policy_kwargs=dict(net_arch=[32], gru_hidden_size=8),
            dynamics_kwargs=dict(net_arch=[32], max_epochs=2),
        ),
    ),
}  # fmt: skip

# --methods: the constructor arguments each method sets (and that -params / --sweep may not change)
METHODS: dict[str, dict[str, Any]] = {
    "mi": dict(diversity_regularizer="mi", uncertainty_penalty=0.0),  # MoDAP
    "mi_whitened": dict(diversity_regularizer="mi_whitened", uncertainty_penalty=0.0),  # MoDAP, MI in the data's units
    # MoDAP's loop with the elites pushed apart off the data's actions instead of the MI objective (not the paper's)
    "disagreement": dict(diversity_regularizer="disagreement", uncertainty_penalty=0.0),
    "none": dict(diversity_regularizer=None, uncertainty_penalty=0.0),  # frozen models, no penalty (the ablation)
    "maple": dict(diversity_regularizer=None, uncertainty_penalty=0.25),  # MAPLE: frozen models, MOPO-style penalty
}
# of those, the ones that are a method's hyperparameter rather than its definition: --sweep may set them, and its
# point then names the jobs (MAPLE's penalty coefficient, as MOPO's lambda is swept; MoDAP's is 0 in the paper, a
# penalty on top is an ablation), e.g. --methods maple --sweep uncertainty_penalty=0.25,1.0
METHOD_TUNABLE: dict[str, frozenset[str]] = {
    "maple": frozenset({"uncertainty_penalty"}),
    "mi": frozenset({"uncertainty_penalty"}),
    "mi_whitened": frozenset({"uncertainty_penalty"}),
    "disagreement": frozenset({"uncertainty_penalty"}),
}
METHOD_LABELS = {
    "mi": "MoDAP (mi)",
    "mi_whitened": "MoDAP (mi, whitened)",
    "disagreement": "MoDAP loop (off-support disagreement)",
    "none": "frozen models (none)",
    "maple": "MAPLE-mode (maple)",
}
# the method key of a job's scores with its trained actor, where it acted with the averaged one (actor_average_tau)
TRAINED_ACTOR_SUFFIX = ":trained-actor"


def method_label(method: str) -> str:
    """A method's name in reports (a key of ``METHOD_LABELS``, with ``TRAINED_ACTOR_SUFFIX`` or not)."""
    base, trained = method.removesuffix(TRAINED_ACTOR_SUFFIX), method.endswith(TRAINED_ACTOR_SUFFIX)
    return METHOD_LABELS.get(base, base) + (", trained actor" if trained else "")


# the constructor arguments that make an ensemble: jobs agreeing on them (and on the dataset) share one
ENSEMBLE_KEYS = ("n_models", "n_init_models", "dynamics_kwargs")
# set by the suite itself, not by -params or --sweep
_RESERVED = ("policy", "env", "dataset", "seed", "dynamics", "device", "verbose", "tensorboard_log", "_init_setup_model")


def constructor_arguments() -> list[str]:
    """The keyword arguments ``MoDAP(...)`` accepts."""
    from sb3_modap import MoDAP

    return [name for name in inspect.signature(MoDAP).parameters if name != "self"]


# MoDAP settings added after the job names digested the defaults, whose default leaves a run as it was: named only
# when set, so that a suite's jobs keep their names (and resume) across the upgrade
_NAMED_ONLY_WHEN_SET = {"actor_average_tau": 0.0}


# The defaults inside policy_kwargs and dynamics_kwargs when job and ensemble names began to digest them (0.2.0),
# classes by their dotted names: a nested setting is named when a job sets it, or when its default has moved from
# these, so that a change of such a default starts new jobs and ensembles while names made before stand.
_NESTED_DEFAULTS_AT_NAMING: dict[str, dict[str, Any]] = {
    "policy_kwargs": dict(  # a record that never changes: MlpGruPolicy.DEFAULTS_FOR_NONE moving from it renames jobs
        net_arch=[256, 256], activation_fn="torch.nn.modules.activation.ReLU", gru_hidden_size=128, log_std_init=-3.0,
        clip_mean=2.0, n_critics=2, optimizer_class="torch.optim.adam.Adam", optimizer_kwargs=None,
    ),
    "dynamics_kwargs": dict(
        net_arch=[200, 200, 200, 200], activation_fn="torch.nn.modules.activation.SiLU", learning_rate=0.001,
        weight_decay=7.5e-05, batch_size=256, holdout_ratio=0.2, max_epochs=None, max_epochs_since_update=5,
        logstd_bound_coef=0.01,
    ),
}  # fmt: skip
# MoDAP's own settings, per-run ones, and keep_actor_average (MoDAP sets it from actor_average_tau)
_NOT_NESTED_SETTINGS = {"n_models", "n_init_models", "obs_dim", "action_dim", "device", "keep_actor_average"}
# regulariser settings added later, at the value that leaves a regulariser as it was: named only when set
_REGULARIZER_NAMED_ONLY_WHEN_SET = {"action_source": "policy"}


def nested_defaults(name: str) -> dict[str, Any]:
    """Today's constructor defaults of what ``policy_kwargs`` (the ``MlpGruPolicy``) or ``dynamics_kwargs`` (the
    ``DynamicsEnsemble``) configures; one left at ``None`` as the class resolves it (its ``DEFAULTS_FOR_NONE``)."""
    from sb3_modap.common.dynamics import DynamicsEnsemble
    from sb3_modap.modap.policies import MlpGruPolicy

    cls = {"policy_kwargs": MlpGruPolicy, "dynamics_kwargs": DynamicsEnsemble}[name]
    parameters = inspect.signature(cls).parameters
    resolved = getattr(cls, "DEFAULTS_FOR_NONE", {})  # an argument left at None: named by what it stands for
    return {
        key: resolved.get(key, p.default) if p.default is None else p.default
        for key, p in parameters.items()
        if p.default is not p.empty and key not in _NOT_NESTED_SETTINGS
    }


def _comparable(value: Any) -> Any:
    if isinstance(value, type):
        return f"{value.__module__}.{value.__qualname__}"
    return list(value) if isinstance(value, tuple) else value


def with_moved_nested_defaults(kwargs: dict[str, Any]) -> dict[str, Any]:
    """``kwargs`` with, inside ``policy_kwargs`` and ``dynamics_kwargs``, every default that a job does not set and
    that has moved since ``_NESTED_DEFAULTS_AT_NAMING`` (``kwargs`` itself at those defaults)."""
    out = dict(kwargs)
    for name, at_naming in _NESTED_DEFAULTS_AT_NAMING.items():
        given = dict(kwargs.get(name) or {})
        moved = {
            key: value
            for key, value in nested_defaults(name).items()
            if key not in given and (key not in at_naming or _comparable(value) != at_naming[key])
        }
        if moved:
            out[name] = {**given, **moved}
    return out


def resolved_settings(kwargs: dict[str, Any]) -> dict[str, Any]:
    """
    The settings a job runs with: ``kwargs`` over MoDAP's constructor defaults (those inside ``policy_kwargs`` and
    ``dynamics_kwargs`` where they moved since names digested them, :func:`with_moved_nested_defaults`; not the
    logging-only ``stats_window_size`` and speed-only ``compile_update``, nor a setting of ``_NAMED_ONLY_WHEN_SET`` at
    its neutral value), a regulariser
    given by name replaced by its own settings, so that a job's name changes when such a default or the meaning of
    ``"mi"`` does.

    :param kwargs: the job's constructor arguments
    :return: the settings, without those the suite sets itself
    """
    from sb3_modap import MoDAP
    from sb3_modap.modap.diversity import DiversityRegularizer, make_diversity_regularizer

    parameters = inspect.signature(MoDAP).parameters
    ignored = {*_RESERVED, "stats_window_size"}
    settings = {name: p.default for name, p in parameters.items() if name not in ignored and p.default is not p.empty}
    settings.update(with_moved_nested_defaults(kwargs))
    settings.pop("compile_update", None)  # speed only, set or not: the same job
    for name, neutral in _NAMED_ONLY_WHEN_SET.items():
        if settings.get(name) == neutral:
            settings.pop(name)
    regularizer = settings.get("diversity_regularizer")
    if isinstance(regularizer, str | DiversityRegularizer):
        # a name or an instance by its settings (an instance's repr would hold its address: a new name each run)
        instance = make_diversity_regularizer(regularizer, settings.get("obs_clip_margin", 0.1))
        if instance is None:
            settings["diversity_regularizer"] = None
        else:
            own = {
                key: value
                for key, value in instance.get_settings().items()
                if _REGULARIZER_NAMED_ONLY_WHEN_SET.get(key, object()) != value
            }
            settings["diversity_regularizer"] = [type(instance).__name__, own]
    return settings


def _check_keys(keys: list[str], origin: str) -> None:
    valid = set(constructor_arguments()) - set(_RESERVED)
    for key in keys:
        if key in _RESERVED:
            raise ValueError(f"{origin} sets {key!r}, which the benchmark sets itself (use --datasets, --seeds, --device)")
        if key not in valid:
            raise ValueError(f"{origin} sets {key!r}, which is not an argument of MoDAP: use one of {sorted(valid)}")


def _literal(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text  # a bare word: a string


def _split_values(text: str) -> list[str]:
    """``"1,[64,64],{'a': 1}"`` -> ``["1", "[64,64]", "{'a': 1}"]``: commas inside brackets belong to the value."""
    values, depth, start = [], 0, 0
    for position, char in enumerate(text):
        depth += char in "([{"
        depth -= char in ")]}"
        if char == "," and depth == 0:
            values.append(text[start:position])
            start = position + 1
    return [*values, text[start:]]


def parse_sweep(items: list[str] | None) -> list[dict[str, Any]]:
    """
    The grid of ``--sweep key=v1,v2 key2=w1,w2``: every combination, in order (the last key varies fastest).

    :param items: ``key=comma-separated values`` strings (values are Python literals, bare words are strings; a
        list or dict keeps its commas: ``"policy_kwargs={'net_arch': [64]},{'net_arch': [256]}"``)
    :return: one dict of overrides per grid point (``[{}]`` without a sweep)
    """
    if not items:
        return [{}]
    axes: dict[str, list[Any]] = {}
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or not key or not values:
            raise ValueError(f"--sweep takes key=v1,v2,... items, got {item!r}")
        if key in axes:
            raise ValueError(f"--sweep gives {key!r} twice")
        axes[key] = [_literal(value) for value in _split_values(values)]
    _check_keys(list(axes), "--sweep")
    return [dict(zip(axes, combination)) for combination in itertools.product(*axes.values())]


def canonical(value: Any) -> str:
    """A stable text of a settings value (``repr`` for what JSON cannot hold, e.g. an activation class)."""
    return json.dumps(value, sort_keys=True, default=repr)


def slug(text: str) -> str:
    """``text`` as a file-name part: ``local/hopper/medium-v0`` -> ``local-hopper-medium-v0``."""
    return re.sub(r"[^A-Za-z0-9._=,-]+", "-", text).strip("-")


def point_label(point: dict[str, Any]) -> str:
    """``{"n_models": 5, "rollout_length": 1}`` -> ``"n_models=5 rollout_length=1"`` (``""`` without a sweep)."""
    return " ".join(f"{key}={value}" for key, value in point.items())


@dataclass
class EnsembleSpec:
    """
    One shared, pre-trained dynamics ensemble.

    :param dataset: the Minari dataset id it is fitted on
    :param kwargs: its constructor arguments (``n_models``, ``n_init_models``, ``dynamics_kwargs``)
    :param path: where it is saved (``DynamicsEnsemble.save``); a sidecar ``.json`` holds the fit summary
    :param seed: the seed of the fit
    :param device: torch device of the fit
    """

    dataset: str
    kwargs: dict[str, Any]
    path: str
    seed: int = 0
    device: str = "auto"


@dataclass
class JobSpec:
    """
    One job of a suite: a method, a seed and a sweep point on a dataset.

    :param job_id: its name: the JSON is ``<results_dir>/jobs/<job_id>.json``, the checkpoint ``<results_dir>/jobs/<job_id>/``
    :param dataset: the Minari dataset id (the evaluation env is recovered from it)
    :param method: a key of :data:`METHODS`
    :param seed: the seed of the run
    :param kwargs: every ``MoDAP`` constructor argument the suite sets (protocol, ``-params``, sweep point, method)
    :param steps: policy gradient steps
    :param eval_freq: evaluate (and checkpoint) every this many gradient steps
    :param eval_episodes: episodes per evaluation
    :param results_dir: the suite's results folder
    :param point: the sweep point's overrides (empty without a sweep)
    :param ensemble: path of the shared pre-trained ensemble (``None``: the job fits its own)
    :param device: torch device
    :param protocol: the protocol the settings started from
    :param checkpoint_freq: checkpoint at the first evaluation this many gradient steps after the last checkpoint
        (``None``: at every evaluation)
    """

    job_id: str
    dataset: str
    method: str
    seed: int
    kwargs: dict[str, Any]
    steps: int
    eval_freq: int
    eval_episodes: int
    results_dir: str
    point: dict[str, Any] = field(default_factory=dict)
    ensemble: str | None = None
    device: str = "auto"
    protocol: str = "custom"
    checkpoint_freq: int | None = None

    @property
    def checkpoint_every(self) -> int:
        return self.checkpoint_freq or self.eval_freq

    @property
    def result_path(self) -> str:
        return os.path.join(self.results_dir, "jobs", self.job_id + ".json")

    @property
    def checkpoint_dir(self) -> str:
        return os.path.join(self.results_dir, "jobs", self.job_id)

    def settings(self) -> dict[str, Any]:
        """The job's settings as JSON values (``repr`` for the others)."""
        return json.loads(canonical({key: value for key, value in asdict(self).items() if key != "results_dir"}))


def build_suite(
    datasets: list[str],
    methods: list[str],
    seeds: list[int],
    results_dir: str,
    protocol: str = "cpu",
    params: dict[str, Any] | None = None,
    sweep: list[dict[str, Any]] | None = None,
    steps: int | None = None,
    eval_freq: int | None = None,
    eval_episodes: int | None = None,
    device: str = "auto",
    ensemble_seed: int = 0,
    checkpoint_freq: int | None = None,
) -> tuple[list[JobSpec], list[EnsembleSpec]]:
    """
    The jobs of a suite and the ensembles they share, in order (dataset, sweep point, method, seed).

    Settings are layered: the protocol's, then ``params``, then the sweep point, then the method's (a key the
    method sets may not come from ``params`` or the sweep, except a key of :data:`METHOD_TUNABLE`, which the sweep
    may set: the method's value is then only its default, and the sweep point names the job). Where ``n_models``
    exceeds ``n_init_models`` and ``n_init_models`` was not given, ``n_init_models = n_models + 2`` (the paper's 5 of 7).

    :param datasets: Minari dataset ids
    :param methods: keys of :data:`METHODS`
    :param seeds: seeds, one job each
    :param results_dir: the results folder (ensembles under ``ensembles/``, jobs under ``jobs/``)
    :param protocol: a key of :data:`PROTOCOLS`
    :param params: constructor overrides (``-params``)
    :param sweep: grid points (:func:`parse_sweep`)
    :param steps: gradient steps per job (``None``: the protocol's)
    :param eval_freq: gradient steps between evaluations (``None``: the protocol's)
    :param eval_episodes: episodes per evaluation (``None``: the protocol's)
    :param device: torch device of the jobs and the ensemble fits
    :param ensemble_seed: seed of every ensemble fit
    :param checkpoint_freq: checkpoint at the first evaluation this many steps after the last checkpoint (``None``:
        at every evaluation)
    :return: the jobs and the ensembles to pre-train (each once)
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"Unknown protocol {protocol!r}: use one of {sorted(PROTOCOLS)}")
    for method in methods:
        if method not in METHODS:
            raise ValueError(f"Unknown method {method!r}: use one of {sorted(METHODS)}")
    if not datasets or not methods or not seeds:
        raise ValueError(f"Need at least one dataset, method and seed, got {datasets}, {methods}, {seeds}")
    params = dict(params or {})
    _check_keys(list(params), "-params")
    points = sweep or [{}]
    preset = PROTOCOLS[protocol]
    steps = preset["steps"] if steps is None else steps
    eval_freq = preset["eval_freq"] if eval_freq is None else eval_freq
    eval_episodes = preset["eval_episodes"] if eval_episodes is None else eval_episodes
    if checkpoint_freq is not None and (not isinstance(checkpoint_freq, int) or checkpoint_freq < 1):
        raise ValueError(f"--checkpoint-freq must be a positive integer, got {checkpoint_freq!r}")
    for name, value in (("steps", steps), ("eval_freq", eval_freq), ("eval_episodes", eval_episodes)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be a positive integer, got {value!r}")
    for origin, overrides in [("-params", params), *(("--sweep", point) for point in points)]:
        # a tunable key only from the sweep, whose point labels the jobs: from -params it would hide in "MoDAP (mi)"
        fixing = {
            method: sorted(key for key in METHODS[method] if key in overrides
                           and (origin == "-params" or key not in METHOD_TUNABLE.get(method, ())))
            for method in methods
        }  # fmt: skip
        clash = sorted({key for keys in fixing.values() for key in keys})
        if clash:
            owners = " ".join(method for method in methods if fixing[method])
            hint = " (a method's penalty may come from --sweep)" if origin == "-params" else ""
            raise ValueError(f"{origin} sets {clash}, which --methods {owners} sets: drop it or add a method{hint}")

    jobs: list[JobSpec] = []
    ensembles: dict[str, EnsembleSpec] = {}
    for dataset, point in itertools.product(datasets, points):
        kwargs = {**preset["kwargs"], **params, **point}
        if kwargs.get("n_models", 5) > kwargs.get("n_init_models", 7) and "n_init_models" not in {**params, **point}:
            kwargs["n_init_models"] = kwargs["n_models"] + 2
        ensemble_kwargs = {key: kwargs[key] for key in ENSEMBLE_KEYS if key in kwargs}
        named = {key: value for key, value in with_moved_nested_defaults(ensemble_kwargs).items() if key in ENSEMBLE_KEYS}
        key = hashlib.sha1(canonical([dataset, named, ensemble_seed]).encode()).hexdigest()[:8]
        n_models, n_init = kwargs.get("n_models", 5), kwargs.get("n_init_models", 7)
        path = os.path.join(results_dir, "ensembles", f"{slug(dataset)}-{n_models}of{n_init}-{key}.pt")
        ensembles.setdefault(path, EnsembleSpec(dataset, ensemble_kwargs, path, ensemble_seed, device))
        for method, seed in itertools.product(methods, seeds):
            tunable = METHOD_TUNABLE.get(method, frozenset())
            fixed = {key: value for key, value in METHODS[method].items() if key not in tunable}
            job_kwargs = {**{key: METHODS[method][key] for key in tunable}, **kwargs, **fixed}
            # steps and device stay out of the name: a longer --steps resumes a finished job, and devices differ
            settings = resolved_settings(job_kwargs)
            digest = hashlib.sha1(
                canonical([dataset, method, seed, settings, eval_freq, eval_episodes, os.path.basename(path)]).encode()
            )
            label = "-".join(filter(None, [slug(dataset), method, f"s{seed}", slug(point_label(point).replace(" ", ","))]))
            jobs.append(
                JobSpec(
                    job_id=f"{label}-{digest.hexdigest()[:6]}",
                    dataset=dataset,
                    method=method,
                    seed=seed,
                    kwargs=job_kwargs,
                    steps=steps,
                    eval_freq=eval_freq,
                    eval_episodes=eval_episodes,
                    results_dir=results_dir,
                    point=dict(point),
                    ensemble=path,
                    device=device,
                    protocol=protocol,
                    checkpoint_freq=checkpoint_freq,
                )
            )
    return jobs, list(ensembles.values())

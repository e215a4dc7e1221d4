"""Does the diversity regulariser change the models? MoDAP's MI scorings against frozen models, one pre-trained ensemble.

Every method starts from the same pre-trained ensemble (trained once, saved beside the results) and trains the same
policy for ``--steps`` gradient steps; then the models are measured through the public API only
(``model.dynamics.predict``):

- in-support next-state MSE of the elites' mean prediction on dataset transitions;
- off-support disagreement: the variance across elites of the predicted mean next state, each dimension divided by
  the pre-trained ensemble's in-support MSE of that dimension (the same denominator for every method), averaged over
  dimensions, on the transitions of other datasets of the env (``--off-datasets``: uniform-random and medium-replay
  data) and on the states and actions of the trained policy in the real env;
- ``posterior_accuracy`` and the gradient-norm ratio of ``L_div`` to ``L_MLE`` from the last model update;
- fidelity per elite and per dimension: each elite's own MSE of the next state and the reward on dataset transitions,
  against the same elite frozen as pre-trained (``none``); the worst elite-dimension ratio and each dimension's mean;
- standardised disagreement: the variance across elites of the predicted mean next state, each dimension divided by
  the training data's variance of that dimension, averaged over dimensions (a method-independent denominator), in
  support and on the ``--off-datasets``.

``--fidelity-coefs 0 1`` runs ``mi`` (and ``disagreement``) once per ``fidelity_coef`` (the trust region's weight),
to show the frontier.

Datasets are made locally with the recipe (see ``benchmarks/datasets.md``), e.g.::

    python benchmarks/diversity.py --env Hopper-v5 --dataset local/hopper/medium-v0 \\
        --off-datasets local/hopper/random-v0 local/hopper/medium-replay-v0 --steps 3000

and, in minutes, on the embedded Pendulum data (deterministic dynamics) against uniform-random Pendulum data::

    python -m sb3_modap.collect --env Pendulum-v1 --policy random --steps 20000 --dataset-id local/pendulum/random-v0
    python benchmarks/diversity.py --env Pendulum-v1 --dataset sb3-modap/pendulum/medium-v0 \\
        --off-datasets local/pendulum/random-v0 --steps 1200 --n-models 3 --n-init-models 4 --net-arch 64 64 \\
        --gru-hidden-size 16 --dynamics-net-arch 64 64 --dynamics-max-epochs 30 --rollout-batch-size 1000 \\
        --rollout-freq 150 --diversity-batch-size 200

writes ``benchmarks/results/diversity_<env>.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th

from sb3_modap import MoDAP, MutualInformationRegularizer, OffSupportDisagreementRegularizer
from sb3_modap.common.data import load_offline_data

RESULTS = Path(__file__).resolve().parent / "results"

METHODS = {
    "none": lambda args: None,
    "mi_literal": lambda args: "mi_literal",  # Eq. 4 as written (0.1.0's "mi")
    # the default scoring
    "mi": lambda args: MutualInformationRegularizer(
        rollout_length=args.mi_rollout_length,
        temperature=args.temperature,
        scoring=args.scoring,
        action_source=args.action_source,
        first_scored_step=args.first_scored_step,
    ),
    # not the paper's: the elites pushed apart off the data's actions, up to a multiple of their pre-trained disagreement
    "disagreement": lambda args: OffSupportDisagreementRegularizer(
        variance_ratio=args.variance_ratio, rollout_length=args.mi_rollout_length, state_noise=args.state_noise
    ),
}
# the methods run once per --fidelity-coefs value (they move the elites, so the trust region applies)
TRUST_REGION_METHODS = ("mi", "disagreement")


def run_label(method: str, fidelity_coef: float | None) -> str:
    return method if fidelity_coef is None else f"{method} (fidelity {fidelity_coef:g})"


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True)
    parser.add_argument("--dataset", required=True, help="the training dataset (Minari id)")
    parser.add_argument("--off-datasets", nargs="*", default=[], help="datasets whose transitions are off the support")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--steps", type=int, default=3000, help="policy gradient steps per method")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--diversity-coef", type=float, default=1.5)
    parser.add_argument(
        "--fidelity-coefs", type=float, nargs="+", default=[1.0], help="MoDAP's fidelity_coef of each mi / disagreement run"
    )
    parser.add_argument(
        "--variance-ratio", type=float, default=4.0, help="the disagreement method's target, a multiple of the pre-trained"
    )
    parser.add_argument(
        "--state-noise", type=float, default=0.0, help="the disagreement method's start-state noise (x the data's std)"
    )
    parser.add_argument("--temperature", type=float, default=None, help="of the mi method's scoring (its own default)")
    parser.add_argument("--real-ratio", type=float, default=0.05, help="MoDAP's real_ratio (the recorded tables: 0.05)")
    parser.add_argument("--actor-bc-coef", type=float, default=0.0, help="MoDAP's actor_bc_coef (the tables: 0)")
    parser.add_argument("--scoring", default="epistemic", choices=["epistemic", "whitened"], help="of the mi method")
    parser.add_argument("--action-source", default="policy", choices=["policy", "uniform"], help="of the MI rollouts")
    parser.add_argument("--first-scored-step", type=int, default=1, help="of the MI rollouts (0: score the first too)")
    parser.add_argument("--mi-rollout-length", type=int, default=None, help="k of the MI rollouts (default: --rollout-length)")
    parser.add_argument("--rollout-length", type=int, default=5, help="k of the SAC segments")
    parser.add_argument("--rollout-horizon", type=int, default=None, help="steps of each model rollout (a multiple of k)")
    parser.add_argument("--diversity-starts", default="data", choices=["data", "model"], help="MoDAP's diversity_starts")
    parser.add_argument("--n-models", type=int, default=5)
    parser.add_argument("--n-init-models", type=int, default=7)
    parser.add_argument("--net-arch", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--gru-hidden-size", type=int, default=64)
    parser.add_argument("--dynamics-net-arch", type=int, nargs="+", default=[200, 200, 200, 200])
    parser.add_argument("--dynamics-max-epochs", type=int, default=60)
    parser.add_argument("--rollout-batch-size", type=int, default=10_000)
    parser.add_argument("--rollout-freq", type=int, default=500)
    parser.add_argument("--model-update-steps", type=int, default=50)
    parser.add_argument("--diversity-batch-size", type=int, default=128)
    parser.add_argument("--n-points", type=int, default=5000, help="transitions per measurement")
    parser.add_argument("--policy-episodes", type=int, default=5, help="real-env episodes of the trained policy")
    parser.add_argument("--tag", default=None, help="suffix of the output files")
    parser.add_argument(
        "--ensemble",
        default=None,
        help="the pre-trained ensemble to start from (default: results/diversity_<tag>_ensemble.pt, made if absent)",
    )
    return parser.parse_args()


def subsample(data, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    index = rng.choice(data.n_transitions, size=min(n, data.n_transitions), replace=False)
    return data.observations[index], data.actions[index], data.next_observations[index], data.rewards[index]


def policy_visits(model: MoDAP, env: gym.Env, n_episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """States and deterministic actions of the trained policy in the real env."""
    observations, actions = [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        state, start, done = None, True, False
        while not done:
            action, state = model.predict(obs, state=state, episode_start=np.array([start]), deterministic=True)
            observations.append(obs)
            actions.append(action)
            obs, _, terminated, truncated, _ = env.step(action)
            start, done = False, terminated or truncated
    return np.asarray(observations, np.float32), np.asarray(actions, np.float32)


def elite_variance(model: MoDAP, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Variance across elites of the predicted mean next state, per dimension: ``(obs_dim,)``."""
    mean, _ = model.dynamics.predict(obs, actions)  # (n_models, batch, obs_dim + 1)
    return mean[:, :, :-1].var(axis=0).mean(axis=0)


def in_support_mse(model: MoDAP, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, *_: np.ndarray) -> np.ndarray:
    """The elites' mean prediction's squared error of the next state, per dimension: ``(obs_dim,)``."""
    mean, _ = model.dynamics.predict(obs, actions)
    return ((mean[:, :, :-1] - next_obs[None]) ** 2).mean(axis=(0, 1))


def per_elite_mse(model: MoDAP, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, rewards: np.ndarray) -> np.ndarray:
    """Each elite's own squared error of its mean next state and reward: ``(n_elites, obs_dim + 1)``."""
    mean, _ = model.dynamics.predict(obs, actions)
    target = np.concatenate([next_obs, rewards[:, None]], axis=-1)
    return ((mean - target[None]) ** 2).mean(axis=1)


def standardized_disagreement(model: MoDAP, obs: np.ndarray, actions: np.ndarray, data_var: np.ndarray) -> float:
    """Variance across elites of the mean next state over the data's variance, per dimension, averaged."""
    return float((elite_variance(model, obs, actions) / np.maximum(data_var, 1e-12)).mean())


def fidelity_tables(rows: list[dict], obs_dim: int) -> list[str]:
    """Markdown: the worst elite-dimension fidelity ratio beside the standardised disagreement's ratio to frozen models,
    then each dimension's fidelity ratio (the mean over elites)."""
    places = [key[len("std_disagreement[") : -1] for key in rows[0] if key.startswith("std_disagreement[")]
    lines = [
        "",
        "Fidelity (each elite's in-support MSE against itself as pre-trained, worst elite and dimension; dimension "
        f"{obs_dim} is the reward) and standardised disagreement (variance across elites over the data's variance, "
        "with its ratio to the frozen models):",
        "",
        "| method | worst fidelity ratio (dim) | " + " | ".join(f"std. disagreement: {p}" for p in places) + " |",
        "| --- | ---: | " + " | ".join("---:" for _ in places) + " |",
    ]
    for row in rows:
        cells = [f"{row['fidelity_worst_ratio']:.2f} ({row['fidelity_worst_dim']})"]
        for place in places:
            value, ratio = row[f"std_disagreement[{place}]"], row[f"std_disagreement_ratio[{place}]"]
            cells.append(f"{value:.3g} ({ratio:.2f}x)")
        lines.append(f"| {row['method']} | " + " | ".join(cells) + " |")
    dims = [str(d) for d in range(obs_dim)] + ["reward"]
    lines += ["", "Fidelity ratio per dimension (mean over elites):", ""]
    lines += ["| method | " + " | ".join(dims) + " |", "| --- | " + " | ".join("---:" for _ in dims) + " |"]
    lines += [f"| {row['method']} | " + " | ".join(f"{r:.2f}" for r in row["fidelity_ratio_by_dim"]) + " |" for row in rows]
    return lines


def main() -> None:
    args = parse_args()
    th.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    env = gym.make(args.env)
    tag = args.tag or args.env
    rng = np.random.default_rng(args.seed)
    support = subsample(load_offline_data(args.dataset), args.n_points, rng)
    off = {dataset_id: subsample(load_offline_data(dataset_id), args.n_points, rng)[:2] for dataset_id in args.off_datasets}
    settings = dict(
        n_models=args.n_models,
        n_init_models=args.n_init_models,
        rollout_length=args.rollout_length,
        rollout_horizon=args.rollout_horizon,
        rollout_batch_size=args.rollout_batch_size,
        rollout_freq=args.rollout_freq,
        batch_size=128,
        model_update_steps=args.model_update_steps,
        diversity_batch_size=args.diversity_batch_size,
        diversity_starts=args.diversity_starts,
        diversity_coef=args.diversity_coef,
        policy_kwargs=dict(net_arch=args.net_arch, gru_hidden_size=args.gru_hidden_size),
        # the policy of the recorded tables (MoDAP's defaults before 0.2.0): the regulariser's effect, not the setting's
        real_ratio=args.real_ratio,
        actor_bc_coef=args.actor_bc_coef,
        actor_average_tau=0.0,
    )
    ensemble_path = Path(args.ensemble) if args.ensemble else RESULTS / f"diversity_{tag}_ensemble.pt"
    if args.ensemble and not ensemble_path.exists():
        raise SystemExit(f"--ensemble {args.ensemble}: no such file (leave it out to pre-train one)")
    if not ensemble_path.exists():
        pretrain = MoDAP(
            "MlpGruPolicy", env, dataset=args.dataset, seed=args.seed, verbose=1,
            dynamics_kwargs=dict(net_arch=args.dynamics_net_arch, max_epochs=args.dynamics_max_epochs), **settings,
        )  # fmt: skip
        start = time.time()
        pretrain.pretrain_dynamics()
        print(f"pre-trained the ensemble in {time.time() - start:.0f} s")
        pretrain.dynamics.save(str(ensemble_path))
    rows = []
    reference: dict[str, np.ndarray] = {}
    runs = [(method, None) for method in args.methods if method not in TRUST_REGION_METHODS]
    runs += [(method, coef) for method in TRUST_REGION_METHODS if method in args.methods for coef in args.fidelity_coefs]
    data_var = load_offline_data(args.dataset).observations.var(axis=0)
    for method, fidelity_coef in runs:
        label = run_label(method, fidelity_coef)
        model = MoDAP(
            "MlpGruPolicy", env, dataset=args.dataset, diversity_regularizer=METHODS[method](args),
            dynamics=str(ensemble_path), seed=args.seed, **settings,
            **({} if fidelity_coef is None else {"fidelity_coef": fidelity_coef}),
        )  # fmt: skip
        if not reference:
            # the pre-trained ensemble's in-support MSE per dimension: one denominator for every method
            reference["mse"] = in_support_mse(model, *support)
            # and each pre-trained elite's own error per dimension (the models stay frozen in "none")
            reference["elite_mse"] = per_elite_mse(model, *support)
            reference["std_disagreement"] = np.array(
                [standardized_disagreement(model, *points[:2], data_var) for points in [support, *off.values()]]
            )
        start = time.time()
        model.learn(args.steps)
        wall = time.time() - start
        visits = policy_visits(model, env, args.policy_episodes, seed=10_000 + args.seed)
        # each method's own policy goes elsewhere: the first method's visits are one state set common to all rows
        reference.setdefault("visits", visits)  # type: ignore[arg-type]
        first_label = run_label(*runs[0])
        measured = {"policy visits": visits, f"{first_label}-policy visits": reference["visits"], **off}
        elite_ratio = per_elite_mse(model, *support) / np.maximum(reference["elite_mse"], 1e-12)
        std_disagreement = [standardized_disagreement(model, *points[:2], data_var) for points in [support, *off.values()]]
        row = {
            "method": label,
            "in_support_mse": float(in_support_mse(model, *support).mean()),
            # fidelity: elite i against elite i as pre-trained, every dimension (the reward last)
            "fidelity_worst_ratio": float(elite_ratio.max()),
            "fidelity_worst_dim": int(np.unravel_index(elite_ratio.argmax(), elite_ratio.shape)[1]),
            "fidelity_ratio_by_dim": elite_ratio.mean(axis=0).tolist(),
            "elite_mse_by_dim": per_elite_mse(model, *support).mean(axis=0).tolist(),
            **{f"std_disagreement[{name}]": value for name, value in zip(["in support", *off], std_disagreement, strict=True)},
            **{
                f"std_disagreement_ratio[{name}]": value / reference_value
                for name, value, reference_value in zip(
                    ["in support", *off], std_disagreement, reference["std_disagreement"], strict=True
                )
            },
            **{
                f"disagreement[{name}]": float((elite_variance(model, *points) / reference["mse"]).mean())
                for name, points in measured.items()
            },
            "disagreement[in support]": float((elite_variance(model, *support[:2]) / reference["mse"]).mean()),
            "posterior_accuracy": model.dynamics_stats.get("posterior_accuracy"),
            "off_support_variance_ratio": model.dynamics_stats.get("off_support_variance_ratio"),
            "grad_norm_ratio": model.dynamics_stats.get("grad_norm_ratio"),
            "policy_return": None,
            "wall_s": wall,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    base = next((row for row in rows if row["method"] == "none"), None)
    keys = [key for key in rows[0] if key.startswith("disagreement")]
    lines = [
        f"Diversity on `{args.dataset}` ({args.env}), {args.steps} gradient steps per method, seed {args.seed}, "
        f"one pre-trained ensemble; load average {os.getloadavg()[0]:.2f}.",
        "",
        "| method | in-support MSE | " + " | ".join(keys) + " | posterior accuracy | grad-norm ratio |",
        "| --- | ---: | " + " | ".join("---:" for _ in keys) + " | ---: | ---: |",
    ]
    for row in rows:
        cells = [
            f"{row['in_support_mse']:.3g}" + (f" ({row['in_support_mse'] / base['in_support_mse']:.2f}x)" if base else "")
        ]
        for key in keys:
            ratio = f" ({row[key] / base[key]:.2f}x)" if base and base[key] > 0 else ""
            cells.append(f"{row[key]:.3g}{ratio}")
        accuracy, ratio = row["posterior_accuracy"], row["grad_norm_ratio"]
        cells += [f"{accuracy:.3f}" if accuracy is not None else "", f"{ratio:.3f}" if ratio is not None else ""]
        lines.append(f"| {row['method']} | " + " | ".join(cells) + " |")
    lines += fidelity_tables(rows, obs_dim=env.observation_space.shape[0])
    table = "\n".join(lines) + "\n"
    print(table)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"diversity_{tag}.md").write_text(table)
    (RESULTS / f"diversity_{tag}.json").write_text(json.dumps({"args": vars(args), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
